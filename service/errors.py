"""Errors the service core raises on top of `strm.bundle.errors` and `model_registry.errors`.

They extend the one hierarchy (every class is an `STRMError`), and `ERROR_CODES` below is the
one table from an error class to its gRPC status and HTTP status, used by both adapters (and
carried in every REST per-frame status, so both transports speak google.rpc codes).
"""

from __future__ import annotations

from typing import NamedTuple

from model_registry.errors import ModelNotFound, StorageFull, ValidationFailed, VersionExists
from strm.bundle.errors import BundleError, InvalidFrame, ModelOutputNotFinite, STRMError
from strm.runtime.watchdog import InferenceTimeout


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


class FrameInFlight(STRMError):
    """A frame resent with the number of one still being processed: the first copy's answer is the one."""

    def __init__(self, sequence: int):
        self.sequence = sequence
        super().__init__(f"frame {sequence} is already in flight on this stream: it is answered once, as the first "
                         "copy; resend only after its answer (or after a reconnect) to get the stored answer")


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


class QuotaExceeded(Overloaded):
    """One API key holds its share (max_sessions_per_principal): the caller's own limit, not the server's."""


class RequestTooLarge(STRMError):
    """A request asks for more work than one request may (its decoded-pixel budget); smaller requests are fine."""


# -- the one error table

# google.rpc.Code: name -> number (what gRPC's FrameStatus.code and REST's status.rpc_code carry).
RPC_CODE = {"OK": 0, "CANCELLED": 1, "UNKNOWN": 2, "INVALID_ARGUMENT": 3, "DEADLINE_EXCEEDED": 4, "NOT_FOUND": 5,
            "ALREADY_EXISTS": 6, "PERMISSION_DENIED": 7, "RESOURCE_EXHAUSTED": 8, "FAILED_PRECONDITION": 9,
            "ABORTED": 10, "OUT_OF_RANGE": 11, "UNIMPLEMENTED": 12, "INTERNAL": 13, "UNAVAILABLE": 14,
            "DATA_LOSS": 15, "UNAUTHENTICATED": 16}


class ErrorCodes(NamedTuple):
    rpc: str  # a google.rpc.Code name, as grpc.StatusCode spells it
    http: int

    @property
    def rpc_code(self) -> int:
        return RPC_CODE[self.rpc]


ERROR_CODES: dict[type, ErrorCodes] = {
    InvalidFrame: ErrorCodes("INVALID_ARGUMENT", 400),
    ValidationFailed: ErrorCodes("INVALID_ARGUMENT", 422),
    NoModelForPosition: ErrorCodes("NOT_FOUND", 404),
    ModelNotFound: ErrorCodes("NOT_FOUND", 404),
    SessionNotFound: ErrorCodes("NOT_FOUND", 404),
    VersionExists: ErrorCodes("ALREADY_EXISTS", 409),
    QuotaExceeded: ErrorCodes("RESOURCE_EXHAUSTED", 429),
    Overloaded: ErrorCodes("RESOURCE_EXHAUSTED", 503),
    StorageFull: ErrorCodes("RESOURCE_EXHAUSTED", 507),
    BundleError: ErrorCodes("INTERNAL", 500),
    ModelOutputNotFinite: ErrorCodes("INTERNAL", 500),  # the model is at fault, not the frame
    Unauthenticated: ErrorCodes("UNAUTHENTICATED", 401),
    PermissionDenied: ErrorCodes("PERMISSION_DENIED", 403),
    SessionBusy: ErrorCodes("ABORTED", 409),
    FrameInFlight: ErrorCodes("ABORTED", 409),
    FrameDeadlineExceeded: ErrorCodes("DEADLINE_EXCEEDED", 504),
    InferenceTimeout: ErrorCodes("DEADLINE_EXCEEDED", 504),  # the model's graph overran inference_timeout_ms
    StreamIdle: ErrorCodes("DEADLINE_EXCEEDED", 408),
    ModelUnavailable: ErrorCodes("FAILED_PRECONDITION", 409),
    NotReady: ErrorCodes("UNAVAILABLE", 503),
    RequestTooLarge: ErrorCodes("INVALID_ARGUMENT", 413),
    STRMError: ErrorCodes("INTERNAL", 500),
}
OK_CODES = ErrorCodes("OK", 200)


def codes_of(exc: BaseException) -> ErrorCodes:
    """The table's entry for the error's nearest class (INTERNAL / 500 for anything else)."""
    for cls in type(exc).__mro__:
        if cls in ERROR_CODES:
            return ERROR_CODES[cls]
    return ERROR_CODES[STRMError]
