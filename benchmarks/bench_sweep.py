"""Sweep throughput (brain/sweep.py on brain/fast's FastTrainer), side by side in one run.

    python benchmarks/bench_sweep.py            # paper network, 20 x 400 synthetic sequences
    python benchmarks/bench_sweep.py --quick    # fewer epochs
    python benchmarks/bench_sweep.py --precision float32   # the float32 kernel mode

Network-epochs per second for the same networks and data:
  1. 16 sequential single-network FastTrainer.epoch() calls (one core, this process)
  2. one batched FastTrainer.epoch() call of 16 networks (one core, this process)
  3. brain.sweep.train_batch of 16 networks in this process: the task body without Ray
     (noise draws, history, checkpoint at the end)
  4. the sweep on a local Ray with 1 worker (16 networks, one task)
  5. the sweep on a local Ray with 2 workers (32 networks, two tasks of 16): scaling 5 / 4
Ray's overhead is 3 against 4 (steady state) plus its start-up; "steady" leaves out each
task's first epoch, which includes loading the compiled kernels in a fresh worker. Then the
projected wall time of the reported grid (5 w x 3 seeds x 2 datasets x 80,000 epochs) and of
the study's full grid (5,001 w x 3 seeds x 80,000 epochs, per dataset) from the measured
rates: on this machine as loaded during the run (wall clock, 2 workers), and per dedicated
core (a task's network-epochs per CPU-second; perfect scaling past the measured two).
Wall times are medians where repeated; the machine is shared, so figures move run to run.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from brain.checkpoint import model_from_checkpoint  # noqa: E402
from brain.data import Normaliser, save_sequences  # noqa: E402
from brain.fast.train import FastTrainer  # noqa: E402
from brain.model import PVRNNConfig, draw_eps  # noqa: E402
from brain.sweep import plan_tasks, prepare, run_sweep, train_batch  # noqa: E402
from brain.synthetic import make_pfsm_dataset  # noqa: E402
from brain.train import _new_state, with_meta_prior  # noqa: E402

N = 16
WS = [0.0005 * (q + 1) for q in range(2 * N)]
EPOCHS = 80_000
REPORTED = 5 * 3 * 2  # networks
FULL = 5_001 * 3  # networks, per dataset


def trainers(X, ws, batched: bool, precision: str):
    norm = Normaliser.fit(X)
    states = []
    for q, w in enumerate(ws):
        cfg = with_meta_prior(PVRNNConfig.paper(1.0, n_x=X.shape[-1]), w)
        ck = _new_state(cfg, X, q, torch.float64, 0.001, norm, None)
        model, _ = model_from_checkpoint(ck)
        a = [torch.nn.Parameter(x.clone()) for x in ck["A_mu"]]
        s = [torch.nn.Parameter(x.clone()) for x in ck["A_logsigma"]]
        opt = torch.optim.Adam([*model.parameters(), *a, *s], lr=0.001)
        states.append((cfg, model, a, s, opt))
    groups = [states] if batched else [[st] for st in states]
    out = []
    for g in groups:
        tr = FastTrainer([st[1] for st in g], [st[2] for st in g], [st[3] for st in g],
                         [st[4] for st in g], 0.001, precision)  # fmt: skip
        out.append((tr, [st[0] for st in g]))
    return out, torch.as_tensor(norm.normalise(X))


def rate_direct(X, reps: int, batched: bool, precision: str) -> float:
    """Network-epochs/s of N networks: one batched call or N single calls per round."""
    trs, Xn = trainers(X, WS[:N], batched, precision)
    B, T = X.shape[:2]
    gen = torch.Generator().manual_seed(0)
    eps_all = [[draw_eps(c, B, T, gen, torch.float64) for c in cfgs] for _, cfgs in trs]
    for tr, _ in trs:  # warm-up: loads the compiled kernels
        tr.epoch(Xn, eps_all[0][0])
    rounds, cpu = [], []
    for _ in range(reps):
        t0, c0 = time.perf_counter(), time.thread_time()
        for (tr, _), eps in zip(trs, eps_all, strict=True):
            tr.epoch(Xn, eps)
        rounds.append(time.perf_counter() - t0)
        cpu.append(time.thread_time() - c0)
    return N / float(np.median(rounds)), N / float(np.median(cpu))


PRECISION = ["float64"]  # the kernel mode of every measurement (set from --precision)


def spec_sweep(path: Path, out: Path, n: int, epochs: int):
    return prepare(out, [path], WS[:n], [0], epochs, None, lr=0.001, precision=PRECISION[0])


def rate_task_inprocess(path: Path, tmp: Path, epochs: int) -> tuple[float, float]:
    sw = spec_sweep(path, tmp / "inproc", N, epochs)
    (specs,) = plan_tasks(sw, sw.networks, N, 1)
    X = next(iter(sw.data.values()))
    train_batch(sw.out, specs[:1], X, {}, 1, 0.001)  # warm-up in this process
    sw = spec_sweep(path, tmp / "inproc2", N, epochs)
    t0 = time.perf_counter()
    res = train_batch(sw.out, specs, X, {}, epochs, 0.001)
    wall = time.perf_counter() - t0
    first = res["results"][0]["first_epoch_s"]
    r0 = res["results"][0]
    return (
        N * epochs / wall,
        N * (epochs - 1) / (r0["wall_s"] - first),
        N * (epochs - 1) / r0["cpu_s"],
    )


def rate_ray(path: Path, tmp: Path, workers: int, epochs: int) -> dict:
    n = N * workers
    sw = spec_sweep(path, tmp / f"ray{workers}", n, epochs)
    t0 = time.perf_counter()
    res = run_sweep(sw, cpus=workers, batch=N, checkpoint_s=0, progress=False)
    wall = time.perf_counter() - t0
    assert res.finished == n, res
    rows = {r["checkpoint"]: r for r in res.rows}
    import json

    results = [json.loads((sw.out / net.result).read_text()) for net in sw.networks]
    # per task: its networks share one wall time; steady = after its first epoch
    tasks = {}
    for r in results:
        tasks[(r["wall_s"], r["first_epoch_s"])] = tasks.get((r["wall_s"], r["first_epoch_s"]),
                                                             0) + 1  # fmt: skip
    steady = sum(k * (epochs - 1) / (w - f) for (w, f), k in tasks.items())
    cpu = {}
    for r in results:
        cpu[r["cpu_s"]] = cpu.get(r["cpu_s"], 0) + 1
    steady_cpu = sum(k * (epochs - 1) / c for c, k in cpu.items())
    span = max(w for w, _ in tasks)
    assert len(rows) == n
    return {
        "wall": wall,
        "start": res.ray_start_s,
        "overall": n * epochs / wall,
        "in_tasks": n * epochs / span,
        "steady": steady,
        "steady_cpu": steady_cpu,
        "tasks": len(tasks),
    }


def hours(nets: int, rate: float, cores: float | None = None) -> str:
    """Wall time of `nets` networks of EPOCHS epochs at `rate` network-epochs/s per core on
    `cores` cores (None: `rate` is the whole machine's). A network's epochs are sequential,
    so a core trains ceil(nets / cores) networks one after another at best."""
    s = (nets * EPOCHS / rate) if cores is None else math.ceil(nets / cores) * EPOCHS / rate
    return f"{s / 3600:,.1f} h" if s < 3 * 86400 else f"{s / 86400:,.0f} days"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer epochs and repetitions")
    ap.add_argument(
        "--precision",
        choices=("float64", "float32"),
        default="float64",
        help="kernel mode of the trainer and the sweep (default float64)",
    )
    args = ap.parse_args()
    PRECISION[0] = args.precision
    torch.set_num_threads(1)
    reps, epochs = (3, 6) if args.quick else (7, 16)
    X, _, _ = make_pfsm_dataset(n_seq=20, n_primitives=10, p_b=0.5, seed=0, steps=40)
    print(
        f"paper network, {X.shape[0]} x {X.shape[1]} steps, {args.precision} kernels, "
        f"{os.cpu_count()} CPUs"
    )
    with tempfile.TemporaryDirectory(prefix="bench-sweep-") as d:
        tmp = Path(d)
        path = tmp / "seqs.npz"
        save_sequences(path, X, {})
        seq, seq_cpu = rate_direct(X, reps, False, args.precision)
        bat, bat_cpu = rate_direct(X, reps, True, args.precision)
        print(f"1. 16 sequential single-network epoch() calls: {seq:7.1f} network-epochs/s"
              f"  (per CPU-second {seq_cpu:.1f})")  # fmt: skip
        print(f"2. one batched epoch() call of 16:             {bat:7.1f} network-epochs/s"
              f"  (per CPU-second {bat_cpu:.1f}; {bat / seq:.2f}x of 1, "
              f"{bat_cpu / seq_cpu:.2f}x in CPU time)")  # fmt: skip
        inproc, inproc_steady, inproc_cpu = rate_task_inprocess(path, tmp, epochs)
        print(f"3. train_batch of 16 in this process:          {inproc:7.1f} network-epochs/s"
              f"  (steady {inproc_steady:.1f}, per CPU-second {inproc_cpu:.1f}; "
              f"{inproc_cpu / bat_cpu:.2f}x of 2 in CPU time)")  # fmt: skip
        r1 = rate_ray(path, tmp, 1, epochs)
        r2 = rate_ray(path, tmp, 2, epochs)
        for k, r in ((4, r1), (5, r2)):
            w = "1 worker " if k == 4 else "2 workers"
            print(f"{k}. sweep on local Ray, {w} ({r['tasks']} task(s) of 16): overall "
                  f"{r['overall']:6.1f}, in tasks {r['in_tasks']:6.1f}, steady "
                  f"{r['steady']:6.1f} (per CPU-second {r['steady_cpu']:.1f}) network-epochs/s;"
                  f" wall {r['wall']:.1f} s, Ray start "
                  f"{r['start']:.1f} s")  # fmt: skip
        print(f"   scaling 2 workers / 1 worker (steady): {r2['steady'] / r1['steady']:.2f}x")
        print(f"   Ray overhead, steady (3 / 4): {inproc_steady / r1['steady']:.3f}x wall, "
              f"{inproc_cpu / r1['steady_cpu']:.3f}x CPU; "
              f"plus start-up {r1['start']:.1f} s and one kernel load per task")  # fmt: skip
    # Two bases: the wall-clock rates measured now (this machine as loaded as it is), and the
    # rate per CPU-second of a task, which is what a core of its own delivers
    here, per_core = r2["steady"], r1["steady_cpu"]
    print(f"\nprojection ({EPOCHS:,} epochs per network; reported grid {REPORTED} networks, "
          f"full grid {FULL:,} networks per dataset, x2 for both)")  # fmt: skip
    print(f"  this machine as measured ({here:.1f} network-epochs/s, 2 workers): reported grid "
          f"{hours(REPORTED, here)}, full grid {hours(FULL, here)}")  # fmt: skip
    print(f"  per dedicated core ({per_core:.1f} network-epochs per CPU-second, 1 worker):")
    for k in (1, 2, 8, 30, 64, 512):
        print(f"  {k:4d} cores: reported grid {hours(REPORTED, per_core, k)}, full grid "
              f"{hours(FULL, per_core, k)}")  # fmt: skip
    print(f"  each added core: +{per_core * 3600:,.0f} network-epochs per hour "
          f"({per_core * 3600 / 80_000:.2f} networks of 80,000 epochs)")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
