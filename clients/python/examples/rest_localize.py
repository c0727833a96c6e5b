"""REST: localise a few images (or a whole video) in one request."""

import sys

from strm_client import RestClient

url, *images = sys.argv[1:]
with RestClient(url) as rest:
    if len(images) == 1 and images[0].endswith((".mp4", ".avi", ".mkv", ".mov")):
        results = rest.localize_video(images[0], interval_s=1.0)
    else:
        results = rest.localize(images, timestamps=[float(i) for i in range(len(images))])
    for r in results:
        print(r.sequence, r.fix if r.ok else r.message)
