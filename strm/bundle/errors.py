"""The errors strm raises, and `STRMError`, the base of the one hierarchy.

`model_registry.errors` and `service.errors` extend it with the errors those packages raise.
Adapters (gRPC, REST, CLI) map these once; the core never knows about status codes.
"""

from __future__ import annotations

__all__ = ["BundleError", "CheckpointError", "DataFormatError", "InvalidFrame", "ModelOutputNotFinite", "STRMError"]


class STRMError(Exception):
    """Base of every error the core raises on purpose."""


class InvalidFrame(STRMError):
    """A frame could not be decoded or is outside the accepted limits."""


class ModelOutputNotFinite(STRMError):
    """A model gave NaN or infinity for a frame. The frame gets this error instead of a fix, and
    nothing of that output is kept (not in a session's buffer, its tracker or its last fix)."""

    def __init__(self, model: str, stage: str):
        self.model, self.stage = model, stage
        super().__init__(f"model {model}: the {stage} gave a non-finite output (NaN or infinity) for this frame; "
                         "no fix")


class CheckpointError(STRMError):
    """A checkpoint file is missing, truncated, foreign or inconsistent with its config."""


class BundleError(STRMError):
    """A model bundle cannot be loaded (missing file, bad manifest, sha256 mismatch)."""


class DataFormatError(STRMError):
    """A raw input file (video, log, image) is malformed. Names the file and, for text, the line."""

    def __init__(self, path: object, message: str, line: int | None = None):
        self.path = str(path)
        self.line = line
        where = f"{self.path}:{line}" if line is not None else self.path
        super().__init__(f"{where}: {message}")
