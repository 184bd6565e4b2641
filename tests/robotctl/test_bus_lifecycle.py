"""Op2Bus lifecycle against the simulator: state checks, port ownership, configure, close."""

from __future__ import annotations

import dataclasses
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from dynamixel_sdk import COMM_SUCCESS, PacketHandler, PortHandler

from robotctl.bus.op2_bus import Op2Bus
from robotctl.bus.state import BusLifecycle
from robotctl.errors import BusError, PortBusy, StateError
from robotctl.robot.control_table import CENTER_COUNT, COUNTS_PER_REV, MX28


def _sdk_read(port_path: str, dxl_id: int, item: MX28) -> int:
    """Read a register with plain dynamixel-sdk, independently of robotctl's bus."""
    port = PortHandler(port_path)
    assert port.setBaudRate(1_000_000)
    try:
        ph = PacketHandler(1.0)
        for _ in range(5):
            data, result, _ = ph.readTxRx(port, dxl_id, item.address, item.size)
            if result == COMM_SUCCESS:
                return int.from_bytes(bytes(data), "little")
        raise AssertionError(f"SDK read of {item.name} from {dxl_id}: {ph.getTxRxResult(result)}")
    finally:
        port.closePort()


def test_misuse_raises_state_error(make_bus):
    b = make_bus()
    for call in (
        b.read_state,
        lambda: b.write_goals(np.zeros(6)),
        lambda: b.set_torque(True),
        b.configure,
        lambda: b.scan([1]),
    ):
        with pytest.raises(StateError, match="closed"):
            call()
    b.open()
    try:
        with pytest.raises(StateError, match="already open"):
            b.open()
        with pytest.raises(StateError, match="needs configured"):
            b.read_state()
        with pytest.raises(StateError, match="needs configured"):
            b.write_goals(np.zeros(6))
        with pytest.raises(StateError, match="needs configured"):
            b.set_torque(True)
        b.set_torque(False)  # always allowed on an open bus: it is the safe direction
        # Torque on needs a goal written since torque was last off (no jump to a stale goal).
        b.configure()
        with pytest.raises(StateError, match="no goal written"):
            b.set_torque(True)
        b.write_goals(b.read_state(retries=2).position)
        b.set_torque(True)
        b.set_torque(True)  # already on: nothing stale about it
        b.set_torque(False)
        with pytest.raises(StateError, match="no goal written"):
            b.set_torque(True)
    finally:
        b.close()
    b.close()  # idempotent
    assert b.state is BusLifecycle.CLOSED


def test_second_owner_of_a_port_is_refused(bus, bus_sim, op2_config, robot):
    other = Op2Bus(op2_config, port=bus_sim.ports[robot])
    with pytest.raises(PortBusy, match="already in use"):
        other.open()
    assert other.state is BusLifecycle.CLOSED
    # The first owner is unaffected.
    assert bus.read_state(retries=2).ok.all()


def test_configure_sets_and_verifies_registers(bus_sim, op2_config, robot, make_bus):
    path = bus_sim.ports[robot]
    with make_bus() as b:
        b.configure()
        assert b.state is BusLifecycle.CONFIGURED
    # Read back with plain dynamixel-sdk after the bus has released the port.
    for j in op2_config.joints:
        assert _sdk_read(path, j.id, MX28.MODEL_NUMBER) == 29
        assert _sdk_read(path, j.id, MX28.RETURN_DELAY_TIME) == op2_config.return_delay_us // 2
        assert _sdk_read(path, j.id, MX28.STATUS_RETURN_LEVEL) == op2_config.status_return_level
        assert _sdk_read(path, j.id, MX28.P_GAIN) == j.servo_gains.p
        assert _sdk_read(path, j.id, MX28.I_GAIN) == j.servo_gains.i
        assert _sdk_read(path, j.id, MX28.D_GAIN) == j.servo_gains.d
        assert _sdk_read(path, j.id, MX28.TORQUE_ENABLE) == 0  # close() turned it off
        cw = _sdk_read(path, j.id, MX28.CW_ANGLE_LIMIT)
        ccw = _sdk_read(path, j.id, MX28.CCW_ANGLE_LIMIT)
        ends = sorted(
            CENTER_COUNT + (j.direction * q + j.offset) * COUNTS_PER_REV / (2 * math.pi)
            for q in (j.min, j.max)
        )
        # Rounded inwards: never wider than the joint limits, at most one count narrower.
        assert ends[0] <= cw < ends[0] + 1
        assert ends[1] - 1 < ccw <= ends[1]


def test_configure_repairs_a_changed_register(op2_config, make_bus):
    with make_bus() as b:
        b.configure()
        elbow = op2_config.joint("r_elbow")
        # Someone changed the P gain behind our back (a sync write of gains does that too).
        b.write_goals(b.read_state(retries=2).position, servo_gains=[elbow.servo_gains] * 6)
        b.write_goals(
            b.read_state(retries=2).position,
            servo_gains=[type(elbow.servo_gains)(p=10, i=0, d=0)] * 6,
        )
        assert b.read_register("r_elbow", MX28.P_GAIN) == 10
        b.configure()
        assert b.read_register("r_elbow", MX28.P_GAIN) == elbow.servo_gains.p


def test_context_manager_turns_torque_off(bus_sim, op2_config, robot, make_bus):
    path = bus_sim.ports[robot]
    b = make_bus()
    with pytest.raises(RuntimeError, match="boom"), b:
        b.configure()
        b.write_goals(b.read_state(retries=2).position)
        b.set_torque(True)
        assert b.read_register(1, MX28.TORQUE_ENABLE) == 1
        raise RuntimeError("boom")
    assert b.state is BusLifecycle.CLOSED
    for j in op2_config.joints:
        assert _sdk_read(path, j.id, MX28.TORQUE_ENABLE) == 0


def test_configure_refuses_a_device_that_is_not_an_mx28(op2_config, make_bus):
    # A config that (wrongly) puts l_elbow at ID 200, where the CM-740 answers.
    joints = tuple(
        dataclasses.replace(j, id=200) if j.name == "l_elbow" else j for j in op2_config.joints
    )
    wrong = dataclasses.replace(op2_config, controller_id=None, joints=joints)
    with (
        make_bus(config=wrong) as b,
        pytest.raises(
            BusError, match=r"servo 200 \(l_elbow\) .* is a CM-7[34]0 .*expected an MX-28"
        ),
    ):
        b.configure()


def test_status_return_level_2_confirms_writes(op2_config, make_bus):
    level2 = dataclasses.replace(op2_config, status_return_level=2)
    with make_bus(config=level2) as b:
        b.configure()
        assert all(b.read_register(j.id, MX28.STATUS_RETURN_LEVEL) == 2 for j in level2.joints)
        s = b.read_state(retries=2)
        assert s.ok.all()
        b.write_goals(s.position)
        b.set_torque(True)
        b.set_torque(False)
    # Back to the configs' level 1 (servos answer reads only), verified by read-back.
    with make_bus() as b:
        b.configure()
        assert all(b.read_register(j.id, MX28.STATUS_RETURN_LEVEL) == 1 for j in op2_config.joints)
        assert b.read_state(retries=2).ok.all()


_FORGETFUL_SCRIPT = """
import dataclasses, sys
from robotctl.bus.op2_bus import Op2Bus
from robotctl.robot.config import load_robot_config
cfg = dataclasses.replace(load_robot_config("op2_1"), retries=5)
bus = Op2Bus(cfg, port=sys.argv[1], margin_s=0.05)
bus.open()
bus.configure()
bus.write_goals(bus.read_state(retries=2).position)
bus.set_torque(True)
print("torque on", flush=True)
raise RuntimeError("the script dies without closing its bus")
"""


def test_a_script_that_dies_without_close_leaves_torque_off(bus_sim, op2_config, robot):
    path = bus_sim.ports[robot]
    repo = Path(__file__).resolve().parents[2]
    env = {**os.environ, "PYTHONPATH": str(repo)}
    proc = subprocess.run(
        [sys.executable, "-c", _FORGETFUL_SCRIPT, path],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert "torque on" in proc.stdout, proc.stderr
    assert proc.returncode == 1 and "dies without closing" in proc.stderr
    for j in op2_config.joints:
        assert _sdk_read(path, j.id, MX28.TORQUE_ENABLE) == 0
