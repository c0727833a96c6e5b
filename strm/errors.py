"""One error hierarchy for the whole core.

Adapters (gRPC, REST, CLI) map these once; the core never knows about status codes.
"""

from __future__ import annotations


class STRMError(Exception):
    """Base of every error the core raises on purpose."""


class InvalidFrame(STRMError):
    """A frame could not be decoded or is outside the accepted limits."""


class NoModelForPosition(STRMError):
    """No registered model covers the requested position."""

    def __init__(self, lat: float, lon: float, message: str | None = None):
        self.lat, self.lon = lat, lon
        super().__init__(message or f"no model covers lat={lat:.6f} lon={lon:.6f}")


class SessionNotFound(STRMError):
    """The session id is unknown or has expired."""


class Overloaded(STRMError):
    """A bounded queue or limit is full; the caller should retry later."""

    def __init__(self, message: str, retry_after_s: float = 1.0):
        self.retry_after_s = retry_after_s
        super().__init__(message)


class ModelOutputNotFinite(STRMError):
    """A model gave NaN or infinity for a frame. The frame gets this error instead of a fix, and
    nothing of that output is kept (not in a session's buffer, its tracker or its last fix)."""

    def __init__(self, model: str, stage: str):
        self.model, self.stage = model, stage
        super().__init__(f"model {model}: the {stage} gave a non-finite output (NaN or infinity) for this frame; "
                         "no fix")


class ValidationFailed(STRMError):
    """An artifact (bundle, manifest, upload) failed validation; carries every reason found."""

    def __init__(self, reasons: list[str], subject: str = "input"):
        self.reasons = list(reasons)
        self.subject = subject
        super().__init__(f"{subject} failed validation: " + "; ".join(self.reasons))


class CheckpointError(STRMError):
    """A checkpoint file is missing, truncated, foreign or inconsistent with its config."""


class BundleError(STRMError):
    """A model bundle cannot be loaded (missing file, bad manifest, sha256 mismatch)."""


class StorageFull(STRMError):
    """The registry's disk has no room for an upload; nothing was stored."""


class DataFormatError(STRMError):
    """A raw input file (video, log, image) is malformed. Names the file and, for text, the line."""

    def __init__(self, path: object, message: str, line: int | None = None):
        self.path = str(path)
        self.line = line
        where = f"{self.path}:{line}" if line is not None else self.path
        super().__init__(f"{where}: {message}")


class ModelNotFound(STRMError):
    """A model reference (name, name@version or name@alias) names nothing in the registry."""

    def __init__(self, ref: str, message: str | None = None):
        self.ref = ref
        super().__init__(message or f"no model {ref!r} in the registry")


class VersionExists(ValidationFailed):
    """An upload reuses a (name, version) that is taken, or is not above every version the
    name has had: versions are immutable and never reused. Adapters may map it to 409."""
