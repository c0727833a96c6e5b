"""Upload a bundle (directory or .tar.gz) over gRPC, then list the registry (admin key needed)."""

import sys

from strm_client import Client

bundle, server = sys.argv[1], sys.argv[2] if len(sys.argv) > 2 else "127.0.0.1:50051"
with Client(server) as client:
    model = client.upload_model(bundle, aliases=["production"])
    print("uploaded", model.ref, model.region)
    for m in client.list_models():
        print(m.ref, m.aliases, m.region)
