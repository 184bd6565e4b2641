"""robotctl.robot.kinematics against PyBullet's link frames in the simulator, and the mirroring."""

import numpy as np
import pytest

from hil_sim import SimConfig, Simulator
from robotctl.robot.config import JOINT_NAMES
from robotctl.robot.kinematics import (
    arm_points,
    body_to_world,
    frontal_view,
    hand_tips,
    mirror_posture,
    mirrored_partner_view,
    partner_view,
)

ROBOTS = ("op2_1", "op2_2", "master")


@pytest.fixture(scope="module")
def sim():
    with Simulator(SimConfig.default(), stepped=True) as s:
        yield s


def world_to_body(p, origin, quat):
    """Inverse of body_to_world for one point."""
    r = body_to_world(np.eye(3), np.zeros(3), quat)  # rows: images of the unit vectors
    return r @ (np.asarray(p) - origin)


def body_origin(sim, robot):
    # The torso frame's origin lies midway between the shoulder pitch joints (docs/hardware.md);
    # PyBullet's base position is the torso's centre of mass, not its URDF frame.
    a = np.array(sim.link_position(robot, "r_shoulder"))
    b = np.array(sim.link_position(robot, "l_shoulder"))
    return (a + b) / 2, np.linalg.norm(a - b)


def test_teleop_fk_matches_pybullet(sim):
    cfg = SimConfig.default()
    rng = np.random.default_rng(42)
    worst = 0.0
    n = 0
    for robot in ROBOTS:
        rc = cfg.robot(robot)
        lo = np.array([j.min for j in rc.joints])
        hi = np.array([j.max for j in rc.joints])
        _, quat = sim.robot_base(robot)
        for _ in range(12):
            sim.hand(robot, dict(zip(JOINT_NAMES, rng.uniform(lo, hi), strict=True)))
            sim.step(150)  # the posture need not be reached: FK uses the joints as they are
            js = sim.joint_positions(robot)
            q = np.array([js[name] for name in JOINT_NAMES])
            origin, width = body_origin(sim, robot)
            assert width == pytest.approx(2 * rc.geometry.shoulder_pitch[1], abs=1e-4)
            for side in "rl":
                pts = arm_points(q, rc.geometry, side)
                for link, point in (("upper_arm", "shoulder_roll"), ("forearm", "elbow"),
                                    ("hand", "hand")):  # fmt: skip
                    p_sim = np.array(sim.link_position(robot, f"{side}_{link}"))
                    p_fk = body_to_world(pts[point], origin, quat)
                    err = float(np.linalg.norm(p_sim - p_fk))
                    worst = max(worst, err)
                    n += 1
                    assert err < 1e-3, (robot, side, link, np.degrees(q), err)
        sim.hand(robot, None)
    assert n == 3 * 12 * 2 * 3 and worst < 1e-3


def test_teleop_partner_view_matches_scene(sim):
    """What op2_1 sees of op2_2 in the simulated scene equals partner_view of op2_2's joints."""
    rng = np.random.default_rng(3)
    cfg = SimConfig.default()
    rc = cfg.robot("op2_2")
    lo = np.array([j.min for j in rc.joints])
    hi = np.array([j.max for j in rc.joints])
    sim.hand("op2_2", dict(zip(JOINT_NAMES, rng.uniform(lo, hi), strict=True)))
    sim.step(200)
    js = sim.joint_positions("op2_2")
    q2 = np.array([js[name] for name in JOINT_NAMES])
    o1, _ = body_origin(sim, "op2_1")
    o2, _ = body_origin(sim, "op2_2")
    _, quat1 = sim.robot_base("op2_1")
    seen = []
    for side in "rl":
        p = world_to_body(sim.link_position("op2_2", f"{side}_hand"), o1, quat1)
        seen.append(frontal_view(p))
    sep = float(np.linalg.norm(o2 - o1))
    np.testing.assert_allclose(np.concatenate(seen), partner_view(q2, rc.geometry, sep), atol=1e-3)
    sim.hand("op2_2", None)


def test_teleop_mirroring_identities():
    rng = np.random.default_rng(0)
    q = rng.uniform(-1.5, 1.5, size=(200, 6))
    h = hand_tips(q)
    hm = hand_tips(mirror_posture(q))
    # the mirrored posture is the mirror image (y -> -y) with the arms swapped
    np.testing.assert_allclose(hm[:, ::-1] * [1, -1, 1], h, atol=1e-12)
    np.testing.assert_allclose(mirror_posture(mirror_posture(q)), q)
    # X^ex of a mirroring partner = the frontal view of the robot's own hands, arms swapped
    x = mirrored_partner_view(q)
    own = frontal_view(h)  # (N, 2, 2): own right, own left
    np.testing.assert_allclose(x[:, 0:2], own[:, 1], atol=1e-12)  # partner right = own left
    np.testing.assert_allclose(x[:, 2:4], own[:, 0], atol=1e-12)
    # and it does not depend on how far away the partner stands
    np.testing.assert_allclose(partner_view(q, separation=0.3), partner_view(q, separation=2.0))
    # raising the right arm forward raises the hand the robot sees on its right side
    up = np.zeros(6)
    up[JOINT_NAMES.index("r_shoulder_pitch")] = 1.2
    d = mirrored_partner_view(up) - mirrored_partner_view(np.zeros(6))
    assert d[3] > 0.05 and abs(d[1]) < 1e-12  # partner's left hand (on our right) goes up
    assert mirrored_partner_view(np.zeros(6))[2] > 0  # on the observer's right: view x > 0
