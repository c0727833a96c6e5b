import math

import pytest
import torch

from strm.export.testing import tiny_config as tiny
from strm.models.model import STRM, KLAnnealing, STRMConfig, coord_distance, kl_divergence


@pytest.mark.parametrize("arch,cell", [("transformer", "gru"), ("rnn", "gru"), ("rnn", "lstm")])
def test_output_shapes(arch, cell):
    cfg = tiny(arch=arch, rnn_cell=cell)
    model = STRM(cfg)
    fpp = torch.rand(3, cfg.seq_len, 3, *cfg.fpp_size)
    out = model(fpp)
    assert out.coords.shape == (3, cfg.seq_len, 2)
    assert out.coord_logvar.shape == (3, cfg.seq_len, 2)
    assert out.mu.shape == out.logvar.shape == (3, cfg.seq_len, cfg.latent_dim)
    assert out.gmp.shape == (3, cfg.seq_len, 3, *cfg.gmp_size)
    assert float(out.gmp.min()) >= 0.0 and float(out.gmp.max()) <= 1.0
    # A chosen subset of steps is decoded, in the order asked.
    sub = model(fpp, decode_steps=[cfg.seq_len - 1, 0])
    assert sub.gmp.shape == (3, 2, 3, *cfg.gmp_size)
    assert sub.decode_steps.tolist() == [cfg.seq_len - 1, 0]


def test_paper_default_shapes_and_parameter_count():
    cfg = STRMConfig()
    assert (cfg.latent_dim, cfg.seq_len, cfg.frame_interval_s, cfg.n_layer, cfg.n_head) == (1000, 24, 10, 8, 16)
    assert cfg.enc_channels == (16, 32, 32, 32) and cfg.dec_channels == (512, 256, 128, 64, 32)
    model = STRM(cfg).eval()
    n = model.num_parameters()
    print(f"paper-default transformer STRM: {n / 1e6:.2f} M parameters (paper: 19.2 M)")
    assert 15e6 <= n <= 25e6
    with torch.no_grad():
        out = model(torch.rand(1, 24, 3, 128, 128), decode_steps=[23])
    assert out.coords.shape == (1, 24, 2) and out.gmp.shape == (1, 1, 3, 128, 128)


def test_rnn_paper_size_is_in_range():
    n = STRM(STRMConfig(arch="rnn")).num_parameters()
    print(f"paper-default RNN STRM: {n / 1e6:.2f} M parameters")
    assert 10e6 <= n <= 25e6


def test_no_recon_ablation_has_no_decoder_and_no_recon_loss():
    cfg = tiny(with_recon=False)
    model = STRM(cfg)
    assert model.decoder is None
    out = model(torch.rand(2, cfg.seq_len, 3, *cfg.fpp_size))
    assert out.gmp is None
    terms = model.loss(out, torch.rand(2, cfg.seq_len, 2), torch.rand(2, cfg.seq_len, 3, *cfg.gmp_size), beta=1.0)
    assert float(terms.recon) == 0.0
    with pytest.raises(RuntimeError):
        model.decode(torch.zeros(1, cfg.latent_dim))


def test_kl_is_zero_at_the_prior_and_positive_elsewhere():
    zeros = torch.zeros(4, 6, 24)
    assert float(kl_divergence(zeros, zeros)) == pytest.approx(0.0, abs=1e-7)
    assert float(kl_divergence(torch.ones(4, 6, 24), zeros)) == pytest.approx(0.5)
    assert float(kl_divergence(zeros, torch.full((4, 6, 24), -1.0))) > 0


def test_coordinate_loss_is_euclidean_distance():
    pred = torch.tensor([[[0.0, 0.0], [1.0, 1.0]]])
    target = torch.tensor([[[0.3, 0.4], [1.0, 1.0]]])  # distances 0.5 and 0
    assert float(coord_distance(pred, target)) == pytest.approx(0.25, abs=1e-6)
    # not a squared error, not an L1 distance
    assert float(coord_distance(torch.zeros(1, 1, 2), torch.tensor([[[3.0, 4.0]]]))) == pytest.approx(5.0)


def test_loss_combines_terms_with_beta():
    cfg = tiny()
    model = STRM(cfg).train()
    torch.manual_seed(0)
    fpp = torch.rand(2, cfg.seq_len, 3, *cfg.fpp_size)
    coords, gmp = torch.rand(2, cfg.seq_len, 2), torch.rand(2, cfg.seq_len, 3, *cfg.gmp_size)
    out = model(fpp, decode_steps=[1, 4])
    t0 = model.loss(out, coords, gmp, beta=0.0)
    t1 = model.loss(out, coords, gmp, beta=1.0)
    assert float(t1.total - t0.total) == pytest.approx(cfg.kl_weight * float(t1.kl), rel=1e-3, abs=1e-6)
    expected_recon = torch.mean((out.gmp - gmp[:, [1, 4]]) ** 2)
    assert float(t0.recon) == pytest.approx(float(expected_recon), rel=1e-6)
    assert float(t0.total) == pytest.approx(float(t0.recon + t0.coord + cfg.accuracy_weight * t0.accuracy_nll), rel=1e-6)
    t1.total.backward()
    assert all(p.grad is not None for p in model.encoder.parameters())


def test_kl_annealing_is_linear_from_zero_to_one():
    sched = KLAnnealing(total_steps=4)
    betas = [sched.step() for _ in range(7)]
    assert betas == [0.0, 0.25, 0.5, 0.75, 1.0, 1.0, 1.0]
    restored = KLAnnealing()
    restored.load_state_dict(sched.state_dict())
    assert restored.beta() == 1.0 and KLAnnealing(total_steps=0).beta(0) == 1.0


@pytest.mark.parametrize("arch", ["transformer", "rnn"])
def test_forward_equals_encoder_head_decoder_composition(arch):
    cfg = tiny(arch=arch)
    model = STRM(cfg).eval()
    fpp = torch.rand(2, cfg.seq_len, 3, *cfg.fpp_size)
    with torch.no_grad():
        full = model(fpp)
        mu = model.encode(fpp.flatten(0, 1)).view(2, cfg.seq_len, -1)
        head = model.run_head(mu)
        gmp = model.decode(head.latent.flatten(0, 1)).view_as(full.gmp)
    torch.testing.assert_close(full.coords, head.coords)
    torch.testing.assert_close(full.gmp, gmp)
    torch.testing.assert_close(full.mu, mu)


@pytest.mark.parametrize("arch", ["transformer", "rnn"])
def test_head_is_causal_so_short_windows_match_early_steps(arch):
    cfg = tiny(arch=arch)
    model = STRM(cfg).eval()
    mu = torch.randn(2, cfg.seq_len, cfg.latent_dim)
    with torch.no_grad():
        full = model.run_head(mu)
        short = model.run_head(mu[:, :3])
        changed_future = model.run_head(torch.cat([mu[:, :3], torch.randn(2, cfg.seq_len - 3, cfg.latent_dim)], 1))
    torch.testing.assert_close(short.coords, full.coords[:, :3])
    torch.testing.assert_close(changed_future.coords[:, :3], full.coords[:, :3])
    assert not torch.allclose(changed_future.coords[:, -1], full.coords[:, -1])


def test_config_validation_and_round_trip():
    with pytest.raises(ValueError):
        STRMConfig(arch="cnn")
    with pytest.raises(ValueError):
        STRMConfig(d_model=100, n_head=16)
    with pytest.raises(ValueError):
        STRMConfig(fpp_size=(100, 100))
    cfg = tiny(norm_bbox=(1.0, 2.0, 3.0, 4.0))
    assert STRMConfig.from_dict(__import__("json").loads(cfg.to_json())) == cfg
    with pytest.raises(ValueError, match="unknown"):
        STRMConfig.from_dict({"bogus": 1})
    assert math.isclose(cfg.frame_interval_s, 10.0)
