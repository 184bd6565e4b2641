"""robotctl.fileio: atomic, fsync'd replacement of a file, and its users keeping the old file
when a write fails half way."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from robotctl import fileio
from robotctl.fileio import TEMP_SUFFIX, atomic_path, atomic_write_bytes, atomic_write_text

REPO = Path(__file__).resolve().parents[2]


def listing(d: Path) -> list[str]:
    return sorted(p.name for p in d.iterdir())


def test_write_creates_replaces_and_leaves_nothing_else(tmp_path):
    target = tmp_path / "sub" / "dir" / "f.json"
    assert atomic_write_bytes(target, b"one") == target  # parents are created
    assert target.read_bytes() == b"one"
    atomic_write_text(target, "zwei \u00e4")
    assert target.read_text(encoding="utf-8") == "zwei \u00e4"
    assert listing(target.parent) == ["f.json"]
    with atomic_path(target) as tmp:
        assert tmp.parent == target.parent and tmp.name.startswith(".f.json.")
        assert tmp.name.endswith(TEMP_SUFFIX) and not tmp.exists()
        tmp.write_bytes(b"three")
        assert target.read_bytes() == b"zwei \xc3\xa4"  # replaced only on a clean exit
    assert target.read_bytes() == b"three" and listing(target.parent) == ["f.json"]


def test_temporary_names_are_unique(tmp_path):
    names = {fileio.temp_path_for(tmp_path / "x.npz") for _ in range(100)}
    assert len(names) == 100
    assert all(n.name.startswith(".x.npz.") and n.suffix == TEMP_SUFFIX for n in names)


@pytest.mark.parametrize("exc", [RuntimeError("disk on fire"), KeyboardInterrupt()])
def test_failure_mid_write_keeps_the_old_file_and_no_temp(tmp_path, exc):
    target = tmp_path / "data.parquet"
    target.write_bytes(b"old")
    with pytest.raises(type(exc)), atomic_path(target) as tmp:
        with open(tmp, "wb") as f:
            f.write(b"half of the new")
        raise exc
    assert target.read_bytes() == b"old"
    assert listing(tmp_path) == ["data.parquet"]


def test_bad_data_keeps_the_old_file(tmp_path):
    target = tmp_path / "f.bin"
    target.write_bytes(b"old")
    with pytest.raises(TypeError):
        atomic_write_bytes(target, "not bytes")
    assert target.read_bytes() == b"old" and listing(tmp_path) == ["f.bin"]


def test_a_writer_that_writes_nothing_is_an_error(tmp_path):
    target = tmp_path / "f.bin"
    target.write_bytes(b"old")
    no_file = pytest.raises(FileNotFoundError, match=r"f\.bin: the writer left no file")
    with no_file, atomic_path(target):
        pass
    assert target.read_bytes() == b"old" and listing(tmp_path) == ["f.bin"]


def test_a_failed_rename_removes_the_temp(tmp_path):
    target = tmp_path / "taken"
    target.mkdir()
    (target / "inside").write_text("x")
    with pytest.raises(OSError):
        atomic_write_bytes(target, b"new")
    assert listing(tmp_path) == ["taken"] and listing(target) == ["inside"]


def test_file_then_directory_are_fsynced(tmp_path, monkeypatch):
    """The data is on disk before the rename, and the rename before returning."""
    events = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        events.append(("fsync", os.readlink(f"/proc/self/fd/{fd}")))
        real_fsync(fd)

    def replace(src, dst):
        events.append(("replace", str(dst)))
        real_replace(src, dst)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    target = tmp_path / "f.bin"
    atomic_write_bytes(target, b"x")
    kinds = [k for k, _ in events]
    assert kinds == ["fsync", "replace", "fsync"], events
    assert Path(events[0][1]).parent == tmp_path and events[0][1].endswith(TEMP_SUFFIX)
    assert events[1][1] == str(target) and events[2][1] == str(tmp_path)


def test_kill_9_mid_write_leaves_the_old_file(tmp_path):
    """A writer killed half way leaves the old file; its hidden temp does not end in the
    target's suffix, so a scan for '*.parquet' does not take it for data."""
    target = tmp_path / "part.parquet"
    target.write_bytes(b"old")
    code = textwrap.dedent(
        f"""
        import sys, time
        from robotctl.fileio import atomic_path
        with atomic_path({str(target)!r}) as tmp:
            with open(tmp, "wb") as f:
                f.write(b"half")
                f.flush()
                print("writing", flush=True)
                time.sleep(60)
        """
    )
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, env=env)
    try:
        assert p.stdout.readline() == b"writing\n"
        os.kill(p.pid, signal.SIGKILL)
        p.wait(timeout=10)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert target.read_bytes() == b"old"
    assert sorted(tmp_path.glob("*.parquet")) == [target]
    left = [n for n in listing(tmp_path) if n != target.name]
    assert len(left) == 1 and left[0].startswith(".part.parquet.") and left[0].endswith(".tmp")


# ---- the users: a write that fails half way keeps what was there ----------------------------


def test_save_sequences_failing_keeps_the_old_file(tmp_path):
    from brain.data import load_sequences, save_sequences

    out = tmp_path / "seqs.npz"
    save_sequences(out, np.ones((1, 3, 10)), {"n": 1})
    with pytest.raises(TypeError):  # a recipe JSON cannot hold, found mid-write
        save_sequences(out, np.zeros((2, 3, 10)), {"n": object()})
    X, recipe = load_sequences(out)
    assert X.shape == (1, 3, 10) and recipe == {"n": 1}
    assert listing(tmp_path) == ["seqs.npz"]


def test_save_checkpoint_failing_keeps_the_old_file(tmp_path):
    import torch

    from brain.checkpoint import save_checkpoint

    out = tmp_path / "c.pt"
    save_checkpoint(out, {"epoch": 1})
    with pytest.raises(Exception):  # noqa: B017 - torch raises pickling errors of its own kinds
        save_checkpoint(out, {"epoch": 2, "bad": lambda: None})
    assert torch.load(out)["epoch"] == 1 and listing(tmp_path) == ["c.pt"]
