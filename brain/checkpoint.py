"""Checkpoints: one torch.save'd dict, written atomically, validated on load.

Contents (docs/pvrnn.md's list, plus what exact resumption needs):
    format        CHECKPOINT_FORMAT
    config        PVRNNConfig.to_dict()
    model         the network's state_dict
    A_mu, A_logsigma   per layer (N_seq, T, z_l): the trained adaptive variables
    normaliser    Normaliser.to_dict() (maps the data onto roughly [-1, 1])
    seed, epoch   the run's seed and the number of epochs done
    history       {"F": [...], "rec": [...], "kl": [[...] per layer]} per epoch, per sequence
    data          {"recipe": ..., "sha256": hash of the raw training array, "shape": ...}
    lr            Adam step size
    optimizer     Adam's state_dict (resume)
    rng           the noise generator's state (resume)
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import torch

from brain.data import Normaliser
from brain.errors import CheckpointError, ModelConfigError
from brain.model import PVRNN, PVRNNConfig
from robotctl.fileio import atomic_path

CHECKPOINT_FORMAT = "pvrnn-checkpoint-1"
_REQUIRED = (
    "format",
    "config",
    "model",
    "A_mu",
    "A_logsigma",
    "normaliser",
    "seed",
    "epoch",
    "history",
)


def array_sha256(X: np.ndarray) -> str:
    """Hash of an array's values (float64, C order) and shape: identifies training data."""
    X = np.ascontiguousarray(X, dtype=np.float64)
    h = hashlib.sha256(str(X.shape).encode())
    h.update(X.tobytes())
    return h.hexdigest()


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def save_checkpoint(path: str | Path, ckpt: dict) -> Path:
    """Write atomically (robotctl.fileio): a crash or Ctrl-C mid-write leaves the previous
    checkpoint (or none), never half a file."""
    path = Path(path)
    with atomic_path(path) as tmp:
        torch.save(ckpt, tmp)
    return path


def load_checkpoint(path: str | Path, expect_config: PVRNNConfig | None = None) -> dict:
    """Read and check a checkpoint; with expect_config, refuse one of another config."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"{path}: no such checkpoint")
    try:
        # weights_only: a checkpoint is data; plain containers, tensors and numbers suffice
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises many types for a damaged or foreign file
        raise CheckpointError(f"{path}: not a readable checkpoint: {e}") from None
    if not isinstance(ckpt, dict):
        raise CheckpointError(f"{path}: not a PV-RNN checkpoint (a {type(ckpt).__name__})")
    missing = [k for k in _REQUIRED if k not in ckpt]
    if missing:
        raise CheckpointError(f"{path}: not a PV-RNN checkpoint, missing {', '.join(missing)}")
    if ckpt["format"] != CHECKPOINT_FORMAT:
        raise CheckpointError(
            f"{path}: checkpoint format {ckpt['format']!r}, this code reads {CHECKPOINT_FORMAT!r}"
        )
    try:
        cfg = PVRNNConfig.from_dict(ckpt["config"])
    except ModelConfigError as e:
        raise CheckpointError(f"{path}: {e}") from None
    if expect_config is not None and cfg != expect_config:
        raise CheckpointError(
            f"{path}: checkpoint of another config:\n  checkpoint: {cfg}\n  expected:   "
            f"{expect_config}"
        )
    for name in ("A_mu", "A_logsigma"):
        shapes = [tuple(a.shape) for a in ckpt[name]]
        if len(shapes) != len(cfg.layers) or any(
            len(s) != 3 or s[2] != lc.z for s, lc in zip(shapes, cfg.layers, strict=False)
        ):
            raise CheckpointError(f"{path}: {name} shapes {shapes} do not fit the config {cfg}")
    return ckpt


def model_from_checkpoint(ckpt: dict) -> tuple[PVRNN, Normaliser]:
    """The network (in the dtype it was trained in, eval mode) and its normaliser."""
    cfg = PVRNNConfig.from_dict(ckpt["config"])
    with torch.random.fork_rng(devices=[]):  # the init is overwritten: leave the global RNG be
        model = PVRNN(cfg)
    dtype = ckpt["A_mu"][0].dtype
    model.to(dtype)
    try:
        model.load_state_dict(ckpt["model"])
    except RuntimeError as e:
        raise CheckpointError(f"checkpoint weights do not fit its config {cfg}: {e}") from None
    model.eval()
    norm = Normaliser.from_dict(ckpt["normaliser"])
    if norm.n_x != cfg.n_x:
        raise CheckpointError(f"checkpoint normaliser width {norm.n_x} does not fit n_x {cfg.n_x}")
    return model, norm
