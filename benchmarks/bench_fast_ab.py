"""brain/fast of another git revision (baseline) against the working tree (candidate), side
by side in ONE process, interleaved, so load changes on the shared machine hit both alike.

    python benchmarks/bench_fast_ab.py f88fee5            # baseline revision
    python benchmarks/bench_fast_ab.py f88fee5 --pairs 60

The baseline's brain/ is exported with `git archive` into a temporary directory and renamed
to the package `brain_base` (its absolute imports rewritten), so both are importable at once;
numba caches each by its own file path. Single calls alternate between the two sides (order
swapped every pair); prints the median thread CPU time of a training epoch (paper network,
20 x 400) in the float64 and in the float32 kernel mode, and of a whole
SlidingWindowInference.step (window 70 full, 200 iterations, H 10, backend "fast") per side
and the median of the per-pair ratios.
"""

from __future__ import annotations

import argparse
import importlib
import io
import re
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def export_baseline(rev: str, dest: Path) -> None:
    tar = subprocess.run(["git", "-C", str(ROOT), "archive", rev, "brain"], check=True,
                         capture_output=True).stdout  # fmt: skip
    with tarfile.open(fileobj=io.BytesIO(tar)) as tf:
        tf.extractall(dest, filter="data")
    (dest / "brain").rename(dest / "brain_base")
    for f in (dest / "brain_base").rglob("*.py"):
        src = re.sub(r"\b(from|import) brain\b", r"\1 brain_base", f.read_text())
        # and modules named in strings (brain.inference imports "brain.fast" lazily): else the
        # baseline's inference step would run the working tree's kernels
        f.write_text(re.sub(r"([\"'])brain\.", r"\1brain_base.", src))


def setup(pkg: str):
    """(epoch(), step()) closures on package pkg ("brain" or "brain_base"), same inputs."""
    model_m = importlib.import_module(f"{pkg}.model")
    train_m = importlib.import_module(f"{pkg}.fast.train")
    inf_m = importlib.import_module(f"{pkg}.inference")
    cfg = model_m.PVRNNConfig.paper(0.005)
    torch.manual_seed(0)
    m = model_m.PVRNN(cfg).double()
    Am, Al = model_m.init_A(cfg, 20, 400, torch.float64)
    opt = torch.optim.Adam([*m.parameters(), *Am, *Al], lr=1e-3)
    tr = train_m.FastTrainer([m], [Am], [Al], [opt], 1e-3)
    g = torch.Generator().manual_seed(1)
    X = torch.randn(20, 400, 10, generator=g, dtype=torch.float64) * 0.5
    eps = model_m.draw_eps(cfg, 20, 400, g, torch.float64)
    tr.epoch(X, eps)
    # the float32 kernel mode (the chain kernels; sweeps' --precision float32)
    m32 = model_m.PVRNN(cfg).double()
    Am32, Al32 = model_m.init_A(cfg, 20, 400, torch.float64)
    opt32 = torch.optim.Adam([*m32.parameters(), *Am32, *Al32], lr=1e-3)
    tr32 = train_m.FastTrainer([m32], [Am32], [Al32], [opt32], 1e-3, precision="float32")
    tr32.epoch(X, eps)
    torch.manual_seed(0)
    mi = model_m.PVRNN(cfg).double()
    mask = np.zeros(10, bool)
    mask[6:] = True
    inf = inf_m.SlidingWindowInference(mi, window=70, iterations=1, horizon=10, mask=mask,
                                       backend="fast")  # fmt: skip
    rng = np.random.default_rng(0)
    for _ in range(71):
        inf.step(rng.normal(size=10) * 0.3)
    inf.iterations = 200
    kernels = type(inf.backend).__module__
    if kernels.split(".")[0] != pkg:
        raise RuntimeError(f"{pkg}'s inference step runs {kernels}: not the side measured")
    return (
        (lambda: tr.epoch(X, eps)),
        (lambda: tr32.epoch(X, eps)),
        (lambda: inf.step(rng.normal(size=10) * 0.3)),
    )


# what is timed: the float64 and the float32 training epoch, the inference step
KINDS = ("epoch", "epoch32", "step")


def cpu_time(fn) -> float:
    c0 = time.thread_time()
    fn()
    return time.thread_time() - c0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("rev", help="baseline git revision")
    ap.add_argument("--pairs", type=int, default=30, help="alternating calls per side")
    args = ap.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        export_baseline(args.rev, Path(tmp))
        sys.path.insert(0, tmp)
        sides = {"baseline": setup("brain_base"), "candidate": setup("brain")}
        res = {(s, k): [] for s in sides for k in KINDS}
        for r in range(args.pairs):  # alternate single calls: a load change hits both sides
            for i, k in enumerate(KINDS):
                for s in sides if r % 2 == 0 else reversed(sides):
                    res[s, k].append(cpu_time(sides[s][i]))
    for k in KINDS:
        b, c = np.array(res["baseline", k]), np.array(res["candidate", k])
        print(f"{k:7s}: baseline {args.rev} median {np.median(b) * 1e3:6.2f} ms, candidate "
              f"(working tree) {np.median(c) * 1e3:6.2f} ms; per-pair ratio baseline/candidate "
              f"median {np.median(b / c):.2f}x (quartiles {np.percentile(b / c, 25):.2f}-"
              f"{np.percentile(b / c, 75):.2f}, n={b.size})")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
