"""Tracking and the host integral on the real-time simulator, through the real bus."""

from __future__ import annotations

import dataclasses
import threading
import time

import numpy as np
import pytest
from ctrl_sim_helpers import (
    MID,
    ROBOT,
    check_log_safe,
    controller,
    lead_in,
    rms_tracking_error,
    settle,
)

from robotctl.control.runlog import read_run_log
from robotctl.control.safety import SafetySettings
from robotctl.robot.config import PidGains, load_robot_config

pytestmark = pytest.mark.timeout(120)
# The simulator shares this machine with the tests and can stall for a few hundred ms when
# the machine is loaded; tracking tests must not end in the bus watchdog for that.
TOLERANT = SafetySettings(bus_timeout_s=1.0)


def test_tracks_a_sinusoid(make_sim, tmp_path):
    sim = make_sim(stepped=False)
    settle(sim)
    cfg = load_robot_config(ROBOT)
    amp = np.radians([15.0, 15.0, 10.0, 10.0, 20.0, 20.0])
    with controller(sim, tmp_path, safety=TOLERANT) as ctrl:
        lead = lead_in(ctrl, ROBOT, MID)
        t0 = time.monotonic() + lead
        tt = np.arange(0.0, 4.0, 0.02)
        q = MID + amp * np.sin(2 * np.pi * 0.5 * tt)[:, None]
        r = ctrl.robot(ROBOT)
        ctrl.publish(
            ROBOT, np.concatenate([[time.monotonic()], t0 + tt]), np.vstack([r.measured, q])
        )
        summary = ctrl.run(duration=lead + 4.0)
    log = check_log_safe(tmp_path / "log" / f"{ROBOT}.parquet", cfg)
    rms = np.degrees(rms_tracking_error(log, after_s=lead + 0.5))
    print(f"sinusoid 0.5 Hz RMS tracking error (deg): {np.round(rms, 2)}")
    print(f"loop: {summary['rate_hz']:.1f} Hz, overruns {summary['overruns']}")
    assert summary["robots"][ROBOT]["state"] in ("TRACKING", "HOLD"), summary["robots"]
    assert np.all(rms < 6.0)


def _min_jerk(s):
    return 10 * s**3 - 15 * s**4 + 6 * s**5


def test_tracks_a_primitive_fed_like_a_brain(make_sim, tmp_path):
    """A reach-and-return primitive published at 10 Hz, 1 s ahead, through the socket."""
    sim = make_sim(stepped=False)
    settle(sim)
    cfg = load_robot_config(ROBOT)
    reach = MID + np.radians([30.0, -30.0, 25.0, -25.0, 40.0, -40.0])

    def primitive(t):  # 0..4 s: MID -> reach -> MID, minimum jerk each way
        s = np.clip(t / 2.0, 0, 2)
        a = np.where(s < 1, _min_jerk(np.minimum(s, 1)), 1 - _min_jerk(np.clip(s - 1, 0, 1)))
        return MID + a[:, None] * (reach - MID)

    with controller(sim, tmp_path, safety=TOLERANT) as ctrl:
        lead = lead_in(ctrl, ROBOT, MID)
        r = ctrl.robot(ROBOT)
        ctrl.publish(
            ROBOT,
            np.array([time.monotonic(), time.monotonic() + lead]),
            np.vstack([r.measured, MID]),
        )
        t0 = time.monotonic() + lead
        prod = ctrl.producer(ROBOT)
        stop = threading.Event()

        def brain():
            while not stop.is_set():
                now = time.monotonic()
                t = now + 0.05 + 0.1 * np.arange(10)
                prod.publish(t, primitive(t - t0))
                stop.wait(0.1)

        th = threading.Thread(target=brain, daemon=True)
        th.start()
        try:
            summary = ctrl.run(duration=lead + 4.5)
        finally:
            stop.set()
            th.join()
    log = check_log_safe(tmp_path / "log" / f"{ROBOT}.parquet", cfg)
    rms = np.degrees(rms_tracking_error(log, after_s=lead))
    print(f"primitive RMS tracking error (deg): {np.round(rms, 2)}")
    buf = summary["robots"][ROBOT]["buffer"]
    assert buf["accepted"] >= 30 and not buf["rejected"]
    assert np.all(rms < 6.0)


def _sag(tmp_path, sim, use_pid: bool, ki: float) -> np.ndarray:
    cfg = load_robot_config(ROBOT)
    cfg = dataclasses.replace(
        cfg,
        joints=tuple(dataclasses.replace(j, pid=PidGains(ki=ki, i_limit=0.15)) for j in cfg.joints),
    )
    d = tmp_path / ("pi" if use_pid else "p")
    with controller(sim, d, cfg=cfg, use_pid=use_pid, safety=TOLERANT) as ctrl:
        lead = lead_in(ctrl, ROBOT, MID)
        r = ctrl.robot(ROBOT)
        now = time.monotonic()
        ctrl.publish(
            ROBOT, np.array([now, now + lead, now + lead + 10]), np.vstack([r.measured, MID, MID])
        )
        ctrl.run(duration=lead + 3.0)
        truth = np.array(list(sim.joint_positions(ROBOT).values()))
        state = ctrl.robot(ROBOT).state.name
    log = read_run_log(d / "log" / f"{ROBOT}.parquet")
    assert state == "HOLD" or state == "TRACKING", f"run ended in {state}"
    last = log["t"] >= log["t"][-1] - 0.5
    enc = np.mean(log["target"][last] - log["measured"][last], axis=0)
    print(
        f"{'P + host I' if use_pid else 'P only'}: steady-state error (deg) "
        f"encoder {np.round(np.degrees(enc), 2)}, "
        f"ground truth {np.round(np.degrees(MID - truth), 2)}"
    )
    return enc


def test_integral_removes_gravity_sag(make_sim, tmp_path):
    sim = make_sim(stepped=False)
    settle(sim)
    sag_p = np.abs(_sag(tmp_path, sim, use_pid=False, ki=0.0))
    sag_i = np.abs(_sag(tmp_path, sim, use_pid=True, ki=4.0))
    loaded = sag_p > np.radians(0.3)  # joints that gravity visibly pulls off target
    assert loaded.sum() >= 2, f"no visible sag with P-only control: {np.degrees(sag_p)}"
    assert np.all(sag_i[loaded] < 0.3 * sag_p[loaded])
    assert np.all(sag_i < np.radians(0.3))


def test_two_robots_in_one_loop(make_sim, tmp_path):
    """Both OP2s on their own buses, cycled concurrently against one deadline."""
    from ctrl_sim_helpers import _bus

    from robotctl.control.controller import Controller, ControllerSettings

    sim = make_sim(stepped=False)
    settle(sim, "op2_1")
    settle(sim, "op2_2")
    names = ("op2_1", "op2_2")
    cfgs = [(load_robot_config(n), sim.ports[n]) for n in names]
    settings = ControllerSettings(socket_dir=str(tmp_path / "sock"), safety=TOLERANT)
    amp = np.radians([10.0, 10.0, 8.0, 8.0, 15.0, 15.0])
    with Controller(cfgs, settings, log_dir=tmp_path / "log", bus_factory=_bus) as ctrl:
        lead = max(lead_in(ctrl, n, MID) for n in names)
        tt = np.arange(0.0, 3.0, 0.02)
        for k, n in enumerate(names):
            r = ctrl.robot(n)
            q = MID + amp * np.sin(2 * np.pi * 0.5 * tt + k)[:, None]
            q = np.vstack([r.measured, MID + amp * np.sin(k), q])
            now = time.monotonic()
            ctrl.publish(n, np.concatenate([[now, now + lead], now + lead + 0.3 + tt]), q)
        summary = ctrl.run(duration=lead + 3.3)
    sec = summary["sections"]
    print(
        f"two robots: {summary['rate_hz']:.1f} Hz, cycle median {summary['cycle']['median_ms']:.2f}"
        f" ms (reads {sec['op2_1.read']['median_ms']:.2f} / {sec['op2_2.read']['median_ms']:.2f}"
        f" ms), overruns {summary['overruns']}"
    )
    for n in names:
        log = check_log_safe(tmp_path / "log" / f"{n}.parquet", load_robot_config(n))
        rms = np.degrees(rms_tracking_error(log, after_s=lead + 0.5))
        print(f"{n} RMS tracking error (deg): {np.round(rms, 2)}")
        assert np.all(rms < 6.0)
        assert summary["robots"][n]["state"] in ("TRACKING", "HOLD")
