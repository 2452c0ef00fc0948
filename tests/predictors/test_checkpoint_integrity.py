"""Checkpoint digests: the shipped checkpoint verifies; flipped bytes inside a
weight, a changed config or a file without a digest are refused, naming the file."""
from __future__ import annotations

import shutil
import struct
import zipfile

import numpy as np
import pytest
import torch

from torchprobe.config import ConfigError
from torchprobe.predictors import make_predictor
from torchprobe.predictors.learned import DEFAULT_CHECKPOINT
from torchprobe.predictors.learned_model import (CHECKPOINT_FORMAT, CHECKPOINT_VERSION, CheckpointError, ModelConfig,
                                                 TrajectoryMLP, checkpoint_digest, load_checkpoint, save_checkpoint)

MISMATCH = "digest mismatch: the file is corrupt or was modified"


def record_span(path, suffix: str) -> tuple[int, int]:
    """(start, length) of the raw bytes of the zip member ending in ``suffix``
    (torch.save stores members uncompressed)."""
    with zipfile.ZipFile(path) as zf:
        info = next(i for i in zf.infolist() if i.filename.endswith(suffix))
        assert info.compress_type == zipfile.ZIP_STORED
    with open(path, "rb") as f:
        f.seek(info.header_offset)
        header = f.read(30)
    assert header[:4] == b"PK\x03\x04"
    name_len, extra_len = struct.unpack("<HH", header[26:30])
    return info.header_offset + 30 + name_len + extra_len, info.file_size


def storage_of(path, key: str) -> str:
    """The zip member name (data/<n>) holding the tensor ``state_dict[key]``, found
    by content (every weight of the checkpoint has its own storage)."""
    target = torch.load(path, map_location="cpu", weights_only=True)["state_dict"][key]
    raw = target.contiguous().view(-1).view(torch.uint8).numpy().tobytes()
    with zipfile.ZipFile(path) as zf:
        hits = [i.filename for i in zf.infolist() if "/data/" in i.filename and zf.read(i) == raw]
    assert len(hits) == 1, hits
    return hits[0].split("/", 1)[1]


def flip(path, key="traj.weight", count=400, offset=1000):
    member = storage_of(path, key)
    start, size = record_span(path, member)
    assert offset + count <= size
    data = bytearray(path.read_bytes())
    for i in range(start + offset, start + offset + count):
        data[i] ^= 0xFF
    path.write_bytes(bytes(data))


@pytest.fixture
def shipped_copy(tmp_path):
    p = tmp_path / "learned_lane_change.pt"
    shutil.copyfile(DEFAULT_CHECKPOINT, p)
    return p


def test_shipped_checkpoint_digest_verifies():
    payload = torch.load(DEFAULT_CHECKPOINT, map_location="cpu", weights_only=True)
    assert payload["format"] == CHECKPOINT_FORMAT and payload["version"] == CHECKPOINT_VERSION
    assert isinstance(payload["sha256"], str) and len(payload["sha256"]) == 64
    assert checkpoint_digest(payload["config"], payload["state_dict"]) == payload["sha256"]
    model, extra = load_checkpoint(DEFAULT_CHECKPOINT, 3, 25)
    assert "metrics" in extra
    make_predictor("learned")  # the default loads


@pytest.mark.parametrize("key,count", [("traj.weight", 400), ("body.0.weight", 1), ("logits.bias", 4)])
def test_flipped_bytes_in_a_weight_are_refused(shipped_copy, key, count):
    before = torch.load(shipped_copy, map_location="cpu", weights_only=True)["state_dict"][key].clone()
    flip(shipped_copy, key, count, offset=0 if key == "logits.bias" else 1000)
    # a plain torch.load does not notice: the weights really changed
    after = torch.load(shipped_copy, map_location="cpu", weights_only=True)["state_dict"][key]
    assert not torch.equal(before.view(torch.uint8), after.view(torch.uint8))
    with pytest.raises(CheckpointError, match=rf"checkpoint .*learned_lane_change.pt: {MISMATCH}"):
        load_checkpoint(shipped_copy)
    with pytest.raises(ConfigError, match=rf"learned.checkpoint: checkpoint .*learned_lane_change.pt: {MISMATCH}"):
        make_predictor("learned", checkpoint=str(shipped_copy))


def test_modified_config_or_weights_refused(tmp_path):
    p = tmp_path / "m.pt"
    save_checkpoint(p, TrajectoryMLP(ModelConfig(hidden=16)))
    load_checkpoint(p)
    good = torch.load(p, weights_only=True)
    for change in (lambda d: d["config"].update(dt=0.2),
                   lambda d: d["state_dict"]["traj.bias"].add_(1e-7),
                   lambda d: d["state_dict"].pop("logits.bias"),
                   lambda d: d["state_dict"].update({"extra.w": torch.zeros(2)})):
        d = torch.load(p, weights_only=True)
        change(d)
        torch.save(d, tmp_path / "bad.pt")
        with pytest.raises(CheckpointError, match=rf"bad.pt: {MISMATCH}"):
            load_checkpoint(tmp_path / "bad.pt")
    assert checkpoint_digest(good["config"], good["state_dict"]) == good["sha256"]


def test_digest_sees_name_dtype_shape_and_bytes():
    cfg = {"a": 1}
    w = torch.arange(6, dtype=torch.float32)
    ref = checkpoint_digest(cfg, {"w": w})
    assert checkpoint_digest(dict(cfg), {"w": w.clone()}) == ref  # deterministic
    assert checkpoint_digest(cfg, {"v": w}) != ref
    assert checkpoint_digest(cfg, {"w": w.view(torch.int32)}) != ref  # same bytes, other dtype
    assert checkpoint_digest(cfg, {"w": w.reshape(2, 3)}) != ref  # same bytes, other shape
    assert checkpoint_digest({"a": 2}, {"w": w}) != ref
    m = torch.arange(6, dtype=torch.float32).reshape(2, 3)
    assert checkpoint_digest(cfg, {"m": m.t()}) == checkpoint_digest(cfg, {"m": m.t().contiguous()})
    # key order does not matter
    assert checkpoint_digest(cfg, {"a": w, "b": m}) == checkpoint_digest(cfg, {"b": m, "a": w})
    with pytest.raises(TypeError, match="expected a tensor"):
        checkpoint_digest(cfg, {"w": [1.0]})


def test_foreign_torch_files_refused(tmp_path):
    p = tmp_path / "foreign.pt"
    model = TrajectoryMLP(ModelConfig(hidden=16))
    # ours in all but the digest (e.g. written by hand or by an older torchprobe with a bumped version)
    torch.save({"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "config": {"hidden": 16},
                "state_dict": model.state_dict()}, p)
    with pytest.raises(CheckpointError, match=r"checkpoint .*foreign.pt: no sha256 digest of its weights"):
        load_checkpoint(p)
    torch.save(model.state_dict(), p)  # a bare state dict
    with pytest.raises(CheckpointError, match=r"checkpoint .*foreign.pt: not a torchprobe learned-predictor"):
        load_checkpoint(p)
    torch.save({"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "sha256": "0" * 64,
                "config": [1, 2], "state_dict": {}}, p)
    with pytest.raises(CheckpointError, match=r"foreign.pt: config or state_dict missing or not a mapping"):
        load_checkpoint(p)
    with pytest.raises(ConfigError, match=r"learned.checkpoint: checkpoint .*foreign.pt"):
        make_predictor("learned", checkpoint=str(p))


def test_old_unsigned_version_refused(tmp_path, shipped_copy):
    d = torch.load(shipped_copy, weights_only=True)
    d.pop("sha256")
    d["version"] = 2  # the layout before digests
    torch.save(d, tmp_path / "v2.pt")
    with pytest.raises(CheckpointError, match=rf"v2.pt: format version 2, this torchprobe reads {CHECKPOINT_VERSION}"):
        load_checkpoint(tmp_path / "v2.pt")


@pytest.mark.parametrize("content", [b"", b"hello, not a checkpoint\n", np.random.default_rng(1).bytes(2048)])
def test_non_torch_files_refused(tmp_path, content):
    p = tmp_path / "weights.bin"
    p.write_bytes(content)
    with pytest.raises(CheckpointError, match=r"checkpoint .*weights.bin: not a valid torch checkpoint"):
        load_checkpoint(p)


def test_truncated_zip_refused(tmp_path, shipped_copy):
    data = shipped_copy.read_bytes()
    p = tmp_path / "cut.pt"
    p.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match=r"checkpoint .*cut.pt: not a valid torch checkpoint"):
        load_checkpoint(p)
