"""Training as the paper does it: Adam, batch 16, KL annealing, early stopping (patience 5)
on a validation set of 10 % of the training data, best/last checkpoints and resume.

Runs on one process (CPU or CUDA) or under `torchrun` with DistributedDataParallel (NCCL on
GPUs, gloo on CPUs). Only rank 0 writes files.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import random
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, DistributedSampler

from strm.bundle.manifest import serving_settings
from strm.data.dataset import DriveDataset
from strm.data.progress import progress_bar
from strm.data.torch_dataset import make_splits
from strm.models.checkpoint import load_checkpoint, save_checkpoint
from strm.models.model import STRM, KLAnnealing, STRMConfig

# Model sizes per preset. fpp/gmp sizes and the normalisation box come from the dataset.
PRESETS: dict[str, dict] = {
    # A few minutes on 2 CPU cores, end to end, for tests and the demo.
    "smoke": dict(
        model=dict(latent_dim=64, d_model=64, n_layer=2, n_head=4, d_ff=128, seq_len=8, frame_interval_s=2.0,
                   enc_channels=(16, 32, 32, 32), dec_channels=(64, 32, 32, 16, 16), coord_hidden=64, dropout=0.0),
        # A fixed epoch count, not a clock, so that a loaded machine gives the same model.
        train=dict(lr=2e-3, max_epochs=15, kl_anneal_steps=200, decode_steps=2, max_minutes=None, stride=1),
    ),
    # Between the two: trains in well under 45 min on this 2-core machine.
    "medium": dict(
        model=dict(latent_dim=256, d_model=128, n_layer=4, n_head=8, d_ff=256, seq_len=12, frame_interval_s=5.0,
                   dec_channels=(128, 64, 64, 32, 32), coord_hidden=128, dropout=0.05),
        train=dict(lr=1e-3, max_epochs=40, kl_anneal_steps=2000, decode_steps=2, max_minutes=40.0, stride=2),
    ),
    # The paper's configuration.
    "paper": dict(model=dict(), train=dict(lr=1e-4, max_epochs=200, kl_anneal_steps=10_000, decode_steps=4,
                                           max_minutes=None, stride=1)),
}


@dataclass
class TrainConfig:
    dataset: str
    out: str
    preset: str = "smoke"
    arch: str = "transformer"
    rnn_cell: str = "gru"
    window_mode: str = "sliding"  # "sliding" | "slots" (STRMConfig.window_mode)
    with_recon: bool = True
    test_drives: Sequence[str] = ()
    lr: float | None = None
    batch_size: int = 16
    max_epochs: int | None = None
    kl_anneal_steps: int | None = None
    patience: int = 5
    # Cut the learning rate by lr_plateau_factor after this many epochs without a better
    # validation loss (0 = constant rate, as in the paper). Must be < patience to act before
    # early stopping does.
    lr_plateau_patience: int = 0
    lr_plateau_factor: float = 0.3
    decode_steps: int | None = None  # GMP-decoded steps per sequence; None = preset, 0 = all
    val_fraction: float = 0.1
    seed: int = 0
    max_minutes: float | None = None
    min_epochs: int = 0  # epochs the time budget never cuts (a minimum quality under load)
    stride: int | None = None
    num_workers: int = 0
    device: str = "auto"
    resume: bool = False
    augment: float = 1.0  # photometric jitter strength; 0 turns it off
    model_overrides: dict = field(default_factory=dict)
    # The latent map's and the tracker's settings this configuration fixes (strm.bundle.manifest.serving_settings):
    # stored with the checkpoint, kept by `strm export`.
    serving: dict = field(default_factory=dict)
    # Frame indices whose windows may train (strm.data.splits.stratified_anchors); None = every window.
    train_anchors: Sequence[int] | None = None

    @classmethod
    def from_file(cls, path: str | os.PathLike, **fields) -> TrainConfig:
        """A configuration file (`strm tune`'s best.json: {"train": {...}, "model": {...}, and optionally
        "serving": {"tracker": {...}, "map": {...}}}) under `fields`, which win; `dataset` and `out` always
        come from `fields`."""
        path = Path(path)
        try:
            doc = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ValueError(f"{path}: not a readable JSON configuration ({exc})") from None
        if not isinstance(doc, dict) or not isinstance(doc.get("train", {}), dict) \
                or not isinstance(doc.get("model", {}), dict):
            raise ValueError(f"{path}: wants an object with a 'train' and a 'model' object")
        known = {f.name for f in dataclasses.fields(cls)} - {"dataset", "out", "train_anchors", "model_overrides",
                                                            "serving"}
        train_fields = doc.get("train", {})
        unknown = sorted(set(train_fields) - known)
        if unknown:
            raise ValueError(f"{path}: unknown training field(s) {unknown} under 'train'")
        model_fields = doc.get("model", {})
        allowed = set(STRMConfig.__dataclass_fields__) - MODEL_FIELDS_FROM_DATA
        unknown = sorted(set(model_fields) - allowed)
        if unknown:
            raise ValueError(f"{path}: unknown or data-given model field(s) {unknown} under 'model'")
        merged = {**train_fields, **fields}
        if "test_drives" in merged:
            merged["test_drives"] = tuple(merged["test_drives"])
        merged["model_overrides"] = {**model_fields, **fields.get("model_overrides", {})}
        if "serving" not in fields:
            merged["serving"] = serving_settings(doc.get("serving", {}), f"{path}: serving")
        return cls(**merged)

    def resolved(self) -> TrainConfig:
        if self.preset not in PRESETS:
            raise ValueError(f"unknown preset {self.preset!r}; choose from {sorted(PRESETS)}")
        defaults = PRESETS[self.preset]["train"]
        out = replace(self, **{k: (defaults[k] if getattr(self, k) is None else getattr(self, k)) for k in defaults})
        if out.lr_plateau_patience and out.lr_plateau_patience >= out.patience:
            raise ValueError(f"lr_plateau_patience ({out.lr_plateau_patience}) must be below the early-stopping "
                             f"patience ({out.patience}), or the rate is never cut before training stops")
        return out


# STRMConfig fields that model_config_for takes from the dataset and the training flags, never from a file.
MODEL_FIELDS_FROM_DATA = frozenset({"arch", "rnn_cell", "window_mode", "with_recon", "fpp_size", "gmp_size",
                                    "norm_bbox", "gmp_meters_per_pixel"})


class PreloadedDataset(DriveDataset):
    """Every image in RAM: random window access then costs a copy instead of gzip chunk
    reads (100x faster on this data). A 1 h, 1 fps, 128x128 drive is about 350 MB."""

    def __init__(self, path: str | os.PathLike):
        super().__init__(path)
        import h5py

        with h5py.File(self.path, "r") as f:
            self._arrays = {"fpp": f["fpp"][:], "gmp": f["gmp"][:]}

    def _read(self, name: str, indices) -> np.ndarray:
        return self._arrays[name][np.atleast_1d(np.asarray(indices, dtype=np.int64))]


def model_config_for(cfg: TrainConfig, data: DriveDataset) -> STRMConfig:
    info = data.info
    nb = info.norm_bbox
    params = {**PRESETS[cfg.preset]["model"], **cfg.model_overrides}
    return STRMConfig(
        **params,
        arch=cfg.arch,
        rnn_cell=cfg.rnn_cell,
        window_mode=cfg.window_mode,
        with_recon=cfg.with_recon,
        fpp_size=(int(info.fpp_size[0]), int(info.fpp_size[1])),
        gmp_size=(int(info.gmp_size[0]), int(info.gmp_size[1])),
        norm_bbox=(nb.min_lat, nb.min_lon, nb.max_lat, nb.max_lon),
        gmp_meters_per_pixel=info.gmp_m_per_px,
    )


# ----------------------------------------------------------------------------- distributed


@dataclass(frozen=True)
class Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed(device_kind: str) -> Dist:
    if "RANK" not in os.environ or int(os.environ.get("WORLD_SIZE", "1")) <= 1:
        return Dist()
    backend = "nccl" if device_kind == "cuda" else "gloo"
    dist.init_process_group(backend=backend)
    return Dist(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")))


def pick_device(requested: str, d: Dist) -> torch.device:
    if requested == "auto":
        requested = "cuda" if torch.cuda.is_available() else "cpu"
    if requested == "cuda":
        return torch.device("cuda", d.local_rank)
    return torch.device(requested)


def all_mean(value: float, d: Dist, device: torch.device) -> float:
    if d.world == 1:
        return value
    t = torch.tensor([value], dtype=torch.float64, device=device)
    dist.all_reduce(t)
    return float(t.item()) / d.world


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


# ----------------------------------------------------------------------------- the loop


def pick_decode_steps(seq_len: int, k: int, generator: torch.Generator) -> list[int] | None:
    """Always decode the last step (the one a stream reports) plus k-1 random others."""
    if k <= 0 or k >= seq_len:
        return None
    others = torch.randperm(seq_len - 1, generator=generator)[: k - 1].tolist()
    return sorted(others) + [seq_len - 1]


def photometric_jitter(fpp: torch.Tensor, generator: torch.Generator, strength: float) -> torch.Tensor:
    """Per-sequence brightness, contrast and colour-cast jitter plus pixel noise, because the
    drives to localise are recorded on other days, under other light, with other cameras.
    fpp (B, L, 3, H, W) in [0, 1]."""
    if strength <= 0:
        return fpp
    B = fpp.shape[0]

    def rand(*shape: int) -> torch.Tensor:
        return torch.rand(*shape, generator=generator).to(fpp.device)

    gain = 1 + strength * (rand(B, 1, 1, 1, 1) * 0.6 - 0.3)  # brightness
    cast = 1 + strength * (rand(B, 1, 3, 1, 1) * 0.2 - 0.1)  # white balance
    mean = fpp.mean(dim=(2, 3, 4), keepdim=True)
    contrast = 1 + strength * (rand(B, 1, 1, 1, 1) * 0.4 - 0.2)
    out = (fpp - mean) * contrast + mean
    out = out * gain * cast
    noise = torch.randn(fpp.shape, generator=generator).to(fpp.device) * (0.02 * strength)
    return (out + noise).clamp_(0.0, 1.0)


def _batch_to(batch: dict, device: torch.device) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    return (batch["fpp"].to(device, non_blocking=True), batch["coords"].to(device, non_blocking=True),
            batch["gmp"].to(device, non_blocking=True))


def _offsets(batch: dict, device: torch.device) -> torch.Tensor | None:
    """Each token's offset from its grid time (slots-mode windows), else None."""
    return batch["offsets"].to(device, non_blocking=True) if "offsets" in batch else None


@torch.no_grad()
def evaluate_loss(model: STRM, loader: DataLoader, device: torch.device, beta: float) -> dict[str, float]:
    """Validation loss at the current beta; coordinate error also in normalised units."""
    model.eval()
    sums: dict[str, float] = {}
    n = 0
    for batch in loader:
        fpp, coords, gmp = _batch_to(batch, device)
        out = model(fpp, offsets=_offsets(batch, device))
        terms = model.loss(out, coords, gmp, beta)
        b = fpp.shape[0]
        for key, value in terms._asdict().items():
            sums[key] = sums.get(key, 0.0) + float(value) * b
        n += b
    return {k: v / max(n, 1) for k, v in sums.items()}


@torch.no_grad()
def fit_accuracy_scale(model: STRM, loader: DataLoader, device: torch.device, quantile: float = 0.68) -> float:
    """The factor that makes the reported radius hold `quantile` of the validation fixes.

    The accuracy head learns its variance on training windows, where errors are smaller than
    on unseen data; one scale fitted on held-out windows (temperature scaling) corrects the
    over-confidence without touching the localiser."""
    from strm.runtime.geo import CoordinateFrame

    assert model.cfg.norm_bbox is not None, "a trained model's config has the dataset's norm_bbox"
    frame = CoordinateFrame(*model.cfg.norm_bbox)
    ns, ew = frame.span_m
    model.eval()
    ratios = []
    for batch in loader:
        fpp, coords, _ = _batch_to(batch, device)
        out = model(fpp, decode_steps=[], offsets=_offsets(batch, device))
        err = (out.coords - coords).cpu().numpy()
        error_m = np.hypot(err[..., 0] * ns, err[..., 1] * ew)
        radius_m = frame.accuracy_radius_m(out.coord_logvar.cpu().numpy())
        ratios.append((error_m / np.maximum(radius_m, 1e-6)).ravel())
    if not ratios:
        return 1.0
    return float(np.quantile(np.concatenate(ratios), quantile))


class Trainer:
    """The training loop, one epoch at a time: `train` runs it to the end, `strm tune` steps several
    seeds of one configuration in lock-step and reports each epoch to its scheduler.

    `data` shares one preloaded dataset between trainers of the same file."""

    def __init__(self, cfg: TrainConfig, data: DriveDataset | None = None):
        self.cfg = cfg = cfg.resolved()
        device_kind = "cuda" if cfg.device in ("auto", "cuda") and torch.cuda.is_available() else "cpu"
        self.dist = d = init_distributed(device_kind)
        self.device = device = pick_device(cfg.device, d)
        seed_everything(cfg.seed + d.rank)
        self.out_dir = out_dir = Path(cfg.out)
        if d.main:
            out_dir.mkdir(parents=True, exist_ok=True)

        self.data = data = data if data is not None else PreloadedDataset(cfg.dataset)
        if not cfg.test_drives and d.main:
            print("note: no --test-drives; every drive of the dataset trains (keep evaluation drives out of it)")
        self.mcfg = mcfg = model_config_for(cfg, data)
        # resolved(): the preset fills each of these that the configuration left None
        assert cfg.lr is not None and cfg.max_epochs is not None and cfg.kl_anneal_steps is not None \
            and cfg.stride is not None and cfg.decode_steps is not None, "TrainConfig.resolved() fills them"
        self.max_epochs: int = cfg.max_epochs
        self.decode_steps: int = cfg.decode_steps
        train_ds, val_ds, _, split = make_splits(
            data, cfg.test_drives, seq_len=mcfg.seq_len, frame_interval_s=mcfg.frame_interval_s,
            stride=cfg.stride, val_fraction=cfg.val_fraction, seed=cfg.seed, window_mode=mcfg.window_mode,
        )
        if cfg.train_anchors is not None:
            # a subsample (strm tune): the training windows whose newest frame is one of the anchors
            train_ds.windows = train_ds.windows[np.isin(train_ds.windows[:, -1], np.asarray(cfg.train_anchors))]
        if len(train_ds) == 0 or len(val_ds) == 0:
            raise ValueError(
                f"the split left {len(train_ds)} training and {len(val_ds)} validation windows of "
                f"{mcfg.seq_len} x {mcfg.frame_interval_s} s; record longer drives or use a smaller preset"
            )
        self.split = split

        self.model = model = STRM(mcfg).to(device)
        self.optimiser = torch.optim.Adam(model.parameters(), lr=cfg.lr)
        self.plateau = (torch.optim.lr_scheduler.ReduceLROnPlateau(
            self.optimiser, factor=cfg.lr_plateau_factor, patience=cfg.lr_plateau_patience - 1, threshold=0.0,
            min_lr=cfg.lr / 100) if cfg.lr_plateau_patience else None)
        self.annealing = KLAnnealing(total_steps=cfg.kl_anneal_steps)
        self.state: dict[str, Any] = {"epoch": 0, "step": 0, "best_val": math.inf, "bad_epochs": 0, "elapsed_s": 0.0}
        if cfg.resume:
            self.state = _resume(out_dir, model, self.optimiser, self.annealing, self.state, device, self.plateau)
        self.ddp_model = DistributedDataParallel(model) if d.world > 1 else model

        self.sampler: DistributedSampler | None = (
            DistributedSampler(train_ds, num_replicas=d.world, rank=d.rank, seed=cfg.seed) if d.world > 1 else None)
        self.loader = DataLoader(train_ds, batch_size=cfg.batch_size, shuffle=self.sampler is None,
                                 sampler=self.sampler, num_workers=cfg.num_workers,
                                 drop_last=len(train_ds) >= cfg.batch_size * d.world,
                                 pin_memory=device.type == "cuda", persistent_workers=cfg.num_workers > 0)
        self.val_loader = DataLoader(val_ds, batch_size=cfg.batch_size, num_workers=cfg.num_workers)
        self.generator = torch.Generator().manual_seed(cfg.seed)
        self.extra = {
            "region_bbox": list(data.info.region_bbox),
            "dataset": str(Path(cfg.dataset).resolve()),
            "test_drives": list(cfg.test_drives),
            "val_mode": split.val_mode,
            "val_drives": list(split.val_drives),
            "val_fraction": cfg.val_fraction,
            "preset": cfg.preset,
            "seed": cfg.seed,
        }
        if cfg.serving:
            self.extra["serving"] = serving_settings(cfg.serving)
        if d.main:
            train_fields = {k: v for k, v in asdict(cfg).items() if k != "train_anchors"}
            (out_dir / "config.json").write_text(json.dumps(
                {"model": mcfg.to_dict(), "train": train_fields, "split": {
                    "train_windows": len(train_ds), "val_windows": len(val_ds), "val_mode": split.val_mode,
                    "test_drives": list(cfg.test_drives),
                    "subsampled": cfg.train_anchors is not None}}, indent=2, default=list))
            print(f"training {mcfg.arch}{'' if mcfg.with_recon else ' (no recon)'} preset={cfg.preset} "
                  f"{model.num_parameters() / 1e6:.2f} M params on {device} x{d.world}: "
                  f"{len(train_ds)} train / {len(val_ds)} val windows ({split.val_mode})")
        self.log = open(out_dir / "metrics.jsonl", "a") if d.main else None
        self.budget_s = cfg.max_minutes * 60 if cfg.max_minutes else math.inf
        self.started = time.perf_counter() - self.state["elapsed_s"]
        # a resumed run that had already stopped stays stopped
        self.stop_reason: str | None = ("max_epochs" if self.state["epoch"] >= cfg.max_epochs else
                                        "early_stopping" if self.state["bad_epochs"] >= cfg.patience else None)

    @property
    def done(self) -> bool:
        return self.stop_reason is not None

    def run_epoch(self) -> dict:
        """One epoch and its validation; returns the epoch's record (metrics.jsonl's line)."""
        cfg, mcfg, d, model, device, state = self.cfg, self.mcfg, self.dist, self.model, self.device, self.state
        epoch = state["epoch"]
        if self.sampler is not None:
            self.sampler.set_epoch(epoch)
        self.ddp_model.train()
        bar = progress_bar(self.loader, desc=f"epoch {epoch}", enabled=d.main, leave=False, dynamic_ncols=True)
        sums = {"total": 0.0, "recon": 0.0, "kl": 0.0, "coord": 0.0, "accuracy_nll": 0.0}
        batches = 0
        for batch in bar:
            fpp, coords, gmp = _batch_to(batch, device)
            fpp = photometric_jitter(fpp, self.generator, cfg.augment)
            steps = pick_decode_steps(mcfg.seq_len, self.decode_steps, self.generator)
            beta = self.annealing.step()
            out = self.ddp_model(fpp, decode_steps=steps, offsets=_offsets(batch, device))
            terms = model.loss(out, coords, gmp, beta)
            self.optimiser.zero_grad(set_to_none=True)
            terms.total.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
            self.optimiser.step()
            state["step"] += 1
            batches += 1
            values = {key: float(value.detach()) for key, value in terms._asdict().items()}
            for key, value in values.items():
                sums[key] += value
            bar.set_postfix(loss=f"{values['total']:.4f}", coord=f"{values['coord']:.4f}",
                            recon=f"{values['recon']:.4f}", kl=f"{values['kl']:.4f}", beta=f"{beta:.2f}")
            if time.perf_counter() - self.started > self.budget_s and state["epoch"] >= cfg.min_epochs:
                break
        # Early stopping watches the paper's loss at the final beta = 1, so that epochs compare
        # on one scale while beta anneals; the accuracy head's NLL is left out, so an
        # over-confident variance head cannot stop the localiser's training.
        val = evaluate_loss(model, self.val_loader, device, beta=1.0)
        val_total = all_mean(val["recon"] + mcfg.kl_weight * val["kl"] + val["coord"], d, device)
        state["epoch"] += 1
        state["elapsed_s"] = time.perf_counter() - self.started
        improved = val_total < state["best_val"]
        if improved:
            state["best_val"], state["bad_epochs"] = val_total, 0
        else:
            state["bad_epochs"] += 1
        if self.plateau is not None:
            self.plateau.step(val_total)
        record = {"epoch": epoch, "step": state["step"], "beta": self.annealing.beta(),
                  "lr": self.optimiser.param_groups[0]["lr"],
                  "elapsed_s": round(state["elapsed_s"], 2),
                  **{f"train_{k}": v / max(batches, 1) for k, v in sums.items()},
                  **{f"val_{k}": v for k, v in val.items()}, "val_total": val_total, "best": improved}
        if self.log is not None:  # the main process's
            self.log.write(json.dumps(record) + "\n")
            self.log.flush()
            print(f"epoch {epoch}: train {record['train_total']:.4f} (coord {record['train_coord']:.4f}) "
                  f"val {val_total:.4f} (coord {val['coord']:.4f}){' *' if improved else ''} "
                  f"[{state['elapsed_s']:.0f} s]")
            meta = {**self.extra, "epoch": epoch, "step": state["step"], "val_loss": val_total}
            if improved:
                save_checkpoint(self.out_dir / "best.safetensors", model, meta)
            save_checkpoint(self.out_dir / "last.safetensors", model, meta)
            _save_state(self.out_dir, self.optimiser, self.annealing, state, self.plateau)
        if state["bad_epochs"] >= cfg.patience:
            self.stop_reason = "early_stopping"
        elif state["elapsed_s"] > self.budget_s and state["epoch"] >= cfg.min_epochs:
            self.stop_reason = "time_budget"
        elif state["epoch"] >= self.max_epochs:
            self.stop_reason = "max_epochs"
        return record

    def close(self) -> None:
        if self.log:
            self.log.close()
            self.log = None
        if self.dist.world > 1 and dist.is_initialized():
            dist.barrier()
            dist.destroy_process_group()

    def finish(self) -> dict:
        """Close the loop, calibrate the accuracy radius of best.safetensors and write summary.json."""
        self.close()
        d, state, out_dir = self.dist, self.state, self.out_dir
        accuracy_scale = 1.0
        if d.main and (out_dir / "best.safetensors").is_file():
            best, best_extra = load_checkpoint(out_dir / "best.safetensors", map_location=str(self.device))
            accuracy_scale = fit_accuracy_scale(best, self.val_loader, self.device)
            save_checkpoint(out_dir / "best.safetensors", best, {**best_extra, "accuracy_scale": accuracy_scale})
            print(f"accuracy radius calibrated on validation: x{accuracy_scale:.2f}")
        summary = {"best_val_loss": state["best_val"], "accuracy_scale": accuracy_scale, "epochs": state["epoch"],
                   "steps": state["step"], "wall_s": round(state["elapsed_s"], 1),
                   "stop_reason": self.stop_reason or "stopped", "run_dir": str(out_dir),
                   "world_size": d.world, "device": str(self.device),
                   "parameters": self.model.num_parameters()}
        if d.main:
            (out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
            print(f"done: {summary['stop_reason']} after {state['epoch']} epochs, best val {state['best_val']:.4f}, "
                  f"{state['elapsed_s']:.0f} s -> {out_dir / 'best.safetensors'}")
        return summary


def train(cfg: TrainConfig) -> dict:
    """Train and return a summary (best val loss, epochs, wall time, paths)."""
    trainer = Trainer(cfg)
    try:
        while not trainer.done:
            trainer.run_epoch()
    finally:
        trainer.close()
    return trainer.finish()


def _save_state(out_dir: Path, optimiser, annealing: KLAnnealing, state: dict, plateau=None) -> None:
    """Optimiser and loop state beside last.safetensors; plain tensors and numbers only, so
    it loads with weights_only=True."""
    payload = {"optimiser": optimiser.state_dict(), "annealing": annealing.state_dict(),
               "plateau": plateau.state_dict() if plateau is not None else {},
               "state": {k: float(v) if isinstance(v, float) else v for k, v in state.items()},
               "torch_rng": torch.get_rng_state()}
    tmp = out_dir / "last.state.pt.tmp"
    torch.save(payload, tmp)
    os.replace(tmp, out_dir / "last.state.pt")


def _resume(out_dir: Path, model: STRM, optimiser, annealing: KLAnnealing, state: dict, device, plateau=None) -> dict:
    ckpt, state_file = out_dir / "last.safetensors", out_dir / "last.state.pt"
    if not ckpt.is_file() or not state_file.is_file():
        raise FileNotFoundError(f"--resume needs {ckpt} and {state_file}")
    loaded, _ = load_checkpoint(ckpt)
    if loaded.cfg != model.cfg:
        raise ValueError(f"{ckpt} was trained with another model config; resume with the same preset and flags")
    model.load_state_dict(loaded.state_dict())
    payload = torch.load(state_file, map_location=device, weights_only=True)
    optimiser.load_state_dict(payload["optimiser"])
    annealing.load_state_dict(payload["annealing"])
    if plateau is not None and payload.get("plateau"):
        plateau.load_state_dict(payload["plateau"])
    torch.set_rng_state(payload["torch_rng"].cpu())
    restored = {**state, **payload["state"]}
    print(f"resumed from epoch {restored['epoch']} step {restored['step']} (best val {restored['best_val']:.4f})")
    return restored
