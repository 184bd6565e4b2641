"""The brain's CLI end to end (synth -> train -> resume -> generate) and SIGINT during training."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from brain.checkpoint import load_checkpoint
from brain.data import load_sequences, save_sequences
from brain.errors import DataError
from brain.generate import load_generated
from robotctl.cli.main import main

REPO = Path(__file__).resolve().parents[2]
LAYERS = "6:2:2,4:1:4"


def _synth(tmp_path, n_seq=2, prims=2, steps=10) -> Path:
    out = tmp_path / "seqs.npz"
    argv = ["brain", "synth", "--out", str(out), "--n-seq", str(n_seq)]
    argv += ["--primitives", str(prims), "--steps-per-primitive", str(steps), "--pfsm", "A80B20C"]
    assert main(argv) == 0
    return out


def test_cli_synth_train_resume_generate(tmp_path, capsys):
    seqs = _synth(tmp_path)
    X, recipe = load_sequences(seqs)
    assert X.shape == (2, 20, 10) and recipe["pfsm"] == "A80B20C" and recipe["p_b"] == 0.8
    ck = tmp_path / "c.pt"
    base = ["train", "--data", str(seqs), "--w", "0.01", "--seed", "1", "--out", str(ck)]
    base += ["--layers", LAYERS, "--quiet", "--lr", "0.01"]
    assert main([*base, "--epochs", "6", "--checkpoint-every", "3"]) == 0
    assert main([*base, "--epochs", "9", "--resume", str(ck)]) == 0
    c = load_checkpoint(ck)
    assert c["epoch"] == 9 and len(c["history"]["F"]) == 9 and c["seed"] == 1
    assert [lc["w"] for lc in c["config"]["layers"]] == pytest.approx([0.01, 0.1])
    assert c["data"]["recipe"]["file"] == str(seqs)
    gen = tmp_path / "g.npz"
    argv = ["generate", "--ckpt", str(ck), "--sequence", "1", "--runs", "2", "--steps", "15"]
    assert main([*argv, "--seed", "4", "--out", str(gen)]) == 0
    G, rec = load_generated(gen)
    assert G.shape == (2, 15, 10) and rec["sequence"] == 1 and rec["seed"] == 4
    assert main(["brain", "info", "--ckpt", str(ck)]) == 0
    assert "epoch 9" in capsys.readouterr().out


def test_cli_reports_bad_input_as_one_line_errors(tmp_path, capsys):
    assert main(["brain", "synth", "--out", str(tmp_path / "x.npz"), "--pfsm", "A20B70C"]) == 2
    assert "P-FSM spec 'A20B70C': the percentages after A must add up to 100" in (
        capsys.readouterr().err
    )
    args = ["train", "--data", str(tmp_path / "none.npz"), "--w", "1", "--out", "c.pt"]
    assert main(args) == 2
    assert "no such sequences file" in capsys.readouterr().err
    assert main([*args[:2], str(_synth(tmp_path)), *args[3:], "--layers", "6:2"]) == 2
    assert "expected d:z:tau" in capsys.readouterr().err


def test_training_bar_only_on_a_terminal_unless_asked(tmp_path, capsys):
    seqs = _synth(tmp_path)
    base = ["train", "--data", str(seqs), "--w", "0.01", "--out", str(tmp_path / "c.pt")]
    base += ["--layers", LAYERS, "--epochs", "7"]
    assert main(base) == 0  # capsys's stderr is not a terminal: no bar
    assert capsys.readouterr().err == ""
    assert main([*base, "--epochs", "12", "--resume", str(tmp_path / "c.pt"), "--progress"]) == 0
    err = capsys.readouterr().err
    last = err.replace("\r", "\n").strip().splitlines()[-1]  # the bar as it was left
    assert last.startswith("train: 100%") and " 12/12 " in last, err
    assert "per seq: F " in last and "kl [" in last, err
    assert main([*base, "--quiet", "--epochs", "13", "--resume", str(tmp_path / "c.pt")]) == 0
    assert capsys.readouterr().err == ""
    with pytest.raises(SystemExit):  # one or the other
        main([*base, "--quiet", "--progress"])
    assert "not allowed with argument --quiet" in capsys.readouterr().err


def test_sequences_file_checks(tmp_path):
    bad = np.zeros((2, 5, 10))
    bad[1, 4, 3] = np.nan
    with pytest.raises(DataError, match="sequence 1, step 4, dim 3"):
        save_sequences(tmp_path / "bad.npz", bad, {})
    np.savez(tmp_path / "other.npz", foo=np.zeros(3))
    with pytest.raises(DataError, match="no 'sequences' array"):
        load_sequences(tmp_path / "other.npz")
    (tmp_path / "junk.npz").write_text("junk")
    with pytest.raises(DataError, match="not a readable .npz"):
        load_sequences(tmp_path / "junk.npz")
    save_sequences(tmp_path / "ok.npz", np.zeros((1, 3, 9)), {"a": 1})
    with pytest.raises(DataError, match="width 9 per step, the model expects 10"):
        load_sequences(tmp_path / "ok.npz", n_x=10)


@pytest.fixture
def proc_guard():
    procs: list[subprocess.Popen] = []
    yield procs
    for p in procs:  # end what the test started, even when it failed
        if p.poll() is None:
            p.kill()
            p.wait(timeout=30)


def test_sigint_during_training_leaves_a_valid_checkpoint(tmp_path, proc_guard):
    seqs = _synth(tmp_path, n_seq=2, prims=2, steps=10)
    ck = tmp_path / "c.pt"
    cmd = [sys.executable, "-m", "robotctl.cli", "train", "--data", str(seqs), "--w", "0.01"]
    cmd += ["--epochs", "10000000", "--out", str(ck), "--layers", LAYERS]
    cmd += ["--checkpoint-every", "0", "--threads", "1", "--progress"]  # bar into the pipe
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    p = subprocess.Popen(cmd, stderr=subprocess.PIPE, stdout=subprocess.PIPE, env=env, cwd=REPO)
    proc_guard.append(p)
    seen = threading.Event()
    err = bytearray()

    def reader():
        while chunk := p.stderr.read1(4096):
            err.extend(chunk)
            if b" epochs/s, per seq: F " in err:  # an epoch done, as the bar shows it
                seen.set()

    threading.Thread(target=reader, daemon=True).start()
    assert seen.wait(timeout=120), f"no progress bar: {err.decode(errors='replace')}"
    time.sleep(0.3)  # a few more epochs
    p.send_signal(signal.SIGINT)
    out, _ = p.communicate(timeout=120)
    assert p.returncode == 130, err.decode(errors="replace")
    assert b"interrupted: epoch" in out
    c = load_checkpoint(ck)
    assert 1 <= c["epoch"] < 10_000_000 and len(c["history"]["F"]) == c["epoch"]
    assert c["optimizer"] is not None
    assert [f.name for f in tmp_path.iterdir() if f.name.startswith(".")] == []  # no temp file
    # and it resumes
    more = ["train", "--data", str(seqs), "--w", "0.01", "--out", str(ck), "--resume", str(ck)]
    assert main([*more, "--layers", LAYERS, "--epochs", str(c["epoch"] + 2), "--quiet"]) == 0
    assert load_checkpoint(ck)["epoch"] == c["epoch"] + 2
