"""Errors the service core raises on top of `strm.errors`.

They extend the one hierarchy (every class is an `STRMError`) so each adapter still maps
errors in one place: `service.grpc_api.STATUS_OF` and `service.rest_api.HTTP_OF`.
"""

from __future__ import annotations

from strm.errors import STRMError


class Unauthenticated(STRMError):
    """No API key, or one that matches no configured key."""


class PermissionDenied(STRMError):
    """The API key is valid but lacks the scope the call needs."""

    def __init__(self, scope: str):
        self.scope = scope
        super().__init__(f"this API key lacks the {scope!r} scope")


class SessionBusy(STRMError):
    """Another stream (on this or another replica) holds the session's ownership lease."""

    def __init__(self, session_id: str, retry_after_s: float = 1.0, holder: str = "another stream"):
        self.session_id = session_id
        self.retry_after_s = retry_after_s
        super().__init__(f"session {session_id} is in use by {holder}; retry in {retry_after_s:.1f} s")


class FrameDeadlineExceeded(STRMError):
    """A frame waited longer than its deadline before it could be processed."""


class StreamIdle(STRMError):
    """A stream sent nothing for the session idle TTL and was closed (its session stays resumable until it expires)."""


class ModelUnavailable(STRMError):
    """A session needs a model that is not (or no longer) in the registry."""


class NotReady(STRMError):
    """The registry is not loaded yet, or the server is draining."""


class StoreUnavailable(NotReady):
    """The shared session store (Redis) cannot be reached; the call can be retried once it is back."""

    def __init__(self, message: str, retry_after_s: float = 1.0):
        self.retry_after_s = retry_after_s
        super().__init__(message)


class RequestTooLarge(STRMError):
    """A request asks for more work than one request may (its decoded-pixel budget); smaller requests are fine."""
