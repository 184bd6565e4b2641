"""Meta-prior sweeps: many networks (w x seed x dataset x layer table) trained in batches on
the fast kernels, as Ray tasks, resumable and fault-tolerant.

Pieces, in the order a sweep uses them:

- grid: `parse_values` reads "0.001,0.005" and inclusive ranges "0:5:0.001" (decimal steps,
  so 5,001 values come out exactly); `prepare` checks every input (empty grid, negative w,
  missing datasets or ones of another n_x, an output directory holding another sweep) before
  anything runs, and writes the sweep manifest.
- tasks: `train_batch` trains networks of one layer-size table on one dataset together
  through `brain.fast.train.FastTrainer`, one compiled call per epoch. It starts each network
  from its checkpoint if there is one (networks at different epochs are trained in groups
  and merged as they catch up), checkpoints at intervals and when asked to stop, and writes a
  network's result file when it reaches its epochs. It knows nothing of Ray.
- `run_sweep` plans the pending networks into tasks, runs them on Ray (a private local Ray
  by default, a cluster by address), shows progress for the whole sweep, turns Ctrl-C into
  "every task checkpoints and returns", and writes the index.
- index: `write_index` / `read_index` (index.csv and index.parquet in the output directory).

Checkpoints are `brain.train`'s format (torch objects, float64 throughout, plus a `sweep`
entry with the network's key, wall time and the epochs it was started from), so
`robotctl train --resume`, `generate` and `brain info` read them, and a sweep network is
bit-identical to `train(config, X, w, seed, epochs, dtype=float64, backend="fast")`.
Docs: docs/sweeps.md.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from decimal import Decimal, InvalidOperation
from pathlib import Path

import numpy as np

from brain.errors import BrainError

SWEEP_FORMAT = "pvrnn-sweep-1"
MANIFEST = "sweep.json"
INDEX_CSV = "index.csv"
INDEX_PARQUET = "index.parquet"
NETS_DIR = "nets"
RESULT_SUFFIX = ".result.json"


class SweepError(BrainError):
    """A sweep's grid, datasets or output directory is unusable, or its tasks failed."""


# -- grid --------------------------------------------------------------------------------


def _decimal(text: str, what: str) -> Decimal:
    try:
        d = Decimal(text.strip())
    except InvalidOperation:
        raise SweepError(f"{what}: {text.strip()!r} is not a number") from None
    if not d.is_finite():
        raise SweepError(f"{what}: {text.strip()!r} is not a finite number")
    return d


def parse_values(spec: str, what: str, integer: bool = False) -> list:
    """'0.001,0.005,0.01' or 'start:stop:step' ranges (stop included), mixed by commas.
    Ranges step in decimal so 0:5:0.001 is exactly 5,001 values. Refuses empty lists,
    non-numbers, negative values, duplicates; integer=True for seeds."""
    values: list[Decimal] = []
    for part in spec.split(","):
        if not part.strip():
            raise SweepError(f"{what}: empty entry in {spec!r}")
        if ":" in part:
            bits = part.split(":")
            if len(bits) != 3:
                raise SweepError(f"{what}: range {part.strip()!r} is not start:stop:step")
            a, b, s = (_decimal(x, what) for x in bits)
            if s <= 0:
                raise SweepError(f"{what}: range {part.strip()!r} needs a step > 0")
            if b < a:
                raise SweepError(f"{what}: range {part.strip()!r} is empty (stop < start)")
            n = int((b - a) // s) + 1
            values.extend(a + i * s for i in range(n))
        else:
            values.append(_decimal(part, what))
    out = []
    for d in values:
        if d < 0:
            raise SweepError(f"{what}: {d} is negative (meta-priors and seeds are >= 0)")
        if integer:
            if d != d.to_integral_value():
                raise SweepError(f"{what}: {d} is not an integer")
            out.append(int(d))
        else:
            out.append(float(d))
    if not out:
        raise SweepError(f"{what}: no values in {spec!r}")
    seen = set()
    for v in out:
        if v in seen:
            raise SweepError(f"{what}: {v} is given twice")
        seen.add(v)
    return out


@dataclass(frozen=True)
class Network:
    """One network of the grid; `key` names its files under nets/."""

    key: str
    dataset: str  # the dataset's name in this sweep (its file stem, made unique)
    layers: int  # index into the sweep's layer tables
    w: float
    seed: int

    @property
    def checkpoint(self) -> str:
        return f"{NETS_DIR}/{self.key}.pt"

    @property
    def result(self) -> str:
        return f"{NETS_DIR}/{self.key}{RESULT_SUFFIX}"


@dataclass
class Sweep:
    """A prepared sweep: the checked grid, the datasets' arrays and the output directory."""

    out: Path
    grid: dict  # what the manifest records (identity of the sweep)
    epochs: int
    networks: list[Network]
    data: dict[str, np.ndarray]  # dataset name -> raw (N_seq, T, n_x)
    recipes: dict[str, dict]
    configs: list  # PVRNNConfig per layer table, w of the bottom layer 1 (scaled per network)

    def config_of(self, net: Network):
        from brain.train import with_meta_prior

        return with_meta_prior(self.configs[net.layers], net.w)

    def done(self, net: Network) -> dict | None:
        """The network's result if it has reached this sweep's epochs, else None."""
        p = self.out / net.result
        if not p.exists() or not (self.out / net.checkpoint).exists():
            return None
        r = json.loads(p.read_text())
        return r if r["epochs"] >= self.epochs else None


def _layers_tag(config) -> str:
    return "_".join(f"{lc.d}-{lc.z}-{lc.tau:g}" for lc in config.layers)


def _dataset_names(paths: list[Path]) -> list[str]:
    names, used = [], set()
    for p in paths:
        base = p.stem or "data"
        name, k = base, 2
        while name in used:
            name, k = f"{base}-{k}", k + 1
        used.add(name)
        names.append(name)
    return names


def prepare(
    out: str | Path,
    datasets: list[str | Path],
    ws: list[float],
    seeds: list[int],
    epochs: int,
    layer_tables: list | None = None,
    lr: float | None = None,
    precision: str = "float64",
) -> Sweep:
    """Check the grid and every input, and claim (or re-open) the output directory.

    layer_tables: None for the paper's network, else a list of LayerConfig tuples (bottom
    first; their w are scaled so the bottom layer's is each grid w, keeping the ratios).
    Raises SweepError / DataError before anything is trained; an output directory of another
    sweep, or holding files but no manifest, is refused (nothing in it is touched).
    precision: the fast kernels' mode every network trains in ("float64", "float32"; part of
    the sweep's identity: a sweep is resumed in the mode it was started in)."""
    from brain.checkpoint import array_sha256
    from brain.data import load_sequences
    from brain.model import PVRNNConfig
    from robotctl.defaults import LEARNING_RATE
    from robotctl.fileio import atomic_write_text

    lr = LEARNING_RATE if lr is None else float(lr)
    if not ws:
        raise SweepError("the grid is empty: no meta-priors w")
    if not seeds:
        raise SweepError("the grid is empty: no seeds")
    if not datasets:
        raise SweepError("the grid is empty: no datasets")
    for w in ws:
        if not (isinstance(w, (int, float)) and math.isfinite(w) and w >= 0):
            raise SweepError(f"meta-prior w {w!r}: must be a finite number >= 0")
    for s in seeds:
        if not (isinstance(s, int) and s >= 0):
            raise SweepError(f"seed {s!r}: must be an integer >= 0")
    if len(set(ws)) != len(ws) or len(set(seeds)) != len(seeds):
        raise SweepError("the grid repeats a w or a seed")
    if not (isinstance(epochs, int) and epochs >= 1):
        raise SweepError(f"epochs {epochs!r}: must be an integer >= 1")
    if not (math.isfinite(lr) and lr > 0):
        raise SweepError(f"learning rate {lr!r}: must be > 0")
    if precision not in ("float64", "float32"):
        raise SweepError(f"precision {precision!r}: expected float64 or float32")

    paths = [Path(p) for p in datasets]
    data, recipes, dsets = {}, {}, []
    n_x = None
    for name, p in zip(_dataset_names(paths), paths, strict=True):
        X, recipe = load_sequences(p)  # DataError naming the file if missing or malformed
        if n_x is None:
            n_x = X.shape[-1]
        elif X.shape[-1] != n_x:
            raise SweepError(
                f"{p}: sequences of width n_x = {X.shape[-1]}, but {paths[0]} has {n_x}: "
                "one sweep trains networks of one input width"
            )
        sha = array_sha256(X)
        for d in dsets:
            if d["sha256"] == sha:
                raise SweepError(f"{p}: the same sequences as {d['path']} (given twice)")
        data[name], recipes[name] = X, {"file": str(p), **recipe}
        dsets.append({"name": name, "path": str(p), "sha256": sha, "shape": list(X.shape)})
    if layer_tables is None:
        configs = [PVRNNConfig.paper(1.0, n_x=n_x)]
    else:
        if not layer_tables:
            raise SweepError("the grid is empty: no layer tables")
        configs = []
        for layers in layer_tables:
            w0 = layers[0].w
            if not w0 > 0:
                raise SweepError(f"layer table {layers}: the bottom layer's w must be > 0")
            scaled = tuple(replace(lc, w=lc.w / w0) for lc in layers)
            configs.append(PVRNNConfig(layers=scaled, n_x=n_x))
    tags = [_layers_tag(c) for c in configs]
    if len(set(tags)) != len(tags):
        raise SweepError(f"a layer table is given twice ({', '.join(tags)})")

    grid = {
        "format": SWEEP_FORMAT,
        "w": [float(w) for w in ws],
        "seeds": [int(s) for s in seeds],
        "datasets": [{k: d[k] for k in ("name", "sha256", "shape")} for d in dsets],
        "layers": [c.to_dict() for c in configs],
        "lr": lr,
        "dtype": "float64",
        "precision": precision,
    }
    nets = [
        # one flat folder: a glob of nets/*.pt finds the whole sweep
        Network(f"{d['name']}__{tags[li]}__w{w!r}_s{s}", d["name"], li, float(w), int(s))
        for d in dsets
        for li in range(len(configs))
        for w in ws
        for s in seeds
    ]
    out = Path(out)
    manifest_path = out / MANIFEST
    if manifest_path.exists():
        try:
            old = json.loads(manifest_path.read_text())
        except (OSError, ValueError) as e:
            raise SweepError(f"{manifest_path}: unreadable sweep manifest ({e})") from None
        diff = _grid_difference(old.get("grid", {}), grid)
        if diff:
            raise SweepError(
                f"{out} holds a different sweep ({diff}); nothing was changed: use another "
                "output directory, or the same grid to resume it"
            )
    elif out.exists() and any(out.iterdir()):
        raise SweepError(
            f"{out}: not empty and holds no sweep manifest ({MANIFEST}): refusing to write a "
            "sweep into it"
        )
    manifest = {
        "grid": grid,
        "epochs": epochs,
        "datasets": dsets,  # paths as last given (not part of the identity: files may move)
        "networks": len(nets),
    }
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(manifest_path, json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    return Sweep(out, grid, epochs, nets, data, recipes, configs)


def _grid_difference(old: dict, new: dict) -> str:
    """'' if equal, else which part of the grid differs, in words."""
    names = {"w": "meta-priors w", "seeds": "seeds", "datasets": "datasets",
             "layers": "layer tables", "lr": "learning rate", "dtype": "dtype",
             "format": "sweep format", "precision": "kernel precision"}  # fmt: skip
    old = {"precision": "float64", **old}  # sweeps from before the precision option
    for k, label in names.items():
        if old.get(k) != new.get(k):
            a, b = old.get(k), new.get(k)
            if k == "datasets":
                a = [d.get("name") for d in a or []]
                b = [d.get("name") for d in b or []]
                if a == b:
                    return "datasets of the same names but other contents"
            if isinstance(a, list) and len(str(a)) > 80:
                a = f"{len(a)} values"
            if isinstance(b, list) and len(str(b)) > 80:
                b = f"{len(b)} values"
            return f"{label}: the directory's {a}, this run's {b}"
    return ""


# -- one task: a batch of networks through the fast trainer ----------------------------------


@dataclass
class _Net:
    spec: dict
    ckpt: dict
    model: object
    A_mu: list
    A_ls: list
    opt: object
    gen: object
    wall_s: float
    share_s: float
    first_epoch_s: float | None = None  # this run's first epoch (incl. loading the kernels)
    cpu_s: float = 0.0  # this run's CPU time of the epochs (the steadier figure when shared)


def _open_net(out: Path, spec: dict, X: np.ndarray, recipe: dict, lr: float) -> _Net:
    """A network's training state from its checkpoint, or fresh as train() makes it."""
    import torch

    from brain.checkpoint import checkpoint_precision, load_checkpoint, model_from_checkpoint
    from brain.data import Normaliser
    from brain.model import PVRNNConfig
    from brain.train import _check_resume, _new_state

    config = PVRNNConfig.from_dict(spec["config"])
    path = out / spec["checkpoint"]
    if path.exists():
        ckpt = load_checkpoint(path)
        _check_resume(ckpt, config, X, spec["seed"], lr, path)
        if ckpt["A_mu"][0].dtype != torch.float64:
            raise SweepError(f"{path}: a {ckpt['A_mu'][0].dtype} checkpoint; sweeps train float64")
        had = checkpoint_precision(ckpt)
        if ckpt["epoch"] > 0 and had != spec["precision"]:
            raise SweepError(
                f"{path}: trained in {had}, but this sweep trains in {spec['precision']}: "
                "a network is resumed in the mode it was started in"
            )
    else:
        ckpt = _new_state(config, X, spec["seed"], torch.float64, lr, Normaliser.fit(X), recipe)
    ckpt["precision"] = spec["precision"]
    info = ckpt.setdefault("sweep", {"key": spec["key"], "wall_s": 0.0, "share_s": 0.0})
    info.setdefault("starts", []).append(int(ckpt["epoch"]))
    model, _ = model_from_checkpoint(ckpt)
    model.train()
    A_mu = [torch.nn.Parameter(a.clone()) for a in ckpt["A_mu"]]
    A_ls = [torch.nn.Parameter(a.clone()) for a in ckpt["A_logsigma"]]
    opt = torch.optim.Adam([*model.parameters(), *A_mu, *A_ls], lr=lr)
    if ckpt["optimizer"] is not None:
        opt.load_state_dict(ckpt["optimizer"])
    gen = torch.Generator()
    gen.set_state(ckpt["rng"])
    return _Net(spec, ckpt, model, A_mu, A_ls, opt, gen, info["wall_s"], info["share_s"])


def _save_net(out: Path, n: _Net) -> None:
    from brain.checkpoint import save_checkpoint

    ck = {
        **n.ckpt,
        "model": {k: v.detach().clone() for k, v in n.model.state_dict().items()},
        "A_mu": [a.detach().clone() for a in n.A_mu],
        "A_logsigma": [a.detach().clone() for a in n.A_ls],
        "optimizer": n.opt.state_dict(),
        "rng": n.gen.get_state(),
        "sweep": {**n.ckpt["sweep"], "wall_s": n.wall_s, "share_s": n.share_s},
    }
    save_checkpoint(out / n.spec["checkpoint"], ck)


def _result(n: _Net) -> dict:
    h = n.ckpt["history"]
    s = n.spec
    return {
        "key": s["key"], "dataset": s["dataset"], "layers": s["layers_tag"], "w": s["w"],
        "seed": s["seed"], "epochs": n.ckpt["epoch"], "F": h["F"][-1] if h["F"] else None,
        "rec": h["rec"][-1] if h["rec"] else None,
        "kl": [k[-1] if k else None for k in h["kl"]],
        "checkpoint": s["checkpoint"], "wall_s": n.wall_s, "share_s": n.share_s,
        "starts": n.ckpt["sweep"]["starts"], "first_epoch_s": n.first_epoch_s,
        "cpu_s": n.cpu_s, "precision": n.spec["precision"],
    }  # fmt: skip


def train_batch(
    out: str | Path,
    specs: list[dict],
    X: np.ndarray,
    recipe: dict,
    epochs: int,
    lr: float,
    checkpoint_every: int = 0,
    checkpoint_s: float = 60.0,
    report: Callable[[dict], bool] | None = None,
    report_s: float = 1.0,
) -> dict:
    """Train the networks `specs` (run_sweep's task specs: one dataset, one layer-size table)
    on X to `epochs`, starting each from its checkpoint if present. Checkpoints every
    `checkpoint_every` epochs and every `checkpoint_s` seconds (0: off), at the end and when
    `report` returns True (stop). report({key: epoch}) is called about every report_s
    seconds. Returns {"stopped": bool, "results": [result of each finished network]}."""
    import torch

    from brain.fast.train import FastTrainer
    from brain.model import PVRNNConfig, draw_eps
    from robotctl.fileio import atomic_write_text

    torch.set_num_threads(1)  # one core per task: Ray gives each task one CPU
    out = Path(out)
    nets = [_open_net(out, s, X, recipe, lr) for s in specs]
    results = []

    def finish(n: _Net, save: bool = True) -> None:
        if save:
            _save_net(out, n)
        r = _result(n)
        atomic_write_text(out / n.spec["result"], json.dumps(r, indent=1) + "\n")
        results.append(r)

    pending = []
    for n in nets:
        if n.ckpt["epoch"] >= epochs:
            # trained this far already (stopped before its result was written, or by a run
            # with more epochs): only its result is (re)written, the checkpoint stays as it is
            n.ckpt["sweep"]["starts"].pop()  # nothing trained: not a start
            finish(n, save=False)
        else:
            pending.append(n)
    B, T = X.shape[0], X.shape[1]
    last_report = last_ckpt = time.monotonic()
    # where each network starts (the sweep's progress counts from here), and whether the
    # sweep is already stopping (a task that starts after Ctrl-C trains nothing)
    stopped = report is not None and bool(report({n.spec["key"]: n.ckpt["epoch"] for n in nets}))
    active: list[_Net] = []
    trainer = None
    Xn = None
    while (pending or active) and not stopped:
        # (re)form the batch: the networks at the lowest epoch train until they catch up with
        # the next ones, which then join (a new FastTrainer over the synced torch objects)
        if trainer is not None:
            trainer.sync()
        e0 = min(n.ckpt["epoch"] for n in pending + active)
        active = active + [n for n in pending if n.ckpt["epoch"] == e0]
        pending = [n for n in pending if n.ckpt["epoch"] != e0]
        target = min([epochs] + [n.ckpt["epoch"] for n in pending])
        cfgs = [PVRNNConfig.from_dict(n.spec["config"]) for n in active]
        trainer = FastTrainer([n.model for n in active], [n.A_mu for n in active],
                              [n.A_ls for n in active], [n.opt for n in active], lr,
                              precision=active[0].spec["precision"])  # fmt: skip
        if Xn is None:
            norm = active[0].ckpt["normaliser"]  # one dataset: every network's normaliser
            from brain.data import Normaliser

            Xn = torch.as_tensor(Normaliser.from_dict(norm).normalise(X), dtype=torch.float64)
        epoch = e0
        dirty = False
        while epoch < target:
            t0, c0 = time.monotonic(), time.thread_time()
            gens = [n.gen for n in active]
            eps = [draw_eps(c, B, T, g, torch.float64) for c, g in zip(cfgs, gens, strict=True)]
            F, kl = trainer.epoch(Xn, eps)
            epoch += 1
            dt, dc = time.monotonic() - t0, time.thread_time() - c0
            # the kernels' own rec, as train(backend="fast") records it (F - sum(kl) can differ
            # from it in the last bit, and the history would no longer equal train()'s)
            rec = trainer._rec
            for q, n in enumerate(active):
                h = n.ckpt["history"]
                h["F"].append(float(F[q]) / B)
                h["rec"].append(float(rec[q]) / B)
                for l in range(kl.shape[1]):
                    h["kl"][l].append(float(kl[q, l]) / B)
                n.ckpt["epoch"] = epoch
                n.wall_s += dt
                n.share_s += dt / len(active)
                if n.first_epoch_s is None:
                    n.first_epoch_s = dt
                else:
                    n.cpu_s += dc
            dirty = True
            now = time.monotonic()
            if report is not None and now - last_report >= report_s:
                last_report = now
                stopped = bool(report({n.spec["key"]: n.ckpt["epoch"] for n in nets}))
            due = (checkpoint_every and epoch % checkpoint_every == 0) or (
                checkpoint_s and now - last_ckpt >= checkpoint_s
            )
            if stopped or (due and epoch < epochs):
                trainer.sync()
                for n in active:
                    _save_net(out, n)
                last_ckpt, dirty = time.monotonic(), False
            if stopped:
                break
        if stopped:
            if dirty:
                trainer.sync()
                for n in active:
                    _save_net(out, n)
            break
        if epoch >= epochs:
            trainer.sync()
            for n in active:
                finish(n)
            active, trainer = [], None
    if report is not None:
        report({n.spec["key"]: n.ckpt["epoch"] for n in nets})
    return {"stopped": stopped, "results": results}


# -- index ---------------------------------------------------------------------------------


def index_rows(sweep: Sweep) -> list[dict]:
    """One row per finished network, in grid order; kl_1 .. kl_L per layer (bottom first)."""
    rows = []
    L = max(len(c.layers) for c in sweep.configs)
    paths = {d["name"]: d for d in sweep.grid["datasets"]}
    for net in sweep.networks:
        r = sweep.done(net)
        if r is None:
            continue
        row = {
            "w": r["w"], "seed": r["seed"], "dataset": r["dataset"],
            "dataset_sha256": paths[r["dataset"]]["sha256"], "layers": r["layers"],
            "epochs": r["epochs"], "precision": r.get("precision", "float64"),
            "F": r["F"], "rec": r["rec"],
        }  # fmt: skip
        for l in range(L):
            row[f"kl_{l + 1}"] = r["kl"][l] if l < len(r["kl"]) else None
        row.update(checkpoint=r["checkpoint"], wall_s=r["wall_s"], share_s=r["share_s"])
        rows.append(row)
    return rows


def write_index(sweep: Sweep) -> list[dict]:
    """index.csv and index.parquet (atomically) from the finished networks' result files."""
    import csv
    import io

    import pyarrow as pa
    import pyarrow.parquet as pq

    from robotctl.fileio import atomic_path, atomic_write_text

    rows = index_rows(sweep)
    cols = list(rows[0].keys()) if rows else ["w", "seed", "dataset", "epochs", "checkpoint"]
    buf = io.StringIO()
    wr = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n")
    wr.writeheader()
    for r in rows:
        wr.writerow({k: ("" if v is None else repr(v) if isinstance(v, float) else v)
                     for k, v in r.items()})  # fmt: skip
    atomic_write_text(sweep.out / INDEX_CSV, buf.getvalue())
    table = pa.Table.from_pylist(rows) if rows else pa.table({c: [] for c in cols})
    with atomic_path(sweep.out / INDEX_PARQUET) as tmp:
        pq.write_table(table, tmp)
    return rows


def read_index(out: str | Path) -> list[dict]:
    """The index of a sweep directory as dicts (numbers as numbers, checkpoint paths
    absolute), for the experiments' commands."""
    import csv

    path = Path(out) / INDEX_CSV
    if not path.exists():
        raise SweepError(f"{path}: no sweep index (has the sweep finished a network yet?)")
    ints = {"seed", "epochs"}
    text = {"dataset", "dataset_sha256", "layers", "checkpoint", "precision"}
    rows = []
    with open(path, newline="") as f:
        for r in csv.DictReader(f):
            row = {}
            for k, v in r.items():
                if k in text:
                    row[k] = v
                elif v == "":
                    row[k] = None
                else:
                    row[k] = int(v) if k in ints else float(v)
            row["checkpoint"] = str(Path(out) / row["checkpoint"])
            rows.append(row)
    return rows


# -- planning and running on Ray -------------------------------------------------------------


def plan_tasks(sweep: Sweep, pending: list[Network], batch: int, cpus: int) -> list[list[dict]]:
    """Task specs: networks grouped by (dataset, layer table), split into batches of at most
    `batch`, and further (largest first) until every CPU has a task if the grid allows."""
    if batch < 1:
        raise SweepError(f"batch {batch}: must be >= 1")
    groups: dict[tuple, list[Network]] = {}
    for n in pending:
        groups.setdefault((n.dataset, n.layers), []).append(n)
    tasks: list[list[Network]] = []
    for nets in groups.values():
        k = math.ceil(len(nets) / batch)
        tasks.extend(nets[i::k] for i in range(k))
    while len(tasks) < cpus:
        big = max(tasks, key=len)
        if len(big) < 2:
            break
        tasks.remove(big)
        tasks.extend([big[: len(big) // 2], big[len(big) // 2 :]])
    tags = [_layers_tag(c) for c in sweep.configs]
    return [
        [
            {
                "key": n.key,
                "dataset": n.dataset,
                "w": n.w,
                "seed": n.seed,
                "layers_tag": tags[n.layers],
                "config": sweep.config_of(n).to_dict(),
                "checkpoint": n.checkpoint,
                "result": n.result,
                "precision": sweep.grid.get("precision", "float64"),
            }  # fmt: skip
            for n in t
        ]
        for t in tasks
    ]


_WARM_CODE = """
import numpy as np, torch
from brain.model import LayerConfig, PVRNNConfig
from brain.train import train
X = np.zeros((1, 3, 2))
cfg = PVRNNConfig(layers=(LayerConfig(2, 1, 2.0, 1.0),), n_x=2)
for precision in ("float64", "float32"):
    train(cfg, X, seed=0, epochs=1, dtype=torch.float64, progress=False, backend="fast",
          precision=precision)
"""


def warm_kernel_cache(timeout_s: float = 900.0) -> None:
    """Compile the fast training kernels into numba's on-disk cache in a child process, once,
    before the workers start: otherwise each Ray worker of a cold cache (the first sweep after
    the kernels' sources changed) compiles them itself, all at once. Every process then loads
    the same cached machine code (compiled and cached kernels compute bit for bit alike:
    tests/brain/test_sweep.py). A warm cache costs one child start."""
    import subprocess
    import sys

    try:
        run = subprocess.run([sys.executable, "-c", _WARM_CODE], capture_output=True,
                             text=True, timeout=timeout_s)  # fmt: skip
    except subprocess.TimeoutExpired:
        raise SweepError(f"compiling the training kernels took over {timeout_s:g} s") from None
    if run.returncode != 0:
        last = (run.stderr.strip().splitlines() or ["no message"])[-1]
        raise SweepError(f"compiling the training kernels failed: {last}")


def _ray_task(out, specs, X, recipe, epochs, lr, checkpoint_every, checkpoint_s, tracker, tid,
              report_s=1.0):  # fmt: skip
    """Body of one Ray task: train_batch, reporting to the tracker actor, which answers
    whether the sweep is stopping (checked without waiting, on the previous report)."""
    import ray

    pid = os.getpid()
    last = [None]

    def report(epochs_by_key: dict) -> bool:
        prev = last[0]
        last[0] = tracker.report.remote(tid, pid, epochs_by_key)
        if prev is None:  # the first report waits for its answer: stopping already?
            return bool(ray.get(last[0]))
        ready, _ = ray.wait([prev], timeout=0)
        return bool(ray.get(ready[0])) if ready else False

    return train_batch(out, specs, X, recipe, epochs, lr, checkpoint_every, checkpoint_s,
                       report=report, report_s=report_s)  # fmt: skip


class _Tracker:
    """The sweep's progress (epochs per network, the latest PID per task) and stop flag; a Ray
    actor that tasks report to."""

    def __init__(self):
        self.epochs: dict[str, int] = {}
        self.starts: dict[str, int] = {}  # the epoch each network was first reported at
        self.pids: dict[int, int] = {}
        self.stop = False

    def report(self, tid: int, pid: int, epochs_by_key: dict) -> bool:
        self.pids[tid] = pid
        for k, e in epochs_by_key.items():
            self.starts.setdefault(k, e)
        self.epochs.update(epochs_by_key)
        return self.stop

    def request_stop(self) -> None:
        self.stop = True

    def state(self) -> tuple[dict, dict, dict]:
        return dict(self.epochs), dict(self.starts), dict(self.pids)


@dataclass
class SweepResult:
    rows: list[dict]  # the index
    finished: int
    total: int
    interrupted: bool
    wall_s: float
    ray_start_s: float = 0.0
    network_epochs: int = 0  # trained in this run


GCS_PORT_WAIT_S = 120  # local start: seconds Ray may wait for its GCS (Ray's default 30)
LOCAL_START_ATTEMPTS = 2  # a local start that timed out is tried once more


def _is_start_timeout(message: str) -> bool:
    """Whether a failed ray.init timed out (worth another try) rather than being refused."""
    return "timed out" in message.lower() or "timeout" in message.lower()


class _RaySession:
    """ray.init for the sweep: by address, or a private local Ray (no dashboard, no usage
    report, temp dir in a private tmp removed afterwards); shut down on exit."""

    def __init__(self, address: str | None, cpus: int | None):
        self.address, self.cpus, self.tmp = address, cpus, None
        self.start_s = 0.0

    def __enter__(self):
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # no report to the net
        import ray

        t0 = time.monotonic()
        if self.address:
            try:
                ray.init(address=self.address, logging_level="WARNING", log_to_driver=True)
            except Exception as e:  # ConnectionError, ValueError...: Ray's own words
                raise SweepError(
                    f"--address {self.address}: cannot join the Ray cluster: {e}"
                ) from None
        else:
            # Ray waits for its GCS's port file for RAY_gcs_server_port_wait_time_s (30 s by
            # default); a loaded machine can need longer, so the local start allows more
            # (the raylet's own 30 s registration wait is fixed in Ray: one retry covers it)
            os.environ.setdefault("RAY_gcs_server_port_wait_time_s", str(GCS_PORT_WAIT_S))
            cpus = self.cpus or os.cpu_count() or 1
            for attempt in range(1, LOCAL_START_ATTEMPTS + 1):
                err = self._start_local(ray, cpus)
                if err is None:
                    break
                if attempt == LOCAL_START_ATTEMPTS or not _is_start_timeout(err):
                    raise SweepError(
                        f"could not start a local Ray: {err}"
                        + (f" (tried {attempt} times)" if attempt > 1 else "")
                        + "; the machine may be overloaded: try again when it is quieter, "
                        "with fewer --cpus, or start Ray yourself (ray start --head) and pass "
                        "--address"
                    )
        self.start_s = time.monotonic() - t0
        return self

    def _start_local(self, ray, cpus: int) -> str | None:
        """One local ray.init in a fresh private temp dir: None if it started, else Ray's
        message (first line; a failed start leaves neither processes nor the temp dir)."""
        # a short private path: Ray's Unix sockets live under it (paths are length-limited)
        self.tmp = tempfile.mkdtemp(prefix="robotctl-ray-")
        try:
            ray.init(num_cpus=cpus, include_dashboard=False, _temp_dir=self.tmp,
                     logging_level="WARNING", object_store_memory=256 * 2**20,
                     configure_logging=True)  # fmt: skip
            return None
        except BaseException as e:  # Ctrl-C during start-up included: leave nothing behind
            ray.shutdown()
            shutil.rmtree(self.tmp, ignore_errors=True)
            self.tmp = None
            if not isinstance(e, Exception):
                raise
            # Ray's own words, without its traceback
            return str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__

    def cpus_available(self) -> int:
        import ray

        return max(1, int(ray.cluster_resources().get("CPU", 1)))

    def __exit__(self, *exc):
        import ray

        ray.shutdown()
        if self.tmp:
            shutil.rmtree(self.tmp, ignore_errors=True)


class _StopOnSigint:
    """First Ctrl-C (or SIGTERM, e.g. a batch system's preemption notice): a flag, on which the
    sweep asks its tasks to checkpoint and return; a second one: out at once."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.hit, self._old = False, {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            self._old = {s: signal.signal(s, self._handle) for s in self.SIGNALS}
        return self

    def _handle(self, signum, frame):
        if self.hit:
            raise KeyboardInterrupt
        self.hit = True

    def __exit__(self, *exc):
        for s, old in self._old.items():
            signal.signal(s, old)


def run_sweep(
    sweep: Sweep,
    address: str | None = None,
    cpus: int | None = None,
    batch: int = 16,
    checkpoint_every: int = 0,
    checkpoint_s: float = 60.0,
    progress: bool | None = None,
    on_progress: Callable[[dict], None] | None = None,
    max_retries: int = 3,
    poll_s: float = 0.5,
    report_s: float = 1.0,
) -> SweepResult:
    """Train every unfinished network of `sweep` on Ray and write the index.

    address: a Ray cluster ("host:6379", "auto"); None starts a local Ray
    with `cpus` CPUs (default: this machine's) and shuts it down after. A task whose worker
    dies is retried up to max_retries times and resumes from its networks' checkpoints.
    on_progress({"epochs": {key: epoch}, "pids": {task: pid}, ...}) is called every poll
    (poll_s); tasks report their epochs every report_s seconds.
    """
    from robotctl.progress import bar as progress_bar

    t_start = time.monotonic()
    pending = [n for n in sweep.networks if sweep.done(n) is None]
    total_nets = len(sweep.networks)
    if not pending:
        rows = write_index(sweep)
        return SweepResult(rows, total_nets, total_nets, False, time.monotonic() - t_start)
    import ray

    lr = sweep.grid["lr"]
    finished0 = total_nets - len(pending)
    warm_kernel_cache()  # before any worker starts: every process runs the cached kernels
    with _sweep_lock(sweep.out), _RaySession(address, cpus) as session, _StopOnSigint() as sigint:
        tasks = plan_tasks(sweep, pending, batch, session.cpus_available())
        tracker = ray.remote(num_cpus=0)(_Tracker).remote()
        remote = ray.remote(_ray_task).options(num_cpus=1, max_retries=max_retries,
                                               retry_exceptions=False)  # fmt: skip
        data_refs = {name: ray.put(X) for name, X in sweep.data.items()}
        out = str(sweep.out.resolve())  # the workers' working directory is not ours
        remaining = {}
        for tid, specs in enumerate(tasks):
            ds = specs[0]["dataset"]
            ref = remote.remote(out, specs, data_refs[ds], sweep.recipes[ds], sweep.epochs, lr,
                                checkpoint_every, checkpoint_s, tracker, tid,
                                report_s)  # fmt: skip
            remaining[ref] = tid
        bar = progress_bar(total=len(pending) * sweep.epochs, desc="sweep", unit=" net-epochs",
                           enabled=progress)  # fmt: skip
        done_nets, failures, stop_sent, trained = finished0, [], False, 0
        try:
            while remaining:
                # every task finished by the end of this poll, however many
                refs = list(remaining)
                ready, _ = ray.wait(refs, num_returns=len(refs), timeout=poll_s)
                for ref in ready:
                    tid = remaining.pop(ref)
                    try:
                        done_nets += len(ray.get(ref)["results"])
                    except ray.exceptions.RayTaskError as e:
                        failures.append(f"task {tid}: {e.cause if e.cause else e}")
                    except ray.exceptions.RayError as e:  # worker lost more than max_retries
                        failures.append(f"task {tid}: {type(e).__name__}: {e}")
                if sigint.hit and not stop_sent:
                    tracker.request_stop.remote()
                    stop_sent = True
                    bar.set_description("sweep: stopping, checkpointing")
                epochs_now, starts, pids = ray.get(tracker.state.remote())
                # networks resumed from a checkpoint count only what is left of them
                total = (len(pending) - len(starts)) * sweep.epochs + sum(
                    max(0, sweep.epochs - e) for e in starts.values()
                )
                if total != bar.total:
                    bar.total = total
                trained = sum(max(0, e - starts[k]) for k, e in epochs_now.items())
                bar.update(trained - bar.n)
                bar.set_postfix_str(f"networks {done_nets}/{total_nets}", refresh=False)
                if on_progress is not None:
                    on_progress({"epochs": epochs_now, "pids": pids, "done": done_nets,
                                 "total": total_nets, "stopping": stop_sent})  # fmt: skip
        finally:
            bar.close()
        rows = write_index(sweep)
        if failures:
            raise SweepError(
                f"{len(failures)} of {len(tasks)} tasks failed (every other network is "
                "checkpointed; re-run the same command to resume):\n  " + "\n  ".join(failures)
            )
        return SweepResult(rows, len(rows), total_nets, stop_sent, time.monotonic() - t_start,
                           session.start_s, trained)  # fmt: skip


class _sweep_lock:
    """One driver per sweep directory: a second `robotctl sweep` on it is refused (flock, so
    the lock goes with the process however it ends)."""

    def __init__(self, out: Path):
        self.path, self.f = out / ".sweep.lock", None

    def __enter__(self):
        import fcntl

        self.f = open(self.path, "a")  # noqa: SIM115 - held for the whole run
        try:
            fcntl.flock(self.f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self.f.close()
            raise SweepError(f"{self.path.parent}: another sweep is running on it") from None
        return self

    def __exit__(self, *exc):
        self.f.close()
