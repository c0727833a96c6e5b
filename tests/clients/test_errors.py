"""strm_client against a real `strm serve`: an error has the same google.rpc code over REST as over gRPC.

Two errors the service answers with the same HTTP 409 but different gRPC statuses
(service.errors.ERROR_CODES): SessionBusy (ABORTED: a live stream holds the session) and
ModelUnavailable (FAILED_PRECONDITION: the session's model was deleted and nothing says where
to go instead). The client reads the rpc code the server sends; it guesses from the HTTP status
only when the server sent none (which cannot tell these two apart).
"""

from __future__ import annotations

import threading

import grpc
import pytest

from service_support import (
    ADMIN_KEY,
    CLIENT,
    CLIENT_KEY,
    EAST,
    WEST,
    Server,
    drive_frames,
    grpc_stubs,
    jpeg,
    make_bundle,
)
from strm_client import Client, RestClient, RestError, code_of
from strm_client.types import RPC_CODES

pytestmark = pytest.mark.e2e  # a live server

NORM = (47.99, 10.99, 48.03, 11.05)


@pytest.fixture(scope="module")
def solo(tmp_path_factory):
    """A one-model deployment (a session needs no prior there) with a short lease wait."""
    work = tmp_path_factory.mktemp("client-errors")
    srv = Server(work, work / "registry", env={"STRM_SESSION_LEASE_WAIT_S": "0.5"}).start()
    with Client(srv.grpc_target, api_key=ADMIN_KEY) as admin:
        admin.upload_model(make_bundle(work / "solo", "solo", NORM, WEST, seed=81))
    yield srv, work
    srv.stop()


def _resume_over_grpc(srv, session_id: str) -> grpc.RpcError:
    from strm_protos import localizer_pb2 as lpb

    channel, localizer, _ = grpc_stubs(srv.grpc_target)
    try:
        with pytest.raises(grpc.RpcError) as err:
            list(localizer.StreamLocalize(iter([lpb.StreamLocalizeRequest(open=lpb.SessionOpen(session_id=session_id))]),
                                          metadata=CLIENT, timeout=30))
        return err.value
    finally:
        channel.close()


@pytest.fixture(scope="module")
def busy(solo):
    """SessionBusy both ways: a session held by a live gRPC stream, pushed to over REST and resumed over gRPC."""
    srv, _ = solo
    frames = [(10.0 + i, jpeg(rgb)) for i, rgb in enumerate(drive_frames(3, seed=82))]
    release = threading.Event()

    def source():
        yield frames[0]
        release.wait(60)  # the stream stays open, holding its session, until the checks are done
        yield from frames[1:]

    with Client(srv.grpc_target, api_key=CLIENT_KEY) as client:
        stream = client.stream(source(), prior=(48.01, 11.01))
        try:
            first = next(stream)
            with RestClient(srv.rest, api_key=CLIENT_KEY) as rest, pytest.raises(RestError) as rest_err:
                rest.push_frames(first.session_id, [frames[1][1]], [frames[1][0]])
            grpc_err = _resume_over_grpc(srv, first.session_id)
        finally:
            release.set()
        assert [r.sequence for r in [first, *stream]] == [1, 2, 3]
    return rest_err.value, grpc_err


@pytest.fixture(scope="module")
def unavailable(solo):
    """ModelUnavailable both ways: a session routed without a prior whose model is then deleted."""
    srv, work = solo
    with RestClient(srv.rest, api_key=CLIENT_KEY) as rest:
        sid = rest.create_session()["session_id"]
        with Client(srv.grpc_target, api_key=ADMIN_KEY) as admin:
            admin.upload_model(make_bundle(work / "east", "east", NORM, EAST, seed=83))  # the registry is not empty
            admin.delete_model("solo@1")
        with pytest.raises(RestError) as rest_err:
            rest.push_frames(sid, [jpeg(drive_frames(1, seed=84)[0])], [0.0])
    return rest_err.value, _resume_over_grpc(srv, sid)


def test_grpc_gives_the_two_409s_their_own_codes(busy, unavailable):
    assert busy[1].code() == grpc.StatusCode.ABORTED, busy[1].details()
    assert unavailable[1].code() == grpc.StatusCode.FAILED_PRECONDITION, unavailable[1].details()
    assert busy[0].status == unavailable[0].status == 409
    assert busy[0].body["error"] == "SessionBusy" and unavailable[0].body["error"] == "ModelUnavailable"


def test_rest_errors_have_grpcs_code_for_the_same_error(busy, unavailable):
    for rest_err, grpc_err in (busy, unavailable):
        assert rest_err.code == code_of(grpc_err) == grpc_err.code().value[0], (rest_err.body, grpc_err.details())
        assert rest_err.rpc == grpc_err.code().name
    assert busy[0].code == RPC_CODES["ABORTED"] != unavailable[0].code == RPC_CODES["FAILED_PRECONDITION"]
