"""Bounded resources, through real sockets on a real `strm serve` (issue 14: items 3, 4, 5, 6, 8).

Sizes and memory are asserted; times are only reported (printed), never asserted.
"""

from __future__ import annotations

import select
import socket
import time
from pathlib import Path

import grpc
import httpx
import pytest

from service.protos import localizer_pb2 as lpb
from service.protos import model_registry_pb2 as rpb
from service_support import CLIENT, CLIENT_KEY, Server, grpc_stubs

GIB = 1 << 30
MIB = 1 << 20


def body_chunks(total: int, chunk: int = 64 << 10):
    block = b"\0" * chunk
    for start in range(0, total, chunk):
        yield block[: min(chunk, total - start)]


def push_body(port: int, head: bytes, chunks) -> tuple[int, bytes]:
    """Send the head, then the body from `chunks` while the server reads it; stop when it answers,
    closes or stops reading. -> (body bytes the socket took, the answer)."""
    sock = socket.create_connection(("127.0.0.1", port))
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 64 << 10)  # little buffering on our side
    sock.sendall(head)
    sock.setblocking(False)
    sent, answer, pending = 0, b"", b""
    try:
        while True:
            readable, writable, _ = select.select([sock], [sock], [], 3.0)
            if readable:
                try:
                    data = sock.recv(65536)
                except ConnectionResetError:
                    data = b""
                if not data:
                    break
                answer += data
                continue
            if not writable:
                break  # the server stopped reading
            if not pending:
                pending = next(chunks, b"")
                if not pending:
                    break
            try:
                n = sock.send(pending)
            except BlockingIOError:
                continue
            except (BrokenPipeError, ConnectionResetError):
                break
            sent += n
            pending = pending[n:]
    finally:
        sock.close()
    return sent, answer


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    work = tmp_path_factory.mktemp("limits-server")
    srv = Server(work, work / "registry", env={"STRM_MAX_UPLOAD_BYTES": str(4 * GIB)}).start()
    yield srv
    srv.stop()


# ----------------------------------------------------------------------------- item 4: the key before the body


@pytest.mark.parametrize("path, key, status", [
    ("/v1/models", None, 401),  # the upload route: its limit is 4 GiB here, so only the key check can stop it
    ("/v1/models", CLIENT_KEY, 403),  # a localize key on an admin route
    ("/v1/localize", None, 401),
    ("/v1/localize:video", None, 401),
    ("/v1/sessions/0123456789abcdef0123456789abcdef/frames", None, 401),
])
def test_a_1_gib_body_without_the_right_key_is_refused_before_it_is_read(server, path, key, status):
    head = (f"POST {path} HTTP/1.1\r\nhost: strm\r\ncontent-type: multipart/form-data; boundary=xyz\r\n"
            f"content-length: {GIB}\r\n" + (f"authorization: Bearer {key}\r\n" if key else "") + "\r\n").encode()
    t0 = time.monotonic()
    sent, answer = push_body(server.ports["rest"], head, body_chunks(GIB))
    print(f"{path}: {sent} body bytes taken before the answer, {time.monotonic() - t0:.3f} s")
    assert answer.startswith(f"HTTP/1.1 {status} ".encode()), answer[:200]
    assert b"connection: close" in answer.lower()
    assert sent < MIB


def test_a_chunked_body_without_a_key_is_refused_before_it_is_read(server):
    head = (b"POST /v1/models HTTP/1.1\r\nhost: strm\r\ncontent-type: multipart/form-data; boundary=xyz\r\n"
            b"transfer-encoding: chunked\r\n\r\n")
    chunks = (b"%x\r\n" % len(c) + c + b"\r\n" for c in body_chunks(GIB))
    sent, answer = push_body(server.ports["rest"], head, chunks)
    assert answer.startswith(b"HTTP/1.1 401 "), answer[:200]
    assert sent < MIB


def test_grpc_streams_without_the_right_key_end_before_their_messages_are_read(server):
    channel, loc, reg = grpc_stubs(server.grpc_target)
    try:
        for metadata, code in (((), grpc.StatusCode.UNAUTHENTICATED), (CLIENT, grpc.StatusCode.PERMISSION_DENIED)):
            taken = [0]

            def upload():
                yield rpb.UploadModelRequest(metadata=rpb.UploadModelMetadata())
                for chunk in body_chunks(GIB):
                    taken[0] += len(chunk)
                    yield rpb.UploadModelRequest(chunk=chunk)

            with pytest.raises(grpc.RpcError) as err:
                reg.UploadModel(upload(), metadata=metadata, timeout=60)
            assert err.value.code() == code
            print(f"UploadModel {code.name}: {taken[0]} bytes taken from the generator")
            assert taken[0] < MIB

        taken = [0]

        def stream():
            yield lpb.StreamLocalizeRequest(open=lpb.StreamOpen())
            for i, chunk in enumerate(body_chunks(GIB)):
                taken[0] += len(chunk)
                yield lpb.StreamLocalizeRequest(frame=lpb.Frame(data=chunk, sequence=i))

        with pytest.raises(grpc.RpcError) as err:
            list(loc.StreamLocalize(stream(), timeout=60))
        assert err.value.code() == grpc.StatusCode.UNAUTHENTICATED
        assert taken[0] < MIB
    finally:
        channel.close()


def test_routes_without_a_key_still_answer(server):
    assert httpx.get(f"{server.rest}/readyz").status_code == 200
    assert httpx.get(f"{server.rest}/healthz").status_code == 200
    assert httpx.get(f"{server.rest}/v1/models").status_code == 401
    assert httpx.get(f"{server.rest}/v1/no-such-route").status_code == 404
