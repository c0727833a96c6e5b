"""The errors the registry raises, on top of `strm.bundle.errors` (every class is an `STRMError`).

The service raises `ValidationFailed` too (for requests), and maps all of these in `service.errors`.
"""

from __future__ import annotations

from strm.bundle.errors import STRMError

__all__ = ["ModelNotFound", "StorageFull", "ValidationFailed", "VersionExists"]


class ValidationFailed(STRMError):
    """An artifact (bundle, manifest, upload) failed validation; carries every reason found."""

    def __init__(self, reasons: list[str], subject: str = "input"):
        self.reasons = list(reasons)
        self.subject = subject
        super().__init__(f"{subject} failed validation: " + "; ".join(self.reasons))


class StorageFull(STRMError):
    """The registry's disk has no room for an upload; nothing was stored."""


class ModelNotFound(STRMError):
    """A model reference (name, name@version or name@alias) names nothing in the registry."""

    def __init__(self, ref: str, message: str | None = None):
        self.ref = ref
        super().__init__(message or f"no model {ref!r} in the registry")


class VersionExists(ValidationFailed):
    """An upload reuses a (name, version) that is taken, or is not above every version the
    name has had: versions are immutable and never reused. Adapters may map it to 409."""
