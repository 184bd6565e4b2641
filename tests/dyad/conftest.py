"""Shared fixtures of the dyad tests: two small brains trained once per session.

Both go through the public command line (`robotctl brain synth`, `robotctl train --backend
fast`) in this process: synthetic P-FSM data (R1 on A20B80C, R2 on A80B20C, short sequences)
and a small two-layer network, a few seconds of training each. Their behaviour is not the
point (a hundred epochs teach little); they are real checkpoints a live brain loads.
"""

from __future__ import annotations

from pathlib import Path

import pytest

LAYERS = "16:2:2,8:1:4"  # d:z:tau bottom first: small, so a brain step costs milliseconds


def _robotctl(*argv: str) -> None:
    from robotctl.cli.main import main

    assert main(list(argv)) == 0, argv


def train_checkpoint(d: Path, name: str, pfsm: str, seed: int, n_x: int | None = None) -> Path:
    """A checkpoint trained on synthetic P-FSM data; n_x < 10 keeps only the first n_x dims
    (a network that was never given the 4 X^ex dims, or another robot's width)."""
    import numpy as np

    from brain.data import load_sequences, save_sequences

    data = d / f"{name}.npz"
    _robotctl("brain", "synth", "--out", str(data), "--pfsm", pfsm, "--n-seq", "4",
              "--primitives", "4", "--steps-per-primitive", "20", "--seed", str(seed))  # fmt: skip
    if n_x is not None:
        X, recipe = load_sequences(data)
        data = d / f"{name}_{n_x}.npz"
        save_sequences(data, np.ascontiguousarray(X[..., :n_x]), recipe)
    out = d / f"{name}.pt"
    _robotctl("train", "--data", str(data), "--w", "0.005", "--epochs", "100", "--out",
              str(out), "--backend", "fast", "--layers", LAYERS, "--seed", str(seed),
              "--quiet")  # fmt: skip
    return out


@pytest.fixture(scope="session")
def dyad_checkpoints(tmp_path_factory) -> tuple[Path, Path]:
    """(R1, R2): two different brains (other data, other seed)."""
    d = tmp_path_factory.mktemp("dyad_ckpt")
    return (train_checkpoint(d, "r1", "A20B80C", 0), train_checkpoint(d, "r2", "A80B20C", 1))


@pytest.fixture(scope="session")
def bad_checkpoints(tmp_path_factory) -> dict[str, Path]:
    """Checkpoints no dyad brain may load: missing, corrupt, n_x 6 (no X^ex), n_x 8."""
    d = tmp_path_factory.mktemp("dyad_bad_ckpt")
    corrupt = d / "corrupt.pt"
    corrupt.write_bytes(b"PK\x03\x04 this is not a torch checkpoint" * 8)
    return {
        "missing": d / "nothing-here.pt",
        "corrupt": corrupt,
        "n_x 6": train_checkpoint(d, "six", "A20B80C", 2, n_x=6),
        "n_x 8": train_checkpoint(d, "eight", "A20B80C", 3, n_x=8),
    }
