"""Checkpoints: written atomically, loadable with ``torch.load(weights_only=True)``.

A checkpoint is a dict of plain types and tensors::

    format     "optocool-checkpoint-1"
    config     ExperimentConfig.to_dict()
    epoch      completed epochs
    policy     policy state dict
    optimizer  Adam state dict
    baseline   {"sum": float, "count": int}   (paper baseline: mean of earlier epochs' returns)
    rng        {"numpy": PCG64 state dict, "torch": ByteTensor}
    history    list of per-epoch dicts (epoch, mean_return, mean_final_energy, ...)

It is written to ``<file>.tmp`` then renamed over ``<file>``, so a crash never leaves a torn file.
"""
from __future__ import annotations

import os
from pathlib import Path

import torch

from optocool.config import ConfigError, ExperimentConfig, config_from_full_dict
from optocool.policy import Policy, make_policy

FORMAT = "optocool-checkpoint-1"


class CheckpointError(ValueError):
    """A missing, corrupt or mismatched checkpoint (one-line message with the fix)."""


def save_checkpoint(path: str | Path, payload: dict) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        torch.save({"format": FORMAT, **payload}, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path


def load_checkpoint(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path} (train first with `optocool train CONFIG`)")
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise CheckpointError(f"cannot read checkpoint {path}: {type(e).__name__}: {e}"
                              " (delete it and retrain)") from None
    if not isinstance(ck, dict) or ck.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not an optocool checkpoint (format {FORMAT})")
    return ck


def checkpoint_config(ck: dict) -> ExperimentConfig:
    try:
        return config_from_full_dict(ck["config"])
    except ConfigError as e:
        raise CheckpointError(str(e)) from None


def obs_dim(cfg: ExperimentConfig) -> int:
    return 2 * cfg.plant.n_modes if cfg.policy.observation == "full" else 2


def load_policy(run: str | Path) -> tuple[ExperimentConfig, Policy, dict]:
    """(config, policy, checkpoint) of a run folder (or a checkpoint file).

    A run folder's policy is its greedy-validation choice ``best.pt`` when training validated
    (``train.validate_every``), else the last ``checkpoint.pt``.
    """
    run = Path(run)
    path = ((run / "best.pt" if (run / "best.pt").is_file() else run / "checkpoint.pt")
            if run.is_dir() else run)
    ck = load_checkpoint(path)
    cfg = checkpoint_config(ck)
    pol = make_policy(cfg, obs_dim(cfg))
    try:
        pol.load_state_dict(ck["policy"])
    except RuntimeError as e:
        raise CheckpointError(f"{path}: policy weights do not fit the stored config ({e})") from None
    return cfg, pol, ck
