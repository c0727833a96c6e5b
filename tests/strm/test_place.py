"""The place descriptor: trained on other days' frames of the same place, exported as place.onnx,
carried by a bundle whose latent map looks frames up by it, and checked at upload."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from strm.data.dataset import open_dataset
from strm.models.place import PlaceConfig, PlaceFrames, describe, load_place, pairs, train_place


@pytest.fixture(scope="module")
def place_run(tracked, tmp_path_factory):
    _, data, _ = tracked
    out = tmp_path_factory.mktemp("place") / "run"
    cfg = PlaceConfig(batch=16, epochs=3, steps_per_epoch=6, patience=3)
    summary = train_place(data, out, ["drive_000", "drive_001"], ["drive_002"], cfg, max_minutes=5, progress=lambda _: None)
    return data, out, summary


def test_positives_are_other_days_at_the_same_place(tracked):
    _, data, _ = tracked
    with open_dataset(data) as ds:
        frames = PlaceFrames.of(ds, ds.drives)
        found = pairs(frames, 5.0, 30.0)
    with_pair = [i for i, p in enumerate(found) if len(p)]
    assert len(with_pair) > 50
    for i in with_pair[:200]:
        for j in found[i]:
            assert frames.drive[j] != frames.drive[i]
            assert np.hypot(*(frames.xy[j] - frames.xy[i])) <= 5.0
            assert abs((frames.heading[j] - frames.heading[i] + 180) % 360 - 180) <= 30.0


def test_training_keeps_the_best_validation_recall_and_exports_the_same_descriptor(place_run, tmp_path):
    import onnxruntime as ort
    import torch

    from strm.models.place import export_place

    data, out, summary = place_run
    assert (out / "place.pt").is_file() and (out / "metrics.jsonl").is_file()
    history = [float(line.split('"val_recall_at_1": ')[1].split(",")[0]) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert summary["val_recall_at_1"] == pytest.approx(max(history), abs=1e-4) and 0.0 <= summary["val_recall_at_1"] <= 1.0
    net = load_place(out)
    path = export_place(out, tmp_path / "place.onnx")
    with open_dataset(data) as ds:
        idx = np.arange(8)
        want = describe(net, ds, idx)
        fpp = ds.fpp(idx).astype(np.float32).transpose(0, 3, 1, 2) / 255.0
    got = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(None, {"fpp": fpp})[0]
    assert got.shape == (8, net.cfg.dim)
    assert np.allclose(np.linalg.norm(got, axis=1), 1.0, atol=1e-5)
    assert np.allclose(got, want, atol=1e-4)
    assert torch.is_tensor(net(torch.from_numpy(fpp)))


def test_a_bundle_looks_frames_up_by_its_place_descriptor_and_passes_the_upload_gate(place_run, tracked, tmp_path):
    from model_registry import Registry
    from strm.bundle.manifest import read_manifest
    from strm.export.map_builder import add_latent_map
    from strm.export.onnx_export import attach_place
    from strm.runtime import Runtime

    data, out, _ = place_run
    _, _, tracked_bundle = tracked
    bundle = tmp_path / "b"
    shutil.copytree(tracked_bundle, bundle)
    attach_place(bundle, out)
    spec = add_latent_map(bundle, data, exclude_drives=["drive_002"], descriptor="place")
    assert spec.descriptor == "place" and read_manifest(bundle).place.dim == spec_dim(out)
    rt = Runtime(bundle)
    with open_dataset(data) as ds:
        pixels = rt.preprocess(ds.fpp(np.arange(4)))
    q = rt.descriptors("place", rt.encode(pixels), pixels)
    assert q.shape == (4, spec_dim(out)) and np.allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-5)
    reg = Registry(tmp_path / "registry", durable=False)
    try:
        rec = reg.upload(bundle)
        assert rec.manifest.place is not None and rec.manifest.latent_map.descriptor == "place"
    finally:
        reg.close()


def spec_dim(run) -> int:
    cfg = load_place(run).cfg
    return cfg.out_channels * cfg.out_rows
