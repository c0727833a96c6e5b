import pickle

import pytest
import torch
from safetensors.torch import save_file

from strm.bundle.errors import CheckpointError
from strm.export.testing import tiny_config as tiny
from strm.models.checkpoint import load_checkpoint, save_checkpoint
from strm.models.model import STRM


def test_round_trip_keeps_weights_config_and_extra(tmp_path):
    model = STRM(tiny(arch="rnn", norm_bbox=(48.0, 16.0, 48.1, 16.1)))
    path = save_checkpoint(tmp_path / "m.safetensors", model, extra={"region_bbox": [48.0, 16.0, 48.1, 16.1]})
    loaded, extra = load_checkpoint(path)
    assert loaded.cfg == model.cfg and extra["region_bbox"] == [48.0, 16.0, 48.1, 16.1]
    for (k, a), (_, b) in zip(model.state_dict().items(), loaded.state_dict().items()):
        torch.testing.assert_close(a, b, msg=k)
    assert not loaded.training


def test_missing_file(tmp_path):
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "nope.safetensors")


def test_truncated_file(tmp_path):
    path = save_checkpoint(tmp_path / "m.safetensors", STRM(tiny()))
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="m.safetensors"):
        load_checkpoint(path)


def test_pickle_is_refused_not_unpickled(tmp_path):
    class Boom:
        def __reduce__(self):
            return (exec, ("raise SystemExit('unpickled!')",))

    path = tmp_path / "evil.safetensors"
    path.write_bytes(pickle.dumps(Boom()))
    with pytest.raises(CheckpointError, match="not a readable safetensors"):
        load_checkpoint(path)


def test_foreign_safetensors_without_strm_metadata(tmp_path):
    path = tmp_path / "foreign.safetensors"
    save_file({"w": torch.zeros(3)}, str(path), metadata={"format": "pt"})
    with pytest.raises(CheckpointError, match="not an STRM checkpoint"):
        load_checkpoint(path)


def test_tensors_not_matching_config(tmp_path):
    path = save_checkpoint(tmp_path / "m.safetensors", STRM(tiny()))
    # Same metadata, other architecture's tensors.
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as fh:
        meta = fh.metadata()
    other = STRM(tiny(arch="rnn")).state_dict()
    save_file({k: v.contiguous() for k, v in other.items()}, str(path), metadata=meta)
    with pytest.raises(CheckpointError, match="do not match the config"):
        load_checkpoint(path)


def test_the_on_disk_format_name_stays_what_earlier_checkpoints_carry(tmp_path):
    """Checkpoints written before the package split say 'strm.checkpoint.v1' in their metadata; a
    rename of the module must not make every earlier run unreadable."""
    from safetensors import safe_open

    path = save_checkpoint(tmp_path / "ck.safetensors", STRM(tiny()))
    with safe_open(str(path), "pt") as f:
        assert f.metadata()["format"] == "strm.checkpoint.v1"
    load_checkpoint(path)
