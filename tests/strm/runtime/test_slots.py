"""Slots-mode heads (issue 17): the streamed step equals a full recompute, the training windows are
the runtime's, the session state is the slots and survives a resume exactly."""

from __future__ import annotations

import numpy as np
import pytest

from strm.data.sampler import slot_window
from strm.export.testing import make_tiny_bundle
from strm.runtime import Runtime
from strm.runtime.slots import SlotBuffer, StepCaches
from strm.runtime.stream import StreamLocalizer, build_ahead, fixes_for_windows, new_buffer

INTERVAL = 2.0  # the tiny config's frame_interval_s is 10 s; the bundles below use 2 s


@pytest.fixture(scope="module", params=["transformer", "rnn"])
def runtime(request, tmp_path_factory):
    out = tmp_path_factory.mktemp(f"slots-{request.param}")
    bundle = make_tiny_bundle(out / "b", window_mode="slots", arch=request.param, frame_interval_s=INTERVAL, seed=3)
    return Runtime(bundle)


def _stream_times(rng: np.random.Generator, n: int = 240) -> np.ndarray:
    """~5 fps with jitter, dropped stretches, and some frames delivered late (out of order)."""
    t = np.cumsum(rng.uniform(0.12, 0.28, n)) + 100.0
    keep = np.ones(n, bool)
    keep[60:75] = False  # a dropped stretch of about 3 s (more than one interval)
    keep[rng.choice(n, 20, replace=False)] = False
    t = t[keep]
    order = np.arange(len(t))
    for i in rng.choice(len(t) - 3, 12, replace=False):  # swap neighbours: late frames
        order[i], order[i + 1] = order[i + 1], order[i]
    return t[order]


def test_the_streamed_step_equals_a_full_recompute(runtime):
    rng = np.random.default_rng(0)
    times = _stream_times(rng)
    mus = rng.normal(size=(len(times), runtime.latent_dim)).astype(np.float32)
    sl = StreamLocalizer(runtime, latent_map=None, tracker=None)
    assert isinstance(sl.buffer, SlotBuffer)
    prefixes = 0
    cells = set()
    worst = 0.0
    for t, mu in zip(times, mus):
        before = sl.buffer.cache
        fix = sl.push_mu(float(t), mu)
        window = sl.buffer.window_at(float(t))
        prefixes += sl.buffer.cache is not before and sl.buffer.cache is not None
        cells.add(sl.buffer.cell(float(t)))
        full = runtime.head(window.mu[None], window.offsets[None])
        worst = max(worst, float(np.abs(np.asarray(fix.norm) - full.coords[0, -1]).max()))
        assert fix.fill == window.fill
    assert worst <= 1e-5
    assert len(cells) >= 20  # many slot boundaries crossed
    assert prefixes <= len(cells) + 16  # a prefix per cell, plus rebuilds after late frames: not one per frame
    assert prefixes < len(times) / 3


def _counting(monkeypatch, runtime, *names):
    """Count the calls of these Runtime methods (on this instance)."""
    calls = dict.fromkeys(names, 0)
    for name in names:
        method = getattr(runtime, name)

        def counted(*args, _name=name, _method=method, **kwargs):
            calls[_name] += 1
            return _method(*args, **kwargs)

        monkeypatch.setattr(runtime, name, counted)
    return calls


def test_a_prefix_built_ahead_turns_the_crossing_into_one_step_and_moves_no_fix(runtime, monkeypatch):
    rng = np.random.default_rng(5)
    times = _stream_times(rng)
    mus = rng.normal(size=(len(times), runtime.latent_dim)).astype(np.float32)
    plain, ahead = (StreamLocalizer(runtime, latent_map=None, tracker=None) for _ in range(2))
    calls = _counting(monkeypatch, runtime, "prefix", "extend")
    worst, crossings, built = 0.0, 0, 0
    for k, (t, mu) in enumerate(zip(times, mus)):
        want = plain.push_mu(float(t), mu)
        before = dict(calls)
        fix = ahead.push_mu(float(t), mu)
        window = ahead.buffer.window_at(float(t))
        full = runtime.head(window.mu[None], window.offsets[None])
        worst = max(worst, float(np.abs(np.asarray(fix.norm) - full.coords[0, -1]).max()),
                    float(np.abs(np.asarray(fix.norm) - np.asarray(want.norm)).max()))
        crossings += calls["extend"] - before["extend"]
        if k % 3:  # idle time after two frames in three
            built += build_ahead(runtime, ahead.buffer)
            assert not build_ahead(runtime, ahead.buffer), "built twice for the same slots"
    assert worst <= 1e-5
    cells = len({ahead.buffer.cell(float(t)) for t in times})
    assert crossings >= cells / 2, (crossings, cells)  # most crossings: one step call for the new slot
    assert built >= crossings / 2  # (a warming window's cache is its next one's ahead: nothing to build)
    # the late frames and the dropped stretch still rebuild prefixes in full, and are still exact (above)
    assert calls["prefix"] > 0


def test_a_step_without_token_cache_streams_as_before_and_builds_nothing_ahead(tmp_path):
    import onnx

    from model_registry.validate import UploadLimits, inspect_staged
    from strm.bundle.manifest import read_manifest, sha256_file, write_manifest

    bundle = make_tiny_bundle(tmp_path / "old", window_mode="slots", frame_interval_s=INTERVAL)
    model = onnx.load(str(bundle / "step.onnx"))  # as exported before step.onnx said what its token adds
    kept = [o for o in model.graph.output if o.name != "token_cache"]
    del model.graph.output[:]
    model.graph.output.extend(kept)
    onnx.save(model, str(bundle / "step.onnx"))
    m = read_manifest(bundle)
    write_manifest(bundle, m.model_copy(update={"step_token_cache": False,
                                                "files": {**m.files, "step.onnx": sha256_file(bundle / "step.onnx")}}))
    assert inspect_staged(bundle, UploadLimits()).reasons == []
    rt = Runtime(bundle)
    assert not rt.extends_cache
    sl = StreamLocalizer(rt, latent_map=None, tracker=None)
    rng = np.random.default_rng(6)
    for t in 100.0 + 0.3 * np.arange(40):
        window_fix = sl.push_mu(float(t), rng.normal(size=rt.latent_dim).astype(np.float32))
        assert not build_ahead(rt, sl.buffer) and sl.buffer.ahead is None
        assert np.isfinite(window_fix.lat)
    # and a manifest that claims a token_cache the step does not output is refused
    write_manifest(bundle, m.model_copy(update={"files": {**m.files, "step.onnx": sha256_file(bundle / "step.onnx")}}))
    reasons = inspect_staged(bundle, UploadLimits()).reasons
    assert any("step.onnx" in r and "token_cache" in r for r in reasons), reasons


def test_batched_windows_of_many_streams_equal_one_at_a_time(runtime):
    rng = np.random.default_rng(1)
    streams = [(_stream_times(rng, 80), rng.normal(size=(80, runtime.latent_dim)).astype(np.float32)) for _ in range(4)]
    alone = [[StreamLocalizer(runtime, latent_map=None, tracker=None)] for _ in streams]
    batched = [new_buffer(runtime) for _ in streams]
    for k in range(min(len(ts) for ts, _ in streams)):
        windows, times, buffers, want = [], [], [], []
        for s, ((ts, mus), (sl,)) in enumerate(zip(streams, alone)):
            want.append(sl.push_mu(float(ts[k]), mus[k]))
            batched[s].add(float(ts[k]), mus[k])
            windows.append(batched[s].window_at(float(ts[k])))
            times.append(float(ts[k]))
            buffers.append(batched[s])
        got = fixes_for_windows(runtime, times, windows, latent_map=None, tracker=None, buffers=buffers)
        for g, w in zip(got, want):
            assert np.allclose(g.norm, w.norm, atol=1e-6) and g.fill == w.fill


def test_a_workers_kept_cache_stack_gives_each_stream_its_own_fix_whatever_the_batch(runtime):
    """Batches of a changing make-up through one StepCaches: the same streams in another order,
    streams whose prefix changed, a stream left out or come back, two frames of one stream."""
    rng = np.random.default_rng(4)
    n = 6
    streams = [(np.sort(_stream_times(rng, 120)), rng.normal(size=(120, runtime.latent_dim)).astype(np.float32))
               for _ in range(n)]
    alone = [StreamLocalizer(runtime, latent_map=None, tracker=None) for _ in streams]
    batched = [new_buffer(runtime) for _ in streams]
    step_caches = StepCaches(runtime.cache_batch_axis)
    nxt = [0] * n
    for round_ in range(90):
        members = list(rng.permutation(n)) if round_ % 3 else list(rng.choice(n, rng.integers(1, n), replace=False))
        if round_ % 7 == 0:
            members.append(members[0])  # two frames of one stream in one batch
        windows, times, buffers, want = [], [], [], []
        for s in members:
            k = nxt[s]
            nxt[s] += 1
            ts, mus = streams[s]
            t = float(ts[k])
            want.append(alone[s].push_mu(t, mus[k]))
            batched[s].add(t, mus[k])
            windows.append(batched[s].window_at(t))
            times.append(t)
            buffers.append(batched[s])
        got = fixes_for_windows(runtime, times, windows, latent_map=None, tracker=None, buffers=buffers,
                                step_caches=step_caches)
        for g, w in zip(got, want):
            assert np.allclose(g.norm, w.norm, atol=1e-6) and g.fill == w.fill
            assert np.allclose(g.latent, w.latent, atol=1e-5)


def test_a_kept_cache_stack_is_reused_in_any_order_and_only_changed_rows_are_written():
    caches = [np.full((2, 1, 3), float(i), np.float32) for i in range(4)]
    step_caches = StepCaches(axis=1)
    first, rows = step_caches.stack(caches)
    assert rows == [0, 1, 2, 3] and first[0, :, 0].tolist() == [0, 1, 2, 3]
    again, rows = step_caches.stack([caches[2], caches[0], caches[3], caches[1]])
    assert again is first and rows == [2, 0, 3, 1]
    changed = np.full((2, 1, 3), 9.0, np.float32)  # stream 1's prefix after its grid advanced
    again, rows = step_caches.stack([caches[0], changed, caches[2], caches[3]])
    assert again is first and rows == [0, 1, 2, 3] and first[:, 1].tolist() == changed[:, 0].tolist()
    twice, rows = step_caches.stack([caches[0], caches[0], caches[2], caches[3]])
    assert twice is not first and twice[0, :, 0].tolist() == [0, 0, 2, 3]
    fewer, rows = step_caches.stack(caches[:3])
    assert fewer is not first and fewer[0, :, 0].tolist() == [0, 1, 2] and rows == [0, 1, 2]


def test_training_windows_follow_the_runtime_rule(runtime):
    """strm.data.sampler.slot_window picks the frames and offsets the SlotBuffer gives a stream."""
    rng = np.random.default_rng(2)
    t = np.cumsum(rng.uniform(0.8, 1.2, 200))  # ~1 fps, in order (as a dataset stores a drive)
    mus = np.arange(len(t))[:, None].repeat(runtime.latent_dim, 1).astype(np.float32)  # row i = frame i
    buf = SlotBuffer(runtime.seq_len, INTERVAL, runtime.latent_dim, dtype="float32")
    checked = 0
    for i, ti in enumerate(t):
        buf.add(float(ti), mus[i])
        window = buf.window_at(float(ti))
        if window.fill < runtime.seq_len:
            continue
        delta = ti - buf.grid(buf.cell(float(ti)))
        found = slot_window(t, 0, i, runtime.seq_len, INTERVAL, delta, buf.tolerance_s)
        assert found is not None
        indices, offsets = found
        assert indices.tolist() == window.mu[:, 0].astype(int).tolist()
        assert np.allclose(offsets, window.offsets, atol=1e-6)
        checked += 1
    assert checked > 100


def test_the_session_state_is_the_slots_and_a_resume_is_exact(runtime):
    rng = np.random.default_rng(3)
    times = _stream_times(rng, 120)
    mus = rng.normal(size=(len(times), runtime.latent_dim)).astype(np.float32)
    live = StreamLocalizer(runtime, latent_map=None, tracker=None)
    moved = StreamLocalizer(runtime, latent_map=None, tracker=None)
    for k, (t, mu) in enumerate(zip(times, mus)):
        a = live.push_mu(float(t), mu)
        if k % 17 == 5:  # the stream moves to another replica: only the bytes go with it, no cache
            blob = moved.buffer.to_bytes()
            moved.buffer = SlotBuffer.from_bytes(blob)
            assert moved.buffer.cache is None
            assert len(blob) <= moved.buffer.max_nbytes + 400
        b = moved.push_mu(float(t), mu)
        assert a.norm == b.norm and a.fill == b.fill


def test_paper_size_slots_fit_in_64_kb():
    buf = SlotBuffer(24, 10.0, 1000)
    for i in range(300):
        buf.add(100.0 + 0.1 * i * 7, np.ones(1000, np.float32))  # 0.7 s apart, 21 s: all slots filled
    assert len(buf.to_bytes()) <= buf.max_nbytes + 400 <= 64 * 1024


def test_a_bundle_without_step_graphs_keeps_working(tmp_path):
    sliding = Runtime(make_tiny_bundle(tmp_path / "sliding"))
    assert not sliding.slots and set(sliding.manifest.files) == {"encoder.onnx", "head.onnx", "decoder.onnx"}
    sl = StreamLocalizer(sliding, latent_map=None, tracker=None)
    fix = sl.push_mu(1.0, np.zeros(sliding.latent_dim, np.float32))
    assert np.isfinite(fix.lat) and type(sl.buffer).__name__ == "WindowBuffer"


def test_upload_validation_checks_that_prefix_and_step_agree_with_the_head(tmp_path):
    import onnx

    from model_registry.validate import UploadLimits, inspect_staged

    bundle = make_tiny_bundle(tmp_path / "ok", window_mode="slots", frame_interval_s=INTERVAL)
    assert inspect_staged(bundle, UploadLimits()).reasons == []
    # A step graph from another model: right shapes, finite, but it does not continue this head's prefix.
    other = make_tiny_bundle(tmp_path / "other", window_mode="slots", frame_interval_s=INTERVAL, seed=9)
    model = onnx.load(str(other / "step.onnx"))
    onnx.save(model, str(bundle / "step.onnx"))
    from strm.bundle.manifest import read_manifest, sha256_file, write_manifest

    m = read_manifest(bundle)
    write_manifest(bundle, m.model_copy(update={"files": {**m.files, "step.onnx": sha256_file(bundle / "step.onnx")}}))
    reasons = inspect_staged(bundle, UploadLimits()).reasons
    assert any("disagree with head.onnx" in r for r in reasons), reasons
    assert any("token_cache disagrees with prefix.onnx" in r for r in reasons), reasons


def test_a_stream_keeps_the_buffer_it_is_given_and_float16_slots_move_fixes_by_far_less_than_a_centimetre(runtime):
    rng = np.random.default_rng(4)
    times = _stream_times(rng, 120)
    mus = rng.normal(size=(len(times), runtime.latent_dim)).astype(np.float32)
    fixes = {}
    for dtype in ("float16", "float32"):
        given = SlotBuffer(runtime.seq_len, INTERVAL, runtime.latent_dim, dtype=dtype)
        sl = StreamLocalizer(runtime, buffer=given, latent_map=None, tracker=None)
        assert sl.buffer is given  # an empty buffer is falsy: it must not be swapped for a default one
        fixes[dtype] = np.array([sl.push_mu(float(t), mu).norm for t, mu in zip(times, mus)])
    diff = np.abs(fixes["float16"] - fixes["float32"])
    assert 0 < diff.max() < 1e-3  # normalised units: the tiny bundle's box is ~1 km, so < 1 m; the real check is bench


@pytest.mark.service  # the localization core in-process
def test_the_service_serves_a_slots_bundle_as_the_runtime_streams_it_across_a_resume(tmp_path):
    """Micro-batched sessions on the core (each batch's prefix rebuilds and steps together), a resume
    from the stored state halfway: the fixes equal one StreamLocalizer per stream, frame by frame."""
    import asyncio

    import cv2

    from model_registry import Registry
    from service.auth import LOCALIZE, Principal
    from service.core import LocalizationCore
    from service.frames import FrameIn, SessionSpec
    from service.registry_port import open_registry
    from service.settings import ServiceSettings
    from service_support import WEST, make_bundle
    from strm.bundle.testing import drive_frames, jpeg

    bundle = make_bundle(tmp_path / "west", "west", (47.99, 10.99, 48.03, 11.05), WEST, seed=52, window_mode="slots")
    reg = Registry(tmp_path / "registry")
    reg.upload(bundle)
    reg.close()
    settings = ServiceSettings(registry_root=tmp_path / "registry", allow_anonymous=True, max_batch=64, max_wait_ms=20)
    fleet = Principal("fleet", frozenset({LOCALIZE}))
    n_sessions, n_frames = 4, 24
    drives = [[jpeg(f) for f in drive_frames(n_frames, seed=70 + k)] for k in range(n_sessions)]
    times = [[100.0 + 0.3 * i + 0.07 * k for i in range(n_frames)] for k in range(n_sessions)]  # 1 s interval

    async def run():
        core = LocalizationCore(settings, lambda cb: open_registry(settings, cb))
        core.load()
        outs = [[None] * n_frames for _ in range(n_sessions)]
        try:
            atts = [await core.open(SessionSpec(prior=(48.01, 11.01, 0.0)), principal=fleet) for _ in range(n_sessions)]
            for lo, hi in ((0, n_frames // 2), (n_frames // 2, n_frames)):
                futs = [[core.submit(att, FrameIn(drives[k][i], times[k][i], i + 1)) for i in range(lo, hi)]
                        for k, att in enumerate(atts)]
                for k, row in enumerate(futs):
                    for i, f in zip(range(lo, hi), row):
                        outs[k][i] = await f
                ids = [att.session_id for att in atts]
                for att in atts:
                    await core.close_attachment(att)
                atts = [await core.open(SessionSpec(), session_id=sid, principal=fleet) for sid in ids]  # resume
            state = await core.get_session(atts[0].session_id, principal=fleet)
            for att in atts:
                await core.close_attachment(att)
            return outs, state
        finally:
            await core.close()

    outs, state = asyncio.run(run())
    # both stores keep the bytes: what a resume gets, on this replica or another, is the slots alone
    assert isinstance(state.buffer, SlotBuffer) and state.buffer.cache is None and len(state.buffer) > 0
    rt = Runtime(bundle)
    for k in range(n_sessions):
        sl = StreamLocalizer(rt)
        for i in range(n_frames):
            rgb = cv2.cvtColor(cv2.imdecode(np.frombuffer(drives[k][i], np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
            want, got = sl.push_frame(times[k][i], rgb), outs[k][i]
            assert got.error is None, got.error
            assert np.allclose([got.fix.lat, got.fix.lon], [want.lat, want.lon], atol=1e-9) and got.fill == want.fill


def test_the_step_takes_the_cache_entries_the_manifest_declares(tmp_path):
    from model_registry.validate import UploadLimits, inspect_staged
    from strm.bundle.manifest import read_manifest, write_manifest

    bundle = make_tiny_bundle(tmp_path / "b", window_mode="slots", frame_interval_s=INTERVAL)
    m = read_manifest(bundle)
    rt = Runtime(bundle)
    slots = np.zeros((1, rt.seq_len - 1, rt.latent_dim), np.float32)
    cache = rt.prefix(slots, np.zeros(slots.shape[:2], np.float32))
    assert len(cache) == m.cache_entries == 2 * m.config["n_layer"]
    with pytest.raises(ValueError, match="entries"):
        rt.step(slots[:, 0], np.zeros(1, np.float32), cache[:-1])
    write_manifest(bundle, m.model_copy(update={"cache_entries": m.cache_entries + 2}))
    reasons = inspect_staged(bundle, UploadLimits()).reasons
    assert any("step.onnx" in r and "cache_" in r for r in reasons), reasons


@pytest.mark.service  # the localization core in-process
def test_an_idle_worker_builds_a_lone_streams_next_prefix_ahead_and_the_fixes_stay_the_runtimes(tmp_path, monkeypatch):
    """A lock-step stream leaves its worker idle between frames: the worker builds the next cell's prefix
    then (service.ahead), the crossing frames extend it by one slot, and the fixes are the runtime's."""
    import asyncio

    import cv2

    from model_registry import Registry
    from service.auth import LOCALIZE, Principal
    from service.core import LocalizationCore
    from service.frames import FrameIn, SessionSpec
    from service.registry_port import open_registry
    from service.settings import ServiceSettings
    from service_support import WEST, make_bundle
    from strm.bundle.testing import drive_frames, jpeg

    bundle = make_bundle(tmp_path / "west", "west", (47.99, 10.99, 48.03, 11.05), WEST, seed=52, window_mode="slots")
    reg = Registry(tmp_path / "registry")
    reg.upload(bundle)
    reg.close()
    extended = []
    original = Runtime.extend
    monkeypatch.setattr(Runtime, "extend", lambda self, *a: extended.append(len(a[0])) or original(self, *a))
    prefixed = []  # the slots of each prefix call
    original_prefix = Runtime.prefix
    monkeypatch.setattr(Runtime, "prefix", lambda self, mu, o: prefixed.append(mu.shape[1]) or original_prefix(self, mu, o))
    settings = ServiceSettings(registry_root=tmp_path / "registry", allow_anonymous=True, inference_workers=1)
    n_frames = 40
    frames = [jpeg(f) for f in drive_frames(n_frames, seed=71)]
    times = [100.0 + 0.3 * i for i in range(n_frames)]  # the bundle's interval is 1 s: a crossing every 3-4 frames

    async def run():
        core = LocalizationCore(settings, lambda cb: open_registry(settings, cb))
        core.load()
        try:
            att = await core.open(SessionSpec(prior=(48.01, 11.01, 0.0)), principal=Principal("fleet", frozenset({LOCALIZE})))
            outs = []
            for i in range(n_frames):
                outs.append(await core.submit(att, FrameIn(frames[i], times[i], i + 1)))
                await asyncio.sleep(0.02)  # the client's think time: the worker is idle
            assert att.state.buffer.ahead is not None
            await core.close_attachment(att)
            assert att.state.buffer.ahead is None, "a closed stream keeps its prefix built ahead"
            return outs
        finally:
            await core.close()

    outs = asyncio.run(run())
    served_prefixes, served_extends = list(prefixed), list(extended)
    rt = Runtime(bundle)
    sl = StreamLocalizer(rt)
    for i in range(n_frames):
        rgb = cv2.cvtColor(cv2.imdecode(np.frombuffer(frames[i], np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        want, got = sl.push_frame(times[i], rgb), outs[i]
        assert got.error is None, got.error
        assert np.allclose([got.fix.lat, got.fix.lon], [want.lat, want.lon], atol=1e-7) and got.fill == want.fill
    cells = len({sl.buffer.cell(t) for t in times})
    # the crossings extended the prefixes built ahead, at batch one
    assert len(served_extends) >= cells - 2 and set(served_extends) == {1}, served_extends
    # no crossing rebuilt its prefix over every slot: each prefix call after the registry's warm-up of the
    # model (on the first frame) was one built ahead, without the oldest slot
    assert served_prefixes[0] == rt.seq_len - 1 and max(served_prefixes[1:]) < rt.seq_len - 1, served_prefixes
