"""Helpers for the controller tests on the real-time simulator."""

from __future__ import annotations

import time

import numpy as np

from robotctl.bus.op2_bus import Op2Bus
from robotctl.control.controller import Controller, ControllerSettings
from robotctl.control.runlog import read_run_log
from robotctl.control.safety import CtrlState, SafetySettings
from robotctl.robot.config import load_robot_config

ROBOT = "op2_1"
# A pose away from the hard stops with the arms raised forward: gravity loads the shoulders.
MID = np.radians([30.0, -30.0, -20.0, 20.0, 20.0, -20.0])


# Rest = every joint within REST_TOL_RAD over REST_WINDOW_S of simulated time. The limp arms
# swing for ~3 s after start-up and stand still for an instant at each turning point: two
# samples 0.2 s apart that straddle one can differ by < 1e-3 rad while the arm is still
# 0.11 rad from where it stops (it then comes to rest during the test, as if moved by it).
# Over 0.5 s a swing moves ~0.6x its amplitude, so only arms really at rest pass.
REST_WINDOW_S = 0.5
REST_TOL_RAD = 1e-3


def settle(sim, robot: str = ROBOT, timeout: float = 20.0) -> None:
    """Wait until the limp arms have come to rest after the simulator starts; the timeout
    (wall clock, s) is a hang guard: arms that never come to rest fail the test here."""
    times: list[float] = []
    poses: list[np.ndarray] = []
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        times.append(sim.time())  # simulated time: it may run slower than the wall clock
        poses.append(np.array(list(sim.joint_positions(robot).values())))
        # Drop samples older than needed to span the window.
        while len(times) > 1 and times[-1] - times[1] >= REST_WINDOW_S:
            del times[0], poses[0]
        if times[-1] - times[0] >= REST_WINDOW_S and np.all(np.ptp(poses, axis=0) < REST_TOL_RAD):
            return
        time.sleep(0.05)
    q = np.round(poses[-1], 4)
    raise AssertionError(f"{robot}: arms not at rest after {timeout:.0f} s (last pose {q} rad)")


def torques(sim, robot: str = ROBOT) -> dict[str, bool]:
    """Each servo's torque-enable as the simulator has it."""
    return {n: s["torque_on"] for n, s in sim.servo_state(robot).items()}


def torque_any(sim, robot: str = ROBOT) -> bool:
    return any(torques(sim, robot).values())


# Status-packet timeout margin for the tests' buses: the simulator shares a loaded 2-core
# machine with the test process and answers a few ms late at times; the bus default (3 ms)
# then turns start-up pings into timeouts. The controller's own deadlines are unchanged.
BUS_MARGIN_S = 0.05


def _bus(cfg, port):
    return Op2Bus(cfg, port, margin_s=BUS_MARGIN_S)


def controller(sim, tmp_path, robot: str = ROBOT, cfg=None, **kw) -> Controller:
    safety = kw.pop("safety", SafetySettings())
    settings = ControllerSettings(socket_dir=str(tmp_path / "sock"), safety=safety, **kw)
    cfg = cfg or load_robot_config(robot)
    return Controller(
        [(cfg, sim.ports[robot])], settings, log_dir=tmp_path / "log", bus_factory=_bus
    )


def lead_in(ctrl, robot: str, q_first: np.ndarray, start_s: float = 0.3):
    """Times for a trajectory that first moves from the present pose to q_first gently."""
    r = ctrl.robot(robot)
    frac = ctrl.settings.safety.start_speed_fraction
    return start_s + float(np.max(np.abs(q_first - r.measured) / (frac * r.limiter.vmax)))


def check_log_safe(path, cfg) -> object:
    """Every command in the run log inside the joint limits and the slew limit."""
    log = read_run_log(path)
    lo = np.array([j.min for j in cfg.joints])
    hi = np.array([j.max for j in cfg.joints])
    vmax = np.array([j.max_velocity for j in cfg.joints])
    cmd = log["command"]
    have = np.all(np.isfinite(cmd), axis=1)
    c = cmd[have]
    assert np.all(c >= lo - 1e-12) and np.all(c <= hi + 1e-12), "command outside joint limits"
    t = log["t"][have]
    dt = np.minimum(np.diff(t), 2.0 / cfg.rate_hz)  # the clamp's own dt cap
    step = np.abs(np.diff(c, axis=0))
    assert np.all(step <= vmax * dt[:, None] + 1e-9), "command faster than max_velocity"
    sent = log["sent"][np.all(np.isfinite(log["sent"]), axis=1)]
    assert np.all(sent >= lo - 1e-3) and np.all(sent <= hi + 1e-3)
    return log


def rms_tracking_error(log, after_s: float = 0.0) -> np.ndarray:
    """Per-joint RMS of (target - measured) over cycles with a live trajectory, rad."""
    t = log["t"] - log["t"][0]
    m = (log["buffer_state"] == 1) & (log["state"] == int(CtrlState.TRACKING)) & (t >= after_s)
    assert m.sum() > 50, "too few tracking cycles in the log"
    e = log["target"][m] - log["measured"][m]
    return np.sqrt(np.mean(e * e, axis=0))


def first_cycle_past(log, t_ref: float, limit: float) -> int:
    """Index of the first logged cycle more than `limit` s after t_ref: the cycle in which
    a watchdog with that limit must act. Deadlines are checked in cycles, not wall time, so
    a loaded machine (slow cycles) cannot make the check pass or fail by itself."""
    return int(np.flatnonzero(log["t"] - t_ref > limit)[0])


def first_index(cond: np.ndarray) -> int:
    return int(np.flatnonzero(cond)[0])
