import json
import subprocess
import sys
import textwrap

import numpy as np
import onnx
import pytest
import torch

from strm.bundle.errors import BundleError
from strm.bundle.manifest import read_manifest
from strm.export.onnx_export import export_bundle
from strm.export.testing import tiny_config
from strm.models.model import STRM, STRMConfig
from strm.runtime import Runtime, StreamLocalizer

BBOX = (48.20, 16.36, 48.21, 16.38)


def _parity(model: STRM, bundle, seq_len: int, latent_dim: int, fpp_hw, batch: int = 3):
    rt = Runtime(bundle)
    rng = np.random.default_rng(1)
    fpp = rng.random((batch, 3, *fpp_hw), dtype=np.float32)
    with torch.no_grad():
        mu_t = model.encode(torch.from_numpy(fpp)).numpy()
    mu_o = rt.encode(fpp)
    np.testing.assert_allclose(mu_o, mu_t, atol=1e-4)
    for length in sorted({1, 2, seq_len}):  # window length is dynamic up to seq_len
        window = rng.standard_normal((batch, length, latent_dim), dtype=np.float32)
        with torch.no_grad():
            ref = model.run_head(torch.from_numpy(window))
        out = rt.head(window)
        assert np.abs(out.coords - ref.coords.numpy()).max() <= 1e-4
        assert np.abs(out.coord_logvar - ref.coord_logvar.numpy()).max() <= 1e-4
        np.testing.assert_allclose(out.latent, ref.latent.numpy(), atol=1e-4)
    if model.decoder is not None:
        latent = rng.standard_normal((batch, latent_dim), dtype=np.float32)
        with torch.no_grad():
            ref_gmp = model.decode(torch.from_numpy(latent)).numpy()
        assert np.abs(rt.decode(latent) - ref_gmp).max() <= 1e-3
    return rt


@pytest.mark.parametrize("arch,cell", [("transformer", "gru"), ("rnn", "gru"), ("rnn", "lstm")])
def test_onnx_parity_tiny(tmp_path, arch, cell):
    torch.manual_seed(0)
    cfg = tiny_config(arch=arch, rnn_cell=cell, norm_bbox=BBOX)
    model = STRM(cfg).eval()
    bundle = export_bundle(model, tmp_path / "b", name="tiny")
    _parity(model, bundle, cfg.seq_len, cfg.latent_dim, cfg.fpp_size)


@pytest.mark.slow  # the paper-size model exported
def test_onnx_parity_paper_size_transformer(tmp_path):
    torch.manual_seed(0)
    model = STRM(STRMConfig(norm_bbox=BBOX)).eval()
    bundle = export_bundle(model, tmp_path / "paper", name="paper")
    rt = _parity(model, bundle, 24, 1000, (128, 128), batch=2)
    assert rt.manifest.config["n_layer"] == 8


def test_bundle_manifest_describes_the_graphs(tmp_path):
    cfg = tiny_config(norm_bbox=BBOX, frame_interval_s=2.0)
    bundle = export_bundle(STRM(cfg), tmp_path / "b", name="campus", version=3, region_bbox=(48.201, 16.361, 48.209, 16.379))
    m = read_manifest(bundle)
    assert (m.name, m.version, m.arch, m.seq_len, m.frame_interval_s) == ("campus", 3, "transformer", 6, 2.0)
    assert m.norm_bbox.as_tuple() == BBOX and m.region_bbox.min_lat == 48.201
    assert (m.fpp.height, m.fpp.width, m.fpp.color_order, m.fpp.layout) == (32, 32, "RGB", "NCHW")
    assert m.fpp.scale == pytest.approx(1 / 255)
    assert set(m.files) == {"encoder.onnx", "head.onnx", "decoder.onnx"}
    for fname in m.files:
        onnx.checker.check_model(str(bundle / fname))
    head = onnx.load(str(bundle / "head.onnx"))
    dims = [d.dim_param or d.dim_value for d in head.graph.input[0].type.tensor_type.shape.dim]
    assert dims == ["batch", "window", cfg.latent_dim]
    # no temp directories left beside the bundle
    assert [p.name for p in tmp_path.iterdir()] == ["b"]


def test_no_recon_bundle_has_three_graphs_and_refuses_decode(tmp_path):
    bundle = export_bundle(STRM(tiny_config(norm_bbox=BBOX, with_recon=False)), tmp_path / "b")
    rt = Runtime(bundle)
    assert not rt.manifest.with_recon
    with pytest.raises(BundleError, match="without reconstruction"):
        rt.decode(np.zeros((1, rt.latent_dim), np.float32))
    assert rt.head(np.zeros((1, 2, rt.latent_dim), np.float32)).coords.shape == (1, 2, 2)


def test_runtime_refuses_a_tampered_graph(tmp_path):
    bundle = export_bundle(STRM(tiny_config(norm_bbox=BBOX)), tmp_path / "b")
    with open(bundle / "head.onnx", "r+b") as fh:
        fh.seek(100)
        fh.write(b"\x00\x01\x02")
    with pytest.raises(BundleError, match="sha256"):
        Runtime(bundle)


def test_runtime_refuses_bad_manifest(tmp_path):
    bundle = export_bundle(STRM(tiny_config(norm_bbox=BBOX)), tmp_path / "b")
    manifest = json.loads((bundle / "manifest.json").read_text())
    manifest["norm_bbox"]["min_lat"] = 99
    (bundle / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(BundleError, match="manifest.json is invalid"):
        Runtime(bundle)


def test_normalisation_round_trip_and_accuracy(tmp_path):
    rt = Runtime(export_bundle(STRM(tiny_config(norm_bbox=BBOX)), tmp_path / "b"))
    lat, lon = np.array([48.205, 48.2]), np.array([16.37, 16.38])
    norm = rt.from_latlon(lat, lon)
    np.testing.assert_allclose(norm, [[0.5, 0.5], [0.0, 1.0]], atol=1e-9)
    back = rt.to_latlon(norm)
    np.testing.assert_allclose(back[0], lat) and np.testing.assert_allclose(back[1], lon)
    ns, ew = rt.frame.span_m
    assert ns == pytest.approx(1112, rel=0.01) and ew == pytest.approx(1484, rel=0.01)
    # sigma of 1 % of the box on each axis -> radius of a few metres, growing with the variance
    r1 = rt.accuracy_m(np.log(np.array([0.01**2, 0.01**2])))
    r2 = rt.accuracy_m(np.log(np.array([0.02**2, 0.02**2])))
    assert 10 < r1 < 25 and r2 == pytest.approx(2 * r1)


def test_stream_localizer_encodes_each_frame_once(tmp_path):
    rt = Runtime(export_bundle(STRM(tiny_config(norm_bbox=BBOX, frame_interval_s=1.0)), tmp_path / "b"))
    calls = []
    original = rt.encode
    rt.encode = lambda fpp: calls.append(len(fpp)) or original(fpp)
    loc = StreamLocalizer(rt)
    rng = np.random.default_rng(0)
    fixes = [loc.push_frame(float(i), rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)) for i in range(10)]
    assert calls == [1] * 10
    assert [f.fill for f in fixes] == [1, 2, 3, 4, 5, 6, 6, 6, 6, 6]
    assert [f.warming for f in fixes] == [True] * 5 + [False] * 5
    assert all(np.isfinite([f.lat, f.lon, f.h_acc_m]).all() for f in fixes)
    assert loc.gmp(fixes[-1]).shape == (32, 32, 3)


@pytest.mark.e2e  # a fresh interpreter
def test_runtime_never_imports_torch(tmp_path):
    bundle = export_bundle(STRM(tiny_config(norm_bbox=BBOX)), tmp_path / "b")
    script = textwrap.dedent(f"""
        import sys
        import numpy as np
        import strm.runtime as runtime
        rt = runtime.Runtime({str(bundle)!r})
        loc = runtime.StreamLocalizer(rt)
        for i in range(8):
            fix = loc.push_frame(i * 10.0, np.zeros((40, 50, 3), np.uint8))
        loc.gmp(fix)
        assert "torch" not in sys.modules, "strm.runtime imported torch"
        print("ok", fix.fill)
    """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok 6"


@pytest.mark.e2e  # the CLI as a process
def test_cli_help_lists_subcommands():
    out = subprocess.run([sys.executable, "-m", "strm_cli", "--help"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0
    for command in ("export", "smoke"):
        assert command in out.stdout


def test_calibrated_accuracy_scale_multiplies_the_radius(tmp_path):
    model = STRM(tiny_config(norm_bbox=BBOX)).eval()
    plain = Runtime(export_bundle(model, tmp_path / "a"))
    scaled = Runtime(export_bundle(model, tmp_path / "b", accuracy_scale=2.5))
    logvar = np.log(np.array([1e-4, 1e-4]))
    assert scaled.manifest.accuracy_scale == 2.5
    assert scaled.accuracy_m(logvar) == pytest.approx(2.5 * plain.accuracy_m(logvar))


def test_export_checkpoint_carries_what_training_stored(tmp_path):
    from strm.export.onnx_export import export_checkpoint
    from strm.models.checkpoint import save_checkpoint

    model = STRM(tiny_config(norm_bbox=BBOX)).eval()
    region = (BBOX[0] + 0.001, BBOX[1] + 0.001, BBOX[2] - 0.001, BBOX[3] - 0.001)
    save_checkpoint(tmp_path / "best.safetensors", model, {"region_bbox": list(region), "accuracy_scale": 0.7})
    bundle, _ = export_checkpoint(tmp_path / "best.safetensors", tmp_path / "bundle", name="town", version=3)
    m = read_manifest(bundle)
    assert (m.name, m.version, m.accuracy_scale) == ("town", 3, 0.7)
    assert (m.region_bbox.min_lat, m.region_bbox.min_lon, m.region_bbox.max_lat, m.region_bbox.max_lon) == pytest.approx(region)
