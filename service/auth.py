"""API keys with scopes. Keys are configured as sha256 digests and compared in constant time.

A request carries its key as `authorization: Bearer <key>` (gRPC metadata or HTTP header) or
`x-api-key: <key>`. Missing or unknown key -> Unauthenticated (401 / UNAUTHENTICATED); a known
key without the scope -> PermissionDenied (403 / PERMISSION_DENIED). `admin` implies `localize`.

The `Principal` a key authenticates as is its configured name (keys sharing a name, as in a
rotation, are one principal). Sessions belong to the principal that opened them: another
`localize` principal cannot see or touch them (service.sessions); `admin` may read, list and end any.
Quotas (open sessions, frames in flight) are per principal.

    python -m service.auth hash KEY     # the sha256 to put in STRM_API_KEYS
    python -m service.auth new          # a fresh random key and its sha256
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
import sys
from collections.abc import Iterable, Mapping
from contextvars import ContextVar
from dataclasses import dataclass

from service.errors import PermissionDenied, Unauthenticated
from service.settings import ApiKeyConfig

LOCALIZE = "localize"
ADMIN = "admin"
_IMPLIED = {ADMIN: {ADMIN, LOCALIZE}, LOCALIZE: {LOCALIZE}}


def hash_key(key: str) -> str:
    return hashlib.sha256(key.encode()).hexdigest()


@dataclass(frozen=True)
class Principal:
    name: str
    scopes: frozenset[str]


ANONYMOUS = Principal("anonymous", frozenset({ADMIN, LOCALIZE}))

# The principal the current call authenticated as: set once per call, where the transport checks the
# key before it reads a body (the gRPC interceptor, the REST middleware), and read by its handlers.
current_principal: ContextVar[Principal] = ContextVar("current_principal")


class Authenticator:
    def __init__(self, keys: Iterable[ApiKeyConfig], allow_anonymous: bool = False):
        self._keys: list[tuple[bytes, Principal]] = []
        for key in keys:
            scopes: set[str] = set()
            for scope in key.scopes:
                scopes |= _IMPLIED[scope]
            self._keys.append((bytes.fromhex(key.sha256), Principal(key.name, frozenset(scopes))))
        self.allow_anonymous = allow_anonymous

    @staticmethod
    def key_from_headers(headers: Mapping[str, str] | Iterable[tuple[str, str]]) -> str | None:
        items = headers.items() if hasattr(headers, "items") else headers
        for name, value in items:
            lname = name.lower()
            if lname == "authorization":
                scheme, _, token = str(value).partition(" ")
                if scheme.lower() == "bearer" and token.strip():
                    return token.strip()
            elif lname == "x-api-key" and str(value).strip():
                return str(value).strip()
        return None

    def authenticate(self, key: str | None) -> Principal:
        if key is None:
            if self.allow_anonymous:
                return ANONYMOUS
            raise Unauthenticated("an API key is required: send 'authorization: Bearer <key>'")
        digest = hashlib.sha256(key.encode()).digest()
        found = None
        for expected, principal in self._keys:  # every entry is compared: no early exit on a match
            if hmac.compare_digest(expected, digest):
                found = principal
        if found is None:
            raise Unauthenticated("the API key is not valid")
        return found

    def authorize(self, key: str | None, scope: str) -> Principal:
        principal = self.authenticate(key)
        if scope not in principal.scopes:
            raise PermissionDenied(scope)
        return principal


USAGE = """usage: python -m service.auth hash KEY   the sha256 of KEY, to put in STRM_API_KEYS
       python -m service.auth new        a fresh random key and its sha256

STRM_API_KEYS is a JSON list of {"name", "sha256", "scopes"}, e.g.
  [{"name": "fleet-a", "sha256": "<hex>", "scopes": ["localize"]}, {"name": "ops", "sha256": "<hex>", "scopes": ["admin"]}]"""


def _main(argv: list[str]) -> int:
    if len(argv) == 2 and argv[0] == "hash":
        print(hash_key(argv[1]))
        return 0
    if len(argv) == 1 and argv[0] == "new":
        key = secrets.token_urlsafe(32)
        print(f"key:    {key}\nsha256: {hash_key(key)}")
        return 0
    if len(argv) == 1 and argv[0] in ("-h", "--help", "help"):
        print(USAGE)
        return 0
    print(USAGE, file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
