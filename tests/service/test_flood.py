"""One key floods a real `strm serve` with small JPEGs that decode to 4096x3072 (the costliest frame
the limits admit), over several gRPC streams; another key's lock-step stream is served all the while:
every one of its frames answered OK within its deadline, and the flooding key still gets answers.
(The latency figures are bench/tenant_flood.py's; a test asserts no timing.)"""

from __future__ import annotations

import queue
import threading

import grpc
import httpx
import numpy as np
import pytest

from service_support import CLIENT, OTHER, WEST, drive_frames, frame_msg, jpeg, make_bundle
from strm_protos import localizer_pb2 as lpb
from strm_protos import localizer_pb2_grpc as lgrpc

pytestmark = pytest.mark.e2e  # a live server

NORM = (47.99, 10.99, 48.03, 11.05)


def _stream(target: str, metadata, frames, n: int, inflight: int = 1, stop: threading.Event | None = None) -> list[int]:
    """n frames over one stream (or until `stop`), `inflight` at a time: each answer's status code."""
    requests: queue.Queue = queue.Queue()
    requests.put(lpb.StreamLocalizeRequest(open=lpb.SessionOpen(model="west")))
    codes: list[int] = []
    with grpc.insecure_channel(target) as channel:
        answers = lgrpc.LocalizerStub(channel).StreamLocalize(iter(requests.get, None), metadata=metadata, timeout=300)
        sent = 0
        for _ in range(min(inflight, n)):
            sent += 1
            requests.put(lpb.StreamLocalizeRequest(frame=frame_msg(frames[sent % len(frames)], float(sent), sent)))
        for answer in answers:
            codes.append(answer.result.status.code)
            if len(codes) == n or (stop is not None and stop.is_set()):
                break
            if sent < n:
                sent += 1
                requests.put(lpb.StreamLocalizeRequest(frame=frame_msg(frames[sent % len(frames)], float(sent), sent)))
        requests.put(None)
    return codes


def test_a_key_flooding_costly_frames_does_not_hold_up_another_keys_stream(tmp_path, start_server):
    from model_registry import Registry

    reg = Registry(tmp_path / "registry")
    reg.upload(make_bundle(tmp_path / "west", "west", NORM, WEST, seed=8))
    reg.close()
    srv = start_server(tmp_path, env={"STRM_FRAME_DEADLINE_MS": "3000"})
    big = [jpeg(np.full((3072, 4096, 3), 90 + i, np.uint8)) for i in range(2)]  # ~200 KB, 12.6 Mpx each
    stop = threading.Event()
    flooded: list[list[int]] = []
    floods = [threading.Thread(target=lambda: flooded.append(_stream(srv.grpc_target, OTHER, big, 10_000, 8, stop)))
              for _ in range(4)]
    for t in floods:
        t.start()
    try:
        served = _stream(srv.grpc_target, CLIENT, [jpeg(f) for f in drive_frames(6, seed=2)], 30)
    finally:
        stop.set()
        for t in floods:
            t.join(120)
    assert served == [0] * 30  # every frame OK: none past its deadline, none refused
    assert sum(c == 0 for codes in flooded for c in codes) > 0  # the flood was served too, at its own pace
    # ... and paced while the other key streamed (shared_duty): its slots rested between its frames
    paced = [line for line in httpx.get(f"{srv.rest}/metrics", timeout=30).text.splitlines()
             if line.startswith("strm_paced_seconds_total")]
    assert paced and float(paced[0].split()[-1]) > 0
