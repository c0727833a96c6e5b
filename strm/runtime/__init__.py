"""The one inference path: numpy + onnxruntime over a bundle. Never imports torch.

Evaluation and the service both go through here:
  Runtime          - a bundle's graphs (encode, head or prefix + step, decode, place) and lat/lon conversion
  WindowBuffer     - (t, mu) history of one stream; window_at(t) picks the sequence
  StreamLocalizer  - Runtime + WindowBuffer: one fix per pushed frame
"""

from strm.runtime.buffer import Window, WindowBuffer
from strm.runtime.engine import HeadResult, Runtime
from strm.runtime.geo import CoordinateFrame
from strm.runtime.stream import Fix, StreamLocalizer

__all__ = ["CoordinateFrame", "Fix", "HeadResult", "Runtime", "StreamLocalizer", "Window", "WindowBuffer"]
