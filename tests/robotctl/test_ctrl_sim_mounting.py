"""A robot config with one servo direction flipped, caught on the simulator as on the robot.

The simulator mounts its servos as the physical OP2 has them (hil_sim/robots/op2.toml), not
as robotctl's config says. Driven through the real bus and controller, a config that has
r_shoulder_pitch's direction wrong moves the arm the other way: the host's own view
(target vs. encoder-derived measurement) still looks perfect, because command and
measurement go through the same wrong sign; only the ground truth (PyBullet's joint angle
and the hand's position) shows it. The check below compares what was commanded with that
ground truth and must pass for the shipped config and fail for the flipped one.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import pytest
from ctrl_sim_helpers import ROBOT, controller, lead_in, settle

from robotctl.control.safety import SafetySettings
from robotctl.robot.config import JOINT_NAMES, RobotConfig, load_robot_config
from robotctl.robot.kinematics import arm_points, body_to_world

pytestmark = pytest.mark.timeout(120)
TOLERANT = SafetySettings(bus_timeout_s=1.0)  # a loaded machine must not end it in the watchdog
JOINT = "r_shoulder_pitch"
K = JOINT_NAMES.index(JOINT)
REACH = math.radians(35.0)  # forward from where the limp arm hangs
JOINT_TOL = math.radians(3.0)  # commanded vs. ground truth, per joint
HAND_TOL = 0.015  # m, hand position from the commanded posture vs. ground truth


def reach(sim, tmp_path, cfg: RobotConfig) -> dict:
    """Raise the right arm REACH forward through the controller (the others hold where they
    hang); what was commanded, what the host measured, and the ground truth at the end."""
    settle(sim)
    with controller(sim, tmp_path, cfg=cfg, safety=TOLERANT) as ctrl:
        r = ctrl.robot(ROBOT)
        start = r.measured.copy()
        goal = start.copy()
        goal[K] += REACH
        lead = lead_in(ctrl, ROBOT, goal)
        now = time.monotonic()
        ctrl.publish(
            ROBOT, np.array([now, now + lead, now + lead + 10]), np.vstack([start, goal, goal])
        )
        summary = ctrl.run(duration=lead + 1.5)
        js = sim.joint_positions(ROBOT)
        hand = np.array(sim.link_position(ROBOT, "r_hand"))
        measured = r.measured.copy()
    assert summary["robots"][ROBOT]["state"] in ("TRACKING", "HOLD"), summary["robots"]
    base, quat = sim.robot_base(ROBOT)
    return {
        "start": start,
        "goal": goal,
        "measured": measured,
        "truth": np.array([js[n] for n in JOINT_NAMES]),
        "hand": hand,
        # Where the host's kinematics puts the hand for the posture it commanded.
        "hand_commanded": body_to_world(arm_points(goal, cfg.geometry, "r")["hand"], base, quat),
        "quat": quat,
    }


def commanded_matches_truth(run: dict) -> bool:
    """The check a config must pass: the robot is where it was told to be."""
    joints_ok = np.all(np.abs(run["truth"] - run["goal"]) < JOINT_TOL)
    hand_ok = np.linalg.norm(run["hand"] - run["hand_commanded"]) < HAND_TOL
    return bool(joints_ok and hand_ok)


def test_a_flipped_direction_moves_the_arm_the_wrong_way(make_sim, tmp_path):
    sim = make_sim(stepped=False)
    good = load_robot_config(ROBOT)
    flipped = dataclasses.replace(
        good,
        joints=tuple(
            dataclasses.replace(j, direction=-j.direction) if j.name == JOINT else j
            for j in good.joints
        ),
    )
    ok = reach(sim, tmp_path / "good", good)
    bad = reach(sim, tmp_path / "flipped", flipped)
    fwd = np.array(body_to_world(np.eye(3), np.zeros(3), bad["quat"]))[0]  # body +x in world
    for name, run in (("shipped", ok), ("flipped", bad)):
        print(
            f"{name}: {JOINT} commanded {math.degrees(run['goal'][K]):.1f} deg, "
            f"host measured {math.degrees(run['measured'][K]):.1f}, "
            f"ground truth {math.degrees(run['truth'][K]):.1f}; hand off the commanded "
            f"position by {np.linalg.norm(run['hand'] - run['hand_commanded']) * 1e3:.0f} mm"
        )
        # The host sees no problem either way: target and measurement agree.
        assert np.all(np.abs(run["measured"] - run["goal"]) < JOINT_TOL), name
    # Shipped config: the arm is where it was commanded.
    assert commanded_matches_truth(ok)
    assert ok["truth"][K] - ok["start"][K] > REACH - JOINT_TOL
    # Flipped: the arm went backward by as much as it should have gone forward, the hand
    # with it, and the commanded-vs-ground-truth check fails.
    assert not commanded_matches_truth(bad)
    moved = bad["truth"][K] - (-bad["start"][K])  # the host's start reading is -truth too
    assert abs(moved + REACH) < JOINT_TOL, math.degrees(moved)
    assert np.dot(bad["hand"] - bad["hand_commanded"], fwd) < -0.1  # ~0.2 m behind
    others = [k for k in range(len(JOINT_NAMES)) if k != K]
    assert np.all(np.abs(bad["truth"][others] - bad["goal"][others]) < JOINT_TOL)
