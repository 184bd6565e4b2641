"""Controller timing: two OP2s at 125 Hz in real time on the simulator (byte-paced pty).

Runs the same loop twice in one invocation and prints both and their ratio:
  baseline  – controller + simulator + two brain-like producer processes (10 Hz, socket)
  loaded    – the same while two busy processes (started here, ended by PID) load both cores
Reported per run: achieved rate, cycle time median/p99/max, overruns, missed deadlines,
p99/max period jitter, and the scheduling policy actually used (SCHED_FIFO when permitted,
for the loop thread and the simulator process; else SCHED_OTHER).

Machine stalls (stall_probe.py): first a probe-only phase with nothing of ours running
(`--probe-alone`, before the simulator starts), then the probes run alongside each run.
Per phase: probe stalls per CPU and steal time; per run, each overrun that missed deadlines
and whether a probe stall on any CPU overlapped it, and the missed deadlines inside machine
stalls vs outside them.

    python benchmarks/bench_controller.py                 # 30 s per run, 30 s probe alone
    python benchmarks/bench_controller.py --duration 600  # the 10-minute run
    python benchmarks/bench_controller.py --no-probe --probe-alone 0  # without probes
"""

from __future__ import annotations

import argparse
import contextlib
import multiprocessing as mp
import os
import subprocess
import sys
import time

import numpy as np
from stall_probe import StallProbe, attribute, stall_table

from robotctl.buffer.ipc import BufferProducer, ProducerError
from robotctl.control.controller import Controller, ControllerSettings
from robotctl.control.safety import SafetySettings
from robotctl.robot.config import load_robot_config

ROBOTS = ("op2_1", "op2_2")


def brain_like(path: str, phase: float, ready, stop) -> None:
    """A separate process publishing 1 s of future targets every 100 ms, as a brain does;
    until the controller listens it retries."""
    prod = BufferProducer(path)
    amp = np.radians([20, 20, 15, 15, 25, 25])
    base = np.radians([0, 0, -30, 30, 30, -30])
    ready.set()
    while not stop.is_set():
        now = time.monotonic()
        t = now + 0.02 + 0.1 * np.arange(10)
        q = base + amp * np.sin(2 * np.pi * 0.3 * t[:, None] + phase)
        try:
            prod.publish(t, q)
        except ProducerError:  # controller not up yet / gone: a brain keeps going
            time.sleep(0.01)
            continue
        time.sleep(0.1)


def busy() -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", "while True: pass"])


def set_fifo(pid: int, prio: int) -> str:
    try:
        os.sched_setscheduler(pid, os.SCHED_FIFO, os.sched_param(prio))
        return f"SCHED_FIFO {prio}"
    except (PermissionError, OSError) as e:
        return f"SCHED_OTHER ({e})"


def one_run(ports: dict, duration: float, realtime: bool, sock_dir: str, probe: bool) -> dict:
    cfgs = [(load_robot_config(n), ports[n]) for n in ROBOTS]
    settings = ControllerSettings(
        realtime=realtime,
        socket_dir=sock_dir,
        # A simulator stall on this shared machine should show up as a late cycle in the
        # figures, not end the run in the bus watchdog (which is tested elsewhere).
        safety=SafetySettings(producer_timeout_s=2.0, bus_timeout_s=1.0),
    )
    ctx = mp.get_context("spawn")
    stop = ctx.Event()
    readies = [ctx.Event() for _ in ROBOTS]
    procs = [
        ctx.Process(
            target=brain_like,
            args=(f"{sock_dir}/{n}.sock", k * 1.0, readies[k], stop),
            daemon=True,
        )
        for k, n in enumerate(ROBOTS)
    ]
    for p in procs:
        p.start()
    try:
        for e in readies:  # producers imported and publishing before the loop starts
            if not e.wait(120):
                raise RuntimeError("producer processes did not start within 120 s")
        # Probes first: their start-up (spawn, imports) must not fall into the run.
        probes = StallProbe() if probe else contextlib.nullcontext()
        with probes, Controller(cfgs, settings) as ctrl:
            summary = ctrl.run(duration=duration)
            summary["worst"] = worst_cycles(ctrl.stats)
            summary["t_first"] = ctrl.stats.t_first
        summary["probe"] = probes.result if probe else None
    finally:
        stop.set()
        for p in procs:
            p.join(5)
            if p.is_alive():
                p.kill()
                p.join()
    return summary


def worst_cycles(st, n: int = 3) -> list[str]:
    """Where the time went in the n longest cycles (sections are logged once per cycle)."""
    cyc = st.cycle.values()
    out = []
    for i in np.argsort(cyc)[::-1][:n]:
        parts = ", ".join(f"{k} {r.values()[i] * 1e3:.2f}" for k, r in st.sections.items())
        out.append(f"cycle {i}: {cyc[i] * 1e3:.2f} ms = {parts} ms")
    return out


def show(name: str, s: dict) -> dict:
    c = s["cycle"]
    row = {
        "rate_hz": s["rate_hz"],
        "cycle_median_ms": c["median_ms"],
        "cycle_p99_ms": c["p99_ms"],
        "cycle_max_ms": c["max_ms"],
        "overruns": s["overruns"],
        "missed_deadlines": s["missed_deadlines"],
        "jitter_p99_ms": s["jitter_p99_ms"],
        "jitter_max_ms": s["jitter_max_ms"],
    }
    print(f"\n[{name}] {s['cycles']} cycles, scheduling: {s['scheduling']}")
    for k, v in row.items():
        print(f"  {k:18s} {v:10.3f}")
    for sec, p in s["sections"].items():
        print(
            f"  section {sec:18s} median {p['median_ms']:.3f} ms  p99 {p['p99_ms']:.3f} ms"
            f"  max {p['max_ms']:.3f} ms"
        )
    for w in s["worst"]:
        print(f"  worst {w}")
    for rn, r in s["robots"].items():
        print(
            f"  {rn}: {r['state']}, buffer accepted {r['buffer']['accepted']} "
            f"rejected {r['buffer']['rejected']} underruns {r['buffer']['underruns']}, "
            f"servo misses {r['servo_misses']}"
        )
        for e in r["events"][1:]:  # after "torque on ...": anything that went wrong
            print(f"    event: {e}")
    if s["probe"] is not None:
        show_probe(s["probe"])
        show_attribution(s)
    return row


def show_probe(res: dict) -> None:
    print(f"  machine stalls (probe, {res['seconds']:.1f} s, 1 ms deadlines, > 2 ms late):")
    for line in stall_table(res):
        print(f"    {line}")


def show_attribution(s: dict) -> None:
    """Each overrun that missed deadlines, and the probe stalls that overlapped it."""
    a = attribute(s["overrun_events"], s["probe"]["stalls"])
    t_ref = s["t_first"] or 0.0
    dropped = s["overruns"] - len(s["overrun_events"])
    print(
        f"  overruns that missed deadlines: {len(a['events'])}"
        + (f" (of the last {len(s['overrun_events'])} overruns kept)" if dropped > 0 else "")
    )
    for e in a["events"]:
        ev = e["event"]
        secs = sorted(ev["sections_s"].items(), key=lambda kv: -kv[1])[:2]
        top = ", ".join(f"{k} {v * 1e3:.1f} ms" for k, v in secs) or "none recorded"
        print(
            f"    at {ev['start'] - t_ref:8.3f} s: cycle {ev['cycle_s'] * 1e3:6.1f} ms, "
            f"start late {ev['late_s'] * 1e3:5.1f} ms, missed {ev['missed']} "
            f"(longest sections: {top})"
        )
        if not e["stalls"]:
            print("      no probe stall overlapped it")
            continue
        stalled = ", ".join(f"cpu {c} {v * 1e3:.1f} ms" for c, v in sorted(e["stalled_s"].items()))
        print(f"      stalled inside [start - 8 ms, end]: {stalled}; stalls:")
        hits = [f"cpu {c} at {t0 - t_ref:.3f} s {dt * 1e3:.1f} ms" for c, t0, dt in e["stalls"]]
        print("        " + "; ".join(hits))
    print(
        f"  missed deadlines inside machine stalls {a['missed_in_stalls']}, "
        f"outside {a['missed_outside']}"
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=30.0, help="seconds per run (30)")
    ap.add_argument("--no-realtime", action="store_true", help="do not try SCHED_FIFO")
    ap.add_argument(
        "--probe-alone",
        type=float,
        default=30.0,
        metavar="SECONDS",
        help="stall probe with nothing else of ours running, before the simulator (30; 0: skip)",
    )
    ap.add_argument(
        "--no-probe",
        action="store_true",
        help="no stall probes alongside the runs (to see what the probes cost the loop)",
    )
    args = ap.parse_args()
    from hil_sim import SimConfig, Simulator

    if args.probe_alone > 0:
        with StallProbe() as probe:
            time.sleep(args.probe_alone)
        print("[probe alone: nothing else of this benchmark running]")
        show_probe(probe.result)
    realtime = not args.no_realtime
    sock_dir = f"/tmp/bench-ctrl-{os.getpid()}"
    with Simulator(SimConfig.default(), stepped=False) as sim:
        sim_sched = "SCHED_OTHER (not tried)"
        sim_pid = getattr(sim, "pid", None)
        if realtime and sim_pid:
            # The simulator is the servos: it must not be starved by the load either.
            sim_sched = set_fifo(sim_pid, 40)
        print(f"simulator pid {sim_pid}: {sim_sched}; cores: {os.cpu_count()}")
        probe = not args.no_probe
        base = one_run(sim.ports, args.duration, realtime, sock_dir, probe)
        hogs = [busy(), busy()]
        try:
            loaded = one_run(sim.ports, args.duration, realtime, sock_dir, probe)
        finally:
            for h in hogs:
                h.kill()
                h.wait()
    b = show("baseline", base)
    lo = show("loaded (2 busy processes)", loaded)
    print("\nloaded / baseline:")
    for k in b:
        ratio = lo[k] / b[k] if b[k] else float("nan")
        print(f"  {k:18s} {b[k]:10.3f} {lo[k]:10.3f}  x{ratio:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
