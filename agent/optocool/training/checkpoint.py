"""Checkpoints: written atomically, loadable with ``torch.load(weights_only=True)``, checksummed.

A checkpoint is a dict of plain types and tensors::

    format     "optocool-checkpoint-2"
    checksum   SHA-256 of the payload below (payload_checksum), verified on load
    config     ExperimentConfig.to_dict()
    epoch      completed epochs
    policy     policy state dict
    optimizer  Adam state dict
    return_baseline  {"sum": float, "count": int}   (REINFORCE's paper return baseline: mean of
               earlier epochs' returns; ``baseline`` in checkpoints written before the rename)
    rng        {"numpy": PCG64 state dict, "torch": ByteTensor}
    history    list of per-epoch dicts (epoch, mean_return, mean_final_energy, ...)

The checksum is taken over the *values* (every key, every tensor's dtype, shape and bytes, every
number exactly), not over the file's bytes, so it does not depend on how torch lays out the zip
archive; a flipped byte in a tensor that torch would load silently is caught. It guards against
corruption, not against a forger (anyone can recompute it). Files of the earlier format
``optocool-checkpoint-1`` (no checksum) are still read. On load every key is checked for its
type, and a file holding anything other than tensors and plain data is refused unread.

A checkpoint is written to a temporary file beside ``<file>`` then renamed over it
(:func:`optocool.training.runfolder.write_file`), so a crash never leaves a torn file; if the write
fails (e.g. a full disk) the temporary file is removed and the old file is kept.
"""

from __future__ import annotations

import hashlib
import pickle
import struct
from dataclasses import fields
from pathlib import Path

import torch

from optocool.config import ConfigError, ExperimentConfig, config_from_full_dict
from optocool.policy import Policy, make_policy
from optocool.rollout import PolicyController
from optocool.training.guard import NonFiniteError, check_finite_policy
from optocool.training.runfolder import CHECKPOINT_MAX_BYTES, FileTooLargeError, RunFolderError, check_size, write_file

FORMAT = "optocool-checkpoint-2"
LEGACY_FORMATS = ("optocool-checkpoint-1",)
#: the keys and their types (dict: any mapping of the kind torch writes)
SCHEMA = {"config": dict, "epoch": int, "policy": dict, "optimizer": dict, "rng": dict, "history": list}
#: keys only some algorithms write (REINFORCE: return_baseline, formerly baseline; PPO: critic;
#: validated runs: best): their types are checked when present, their presence by the algorithm that resumes
OPTIONAL = {"return_baseline": dict, "baseline": dict, "critic": dict, "best": dict, "validation": dict}
#: the keys a policy needs (evaluation, comparison); resuming a training needs all of SCHEMA
POLICY_KEYS = ("config", "epoch", "policy")
#: keys renamed since checkpoints were written (old -> new), at the top level and in the history
#: records; :func:`load_checkpoint` returns them under the new names
RENAMED = {"baseline": "return_baseline"}


class CheckpointError(ValueError):
    """A missing, corrupt or mismatched checkpoint (one-line message with the fix)."""


def payload_checksum(obj) -> str:
    """SHA-256 (hex) of a nested structure of dicts, lists/tuples, tensors, numbers, str, None."""
    h = hashlib.sha256()

    def feed(x):
        if isinstance(x, dict):
            h.update(b"d%d:" % len(x))
            for k in sorted(x, key=repr):
                feed(k)
                feed(x[k])
        elif isinstance(x, (list, tuple)):
            h.update(b"l%d:" % len(x))
            for v in x:
                feed(v)
        elif isinstance(x, torch.Tensor):
            t = x.detach().cpu().contiguous()
            h.update(f"t{t.dtype}{tuple(t.shape)}:".encode())
            h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
        elif isinstance(x, bool):
            h.update(b"b1" if x else b"b0")
        elif isinstance(x, int):
            h.update(f"i{x};".encode())
        elif isinstance(x, float):
            h.update(b"f" + struct.pack("<d", x))
        elif isinstance(x, str):
            b = x.encode("utf-8", "surrogatepass")
            h.update(b"s%d:" % len(b) + b)
        elif x is None:
            h.update(b"n")
        else:
            raise TypeError(f"cannot checksum a {type(x).__name__}")

    feed(obj)
    return h.hexdigest()


def save_checkpoint(path: str | Path, payload: dict) -> Path:
    """Write ``payload`` (the keys of :data:`SCHEMA`) with format tag and checksum, atomically.

    An ``OSError`` (full disk, read-only folder, no permission) removes the partial temporary file
    and raises :class:`CheckpointError` with the system's reason; the previous checkpoint is kept.
    """
    path = Path(path)
    body = {k: v for k, v in payload.items() if k not in ("format", "checksum")}
    full = {"format": FORMAT, "checksum": payload_checksum(body), **body}
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        return write_file(path, lambda f: torch.save(full, f), "checkpoint")
    except OSError as e:
        raise CheckpointError(f"cannot write checkpoint {path}: {e.strerror or e}") from None
    except RunFolderError as e:
        raise CheckpointError(str(e)) from None


def load_checkpoint(path: str | Path, policy_only: bool = False) -> dict:
    """The checkpoint dict, checked: format tag, checksum (format 2) and the type of every key.

    Every key of :data:`SCHEMA` must be present (what a resumed training needs), or with
    ``policy_only`` those of :data:`POLICY_KEYS`; a present key of the wrong type is refused either way.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path} (train first with `optocool train CONFIG`)")
    not_ours = f"{path} is not an optocool checkpoint (format {FORMAT})"
    try:
        check_size(path, CHECKPOINT_MAX_BYTES, "checkpoint")
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except FileTooLargeError as e:
        raise CheckpointError(str(e)) from None
    except pickle.UnpicklingError as e:
        if "weights only" in str(e).lower():
            # weights_only refused an object: not something optocool writes; never load it otherwise
            raise CheckpointError(
                f"{not_ours}: it holds Python objects other than tensors and plain data, and was not loaded"
            ) from None
        raise CheckpointError(
            f"cannot read checkpoint {path}: corrupt or truncated "
            f"({' '.join(str(e).split())[:200]}); delete it and retrain"
        ) from None
    except OSError as e:
        raise CheckpointError(f"cannot read checkpoint {path}: {e.strerror or e}") from None
    except Exception as e:
        msg = " ".join(str(e).split())[:200]
        raise CheckpointError(
            f"cannot read checkpoint {path}: corrupt or truncated ({type(e).__name__}: {msg}); delete it and retrain"
        ) from None
    if not isinstance(ck, dict) or ck.get("format") not in (FORMAT, *LEGACY_FORMATS):
        raise CheckpointError(not_ours)
    for key, typ in SCHEMA.items():
        if key not in ck and policy_only and key not in POLICY_KEYS:
            continue
        if key not in ck:
            raise CheckpointError(
                f"{path}: key {key!r} is missing (a damaged checkpoint or not optocool's; delete it and retrain)"
            )
        if not isinstance(ck[key], typ) or (typ is int and isinstance(ck[key], bool)):
            raise CheckpointError(
                f"{path}: key {key!r} is a {type(ck[key]).__name__}, expected "
                f"{typ.__name__} (a damaged checkpoint or not optocool's)"
            )
    for key, typ in OPTIONAL.items():
        if key in ck and not isinstance(ck[key], typ):
            raise CheckpointError(
                f"{path}: key {key!r} is a {type(ck[key]).__name__}, expected "
                f"{typ.__name__} (a damaged checkpoint or not optocool's)"
            )
    if ck["epoch"] < 0:
        raise CheckpointError(f"{path}: epoch = {ck['epoch']} must be >= 0 (a damaged checkpoint)")
    if not all(isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in ck["policy"].items()):
        raise CheckpointError(f"{path}: key 'policy' must map names to tensors (a damaged checkpoint)")
    if not all(isinstance(h, dict) for h in ck.get("history", [])):
        raise CheckpointError(f"{path}: key 'history' must be a list of per-epoch dicts (a damaged checkpoint)")
    if ck["format"] == FORMAT:
        body = {k: v for k, v in ck.items() if k not in ("format", "checksum")}
        try:
            ok = isinstance(ck.get("checksum"), str) and payload_checksum(body) == ck["checksum"]
        except TypeError:
            ok = False
        except RecursionError:
            raise CheckpointError(
                f"{path}: nested too deeply for an optocool checkpoint (a damaged or forged file; delete it and retrain)"
            ) from None
        if not ok:
            raise CheckpointError(
                f"{path}: checksum mismatch: the file was modified or corrupted after "
                "it was written (delete it and retrain, or restore a copy)"
            )
    return _renamed(ck)


def _number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def check_resume_state(ck: dict, path: Path, columns) -> None:
    """The parts of a checkpoint a resumed training reads as data, checked before anything is built
    (a forged file passes the checksum, which anyone can recompute): ``history`` one record per
    completed epoch with a number in each of ``columns`` (the learning curve's), the generator
    states in ``rng`` loadable (NumPy's PCG64, torch's CPU generator) and ``best`` empty or a
    validation record. CheckpointError naming the file and the key."""

    def bad(key: str, why: str):
        return CheckpointError(f"cannot resume {path}: key {key!r}: {why} (a damaged or forged checkpoint; retrain)")

    hist, epoch = ck["history"], ck["epoch"]
    if len(hist) != epoch:
        raise bad("epoch", f"{epoch} epochs but {len(hist)} history records")
    for i, h in enumerate(hist):
        missing = [c for c in columns if c not in h]
        if missing:
            raise bad("history", f"record {i + 1} lacks {', '.join(missing)}")
        wrong = [c for c in columns if not _number(h[c])]
        if wrong:
            raise bad("history", f"record {i + 1}: {wrong[0]} = {h[wrong[0]]!r} is not a number")
        if h["epoch"] != i + 1:
            raise bad("history", f"record {i + 1} is for epoch {h['epoch']!r}")
    rng = ck["rng"]
    try:
        import numpy as np

        np.random.PCG64().state = rng["numpy"]
        torch.Generator().set_state(rng["torch"])
    except Exception as e:  # KeyError, TypeError, ValueError, OverflowError, RuntimeError
        raise bad("rng", f"not a generator state ({type(e).__name__}: {' '.join(str(e).split())[:120]})") from None
    best = ck.get("best", {})
    if best and not (_number(best.get("energy")) and isinstance(best.get("epoch"), int)):
        raise bad("best", f"{best!r:.80} is not a validation record (epoch, energy)")


def _renamed(ck: dict) -> dict:
    """``ck`` with the old key names of :data:`RENAMED` replaced (after the checksum was verified)."""
    for old, new in RENAMED.items():
        if old in ck and new not in ck:
            ck[new] = ck.pop(old)
        if "history" in ck:
            ck["history"] = [{new if k == old and new not in h else k: v for k, v in h.items()} for h in ck["history"]]
    return ck


def checkpoint_config(ck: dict) -> ExperimentConfig:
    try:
        return config_from_full_dict(ck["config"])
    except ConfigError as e:
        raise CheckpointError(str(e)) from None


def load_policy(run: str | Path) -> tuple[ExperimentConfig, Policy, dict]:
    """(config, policy, checkpoint) of a run folder (or a checkpoint file).

    A run folder's policy is its greedy-validation choice ``best.pt`` when training validated
    (``train.validate_every``), else the last ``checkpoint.pt``. Raises :class:`CheckpointError` for
    a missing, damaged or mismatched file and refuses a policy with a non-finite weight (a diverged
    training) with :class:`CheckpointError` too.
    """
    run = Path(run)
    path = (run / "best.pt" if (run / "best.pt").is_file() else run / "checkpoint.pt") if run.is_dir() else run
    ck = load_checkpoint(path, policy_only=True)
    cfg = checkpoint_config(ck)
    pol = make_policy(cfg, cfg.obs_dim)
    try:
        pol.load_state_dict(ck["policy"])
    except RuntimeError as e:
        msg = " ".join(str(e).split())
        raise CheckpointError(f"{path}: policy weights do not fit the stored config ({msg})") from None
    try:
        check_finite_policy(pol, str(path))
    except NonFiniteError as e:
        raise CheckpointError(str(e)) from None
    return cfg, pol, ck


# ------------------------------------------------------------------ a learned controller
def _differences(a, b, prefix: str) -> list[str]:
    return [f"{prefix}.{f.name}" for f in fields(a) if getattr(a, f.name) != getattr(b, f.name)]


def learned_controller(run: str | Path, cfg: ExperimentConfig) -> tuple[PolicyController, ExperimentConfig]:
    """(deterministic PolicyController with the run's ``eval.readout``, the run's config) for a
    trained run folder (or checkpoint file).

    The run's plant and action set must equal ``cfg``'s (same task, same drive levels); otherwise
    :class:`CheckpointError` names the differing keys. The policy is rolled out with the run's own
    config so its observation scaling is the one it was trained with.
    """
    pcfg, policy, _ = load_policy(run)
    diff = _differences(pcfg.plant, cfg.plant, "plant") + _differences(pcfg.action, cfg.action, "action")
    if diff:
        raise CheckpointError(
            f"{run}: policy trained for config {pcfg.name!r}, which differs from "
            f"{cfg.name!r} in {', '.join(diff)}; pass a run trained on this task"
        )
    readout = pcfg.eval.readout  # the run's own deterministic readout (argmax: the paper's)
    name = "learned policy" if readout == "argmax" else f"learned policy ({readout} readout)"
    return PolicyController(policy, seed=cfg.eval.seed, readout=readout, name=name), pcfg
