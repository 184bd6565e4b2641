"""Every bad input is refused with a clear message, and nothing already recorded is touched."""

import hashlib
import json

import numpy as np
import pytest
from teleop_helpers import demo_frames

from robotctl.cli.main import main
from teleop.brainview import episode_view
from teleop.compose import compose
from teleop.dataset import Dataset, WriterLock
from teleop.errors import DatasetError, EpisodeError, JournalError
from teleop.journal import JournalWriter, read_journal
from teleop.session import commit_journal, journal_header, next_journal, recover


def snapshot(root):
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def one_episode(root, label="A"):
    ds = Dataset.open(root, create=True)
    k, path = next_journal(ds)
    w = JournalWriter(path, journal_header(k, label, 125, {}, {}))
    for fr in demo_frames(label, 0):
        w.append(fr)
    w.close()
    commit_journal(ds, path)
    return ds


def journal_of(ds, frames, label="B"):
    k, path = next_journal(ds)
    w = JournalWriter(path, journal_header(k, label, 125, {}, {}))
    for fr in frames:
        w.append(fr)
    w.close()
    return path


def test_teleop_refuses_other_format(tmp_path):
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("hello")
    before = snapshot(other)
    with pytest.raises(DatasetError, match="not a LeRobot v3 dataset"):
        Dataset.open(other, create=True)
    v2 = tmp_path / "v2"
    (v2 / "meta").mkdir(parents=True)
    (v2 / "meta" / "info.json").write_text(json.dumps({"codebase_version": "v2.1"}))
    (v2 / "meta" / "episodes.jsonl").write_text("{}\n")
    with pytest.raises(DatasetError, match="v2.1.*not a LeRobot v3.0 dataset"):
        Dataset.open(v2, create=True)
    # a v3 dataset of another robot (features differ)
    v3 = tmp_path / "v3"
    (v3 / "meta").mkdir(parents=True)
    info = {"codebase_version": "v3.0", "fps": 30, "total_episodes": 0, "total_frames": 0}
    info |= {"data_path": "x", "features": {"action": {"dtype": "float32", "shape": [7]}}}
    (v3 / "meta" / "info.json").write_text(json.dumps(info))
    with pytest.raises(DatasetError, match="features.*not an OP2 teleop dataset"):
        Dataset.open(v3)
    for key, value, what in (("fps", "x", "a positive number"), ("total_episodes", -1, "a count"),
                             ("features", [], "an object")):  # fmt: skip
        (v3 / "meta" / "info.json").write_text(json.dumps(info | {key: value}))
        with pytest.raises(DatasetError, match=f"info.json: {key}: expected {what}"):
            Dataset.open(v3)
    assert snapshot(other) == before
    with pytest.raises(DatasetError, match="no dataset here"):
        recover(tmp_path / "nothing")


def test_teleop_refuses_corrupt_parquet(tmp_path):
    root = tmp_path / "ds"
    ds = one_episode(root)
    data = root / "data/chunk-000/file-000.parquet"
    raw = bytearray(data.read_bytes())
    raw[len(raw) // 2 : len(raw) // 2 + 64] = b"\0" * 64
    data.write_bytes(bytes(raw[: len(raw) - 100]))  # damaged and truncated
    path = journal_of(ds, demo_frames("B", 1))
    before = snapshot(root)
    with pytest.raises(DatasetError, match=r"file-000.parquet: corrupt parquet"):
        Dataset.open(root).read_episode(0)
    with pytest.raises(DatasetError, match="corrupt parquet"):
        commit_journal(Dataset.open(root), path)
    assert snapshot(root) == before  # the failed commit wrote nothing, the journal is kept
    ep = root / "meta/episodes/chunk-000/file-000.parquet"
    ep.write_bytes(b"PAR1 this is not parquet PAR1")
    with pytest.raises(DatasetError, match=r"episodes.*file-000.parquet: corrupt parquet"):
        Dataset.open(root)


def test_teleop_refuses_bad_label(tmp_path, capsys):
    root = tmp_path / "ds"
    one_episode(root)
    before = snapshot(root)
    rc = main(["teleop", "record", "--master", "master", "--robot", "op2_1",
               "--dataset", str(root), "--label", "D", "--duration", "3"])  # fmt: skip
    assert rc == 2
    assert "'D' is not a primitive label (expected A, B or C)" in capsys.readouterr().err
    with pytest.raises(EpisodeError, match="not a primitive label"):
        journal_header(1, "a", 125, {}, {})
    ds = Dataset.open(root)
    with pytest.raises(EpisodeError, match="not a primitive label"):
        ds.commit_episode("X", read_journal(journal_of(ds, demo_frames("B", 1)))[1], {})
    assert {k: v for k, v in snapshot(root).items() if "journal" not in k} == before


def test_teleop_refuses_short_episode(tmp_path, capsys):
    root = tmp_path / "ds"
    ds = one_episode(root)
    rc = main(["teleop", "record", "--master", "master", "--robot", "op2_1",
               "--dataset", str(root), "--label", "A", "--duration", "1"])  # fmt: skip
    assert rc == 2 and "an episode needs at least 1.9 s" in capsys.readouterr().err
    path = journal_of(ds, demo_frames("B", 1)[:150])  # 1.2 s
    before = snapshot(root)
    with pytest.raises(EpisodeError, match=r"too short: 150 frames over 1.19 s"):
        commit_journal(ds, path)
    assert snapshot(root) == before
    with pytest.raises(EpisodeError, match="interrupted episode is waiting"):
        next_journal(ds)
    (out,) = recover(root, discard=True)
    assert out.action == "discarded" and out.frames_journaled == 150
    assert len(Dataset.open(root).episodes) == 1
    with pytest.raises(EpisodeError, match="too short to resample"):
        ep = {"observation.time": np.arange(100) / 125, "observation.state": np.zeros((100, 6))}
        episode_view(ep)


def test_teleop_refuses_bad_journal_and_compose(tmp_path):
    bad = tmp_path / "episode-000000.journal"
    bad.write_bytes(b"NOTAJRNL" + b"\0" * 20)
    with pytest.raises(JournalError, match="not an episode journal"):
        read_journal(bad)
    views = np.zeros((2, 40, 10))
    with pytest.raises(EpisodeError, match="no episode labelled C"):
        compose(views, ["A", "B"], "A20B80C", 400, 2, 0)
    rc = main(["dataset", "compose", "--dataset", str(tmp_path), "--pfsm", "A20B80C",
               "--out", str(tmp_path / "x.npz")])  # fmt: skip
    assert rc == 2 and not (tmp_path / "x.npz").exists()


def test_teleop_one_writer_per_dataset(tmp_path):
    root = tmp_path / "ds"
    one_episode(root)
    with WriterLock(root):  # as a running recorder holds it
        with pytest.raises(DatasetError, match=r"in use by another recorder or recover \(PID \d+"):
            recover(root)
        with pytest.raises(DatasetError, match="in use"):
            WriterLock(root)
    assert recover(root) == []  # free again
