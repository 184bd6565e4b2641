"""Machine-stall probe: does the machine itself (a VM's vCPU not run by the host) stop us?

One process per CPU, pinned to it, SCHED_FIFO above the controller's loop (70 > 50) and
holding /dev/cpu_dma_latency at 0 when permitted, wakes at absolute 1 ms deadlines on
time.monotonic (sleep, no spin: a spinning probe would hide exactly the halted-vCPU wake-ups
it is looking for, and steal a core from the loop). Nothing on this machine outranks it, so
a wake-up that comes much later than its deadline means the CPU did not run at all then:
each one is recorded as (cpu, deadline = start of the stall, lateness). Also /proc/stat's
steal time per CPU over the run (time the hypervisor ran something else).

    python benchmarks/stall_probe.py --seconds 60 [--threshold-ms 2] [--json out.json]

From Python (bench_controller.py does this around each run):

    with StallProbe() as probe:
        ...                      # the work to watch
    result = probe.result        # see StallProbe.stop()
    attribute(summary["overrun_events"], result["stalls"])
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import json
import multiprocessing as mp
import os
import sys
import time

# The controller's loop runs at SCHED_FIFO 50 and the benchmark's simulator at 40.
PROBE_PRIORITY = 70
CPU_DMA_LATENCY = "/dev/cpu_dma_latency"
MAX_STALLS = 100_000  # per CPU: bounded memory even on a machine that stalls all the time


def _probe(cpu: int, period: float, threshold: float, priority: int, conn, go, stop) -> None:
    """Child process: wake at t0 + k·period until `stop`, send the late wake-ups back."""
    how = []
    try:
        os.sched_setaffinity(0, {cpu})
        how.append(f"pinned to cpu {cpu}")
    except OSError as e:
        how.append(f"not pinned ({e})")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        how.append(f"SCHED_FIFO {priority}")
    except OSError as e:
        how.append(f"SCHED_OTHER ({e})")
    fd = None
    try:
        fd = os.open(CPU_DMA_LATENCY, os.O_WRONLY)
        os.write(fd, (0).to_bytes(4, "little"))
        how.append("cpu wake-up latency held at 0 us")
    except OSError as e:
        how.append(f"cpu wake-up latency not held ({e.strerror})")
    gc.disable()  # a collection in the probe would look like a stall
    stalls: list[tuple[float, float]] = []
    dropped = wakeups = 0
    worst = 0.0
    conn.send({"cpu": cpu, "ready": True})
    # Deadlines start when every probe is up: the start-up of the others is not a stall.
    go.wait()
    t0 = time.monotonic()
    k = 0
    try:
        while not stop.is_set():
            k += 1
            deadline = t0 + k * period
            r = deadline - time.monotonic()
            if r > 0:
                time.sleep(r)
            now = time.monotonic()
            late = now - deadline
            wakeups += 1
            worst = max(worst, late)
            if late > threshold:
                if len(stalls) < MAX_STALLS:
                    stalls.append((deadline, late))
                else:
                    dropped += 1
                # One stall is one event: go on from the newest passed deadline instead of
                # recording every deadline it swallowed as a stall of its own.
                k = int((now - t0) / period)
    finally:
        if fd is not None:
            os.close(fd)
    conn.send(
        {
            "cpu": cpu,
            "scheduling": "; ".join(how),
            "t_start": t0,
            "t_end": time.monotonic(),
            "wakeups": wakeups,
            "max_late_s": worst,
            "stalls": stalls,
            "stalls_dropped": dropped,
        }
    )
    conn.close()


# /proc/stat per-CPU fields (after user nice system idle iowait) kept by the probe.
STAT_FIELDS = {"irq": 5, "softirq": 6, "steal": 7}


def cpu_ticks() -> dict[int, dict[str, int]]:
    """Per CPU, irq, softirq and steal time from /proc/stat in USER_HZ ticks ({} where there
    is no /proc/stat). Steal is what the hypervisor says it ran instead of this vCPU; irq
    and softirq time is guest kernel work that even a SCHED_FIFO 70 probe cannot outrank.
    All three are sampled at the tick, so only coarse (10 ms at USER_HZ 100)."""
    out = {}
    try:
        with open("/proc/stat") as f:
            for line in f:
                name, *vals = line.split()
                if name.startswith("cpu") and name != "cpu" and len(vals) >= 8:
                    out[int(name[3:])] = {k: int(vals[i]) for k, i in STAT_FIELDS.items()}
    except OSError:
        pass
    return out


class StallProbe:
    """Probe processes on `cpus` (default: every CPU this process may run on).

    start() starts them and returns once each is waking on its deadlines; stop() ends them
    (by PID if they do not finish) and returns, and keeps as `.result`:
      t_start (monotonic s), seconds, threshold_s, period_s,
      cpus: {cpu: {scheduling, wakeups, max_late_s, stall_count, stalls_dropped}},
      stalls: [(cpu, start, lateness), ...] sorted by start (monotonic s, s),
      steal_s, irq_s, softirq_s: {cpu: seconds of each over the run} (/proc/stat).
    """

    def __init__(
        self,
        threshold_s: float = 0.002,
        period_s: float = 0.001,
        priority: int = PROBE_PRIORITY,
        cpus=None,
    ):
        if not 0 < period_s < threshold_s:
            raise ValueError(
                f"stall probe: need 0 < period_s < threshold_s, got {period_s}, {threshold_s}"
            )
        self.threshold_s = threshold_s
        self.period_s = period_s
        self.priority = priority
        self.cpus = sorted(cpus if cpus is not None else os.sched_getaffinity(0))
        self.result: dict | None = None
        self._procs: list = []

    @property
    def pids(self) -> list[int]:
        return [p.pid for p, _ in self._procs]

    def start(self, timeout: float = 60.0) -> StallProbe:
        if self._procs:
            raise RuntimeError("stall probe: already started")
        ctx = mp.get_context("spawn")
        self._stop = ctx.Event()
        self._go = ctx.Event()
        try:
            for cpu in self.cpus:
                parent, child = ctx.Pipe(duplex=False)
                args = (cpu, self.period_s, self.threshold_s, self.priority, child)
                args += (self._go, self._stop)
                p = ctx.Process(target=_probe, args=args, daemon=True, name=f"stall-probe-{cpu}")
                p.start()
                child.close()
                self._procs.append((p, parent))
            for p, conn in self._procs:
                _recv(p, conn, timeout, "did not start")
        except BaseException:
            self._end()
            raise
        self._ticks0 = cpu_ticks()
        self._t0 = time.monotonic()
        self._go.set()
        return self

    def stop(self, timeout: float = 10.0) -> dict:
        if not self._procs:
            raise RuntimeError("stall probe: stop() without start()")
        seconds = time.monotonic() - self._t0
        ticks1 = cpu_ticks()
        self._stop.set()
        reports = []
        try:
            for p, conn in self._procs:
                reports.append(_recv(p, conn, timeout, "sent no result"))
        finally:
            self._end()
        hz = os.sysconf("SC_CLK_TCK")
        stalls = sorted(
            ((r["cpu"], start, late) for r in reports for start, late in r["stalls"]),
            key=lambda s: s[1],
        )
        self.result = {
            "t_start": self._t0,
            "seconds": seconds,
            "threshold_s": self.threshold_s,
            "period_s": self.period_s,
            "cpus": {
                r["cpu"]: {
                    "scheduling": r["scheduling"],
                    "wakeups": r["wakeups"],
                    "max_late_s": r["max_late_s"],
                    "stall_count": len(r["stalls"]),
                    "stalls_dropped": r["stalls_dropped"],
                }
                for r in reports
            },
            "stalls": stalls,
        }
        for k in STAT_FIELDS:  # steal_s, irq_s, softirq_s: {cpu: seconds over the run}
            self.result[f"{k}_s"] = {
                c: (ticks1[c][k] - self._ticks0[c][k]) / hz for c in self.cpus if c in ticks1
            }
        return self.result

    def _end(self) -> None:
        """Join every probe; one that does not finish is killed by its PID."""
        self._go.set()  # a probe still waiting to start goes straight to its end
        self._stop.set()
        for p, conn in self._procs:
            p.join(5.0)
            if p.is_alive():
                p.kill()
                p.join(5.0)
            conn.close()
        self._procs = []

    def __enter__(self) -> StallProbe:
        return self.start()

    def __exit__(self, *exc) -> None:
        if self._procs:
            if exc[0] is None:
                self.stop()
            else:  # the watched work failed: end the probes, keep its exception
                with contextlib.suppress(Exception):
                    self.stop()


def _recv(p, conn, timeout: float, what: str):
    try:
        if conn.poll(timeout):
            return conn.recv()
    except EOFError:  # the probe died: its pipe closed with nothing in it
        pass
    raise RuntimeError(f"{p.name} (pid {p.pid}) {what} (exit code {p.exitcode})")


def overlaps(a0: float, a1: float, b0: float, b1: float) -> bool:
    """Open intervals (a0, a1) and (b0, b1) share time; touching ends do not count."""
    return a0 < b1 and b0 < a1


def attribute(events, stalls, lead_s: float = 0.008) -> dict:
    """Split the loop's missed deadlines into those inside a machine stall and the rest.

    events: LoopStats overrun events (start, cycle_s, missed, ...); stalls: (cpu, start,
    lateness) from the probe. An event is in a stall when [start - lead_s, start + cycle_s]
    overlaps [stall start, stall start + lateness] of any CPU's stall: lead_s (one 125 Hz
    period) covers the wake-up before the cycle, which a stall delays too. Only events that
    missed deadlines are listed, each as {event, stalls: the overlapping ones, stalled_s:
    {cpu: time of that CPU's stalls inside the window}} (how much of the overrun a stall can
    account for: a 2 ms stall inside a 20 ms cycle overlaps it but does not explain it).
    Returns {events, missed_in_stalls, missed_outside}.
    """
    out = []
    inside = outside = 0
    for ev in events:
        if ev["missed"] <= 0:
            continue
        a0 = ev["start"] - lead_s
        a1 = ev["start"] + ev["cycle_s"]
        hit = [s for s in stalls if overlaps(a0, a1, s[1], s[1] + s[2])]
        stalled: dict[int, float] = {}
        for cpu, s0, late in hit:
            stalled[cpu] = stalled.get(cpu, 0.0) + min(a1, s0 + late) - max(a0, s0)
        out.append({"event": ev, "stalls": hit, "stalled_s": stalled})
        if hit:
            inside += ev["missed"]
        else:
            outside += ev["missed"]
    return {"events": out, "missed_in_stalls": inside, "missed_outside": outside}


def stall_table(result: dict, limits=(0.002, 0.008)) -> list[str]:
    """Lines for people: per CPU, stalls above each limit, max and total stalled ms, and
    steal, irq and softirq time."""
    lines = []
    for cpu, c in sorted(result["cpus"].items()):
        lates = [late for k, _, late in result["stalls"] if k == cpu]
        counts = "  ".join(f">{lim * 1e3:g} ms {sum(x > lim for x in lates):4d}" for lim in limits)
        ticks = "  ".join(
            f"{k} {result[f'{k}_s'][cpu] * 1e3:.0f} ms" if cpu in result[f"{k}_s"] else f"{k} n/a"
            for k in ("steal", "irq", "softirq")
        )
        lines.append(
            f"cpu {cpu}: {c['wakeups']} wake-ups, stalls {counts}  "
            f"max {c['max_late_s'] * 1e3:.1f} ms  total {sum(lates) * 1e3:.1f} ms  "
            f"{ticks}  [{c['scheduling']}]"
        )
    return lines


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="how long to probe (60)")
    ap.add_argument("--threshold-ms", type=float, default=2.0, help="record wake-ups later (2)")
    ap.add_argument("--json", help="also write the result to this file")
    args = ap.parse_args()
    if args.seconds <= 0:
        ap.error("--seconds must be > 0")
    with StallProbe(threshold_s=args.threshold_ms * 1e-3) as probe:
        time.sleep(args.seconds)
    res = probe.result
    print(f"{res['seconds']:.1f} s, {len(res['cpus'])} cpus, 1 ms deadlines:")
    for line in stall_table(res):
        print("  " + line)
    for cpu, start, late in res["stalls"][:50]:
        print(f"  stall cpu {cpu} at {start - res['t_start']:8.3f} s: {late * 1e3:6.2f} ms late")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
