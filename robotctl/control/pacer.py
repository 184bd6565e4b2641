"""Loop timing: absolute deadlines on time.monotonic, named timed sections, statistics.

The loop reads time through a clock object (`SystemClock`, or a `FakeClock` that tests step
by hand): `monotonic()`, `sleep(s)` and `sleep_until(deadline, spin_s, wait)`.

Deadlines are k·period after the loop's start, never "now + period", so lateness does not
accumulate. A cycle that ends after the next deadline is an overrun; the newest deadline
that has passed is served late if less than a fraction of a period is gone (the
controller's `late_start_fraction`), and the deadlines before it are skipped and counted
as missed (the loop does not try to catch up by running cycles back to back, which would
only shorten the servos' periods).
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
from collections import deque

import numpy as np


def sleep_until(deadline: float, spin_s: float, wait=None) -> None:
    """Sleep (or `wait(timeout)`, which may return early) until spin_s before the deadline,
    then busy-wait: the OS wakes a sleeper up to a scheduler tick late; spinning the last
    part trades a little CPU for sub-100 µs start jitter."""
    remaining = deadline - time.monotonic() - spin_s
    if remaining > 0:
        if wait is not None:
            if wait(remaining):
                return
        else:
            time.sleep(remaining)
    while time.monotonic() < deadline:
        pass


class SystemClock:
    """The loop's clock: CLOCK_MONOTONIC (one clock for every process on the machine), real
    sleeps. What the controller uses unless a clock is injected."""

    @staticmethod
    def monotonic() -> float:
        return time.monotonic()

    @staticmethod
    def sleep(seconds: float) -> None:
        time.sleep(seconds)

    @staticmethod
    def sleep_until(deadline: float, spin_s: float = 0.0, wait=None) -> None:
        sleep_until(deadline, spin_s, wait)


SYSTEM_CLOCK = SystemClock()


class FakeClock:
    """A clock that moves only when slept on: tests step the controller through seconds of
    loop time in milliseconds, deterministically. Sleeps wake exactly on time, so there is
    nothing to busy-wait for (`spin_s` is ignored)."""

    def __init__(self, start: float = 1000.0):
        # Not 0: a time mistaken for a duration (or the reverse) then shows in a test.
        self.now = float(start)

    def monotonic(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            self.now += seconds

    def sleep_until(self, deadline: float, spin_s: float = 0.0, wait=None) -> None:
        # `wait` (the e-stop's) may only be asked, not waited on: real time does not pass.
        if wait is not None and wait(0.0):
            return
        self.now = max(self.now, deadline)


def deadlines_to_skip(late_by: float, period: float, late_start_fraction: float) -> int:
    """After a cycle that ended `late_by` s after the next deadline: how many deadlines to
    skip (count as missed). Those wholly behind the newest passed one are skipped; the
    newest is served late if less than `late_start_fraction` of a period is gone, since
    skipping a deadline overrun by 0.1 ms would stretch that servo period to two."""
    gone = int(late_by // period)
    if late_by - gone * period > late_start_fraction * period:
        gone += 1
    return gone


class Ring:
    """Fixed-size float ring: the last `size` samples, no allocation in the loop."""

    def __init__(self, size: int):
        self.buf = np.zeros(size)
        self.n = 0

    def add(self, v: float) -> None:
        self.buf[self.n % len(self.buf)] = v
        self.n += 1

    def values(self) -> np.ndarray:
        return self.buf[: min(self.n, len(self.buf))]


class LoopStats:
    """Cycle time, start-to-start period and start lateness of the last ~17 minutes, and
    the last `events` overruns one by one (when, how long, which sections, what was missed)
    so that a missed deadline can be set against what else happened on the machine then."""

    def __init__(self, period: float, size: int = 1 << 17, events: int = 1000):
        self.period = period
        self.overrun_events: deque[dict] = deque(maxlen=events)
        self.cycle = Ring(size)  # work time of a cycle (all robots), s
        self.periods = Ring(size)  # start-to-start, s
        self.late = Ring(size)  # start minus deadline, s
        self.sections: dict[str, Ring] = {}
        self.cycles = 0
        self.overruns = 0
        self.missed = 0
        self.t_first: float | None = None
        self.t_last: float | None = None

    def section(self, name: str, seconds: float) -> None:
        r = self.sections.get(name)
        if r is None:
            r = self.sections[name] = Ring(len(self.cycle.buf))
        r.add(seconds)

    def overrun(self, start: float, end: float, late: float, missed: int) -> None:
        """Count an overrun of the cycle that started at `start` (`late` s after its
        deadline) and ended at `end`, skipping `missed` deadlines. Overruns are rare, so
        building the event here costs the normal cycle nothing; sections are the ones
        written in every cycle so far, whose newest sample is then this cycle's."""
        self.overruns += 1
        self.missed += missed
        secs = {
            k: float(r.buf[(r.n - 1) % len(r.buf)])
            for k, r in self.sections.items()
            if r.n == self.cycles
        }
        self.overrun_events.append(
            {
                "start": start,
                "cycle_s": end - start,
                "late_s": late,
                "missed": missed,
                "sections_s": secs,
            }
        )

    def summary(self) -> dict:
        def pct(r: Ring) -> dict:
            v = r.values()
            if not len(v):
                return {}
            return {
                "median_ms": float(np.median(v) * 1e3),
                "p99_ms": float(np.percentile(v, 99) * 1e3),
                "max_ms": float(v.max() * 1e3),
            }

        per = self.periods.values()
        jit = np.abs(per - self.period) if len(per) else per
        span = (self.t_last - self.t_first) if self.cycles > 1 else 0.0
        return {
            "cycles": self.cycles,
            "rate_hz": (self.cycles - 1) / span if span > 0 else 0.0,
            "nominal_hz": 1.0 / self.period,
            "overruns": self.overruns,
            "missed_deadlines": self.missed,
            "cycle": pct(self.cycle),
            "period": pct(self.periods),
            "late": pct(self.late),
            "jitter_p99_ms": float(np.percentile(jit, 99) * 1e3) if len(jit) else 0.0,
            "jitter_max_ms": float(jit.max() * 1e3) if len(jit) else 0.0,
            "sections": {k: pct(r) for k, r in self.sections.items()},
            # the newest overruns, oldest first: start (monotonic s), cycle_s, late_s,
            # missed (deadlines skipped after it), sections_s
            "overrun_events": list(self.overrun_events),
        }


def try_realtime(priority: int) -> str:
    """SCHED_FIFO for the calling thread if permitted; returns what was used."""
    if not hasattr(os, "sched_setscheduler"):
        return "SCHED_OTHER (no sched_setscheduler on this platform)"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        return f"SCHED_FIFO priority {priority}"
    except (PermissionError, OSError) as e:
        return f"SCHED_OTHER (SCHED_FIFO refused: {e})"


CPU_DMA_LATENCY = "/dev/cpu_dma_latency"


def hold_cpu_awake() -> tuple[int | None, str]:
    """Ask the kernel (PM QoS) for 0 us CPU wake-up latency while the fd stays open.

    An idle core otherwise enters a C-state, or in a VM halts its vCPU (haltpoll), and the
    wake-up when a status packet arrives costs from tens of us to many ms: with idle cores
    the loop missed deadlines that it met with both cores busy. Real-time loops on Linux
    hold this request (as cyclictest does); it costs power, not CPU time. Returns (fd, what
    was done); fd None when refused (not root) or absent.
    """
    try:
        fd = os.open(CPU_DMA_LATENCY, os.O_WRONLY)
    except OSError as e:
        return None, f"cpu wake-up latency not held ({CPU_DMA_LATENCY}: {e.strerror})"
    try:
        os.write(fd, (0).to_bytes(4, "little"))
    except OSError as e:
        os.close(fd)
        return None, f"cpu wake-up latency not held ({CPU_DMA_LATENCY}: {e.strerror})"
    return fd, "cpu wake-up latency held at 0 us"


def release_cpu(fd: int | None) -> None:
    if fd is not None:
        with contextlib.suppress(OSError):
            os.close(fd)


MCL_CURRENT, MCL_FUTURE = 1, 2  # <sys/mman.h> on Linux


def _libc():
    import ctypes
    import ctypes.util

    return ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)


def lock_memory() -> tuple[bool, str]:
    """mlockall(MCL_CURRENT | MCL_FUTURE): every page of the process stays resident and new
    ones are faulted in when mapped, so no page fault (swap-in, reclaimed page cache of a
    library, a freed page the VM handed back to its host) lands inside a cycle. What
    real-time loops on Linux do before their first cycle. Returns (locked, what was done)."""
    if not sys.platform.startswith("linux"):
        return False, "memory not locked (not Linux)"
    import ctypes

    libc = _libc()
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
        err = ctypes.get_errno()
        return False, f"memory not locked (mlockall: {os.strerror(err)})"
    return True, "memory locked (mlockall)"


def unlock_memory(locked: bool) -> None:
    if locked:
        _libc().munlockall()


def leave_realtime() -> None:
    if hasattr(os, "sched_setscheduler"):
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
