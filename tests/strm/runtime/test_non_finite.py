"""strm.runtime with graphs that give NaN or infinity on some frames: the frame fails with
ModelOutputNotFinite (naming the model and the stage) and the stream's state keeps nothing of it.
The service's answers for the same cases: tests/service/test_limits.py."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from service_support import WEST, bright, drive_frames, make_bundle, poison_encoder
from strm.bundle.errors import ModelOutputNotFinite
from strm.runtime import Runtime, StreamLocalizer
from strm.runtime.stream import checked_gmp_images, gmp_images

NORM = (47.99, 10.99, 48.03, 11.05)


def poison_decoder(bundle: Path) -> Path:
    """A decoder whose every GMP is NaN."""
    import onnx
    from onnx import helper, numpy_helper

    path = bundle / "decoder.onnx"
    model = onnx.load(path)
    for node in model.graph.node:
        node.output[:] = ["gmp_raw" if o == "gmp" else o for o in node.output]
    model.graph.initializer.append(numpy_helper.from_array(np.array(np.nan, np.float32), "nan"))
    model.graph.node.append(helper.make_node("Add", ["gmp_raw", "nan"], ["gmp"]))
    onnx.save(model, path)
    manifest = json.loads((bundle / "manifest.json").read_text())
    manifest["files"]["decoder.onnx"] = hashlib.sha256(path.read_bytes()).hexdigest()
    (bundle / "manifest.json").write_text(json.dumps(manifest, indent=2))
    return bundle


@pytest.fixture(scope="module")
def bundles(tmp_path_factory):
    root = tmp_path_factory.mktemp("non-finite")
    return {"nan": poison_encoder(make_bundle(root / "nan", "nanenc", NORM, WEST, seed=3), float("nan")),
            "huge": poison_encoder(make_bundle(root / "huge", "hugehead", NORM, WEST, seed=3), 3e38),
            "gmp": poison_decoder(make_bundle(root / "gmp", "nangmp", NORM, WEST, seed=3))}


@pytest.mark.parametrize("kind, stage", [("nan", "encoder"), ("huge", "head")])
def test_a_non_finite_frame_raises_naming_the_model_and_the_stream_goes_on(bundles, kind, stage):
    localizer = StreamLocalizer(Runtime(bundles[kind]))
    frames = drive_frames(8, seed=4)
    for i in range(3):
        assert np.isfinite(localizer.push_frame(float(i), frames[i]).lat)
    kept = len(localizer.buffer)
    with pytest.raises(ModelOutputNotFinite) as err:
        localizer.push_frame(3.0, bright(frames[3]))
    assert err.value.model.endswith("@1") and err.value.stage == stage and stage in str(err.value)
    if stage == "encoder":  # the NaN never entered the buffer: the next frame localises again
        assert len(localizer.buffer) == kept
        assert np.isfinite(localizer.push_frame(4.0, frames[4]).lat)


def test_a_decoder_that_gives_nan_fails_each_gmp_alone(bundles):
    runtime = Runtime(bundles["gmp"])
    localizer = StreamLocalizer(runtime)
    fixes = [localizer.push_frame(float(i), f) for i, f in enumerate(drive_frames(3, seed=4))]
    images = checked_gmp_images(runtime, fixes)
    assert all(isinstance(img, ModelOutputNotFinite) and img.stage == "decoder (GMP)" for img in images)
    with pytest.raises(ModelOutputNotFinite):
        gmp_images(runtime, fixes)
    sound = Runtime(make_bundle(bundles["gmp"].parent / "sound", "sound", NORM, WEST, seed=3))
    ok = checked_gmp_images(sound, fixes)
    assert all(img.dtype == np.uint8 and img.shape == (32, 32, 3) for img in ok)
