"""Physics and firmware behaviour of the simulated servos (stepped, through the wire)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from sim_wire_helpers import OP2, power_on

from hil_sim import SimConfig
from hil_sim.config import ThermalModel
from robotctl.robot.config import load_robot_config
from robotctl.robot.control_table import MX28, ErrorBit, Instruction

READ, WRITE = Instruction.READ, Instruction.WRITE
CFG = load_robot_config("op2_1")


def counts_for(joint: str, q: float) -> int:
    """Encoder value of joint angle q (rad) on op2_1 (robotctl.robot.config's convention)."""
    j = CFG.joint(joint)
    return round(2048 + (j.direction * q + j.offset) * 4096 / (2 * math.pi))


def read_u16(port, sid: int, addr: int) -> int:
    return int.from_bytes(port.txrx(sid, READ, bytes((addr, 2)))[2], "little")


def hold_all(port) -> None:
    """Bumpless torque-on: goal = present position, then torque enable, for all six."""
    for sid in range(1, 7):
        pos = port.txrx(sid, READ, bytes((MX28.PRESENT_POSITION.address, 2)))[2]
        assert port.txrx(sid, WRITE, bytes((MX28.GOAL_POSITION.address,)) + pos)[1] == 0
        assert port.txrx(sid, WRITE, bytes((MX28.TORQUE_ENABLE.address, 1)))[1] == 0


def set_goal(port, joint: str, q: float) -> None:
    sid = CFG.joint(joint).id
    c = counts_for(joint, q).to_bytes(2, "little")
    assert port.txrx(sid, WRITE, bytes((MX28.GOAL_POSITION.address,)) + c)[1] == 0


@pytest.fixture
def port(sim_stepped, raw_port):
    p = raw_port(sim_stepped.ports[OP2])
    power_on(sim_stepped, p)
    hold_all(p)
    sim_stepped.step(500)
    return p


def test_step_settles_within_one_degree_in_one_second(sim_stepped, port):
    goal = sim_stepped.joint_positions(OP2)["r_elbow"] + math.radians(30)
    set_goal(port, "r_elbow", goal)
    errs = []
    for _ in range(10):
        sim_stepped.step(100)
        errs.append(abs(sim_stepped.joint_positions(OP2)["r_elbow"] - goal))
    assert errs[0] > math.radians(1)  # it did have to move
    # Within 1 degree by 0.8 s of simulated time, and it stays there.
    assert max(errs[7:]) < math.radians(1.0), [math.degrees(e) for e in errs]
    # The wire agrees with the ground truth to the encoder's resolution.
    present = read_u16(port, CFG.joint("r_elbow").id, MX28.PRESENT_POSITION.address)
    q = sim_stepped.joint_positions(OP2)["r_elbow"]
    assert abs(present - counts_for("r_elbow", q)) <= 1


def _sag(sim, port, p_gain: int) -> float:
    sid = CFG.joint("r_shoulder_pitch").id
    assert port.txrx(sid, WRITE, bytes((MX28.P_GAIN.address, p_gain)))[1] == 0
    goal = math.radians(30)
    set_goal(port, "r_shoulder_pitch", goal)
    sim.step(1500)
    return goal - sim.joint_positions(OP2)["r_shoulder_pitch"]


def test_gravity_sag_with_p_only(sim_stepped, port):
    soft = _sag(sim_stepped, port, 32)
    stiff = _sag(sim_stepped, port, 128)
    # The arm hangs below its goal (positive pitch swings the right arm forward and up).
    assert soft > math.radians(0.2)
    assert 0 < stiff < soft / 2  # 4x the gain, about a quarter of the sag


def test_blocked_joint_raises_overload_and_shuts_down(sim_stepped, port):
    sim_stepped.set_fault(OP2, blocked_joint="r_elbow")
    sid = CFG.joint("r_elbow").id
    q0 = sim_stepped.joint_positions(OP2)["r_elbow"]
    set_goal(port, "r_elbow", q0 + math.radians(40))
    sim_stepped.step(200)
    st = port.txrx(sid, Instruction.PING)
    assert st[1] == 0  # stalled, but not yet for long
    load = read_u16(port, sid, MX28.PRESENT_LOAD.address)
    assert (load & 1023) > 900  # pushing with (nearly) everything it has
    sim_stepped.step(600)
    st = port.txrx(sid, Instruction.PING)
    assert st[1] & ErrorBit.OVERLOAD
    assert port.txrx(sid, READ, bytes((MX28.TORQUE_ENABLE.address, 1)))[2] == b"\x00"
    assert abs(sim_stepped.joint_positions(OP2)["r_elbow"] - q0) < math.radians(1)
    # Unblocked and torque re-enabled: the error clears and the joint moves.
    sim_stepped.clear_faults(OP2)
    assert port.txrx(sid, WRITE, bytes((MX28.TORQUE_ENABLE.address, 1)))[1] == 0
    sim_stepped.step(600)
    assert port.txrx(sid, Instruction.PING)[1] == 0
    assert sim_stepped.joint_positions(OP2)["r_elbow"] - q0 > math.radians(35)


def test_overheating_bit_and_shutdown(make_sim, raw_port):
    cfg = SimConfig.default()
    cfg = dataclasses.replace(
        cfg, thermal=ThermalModel(time_constant_s=1.0, rise_at_stall_c=90.0, overload_time_s=60)
    )
    sim = make_sim(cfg, stepped=True)
    p = raw_port(sim.ports[OP2])
    power_on(sim, p)
    hold_all(p)
    sim.set_fault(OP2, blocked_joint="l_elbow")
    sid = CFG.joint("l_elbow").id
    set_goal(p, "l_elbow", sim.joint_positions(OP2)["l_elbow"] + math.radians(40))
    temps = []
    for _ in range(60):
        sim.step(50)
        temps.append(p.txrx(sid, READ, bytes((MX28.PRESENT_TEMPERATURE.address, 1)))[2][0])
    # Heated toward 25 + 90 C at stall, shut down near the 80 C limit, then cooled.
    assert temps[0] < 60 and max(temps) >= 75 and temps[-1] < max(temps)
    st = p.txrx(sid, Instruction.PING)
    # The cause of the shutdown is reported until torque is re-enabled.
    assert st[1] & ErrorBit.OVERHEATING and not st[1] & ErrorBit.OVERLOAD
    assert p.txrx(sid, READ, bytes((MX28.TORQUE_ENABLE.address, 1)))[2] == b"\x00"
    # Others stayed cool.
    assert p.txrx(1, READ, bytes((MX28.PRESENT_TEMPERATURE.address, 1)))[2][0] < 40


def test_moving_speed_limits_the_motion(sim_stepped, port):
    sid = CFG.joint("r_elbow").id
    # 50 units * 0.114 rpm = 5.7 rpm = 34 deg/s.
    assert port.txrx(sid, WRITE, bytes((MX28.MOVING_SPEED.address, 50, 0)))[1] == 0
    q0 = sim_stepped.joint_positions(OP2)["r_elbow"]
    set_goal(port, "r_elbow", q0 + math.radians(30))
    sim_stepped.step(500)
    moved = math.degrees(sim_stepped.joint_positions(OP2)["r_elbow"] - q0)
    assert 10 < moved < 22  # ~17 deg in 0.5 s, not the 30 deg an unlimited servo covers
    assert port.txrx(sid, READ, bytes((MX28.MOVING.address, 1)))[2] == b"\x01"
    sim_stepped.step(1000)
    assert port.txrx(sid, READ, bytes((MX28.MOVING.address, 1)))[2] == b"\x00"


def test_operator_hand_moves_the_limp_master(sim_stepped, raw_port):
    p = raw_port(sim_stepped.ports["master"])
    assert p.txrx(1, Instruction.PING)[1] == 0  # no CM on the master: always powered
    targets = {"r_elbow": 0.5, "l_shoulder_pitch": -0.4}
    sim_stepped.hand("master", targets)
    sim_stepped.step(1500)
    q = sim_stepped.joint_positions("master")
    for n, v in targets.items():
        assert abs(q[n] - v) < math.radians(2), (n, q[n])
    mcfg = load_robot_config("master")
    pos = read_u16(p, mcfg.joint("r_elbow").id, MX28.PRESENT_POSITION.address)
    assert abs(pos - (2048 + 0.5 * 4096 / (2 * math.pi))) < 25


def _rx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def test_link_frames_follow_the_documented_chain(sim_stepped):
    g = CFG.geometry
    base, quat = sim_stepped.robot_base(OP2)
    assert np.allclose(quat, (0, 0, 0, 1))  # op2_1 faces +x
    # q = 0 (nothing stepped yet): right arm, mount rotation about -x by +45 deg.
    m = np.array([1, -1, 1])
    rot = _rx(-math.radians(g.roll_mount_deg))
    roll = np.array(g.shoulder_pitch) * m + np.array(g.shoulder_roll) * m
    elbow = roll + rot @ (np.array(g.elbow) * m)
    hand = elbow + rot @ np.array([0, 0, -g.hand_length])
    for link, want in (("r_upper_arm", roll), ("r_forearm", elbow), ("r_hand", hand)):
        got = np.array(sim_stepped.link_position(OP2, link)) - np.array(base)
        assert np.allclose(got, want, atol=1e-4), (link, got, want)
    # op2_2 stands separation_m away, facing op2_1.
    b2, _ = sim_stepped.robot_base("op2_2")
    assert math.isclose(b2[0] - base[0], SimConfig.default().separation_m, abs_tol=1e-9)
    with pytest.raises(ValueError, match="no link"):
        sim_stepped.link_position(OP2, "tail")


def test_power_cut_leaves_the_arms_limp(sim_stepped, port):
    set_goal(port, "r_shoulder_pitch", math.radians(40))
    sim_stepped.step(800)
    held = sim_stepped.joint_positions(OP2)["r_shoulder_pitch"]
    assert abs(held - math.radians(40)) < math.radians(2)
    assert port.txrx(200, WRITE, bytes((24, 0)))[1] == 0  # CM-740: Dynamixel power off
    sim_stepped.step(800)
    assert sim_stepped.joint_positions(OP2)["r_shoulder_pitch"] < held - math.radians(20)


def test_torque_limit_caps_the_output(sim_stepped, port):
    sim_stepped.set_fault(OP2, blocked_joint="r_elbow")
    sid = CFG.joint("r_elbow").id
    assert port.txrx(sid, WRITE, bytes((MX28.TORQUE_LIMIT.address, 100, 0)))[1] == 0
    set_goal(port, "r_elbow", sim_stepped.joint_positions(OP2)["r_elbow"] + math.radians(40))
    sim_stepped.step(200)
    load = read_u16(port, sid, MX28.PRESENT_LOAD.address) & 1023
    assert 80 <= load <= 105  # ~100/1023 of stall torque, not the full 2.5 N*m
    # MAX_TORQUE (EEPROM) caps it too, whichever is lower.
    assert port.txrx(sid, WRITE, bytes((MX28.MAX_TORQUE.address, 50, 0)))[1] == 0
    sim_stepped.step(100)
    assert (read_u16(port, sid, MX28.PRESENT_LOAD.address) & 1023) <= 55


@pytest.mark.parametrize("gains", [(32, 0, 0), (100, 0, 8), (32, 0, 254)])  # (P, I, D)
def test_torque_on_is_stable_with_a_light_rotor(make_sim, raw_port, gains):
    """A light rotor (small reflected inertia) makes the back-EMF and D damping stiff for the
    1 ms step (b*dt/J ~ 4); integrated explicitly that oscillated up to PyBullet's velocity
    clamp and overheated to 80 C within tenths of a second. It must settle like the servo."""
    cfg = SimConfig.default()
    cfg = dataclasses.replace(cfg, motor=dataclasses.replace(cfg.motor, reflected_inertia=1e-4))
    sim = make_sim(cfg, stepped=True)
    p = raw_port(sim.ports[OP2])
    power_on(sim, p)
    hold_all(p)
    kp, ki, kd = gains
    for sid in range(1, 7):
        assert p.txrx(sid, WRITE, bytes((MX28.D_GAIN.address, kd, ki, kp)))[1] == 0
    q0 = sim.joint_positions(OP2)
    goals = {"r_elbow": q0["r_elbow"] + math.radians(30), "l_shoulder_pitch": math.radians(30)}
    for joint, q in goals.items():
        set_goal(p, joint, q)
    sim.step(1500)
    a = sim.joint_positions(OP2)
    sim.step(50)
    b = sim.joint_positions(OP2)
    for joint, q in goals.items():
        assert abs(b[joint] - q) < math.radians(2), (joint, math.degrees(b[joint] - q))
    # At rest (no buzz), cool, no error bits, torque still on.
    assert max(abs(b[n] - a[n]) for n in b) < math.radians(0.2)
    for sid in range(1, 7):
        st = p.txrx(sid, READ, bytes((MX28.PRESENT_TEMPERATURE.address, 1)))
        assert st[1] == 0 and st[2][0] < 30, (sid, st)
        assert p.txrx(sid, READ, bytes((MX28.TORQUE_ENABLE.address, 1)))[2] == b"\x01"
