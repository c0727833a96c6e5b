"""Export a trained STRM to a bundle: three ONNX graphs + manifest.json.

  encoder.onnx  fpp (N, 3, H, W) float32 in [0, 1]        -> mu (N, D)
  head.onnx     mu (B, L, D), 1 <= L <= seq_len           -> coords (B, L, 2), coord_logvar (B, L, 2), latent (B, L, D)
  decoder.onnx  latent (N, D)                             -> gmp (N, 3, Hg, Wg) in [0, 1]

A slots-mode head (STRMConfig.window_mode "slots") takes each token's offset from its grid time,
`offsets` (B, L), and comes with its streaming halves:
  prefix.onnx   mu (B, S, D), offsets (B, S)              -> cache (N, B, ...): per layer the slots' keys, then
                                                             values (2 n_layer, B, h, S, d/h), or the RNN state (n, B, d)
  step.onnx     mu (B, D), offset (B,), cache_0 .. cache_{N-1}  -> coords (B, 2), coord_logvar (B, 2), latent (B, D),
                                                             token_cache: what the token adds to the cache (N, B, h, 1,
                                                             d/h), or the RNN state after it (n, B, d)
step(newest, prefix(slots)) equals the last row of head(slots + newest). The step takes the cache's
N entries as N inputs (the manifest's cache_entries): the runtime passes views of one array, and no op
in the graph splits (copies) the cache on every frame.

Batch, window length and slot count are dynamic axes.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Literal

import torch
import torch.nn as nn

from strm.bundle.manifest import (
    GRAPH_FILES,
    STEP_GRAPH_FILES,
    BBox,
    BundleManifest,
    BundleMetrics,
    GMPSpec,
    ImageSpec,
    TrackerSettings,
    cache_input_names,
    read_manifest,
    serving_settings,
    sha256_file,
    write_manifest,
)
from strm.models.model import STRM

OPSET = 17


class _Encoder(nn.Module):
    def __init__(self, model: STRM):
        super().__init__()
        self.model = model

    def forward(self, fpp: torch.Tensor) -> torch.Tensor:
        return self.model.encode(fpp)


class _Head(nn.Module):
    def __init__(self, model: STRM):
        super().__init__()
        self.model = model

    def forward(self, mu: torch.Tensor, offsets: torch.Tensor | None = None):
        out = self.model.run_head(mu, offsets)
        return out.coords, out.coord_logvar, out.latent


class _Prefix(nn.Module):
    def __init__(self, model: STRM):
        super().__init__()
        self.model = model

    def forward(self, mu: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
        return self.model.head.prefix(mu, offsets)


class _Step(nn.Module):
    def __init__(self, model: STRM):
        super().__init__()
        self.model = model

    def forward(self, mu: torch.Tensor, offset: torch.Tensor, *cache: torch.Tensor):
        out, token_cache = self.model.head.step_with_cache(mu, offset, cache)
        return out.coords, out.coord_logvar, out.latent, token_cache


class _Decoder(nn.Module):
    def __init__(self, model: STRM):
        super().__init__()
        self.model = model

    def forward(self, latent: torch.Tensor) -> torch.Tensor:
        return self.model.decode(latent)


def _export(module: nn.Module, args: tuple, path: Path, inputs: list[str], outputs: list[str], axes: dict) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation chatter
        torch.onnx.export(
            module,
            args,
            str(path),
            input_names=inputs,
            output_names=outputs,
            dynamic_axes=axes,
            opset_version=OPSET,
            do_constant_folding=True,
            dynamo=False,
            external_data=False,
        )


def export_graphs(model: STRM, out_dir: Path) -> dict[str, Path]:
    cfg = model.cfg
    model = model.eval()
    out_dir = Path(out_dir)
    paths = {key: out_dir / fname for key, fname in GRAPH_FILES.items()}
    h, w = cfg.fpp_size
    with torch.no_grad():
        _export(
            _Encoder(model).eval(), (torch.rand(2, 3, h, w),), paths["encoder"], ["fpp"], ["mu"],
            {"fpp": {0: "batch"}, "mu": {0: "batch"}},
        )
        window = min(cfg.seq_len, 3) if cfg.seq_len > 1 else 1
        head_axes = {name: {0: "batch", 1: "window"} for name in ("mu", "coords", "coord_logvar", "latent")}
        if cfg.window_mode == "slots":
            paths.update({key: out_dir / fname for key, fname in STEP_GRAPH_FILES.items()})
            mu, offsets = torch.randn(2, window, cfg.latent_dim), torch.rand(2, window) - 0.5
            _export(_Head(model).eval(), (mu, offsets), paths["head"], ["mu", "offsets"],
                    ["coords", "coord_logvar", "latent"], {**head_axes, "offsets": {0: "batch", 1: "window"}})
            slots = max(window - 1, 1)
            _export(_Prefix(model).eval(), (mu[:, :slots], offsets[:, :slots]), paths["prefix"], ["mu", "offsets"],
                    ["cache"], {"mu": {0: "batch", 1: "slots"}, "offsets": {0: "batch", 1: "slots"},
                                "cache": _cache_axes(cfg)})
            entries = tuple(model.head.prefix(mu[:, :slots], offsets[:, :slots]))
            names = cache_input_names(len(entries))
            entry_axes = {k - 1: v for k, v in _cache_axes(cfg).items()}
            _export(_Step(model).eval(), (mu[:, -1], offsets[:, -1], *entries), paths["step"], ["mu", "offset", *names],
                    ["coords", "coord_logvar", "latent", "token_cache"],
                    {"mu": {0: "batch"}, "offset": {0: "batch"}, **{name: entry_axes for name in names},
                     **{name: {0: "batch"} for name in ("coords", "coord_logvar", "latent")},
                     "token_cache": {1: "batch"}})
        else:
            _export(_Head(model).eval(), (torch.randn(2, window, cfg.latent_dim),), paths["head"], ["mu"],
                    ["coords", "coord_logvar", "latent"], head_axes)
        if model.decoder is not None:
            _export(
                _Decoder(model).eval(), (torch.randn(2, cfg.latent_dim),), paths["decoder"], ["latent"], ["gmp"],
                {"latent": {0: "batch"}, "gmp": {0: "batch"}},
            )
        else:
            paths["decoder"] = _write_no_decoder(out_dir / GRAPH_FILES["decoder"], cfg.latent_dim)
    model.eval()  # the exporter restores each wrapper's mode, and a fresh wrapper starts in train mode
    return paths


def _cache_axes(cfg) -> dict[int, str]:
    """The dynamic axes of a head cache: (2 n_layer, batch, h, slots, d/h), or the RNN's (n, batch, d)."""
    return {1: "batch", 3: "slots"} if cfg.arch == "transformer" else {1: "batch"}


def cache_entries(cfg) -> int:
    """N, the entries of a slots-mode head's cache along its axis 0."""
    if cfg.arch == "transformer":
        return 2 * cfg.n_layer
    return cfg.rnn_layers * (2 if cfg.rnn_cell == "lstm" else 1)


def _write_no_decoder(path: Path, latent_dim: int) -> Path:
    """A model trained without reconstruction has no decoder. The bundle still carries a
    decoder graph, so every bundle has the same three files, but it yields an empty batch of
    images: consumers check manifest.with_recon before asking for a GMP."""
    import onnx
    from onnx import TensorProto, helper

    inp = helper.make_tensor_value_info("latent", TensorProto.FLOAT, ["batch", latent_dim])
    out = helper.make_tensor_value_info("gmp", TensorProto.FLOAT, ["batch", 0])
    shape = helper.make_node("Shape", ["latent"], ["shape"], start=0, end=1)
    zero = helper.make_tensor("zero", TensorProto.INT64, [1], [0])
    concat = helper.make_node("Concat", ["shape", "zero"], ["out_shape"], axis=0)
    fill = helper.make_node("ConstantOfShape", ["out_shape"], ["gmp"], value=helper.make_tensor("v", TensorProto.FLOAT, [1], [0.0]))
    graph = helper.make_graph([shape, concat, fill], "no_decoder", [inp], [out], initializer=[zero])
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)]), str(path))
    return path


def export_bundle(
    model: STRM,
    out_dir: str | os.PathLike,
    name: str = "region",
    version: int = 1,
    region_bbox: tuple[float, float, float, float] | None = None,
    metrics: BundleMetrics | None = None,
    accuracy_scale: float = 1.0,
) -> Path:
    """Write a complete bundle directory. It appears under `out_dir` only once complete."""
    cfg = model.cfg
    if cfg.norm_bbox is None:
        raise ValueError("the model's config has no norm_bbox; a bundle cannot map coordinates to lat/lon")
    out_dir = Path(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=out_dir.parent))
    try:
        paths = export_graphs(model, staging)
        norm = BBox(**dict(zip(("min_lat", "min_lon", "max_lat", "max_lon"), cfg.norm_bbox)))
        region = BBox(**dict(zip(("min_lat", "min_lon", "max_lat", "max_lon"), region_bbox))) if region_bbox else norm
        manifest = BundleManifest(
            name=name,
            version=version,
            arch=cfg.arch,
            region_bbox=region,
            norm_bbox=norm,
            fpp=ImageSpec(height=cfg.fpp_size[0], width=cfg.fpp_size[1]),
            gmp=GMPSpec(height=cfg.gmp_size[0], width=cfg.gmp_size[1], meters_per_pixel=cfg.gmp_meters_per_pixel),
            seq_len=cfg.seq_len,
            head_mode=cfg.window_mode,
            cache_entries=cache_entries(cfg) if cfg.window_mode == "slots" else None,
            step_token_cache=cfg.window_mode == "slots",
            frame_interval_s=cfg.frame_interval_s,
            latent_dim=cfg.latent_dim,
            with_recon=cfg.with_recon,
            accuracy_scale=accuracy_scale,
            config=cfg.to_dict(),
            metrics=metrics or BundleMetrics(),
            files={p.name: sha256_file(p) for p in paths.values()},
        )
        write_manifest(staging, manifest)
        if out_dir.exists():
            shutil.rmtree(out_dir)
        os.replace(staging, out_dir)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return out_dir


def attach_place(bundle_dir: str | Path, run_dir: str | Path):
    """Put a `strm place train` run's descriptor into the bundle as place.onnx, listed in the manifest."""
    import json

    from strm.bundle.manifest import PlaceSpec
    from strm.models.place import PLACE_FILE, export_place

    bundle_dir, run_dir = Path(bundle_dir), Path(run_dir)
    if not (run_dir / "place.json").is_file():
        raise FileNotFoundError(f"{run_dir}: not a place run (no place.json; `strm place train` writes one)")
    summary = json.loads((run_dir / "place.json").read_text())
    path = export_place(run_dir, bundle_dir / PLACE_FILE)
    m = read_manifest(bundle_dir)
    if tuple(summary["config"]["fpp_size"]) != (m.fpp.height, m.fpp.width):
        raise ValueError(f"{run_dir}: the place descriptor takes {tuple(summary['config']['fpp_size'])} frames, the "
                         f"bundle's encoder {(m.fpp.height, m.fpp.width)}")
    spec = PlaceSpec(dim=int(summary["config"]["out_channels"]) * int(summary["config"]["out_rows"]),
                     training={k: summary[k] for k in ("dataset", "train_drives", "val_drives", "val_recall_at_1",
                                                       "epochs", "parameters")})
    write_manifest(bundle_dir, m.model_copy(update={"place": spec, "files": {**m.files, PLACE_FILE: sha256_file(path)}}))
    return spec


def export_checkpoint(checkpoint: str | Path, out_dir: str | Path, name: str = "region", version: int = 1,
                      latent_map: bool = True, dataset: str | Path | None = None, descriptor: str = "auto",
                      tracker: bool | None = None, region_dir: str | Path | None = None,
                      map_refine: bool | None = None, calibrate: bool = True,
                      serving: dict | None = None, dem: str | Path | Literal[False] | None = None,
                      place: str | Path | None = None, tracker_profile: str = "auto",
                      map_held_out: bool = False, fit_drives: Sequence[str] | None = None) -> tuple[Path, STRM]:
    """A `strm train` checkpoint -> bundle, carrying what training stored beside the weights:
    the region box and the accuracy scale fitted on validation. With `latent_map`, the frames
    of the training dataset (`dataset`, by default the one training recorded, when it is still
    there) become the bundle's latent map (looked up by `descriptor`), calibrated on the run's
    validation drive and never holding its test drives; it refines the head's fixes when
    `map_refine`, or with None when that beats the head there. With `tracker` the bundle also gets the
    region's image as a ground map and the tracker over it (strm.export.tracker_builder); with None,
    whenever the dataset has a camera model and the tracker beats the fixes before it on the
    validation drive. What the run's configuration fixed of the map and the tracker (its "serving"
    settings, strm.bundle.manifest.serving_settings) is kept, and only the rest is fitted; an explicit
    `descriptor` or `map_refine` wins over it, and so does each field `serving` names ({"map": {...},
    "tracker": {...}}, as best.json of `strm tune` carries it): the served fix's settings do not touch
    the weights, so a search of them applies to a model trained before. The tracker meets rays with the
    ground's heights from `dem` (a GeoTIFF, any CRS; None: the region folder's dem.tif when it has one;
    False: flat ground), starting from the settings of `tracker_profile`
    (strm.export.tracker_builder.TRACKER_PROFILES; "auto": each profile the camera's height allows, the one
    that localises the validation drive best kept). With `place` (a `strm place train` run directory) the
    bundle carries its place descriptor (place.onnx), which the latent map may be looked up by. With `map_held_out` the map also
    holds the drives the run held out of training (a validation day, not a test day): the served fix is
    fitted on each of them against the map without it, and a day like it is there when served.
    `fit_drives` names the dataset's drives the served fix is fitted on instead of the run's held-out
    ones (several days: a radius fitted on one day's weather reports another's poorly). Without
    `calibrate` nothing is
    fitted or chosen on the validation drive: the map (by mu, unless `descriptor` or the run says
    otherwise) and the tracker (with None, whenever the dataset has a camera model) keep their
    settings. Returns (bundle_dir, model)."""
    from strm.models.checkpoint import load_checkpoint

    model, extra = load_checkpoint(checkpoint)
    run_serving = serving_settings(extra.get("serving") or {}, f"{checkpoint}: serving")
    given = serving_settings(serving or {}, "serving")
    serving = {part: {**run_serving.get(part, {}), **given.get(part, {})} for part in {*run_serving, *given}}
    fixed_map = dict(serving.get("map", {}))  # what is left once descriptor and refine are out: k, temperature, gates
    run_descriptor, run_refine = fixed_map.pop("descriptor", "auto"), fixed_map.pop("refine", None)
    descriptor = run_descriptor if descriptor == "auto" else descriptor
    map_refine = run_refine if map_refine is None else map_refine
    region = extra.get("region_bbox")
    data_path = Path(dataset or extra.get("dataset") or "")
    if dataset is not None and not data_path.is_file():
        raise FileNotFoundError(f"{dataset}: no such dataset for the latent map")
    with_map = latent_map and data_path.is_file()
    out_dir = Path(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    # Built beside the target and moved into place whole, so no reader sees a bundle without its map.
    staging = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=out_dir.parent))
    try:
        bundle = export_bundle(model, staging / "bundle", name=name, version=version,
                               region_bbox=tuple(region) if region else None,
                               accuracy_scale=float(extra.get("accuracy_scale", 1.0)))
        if place is not None:
            attach_place(bundle, place)
        if with_map:
            from strm.data.dataset import DriveDataset
            from strm.export.map_builder import add_latent_map, calibration_drives

            with DriveDataset(data_path) as data:
                calibration = calibration_drives(data, extra) if calibrate else []
                if fit_drives:
                    missing = [d for d in fit_drives if d not in data.drives]
                    if missing:
                        raise ValueError(f"--fit-drives {missing}: not drives of {data_path}")
                    calibration = list(fit_drives)
                camera = data.info.camera
            unmapped = [] if map_held_out else list(extra.get("test_drives", []))
            add_latent_map(bundle, data_path, unmapped, calibration, descriptor, map_refine,
                           fixed_map)
            if tracker or (tracker is None and camera is not None):
                from strm.export.tracker_builder import TRACKER_PROFILES, add_tracker, calibrated_auc, tracker_profiles

                if dem is None:
                    from strm.data.dataset import DriveDataset
                    from strm.data.geo import region_dem

                    with DriveDataset(data_path) as data:
                        found_region = region_dir or data.info.region_dir
                    dem = region_dem(found_region) if found_region and Path(found_region).is_dir() else None
                # Nothing to choose by without a validation drive: the first (aerial, for "auto"). With several,
                # each is fitted on its own copy and the one that localises the validation drive best is kept.
                profiles = tracker_profiles(tracker_profile, camera)[:None if calibration else 1]
                tried = {}
                for profile in profiles:
                    target = bundle if len(profiles) == 1 else staging / f"tracker-{profile}"
                    if target != bundle:
                        shutil.copytree(bundle, target)
                    settings = TrackerSettings(**{**TRACKER_PROFILES[profile], **serving.get("tracker", {})})
                    add_tracker(target, data_path, region_dir, unmapped, calibration, settings,
                                force=bool(tracker), dem=dem or None, profile=profile)
                    tried[profile] = calibrated_auc(target)
                if len(profiles) > 1:
                    best = max(tried, key=lambda p: tried[p])
                    shutil.rmtree(bundle)
                    os.replace(staging / f"tracker-{best}", bundle)
                    kept = read_manifest(bundle)
                    if kept.tracker is not None:  # what each profile reached on the validation drive
                        write_manifest(bundle, kept.model_copy(update={"tracker": kept.tracker.model_copy(update={
                            "calibration": {**kept.tracker.calibration, "profiles_auc": tried}})}))
        elif tracker:
            raise ValueError("the tracker draws its proposals from the latent map: it needs the training dataset")
        if out_dir.exists():
            shutil.rmtree(out_dir)
        os.replace(bundle, out_dir)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return out_dir, model
