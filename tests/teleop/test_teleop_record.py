"""Recording on the simulator with the scripted operator, and kill -9 of a real recorder."""

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hil_sim.operator import ScriptedOperator
from robotctl.cli.main import main
from robotctl.cli.simrecord import record_with_scripted_operator
from robotctl.control.safety import SafetySettings
from robotctl.robot.config import JOINT_NAMES, load_robot_config
from teleop.brainview import dataset_views
from teleop.compose import compose_dataset
from teleop.dataset import Dataset
from teleop.journal import read_journal
from teleop.recorder import RecordSettings
from teleop.schema import RECORD_SIZE
from teleop.session import recover

ROOT = Path(__file__).resolve().parents[2]
J = {n: i for i, n in enumerate(JOINT_NAMES)}


def test_teleop_record_on_sim(tmp_path):
    """What `teleop record --sim` runs: its own simulator, the scripted operator, A, B, C."""
    robot, master = load_robot_config("op2_1"), load_robot_config("master")
    root = tmp_path / "ds"
    # A generous bus watchdog and status timeout: on a loaded CI machine the simulator (its
    # own process) may be scheduled late for a moment.
    settings = RecordSettings(safety=SafetySettings(bus_timeout_s=1.0), bus_margin_s=0.02)
    seen = []
    outs = record_with_scripted_operator(
        str(root), robot, master, "ABC", 1, seed=5, settings=settings, report=seen.append
    )
    assert [o.action for o in outs] == ["committed"] * 3
    assert "follows the master" in seen[0] and outs[0] in seen
    ds = Dataset.open(root)
    assert [e.label for e in ds.episodes] == ["A", "B", "C"]
    lo = np.array([j.min for j in robot.joints])
    hi = np.array([j.max for j in robot.joints])
    vmax = np.array([j.max_velocity for j in robot.joints])
    ranges = {}
    for e in ds.episodes:
        ep = ds.read_episode(e.index)
        assert e.length == len(ep["index"]) and e.duration_s > 1.9
        q, m, a = ep["observation.state"], ep["observation.master"], ep["action"]
        ok = ~np.isnan(a).any(1)
        assert ok.mean() > 0.5
        # every command passed the controller's clamp: inside limits, slew-limited
        eps = 2 * np.pi / 4096
        assert (a[ok] >= lo - eps).all() and (a[ok] <= hi + eps).all()
        steps = np.abs(np.diff(a[ok], axis=0))
        assert (
            steps <= vmax * 2 / robot.rate_hz * np.diff(np.flatnonzero(ok))[:, None] + eps
        ).all()
        # the OP2 followed the master: every joint the operator moved is tracked (allowing
        # for the servo's lag behind the master, up to 0.4 s)
        moved = np.ptp(m, axis=0) > np.radians(15)
        for j in np.flatnonzero(moved):
            best = max(np.corrcoef(q[lag:, j], m[: len(m) - lag, j])[0, 1] for lag in range(50))
            assert best > 0.8, (e.label, JOINT_NAMES[j], best)
        ranges[e.label] = np.degrees(np.ptp(q, axis=0))
    # the primitives are distinct: A raises both arms forward, B the right arm sideways,
    # C the left arm sideways
    assert ranges["A"][J["r_shoulder_pitch"]] > 30 and ranges["A"][J["l_shoulder_pitch"]] > 30
    assert ranges["B"][J["r_shoulder_roll"]] > 30 and ranges["B"][J["l_shoulder_roll"]] < 10
    assert ranges["C"][J["l_shoulder_roll"]] > 30 and ranges["C"][J["r_shoulder_roll"]] < 25
    views, labels = dataset_views(ds)
    assert views.shape == (3, 40, 10) and labels == ["A", "B", "C"]
    X, recipe = compose_dataset(ds, "A20B80C", 400, 4, 0, tmp_path / "s.npz")
    assert X.shape == (4, 400, 10) and recipe["dataset_episodes"] == 3


def test_teleop_record_cli_progress_bar(tmp_path, capsys):
    """`teleop record --sim`: a bar per episode (frames journaled, frame rate) on stderr when
    asked; none by default when stderr is not a terminal (capsys's is not)."""
    args = ["teleop", "record", "--sim", "--master", "master", "--robot", "op2_1",
            "--duration", "2.5", "--bus-margin-ms", "20", "--bus-timeout", "1"]  # fmt: skip
    assert main([*args, "--label", "A,B", "--dataset", str(tmp_path / "shown"), "--progress"]) == 0
    out, err = capsys.readouterr()
    assert [line.split(":")[0] for line in out.splitlines() if line.startswith("episode")] == [
        "episode 0 (A)",
        "episode 1 (B)",
    ]
    # one bar per episode, each left on its own line ("\r" redraws it in place)
    bars = [b.split("\r")[-1] for b in err.split("\n") if "recording" in b]
    assert len(bars) == 2, err
    eps = Dataset.open(tmp_path / "shown").episodes
    for bar, ep in zip(bars, eps, strict=True):
        m = re.fullmatch(r"  recording: (\d+) frames journaled, ([\d.]+) s, (\d+) frames/s", bar)
        assert m, bar
        frames, t, rate = int(m[1]), float(m[2]), int(m[3])
        # the last update comes up to 0.1 s before the end, and the journal writer batches
        assert 0 <= ep.length - frames <= 40, (bar, ep.length)
        assert 2.2 < t < 2.6 and abs(rate - frames / t) < 10, bar
    assert main([*args, "--label", "C", "--dataset", str(tmp_path / "quiet")]) == 0
    assert "recording" not in capsys.readouterr().err


def _children(pid: int) -> list[int]:
    try:
        with open(f"/proc/{pid}/task/{pid}/children") as f:
            return [int(x) for x in f.read().split()]
    except OSError:
        return []


def start_recorder(sim, root: Path, label: str, duration: str | None = "30") -> subprocess.Popen:
    ports = ["--robot-port", sim.ports["op2_1"], "--master-port", sim.ports["master"]]
    cmd = [sys.executable, "-m", "robotctl.cli", "teleop", "record", "--master", "master",
           "--robot", "op2_1", *ports, "--dataset", str(root), "--label", label,
           "--bus-margin-ms", "20", "--bus-timeout", "1"]  # fmt: skip
    if duration is not None:
        cmd += ["--duration", duration]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.Popen(
        cmd, env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE
    )


def wait_journal(proc, op, journal: Path, label: str, frames: int) -> None:
    """Wait until the recorder journals `frames` frames; the operator starts with the journal."""
    deadline = time.monotonic() + 60
    started = False
    while time.monotonic() < deadline and proc.poll() is None:
        if journal.exists():
            if not started:
                op.perform(label)
                started = True
            raw = journal.read_bytes()
            if (
                len(raw) > 16
                and len(raw) - 16 - int.from_bytes(raw[8:12], "little") >= frames * RECORD_SIZE
            ):
                return
        time.sleep(0.05)
    out = proc.communicate(timeout=30)[1].decode() if proc.poll() is not None else ""
    raise AssertionError(f"recorder did not journal {frames} frames: {out[-2000:]}")


def test_teleop_kill9_recorder_then_recover(sim_realtime, tmp_path):
    sim = sim_realtime
    root = tmp_path / "ds"
    op = ScriptedOperator(sim, seed=9)
    op.go_home(0.3)
    proc = start_recorder(sim, root, "B")
    journal = root / "journal" / "episode-000000.journal"
    try:
        wait_journal(proc, op, journal, "B", 300)  # ~2.4 s of frames
        kids = _children(proc.pid)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
        for k in kids:  # nothing of the recorder may outlive it
            if os.path.exists(f"/proc/{k}"):
                os.kill(k, signal.SIGKILL)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        op.stop()
    assert proc.returncode == -signal.SIGKILL
    ds = Dataset.open(root)
    assert len(ds.episodes) == 0 and ds.pending_journals() == [journal]
    header, recs, dropped = read_journal(journal)
    assert header["label"] == "B" and header["robot_config"]["name"] == "op2_1"
    assert len(recs) >= 300 and dropped < RECORD_SIZE
    (out,) = recover(root)
    assert out.action == "committed" and out.frames_journaled == len(recs)
    ds = Dataset.open(root)
    (e,) = ds.episodes
    assert e.recovered and e.label == "B" and e.length == len(recs)  # nothing lost
    ep = ds.read_episode(0)
    np.testing.assert_array_equal(ep["observation.state"], recs["state"])
    np.testing.assert_array_equal(ep["action"], recs["action"])
    # a second recover has nothing to do
    assert recover(root) == []
    with pytest.raises(Exception, match="no dataset"):
        recover(tmp_path / "elsewhere")


def test_teleop_sigterm_turns_torque_off(sim_realtime, tmp_path):
    sim = sim_realtime
    root = tmp_path / "ds"
    op = ScriptedOperator(sim, seed=2)
    op.go_home(0.3)
    proc = start_recorder(sim, root, "A")
    try:
        wait_journal(proc, op, root / "journal" / "episode-000000.journal", "A", 300)
        os.kill(proc.pid, signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        op.stop()
    assert proc.returncode == 2
    err = err.decode()
    assert "SIGTERM -> torque off" in err and "teleop recover" in err, err[-2000:]
    state = sim.servo_state("op2_1")
    assert not any(s["torque_on"] for s in state.values())
    (out,) = recover(root)
    assert out.action == "committed" and out.episode.label == "A"


def test_teleop_enter_starts_and_stops_an_episode(sim_realtime, tmp_path):
    sim = sim_realtime
    root = tmp_path / "ds"
    op = ScriptedOperator(sim, seed=4)
    op.go_home(0.3)
    proc = start_recorder(sim, root, "C", duration=None)
    journal = root / "journal" / "episode-000000.journal"
    try:
        for line in proc.stdout:  # wait for the prompt
            if b"press Enter to start" in line:
                break
        time.sleep(0.5)
        assert not journal.exists()  # nothing is recorded before Enter
        proc.stdin.write(b"\n")  # a false start: stopped after 0.5 s, refused as too short
        proc.stdin.flush()
        time.sleep(0.5)
        proc.stdin.write(b"\n")
        proc.stdin.flush()
        for line in proc.stdout:  # asked again
            if b"press Enter to start" in line:
                break
        assert not journal.exists()
        proc.stdin.write(b"\n")
        proc.stdin.flush()
        wait_journal(proc, op, journal, "C", 300)
        proc.stdin.write(b"\n")
        proc.stdin.flush()
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        op.stop()
    assert proc.returncode == 0, err.decode()[-2000:]
    assert b"too short" in err and b"discarded, nothing else touched" in err
    assert b"episode 0 (C)" in out and b"committed" in out
    ds = Dataset.open(root)
    assert [e.label for e in ds.episodes] == ["C"] and ds.episodes[0].length >= 300
    assert not ds.pending_journals()
