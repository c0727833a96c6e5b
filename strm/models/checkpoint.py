"""Model checkpoints: one safetensors file whose metadata carries the JSON STRMConfig.

safetensors holds raw tensors only, so loading never unpickles anything. The config rides in
the file's metadata, so weights and config cannot drift apart.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from strm.bundle.errors import CheckpointError
from strm.models.model import STRM, STRMConfig

FORMAT = "strm.checkpoint.v1"  # on disk in every checkpoint written: never follows a module rename


def save_checkpoint(path: str | os.PathLike, model: STRM, extra: dict | None = None) -> Path:
    """Write atomically: a crash mid-write never leaves a truncated file under `path`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    metadata = {"format": FORMAT, "config": model.cfg.to_json(), "extra": json.dumps(extra or {})}
    tensors = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    tmp = path.with_name(path.name + ".tmp")
    save_file(tensors, str(tmp), metadata=metadata)
    os.replace(tmp, path)
    return path


def read_checkpoint_metadata(path: str | os.PathLike) -> tuple[STRMConfig, dict]:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        from safetensors import safe_open

        with safe_open(str(path), framework="pt") as fh:
            metadata = fh.metadata() or {}
    except (SafetensorError, OSError, ValueError) as exc:
        raise CheckpointError(f"{path}: not a readable safetensors checkpoint ({exc})") from exc
    if metadata.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not an STRM checkpoint (metadata format={metadata.get('format')!r})")
    try:
        config = STRMConfig.from_dict(json.loads(metadata["config"]))
        extra = json.loads(metadata.get("extra", "{}"))
    except (KeyError, ValueError, TypeError) as exc:
        raise CheckpointError(f"{path}: checkpoint config is invalid ({exc})") from exc
    return config, extra


def load_checkpoint(path: str | os.PathLike, map_location: str = "cpu") -> tuple[STRM, dict]:
    """Return (model in eval mode, extra metadata)."""
    config, extra = read_checkpoint_metadata(path)
    try:
        tensors = load_file(str(path), device=map_location)
    except (SafetensorError, OSError, ValueError) as exc:
        raise CheckpointError(f"{path}: checkpoint tensors are unreadable ({exc})") from exc
    model = STRM(config)
    try:
        model.load_state_dict(tensors, strict=True)
    except RuntimeError as exc:
        raise CheckpointError(f"{path}: tensors do not match the config: {exc}") from exc
    model.eval()
    return model, extra
