"""Every injected fault ends in a counted error or a per-servo status, never a crash or hang.

Faults are set on the running simulator's port; the bus fixture clears them afterwards.
Cycles run back to back (no 8 ms pacing) to keep the tests short.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import time
import tty

import numpy as np
import pytest

from robotctl.bus.link import MAX_RETURN_DELAY_S, DxlLink
from robotctl.bus.state import is_sub_controller
from robotctl.errors import BusCorrupt, BusError, BusTimeout
from robotctl.robot.control_table import CM730, CM_ID, MX28

DEG = math.pi / 180
pytestmark = pytest.mark.timeout(120)  # hang guard


def _cycles(bus, n, goal=None, retries=0):
    """n read+write cycles; returns the stack of ok flags (n, 6)."""
    oks = []
    for _ in range(n):
        s = bus.read_state(retries=retries)
        oks.append(s.ok)
        bus.write_goals(goal if goal is not None else _hold(bus, s))
    return np.array(oks)


def _hold(bus, s):
    # Missing positions stay at their last good value; clip so a NaN never reaches a goal.
    lo = [j.min for j in bus.config.joints]
    hi = [j.max for j in bus.config.joints]
    return np.clip(np.where(np.isfinite(s.position), s.position, 0.0), lo, hi)


def _recovers(bus, within_s=5.0):
    """After clear_faults every servo answers again (an injected latency leaves a backlog of
    late status packets on the half-duplex wire that has to drain first)."""
    end = time.monotonic() + within_s
    while time.monotonic() < end:
        if bus.read_state(retries=2).ok.all():
            return True
    return False


def test_dropped_status_packets_are_counted(bus, bus_sim, robot):
    bus_sim.set_fault(robot, drop_prob=0.2)
    oks = _cycles(bus, 60)
    st = bus.stats
    assert st.timeouts > 0 and sum(st.servo_misses.values()) > 0
    assert st.flushes > 0
    missed = (~oks).sum()
    assert 0 < missed < oks.size  # some lost, most through
    # Every miss is accounted for as a timeout or a damaged packet.
    assert st.timeouts + st.corrupt >= missed
    bus_sim.clear_faults(robot)
    assert _recovers(bus)


def test_corrupted_bytes_are_counted(bus, bus_sim, robot):
    bus_sim.set_fault(robot, corrupt_prob=0.01)  # ~1 flipped bit per 100 status bytes
    oks = _cycles(bus, 60)
    assert bus.stats.corrupt > 0
    assert (~oks).sum() > 0
    bus_sim.clear_faults(robot)
    assert _recovers(bus)


def test_corruption_in_single_transactions_is_retried_or_raised(bus, bus_sim, robot):
    bus_sim.set_fault(robot, corrupt_prob=0.02)
    outcomes = {"ok": 0, "raised": 0}
    for _ in range(20):
        try:
            bus.read_register("r_elbow", MX28.PRESENT_POSITION)
            outcomes["ok"] += 1
        except (BusTimeout, BusCorrupt):
            outcomes["raised"] += 1
    assert outcomes["ok"] > 0
    assert bus.stats.corrupt > 0 and bus.stats.retries > 0


def test_small_extra_latency_within_the_margin_is_tolerated(bus, bus_sim, robot):
    bus_sim.set_fault(robot, extra_latency_s=0.0005)
    oks = _cycles(bus, 20, retries=1)  # the retry covers a stall of the loaded machine
    assert oks.mean() > 0.95, oks.astype(int)


def test_silent_servo_is_marked_not_ok_and_the_rest_keep_going(bus, bus_sim, robot):
    k = bus.config.joint_names.index("r_elbow")
    before = bus.read_state(retries=2)
    bus_sim.set_fault(robot, silent_servo=(5, bus_sim.time()))
    oks = _cycles(bus, 20, retries=1)
    assert not oks[:, k].any()
    # A silent servo silences those after it in the bulk read (each waits for the previous
    # one's status packet); from the next cycle on the bus asks it last.
    others = np.delete(oks[1:], k, axis=1)
    assert others.mean() > 0.9, oks.astype(int)
    assert bus.stats.servo_misses.get(5, 0) >= 20
    s = bus.read_state()
    assert not s.ok[k]
    assert s.position[k] == pytest.approx(before.position[k], abs=2 * DEG)  # last good value
    with pytest.raises(BusTimeout, match=r"servo 5 \(r_elbow\) did not answer"):
        bus.read_register("r_elbow", MX28.PRESENT_POSITION)


def test_blocked_joint_raises_the_overload_bit(bus, bus_sim, sim_wait, robot):
    here = bus.read_state(retries=2).position
    bus.write_goals(here)
    bus.set_torque(True)
    bus_sim.set_fault(robot, blocked_joint="r_elbow")
    goal = here.copy()
    goal[4] = here[4] + 60 * DEG if here[4] < 0 else here[4] - 60 * DEG
    bus.write_goals(goal)
    sim_wait(bus_sim, 1.5)  # overload needs the stall to last (hil_sim: 0.5 s)
    s = bus.read_state(retries=2)
    k = bus.config.joint_names.index("r_elbow")
    assert s.ok[k]
    assert int(s.error[k]) & 0x20, f"error byte {s.error[k]:#x}"
    assert bus.stats.servo_error_bits["OVERLOAD"] > 0
    # Overload is in the shutdown mask: the servo has dropped its torque.
    assert bus_sim.servo_state(robot)["r_elbow"]["shutdown"]
    # The other servos report no overload.
    assert not any(int(e) & 0x20 for i, e in enumerate(s.error) if i != k)


def test_voltage_sag_shows_in_the_voltage_reading(bus, bus_sim, sim_wait, robot):
    bus_sim.set_fault(robot, supply_voltage=10.5)
    sim_wait(bus_sim, 0.05)
    s = bus.read_state(retries=2)
    assert s.ok.all()
    assert np.allclose(s.voltage, 10.5, atol=0.15)
    bus_sim.clear_faults(robot)
    sim_wait(bus_sim, 0.05)
    assert np.allclose(bus.read_state(retries=2).voltage, 12.0, atol=0.15)


def test_faults_during_set_up_end_in_typed_errors(bus_sim, make_bus, op2_config, robot):
    # open() and configure() under heavy drops and corruption either succeed (retries) or
    # raise one of the bus's own errors naming the servo; never anything else.
    few_retries = dataclasses.replace(op2_config, retries=1)
    outcomes = []
    bus_sim.set_fault(robot, drop_prob=0.3, corrupt_prob=0.01)
    try:
        for _ in range(4):
            b = make_bus(margin_s=0.01, config=few_retries)
            try:
                b.open()
                b.configure()
                outcomes.append("ok")
            except BusError as e:
                assert "servo" in str(e) or "ID" in str(e), e
                outcomes.append(type(e).__name__)
            finally:
                b.close()
    finally:
        bus_sim.clear_faults(robot)
    assert len(outcomes) == 4
    assert any(o != "ok" for o in outcomes) or b.stats.retries > 0


def test_a_flush_waits_out_the_answer_to_the_last_instruction():
    # After a failure the answer to the instruction just sent may not have started yet: the
    # device first waits its return delay. The flush must stay until it could have begun.
    master, slave = os.openpty()
    tty.setraw(slave)
    link = DxlLink(os.ttyname(slave), 1_000_000, retries=0)
    link.open()
    try:

        def shortest_flush() -> float:
            took = []
            for _ in range(5):
                link.write(1, MX28.LED.address, b"\x01", confirm=False)  # 8 bytes, 80 us
                t = time.monotonic()
                link.flush()
                took.append(time.monotonic() - t)
            return min(took)

        quiet = 20 * 10e-6  # 20 byte times at 1 Mbps
        # Before configure() the return delay may be the register's largest, 508 us.
        assert shortest_flush() >= 80e-6 + MAX_RETURN_DELAY_S + quiet
        link.set_return_delay(0.0)
        assert 80e-6 + quiet <= shortest_flush() < MAX_RETURN_DELAY_S
    finally:
        link.close()
        os.close(master)
        os.close(slave)


def test_one_late_answer_does_not_desynchronise_the_retries(bus_sim, robot):
    # One status packet arrives after its timeout, during the next PING: the SDK takes it
    # for that PING's answer and READs the model number, whose status is then the PING's;
    # the failure is noticed before the READ's own answer (a return delay away) has started.
    # Unless the flush waits that answer out, the retry takes it for its own, and so on.
    link = DxlLink(bus_sim.ports[robot], 1_000_000, retries=5, margin_s=0.05)
    link.open()
    rd = CM730.RETURN_DELAY_TIME.address
    extra = 0  # retries beyond the first one
    try:
        link.write(CM_ID, rd, bytes([250]), confirm=True)  # 500 us, the MX-28's factory value
        for _ in range(5):
            bus_sim.set_fault(robot, extra_latency_s=0.1)
            with pytest.raises(BusTimeout):
                link.ping(CM_ID, retries=0)  # its answer is still to come, 0.1 s late
            bus_sim.clear_faults(robot)
            before = link.stats.retries
            assert is_sub_controller(link.ping(CM_ID))
            extra += max(link.stats.retries - before - 1, 0)
        assert link.stats.corrupt >= 1  # the late answers were met
        assert extra <= 2, f"{extra} retries beyond the first each took an earlier answer"
    finally:
        bus_sim.clear_faults(robot)
        with contextlib.suppress(BusError):
            link.write(CM_ID, rd, bytes([0]), confirm=True)
        link.close()


# Last in this module: the late answers it provokes keep the simulated wire busy for a while.
def test_extra_latency_beyond_the_timeout_is_counted(bus, bus_sim, robot):
    # The bus fixture's margin is a generous 50 ms; every status packet 120 ms late is
    # well beyond it even on a loaded machine.
    bus_sim.set_fault(robot, extra_latency_s=0.12)
    try:
        first = bus.read_state()
        oks = _cycles(bus, 2)
    finally:
        bus_sim.clear_faults(robot)
    assert not first.ok.any()
    assert bus.stats.timeouts >= 6
    # Later cycles may pick up earlier cycles' late answers (Protocol 1.0 has no sequence
    # numbers), but most servo readings of this run are missing.
    assert (~oks).sum() > oks.size // 2
    time.sleep(2.0)  # the backlog of late answers (~18 x 120 ms) drains off the wire
    assert _recovers(bus, within_s=10.0)
