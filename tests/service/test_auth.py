"""Unit tests of service/auth.py: hashed, scoped API keys and the key carried in a call's headers."""

from __future__ import annotations

import pytest

from service.auth import ADMIN, LOCALIZE, Authenticator, hash_key
from service.errors import PermissionDenied, Unauthenticated
from service.settings import ApiKeyConfig


def test_api_keys_are_hashed_and_scoped():
    auth = Authenticator([ApiKeyConfig(name="a", sha256=hash_key("adm"), scopes=["admin"]),
                          ApiKeyConfig(name="c", sha256=hash_key("cli"), scopes=["localize"])])
    assert auth.authorize("adm", ADMIN).name == "a"
    assert auth.authorize("adm", LOCALIZE).name == "a"  # admin implies localize
    assert auth.authorize("cli", LOCALIZE).name == "c"
    with pytest.raises(PermissionDenied):
        auth.authorize("cli", ADMIN)
    with pytest.raises(Unauthenticated):
        auth.authorize("nope", LOCALIZE)
    with pytest.raises(Unauthenticated):
        auth.authorize(None, LOCALIZE)
    assert Authenticator.key_from_headers({"Authorization": "Bearer xyz"}) == "xyz"
    assert Authenticator.key_from_headers([("x-api-key", "k")]) == "k"
    assert Authenticator.key_from_headers({"authorization": "Basic xyz"}) is None
    assert Authenticator([], allow_anonymous=True).authorize(None, ADMIN).name == "anonymous"
