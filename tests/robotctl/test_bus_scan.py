"""Scanning and Dynamixel power gating, on a freshly started simulator (servos unpowered)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from robotctl.bus.link import DxlLink
from robotctl.bus.op2_bus import Op2Bus
from robotctl.cli.main import main
from robotctl.cli.scan import parse_ids
from robotctl.errors import BusTimeout, StateError
from robotctl.robot.control_table import CM_ID, MX28

pytestmark = pytest.mark.timeout(180)  # hang guard


@pytest.fixture(scope="module")
def fresh_sim(sim_factory):
    with sim_factory() as sim:  # has answered a PING of the sub-controller, nothing more
        yield sim


def test_servos_are_silent_until_powered_and_open_powers_them(fresh_sim, op2_config, robot):
    path = fresh_sim.ports[robot]
    # Before anything switched Dynamixel power on, only the sub-controller answers.
    link = DxlLink(path, 1_000_000, retries=1, margin_s=0.05)
    link.open()
    try:
        assert link.ping(CM_ID) >> 8 in (115, 116)
        assert link.read_int(CM_ID, 24, 1) == 0
        with pytest.raises(BusTimeout, match=r"ID 1 did not answer"):
            link.ping(1)
    finally:
        link.close()
    # A bus on a config without a sub-controller cannot power them: the servos stay silent
    # and open() says what to check.
    bare = dataclasses.replace(op2_config, controller_id=None, retries=1)
    with pytest.raises(BusTimeout, match=r"servo 1 \(r_shoulder_pitch\) did not answer on"):
        Op2Bus(bare, port=path, margin_s=0.05).open()
    # The real config switches power on through ID 200 and finds all six.
    with Op2Bus(op2_config, port=path, margin_s=0.05) as bus:
        assert bus.powered_on_by_open
        bus.configure()
        assert bus.read_state(retries=2).ok.all()
        # Power off: the servos fall silent and the bus drops back to "open".
        bus.set_power(False)
        with pytest.raises(StateError, match="needs configured"):
            bus.read_state()
        with pytest.raises(BusTimeout, match=r"is Dynamixel power on \(ID 200, register 24\)"):
            bus.read_register("r_elbow", MX28.PRESENT_POSITION)
        # Power on again: RAM defaults (torque off), configure again, all answer.
        bus.set_power(True)
        bus.configure()
        assert bus.read_state(retries=2).ok.all()
        assert bus.read_register("r_elbow", MX28.TORQUE_ENABLE) == 0


def test_scan_cli_powers_the_servos_and_lists_them(fresh_sim, robot, capsys, tmp_path, monkeypatch):
    path = fresh_sim.ports[robot]
    # Make sure Dynamixel power is off (the previous test may have left it on).
    link = DxlLink(path, 1_000_000, retries=2, margin_s=0.05)
    link.open()
    try:
        link.write(CM_ID, 24, b"\x00", confirm=link.read_int(CM_ID, 16, 1) == 2)
        assert link.read_int(CM_ID, 24, 1) == 0
    finally:
        link.close()
    rc = main(["scan", "--port", path, "--ids", "0-8,200", "--margin-ms", "50"])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "Dynamixel power off: switched it on" in out
    lines = [ln.split() for ln in out.splitlines()]
    rows = {int(r[0]): r for r in lines if len(r) >= 6 and r[0].isdigit()}
    assert sorted(rows) == [1, 2, 3, 4, 5, 6, 200], out
    for i in range(1, 7):
        assert rows[i][1] == "MX-28"
        assert rows[i][3] == "deg" or rows[i][4] == "deg"  # position column in degrees
    assert rows[200][1] in ("CM-730", "CM-740")
    # Scanning again, by the sim:NAME spec of a `robotctl sim` ports file: power is already
    # on, nothing to switch.
    ports_file = tmp_path / "ports.json"
    ports_file.write_text(json.dumps({"pid": fresh_sim.pid, "ports": fresh_sim.ports}))
    monkeypatch.setenv("ROBOTCTL_SIM_PORTS", str(ports_file))
    assert main(["scan", "--port", f"sim:{robot}", "--ids", "5", "--margin-ms", "50"]) == 0
    out = capsys.readouterr().out
    assert f"scanning {path} " in out
    assert "switched it on" not in out and "MX-28" in out


def test_bus_scan_reports_position_voltage_temperature(fresh_sim, op2_config, robot, sim_wait):
    with Op2Bus(op2_config, port=fresh_sim.ports[robot], margin_s=0.05) as bus:
        bus.configure()
        # Hold the arms still: limp, just powered, they swing, and the scan (with timeouts
        # for the absent IDs) takes a while on a loaded machine.
        bus.write_goals(bus.read_state(retries=2).position)
        bus.set_torque(True)
        sim_wait(fresh_sim, 1.0)
        found = {s.id: s for s in bus.scan(list(range(0, 10)) + [CM_ID, 201])}
        state = bus.read_state(retries=2)
    assert sorted(found) == [1, 2, 3, 4, 5, 6, CM_ID]
    for k, j in enumerate(op2_config.joints):
        s = found[j.id]
        assert (s.model, s.model_name, s.error) == (29, "MX-28", 0)
        assert s.firmware is not None and s.temperature_c is not None
        assert s.voltage_v == pytest.approx(12.0, abs=0.2)
        # Scan shows the servo's own angle in degrees; the bus the joint angle in radians.
        servo_deg = np.degrees(j.direction * state.position[k] + j.offset)
        assert s.position_deg == pytest.approx(servo_deg, abs=1.0)
    assert found[CM_ID].position_deg is None and found[CM_ID].model_name in ("CM-730", "CM-740")


def test_scan_cli_on_an_empty_bus_and_bad_ids(fresh_sim, capsys):
    # The master's port has no sub-controller and the IDs asked for are not there.
    rc = main(["scan", "--port", fresh_sim.ports["master"], "--ids", "100-102", "--no-power"])
    assert rc == 1
    assert "nothing answered" in capsys.readouterr().out
    for bad in ("5-1", "1-x", "300"):
        with pytest.raises(Exception, match="ID"):
            parse_ids(bad)
    assert parse_ids("1-3,200,2") == [1, 2, 3, 200]
