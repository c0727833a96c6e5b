"""A place descriptor trained for place recognition: which recorded frame was taken here?

Read top to bottom:
  PlaceConfig   - every hyper-parameter
  PlaceNet      - frame -> unit descriptor: a small conv encoder, then MixVPR-style feature mixing
                  (an MLP over each channel's spatial map, then projections of channels and of space)
  pairs         - positives: frames of *other* drives within pos_m and pos_deg; false negatives masked
  train_place   - InfoNCE over a batch of (anchor, positive) pairs, early stopping on the validation
                  drive's recall (its frames looked up among the training frames)
  export_place  - place.onnx: fpp (N, 3, H, W) in [0, 1] -> descriptor (N, D), unit length

The STRM's encoder mu is trained to reconstruct the satellite view and regress the position, not
to tell places apart on a new day; this network is trained for exactly that, with the day-to-day
changes (light, traffic, a lateral offset) between the two frames of each positive pair.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

PLACE_FILE = "place.onnx"
__all__ = ["PLACE_FILE", "PlaceConfig", "PlaceNet", "export_place", "train_place"]


@dataclass
class PlaceConfig:
    fpp_size: tuple[int, int] = (64, 64)  # (height, width)
    channels: tuple[int, ...] = (32, 64, 128, 128)  # conv stages; all but the last halve the size
    mix_blocks: int = 2
    out_channels: int = 32  # MixVPR's channel projection
    out_rows: int = 8  # ... and its spatial projection: descriptor = out_channels x out_rows
    pos_m: float = 5.0  # a positive: another drive's frame within this distance ...
    pos_deg: float = 30.0  # ... and heading
    neg_m: float = 20.0  # frames nearer than this (and within pos_deg) are never a negative
    batch: int = 96
    lr: float = 1e-3
    temperature: float = 0.07
    epochs: int = 40
    steps_per_epoch: int = 60
    patience: int = 5
    seed: int = 0

    @property
    def dim(self) -> int:
        return self.out_channels * self.out_rows


class FeatureMixer(nn.Module):
    """MixVPR's block: an MLP over the flattened spatial map of every channel, residual."""

    def __init__(self, positions: int):
        super().__init__()
        self.norm = nn.LayerNorm(positions)
        self.mlp = nn.Sequential(nn.Linear(positions, positions), nn.ReLU(), nn.Linear(positions, positions))

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (N, C, P)
        return x + self.mlp(self.norm(x))


class PlaceNet(nn.Module):
    def __init__(self, cfg: PlaceConfig):
        super().__init__()
        self.cfg = cfg
        layers, c_in = [], 3
        for i, c in enumerate(cfg.channels):
            stride = 2 if i < len(cfg.channels) - 1 else 1
            layers += [nn.Conv2d(c_in, c, 3, stride, 1, bias=False), nn.BatchNorm2d(c), nn.ReLU(inplace=True)]
            c_in = c
        self.encoder = nn.Sequential(*layers)
        h, w = cfg.fpp_size
        down = 2 ** (len(cfg.channels) - 1)
        positions = (h // down) * (w // down)
        self.mixer = nn.Sequential(*[FeatureMixer(positions) for _ in range(cfg.mix_blocks)])
        self.channel_proj = nn.Linear(c_in, cfg.out_channels)
        self.row_proj = nn.Linear(positions, cfg.out_rows)

    def forward(self, fpp: torch.Tensor) -> torch.Tensor:
        x = self.encoder(fpp)  # (N, C, h, w)
        x = self.mixer(x.flatten(2))  # (N, C, P)
        x = self.channel_proj(x.transpose(1, 2))  # (N, P, C')
        x = self.row_proj(x.transpose(1, 2))  # (N, C', R)
        return F.normalize(x.flatten(1), dim=1)  # (N, C' * R)


# ----------------------------------------------------------------------------- data


@dataclass
class PlaceFrames:
    """The dataset's frames of some drives, with local metres and headings for pairing."""

    index: np.ndarray  # (n,) dataset rows
    drive: np.ndarray
    xy: np.ndarray  # (n, 2) metres about the frames' centre
    heading: np.ndarray  # (n,) degrees

    @staticmethod
    def of(data, drives, centre: tuple[float, float] | None = None) -> PlaceFrames:
        from strm.runtime.latent_map import LocalMetres

        ids = [data.drives.index(d) for d in drives]
        index = np.flatnonzero(np.isin(data.drive, ids))
        lat, lon = data.lat[index], data.lon[index]
        local = LocalMetres(*(centre or (float(np.mean(lat)), float(np.mean(lon)))))
        return PlaceFrames(index, np.asarray(data.drive)[index], local.to_xy(lat, lon),
                           np.asarray(data.heading, np.float64)[index])


def _heading_diff(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.abs((a - b + 180.0) % 360.0 - 180.0)


def pairs(frames: PlaceFrames, pos_m: float, pos_deg: float) -> list[np.ndarray]:
    """Per frame, the positions (into `frames`) of its positives: other drives' frames within pos_m and pos_deg."""
    from scipy.spatial import cKDTree

    tree = cKDTree(frames.xy)
    out = []
    for i, near in enumerate(tree.query_ball_point(frames.xy, pos_m)):
        near = np.asarray(near, np.int64)
        ok = (frames.drive[near] != frames.drive[i]) & (_heading_diff(frames.heading[near], frames.heading[i]) <= pos_deg)
        out.append(near[ok])
    return out


def _augment(x: torch.Tensor, rng: np.random.Generator) -> torch.Tensor:
    """Another day's look on (N, 3, H, W) in [0, 1]: gain, gamma, tint, noise, a shift of a pixel or two."""
    n = x.shape[0]
    gain = torch.from_numpy(rng.uniform(0.7, 1.3, (n, 1, 1, 1)).astype(np.float32))
    tint = torch.from_numpy(rng.uniform(0.9, 1.1, (n, 3, 1, 1)).astype(np.float32))
    gamma = torch.from_numpy(rng.uniform(0.8, 1.25, (n, 1, 1, 1)).astype(np.float32))
    x = (x.clamp(1e-4, 1.0) ** gamma) * gain * tint
    x = x + torch.randn_like(x) * float(rng.uniform(0.0, 0.03))
    dx, dy = (int(v) for v in rng.integers(-2, 3, 2))
    return torch.roll(x, shifts=(dy, dx), dims=(2, 3)).clamp(0.0, 1.0)


# ----------------------------------------------------------------------------- training


def recall_at_1(net: PlaceNet, data, query: PlaceFrames, database: PlaceFrames, within_m: float = 10.0,
                batch: int = 256) -> float:
    """Share of the query frames whose most similar database frame lies within `within_m`."""
    q, d = describe(net, data, query.index, batch), describe(net, data, database.index, batch)
    best = np.argmax(q @ d.T, axis=1)
    return float(np.mean(np.hypot(*(query.xy - database.xy[best]).T) <= within_m))


@torch.no_grad()
def describe(net: PlaceNet, data, index: np.ndarray, batch: int = 256) -> np.ndarray:
    net.eval()
    out = []
    for i in range(0, len(index), batch):
        fpp = torch.from_numpy(data.fpp(index[i:i + batch]).astype(np.float32) / 255.0).permute(0, 3, 1, 2)
        out.append(net(fpp).numpy())
    return np.concatenate(out) if out else np.zeros((0, net.cfg.dim), np.float32)


def train_place(dataset: str | Path, out_dir: str | Path, train_drives=None, val_drives=(), cfg: PlaceConfig | None = None,
                max_minutes: float = 30.0, progress=print) -> dict:
    """Train on the dataset's `train_drives` (default: all but `val_drives`), keep the weights with
    the best validation recall@1 (the validation drives' frames looked up among the training frames),
    and write out_dir/{place.pt, place.json, metrics.jsonl}. Returns the summary."""
    from strm.data.dataset import DriveDataset

    cfg = cfg or PlaceConfig()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    with DriveDataset(dataset) as data:
        h, w = data.fpp([0]).shape[1:3]
        if (h, w) != tuple(cfg.fpp_size):
            cfg = PlaceConfig(**{**asdict(cfg), "fpp_size": (h, w)})
        train_drives = [d for d in (train_drives or data.drives) if d not in val_drives]
        train = PlaceFrames.of(data, train_drives)
        positives = pairs(train, cfg.pos_m, cfg.pos_deg)
        anchors = np.array([i for i, p in enumerate(positives) if len(p)])
        if len(anchors) < cfg.batch:
            raise ValueError(f"{dataset}: only {len(anchors)} frames have a positive on another drive "
                             f"(within {cfg.pos_m} m and {cfg.pos_deg} deg); place training needs repeated routes")
        centre = (float(np.mean(data.lat[train.index])), float(np.mean(data.lon[train.index])))
        val = PlaceFrames.of(data, list(val_drives), centre) if val_drives else None
        train = PlaceFrames(train.index, train.drive, PlaceFrames.of(data, train_drives, centre).xy, train.heading)
        images = torch.from_numpy(data.fpp(train.index).astype(np.float32) / 255.0).permute(0, 3, 1, 2)
        net = PlaceNet(cfg)
        opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, cfg.epochs * cfg.steps_per_epoch)
        best, best_epoch, start, history = -1.0, -1, time.perf_counter(), []
        for epoch in range(cfg.epochs):
            net.train()
            losses = []
            for _ in range(cfg.steps_per_epoch):
                a = rng.choice(anchors, cfg.batch, replace=False)
                p = np.array([rng.choice(positives[i]) for i in a])
                # Masked: pairs in the batch that are themselves near each other (not true negatives).
                dist = np.hypot(*(train.xy[a][:, None] - train.xy[p][None]).transpose(2, 0, 1))
                same = (dist < cfg.neg_m) & (_heading_diff(train.heading[a][:, None], train.heading[p][None]) <= 2 * cfg.pos_deg)
                np.fill_diagonal(same, False)
                za = net(_augment(images[a], rng))
                zp = net(_augment(images[p], rng))
                logits = za @ zp.T / cfg.temperature
                logits = logits.masked_fill(torch.from_numpy(same), -1e4)
                target = torch.arange(cfg.batch)
                loss = 0.5 * (F.cross_entropy(logits, target) + F.cross_entropy(logits.T, target))
                opt.zero_grad()
                loss.backward()
                opt.step()
                sched.step()
                losses.append(loss.item())
            score = recall_at_1(net, data, val, train) if val is not None else -float(np.mean(losses))
            record = {"epoch": epoch, "loss": round(float(np.mean(losses)), 4), "val_recall_at_1": round(score, 4),
                      "seconds": round(time.perf_counter() - start, 1)}
            history.append(record)
            improved = score > best
            if improved:
                best, best_epoch = score, epoch
                torch.save(net.state_dict(), out_dir / "place.pt")
            progress(f"epoch {epoch}: loss {record['loss']:.4f} val recall@1 {score:.3f}{' *' if improved else ''} "
                     f"[{record['seconds']:.0f} s]")
            if epoch - best_epoch >= cfg.patience or (time.perf_counter() - start) / 60.0 > max_minutes:
                break
    with open(out_dir / "metrics.jsonl", "w") as f:
        f.writelines(json.dumps(r) + "\n" for r in history)
    summary = {"config": asdict(cfg), "dataset": str(Path(dataset).resolve()), "train_drives": train_drives,
               "val_drives": list(val_drives), "best_epoch": best_epoch, "val_recall_at_1": best,
               "epochs": len(history), "seconds": history[-1]["seconds"] if history else 0.0,
               "parameters": sum(p.numel() for p in PlaceNet(cfg).parameters())}
    (out_dir / "place.json").write_text(json.dumps(summary, indent=2))
    return summary


def load_place(run_dir: str | Path) -> PlaceNet:
    run_dir = Path(run_dir)
    summary = json.loads((run_dir / "place.json").read_text())
    cfg = summary["config"]
    net = PlaceNet(PlaceConfig(**{**cfg, "fpp_size": tuple(cfg["fpp_size"]), "channels": tuple(cfg["channels"])}))
    net.load_state_dict(torch.load(run_dir / "place.pt", map_location="cpu", weights_only=True))
    return net.eval()


def export_place(run_dir: str | Path, out: str | Path) -> Path:
    """place.onnx: fpp (N, 3, H, W) float32 in [0, 1] -> descriptor (N, D), unit length."""
    import warnings

    net = load_place(run_dir)
    h, w = net.cfg.fpp_size
    out = Path(out)
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")
        torch.onnx.export(net, (torch.rand(2, 3, h, w),), str(out), input_names=["fpp"], output_names=["descriptor"],
                          dynamic_axes={"fpp": {0: "batch"}, "descriptor": {0: "batch"}}, opset_version=17,
                          do_constant_folding=True, dynamo=False, external_data=False)
    return out

