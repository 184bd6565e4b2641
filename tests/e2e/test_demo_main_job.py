"""The main job, `robotctl demo`, end to end on the simulated bus (short settings): record,
two P-FSM datasets, two brains, prior generation, a live dyad and its report."""

import json
import subprocess
import sys

import numpy as np
import pytest

from brain.brain import load_brain_model
from brain.steplog import read_step_log
from robotctl.control.events import EventKind
from robotctl.control.runlog import read_run_log
from robotctl.robot.config import load_robot_config
from robotctl.robot.kinematics import mirrored_partner_view, partner_view

DYAD_S = 6.0


@pytest.mark.timeout(900)
def test_demo_runs_end_to_end(tmp_path):
    out = tmp_path / "demo"
    cmd = [sys.executable, "-m", "robotctl.cli.demo", "--out", str(out), "--episodes", "1",
           "--epochs", "20", "--w1", "0.01", "--w2", "2.0", "--dyad-duration", str(DYAD_S),
           "--dyad-iterations", "40"]  # fmt: skip
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=850)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    assert "demo done" in p.stdout

    # What each stage leaves behind.
    info = json.loads((out / "demos" / "meta" / "info.json").read_text())
    assert info["total_episodes"] == 3 and info["codebase_version"] == "v3.0"
    for name, pfsm, w in (("r1", "A20B80C", 0.01), ("r2", "A80B20C", 2.0)):
        with np.load(out / f"seqs_{name}.npz") as f:
            assert f["sequences"].shape == (20, 400, 10)
            assert np.isfinite(f["sequences"]).all()
            assert json.loads(str(f["recipe"]))["pfsm"] == pfsm
        model, _, ckpt = load_brain_model(out / f"{name}.ckpt")
        assert ckpt["epoch"] == 20
        assert [lc.w for lc in model.config.layers][0] == pytest.approx(w)
        with np.load(out / f"generated_{name}.npz") as f:
            assert f["X"].shape[0] == 3

    # The dyad: R1 on OP2 #1, R2 on OP2 #2, each watching the other, for the whole duration.
    dyad = out / "dyad"
    summary = json.loads((dyad / "summary.json").read_text())
    assert summary["outcome"] == "completed"
    manifest = json.loads((dyad / "manifest.json").read_text())
    robots = {r["name"]: r for r in manifest["robots"]}
    assert robots["op2_1"]["checkpoint"].endswith("r1.ckpt")
    assert robots["op2_2"]["checkpoint"].endswith("r2.ckpt")
    assert robots["op2_1"]["partner"] == "op2_2" and robots["op2_2"]["partner"] == "op2_1"
    servo = {n: read_run_log(dyad / r["servo_log"]) for n, r in robots.items()}
    t0 = manifest["t0"]
    for name, r in robots.items():
        cfg = load_robot_config(name)
        log = servo[name]
        trips = [e.text for e in log.events if e.kind.ends_control]
        assert not trips, f"{name}: {trips}"
        assert any(e.kind == EventKind.TRACKING for e in log.events)
        assert log["t"][-1] - t0 > 0.8 * DYAD_S  # the run lasted, it did not end early

        # Every command went through the controller's limits.
        lo = np.array([j.min for j in cfg.joints])
        hi = np.array([j.max for j in cfg.joints])
        sent = log["sent"][np.isfinite(log["sent"]).all(axis=1)]
        assert len(sent) > 100
        assert (sent >= lo - 1e-3).all() and (sent <= hi + 1e-3).all()

        # The brain stepped, published, and saw its partner through the training map: the
        # observation of step k is mirrored_partner_view of the partner's joints measured in
        # the servo cycle it was stamped with (and the plain view would not match it).
        brain, meta = read_step_log(dyad / r["brain_log"])
        assert meta["t0"] == t0
        steps = brain.column("step").to_numpy()
        assert brain.num_rows >= 0.5 * DYAD_S * manifest["brain_hz"], brain.num_rows
        assert (np.diff(steps) > 0).all()
        # Every intention was delivered while the controller ran (a step in flight when it
        # stopped finds its socket gone).
        running = brain.column("t_published").to_numpy() < log["t"][-1]
        assert brain.column("published").to_numpy()[running].all()
        partner = servo[r["partner"]]
        pcfg = load_robot_config(r["partner"])
        t_obs = brain.column("t_obs").to_numpy()
        rows = np.minimum(np.searchsorted(partner["t"], t_obs), len(partner) - 1)
        assert (partner["t"][rows] == t_obs).all()  # stamped with a servo cycle's own time
        seen = np.asarray(brain.column("observation").to_pylist())
        q = partner["measured"][rows]
        np.testing.assert_allclose(seen, mirrored_partner_view(q, pcfg.geometry), atol=1e-12)
        assert not np.allclose(seen, partner_view(q, pcfg.geometry), atol=1e-3)

    # The report: its table names both robots, and its figures are PNGs.
    report = (dyad / "report.md").read_text()
    assert "| op2_1 |" in report and "| op2_2 |" in report
    for fig in ("joints", "xex", "kl", "latency"):
        assert (dyad / f"{fig}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("existing", ["demos", "dyad"])
def test_demo_refuses_existing_outputs(tmp_path, existing):
    (tmp_path / existing).mkdir()
    p = subprocess.run(
        [sys.executable, "-m", "robotctl.cli.demo", "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert p.returncode == 2
    assert "exists: choose another --out" in p.stderr
    assert sorted(x.name for x in tmp_path.iterdir()) == [existing]  # nothing was made
