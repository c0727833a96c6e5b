"""STRM: a VAE over first-person frames with a sequence model over the per-frame latents.

Read top to bottom:
  STRMConfig      - every hyper-parameter, paper defaults
  FrameEncoder    - (a) frame -> mu, logvar                  4 conv layers [16, 32, 32, 32], k=3
  SequenceHead    - (b) window of latents -> coords, accuracy, decoder latent
                    "transformer" (causal, 8 layers, 16 heads) or "rnn" (GRU / LSTM);
                    in "slots" mode also prefix (slots -> cache) and step (newest + cache -> outputs)
  GMPDecoder      - (c) latent -> satellite view (GMP)        5 transposed convs [512, 256, 128, 64, 32], k=3
  STRM            - the composition, forward() and loss()
  KLAnnealing     - beta(t) rising linearly from 0 to 1

The split into (a), (b), (c) is what makes streaming cheap: each new frame is encoded once,
the head runs over the buffered window of latents, and the decoder only runs when asked.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, fields
from typing import NamedTuple

import torch
import torch.nn as nn
import torch.nn.functional as F


@dataclass
class STRMConfig:
    arch: str = "transformer"  # "transformer" | "rnn"
    # "sliding": token k is the frame nearest t - (L-1-k)*interval, recomputed for every frame.
    # "slots": the first L-1 tokens are frames on a fixed grid (slots) and the last is the frame
    # itself, told its offset from the grid: the slots' keys/values (or RNN state) are cached
    # until the grid advances, so a streamed frame runs one token through the head.
    window_mode: str = "sliding"
    rnn_cell: str = "gru"  # "gru" | "lstm", used when arch == "rnn"
    rnn_layers: int = 2
    latent_dim: int = 1000
    seq_len: int = 24
    frame_interval_s: float = 10.0
    n_layer: int = 8
    n_head: int = 16
    d_model: int = 256  # transformer/RNN width; the 1000-d latent is projected in and out
    d_ff: int = 512  # 2 x d_model: the head runs once per streamed frame, so its FLOPs set the FPS
    dropout: float = 0.1
    enc_channels: tuple[int, ...] = (16, 32, 32, 32)
    dec_channels: tuple[int, ...] = (512, 256, 128, 64, 32)
    kernel_size: int = 3
    fpp_size: tuple[int, int] = (128, 128)  # (height, width) of the RGB input frame
    gmp_size: tuple[int, int] = (128, 128)  # (height, width) of the RGB satellite view
    coord_hidden: int = 256
    with_recon: bool = True  # False = the paper's ablation: no decoder, no reconstruction loss
    # Fixed (min_lat, min_lon, max_lat, max_lon) box that maps lat/lon to [0, 1]^2.
    norm_bbox: tuple[float, float, float, float] | None = None
    gmp_meters_per_pixel: float = 0.5
    accuracy_weight: float = 0.1  # weight of the accuracy head's NLL (its own parameters only)
    # Scale of the KL term under beta(t). The paper anneals beta 0 -> 1 without saying how its
    # KL is normalised; with a per-dimension mean at full weight the posterior collapses
    # towards the prior and the latent loses the position (measured on the simulator).
    kl_weight: float = 0.01

    def __post_init__(self) -> None:
        if self.arch not in ("transformer", "rnn"):
            raise ValueError(f"arch must be 'transformer' or 'rnn', got {self.arch!r}")
        if self.window_mode not in ("sliding", "slots"):
            raise ValueError(f"window_mode must be 'sliding' or 'slots', got {self.window_mode!r}")
        if self.rnn_cell not in ("gru", "lstm"):
            raise ValueError(f"rnn_cell must be 'gru' or 'lstm', got {self.rnn_cell!r}")
        if self.arch == "transformer" and self.d_model % self.n_head:
            raise ValueError(f"d_model {self.d_model} is not divisible by n_head {self.n_head}")
        down = 2 ** len(self.enc_channels)
        up = 2 ** len(self.dec_channels)
        for name, (h, w), step in (("fpp_size", self.fpp_size, down), ("gmp_size", self.gmp_size, up)):
            if h % step or w % step:
                raise ValueError(f"{name} {(h, w)} must be divisible by {step}")
        # JSON round trips give lists; keep tuples so configs compare equal.
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, list):
                setattr(self, f.name, tuple(value))

    def to_dict(self) -> dict:
        return asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict) -> STRMConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown STRMConfig fields: {unknown}")
        return cls(**data)


# ----------------------------------------------------------------------------- (a) encoder


class FrameEncoder(nn.Module):
    """Frame (N, 3, H, W) in [0, 1] -> mu, logvar (N, D). Each conv halves the resolution."""

    def __init__(self, cfg: STRMConfig):
        super().__init__()
        layers: list[nn.Module] = []
        c_in = 3
        for c_out in cfg.enc_channels:
            layers += [
                nn.Conv2d(c_in, c_out, cfg.kernel_size, stride=2, padding=cfg.kernel_size // 2),
                nn.BatchNorm2d(c_out),
                nn.LeakyReLU(0.2),
            ]
            c_in = c_out
        self.convs = nn.Sequential(*layers)
        down = 2 ** len(cfg.enc_channels)
        flat = c_in * (cfg.fpp_size[0] // down) * (cfg.fpp_size[1] // down)
        self.fc_mu = nn.Linear(flat, cfg.latent_dim)
        self.fc_logvar = nn.Linear(flat, cfg.latent_dim)

    def forward(self, fpp: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.convs(fpp).flatten(1)  # (N, C * H/16 * W/16)
        return self.fc_mu(h), self.fc_logvar(h)  # (N, D), (N, D)


# ----------------------------------------------------------------------------- (b) sequence head


class CausalSelfAttention(nn.Module):
    def __init__(self, cfg: STRMConfig):
        super().__init__()
        self.n_head = cfg.n_head
        self.d_model = cfg.d_model
        self.qkv = nn.Linear(cfg.d_model, 3 * cfg.d_model)
        self.proj = nn.Linear(cfg.d_model, cfg.d_model)
        self.dropout = cfg.dropout

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x (B, L, C) -> the output (B, L, C) and the keys and values (2, B, h, L, C/h) of the L tokens."""
        B, L, C = x.shape
        q, k, v = self.qkv(x).split(C, dim=2)  # 3 x (B, L, C)
        q, k, v = (t.view(B, L, self.n_head, C // self.n_head).transpose(1, 2) for t in (q, k, v))  # (B, h, L, C/h)
        y = F.scaled_dot_product_attention(q, k, v, is_causal=True, dropout_p=self.dropout if self.training else 0.0)
        return self.proj(y.transpose(1, 2).reshape(B, L, C)), torch.stack([k, v])  # y (B, h, L, C/h)

    def step(self, x: torch.Tensor, keys: torch.Tensor, values: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One new token x (B, C) after S cached ones, whose keys and values are (B, h, S, C/h) each -> its
        output (B, C) and its own keys and values (2, B, h, 1, C/h). It sees them all, so there is no mask.

        Kept 2-D, with shapes from the config and the batch as -1: the exported step then has no shape
        arithmetic and each linear layer is one Gemm with its bias, which is what a batch of one costs."""
        h, c = self.n_head, self.d_model
        q, k, v = (t.reshape(-1, h, 1, c // h) for t in self.qkv(x).split(c, dim=-1))  # 3 x (B, h, 1, C/h)
        # The scores over the cache and over itself are taken apart, so the cache is read in place, never copied.
        scores = torch.cat([q @ keys.transpose(-2, -1), (q * k).sum(-1, keepdim=True)], dim=-1)  # (B, h, 1, S+1)
        w = torch.softmax(scores * (1.0 / math.sqrt(c // h)), dim=-1)
        y = w[..., :-1] @ values + w[..., -1:] * v  # (B, h, 1, C/h)
        return self.proj(y.reshape(-1, c)), torch.stack([k, v])


class Block(nn.Module):
    """Pre-norm transformer block."""

    def __init__(self, cfg: STRMConfig):
        super().__init__()
        self.ln_1 = nn.LayerNorm(cfg.d_model)
        self.attn = CausalSelfAttention(cfg)
        self.ln_2 = nn.LayerNorm(cfg.d_model)
        self.mlp = nn.Sequential(
            nn.Linear(cfg.d_model, cfg.d_ff), nn.GELU(), nn.Linear(cfg.d_ff, cfg.d_model), nn.Dropout(cfg.dropout)
        )

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        a, kv = self.attn(self.ln_1(x))
        x = x + a
        return x + self.mlp(self.ln_2(x)), kv

    def step(self, x: torch.Tensor, keys: torch.Tensor, values: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One token x (B, C) after the cached ones (CausalSelfAttention.step) -> (B, C), and its keys and values."""
        a, kv = self.attn.step(self.ln_1(x), keys, values)
        x = x + a
        return x + self.mlp(self.ln_2(x)), kv


class HeadOutput(NamedTuple):
    coords: torch.Tensor  # (B, L, 2) normalised (lat, lon)
    coord_logvar: torch.Tensor  # (B, L, 2) log-variance of the coordinate error, normalised units
    latent: torch.Tensor  # (B, L, D) input of the decoder


class SequenceHead(nn.Module):
    """Window of per-frame latents (B, L, D), oldest first, L <= seq_len -> per-step outputs.

    Causal: the output at step i depends on steps 0..i only, so the output of a short
    (warming) window equals the early-step output of a full one.
    """

    def __init__(self, cfg: STRMConfig):
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model
        self.in_proj = nn.Linear(cfg.latent_dim, d)
        # Slots mode: each token's offset from its grid time, in intervals (the newest: delta in [0, 1)).
        self.offset_proj = nn.Linear(1, d) if cfg.window_mode == "slots" else None
        if cfg.arch == "transformer":
            self.pos_emb = nn.Parameter(torch.zeros(cfg.seq_len, d))
            nn.init.normal_(self.pos_emb, std=0.02)
            self.drop = nn.Dropout(cfg.dropout)
            self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.n_layer))
            self.rnn = None
        else:
            rnn_cls = nn.GRU if cfg.rnn_cell == "gru" else nn.LSTM
            self.rnn = rnn_cls(
                d, d, num_layers=cfg.rnn_layers, batch_first=True, dropout=cfg.dropout if cfg.rnn_layers > 1 else 0.0
            )
        self.ln_f = nn.LayerNorm(d)
        self.coord_mlp = nn.Sequential(nn.Linear(d, cfg.coord_hidden), nn.GELU(), nn.Linear(cfg.coord_hidden, 2))
        self.accuracy_mlp = nn.Sequential(nn.Linear(d, 64), nn.GELU(), nn.Linear(64, 2))
        self.latent_proj = nn.Linear(d, cfg.latent_dim)

    def embed(self, z: torch.Tensor, offsets: torch.Tensor | None, start: int | torch.Tensor = 0) -> torch.Tensor:
        """z (B, L, D), offsets (B, L) in intervals (slots mode) -> token features (B, L, d) at positions start..;
        or one token per row, z (B, D) and offsets (B,) -> (B, d) at position start (the 2-D step)."""
        x = self.in_proj(z)  # (B, L, d) or (B, d)
        if self.cfg.window_mode == "slots":
            if offsets is None:
                raise ValueError("a slots-mode head needs each token's offset from its grid time")
            assert self.offset_proj is not None, "a slots-mode head has it"
            x = x + self.offset_proj(offsets.unsqueeze(-1).to(x.dtype))
        if self.rnn is None:
            positions = start if z.dim() == 2 else torch.arange(z.shape[1], device=z.device) + start
            x = self.drop(x + self.pos_emb[positions])
        return x

    def outputs(self, x: torch.Tensor) -> HeadOutput:
        h = self.ln_f(x)  # (B, L, d)
        # The accuracy head reads detached features: its NLL trains only itself and never
        # pulls the coordinate features away from the paper's loss.
        return HeadOutput(
            coords=self.coord_mlp(h),  # (B, L, 2)
            coord_logvar=self.accuracy_mlp(h.detach()).clamp(-20.0, 5.0),  # (B, L, 2)
            latent=self.latent_proj(h),  # (B, L, D)
        )

    def forward(self, z: torch.Tensor, offsets: torch.Tensor | None = None) -> HeadOutput:
        x = self.embed(z, offsets)  # (B, L, d)
        if self.rnn is None:
            for block in self.blocks:
                x, _ = block(x)
        else:
            x, _ = self.rnn(x)  # (B, L, d)
        return self.outputs(x)

    def prefix(self, z: torch.Tensor, offsets: torch.Tensor | None = None) -> torch.Tensor:
        """The S slot tokens (B, S, D) -> what `step` needs of them, as entries along axis 0: per layer
        their keys, then their values (2 n_layer, B, h, S, d/h); or the RNN's state after them (n_state, B, d)."""
        x = self.embed(z, offsets)
        if self.rnn is None:
            cache = []
            for block in self.blocks:
                x, kv = block(x)  # kv (2, B, h, S, d/h)
                cache.append(kv)
            return torch.cat(cache)
        _, state = self.rnn(x)
        return torch.cat(state) if isinstance(state, tuple) else state  # LSTM: (h; c) stacked

    def step(self, z: torch.Tensor, offset: torch.Tensor | None, cache: torch.Tensor | Sequence[torch.Tensor]) -> HeadOutput:
        """The newest token (B, D) after the cached slots -> its outputs (B, ...): equal to the last step
        of `forward` over slots + newest (causal attention: the slots never see the newest).
        `cache` is the prefix, or its entries one by one: the exported step takes each as its own
        input, so that the runtime hands them over in place and no graph op splits them."""
        return self.step_with_cache(z, offset, cache)[0]

    def step_with_cache(self, z: torch.Tensor, offset: torch.Tensor | None,
                        cache: torch.Tensor | Sequence[torch.Tensor]) -> tuple[HeadOutput, torch.Tensor]:
        """`step`, and what the token adds to the cache: per layer its keys, then values (2 n_layer, B, h, 1, d/h),
        to append on the slot axis; or the RNN's state after it (n_state, B, d), which replaces the cache.
        prefix(slots + [token]) is the cache extended so (tests prove it): the runtime extends a prefix
        built ahead of the grid's advance by the new slot."""
        if self.rnn is None:
            # (B, d): the transformer's step stays 2-D (CausalSelfAttention.step), after the S cached tokens
            x = self.embed(z, None if offset is None else offset.reshape(-1), start=cache[0].shape[2])
            added = []
            for layer, block in enumerate(self.blocks):
                assert isinstance(block, Block)  # nn.ModuleList's items are typed Module
                x, kv = block.step(x, cache[2 * layer], cache[2 * layer + 1])  # kv (2, B, h, 1, d/h)
                added.append(kv)
            return self.outputs(x), torch.cat(added)
        x = self.embed(z.unsqueeze(1), None if offset is None else offset.reshape(-1, 1))  # (B, 1, d)
        cache = cache if isinstance(cache, torch.Tensor) else torch.stack(list(cache))  # (n_state, B, d)
        n = self.cfg.rnn_layers
        state = (cache[:n].contiguous(), cache[n:].contiguous()) if self.cfg.rnn_cell == "lstm" else cache
        x, state = self.rnn(x, state)
        return self.outputs(x[:, 0]), torch.cat(state) if isinstance(state, tuple) else state


# ----------------------------------------------------------------------------- (c) decoder


class GMPDecoder(nn.Module):
    """Latent (N, D) -> GMP (N, 3, Hg, Wg) in [0, 1]. Each transposed conv doubles the resolution."""

    def __init__(self, cfg: STRMConfig):
        super().__init__()
        up = 2 ** len(cfg.dec_channels)
        self.start = (cfg.dec_channels[0], cfg.gmp_size[0] // up, cfg.gmp_size[1] // up)
        self.fc = nn.Linear(cfg.latent_dim, math.prod(self.start))
        layers: list[nn.Module] = []
        outs = list(cfg.dec_channels[1:]) + [3]
        for c_in, c_out in zip(cfg.dec_channels, outs):
            layers.append(
                nn.ConvTranspose2d(
                    c_in, c_out, cfg.kernel_size, stride=2, padding=cfg.kernel_size // 2, output_padding=1
                )
            )
            if c_out != 3:
                layers += [nn.BatchNorm2d(c_out), nn.LeakyReLU(0.2)]
        self.deconvs = nn.Sequential(*layers)

    def forward(self, latent: torch.Tensor) -> torch.Tensor:
        x = self.fc(latent).view(-1, *self.start)  # (N, 512, Hg/32, Wg/32)
        return torch.sigmoid(self.deconvs(x))  # (N, 3, Hg, Wg)


# ----------------------------------------------------------------------------- the model


class STRMOutput(NamedTuple):
    coords: torch.Tensor  # (B, L, 2) normalised
    coord_logvar: torch.Tensor  # (B, L, 2)
    gmp: torch.Tensor | None  # (B, S, 3, Hg, Wg) for the S decoded steps, None without recon
    decode_steps: torch.Tensor | None  # (S,) indices into L of the decoded steps
    mu: torch.Tensor  # (B, L, D)
    logvar: torch.Tensor  # (B, L, D)


class LossTerms(NamedTuple):
    total: torch.Tensor
    recon: torch.Tensor  # MSE(GMP)
    kl: torch.Tensor  # KL(q(z|x) || N(0, I)), mean over latent dims and frames (before kl_weight)
    coord: torch.Tensor  # mean Euclidean distance of normalised coordinates
    accuracy_nll: torch.Tensor  # Gaussian NLL of the accuracy head (detached errors)


class STRM(nn.Module):
    def __init__(self, cfg: STRMConfig):
        super().__init__()
        self.cfg = cfg
        self.encoder = FrameEncoder(cfg)
        self.head = SequenceHead(cfg)
        self.decoder = GMPDecoder(cfg) if cfg.with_recon else None

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    # The three streaming parts.
    def encode(self, fpp: torch.Tensor) -> torch.Tensor:
        """(N, 3, H, W) -> mu (N, D)."""
        return self.encoder(fpp)[0]

    def run_head(self, mu_window: torch.Tensor, offsets: torch.Tensor | None = None) -> HeadOutput:
        """(B, L, D) [, offsets (B, L) in slots mode] -> HeadOutput."""
        return self.head(mu_window, offsets)

    def decode(self, latent: torch.Tensor) -> torch.Tensor:
        """(N, D) -> (N, 3, Hg, Wg)."""
        if self.decoder is None:
            raise RuntimeError("this model was built with with_recon=False and has no decoder")
        return self.decoder(latent)

    def forward(
        self, fpp: torch.Tensor, decode_steps: Sequence[int] | torch.Tensor | None = None,
        offsets: torch.Tensor | None = None,
    ) -> STRMOutput:
        """fpp (B, L, 3, H, W); offsets (B, L) in slots mode. decode_steps picks which steps get a GMP (None = all)."""
        B, L = fpp.shape[:2]
        mu, logvar = self.encoder(fpp.flatten(0, 1))  # (B*L, D) each
        if self.training:
            z = mu + torch.randn_like(mu) * torch.exp(0.5 * logvar)
        else:
            z = mu
        out = self.head(z.view(B, L, -1), offsets)
        gmp = steps = None
        if self.decoder is not None and (decode_steps is None or len(decode_steps) > 0):
            steps = torch.arange(L, device=fpp.device) if decode_steps is None else torch.as_tensor(
                decode_steps, device=fpp.device, dtype=torch.long
            )
            latent = out.latent[:, steps]  # (B, S, D)
            gmp = self.decoder(latent.flatten(0, 1)).view(B, len(steps), 3, *self.cfg.gmp_size)
        return STRMOutput(out.coords, out.coord_logvar, gmp, steps, mu.view(B, L, -1), logvar.view(B, L, -1))

    def loss(
        self, out: STRMOutput, target_coords: torch.Tensor, target_gmp: torch.Tensor | None, beta: float
    ) -> LossTerms:
        """target_coords (B, L, 2) normalised; target_gmp (B, L, 3, Hg, Wg) in [0, 1] or None."""
        coord = coord_distance(out.coords, target_coords)
        kl = kl_divergence(out.mu, out.logvar)
        if out.gmp is not None and target_gmp is not None:
            recon = F.mse_loss(out.gmp, target_gmp[:, out.decode_steps])
        else:
            recon = torch.zeros((), device=target_coords.device)
        accuracy = accuracy_nll(out.coord_logvar, (out.coords - target_coords).detach())
        total = recon + beta * self.cfg.kl_weight * kl + coord + self.cfg.accuracy_weight * accuracy
        return LossTerms(total, recon, kl, coord, accuracy)


def coord_distance(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean Euclidean distance between (..., 2) coordinate tensors."""
    # eps keeps the gradient finite at zero distance
    return torch.sqrt(((pred - target) ** 2).sum(-1) + 1e-12).mean()


def kl_divergence(mu: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
    """KL(N(mu, exp(logvar)) || N(0, 1)), mean over every element.

    A mean rather than a sum over the 1000 latent dims keeps the term on the same scale as
    the per-pixel MSE; summing lets beta=1 collapse the posterior.
    """
    return -0.5 * torch.mean(1 + logvar - mu.pow(2) - logvar.exp())


def accuracy_nll(logvar: torch.Tensor, error: torch.Tensor) -> torch.Tensor:
    """Gaussian NLL of per-axis coordinate errors under the predicted variance."""
    return 0.5 * torch.mean(logvar + error.pow(2) / logvar.exp())


@dataclass
class KLAnnealing:
    """beta(step) rises linearly from 0 at step 0 to 1 at `total_steps`, then stays at 1."""

    total_steps: int = 10_000
    _step: int = field(default=0, repr=False)

    def beta(self, step: int | None = None) -> float:
        step = self._step if step is None else step
        if self.total_steps <= 0:
            return 1.0
        return min(1.0, max(0.0, step / self.total_steps))

    def step(self) -> float:
        """Advance one optimiser step and return the beta to use for it."""
        beta = self.beta()
        self._step += 1
        return beta

    def state_dict(self) -> dict:
        return {"total_steps": self.total_steps, "step": self._step}

    def load_state_dict(self, state: dict) -> None:
        self.total_steps, self._step = int(state["total_steps"]), int(state["step"])
