"""Sweeps (brain/sweep.py, `robotctl sweep`): the grid and its bad input, batched training
tasks and their bit-exact resumption, and sweeps on a local Ray (2 CPUs): the CLI's index
and checkpoints, a worker killed by PID, Ctrl-C."""

from __future__ import annotations

import json
import multiprocessing
import os
import signal
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import pytest
import torch

from brain.checkpoint import load_checkpoint
from brain.data import save_sequences
from brain.errors import DataError
from brain.model import LayerConfig
from brain.sweep import (
    MANIFEST,
    SweepError,
    parse_values,
    plan_tasks,
    prepare,
    read_index,
    run_sweep,
    train_batch,
    warm_kernel_cache,
    write_index,
)
from brain.synthetic import make_pfsm_dataset
from brain.train import train
from robotctl.cli.main import main

REPO = Path(__file__).resolve().parents[2]
TABLE = (LayerConfig(8, 2, 2.0, 1.0), LayerConfig(4, 1, 4.0, 10.0))
LAYERS = "8:2:2,4:1:4"


def _data(seed: int, n_seq: int = 3, primitives: int = 2, steps: int = 10) -> np.ndarray:
    X, _, _ = make_pfsm_dataset(n_seq=n_seq, n_primitives=primitives, p_b=0.5, seed=seed,
                                steps=steps)  # fmt: skip
    return X


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("sweepdata")
    a, b = d / "a.npz", d / "b.npz"
    save_sequences(a, _data(0), {"which": "a"})
    save_sequences(b, _data(1), {"which": "b"})
    return a, b


@pytest.fixture(scope="module", autouse=True)
def warm_kernels():
    """Compile the fast kernels into the cache once here (in a child, as run_sweep does), so
    Ray workers load the cache instead of each compiling for tens of seconds, and this
    process's references run the same cached kernels as the workers."""
    warm_kernel_cache()


def assert_same_checkpoint(a: dict, b: dict) -> None:
    """Bit for bit: weights, A, Adam state, noise generator, epoch and history."""
    assert a["epoch"] == b["epoch"]
    for k, v in a["model"].items():
        assert torch.equal(v, b["model"][k]), k
    for x, y in zip(a["A_mu"] + a["A_logsigma"], b["A_mu"] + b["A_logsigma"], strict=True):
        assert torch.equal(x, y)
    sa, sb = a["optimizer"]["state"], b["optimizer"]["state"]
    assert sa.keys() == sb.keys()
    for i in sa:
        for key in ("step", "exp_avg", "exp_avg_sq"):
            assert torch.equal(sa[i][key], sb[i][key]), (i, key)
    assert torch.equal(a["rng"], b["rng"])
    assert a["history"] == b["history"]


def _ckpts(sweep) -> dict:
    return {n.key: load_checkpoint(sweep.out / n.checkpoint) for n in sweep.networks}


# -- the grid and bad input ----------------------------------------------------------------


def test_parse_values_ranges_are_exact_and_bad_values_are_named():
    ws = parse_values("0:5:0.001", "--w")
    assert len(ws) == 5001 and ws[0] == 0.0 and ws[-1] == 5.0 and ws[1234] == 1.234
    assert parse_values("0.005,1:2:0.5", "--w") == [0.005, 1.0, 1.5, 2.0]
    assert parse_values("0:2:1,7", "--seeds", integer=True) == [0, 1, 2, 7]
    for spec, words in [
        ("0.1,-0.2", "-0.2 is negative"),
        ("0.1,abc", "'abc' is not a number"),
        ("nan", "not a finite number"),
        ("", "empty entry"),
        ("3:1:1", "is empty"),
        ("0:1:0", "step > 0"),
        ("1:2", "start:stop:step"),
        ("0.1,0.1", "given twice"),
    ]:
        with pytest.raises(SweepError, match="--w") as e:
            parse_values(spec, "--w")
        assert words in str(e.value)
    with pytest.raises(SweepError, match="1.5 is not an integer"):
        parse_values("1.5", "--seeds", integer=True)


def test_prepare_refuses_bad_input_before_anything_runs(files, tmp_path):
    a, b = files
    with pytest.raises(SweepError, match="empty: no meta-priors"):
        prepare(tmp_path / "o", [a], [], [0], 5)
    with pytest.raises(SweepError, match="must be a finite number >= 0"):
        prepare(tmp_path / "o", [a], [-0.5], [0], 5)
    with pytest.raises(SweepError, match="must be a finite number >= 0"):
        prepare(tmp_path / "o", [a], ["0.5"], [0], 5)
    with pytest.raises(DataError, match="nope.npz: no such sequences file"):
        prepare(tmp_path / "o", [a, tmp_path / "nope.npz"], [0.1], [0], 5)
    narrow = tmp_path / "narrow.npz"
    save_sequences(narrow, _data(2)[..., :6], {})
    with pytest.raises(SweepError, match="narrow.npz: sequences of width n_x = 6"):
        prepare(tmp_path / "o", [a, narrow], [0.1], [0], 5)
    with pytest.raises(SweepError, match="given twice"):
        prepare(tmp_path / "o", [a, a], [0.1], [0], 5)
    assert not (tmp_path / "o").exists()  # nothing was created by a refused sweep

    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    with pytest.raises(SweepError, match="not empty and holds no sweep manifest"):
        prepare(other, [a], [0.1], [0], 5)


def test_an_output_directory_of_another_sweep_is_refused_untouched(files, tmp_path):
    a, b = files
    sw = prepare(tmp_path, [a], [0.01, 0.1], [0], 4, [TABLE], lr=0.01)
    train_batch(sw.out, plan_tasks(sw, sw.networks, 16, 1)[0], sw.data["a"], {}, 4, 0.01)
    before = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    for kw, words in [
        ({"ws": [0.01, 0.2]}, "meta-priors w"),
        ({"seeds": [1]}, "seeds"),
        ({"datasets": [b]}, "datasets"),
        ({"lr": 0.02}, "learning rate"),
        ({"tables": [(LayerConfig(9, 2, 2.0, 1.0), TABLE[1])]}, "layer tables"),
    ]:
        args = {"ws": [0.01, 0.1], "seeds": [0], "datasets": [a], "lr": 0.01, "tables": [TABLE]}
        args.update(kw)
        with pytest.raises(SweepError, match=f"holds a different sweep \\({words}"):
            prepare(tmp_path, args["datasets"], args["ws"], args["seeds"], 4, args["tables"],
                    lr=args["lr"])  # fmt: skip
    after = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    assert after == before
    # the same grid re-opens it (more epochs: a continuation), and nothing is left to redo at 4
    again = prepare(tmp_path, [a], [0.01, 0.1], [0], 4, [TABLE], lr=0.01)
    assert all(again.done(n) is not None for n in again.networks)
    assert json.loads((tmp_path / MANIFEST).read_text())["networks"] == 2


# -- tasks: batched training and resumption --------------------------------------------------


def _sweep(files, out, epochs=12, ws=(0.005, 0.05, 0.5), seeds=(0, 1)):
    return prepare(out, [files[0]], list(ws), list(seeds), epochs, [TABLE], lr=0.01)


def test_interrupted_and_resumed_equals_uninterrupted_bit_for_bit(files, tmp_path):
    ref = _sweep(files, tmp_path / "ref")
    (specs,) = plan_tasks(ref, ref.networks, 16, 1)
    res = train_batch(ref.out, specs, ref.data["a"], {}, 12, 0.01)
    assert not res["stopped"] and len(res["results"]) == 6

    cut = _sweep(files, tmp_path / "cut")
    calls = []

    def stop_at_5(epochs_by_key):
        calls.append(dict(epochs_by_key))
        return min(epochs_by_key.values()) >= 5

    res = train_batch(cut.out, specs, cut.data["a"], {}, 12, 0.01, report=stop_at_5, report_s=0)
    assert res["stopped"] and res["results"] == []
    stopped = _ckpts(cut)
    assert {c["epoch"] for c in stopped.values()} == {5}  # every network checkpointed at the stop
    assert all(cut.done(n) is None for n in cut.networks)
    res = train_batch(cut.out, specs, cut.data["a"], {}, 12, 0.01)
    assert len(res["results"]) == 6 and all(r["starts"] == [0, 5] for r in res["results"])
    a, b = _ckpts(ref), _ckpts(cut)
    for k in a:
        assert_same_checkpoint(a[k], b[k])


def test_a_float32_sweep_resumes_bit_for_bit_in_its_own_mode_and_refuses_another(files, tmp_path):
    """float32 kernels are deterministic too: a float32 sweep stopped and resumed equals the
    uninterrupted one bit for bit; its checkpoints say how they were trained; the same
    directory is not resumed in float64 (nor a float32 checkpoint by a float64 task)."""

    def sweep32(out):
        return prepare(out, [files[0]], [0.005, 0.5], [0], 8, [TABLE], lr=0.01,
                       precision="float32")  # fmt: skip

    ref = sweep32(tmp_path / "ref")
    (specs,) = plan_tasks(ref, ref.networks, 16, 1)
    assert {s["precision"] for s in specs} == {"float32"}
    train_batch(ref.out, specs, ref.data["a"], {}, 8, 0.01)
    cut = sweep32(tmp_path / "cut")
    res = train_batch(cut.out, specs, cut.data["a"], {}, 8, 0.01,
                      report=lambda e: min(e.values()) >= 3, report_s=0)  # fmt: skip
    assert res["stopped"]
    res = train_batch(cut.out, specs, cut.data["a"], {}, 8, 0.01)
    assert len(res["results"]) == 2 and all(r["precision"] == "float32" for r in res["results"])
    a, b = _ckpts(ref), _ckpts(cut)
    for k in a:
        assert a[k]["precision"] == "float32"
        assert_same_checkpoint(a[k], b[k])
    assert {r["precision"] for r in write_index(cut)} == {"float32"}
    # float64 runs differ from float32 ones (else the mode would not be doing anything)
    r64 = _sweep(files, tmp_path / "r64", epochs=8, ws=(0.005, 0.5), seeds=(0,))
    (s64,) = plan_tasks(r64, r64.networks, 16, 1)
    train_batch(r64.out, s64, r64.data["a"], {}, 8, 0.01)
    k = next(iter(a))
    assert _ckpts(r64)[k]["history"]["F"][-1] != a[k]["history"]["F"][-1]
    with pytest.raises(SweepError, match="kernel precision"):
        prepare(cut.out, [files[0]], [0.005, 0.5], [0], 8, [TABLE], lr=0.01)
    mid = sweep32(tmp_path / "mid")
    train_batch(mid.out, specs, mid.data["a"], {}, 8, 0.01,
                report=lambda e: min(e.values()) >= 2, report_s=0)  # fmt: skip
    with pytest.raises(SweepError, match="trained in float32, but this sweep trains in float64"):
        train_batch(mid.out, [{**s, "precision": "float64"} for s in specs], mid.data["a"], {},
                    8, 0.01)  # fmt: skip
    with pytest.raises(SweepError, match="precision 'float16'"):
        prepare(tmp_path / "x", [files[0]], [0.1], [0], 2, [TABLE], precision="float16")


def test_a_task_started_after_the_stop_trains_nothing_and_fewer_epochs_keep_checkpoints(
    files, tmp_path
):
    sw = _sweep(files, tmp_path, ws=(0.005, 0.5), seeds=(0,))
    (specs,) = plan_tasks(sw, sw.networks, 16, 1)
    res = train_batch(sw.out, specs, sw.data["a"], {}, 12, 0.01, report=lambda e: True)
    assert res == {"stopped": True, "results": []}
    assert not (sw.out / "nets").exists()
    train_batch(sw.out, specs, sw.data["a"], {}, 12, 0.01)
    ck = {n.key: (sw.out / n.checkpoint).read_bytes() for n in sw.networks}
    # asked for fewer epochs than trained: the networks count as finished at their 12, their
    # result files say so, their checkpoints are not rewritten
    fewer = _sweep(files, tmp_path, epochs=8, ws=(0.005, 0.5), seeds=(0,))
    assert all(fewer.done(n)["epochs"] == 12 for n in fewer.networks)
    (sw.out / fewer.networks[0].result).unlink()
    res = train_batch(sw.out, specs, sw.data["a"], {}, 8, 0.01)
    assert sorted(r["epochs"] for r in res["results"]) == [12, 12]
    assert fewer.done(fewer.networks[0])["epochs"] == 12
    assert {n.key: (sw.out / n.checkpoint).read_bytes() for n in sw.networks} == ck


def test_networks_at_different_epochs_train_in_groups_and_merge(files, tmp_path):
    """One network trained alone to 5 epochs joins a batch whose others start at 0: the lower
    group catches up, then all train together; every network equals its uninterrupted run,
    and equals brain.train's train() on the fast backend in float64."""
    ref = _sweep(files, tmp_path / "ref", ws=(0.005, 0.5), seeds=(3,))
    (specs,) = plan_tasks(ref, ref.networks, 16, 1)
    train_batch(ref.out, specs, ref.data["a"], {}, 12, 0.01)
    mix = _sweep(files, tmp_path / "mix", ws=(0.005, 0.5), seeds=(3,))
    train_batch(mix.out, specs[1:], mix.data["a"], {}, 5, 0.01)
    res = train_batch(mix.out, specs, mix.data["a"], {}, 12, 0.01)
    assert sorted(r["starts"] for r in res["results"]) == [[0], [0, 5]]
    a, b = _ckpts(ref), _ckpts(mix)
    for k in a:
        assert_same_checkpoint(a[k], b[k])
    one = ref.networks[1]
    cfg = ref.config_of(one)
    assert cfg.layers[0].w == 0.5 and cfg.layers[1].w == 5.0
    t = train(cfg, ref.data["a"], seed=3, epochs=12, lr=0.01, dtype=torch.float64,
              progress=False, backend="fast")  # fmt: skip
    for k, v in t.checkpoint["model"].items():
        assert torch.equal(v, a[one.key]["model"][k]), k
    for k in ("F", "rec", "kl"):
        assert a[one.key]["history"][k] == t.checkpoint["history"][k], k
    assert_same_checkpoint(a[one.key], t.checkpoint)


def test_plan_groups_by_dataset_and_fills_every_cpu(files, tmp_path):
    sw = prepare(tmp_path, list(files), [0.1, 0.2, 0.3], [0, 1], 3, [TABLE])
    tasks = plan_tasks(sw, sw.networks, 4, 1)
    assert sorted(len(t) for t in tasks) == [3, 3, 3, 3]  # 6 per dataset, batches of <= 4
    assert all(len({s["dataset"] for s in t}) == 1 for t in tasks)
    tasks = plan_tasks(sw, sw.networks, 16, 5)
    assert len(tasks) == 5 and sum(map(len, tasks)) == 12
    with pytest.raises(SweepError, match="batch 0"):
        plan_tasks(sw, sw.networks, 0, 1)


# -- on a local Ray ------------------------------------------------------------------------


def test_cli_sweep_on_local_ray_writes_index_and_checkpoints(files, tmp_path, capsys):
    """The CI sweep: 2 datasets x 2 w x 1 seed on a local Ray with 2 CPUs, 20 epochs."""
    out = tmp_path / "sw"
    argv = ["sweep", "--data", str(files[0]), str(files[1]), "--w", "0.001,0.01",
            "--seeds", "4", "--epochs", "20", "--layers", LAYERS, "--out", str(out),
            "--cpus", "2", "--quiet", "--checkpoint-every", "7"]  # fmt: skip
    t0 = time.monotonic()
    assert main(argv) == 0
    print(f"sweep on local Ray: {time.monotonic() - t0:.1f} s", file=sys.stderr)
    assert "4/4 networks finished" in capsys.readouterr().out
    rows = read_index(out)
    assert [(r["dataset"], r["w"], r["seed"]) for r in rows] == [
        ("a", 0.001, 4), ("a", 0.01, 4), ("b", 0.001, 4), ("b", 0.01, 4)]  # fmt: skip
    import pyarrow.parquet as pq

    table = pq.read_table(out / "index.parquet").to_pylist()
    assert [r["F"] for r in table] == [r["F"] for r in rows]
    for r in rows:
        ck = load_checkpoint(r["checkpoint"])
        h = ck["history"]
        assert r["epochs"] == ck["epoch"] == len(h["F"]) == 20
        assert (r["F"], r["rec"], r["kl_1"], r["kl_2"]) == (
            h["F"][-1], h["rec"][-1], h["kl"][0][-1], h["kl"][1][-1])  # fmt: skip
        assert ck["config"]["layers"][0]["w"] == r["w"] and ck["seed"] == 4
        assert ck["data"]["recipe"]["which"] == r["dataset"]
        assert r["wall_s"] > 0
    # run again: everything is finished, nothing is retrained or rewritten
    mtimes = {p: p.stat().st_mtime_ns for p in out.rglob("*.pt")}
    assert main(argv) == 0
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*.pt")} == mtimes


@pytest.fixture(scope="module")
def long_files(tmp_path_factory):
    """A dataset whose epochs take long enough (~1 ms) for a task to be caught mid-run."""
    p = tmp_path_factory.mktemp("long") / "long.npz"
    save_sequences(p, _data(5, n_seq=4, primitives=8, steps=20), {})
    return p


def _long_sweep(path, out, epochs):
    return prepare(out, [path], [0.01, 0.1], [0], epochs, [TABLE], lr=0.01)


def test_a_worker_killed_mid_task_is_retried_and_resumes_from_its_checkpoint(long_files, tmp_path):
    epochs = 6000
    sw = _long_sweep(long_files, tmp_path / "sw", epochs)
    killed = []

    def kill_once(state):
        if killed or not state["pids"]:
            return
        ck = sw.out / sw.networks[0].checkpoint
        if ck.exists() and min(state["epochs"].values()) >= 600:
            pid = next(iter(state["pids"].values()))
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)

    res = run_sweep(sw, cpus=2, batch=16, checkpoint_every=200, on_progress=kill_once,
                    poll_s=0.1, report_s=0.1, progress=False)  # fmt: skip
    assert killed, "the task finished before it could be killed"
    assert res.finished == 2 and not res.interrupted
    got = _ckpts(sw)
    # two CPUs: one network per task; the killed task's network started again from its last
    # checkpoint (a multiple of 200 epochs), the other's ran through once
    starts = sorted((ck["sweep"]["starts"] for ck in got.values()), key=len)
    assert len(starts[0]) == 1 and len(starts[1]) == 2, starts
    assert starts[1][0] == 0 and starts[1][1] >= 200 and starts[1][1] % 200 == 0, starts
    # the restarted network equals its uninterrupted run, trained in a fresh process as the
    # sweep's workers train
    (key,) = [k for k, ck in got.items() if len(ck["sweep"]["starts"]) == 2]
    ref = _long_sweep(long_files, tmp_path / "ref", epochs)
    (specs,) = plan_tasks(ref, ref.networks, 16, 1)
    spawn = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(1, mp_context=spawn) as pool:
        pool.submit(train_batch, ref.out, [s for s in specs if s["key"] == key],
                    ref.data["long"], {}, epochs, 0.01).result(timeout=600)  # fmt: skip
    assert_same_checkpoint(load_checkpoint(ref.out / f"nets/{key}.pt"), got[key])


def test_ctrl_c_stops_the_sweep_with_every_network_checkpointed(long_files, tmp_path):
    out = tmp_path / "sw"
    argv = [sys.executable, "-m", "robotctl.cli", "sweep", "--data", str(long_files),
            "--w", "0.01,0.1", "--seeds", "0", "--epochs", "50000", "--layers", LAYERS,
            "--lr", "0.01", "--out", str(out), "--cpus", "2", "--batch", "1",
            "--checkpoint-every", "500", "--quiet"]  # fmt: skip
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    ray_dirs = set(Path(tempfile.gettempdir()).glob("robotctl-ray-*"))
    proc = subprocess.Popen(argv, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)  # fmt: skip
    try:
        # both tasks are training once their first periodic checkpoints are on disk
        cks = [out / "nets" / f"long__8-2-2_4-1-4__w{w}_s0.pt" for w in (0.01, 0.1)]
        deadline = time.monotonic() + 60
        while not all(p.exists() for p in cks) and proc.poll() is None:
            assert time.monotonic() < deadline, "no checkpoints after 60 s"
            time.sleep(0.2)
        os.killpg(proc.pid, signal.SIGINT)  # what a terminal's Ctrl-C does: the whole group
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, stderr
    assert "interrupted (every network checkpointed): 0/2" in stdout
    assert set(Path(tempfile.gettempdir()).glob("robotctl-ray-*")) <= ray_dirs  # Ray's removed
    sw = _long_sweep(long_files, out, 50000)
    for n in sw.networks:
        ck = load_checkpoint(out / n.checkpoint)
        assert 500 <= ck["epoch"] < 50000 and len(ck["history"]["F"]) == ck["epoch"]
        assert sw.done(n) is None


def test_the_first_sigint_or_sigterm_asks_for_a_stop_the_second_quits():
    from brain.sweep import _StopOnSigint

    for sig in (signal.SIGINT, signal.SIGTERM):
        old = signal.getsignal(sig)
        with _StopOnSigint() as stop:
            os.kill(os.getpid(), sig)
            time.sleep(0.05)  # the handler runs in the main thread between bytecodes
            assert stop.hit
            with pytest.raises(KeyboardInterrupt):
                os.kill(os.getpid(), sig)
                time.sleep(0.05)
        assert signal.getsignal(sig) is old


def test_a_second_driver_on_the_same_sweep_directory_is_refused(files, tmp_path):
    import fcntl

    sw = prepare(tmp_path, [files[0]], [0.01], [0], 3, [TABLE])
    with open(tmp_path / ".sweep.lock", "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)  # what a running sweep holds
        with pytest.raises(SweepError, match="another sweep is running on it"):
            run_sweep(sw, cpus=1, progress=False)
    assert not (tmp_path / "nets").exists()


def _procs_mentioning(text: str) -> list[int]:
    pids = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                if text.encode() in (p / "cmdline").read_bytes():
                    pids.append(int(p.name))
            except OSError:
                pass
    return pids


def test_cli_sweep_joins_a_running_ray_cluster_by_address(files, tmp_path):
    """A one-node cluster started as `ray start --head` would be on a cluster's head, with
    token authentication on (Ray's default); the sweep joins it with --address."""
    import shutil
    import socket

    ray_cli = Path(sys.executable).with_name("ray")
    if not ray_cli.exists():
        pytest.skip("no ray command beside this interpreter")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    temp = tempfile.mkdtemp(prefix="rayhead-")  # short: Ray's socket paths live under it
    env = {**os.environ, "PYTHONPATH": str(REPO), "RAY_AUTH_MODE": "token",
           "RAY_USAGE_STATS_ENABLED": "0"}  # fmt: skip
    head = subprocess.Popen(
        [str(ray_cli), "start", "--head", "--block", "--port", str(port), "--num-cpus", "2",
         "--include-dashboard", "false", "--disable-usage-stats", "--temp-dir", temp],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 60
        while True:
            assert head.poll() is None, "ray start --head exited"
            assert time.monotonic() < deadline, "the Ray head did not come up in 60 s"
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            time.sleep(0.3)
        out = tmp_path / "sw"
        argv = [sys.executable, "-m", "robotctl.cli", "sweep", "--data", str(files[0]),
                "--w", "0.01,0.1", "--epochs", "15", "--layers", LAYERS, "--out", str(out),
                "--address", f"127.0.0.1:{port}", "--quiet"]  # fmt: skip
        run = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=180)
        assert run.returncode == 0, run.stderr
        assert "2/2 networks finished" in run.stdout
        rows = read_index(out)
        assert [r["w"] for r in rows] == [0.01, 0.1] and {r["epochs"] for r in rows} == {15}
    finally:
        # SIGKILL: on SIGTERM the head drains for 30 s; its workers follow the raylet out
        os.killpg(head.pid, signal.SIGKILL)
        head.wait()
        deadline = time.monotonic() + 15
        while _procs_mentioning(temp) and time.monotonic() < deadline:
            time.sleep(0.5)
        for pid in _procs_mentioning(temp):  # started by this test: its own temp dir
            os.kill(pid, signal.SIGKILL)
        shutil.rmtree(temp, ignore_errors=True)


def test_a_failing_task_is_reported_by_name_and_the_others_finish(files, tmp_path):
    sw = prepare(tmp_path, [files[0]], [0.01, 0.1], [0], 10, [TABLE], lr=0.01)
    bad = tmp_path / sw.networks[0].checkpoint
    bad.parent.mkdir(parents=True)
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(SweepError) as e:
        run_sweep(sw, cpus=2, progress=False)
    msg = str(e.value)
    assert "1 of 2 tasks failed" in msg and f"{bad}: not a readable checkpoint" in msg
    assert bad.read_bytes() == b"not a checkpoint"  # left as it was
    rows = read_index(tmp_path)
    assert [r["w"] for r in rows] == [0.1] and rows[0]["epochs"] == 10


def test_a_local_ray_that_fails_to_start_is_a_clear_error_and_leaves_nothing(
    files, tmp_path, monkeypatch, capsys
):
    import ray

    def fail(**kw):
        assert Path(kw["_temp_dir"]).is_dir() and not kw["include_dashboard"]
        seen.append(kw["_temp_dir"])
        raise RuntimeError(message)

    seen = []
    monkeypatch.setattr(ray, "init", fail)
    monkeypatch.delenv("RAY_gcs_server_port_wait_time_s", raising=False)
    sw = prepare(tmp_path, [files[0]], [0.01], [0], 3, [TABLE])
    # refused outright: one attempt, Ray's first line and what to try
    message = "Failed to start GCS.\nmore lines of Ray's"
    with pytest.raises(SweepError, match="could not start a local Ray: Failed to start GCS.;") as e:
        run_sweep(sw, cpus=1, progress=False)
    assert "more lines" not in str(e.value) and "--address" in str(e.value)
    assert len(seen) == 1 and not Path(seen[0]).exists()
    # timed out (a loaded machine): tried once more, in a fresh temp dir, with a longer GCS wait
    seen.clear()
    message = "The current node timed out during startup. This could happen because..."
    with pytest.raises(SweepError, match=r"timed out during startup.* \(tried 2 times\)"):
        run_sweep(sw, cpus=1, progress=False)
    assert len(seen) == 2 and not any(Path(t).exists() for t in seen)
    assert os.environ["RAY_gcs_server_port_wait_time_s"] == "120"  # noqa: SIM112 - Ray spells it so
    # at the command line: one line, exit code 2, no traceback
    argv = ["sweep", "--data", str(files[0]), "--w", "0.01", "--seeds", "0", "--epochs", "3",
            "--layers", LAYERS, "--out", str(tmp_path), "--cpus", "1", "--quiet"]  # fmt: skip
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("robotctl sweep: error: could not start a local Ray")
    assert "Traceback" not in err[0]


_TRAIN_ONCE = """
import sys, numpy as np, torch
from brain.data import load_sequences
from brain.inference import SlidingWindowInference
from brain.model import LayerConfig, PVRNNConfig
from brain.train import train, with_meta_prior
X, _ = load_sequences(sys.argv[1])
table = (LayerConfig(8, 2, 2.0, 1.0), LayerConfig(4, 1, 4.0, 10.0))
cfg = with_meta_prior(PVRNNConfig(layers=table, n_x=X.shape[-1]), 0.1)
out = {}
for precision in ("float64", "float32"):
    t = train(cfg, X, seed=0, epochs=50, lr=0.01, dtype=torch.float64, progress=False,
              backend="fast", precision=precision)
    out.update({f"{precision}.{k}": v for k, v in t.checkpoint["model"].items()})
# and the window kernels of live inference (float32 iterations, float64 passes)
inf = SlidingWindowInference(t.model, window=8, iterations=20, horizon=3, backend="fast",
                             seed=0)
for x in X[0, :12]:
    r = inf.step(np.asarray(x))
out["inference.mu_q"] = torch.from_numpy(np.concatenate(r.mu_q, axis=-1))
out["inference.prediction"] = torch.from_numpy(r.prediction)
torch.save(out, sys.argv[2])
"""


def test_kernels_compiled_fresh_and_loaded_from_the_cache_compute_bit_for_bit(long_files, tmp_path):
    """A network resumed in another process (a retried Ray task, a resumed training run)
    continues bit-exactly only if that process's kernels compute what the first one's did.
    Two processes on one empty cache directory: the first compiles the kernels, the second
    loads them from the cache; both train the same network in both kernel modes and run the
    same inference steps. (They differed in the last bits while the kernels compiled with
    the `reassoc` fast-math flag: see brain/fast/kernels.py.)"""
    env = {**os.environ, "PYTHONPATH": str(REPO), "NUMBA_CACHE_DIR": str(tmp_path / "numba")}
    results = []
    for run in ("compiled", "cached"):
        out = tmp_path / f"{run}.pt"
        subprocess.run([sys.executable, "-c", _TRAIN_ONCE, str(long_files), str(out)], env=env,
                       check=True, timeout=600)  # fmt: skip
        results.append(torch.load(out))
    a, b = results
    assert a.keys() == b.keys() and len(a) > 4
    for k in a:
        assert torch.equal(a[k], b[k]), k
