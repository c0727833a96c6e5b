"""strm-client: the Python client of the strm localisation service.

    from strm_client import Client, RestClient
    from strm_client.aio import AsyncClient

Only the wire contract (`strm_protos`, generated from `protos/strm/v1` when protos/ is built)
is shared with the service; nothing here imports the service or torch.
"""

from strm_client._resume import StreamError
from strm_client.client import Client, FixStream
from strm_client.frames import Frame, camera_frames, video_frames
from strm_client.rest import AsyncRestClient, RestClient, RestError
from strm_client.types import RPC_CODES, BoundingBox, Fix, FrameResult, GmpImage, Handoff, Model, code_of

__version__ = "0.1.0"

__all__ = [
    "AsyncRestClient", "BoundingBox", "Client", "Fix", "FixStream", "Frame", "FrameResult", "GmpImage", "Handoff",
    "Model", "RPC_CODES", "RestClient", "RestError", "StreamError", "camera_frames", "code_of", "video_frames",
]


def __getattr__(name):  # strm_client.AsyncClient without importing grpc.aio up front
    if name == "AsyncClient":
        from strm_client.aio import AsyncClient

        return AsyncClient
    raise AttributeError(name)
