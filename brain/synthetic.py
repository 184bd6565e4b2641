"""Synthetic P-FSM training data that needs no robot: three primitives A, B, C with noise.

Each primitive is STEPS_PER_PRIMITIVE (40) brain steps of the six arm joints (rad, in
robotctl.robot.config.JOINT_NAMES order) plus the four X^ex dims (m): the view of a partner
mirroring the posture, through the OP2 forward kinematics (robotctl.robot.kinematics, pure
geometry: no bus code). Primitives are smooth, start and end at a common home posture (so any
chain of them is smooth) and stay inside the OP2 configs' joint limits. A probabilistic
finite-state machine (brain.pfsm) composes them: after A comes B with probability p_b (else
C), after B or C comes A again; a sequence starts with A (docs/pvrnn.md's A20B80C: p_b = 0.2).
"""

from __future__ import annotations

import numpy as np

from brain.pfsm import Pfsm, parse_pfsm
from robotctl.defaults import (
    N_JOINTS,
    N_SEQUENCES,
    PFSM,
    PRIMITIVES,
    PRIMITIVES_PER_SEQUENCE,
    STEPS_PER_PRIMITIVE,
)
from robotctl.robot.kinematics import mirrored_partner_view

# Joint signs mirror between the arms (robotctl.robot.config): the same motion of both arms is
# (+v, -v). Home (rad): both arms slightly forward and out, elbows bent forward.
HOME = np.array([0.2, -0.2, 0.1, -0.1, 0.4, -0.4])


def _profiles(name: str, s: np.ndarray) -> np.ndarray:
    """Joint offsets from HOME (len(s), 6) for phase s in [0, 1]; zero at both ends."""
    bump = np.sin(np.pi * s)  # 0 -> 1 -> 0
    wave = np.sin(2.0 * np.pi * s) * bump  # one swing each way, ends at rest
    out = np.zeros((len(s), N_JOINTS))
    # columns: r_pitch, l_pitch, r_roll, l_roll, r_elbow, l_elbow
    if name == "A":  # both arms raised forward together, elbows stretching
        out[:, 0], out[:, 1] = 1.0 * bump, -1.0 * bump
        out[:, 4], out[:, 5] = -0.3 * bump, 0.3 * bump
    elif name == "B":  # right arm out to the side, waving at the elbow
        out[:, 2] = 0.6 * bump
        out[:, 4] = 0.8 * wave
        out[:, 1] = -0.2 * bump
    elif name == "C":  # left arm out to the side, arms swinging in opposition
        out[:, 3] = -0.6 * bump
        out[:, 0] = out[:, 1] = 0.6 * wave
        out[:, 5] = -0.5 * bump
    else:
        raise ValueError(f"unknown primitive {name!r} (expected one of {PRIMITIVES})")
    return out


def primitive(
    name: str, rng: np.random.Generator | None = None, steps: int = STEPS_PER_PRIMITIVE
) -> np.ndarray:
    """One (steps, 10) instance: joints then hand tips; with rng, a varied noisy instance."""
    s = np.linspace(0.0, 1.0, steps)
    if rng is None:
        q = HOME + _profiles(name, s)
    else:
        # instance variation: amplitude +-10 %, a slight time warp, small sensor noise
        amp = rng.uniform(0.9, 1.1)
        warp = rng.uniform(-0.05, 0.05)
        sw = np.clip(s + warp * np.sin(np.pi * s), 0.0, 1.0)
        q = HOME + amp * _profiles(name, sw) + rng.normal(0.0, 0.01, (steps, N_JOINTS))
    return np.concatenate([q, mirrored_partner_view(q)], axis=1)


def make_pfsm_dataset(
    n_seq: int = N_SEQUENCES,
    n_primitives: int = PRIMITIVES_PER_SEQUENCE,
    p_b: float = parse_pfsm(PFSM).p_b,
    seed: int = 0,
    steps: int = STEPS_PER_PRIMITIVE,
) -> tuple[np.ndarray, np.ndarray, dict]:
    """Sequences (n_seq, n_primitives*steps, 10), labels (same without the last axis, codes
    0/1/2 for A/B/C) and the recipe. Deterministic for a seed."""
    pfsm = Pfsm.from_p_b(p_b)
    rng = np.random.default_rng(seed)
    X, L = [], []
    for _ in range(n_seq):
        names = pfsm.sample(n_primitives, rng)
        X.append(np.concatenate([primitive(n, rng, steps) for n in names]))
        L.append(np.repeat([PRIMITIVES.index(n) for n in names], steps))
    recipe = {
        "kind": "synthetic-pfsm",
        "pfsm": pfsm.spec,
        "p_b": p_b,
        "n_seq": n_seq,
        "n_primitives": n_primitives,
        "steps_per_primitive": steps,
        "seed": seed,
        "dims": "6 joints (rad) + 4 X^ex: mirrored partner hand tips, frontal view (m)",
    }
    return np.stack(X), np.stack(L), recipe


def nearest_primitive(segment: np.ndarray, steps: int = STEPS_PER_PRIMITIVE) -> tuple[str, float]:
    """The clean primitive whose joint trajectory correlates best with a (steps, >=6) segment,
    and that correlation (Pearson over all joint samples, offsets from HOME)."""
    seg = np.asarray(segment)[:, :N_JOINTS] - HOME
    best = ("", -np.inf)
    for name in PRIMITIVES:
        tpl = primitive(name, steps=steps)[:, :N_JOINTS] - HOME
        r = float(np.corrcoef(seg.ravel(), tpl.ravel())[0, 1])
        if r > best[1]:
            best = (name, r)
    return best
