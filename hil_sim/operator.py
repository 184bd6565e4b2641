"""A scripted human operator: moves the simulated master controller through primitives A, B, C.

The operator's hand pushes the master's joints (`Simulator.hand`, a compliant PD torque in
the physics, so the master moves like an arm being guided, not teleported). Each primitive
starts and ends at HOME and is a chain of keyframes joined by minimum-jerk segments, in
*anatomical* joint terms (forward, outward, flexion positive on both arms; `to_posture` maps
them to joint angles, whose signs differ between the arms: which sign is forward follows
from the joint axes of the master's description, hil_sim/robots/master.toml):

    A  both arms raised forward together, elbows stretching       (symmetric, slow)
    B  right arm out to the side, waving twice at the elbow       (right arm only)
    C  left arm out to the side, then both arms swing across      (left-led, crossing)

Human-like variation per demonstration (from a seeded generator): duration x U(0.85, 1.2),
amplitude x N(1, 0.08) per joint, a smooth monotone time warp (the operator hurries one
half and lingers in the other), and physiological tremor (8-11 Hz, ~0.3 degree) plus a slow
drift, both faded in and out so the endpoints stay at HOME.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass

import numpy as np

from hil_sim.robot import RobotDescription, load_robot_description
from robotctl.robot.config import JOINT_NAMES


def anatomical_signs(desc: RobotDescription) -> np.ndarray:
    """+1 per joint (JOINT_NAMES order) where positive q is forward (shoulder pitch), outward
    (shoulder roll) or flexion (elbow), -1 where it is the opposite.

    Read off the joint axes: a link hanging from the joint (along -z) moves along
    axis x (0, 0, -1) for positive q; forward is +x, outward is -y on the right, +y on the left.
    """
    signs = []
    for name in JOINT_NAMES:
        move = np.cross(desc.joint(name).axis, (0.0, 0.0, -1.0))
        if "roll" in name:
            want = (0.0, -1.0 if name.startswith("r_") else 1.0, 0.0)
        else:
            want = (1.0, 0.0, 0.0)
        d = float(move @ np.array(want))
        if abs(d) < 0.5:
            raise ValueError(
                f"{desc.source}: {name}: axis {desc.joint(name).axis} does not move a hanging "
                "link forward/back (pitch, elbow) or in/out (roll)"
            )
        signs.append(math.copysign(1.0, d))
    return np.array(signs)


# Anatomical sign of each joint of the master this operator guides.
_SIGN = anatomical_signs(load_robot_description("master"))
# HOME in anatomical terms (rad): arms slightly forward, hanging closer in than the 45 degree
# roll mount, elbows a little bent. Order: r/l pitch, r/l roll, r/l elbow (JOINT_NAMES).
HOME_ANAT = np.array([0.2, 0.2, -0.5, -0.5, 0.4, 0.4])
NOMINAL_S = {"A": 3.6, "B": 3.6, "C": 3.6}
HOLD_S = 0.2  # at HOME before and after the movement

# Keyframes: (phase, anatomical offsets from HOME); phase 0 and 1 are HOME itself.
_KEYS = {
    "A": [
        (0.45, [1.0, 1.0, 0.1, 0.1, -0.3, -0.3]),
        (0.6, [1.05, 1.05, 0.15, 0.15, -0.35, -0.35]),
    ],
    "B": [
        (0.27, [0.1, 0.0, 1.05, 0.0, 0.2, 0.0]),
        (0.39, [0.1, 0.0, 1.1, 0.0, 0.7, 0.0]),
        (0.51, [0.1, 0.0, 1.1, 0.0, 0.2, 0.0]),
        (0.63, [0.1, 0.0, 1.1, 0.0, 0.7, 0.0]),
        (0.72, [0.1, 0.0, 1.0, 0.0, 0.4, 0.0]),
    ],
    "C": [
        (0.3, [0.0, 0.2, 0.0, 1.05, 0.0, 0.5]),
        (0.52, [0.6, -0.1, 0.3, 0.9, 0.6, 0.3]),
        (0.75, [-0.2, 0.7, 0.0, 0.6, 0.2, 0.8]),
    ],
}
LABELS = tuple(_KEYS)


def to_posture(anat: np.ndarray) -> np.ndarray:
    """Anatomical joint values (..., 6) to joint angles q (JOINT_NAMES order, rad)."""
    return np.asarray(anat) * _SIGN


HOME = to_posture(HOME_ANAT)


def _min_jerk(u: np.ndarray) -> np.ndarray:
    return u**3 * (10 - 15 * u + 6 * u * u)


@dataclass(frozen=True)
class Demonstration:
    """One performance of a primitive: q(t) for t in [0, duration], HOME at both ends."""

    label: str
    duration: float  # movement time, without the holds
    knots: np.ndarray  # (K,) phases
    offsets: np.ndarray  # (K, 6) anatomical offsets at the knots
    warp: float
    tremor: np.ndarray  # (3, 6, 3): per component amplitude, frequency, phase
    hold: float = HOLD_S

    @property
    def total(self) -> float:
        return self.duration + 2 * self.hold

    def posture(self, t: float | np.ndarray) -> np.ndarray:
        """Joint angles (rad) at time(s) t from the start of the first hold."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        s = np.clip((t - self.hold) / self.duration, 0.0, 1.0)
        s = s + self.warp * np.sin(2 * np.pi * s) / (2 * np.pi)  # monotone for |warp| < 1
        i = np.clip(np.searchsorted(self.knots, s, side="right") - 1, 0, len(self.knots) - 2)
        k0, k1 = self.knots[i], self.knots[i + 1]
        u = _min_jerk((s - k0) / (k1 - k0))[:, None]
        off = self.offsets[i] + u * (self.offsets[i + 1] - self.offsets[i])
        fade = np.sin(np.pi * s)[:, None] ** 2  # tremor/drift vanish at HOME
        tr = np.zeros_like(off)
        for amp, freq, ph in self.tremor:
            tr += amp * np.sin(2 * np.pi * freq * t[:, None] + ph)
        return to_posture(HOME_ANAT + off + fade * tr)


def demonstration(label: str, rng: np.random.Generator) -> Demonstration:
    """A fresh, individually varied performance of primitive `label`."""
    if label not in _KEYS:
        raise ValueError(f"unknown primitive {label!r} (expected one of {', '.join(LABELS)})")
    keys = _KEYS[label]
    knots = np.array([0.0] + [k for k, _ in keys] + [1.0])
    amp = rng.normal(1.0, 0.08, size=6)
    offsets = np.vstack([np.zeros(6)] + [np.array(v) * amp for _, v in keys] + [np.zeros(6)])

    def component(amp_lo, amp_hi, f_lo, f_hi):
        return np.stack(
            [rng.uniform(amp_lo, amp_hi, 6), rng.uniform(f_lo, f_hi, 6), rng.uniform(0, 6.3, 6)]
        )

    tremor = np.stack(
        [
            component(0.003, 0.006, 8, 11),
            component(0.002, 0.004, 8, 11),
            component(0.01, 0.02, 0.3, 0.8),
        ]
    )  # (component, [amplitude rad, frequency Hz, phase rad], joint)
    return Demonstration(
        label=label,
        duration=NOMINAL_S[label] * rng.uniform(0.85, 1.2),
        knots=knots,
        offsets=offsets,
        warp=rng.uniform(-0.25, 0.25),
        tremor=tremor,
    )


class ScriptedOperator:
    """Pushes a simulator's master through demonstrations from a background thread."""

    def __init__(self, sim, robot: str = "master", seed: int = 0, rate_hz: float = 100.0):
        self.sim = sim
        self.robot = robot
        self.rng = np.random.default_rng(seed)
        self.period = 1.0 / rate_hz
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.error: BaseException | None = None

    def push(self, q: np.ndarray) -> None:
        self.sim.hand(self.robot, {n: float(v) for n, v in zip(JOINT_NAMES, q, strict=True)})

    def go_home(self, seconds: float = 1.0) -> None:
        """Guide the master to HOME (blocking), e.g. before the first episode."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.push(HOME)
            time.sleep(self.period)

    def perform(self, label: str) -> Demonstration:
        """Start one demonstration in the background; returns it (see .total for its length)."""
        self.wait()
        demo = demonstration(label, self.rng)
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, args=(demo,), daemon=True)
        self._thread.start()
        return demo

    def _run(self, demo: Demonstration) -> None:
        t0 = time.monotonic()
        try:
            while not self._stop.is_set():
                t = time.monotonic() - t0
                self.push(demo.posture(min(t, demo.total))[0])
                if t >= demo.total:
                    break
                time.sleep(self.period)
        except BaseException as e:  # reported by wait()
            self.error = e

    def wait(self) -> None:
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        if self.error is not None:
            err, self.error = self.error, None
            raise RuntimeError(f"scripted operator failed: {err}") from err

    def stop(self) -> None:
        self._stop.set()
        self.wait()
