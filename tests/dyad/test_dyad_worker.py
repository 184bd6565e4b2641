"""The brain worker process (python -m brain.worker), driven as the dyad drives it: JSON lines
on stdin/stdout, observations in on its socket, trajectories out to a buffer socket (here
the test's own, standing in for the controller's)."""

from __future__ import annotations

import json
import queue
import shutil
import socket
import subprocess
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from brain.brain import Brain
from brain.settings import BrainSettings, settings_argv
from brain.steplog import read_step_log
from robotctl.buffer import ipc
from robotctl.buffer.observations import ObservationSender
from robotctl.procs import python_module

SETTINGS = BrainSettings(window=4, iterations=3, horizon=5, seed=3)
READY_S = 120.0  # import, load and warm (a first run after an edit compiles the kernels)


class Worker:
    def __init__(self, ckpt, d: Path, settings: BrainSettings = SETTINGS, reader: bool = True):
        self.obs, self.log = d / "w.obs", d / "w.brain.parquet"
        self.stderr = d / "stderr.txt"
        self.buffer = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.buffer.bind(str(d / "w.sock"))
        self.buffer.settimeout(10.0)
        with open(self.stderr, "w") as err:
            self.proc = python_module(
                "brain.worker", "--ckpt", str(ckpt), "--robot", "op2_1", "--obs-socket",
                str(self.obs), "--buffer-socket", str(d / "w.sock"), "--log", str(self.log),
                *settings_argv(settings), stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                stderr=err, text=True,
            )  # fmt: skip
        self.lines: queue.Queue = queue.Queue()
        if reader:
            threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.proc.stdout:
            self.lines.put(json.loads(line))
        self.lines.put(None)

    def next(self, timeout: float = 20.0) -> dict | None:
        return self.lines.get(timeout=timeout)

    def trajectory(self):
        t, q, _ = ipc.decode(self.buffer.recv(ipc.MAX_MSG_BYTES), 6)
        return t, q

    def close(self):
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(10)
        self.buffer.close()


@pytest.fixture
def private_dir():
    d = Path(tempfile.mkdtemp(prefix="worker-"))  # 0700, short (Unix socket path limit)
    yield d
    shutil.rmtree(d, ignore_errors=True)


def obs(k: int) -> np.ndarray:
    return np.array([0.1, 0.3, -0.1, 0.3]) + 0.02 * np.sin(0.7 * k + np.arange(4))


def test_worker_steps_publishes_stamped_intentions_and_logs(dyad_checkpoints, private_dir):
    ckpt = dyad_checkpoints[0]
    w = Worker(ckpt, private_dir)
    try:
        ready = w.next(READY_S)
        assert ready["event"] == "ready" and ready["pid"] == w.proc.pid
        reference = Brain(ckpt, SETTINGS)
        np.testing.assert_allclose(ready["first_posture"], reference.first_posture(), atol=1e-12)
        t0 = time.monotonic()
        w.proc.stdin.write(json.dumps({"t0": t0}) + "\n")
        w.proc.stdin.flush()
        tx = ObservationSender(w.obs)
        # one observation per step, then a late duplicate of step 1 alone (stale: no step),
        # then step 3
        for k, sends in ((0, [0]), (1, [1]), (2, [2]), (None, [1]), (3, [3])):
            for j in sends:
                assert tx.send(j, time.monotonic(), obs(j))  # "measured" now
            if k is None:
                # no event tells when it was drained: give the idle worker (waiting on its
                # socket) ample time to take it alone, before step 3 arrives
                time.sleep(1.0)
                continue
            ev = w.next()
            assert ev["event"] == "step" and ev["step"] == k and ev["consumed"] == 1, ev
            assert ev["published"] and ev["latency_s"] > 0
            times, q = w.trajectory()
            # the intention's points are for steps k+1 .. k+H, at t0 + step / brain_hz
            np.testing.assert_allclose(times, t0 + np.arange(k + 1, k + 6) / 10.0, rtol=0,
                                       atol=1e-9)  # fmt: skip
            # the same brain, stepped here with the same seed, intends the same
            np.testing.assert_allclose(q, reference.step([(k, obs(k))]).intention, atol=1e-9)
        w.proc.stdin.close()  # the parent is gone: the worker stops cleanly
        ev = w.next()
        assert ev["event"] == "stopped", ev
        assert w.proc.wait(20) == 0
        assert ev["steps"] == 4 and ev["merged_steps"] == 0
        assert ev["stale"] == 1, ev  # the duplicate, counted once
        assert ev["rejected_obs"] == 0 and ev["publish_failed"] == 0
        table, meta = read_step_log(w.log)
        assert table.column("step").to_pylist() == [0, 1, 2, 3]
        assert meta["t0"] == t0 and meta["settings"] == SETTINGS.to_dict()
        assert meta["summary"]["stale"] == 1 and not meta.get("recovered")
        assert table.column("published").to_pylist() == [True] * 4
        tx.close()
    finally:
        w.close()


def test_worker_with_a_bad_checkpoint_says_so_and_exits_2(bad_checkpoints, private_dir):
    w = Worker(bad_checkpoints["n_x 6"], private_dir)
    try:
        ev = w.next(READY_S)
        assert ev["event"] == "error", ev
        assert str(bad_checkpoints["n_x 6"]) in ev["message"] and "n_x = 6" in ev["message"]
        assert w.proc.wait(20) == 2
        assert not w.obs.exists() and not w.log.exists()
    finally:
        w.close()


def test_worker_whose_parent_is_gone_stops_cleanly(dyad_checkpoints, private_dir):
    """The dyad killed (SIGKILL): the worker's stdin closes and nobody reads its stdout. It
    stops at its next idle check, closes its log, and exits 0 without a traceback."""
    w = Worker(dyad_checkpoints[1], private_dir, reader=False)
    try:
        assert json.loads(w.proc.stdout.readline())["event"] == "ready"
        t0 = time.monotonic()
        w.proc.stdin.write(json.dumps({"t0": t0}) + "\n")
        w.proc.stdin.flush()
        tx = ObservationSender(w.obs)
        assert tx.send(0, time.monotonic(), obs(0))
        assert json.loads(w.proc.stdout.readline())["event"] == "step"
        w.proc.stdout.close()  # the parent's ends of both pipes go with it
        w.proc.stdin.close()
        assert w.proc.wait(30) == 0
        assert "Traceback" not in w.stderr.read_text(), w.stderr.read_text()
        table, meta = read_step_log(w.log)
        assert table.column("step").to_pylist() == [0] and not meta.get("recovered")
        assert meta["summary"]["steps"] == 1
        tx.close()
    finally:
        w.close()
