"""The simulator's robot descriptions (hil_sim/robots/*.toml) and robotctl's configs against them.

The descriptions are the physical robots; robotctl's shipped configs are what the host
believes about them. `mismatches` is the check "would this config drive that robot
correctly": same bus, same servo IDs, the host's counts<->radians conversion equal to how
each servo is really mounted, the software limits inside the mechanical stops, the same
link geometry.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from sim_wire_helpers import power_on

from hil_sim import SimConfig
from hil_sim.config import parse_sim_config
from hil_sim.robot import DESCRIPTION_DIR, load_robot_description
from robotctl.bus.codec import JointCodec
from robotctl.errors import ConfigError
from robotctl.robot.config import ArmGeometry, RobotConfig, load_robot_config
from robotctl.robot.control_table import MX28, Instruction

ROBOTS = ("op2_1", "op2_2", "master")
COUNT_TOLERANCE = 0.5  # one encoder step, rounded either way


def mismatches(host: RobotConfig, desc) -> list[str]:
    """What in robot config `host` does not fit the physical robot `desc` (empty: all fits)."""
    bad = []
    for key in ("kind", "baud", "controller_id"):
        if getattr(host, key) != getattr(desc, key):
            bad.append(f"{key}: config {getattr(host, key)!r}, robot {getattr(desc, key)!r}")
    codec = JointCodec(host)
    for k, jc in enumerate(host.joints):
        jm = desc.joint(jc.name)
        if jc.id != jm.id:
            bad.append(f"{jc.name}: config ID {jc.id}, the servo on that joint is ID {jm.id}")
        # The host's conversion against the servo's real reading over the whole config range:
        # this is where a direction, offset, gear ratio or resolution error shows.
        for q in np.linspace(jc.min, jc.max, 9):
            qs = np.array([q if i == k else 0.0 for i in range(len(host.joints))])
            host_counts = float(codec.servo_counts(qs)[k])
            real = float(jm.counts(q, desc.encoder))
            if abs(host_counts - real) > COUNT_TOLERANCE:
                bad.append(
                    f"{jc.name}: at {math.degrees(q):.1f} deg the config expects "
                    f"{host_counts:.0f} counts, the servo reads {real:.0f}"
                )
                break
        if jc.min < jm.min or jc.max > jm.max:
            bad.append(
                f"{jc.name}: config limits {math.degrees(jc.min):.1f}..{math.degrees(jc.max):.1f}"
                f" deg outside the mechanical stops "
                f"{math.degrees(jm.min):.1f}..{math.degrees(jm.max):.1f}"
            )
    for f in dataclasses.fields(ArmGeometry):
        h, r = getattr(host.geometry, f.name), getattr(desc.geometry, f.name)
        if not np.allclose(h, r, rtol=0.0, atol=1e-6):
            bad.append(f"geometry.{f.name}: config {h}, robot {r}")
    return bad


@pytest.mark.parametrize("name", ROBOTS)
def test_shipped_configs_fit_the_simulated_robots(name):
    host = load_robot_config(name)
    desc = SimConfig.default().robot(name)
    assert desc.source.startswith(str(DESCRIPTION_DIR))  # the simulator's own, not the config
    assert mismatches(host, desc) == []


def _joint_changed(cfg: RobotConfig, joint: str, **kw) -> RobotConfig:
    js = tuple(dataclasses.replace(j, **kw) if j.name == joint else j for j in cfg.joints)
    return dataclasses.replace(cfg, joints=js)


@pytest.mark.parametrize(
    "change,expect",
    [
        (lambda c: _joint_changed(c, "r_elbow", direction=-1), "r_elbow: at -90.0 deg"),
        (lambda c: _joint_changed(c, "l_shoulder_roll", offset=math.radians(3)), "l_shoulder_roll"),
        (lambda c: _joint_changed(c, "r_shoulder_pitch", id=7), "config ID 7"),
        (lambda c: _joint_changed(c, "l_elbow", max=math.radians(120)), "mechanical stops"),
        (
            lambda c: dataclasses.replace(
                c, geometry=dataclasses.replace(c.geometry, hand_length=0.15)
            ),
            "geometry.hand_length",
        ),
        (lambda c: dataclasses.replace(c, controller_id=None), "controller_id"),
    ],
)
def test_the_cross_check_catches_a_wrong_config(change, expect):
    host = change(load_robot_config("op2_1"))
    bad = mismatches(host, SimConfig.default().robot("op2_1"))
    assert len(bad) == 1 and expect in bad[0], bad


def test_the_cross_check_catches_a_different_robot(tmp_path):
    """A robot built with one servo turned over (and one re-zeroed) fails the shipped config."""
    text = (DESCRIPTION_DIR / "op2.toml").read_text()
    head, sep, rest = text.partition('name = "l_elbow"')
    rest = rest.replace("direction = 1", "direction = -1", 1)
    text = head + sep + rest
    head, sep, rest = text.partition('name = "r_shoulder_roll"')
    text = head + sep + rest.replace("zero_offset_counts = 0", "zero_offset_counts = 40", 1)
    (tmp_path / "op2.toml").write_text(text)
    desc = load_robot_description(tmp_path / "op2.toml", "op2_1")
    bad = mismatches(load_robot_config("op2_1"), desc)
    assert [b.split(":")[0] for b in bad] == ["r_shoulder_roll", "l_elbow"], bad


def _variant(tmp_path: Path, old: str, new: str) -> Path:
    text = (DESCRIPTION_DIR / "op2.toml").read_text()
    assert old in text, old
    p = tmp_path / "bad.toml"
    p.write_text(text.replace(old, new, 1))
    return p


@pytest.mark.parametrize(
    "old,new,key,problem",
    [
        (
            "direction = 1",
            "direction = 0",
            r"joints\[0\] \(r_shoulder_pitch\)\.direction",
            "1 or -1",
        ),
        ("gear_ratio = 1.0", "gear_ratio = 0.0", r"\.gear_ratio", "must be > 0"),
        ("axis = [0.0, -1.0, 0.0]", "axis = [0.0, -2.0, 0.0]", r"\.axis", "unit vector"),
        ("stop_deg = [-105.0, 105.0]", "stop_deg = [-185.0, 105.0]", r"\.stop_deg", "encoder"),
        ("stop_deg = [-105.0, 105.0]", "stop_deg = [10.0, 5.0]", r"\.stop_deg", "below"),
        ("\nid = 2\n", "\nid = 1\n", r"joints\[1\] \(l_shoulder_pitch\)\.id", "duplicate ID 1"),
        ("\nid = 6\n", "\nid = 200\n", r"\.id", "sub-controller"),
        ("counts_per_rev = 4096", "counts_per_rev = 1", r"encoder\.counts_per_rev", "integer"),
        ("baud = 1000000", "baud = 1000001", "baud", r"2,000,000/\(v\+1\)"),
        ('kind = "op2"', 'kind = "hexapod"', "kind", "must be one of"),
        ("hand_length = 0.129", "hand_length = -0.1", r"geometry\.hand_length", "> 0"),
        ("bracket_mass = 0.02", "", r"geometry\.bracket_mass", "missing"),
        ("gear_ratio = 1.0", "gear = 1.0", r"joints\[0\]\.gear:", "unknown key"),
        ('name = "l_elbow"', 'name = "l_knee"', r"joints\[5\]\.name", "unknown joint"),
    ],
)
def test_bad_description_refused(tmp_path, old, new, key, problem):
    p = _variant(tmp_path, old, new)
    with pytest.raises(ConfigError) as e:
        load_robot_description(p)
    msg = str(e.value)
    assert msg.startswith(f"{p}: ") and e.match(key) and e.match(problem), msg


def test_sim_config_names_descriptions(tmp_path):
    """A description next to the sim config wins over a shipped one of the same name; a
    robot config name is not a description."""
    (tmp_path / "op2.toml").write_text(
        (DESCRIPTION_DIR / "op2.toml").read_text().replace("\nid = 5\n", "\nid = 15\n", 1)
    )
    cfg = parse_sim_config({"robots": {"a": "op2.toml", "b": "master"}}, str(tmp_path / "s.toml"))
    assert cfg.names == ("a", "b") and cfg.robot("a").joint("r_elbow").id == 15
    assert cfg.robot("b").kind == "master" and cfg.robot("b").controller_id is None
    with pytest.raises(ConfigError, match=r"s\.toml: robots\.x: op2_1: no such robot description"):
        parse_sim_config({"robots": {"x": "op2_1"}}, str(tmp_path / "s.toml"))


def test_the_servos_read_the_joints_as_described(make_sim, raw_port, tmp_path):
    """The simulator mounts each servo as its description says (direction, zero offset, gear
    ratio) and nothing else: an encoder read over the wire against PyBullet's joint angle."""
    text = (DESCRIPTION_DIR / "op2.toml").read_text()
    head, sep, rest = text.partition('name = "r_elbow"')
    rest = rest.replace("direction = 1", "direction = -1", 1)
    rest = rest.replace("zero_offset_counts = 0", "zero_offset_counts = 100", 1)
    rest = rest.replace("gear_ratio = 1.0", "gear_ratio = 1.5", 1)
    rest = rest.replace("stop_deg = [-105.0, 105.0]", "stop_deg = [-60.0, 60.0]", 1)
    (tmp_path / "op2.toml").write_text(head + sep + rest)
    cfg = dataclasses.replace(
        SimConfig.default(), robots=(load_robot_description(tmp_path / "op2.toml", "op2_1"),)
    )
    sim = make_sim(cfg, stepped=True)
    port = raw_port(sim.ports["op2_1"])
    power_on(sim, port)
    sim.hand("op2_1", {"r_elbow": 0.5, "l_elbow": 0.5})
    sim.step(1500)
    q = sim.joint_positions("op2_1")
    assert abs(q["r_elbow"] - 0.5) < math.radians(2)

    def present(sid: int) -> int:
        st = port.txrx(sid, Instruction.READ, bytes((MX28.PRESENT_POSITION.address, 2)))
        return int.from_bytes(st[2], "little")

    k = 4096 / (2 * math.pi)
    assert abs(present(5) - (2048 + 100 - 1.5 * q["r_elbow"] * k)) <= 1  # as remounted
    assert abs(present(6) - (2048 + q["l_elbow"] * k)) <= 1  # as shipped
    # Torque: a goal 150 counts above the reading turns the remounted joint by -150/(1.5 k)
    # rad (its direction is -1, its gear 1.5).
    sim.hand("op2_1", None)
    goal = present(5) + 150
    for it, data in ((MX28.GOAL_POSITION, goal.to_bytes(2, "little")), (MX28.TORQUE_ENABLE, b"\1")):
        assert port.txrx(5, Instruction.WRITE, bytes((it.address,)) + data)[1] == 0
    sim.step(1500)
    moved = sim.joint_positions("op2_1")["r_elbow"] - q["r_elbow"]
    assert abs(moved - (-150 / (1.5 * k))) < math.radians(2), math.degrees(moved)
