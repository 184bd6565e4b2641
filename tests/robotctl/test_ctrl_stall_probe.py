"""benchmarks/stall_probe.py: the overlap attribution (pure) and the probe processes."""

from __future__ import annotations

import os
import signal
import sys
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
from stall_probe import StallProbe, attribute, overlaps  # noqa: E402

pytestmark = pytest.mark.timeout(60)


def _ev(start, cycle_s, missed=1):
    return {"start": start, "cycle_s": cycle_s, "late_s": 0.0, "missed": missed}


def test_overlap_edges():
    assert overlaps(0.0, 1.0, 0.5, 2.0)  # partial
    assert overlaps(0.0, 3.0, 1.0, 2.0)  # inside
    assert not overlaps(0.0, 1.0, 1.0, 2.0)  # touching: no shared time
    assert not overlaps(1.0, 2.0, 0.0, 1.0)
    assert not overlaps(0.0, 1.0, 1.5, 2.0)


def test_attribution_none_touching_partial():
    lead = 0.008
    # The window of an event at 10.0 lasting 20 ms: [9.992, 10.020].
    ev = _ev(10.0, 0.020, missed=2)
    assert attribute([ev], [], lead)["missed_outside"] == 2  # no stalls at all
    touch_before = (0, 9.982, 0.010)  # ends exactly at the window's start
    touch_after = (1, 10.020, 0.030)  # starts exactly at its end
    far = (0, 5.0, 0.1)
    a = attribute([ev], [touch_before, touch_after, far], lead)
    assert a["missed_in_stalls"] == 0 and a["missed_outside"] == 2
    assert a["events"][0]["stalls"] == []
    partial = (1, 10.015, 0.030)  # the last 5 ms of the window
    in_lead = (0, 9.990, 0.004)  # before the cycle's start, inside the lead
    a = attribute([ev], [touch_before, in_lead, partial], lead)
    assert a["missed_in_stalls"] == 2 and a["missed_outside"] == 0
    e = a["events"][0]
    assert e["stalls"] == [in_lead, partial]
    assert e["stalled_s"][1] == pytest.approx(0.005)
    assert e["stalled_s"][0] == pytest.approx(0.002)  # 9.992 .. 9.994: clipped to the window


def test_attribution_counts_only_events_that_missed():
    evs = [_ev(1.0, 0.012, missed=0), _ev(2.0, 0.030, missed=3), _ev(3.0, 0.030, missed=1)]
    stalls = [(0, 1.0, 0.05), (1, 2.01, 0.02)]
    a = attribute(evs, stalls)
    assert [e["event"]["start"] for e in a["events"]] == [2.0, 3.0]
    assert (a["missed_in_stalls"], a["missed_outside"]) == (3, 1)


def test_probe_records_a_stopped_cpu_and_ends_its_processes():
    cpus = sorted(os.sched_getaffinity(0))
    with StallProbe(threshold_s=0.002) as probe:
        pids = probe.pids
        assert len(pids) == len(cpus)
        time.sleep(0.3)
        # A probe that is not run for 50 ms is what a halted vCPU looks like to it.
        t_stop = time.monotonic()
        os.kill(pids[0], signal.SIGSTOP)
        time.sleep(0.05)
        os.kill(pids[0], signal.SIGCONT)
        t_cont = time.monotonic()
        time.sleep(0.6)
    res = probe.result
    assert set(res["cpus"]) == set(cpus)
    for c in res["cpus"].values():
        assert c["wakeups"] > 100 and c["stall_count"] >= 0 and c["scheduling"]
    assert set(res["steal_s"]) == set(cpus) and all(v >= 0 for v in res["steal_s"].values())
    for cpu, start, late in res["stalls"]:
        assert cpu in cpus and late > res["threshold_s"]
        assert res["t_start"] <= start <= res["t_start"] + res["seconds"]
    # The stopped probe's stall: it cannot have woken before SIGCONT.
    mine = [s for s in res["stalls"] if s[0] == cpus[0] and t_stop - 0.002 <= s[1] <= t_cont]
    assert mine and max(s[2] for s in mine) >= 0.05 - 0.002, res["stalls"]
    for pid in pids:  # joined: gone, not zombies
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)


def test_probe_rejects_a_threshold_below_its_period():
    with pytest.raises(ValueError, match="period_s < threshold_s"):
        StallProbe(threshold_s=0.001, period_s=0.001)
