"""The gRPC server checks a call's key once, in its interceptor, and the handler reads the principal
from `service.auth.current_principal`: through a real socket, with the server's own interceptors
and servicers that answer with the principal they see. This shows that grpc.aio carries the value
the interceptor set into the call's handler, for unary, client-streaming and bidirectional calls,
each call its own principal while other calls run, and that a key without the scope is refused
before the servicer runs or the body is read."""

from __future__ import annotations

import asyncio

import grpc
import pytest

from service.auth import Authenticator, current_principal, hash_key
from service.grpc_api import interceptors
from service.settings import ApiKeyConfig
from strm_protos import localizer_pb2 as lpb
from strm_protos import localizer_pb2_grpc as lgrpc
from strm_protos import model_registry_pb2 as rpb
from strm_protos import model_registry_pb2_grpc as rgrpc

pytestmark = pytest.mark.service  # a gRPC server in-process, on a real socket

KEYS = {"fleet-a": ("key-a", ["localize"]), "fleet-b": ("key-b", ["localize"]), "ops": ("key-ops", ["admin"])}


def _metadata(name: str) -> tuple:
    return (("authorization", f"Bearer {KEYS[name][0]}"),)


class _Echo(lgrpc.LocalizerServicer, rgrpc.ModelRegistryServicer):
    """Answers with the principal the call runs as; `entered` records every call that reached it."""

    def __init__(self):
        self.entered: list[str] = []
        self.overlap = asyncio.Event()  # streams wait here, so every stream is open at once

    async def Localize(self, request, context):
        self.entered.append("Localize")
        return lpb.LocalizeResponse(results=[lpb.FrameResult(session_id=current_principal.get().name)])

    async def StreamLocalize(self, request_iterator, context):
        self.entered.append("StreamLocalize")
        async for req in request_iterator:
            await asyncio.wait_for(self.overlap.wait(), 30)
            yield lpb.StreamLocalizeResponse(result=lpb.FrameResult(session_id=current_principal.get().name,
                                                                    sequence=req.frame.sequence))

    async def UploadModel(self, request_iterator, context):
        self.entered.append("UploadModel")
        async for _ in request_iterator:
            pass
        return rpb.UploadModelResponse(model=rpb.Model(name=current_principal.get().name))


async def _serve(echo: _Echo):
    auth = Authenticator([ApiKeyConfig(name=n, sha256=hash_key(k), scopes=s) for n, (k, s) in KEYS.items()])
    rejected: list[tuple[str, str]] = []
    server = grpc.aio.server(interceptors=interceptors(auth, 8, lambda method, code: rejected.append((method, code.name))))
    lgrpc.add_LocalizerServicer_to_server(echo, server)
    rgrpc.add_ModelRegistryServicer_to_server(echo, server)
    port = server.add_insecure_port("127.0.0.1:0")
    await server.start()
    return server, f"127.0.0.1:{port}", rejected


def test_each_handler_sees_the_principal_its_interceptor_authenticated():
    async def main():
        echo = _Echo()
        server, target, rejected = await _serve(echo)
        try:
            async with grpc.aio.insecure_channel(target) as channel:
                loc, reg = lgrpc.LocalizerStub(channel), rgrpc.ModelRegistryStub(channel)

                async def stream(name: str) -> list[tuple[str, int]]:
                    requests = [lpb.StreamLocalizeRequest(frame=lpb.Frame(sequence=i)) for i in (1, 2, 3)]
                    return [(r.result.session_id, r.result.sequence)
                            async for r in loc.StreamLocalize(iter(requests), metadata=_metadata(name))]

                streams = [asyncio.create_task(stream(n)) for n in ("fleet-a", "fleet-b", "ops", "fleet-a")]
                while echo.entered.count("StreamLocalize") < len(streams):  # every stream is in its handler
                    await asyncio.sleep(0.01)
                unary = {n: (await loc.Localize(lpb.LocalizeRequest(), metadata=_metadata(n))).results[0].session_id
                         for n in ("fleet-b", "ops", "fleet-a")}
                echo.overlap.set()
                answers = await asyncio.gather(*streams)
                chunks = [rpb.UploadModelRequest(chunk=b"x" * 10) for _ in range(3)]
                uploaded = (await reg.UploadModel(iter(chunks), metadata=_metadata("ops"))).model.name
        finally:
            await server.stop(0)
        assert unary == {"fleet-b": "fleet-b", "ops": "ops", "fleet-a": "fleet-a"}
        assert answers == [[(n, 1), (n, 2), (n, 3)] for n in ("fleet-a", "fleet-b", "ops", "fleet-a")]
        assert uploaded == "ops"
        assert rejected == []

    asyncio.run(main())


@pytest.mark.parametrize("key, code", [(None, grpc.StatusCode.UNAUTHENTICATED),
                                       ("wrong", grpc.StatusCode.UNAUTHENTICATED),
                                       ("key-a", grpc.StatusCode.PERMISSION_DENIED)])
def test_a_key_without_the_scope_is_refused_before_the_servicer_or_the_body(key, code):
    """The client holds back everything after the first message until the call has ended: an answer
    that came at all (and not after the 30 s wait) came from the metadata alone."""

    async def main():
        echo = _Echo()
        server, target, rejected = await _serve(echo)
        ended = asyncio.Event()

        async def body():
            yield rpb.UploadModelRequest(metadata=rpb.UploadModelMetadata())
            await ended.wait()
            yield rpb.UploadModelRequest(chunk=b"x")

        try:
            async with grpc.aio.insecure_channel(target) as channel:
                reg = rgrpc.ModelRegistryStub(channel)
                with pytest.raises(grpc.aio.AioRpcError) as err:
                    await asyncio.wait_for(reg.UploadModel(body(), metadata=(("authorization", f"Bearer {key}"),)
                                                           if key else ()), 30)
                ended.set()
                with pytest.raises(grpc.aio.AioRpcError) as unary_err:
                    await reg.DeleteModel(rpb.DeleteModelRequest(ref="west@1"),
                                          metadata=(("authorization", f"Bearer {key}"),) if key else ())
        finally:
            await server.stop(0)
        assert err.value.code() == code and unary_err.value.code() == code
        assert echo.entered == []
        assert rejected == [("UploadModel", code.name), ("DeleteModel", code.name)]

    asyncio.run(main())
