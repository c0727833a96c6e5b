"""The one inference path: numpy + onnxruntime over a bundle. Never imports torch.

Evaluation and the service both go through here:
  Runtime          - a bundle's graphs (encode, head or prefix + step, decode, place) and lat/lon conversion
  WindowBuffer     - (t, mu) history of one stream; window_at(t) picks the sequence
  StreamLocalizer  - Runtime + WindowBuffer: one fix per pushed frame (with the bundle's latent map and
                     tracker unless told otherwise: FROM_BUNDLE)
"""

from strm.runtime.buffer import Window, WindowBuffer
from strm.runtime.engine import HeadResult, Runtime
from strm.runtime.geo import CoordinateFrame
from strm.runtime.stream import FROM_BUNDLE, Fix, StreamLocalizer

__all__ = ["FROM_BUNDLE", "CoordinateFrame", "Fix", "HeadResult", "Runtime", "StreamLocalizer", "Window",
           "WindowBuffer"]
