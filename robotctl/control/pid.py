"""Host-side PID per joint, on top of the servo's own position control.

The MX-28 closes a position loop itself (P/I/D registers, set from config by the bus). With
P only it leaves a steady-state sag under gravity: the error it needs to produce the holding
torque. The host loop corrects the *goal* it sends:

    command = target + u,   u = kp e + ki ∫e dt − kd d(measured)/dt,   e = target − measured

- Derivative on the measurement (not the error), so a step in the target does not kick; the
  measured rate is low-pass filtered (first order, `d_filter_hz`) because encoder counts
  quantise position to 0.088° and a raw difference at 125 Hz is mostly noise.
- Anti-windup: the integral's contribution is clamped to ±i_limit (rad), and it is not
  integrated further in a direction in which the command was clipped (conditional
  integration: `saturated` from the safety clamp of the previous cycle).
- A joint whose measurement is missing this cycle (servo did not answer) is frozen.

All arrays are (J,) float64, radians and seconds.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from robotctl.robot.config import PidGains


class JointPid:
    """Vectorised PID for J joints with per-joint gains."""

    def __init__(self, gains: Sequence[PidGains]):
        self.kp = np.array([g.kp for g in gains], dtype=float)
        self.ki = np.array([g.ki for g in gains], dtype=float)
        self.kd = np.array([g.kd for g in gains], dtype=float)
        self.i_limit = np.array([g.i_limit for g in gains], dtype=float)
        self.d_filter_hz = np.array([g.d_filter_hz for g in gains], dtype=float)
        n = len(self.kp)
        self.integral = np.zeros(n)  # the integral's contribution ki ∫e dt, in rad
        self.d_meas = np.zeros(n)  # filtered measured velocity, rad/s
        self._last_meas: np.ndarray | None = None

    @classmethod
    def from_config(cls, config) -> JointPid:
        return cls([j.pid for j in config.joints])

    @property
    def enabled(self) -> bool:
        return bool(np.any(self.kp) or np.any(self.ki) or np.any(self.kd))

    def reset(self, measured: np.ndarray | None = None) -> None:
        """Forget the integral and the derivative history (bumpless (re)start)."""
        self.integral[:] = 0.0
        self.d_meas[:] = 0.0
        self._last_meas = None if measured is None else np.array(measured, dtype=float)

    def update(
        self,
        target: np.ndarray,
        measured: np.ndarray,
        dt: float,
        valid: np.ndarray | None = None,
        saturated: np.ndarray | None = None,
    ) -> np.ndarray:
        """The correction u (J,) rad to add to the target; `dt` is the time since last call.

        `valid`: joints whose measurement is fresh (others are frozen: no integral, no D).
        `saturated`: sign (+1/−1/0) per joint of the clip the safety clamp applied last cycle;
        the integral does not grow further in that direction.
        """
        target = np.asarray(target, dtype=float)
        measured = np.asarray(measured, dtype=float)
        n = len(self.kp)
        valid = np.ones(n, bool) if valid is None else np.asarray(valid, bool)
        if not (dt > 0 and math.isfinite(dt)):
            dt = 0.0
        e = target - measured

        if self._last_meas is None:
            self._last_meas = measured.copy()
        if dt > 0:
            raw = (measured - self._last_meas) / dt
            # Exact discretisation of a first-order low-pass at d_filter_hz.
            alpha = 1.0 - np.exp(-2.0 * math.pi * self.d_filter_hz * dt)
            self.d_meas = np.where(valid, self.d_meas + alpha * (raw - self.d_meas), self.d_meas)
        self._last_meas = np.where(valid, measured, self._last_meas)

        di = self.ki * e * dt
        if saturated is not None:
            sat = np.asarray(saturated)
            # Do not integrate further into a clip: only let the integral unwind.
            di = np.where(sat * di > 0, 0.0, di)
        di = np.where(valid, di, 0.0)
        self.integral = np.clip(self.integral + di, -self.i_limit, self.i_limit)

        p = np.where(valid, self.kp * e, 0.0)
        d = np.where(valid, -self.kd * self.d_meas, 0.0)
        return p + self.integral + d
