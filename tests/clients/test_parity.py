"""strm_client: the sync and asyncio clients cannot drift apart.

Each pair (Client / AsyncClient, FixStream / AsyncFixStream, RestClient / AsyncRestClient) has
exactly the same public methods, with the same parameters (names, kinds, defaults, annotations)
and return annotations; the async side's are coroutines (or async iterators), the sync side's
plain functions. The calls themselves are written once (strm_client._core, strm_client._resume,
rest._Calls), so the same signature means the same behaviour.
"""

from __future__ import annotations

import inspect

import grpc
import pytest

from strm_client import Client, FixStream, RestClient, RestError, StreamError, code_of
from strm_client.aio import AsyncClient, AsyncFixStream
from strm_client.rest import AsyncRestClient
from strm_client.types import RPC_CODES, FrameResult, rpc_code_from_http, rpc_code_of

PAIRS = [(Client, AsyncClient), (FixStream, AsyncFixStream), (RestClient, AsyncRestClient)]
# the context-manager and iterator protocols, each side its own
PROTOCOL = {"__enter__": "__aenter__", "__exit__": "__aexit__", "__iter__": "__aiter__", "__next__": "__anext__"}
# what an async method's return annotation names instead of the sync one's
RETURNS = {"Client": "AsyncClient", "FixStream": "AsyncFixStream", "RestClient": "AsyncRestClient",
           "FrameResult": "FrameResult"}


def _public(cls) -> dict[str, object]:
    return {name: member for name, member in inspect.getmembers(cls) if not name.startswith("_")}


def _methods(cls) -> dict[str, object]:
    return {name: m for name, m in _public(cls).items() if inspect.isfunction(m)}


def _params(fn) -> list[tuple]:
    return [(p.name, p.kind, p.default, p.annotation) for p in inspect.signature(fn).parameters.values()]


@pytest.mark.parametrize("sync_cls, async_cls", PAIRS, ids=lambda c: c.__name__)
def test_the_same_public_methods_and_attributes(sync_cls, async_cls):
    assert sorted(_public(sync_cls)) == sorted(_public(async_cls))
    assert sorted(_methods(sync_cls)) == sorted(_methods(async_cls))
    props = [n for n, m in _public(sync_cls).items() if isinstance(m, property)]
    assert props == [n for n, m in _public(async_cls).items() if isinstance(m, property)]
    for sync_name, async_name in PROTOCOL.items():
        assert hasattr(sync_cls, sync_name) == hasattr(async_cls, async_name), (sync_name, async_name)


@pytest.mark.parametrize("sync_cls, async_cls", PAIRS, ids=lambda c: c.__name__)
def test_the_same_signatures(sync_cls, async_cls):
    for name, sync_fn in _methods(sync_cls).items():
        async_fn = getattr(async_cls, name)
        assert _params(sync_fn) == _params(async_fn), name
        want = inspect.signature(sync_fn).return_annotation
        want = RETURNS.get(want, want) if isinstance(want, str) else want
        assert inspect.signature(async_fn).return_annotation == want, name
    if sync_cls is not FixStream:  # a stream is made by stream(), from its own client and source
        assert _params(sync_cls.__init__) == _params(async_cls.__init__)


@pytest.mark.parametrize("sync_cls, async_cls", PAIRS, ids=lambda c: c.__name__)
def test_async_methods_are_coroutines_and_sync_ones_are_not(sync_cls, async_cls):
    for name, sync_fn in _methods(sync_cls).items():
        assert not inspect.iscoroutinefunction(sync_fn), name
        async_fn = getattr(async_cls, name)
        if name == "stream":  # returns an async iterator at once: `async for r in client.stream(...)`
            assert not inspect.iscoroutinefunction(async_fn)
            assert "AsyncFixStream" in inspect.signature(async_fn).return_annotation
        else:
            assert inspect.iscoroutinefunction(async_fn), name
    for async_name in PROTOCOL.values():
        if hasattr(async_cls, async_name) and async_name != "__aiter__":
            assert inspect.iscoroutinefunction(getattr(async_cls, async_name)), async_name


def test_the_grpc_clients_have_the_whole_api():
    assert sorted(_methods(Client)) == ["close", "delete_model", "get_model", "list_models", "localize", "resolve",
                                        "set_alias", "stream", "upload_model", "wait_ready"]


# ----------------------------------------------------------------------------- codes without a server


def test_a_rest_status_gives_the_servers_rpc_code_over_its_http_status():
    # 409 stands for three codes; the rpc code the server sent decides
    busy = {"code": 409, "rpc": "ABORTED", "rpc_code": 10, "error": "SessionBusy"}
    gone = {"code": 409, "rpc": "FAILED_PRECONDITION", "rpc_code": 9, "error": "ModelUnavailable"}
    assert rpc_code_of(busy) == RPC_CODES["ABORTED"] and rpc_code_of(gone) == RPC_CODES["FAILED_PRECONDITION"]
    assert rpc_code_of({"code": 409, "rpc": "FAILED_PRECONDITION"}) == 9  # the name alone is enough
    assert rpc_code_of({"code": 409}) == rpc_code_from_http(409) == RPC_CODES["ABORTED"]  # only then a guess
    assert rpc_code_of({}) == 0 and rpc_code_of(None) == 0 and rpc_code_of("Bad Gateway", 502) == 14
    r = FrameResult.from_json({"session_id": "s", "sequence": 3, "t": 1.0, "status": gone})
    assert r.code == 9 and not r.ok and r.fix is None
    r = FrameResult.from_json({"sequence": 1, "t": 0.0, "status": {"code": 200, "rpc": "OK", "rpc_code": 0},
                               "fix": {"lat": 1.0, "lon": 2.0, "horizontal_accuracy_m": 3.0}})
    assert r.ok and r.code == 0


def test_rest_errors_carry_the_rpc_code():
    busy = RestError(409, {"error": "SessionBusy", "message": "in use", "rpc": "ABORTED", "rpc_code": 10})
    gone = RestError(409, {"error": "ModelUnavailable", "message": "gone", "rpc": "FAILED_PRECONDITION",
                           "rpc_code": 9})
    assert (busy.code, busy.rpc, gone.code, gone.rpc) == (10, "ABORTED", 9, "FAILED_PRECONDITION")
    assert busy.status == gone.status == 409 and "FAILED_PRECONDITION" in str(gone)
    guessed = RestError(404, {"error": "ModelNotFound", "message": "no such model"})
    assert guessed.code == RPC_CODES["NOT_FOUND"] and guessed.rpc == "NOT_FOUND"
    assert RestError(502, "<html>bad gateway</html>").rpc == "UNAVAILABLE"
    assert code_of(busy) == 10 and code_of(StreamError("x", "FAILED_PRECONDITION")) == 9
    assert code_of(ValueError("not a service error")) is None


def test_code_of_a_grpc_error_is_its_status():
    class Failed(grpc.RpcError):
        def code(self):
            return grpc.StatusCode.FAILED_PRECONDITION

    assert code_of(Failed()) == RPC_CODES["FAILED_PRECONDITION"]
    # grpc.StatusCode spells the same names and numbers as RPC_CODES
    assert {c.name: c.value[0] for c in grpc.StatusCode} == RPC_CODES


def test_every_entry_of_the_services_error_table_reads_back_as_its_grpc_code():
    """The client's view of each per-frame status the service can send over REST is gRPC's code
    (the client does not import the service; this test does, to hold it to the one table)."""
    pytest.importorskip("fastapi")
    from service.errors import ERROR_CODES
    from service.rest.encode import frame_status

    for cls, codes in ERROR_CODES.items():
        status = {**frame_status(codes), "error": cls.__name__, "message": "m"}
        got = FrameResult.from_json({"sequence": 1, "t": 0.0, "status": status}).code
        assert got == grpc.StatusCode[codes.rpc].value[0], cls.__name__
