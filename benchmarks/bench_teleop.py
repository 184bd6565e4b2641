"""Teleop benchmarks: servo-loop timing recording vs not (one run), and journal throughput.

1. Loop timing. The simulator runs, the scripted operator moves the master continuously,
   and one Recorder session alternates phases of `--phase` seconds: not recording (baseline),
   recording (candidate). Per condition: loop period median/p99/max, start lateness p99,
   cycle work time and the recorder hook time (master read + publish + journal queue),
   overruns; and the ratio candidate/baseline.
2. Journal throughput. Baseline: what a naive recorder would do in the loop, write + fsync
   per frame. Candidate: JournalWriter (queue in the loop, writer thread, batched fsync).
   Per frame as the loop sees it: median/p99 latency; and frames/s to disk.
3. Commit time of one episode into a dataset that already holds N episodes.

    python benchmarks/bench_teleop.py [--phase 4] [--rounds 2] [--frames 20000]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from teleop.dataset import Dataset  # noqa: E402
from teleop.journal import JournalWriter, pack_records, read_journal  # noqa: E402
from teleop.session import commit_journal, journal_header, next_journal  # noqa: E402


def pct(v, scale=1e3) -> str:
    v = np.asarray(v)
    if not len(v):
        return "n/a"
    return (
        f"median {np.median(v) * scale:7.3f}  p99 {np.percentile(v, 99) * scale:7.3f}  "
        f"max {v.max() * scale:7.3f}"
    )


def frame(i: int) -> dict:
    q = np.sin(np.arange(6) + i / 125)
    return {"frame_index": i, "t": i / 125, "state": q, "action": q, "master": q, "target": q,
            "servo_ok": np.ones(6), "master_ok": np.ones(6)}  # fmt: skip


def bench_loop(phase: float, rounds: int) -> None:
    from hil_sim import SimConfig, Simulator
    from hil_sim.operator import ScriptedOperator
    from robotctl.control.safety import SafetySettings
    from robotctl.robot.config import load_robot_config
    from teleop.recorder import Recorder, RecordSettings

    robot, master = load_robot_config("op2_1"), load_robot_config("master")
    tmp = Path(tempfile.mkdtemp(prefix="bench_teleop_"))
    res = {"off": {"per": [], "cyc": [], "hook": [], "late": [], "over": 0, "n": 0},
           "on": {"per": [], "cyc": [], "hook": [], "late": [], "over": 0, "n": 0}}  # fmt: skip
    commit_s, commit_per = [], []
    with Simulator(SimConfig.default(), stepped=False) as sim:
        op = ScriptedOperator(sim, seed=1)
        op.go_home(0.5)
        settings = RecordSettings(safety=SafetySettings(bus_timeout_s=1.0), min_duration_s=0.5)
        ports = sim.ports["op2_1"], sim.ports["master"]
        with Recorder(str(tmp / "ds"), robot, master, *ports, settings) as rec:
            rec.align()
            st = rec.controller.stats
            labels = "ABC"
            for r in range(rounds * 2):
                cond = "off" if r % 2 == 0 else "on"
                op.stop()
                op.perform(labels[r % 3])
                i0, h0, o0 = st.periods.n, rec.hook_s.n, st.overruns
                c0, l0 = st.cycle.n, st.late.n
                if cond == "on":
                    rec.begin(labels[r % 3])
                t_end = time.monotonic() + phase
                while time.monotonic() < t_end:
                    rec.check()
                    time.sleep(0.05)
                d = res[cond]
                d["per"].append(st.periods.values()[i0 : st.periods.n])
                d["cyc"].append(st.cycle.values()[c0 : st.cycle.n])
                d["late"].append(st.late.values()[l0 : st.late.n])
                d["hook"].append(rec.hook_s.values()[h0 : rec.hook_s.n])
                d["over"] += st.overruns - o0
                d["n"] += st.periods.n - i0
                if cond == "on":  # the commit runs in the main thread, the loop goes on
                    i1 = st.periods.n
                    t_c = time.perf_counter()
                    rec.end()
                    commit_s.append(time.perf_counter() - t_c)
                    time.sleep(0.1)
                    commit_per.append(st.periods.values()[i1 : st.periods.n])
            op.stop()
    print(f"1. servo loop, {rounds} x {phase:.0f} s per condition, op2_1 + master on the simulator")
    for cond, name in (("off", "not recording (baseline)"), ("on", "recording (candidate)")):
        d = res[cond]
        print(f"   {name}: {d['n']} cycles, {d['over']} overruns")
        print(f"     period ms  {pct(np.concatenate(d['per']))}")
        print(f"     late   ms  {pct(np.concatenate(d['late']))}")
        print(f"     cycle  ms  {pct(np.concatenate(d['cyc']))}")
        print(f"     hook   ms  {pct(np.concatenate(d['hook']))}")
    print(
        f"   commit of each recorded episode (main thread): {pct(commit_s)} ms; loop period "
        f"meanwhile ms {pct(np.concatenate(commit_per))}"
    )
    for key in ("per", "hook"):
        a, b = (np.concatenate(res[c][key]) for c in ("off", "on"))
        print(
            f"   ratio recording/not, {key}: median {np.median(b) / np.median(a):.3f}, "
            f"p99 {np.percentile(b, 99) / np.percentile(a, 99):.3f}"
        )


def bench_journal(frames: int) -> None:
    tmp = Path(tempfile.mkdtemp(prefix="bench_journal_"))
    # baseline: write + fsync per frame, in the caller
    fd = os.open(tmp / "naive.bin", os.O_WRONLY | os.O_CREAT, 0o644)
    n_naive = min(frames, 2000)
    lat = np.empty(n_naive)
    t0 = time.perf_counter()
    for i in range(n_naive):
        a = time.perf_counter()
        os.write(fd, pack_records([frame(i)]))
        os.fsync(fd)
        lat[i] = time.perf_counter() - a
    naive_rate = n_naive / (time.perf_counter() - t0)
    os.close(fd)
    # candidate: JournalWriter
    w = JournalWriter(tmp / "j.journal", {"label": "A"}, sync_interval=0.2)
    fr = [frame(i) for i in range(frames)]
    lat2 = np.empty(frames)
    t0 = time.perf_counter()
    for i in range(frames):
        a = time.perf_counter()
        w.append(fr[i])
        lat2[i] = time.perf_counter() - a
    w.close()
    dt = time.perf_counter() - t0
    _, recs, _ = read_journal(tmp / "j.journal")
    assert len(recs) == frames
    mb = w.bytes_written / 1e6
    print(f"2. journal: {frames} frames ({mb:.1f} MB), servo rate needs 125 frames/s")
    print(f"   naive write+fsync per frame (baseline): {naive_rate:8.0f} frames/s, in-loop latency"
          f" us {pct(lat, 1e6)}")  # fmt: skip
    print(f"   JournalWriter (candidate):              {frames / dt:8.0f} frames/s "
          f"({mb / dt:.1f} MB/s), in-loop latency us {pct(lat2, 1e6)}")  # fmt: skip
    print(f"   ratio candidate/baseline: throughput {frames / dt / naive_rate:.1f}x, median "
          f"in-loop latency {np.median(lat2) / np.median(lat):.4f}; "
          f"headroom over 125 Hz: {frames / dt / 125:.0f}x")  # fmt: skip


def bench_commit(n_existing: int) -> None:
    tmp = Path(tempfile.mkdtemp(prefix="bench_commit_"))
    ds = Dataset.open(tmp / "ds", create=True)
    times = []
    for e in range(n_existing + 1):
        k, path = next_journal(ds)
        w = JournalWriter(path, journal_header(k, "ABC"[e % 3], 125, {}, {}))
        for i in range(500):
            w.append(frame(i))
        w.close()
        t0 = time.perf_counter()
        commit_journal(ds, path)
        times.append(time.perf_counter() - t0)
    print(f"3. commit of a 500-frame episode: first {times[0] * 1e3:.1f} ms, "
          f"with {n_existing} episodes present {times[-1] * 1e3:.1f} ms")  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--phase", type=float, default=4.0)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--frames", type=int, default=20000)
    ap.add_argument("--skip-loop", action="store_true")
    a = ap.parse_args()
    print(f"load average at start: {os.getloadavg()}")
    if not a.skip_loop:
        bench_loop(a.phase, a.rounds)
    bench_journal(a.frames)
    bench_commit(50)


if __name__ == "__main__":
    main()
