"""optocool.training.checkpoint: the checksum sees every value, a full disk keeps the old file, a file
with Python objects or missing keys is refused naming it, old formats still load (issue 12)."""

from __future__ import annotations

import errno
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import checkpoint_payload, one_line_error, policy_and_adam, policy_loss, run_cli
from optocool.training import checkpoint as ck_mod
from optocool.training.checkpoint import (
    FORMAT,
    CheckpointError,
    load_checkpoint,
    load_policy,
    payload_checksum,
    save_checkpoint,
)


# ----------------------------------------------------------------------------- checkpoints
def _largest_record(path: Path) -> tuple[int, int]:
    """(offset, size) of the largest stored tensor data record in a torch zip checkpoint."""
    with zipfile.ZipFile(path) as z:
        info = max((i for i in z.infolist() if "/data/" in i.filename), key=lambda i: i.file_size)
        assert info.compress_type == zipfile.ZIP_STORED
    with open(path, "rb") as f:
        f.seek(info.header_offset)
        head = f.read(30)
    name_len, extra_len = int.from_bytes(head[26:28], "little"), int.from_bytes(head[28:30], "little")
    return info.header_offset + 30 + name_len + extra_len, info.file_size


def test_flipped_bytes_in_a_tensor_fail_the_checksum(tmp_path):
    cfg, pol, opt = policy_and_adam(1e-3)
    loss = policy_loss(pol)
    loss.backward()
    opt.step()
    path = save_checkpoint(tmp_path / "checkpoint.pt", checkpoint_payload(cfg, pol, opt))
    ck = load_checkpoint(path)
    assert ck["format"] == FORMAT and ck["checksum"] == payload_checksum(checkpoint_payload(cfg, pol, opt))
    off, size = _largest_record(path)
    raw = bytearray(path.read_bytes())
    rng = np.random.default_rng(5)
    for i in rng.choice(size, 50, replace=False):
        raw[off + i] ^= 0xFF
    path.write_bytes(bytes(raw))
    torch.load(path, weights_only=True)  # torch itself reads the damaged file without complaint
    with pytest.raises(CheckpointError, match="checksum mismatch"):
        load_checkpoint(path)


def test_checksum_sees_every_value_and_type():
    base = {"a": [1, 2.0, "x", None, True], "t": torch.arange(4, dtype=torch.float32)}
    ref = payload_checksum(base)
    assert payload_checksum({"t": torch.arange(4, dtype=torch.float32), "a": [1, 2.0, "x", None, True]}) == ref
    for changed in (
        {**base, "a": [1, 2.0, "x", None, 1]},
        {**base, "a": [1, 2.0000000000000004, "x", None, True]},
        {**base, "t": torch.arange(4, dtype=torch.float64)},
        {**base, "t": torch.arange(4.0).reshape(2, 2)},
        {**base, "b": None},
    ):
        assert payload_checksum(changed) != ref


def test_full_disk_during_a_checkpoint_write(tmp_path, monkeypatch):
    cfg, pol, opt = policy_and_adam(1e-3)
    path = save_checkpoint(tmp_path / "checkpoint.pt", checkpoint_payload(cfg, pol, opt, epoch=2))
    before = path.read_bytes()

    def full(obj, f):
        f.write(b"\0" * 4096)  # part of the file made it to disk
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(ck_mod.torch, "save", full)
    with pytest.raises(CheckpointError) as e:
        save_checkpoint(path, checkpoint_payload(cfg, pol, opt, epoch=4))
    msg = str(e.value)
    assert "\n" not in msg and "No space left on device" in msg and "previous checkpoint is kept" in msg
    assert not (tmp_path / "checkpoint.pt.tmp").exists()  # the torn file does not keep filling the disk
    assert path.read_bytes() == before


class NotData:
    pass


def test_a_file_with_python_objects_is_not_an_optocool_checkpoint(tmp_path):
    path = tmp_path / "evil.pt"
    torch.save({"format": FORMAT, "config": NotData()}, path)
    with pytest.raises(CheckpointError, match="not an optocool checkpoint") as e:
        load_checkpoint(path)
    assert "weights_only" not in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize(
    "change, expect",
    [
        (lambda p: p.pop("policy"), "key 'policy' is missing"),
        (lambda p: p.update(optimizer=[]), "key 'optimizer' is a list, expected dict"),
        (lambda p: p.update(epoch="3"), "key 'epoch' is a str, expected int"),
        (lambda p: p.update(epoch=True), "key 'epoch' is a bool, expected int"),
        (lambda p: p.update(history={}), "key 'history' is a dict, expected list"),
        (lambda p: p.update(policy={"net.0.weight": [1.0]}), "'policy' must map names to tensors"),
        (lambda p: p.update(epoch=-1), "epoch = -1 must be >= 0"),
        (lambda p: p.update(history=[{"epoch": 1}, 7]), "key 'history' must be a list of per-epoch dicts"),
    ],
)
def test_missing_or_wrong_typed_keys(tmp_path, capsys, change, expect):
    cfg, pol, opt = policy_and_adam(1e-3)
    payload = checkpoint_payload(cfg, pol, opt)
    change(payload)
    d = tmp_path / "run"
    save_checkpoint(d / "checkpoint.pt", payload)  # right format tag and checksum, wrong content
    with pytest.raises(CheckpointError, match=expect):
        load_policy(d)
    assert expect in one_line_error(*run_cli(capsys, "evaluate", d))


def test_resume_needs_the_whole_training_state(tmp_path):
    cfg, pol, opt = policy_and_adam(1e-3)
    payload = checkpoint_payload(cfg, pol, opt)
    del payload["rng"]
    path = save_checkpoint(tmp_path / "checkpoint.pt", payload)
    assert load_policy(path)[2]["epoch"] == 3  # enough for evaluation
    with pytest.raises(CheckpointError, match="key 'rng' is missing"):
        load_checkpoint(path)  # not for resuming


def test_format_1_checkpoints_still_load(tmp_path):
    cfg, pol, opt = policy_and_adam(1e-3)
    path = tmp_path / "old.pt"
    torch.save({"format": "optocool-checkpoint-1", **checkpoint_payload(cfg, pol, opt)}, path)
    cfg2, pol2, _ = load_policy(path)
    assert cfg2 == cfg and all(torch.equal(a, b) for a, b in zip(pol.state_dict().values(), pol2.state_dict().values()))
