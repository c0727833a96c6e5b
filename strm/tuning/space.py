"""A search space in YAML -> the parameters of a trial (pure; Ray's sampling objects only in `to_ray`)."""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import Any, NamedTuple

from strm.bundle.manifest import SERVING_FIELDS
from strm.models.model import STRMConfig
from strm.training.train import MODEL_FIELDS_FROM_DATA, PRESETS, TrainConfig

KINDS = ("loguniform", "uniform", "quniform", "randint", "choice")
# TrainConfig fields a search may set; the rest of a trial's parameters are model (STRMConfig) fields.
TRAIN_PARAMS = frozenset({"lr", "batch_size", "kl_anneal_steps", "decode_steps", "augment", "window_mode", "arch",
                          "rnn_cell", "with_recon", "stride", "patience", "lr_plateau_patience"})
MODEL_PARAMS = frozenset(STRMConfig.__dataclass_fields__) - MODEL_FIELDS_FROM_DATA
# What the served fix's pipeline takes from a configuration: tracker.NAME (TrackerSettings) and map.NAME
# (the latent map's MapSettings), kept by `strm export` (strm.bundle.manifest.SERVING_FIELDS).
SERVING_PARAMS = frozenset(f"{part}.{name}" for part, names in SERVING_FIELDS.items() for name in names)
# Fixed training fields of `base`, beside the preset.
BASE_FIELDS = TRAIN_PARAMS | {"preset", "max_epochs", "max_minutes", "min_epochs", "val_fraction"}


class SearchSpaceError(ValueError):
    """A search-space file that cannot be searched; the message names the file and the entry."""


class Param(NamedTuple):
    name: str
    kind: str  # one of KINDS, or "fixed"
    args: tuple  # (low, high), (low, high, step), the choices, or (value,)


class SearchSpace(NamedTuple):
    base: dict  # fixed TrainConfig fields every trial starts from (preset, arch, ...)
    params: tuple[Param, ...]
    initial: tuple[dict, ...]  # configurations evaluated first
    source: str


def default_space_path() -> Path:
    return Path(str(resources.files("strm.tuning") / "default_space.yaml"))


def load_space(path: str | Path | None = None) -> SearchSpace:
    import yaml

    path = Path(path) if path is not None else default_space_path()
    try:
        doc = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise SearchSpaceError(f"{path}: not a readable YAML file ({exc})") from None
    return parse_space(doc, str(path))


def parse_space(doc: Any, source: str = "<space>") -> SearchSpace:
    if not isinstance(doc, dict) or not isinstance(doc.get("params"), dict) or not doc["params"]:
        raise SearchSpaceError(f"{source}: wants a mapping with a non-empty 'params' mapping")
    unknown = sorted(set(doc) - {"base", "params", "initial"})
    if unknown:
        raise SearchSpaceError(f"{source}: unknown top-level key(s) {unknown} (base, params, initial)")
    base = doc.get("base") or {}
    if not isinstance(base, dict) or sorted(set(base) - BASE_FIELDS):
        raise SearchSpaceError(f"{source}: base: unknown field(s) {sorted(set(base) - BASE_FIELDS)}; "
                               f"allowed: {sorted(BASE_FIELDS)}")
    if base.get("preset", "medium") not in PRESETS:
        raise SearchSpaceError(f"{source}: base.preset: {base['preset']!r} is not one of {sorted(PRESETS)}")
    params = tuple(_param(name, spec, source) for name, spec in doc["params"].items())
    names = {p.name for p in params}
    initial = doc.get("initial") or []
    if not isinstance(initial, list) or not all(isinstance(point, dict) for point in initial):
        raise SearchSpaceError(f"{source}: initial: wants a list of mappings")
    fixed = {p.name: p.args[0] for p in params if p.kind == "fixed"}
    searched = names - set(fixed)
    points = []
    for k, point in enumerate(initial):
        extra = sorted(set(point) - names)
        if extra:
            raise SearchSpaceError(f"{source}: initial[{k}]: {extra} are not parameters of the space")
        clash = sorted(name for name in set(point) & set(fixed) if point[name] != fixed[name])
        if clash:
            raise SearchSpaceError(f"{source}: initial[{k}]: {clash} differ from the space's fixed value(s) "
                                   f"{ {name: fixed[name] for name in clash} }")
        missing = sorted(searched - set(point))
        if missing:
            raise SearchSpaceError(f"{source}: initial[{k}]: wants a value for every searched parameter; "
                                   f"missing {missing}")
        # the searcher sees the searched parameters only: a fixed one is in every trial anyway
        points.append({name: value for name, value in point.items() if name in searched})
    return SearchSpace(dict(base), params, tuple(points), source)


def _param(name: str, spec: Any, source: str) -> Param:
    where = f"{source}: params.{name}"
    if name not in TRAIN_PARAMS | MODEL_PARAMS | SERVING_PARAMS:
        raise SearchSpaceError(f"{where}: not a searchable training or model field, nor tracker.NAME or map.NAME of "
                               "the served fix")
    if not isinstance(spec, dict):
        return Param(name, "fixed", (spec,))
    if len(spec) != 1 or next(iter(spec)) not in KINDS:
        raise SearchSpaceError(f"{where}: wants one of {{{', '.join(KINDS)}}}: [...], got {spec!r}")
    kind, args = next(iter(spec.items()))
    if not isinstance(args, list) or not args:
        raise SearchSpaceError(f"{where}: {kind} wants a list")
    if kind == "choice":
        return Param(name, kind, tuple(args))
    if not all(isinstance(a, (int, float)) and not isinstance(a, bool) for a in args):
        raise SearchSpaceError(f"{where}: {kind} wants numbers, got {args!r}")
    want = 3 if kind == "quniform" else 2
    if len(args) != want or not args[0] < args[1]:
        raise SearchSpaceError(f"{where}: {kind} wants [low, high{', step' if want == 3 else ''}] with low < high")
    if kind == "loguniform" and args[0] <= 0:
        raise SearchSpaceError(f"{where}: loguniform wants a positive low end")
    if kind == "randint" and not all(isinstance(a, int) for a in args):
        raise SearchSpaceError(f"{where}: randint wants integers")
    return Param(name, kind, tuple(args))


def to_ray(space: SearchSpace) -> dict:
    """Ray Tune's param_space for the space's parameters."""
    from ray import tune

    make = {"loguniform": lambda a: tune.loguniform(*a), "uniform": lambda a: tune.uniform(*a),
            "quniform": lambda a: tune.quniform(*a), "randint": lambda a: tune.randint(a[0], a[1] + 1),
            "choice": lambda a: tune.choice(list(a)), "fixed": lambda a: a[0]}
    return {p.name: make[p.kind](p.args) for p in space.params}


def serving_params(params: dict) -> dict[str, dict]:
    """A trial's tracker.NAME and map.NAME parameters -> {"tracker": {...}, "map": {...}} (the parts it sets)."""
    out: dict[str, dict] = {}
    for key, value in params.items():
        if key in SERVING_PARAMS:
            part, name = key.split(".", 1)
            out.setdefault(part, {})[name] = value
    return out


def trial_config(space: SearchSpace, params: dict, **fields) -> TrainConfig:
    """The TrainConfig of one trial: the space's base, then the trial's parameters, then `fields`."""
    train = {k: v for k, v in params.items() if k in TRAIN_PARAMS}
    model = {k: v for k, v in params.items() if k in MODEL_PARAMS}
    model.update(fields.pop("model_overrides", {}))
    return TrainConfig(**{**space.base, **train, **fields}, model_overrides=model, serving=serving_params(params))


def best_config_document(space: SearchSpace, params: dict) -> dict:
    """best.json's "train" and "model" objects, and "serving" where the space searched the served fix's
    settings, as `strm train --config` reads them."""
    train = {**space.base, **{k: v for k, v in params.items() if k in TRAIN_PARAMS}}
    model = {k: v for k, v in params.items() if k in MODEL_PARAMS}
    serving = serving_params(params)
    return {"train": train, "model": model, **({"serving": serving} if serving else {})}

