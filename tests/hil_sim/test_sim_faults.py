"""Injected faults, each observed on the wire (stepped simulator, seeded randomness)."""

from __future__ import annotations

import dataclasses

import pytest
from sim_wire_helpers import OP2, packet, power_on

from hil_sim import FaultSpec, SimConfig
from hil_sim.config import parse_sim_config
from robotctl.errors import ConfigError
from robotctl.robot.control_table import CM730, MX28, ErrorBit, Instruction

PING, READ = Instruction.PING, Instruction.READ


@pytest.fixture
def port(sim_stepped, raw_port):
    p = raw_port(sim_stepped.ports[OP2])
    power_on(sim_stepped, p)
    return p


def test_dropped_status_packets(sim_stepped, port):
    sim_stepped.set_fault(OP2, drop_prob=1.0)
    assert port.txrx(1, PING, timeout=0.05) is None
    sim_stepped.set_fault(OP2, drop_prob=0.5)
    before = sim_stepped.stats()["ports"][OP2]["dropped"]
    got = sum(port.txrx(1, PING, timeout=0.05) is not None for _ in range(40))
    port.quiet(0.2)  # an answer later than 50 ms (a loaded machine) is not a drop
    dropped = sim_stepped.stats()["ports"][OP2]["dropped"] - before
    assert 5 < dropped < 35  # seeded; about half
    # A dropped answer never arrives (late ones are counted by the simulator as sent).
    assert 0 < got <= 40 - dropped
    sim_stepped.clear_faults(OP2)
    assert all(port.txrx(1, PING) is not None for _ in range(10))


def test_corrupted_bytes(sim_stepped, port):
    sim_stepped.set_fault(OP2, corrupt_prob=0.2)
    bad = 0
    for _ in range(20):
        st = port.txrx(2, READ, bytes((0, 8)), timeout=0.05)
        bad += st is None or not st[3] or st[0] != 2 or len(st[2]) != 8
        port.quiet(0.01)  # a corrupted LEN can leave a partial packet: start afresh
        port.buf.clear()
    assert bad >= 5
    assert sim_stepped.stats()["ports"][OP2]["corrupted_bytes"] > 0


def test_extra_latency(sim_stepped, port):
    sim_stepped.set_fault(OP2, extra_latency_s=0.02)
    t0 = port.send(packet(3, PING))
    st = port.status(timeout=1.0)
    assert st is not None and st[4] - t0 >= 0.02


def test_silent_servo_from_time_t(sim_stepped, port):
    t = sim_stepped.time()
    sim_stepped.set_fault(OP2, silent_servo=(5, t + 0.1))
    assert port.txrx(5, PING) is not None
    sim_stepped.step(150)
    assert port.txrx(5, PING, timeout=0.05) is None
    assert port.txrx(4, PING) is not None
    # In a bulk read the chain stops at the silent servo (the next waits for its status).
    req = bytes((0, 2, 1, 36, 2, 5, 36, 2, 3, 36))
    port.send(packet(0xFE, Instruction.BULK_READ, req))
    assert port.status()[0] == 1
    assert port.status(timeout=0.05) is None


def test_supply_voltage_sag(sim_stepped, port):
    sim_stepped.set_fault(OP2, supply_voltage=10.5)
    assert port.txrx(1, READ, bytes((MX28.PRESENT_VOLTAGE.address, 1)))[2] == bytes((105,))
    assert port.txrx(200, READ, bytes((CM730.PRESENT_VOLTAGE.address, 1)))[2] == bytes((105,))
    assert port.txrx(1, PING)[1] == 0  # within the 6..16 V limits
    sim_stepped.set_fault(OP2, supply_voltage=5.0)
    assert port.txrx(1, PING)[1] & ErrorBit.INPUT_VOLTAGE


def test_bad_fault_requests_are_refused(sim_stepped):
    with pytest.raises(ValueError, match="blocked_joint"):
        sim_stepped.set_fault(OP2, blocked_joint="tail")
    with pytest.raises(ValueError, match="drop_prob"):
        sim_stepped.set_fault(OP2, drop_prob=2.0)
    with pytest.raises(ValueError, match="no robot"):
        sim_stepped.set_fault("op2_9", drop_prob=0.1)


def test_faults_from_config(make_sim, raw_port):
    cfg = SimConfig.default().with_faults("op2_2", FaultSpec(drop_prob=1.0))
    sim = make_sim(cfg, stepped=True)
    p1, p2 = raw_port(sim.ports[OP2]), raw_port(sim.ports["op2_2"])
    assert p1.txrx(200, PING) is not None
    assert p2.txrx(200, PING, timeout=0.05) is None


def test_sim_config_validation_names_the_key():
    base = {"robots": {"op2_1": "op2"}}  # robot op2_1, built as hil_sim/robots/op2.toml
    with pytest.raises(ConfigError, match=r"f\.toml: faults\.op2_1\.drop_prob"):
        parse_sim_config({**base, "faults": {"op2_1": {"drop_prob": 3}}}, "f.toml")
    with pytest.raises(ConfigError, match=r"faults\.op2_7: no such robot"):
        parse_sim_config({**base, "faults": {"op2_7": {}}}, "f.toml")
    with pytest.raises(ConfigError, match=r"motor\.stall: unknown key"):
        parse_sim_config({**base, "motor": {"stall": 1}}, "f.toml")
    with pytest.raises(ConfigError, match="physics_hz"):
        parse_sim_config({**base, "physics_hz": 10}, "f.toml")
    with pytest.raises(ConfigError, match="wheels: unknown key"):
        parse_sim_config({**base, "wheels": 4}, "f.toml")
    cfg = parse_sim_config({**base, "separation_m": 0.8}, "f.toml")
    assert cfg.names == ("op2_1",) and cfg.separation_m == 0.8
    assert dataclasses.asdict(cfg.motor)["stall_torque_nm"] == 2.5
