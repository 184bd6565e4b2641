"""The main job, `robotctl demo`, end to end on the simulated bus (short settings)."""

import json
import subprocess
import sys

import numpy as np
import pytest

from robotctl.control.runlog import read_run_log
from robotctl.robot.config import load_robot_config


@pytest.mark.timeout(900)
def test_demo_runs_end_to_end(tmp_path):
    out = tmp_path / "demo"
    cmd = [sys.executable, "-m", "robotctl.cli.demo", "--out", str(out), "--episodes", "1",
           "--epochs", "20", "--play-steps", "20"]  # fmt: skip
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=850)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    assert "demo done" in p.stdout

    # What each stage leaves behind.
    info = json.loads((out / "demos" / "meta" / "info.json").read_text())
    assert info["total_episodes"] == 3 and info["codebase_version"] == "v3.0"
    with np.load(out / "seqs_r1.npz") as f:
        assert f["sequences"].shape == (20, 400, 10)
        assert np.isfinite(f["sequences"]).all()
    assert (out / "r1.ckpt").stat().st_size > 0
    with np.load(out / "generated.npz") as f:
        assert f["X"].shape[0] == 3

    # The played intention went through the controller's limits.
    cfg = load_robot_config("op2_1")
    log = read_run_log(out / "play_runlog" / "op2_1.parquet")
    lo = np.array([j.min for j in cfg.joints])
    hi = np.array([j.max for j in cfg.joints])
    sent = log["sent"]
    assert len(sent) > 50
    assert (sent >= lo - 1e-3).all() and (sent <= hi + 1e-3).all()


def test_demo_refuses_existing_dataset(tmp_path):
    (tmp_path / "demos").mkdir()
    p = subprocess.run(
        [sys.executable, "-m", "robotctl.cli.demo", "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert p.returncode == 2
    assert "exists: choose another --out" in p.stderr
