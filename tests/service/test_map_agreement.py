"""A latent map whose radius reads a session's earlier fixes (whether consecutive fixes agree, or how
far they stray from a steady course): the service measures each frame's jump and wobble from the
session's served fixes, across batches as within one, as a lone stream."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from service.auth import LOCALIZE, Principal
from service.core import LocalizationCore
from service.frames import FrameIn, SessionSpec
from service.registry_port import open_registry
from service.settings import ServiceSettings
from service_support import WEST, make_bundle, png
from strm.bundle.manifest import MapSettings
from strm.export.map_builder import attach_latent_map
from strm.runtime import Runtime, StreamLocalizer
from strm.runtime.latent_map import RADIUS_FLOOR_M, LatentMap

pytestmark = pytest.mark.service  # the localization core in-process

FLEET = Principal("fleet", frozenset({LOCALIZE}))
NORM = (47.99, 10.99, 48.03, 11.05)
PRIOR = (48.01, 11.01, 0.0)
M_PER_DEG_LAT = 111_200.0
# Mapped frames: five a metre apart along a street, and one on a look-alike street 300 m away.
ALONG_M = np.array([0.0, 1.0, 2.0, 3.0, 4.0, 300.0])
# Each session's frames (mapped frame shown, a second apart): A walks the street, B jumps to the
# look-alike street and back, C walks with a gap of four seconds (more than 3 frame intervals).
PLAN = {"A": [(10.0, 0), (11.0, 1), (12.0, 2), (13.0, 3), (14.0, 4)],
        "B": [(10.0, 1), (11.0, 2), (12.0, 5), (13.0, 3), (14.0, 4)],
        "C": [(10.0, 4), (11.0, 3), (15.0, 2), (16.0, 1), (17.0, 0)]}


RADIUS_MODELS = {"agreement": dict(agree_speed_mps=2.0, jump_radius_scale=6.0),
                 "course": dict(steady_radius_scale=2.0, steady_decay=0.5)}


@pytest.fixture(scope="module", params=sorted(RADIUS_MODELS))
def mapped(tmp_path_factory, request):
    from model_registry import Registry

    work = tmp_path_factory.mktemp(request.param)
    bundle = make_bundle(work / "west", "west", NORM, WEST, seed=51)
    rt = Runtime(bundle)
    assert rt.frame_interval_s == 1.0
    frames = list(np.random.default_rng(3).integers(0, 256, (len(ALONG_M), 48, 64, 3), dtype=np.uint8))
    lat, lon = 48.01 + ALONG_M / M_PER_DEG_LAT, np.full(len(ALONG_M), 11.01)
    attach_latent_map(bundle, LatentMap(rt.encode_frames(frames), lat, lon,
                                        MapSettings(k=1, min_gate_m=200_000.0, radius_scale=1.5,
                                                    **RADIUS_MODELS[request.param])))
    reg = Registry(work / "registry")
    reg.upload(bundle)
    reg.close()
    return work / "registry", bundle, frames, request.param


def test_sessions_batched_report_the_radii_of_their_stream_as_lone_streams(mapped):
    root, bundle, frames, model = mapped

    async def run():
        s = ServiceSettings(registry_root=root, allow_anonymous=True, max_batch=64, max_wait_ms=20)
        core = LocalizationCore(s, lambda cb: open_registry(s, cb))
        core.load()
        try:
            atts = {k: await core.open(SessionSpec(prior=PRIOR), principal=FLEET) for k in PLAN}
            outs = {k: [] for k in PLAN}
            # Two waves: the first two frames of every session, then the rest, each session's frames
            # sent at once (batched together); the second wave's first frames follow the session's last fix.
            for wave in (slice(0, 2), slice(2, 5)):
                futs = {k: [core.submit(atts[k], FrameIn(png(frames[j]), t, i))
                            for i, (t, j) in list(enumerate(PLAN[k]))[wave]] for k in PLAN}
                for k, row in futs.items():
                    outs[k] += [await f for f in row]
            for att in atts.values():
                await core.close_attachment(att)
            read = core.metrics.registry.get_sample_value
            return outs, read("strm_batch_size_sum"), read("strm_batch_size_count")
        finally:
            await core.close()

    outs, frames_total, batches = asyncio.run(run())
    assert frames_total == 15 and batches < frames_total  # frames really were batched
    rt = Runtime(bundle)
    scales = []
    for k, steps in PLAN.items():
        sl = StreamLocalizer(rt)
        want = [sl.push_frame(t, frames[j]) for t, j in steps]
        got = outs[k]
        assert all(o.error is None for o in got)
        assert np.allclose([[o.fix.lat, o.fix.lon, o.fix.h_acc_m] for o in got],
                           [[w.lat, w.lon, w.h_acc_m] for w in want], atol=1e-6, rtol=0)
        for w, (_, j) in zip(want, steps):
            spread = rt.latent_map.search(rt.encode_frames([frames[j]])[0], w.lat, w.lon, 200_000.0).spread_m
            scales.append(round(w.h_acc_m / np.hypot(spread, RADIUS_FLOOR_M), 6))
    if model == "agreement":  # what a lone stream is served: a first fix, a jump and the fix after a gap do not agree
        assert scales == [6.0, 1.5, 1.5, 1.5, 1.5] + [6.0, 1.5, 6.0, 6.0, 1.5] + [6.0, 1.5, 6.0, 1.5, 1.5]
    else:  # the first two fixes and those right after C's gap have no course yet; B's jump wobbles by hundreds of metres
        unknown = [0, 1, 5, 6, 10, 11, 12, 13]
        assert [scales[i] for i in unknown] == [1.5] * len(unknown)
        assert [o.fix.h_acc_m for o in outs["B"]][2] > 100.0 > 1.0 > outs["A"][4].fix.h_acc_m
