"""Tiny models and the bundles they export, for tests, benchmarks and examples (torch: the `train` extra).

The synthetic frames and bundle archives that need only numpy and opencv are `strm.bundle.testing`.
"""

from __future__ import annotations

from pathlib import Path

from strm.models.model import STRMConfig

__all__ = ["TINY", "make_tiny_bundle", "tiny_config"]

TINY = dict(
    latent_dim=24, d_model=32, n_head=4, n_layer=2, d_ff=64, seq_len=6, fpp_size=(32, 32), gmp_size=(32, 32),
    enc_channels=(8, 8, 8, 8), dec_channels=(16, 16, 8, 8, 8), coord_hidden=16,
)


def tiny_config(**overrides) -> STRMConfig:
    """A model of a few hundred thousand parameters that exports in under a second."""
    return STRMConfig(**{**TINY, **overrides})


def make_tiny_bundle(out_dir: str | Path, name: str = "tiny", version: int = 1,
                     norm_bbox=(48.20, 16.36, 48.21, 16.38), region_bbox=None, seed: int = 0, **overrides) -> Path:
    """Export an untrained tiny model as a complete bundle."""
    import torch

    from strm.export.onnx_export import export_bundle
    from strm.models.model import STRM

    torch.manual_seed(seed)
    model = STRM(tiny_config(norm_bbox=tuple(norm_bbox), **overrides)).eval()
    return export_bundle(model, out_dir, name=name, version=version, region_bbox=region_bbox)
