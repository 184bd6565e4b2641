"""Overrun events in LoopStats: one per overrun, through a real Controller on the simulator."""

from __future__ import annotations

import time

import pytest
from ctrl_sim_helpers import ROBOT, controller

from robotctl.control.pacer import LoopStats, deadlines_to_skip
from robotctl.control.safety import SafetySettings

pytestmark = pytest.mark.timeout(120)

# The simulator shares a loaded machine: a stall of its own must not end the run.
TOLERANT = SafetySettings(bus_timeout_s=1.0)
STALL_PERIODS = 3.5  # the hook's one sleep: past 2 deadlines and half way to a third


def test_hook_that_sleeps_past_deadlines_is_one_overrun_event(make_sim, tmp_path):
    sim = make_sim(stepped=False)
    slept = {}

    def hook(ctrl):
        if ctrl.stats.cycles == 40 and not slept:
            slept["t"] = time.monotonic()
            time.sleep(STALL_PERIODS * ctrl.period)
            slept["until"] = time.monotonic()

    with controller(sim, tmp_path, safety=TOLERANT) as ctrl:
        summary = ctrl.run(duration=0.8, on_cycle=hook)
        period = ctrl.period
        st = ctrl.stats
    assert slept, "the hook never ran its cycle"
    events = summary["overrun_events"]
    # Every overrun is an event (a loaded machine may add some of its own) and the
    # events' misses are the loop's.
    assert len(events) == summary["overruns"] >= 1
    assert sum(e["missed"] for e in events) == summary["missed_deadlines"]
    mine = [e for e in events if e["start"] <= slept["t"] <= e["start"] + e["cycle_s"]]
    assert len(mine) == 1, events
    ev = mine[0]
    assert ev["start"] + ev["cycle_s"] >= slept["until"]  # the hook's time is in the cycle
    # The deadlines skipped: those the cycle's end passed, by the loop's own rule.
    next_deadline = ev["start"] - ev["late_s"] + period
    late_by = ev["start"] + ev["cycle_s"] - next_deadline
    assert ev["missed"] == deadlines_to_skip(late_by, period, 0.5)
    assert ev["missed"] >= int(STALL_PERIODS) - 1
    # Sections of that very cycle: the robot's three, and no longer than the cycle.
    assert set(ev["sections_s"]) == {f"{ROBOT}.{s}" for s in ("read", "compute", "write")}
    assert 0 < sum(ev["sections_s"].values()) <= ev["cycle_s"]
    assert len(st.overrun_events) == len(events)


def test_overrun_events_are_bounded_and_keep_the_newest():
    st = LoopStats(0.008, size=64, events=5)
    st.t_first = st.t_last = 0.0
    for k in range(12):
        st.cycles += 1
        st.section("a.read", 0.001 * k)
        st.overrun(start=float(k), end=k + 0.02, late=0.0, missed=2)
    s = st.summary()
    assert st.overruns == 12 and st.missed == 24
    assert [e["start"] for e in s["overrun_events"]] == [7.0, 8.0, 9.0, 10.0, 11.0]
    assert s["overrun_events"][-1]["sections_s"] == {"a.read": pytest.approx(0.011)}
    assert s["overrun_events"][-1]["cycle_s"] == pytest.approx(0.02)
    # A section not written in every cycle has no sample of this cycle: left out.
    st.cycles += 1
    st.overrun(start=12.0, end=12.02, late=0.001, missed=1)
    assert st.overrun_events[-1]["sections_s"] == {}
