"""Dataset round trip in the LeRobot v3 layout, journal integrity, and the brain view."""

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
from teleop_helpers import demo_frames

from robotctl.robot.kinematics import mirrored_partner_view
from teleop.brainview import dataset_views, episode_view, resample, time_normalise
from teleop.dataset import Dataset
from teleop.journal import JournalWriter, read_journal
from teleop.schema import features
from teleop.session import commit_journal, journal_header, next_journal


def record(ds, label, seed, frames=None):
    k, path = next_journal(ds)
    w = JournalWriter(path, journal_header(k, label, 125, {"name": "op2_1"}, {}))
    frames = frames if frames is not None else demo_frames(label, seed)
    for fr in frames:
        w.append(fr)
    assert w.close() == len(frames)
    return commit_journal(ds, path), frames


def test_teleop_round_trip_layout(tmp_path):
    ds = Dataset.open(tmp_path / "ds", create=True)
    sent = []
    for i, lab in enumerate("ABCA"):
        out, frames = record(ds, lab, i)
        assert out.action == "committed" and out.frames_journaled == len(frames)
        sent.append(frames)
    root = tmp_path / "ds"
    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0"
    assert info["total_episodes"] == 4
    assert info["total_frames"] == sum(len(f) for f in sent)
    assert info["total_tasks"] == 3 and info["fps"] == 125
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["features"] == json.loads(json.dumps(features(125)))
    frames = pq.read_table(root / "data/chunk-000/file-000.parquet")
    assert frames.num_rows == info["total_frames"]
    assert frames["index"].to_pylist() == list(range(frames.num_rows))
    tasks = pq.read_table(root / "meta/tasks.parquet").to_pylist()
    assert sorted((t["task_index"], t["task"]) for t in tasks) == [(0, "A"), (1, "B"), (2, "C")]
    eps = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [e["tasks"] for e in eps] == [["A"], ["B"], ["C"], ["A"]]
    assert eps[1]["dataset_from_index"] == len(sent[0])
    assert eps[3]["dataset_to_index"] == info["total_frames"]
    stats = json.loads((root / "meta/stats.json").read_text())
    all_q = np.concatenate([[f["state"] for f in fr] for fr in sent])
    np.testing.assert_allclose(stats["observation.state"]["mean"], all_q.mean(0), rtol=1e-5)
    np.testing.assert_allclose(stats["observation.state"]["std"], all_q.std(0), rtol=1e-4)
    assert stats["observation.state"]["count"] == [len(all_q)]
    assert not (root / "journal").exists() or not list((root / "journal").iterdir())

    again = Dataset.open(root)
    for k, fr in enumerate(sent):
        ep = again.read_episode(k)
        np.testing.assert_allclose(ep["observation.state"], [f["state"] for f in fr], atol=1e-6)
        np.testing.assert_allclose(ep["observation.time"], [f["t"] - fr[0]["t"] for f in fr])
        assert (ep["episode_index"] == k).all()
        assert (ep["task_index"] == again.tasks.index("ABCA"[k])).all()
        np.testing.assert_allclose(ep["timestamp"], np.arange(len(fr)) / 125, atol=1e-5)
        assert ep["observation.servo_ok"].dtype == bool and ep["observation.servo_ok"].all()
    assert json.loads(again.episode_meta(0)["op2/robot_config"]) == {"name": "op2_1"}


def test_teleop_journal_drops_torn_record(tmp_path):
    path = tmp_path / "e.journal"
    w = JournalWriter(path, {"label": "A"})
    frames = demo_frames("A", 0)[:50]
    for fr in frames:
        w.append(fr)
    w.close()
    with open(path, "ab") as f:  # half a record, as kill -9 in the middle of write() leaves
        f.write(b"\x01" * 40)
    header, recs, dropped = read_journal(path)
    assert len(recs) == 50 and dropped == 40
    np.testing.assert_allclose(recs["state"], [f["state"] for f in frames], atol=1e-6)
    raw = bytearray(path.read_bytes())
    raw[-40 - 30] ^= 0xFF  # damage the last whole record: the CRC catches it
    path.write_bytes(bytes(raw))
    assert len(read_journal(path)[1]) == 49


def test_teleop_brain_view(tmp_path):
    ds = Dataset.open(tmp_path / "ds", create=True)
    record(ds, "B", 3)
    ep = ds.read_episode(0)
    x = episode_view(ep)
    assert x.shape == (40, 10)
    # the view stored in meta/episodes at commit is the one recomputed from the frames
    np.testing.assert_allclose(ds.brain_view(0), x, atol=1e-9)
    np.testing.assert_allclose(dataset_views(ds)[0][0], x, atol=1e-9)
    np.testing.assert_allclose(x[:, 6:], mirrored_partner_view(x[:, :6]))
    # the endpoints are the demonstration's home posture (box filter, half window)
    np.testing.assert_allclose(x[0, :6], ep["observation.state"][0], atol=2e-3)
    np.testing.assert_allclose(x[-1, :6], ep["observation.state"][-1], atol=2e-3)
    # resampling a ramp is exact in the interior, and time normalisation keeps the ends
    t = np.arange(0, 4.0, 1 / 125)
    r = resample(t, np.stack([t, 2 * t], 1))
    np.testing.assert_allclose(r[1:-1, 0], np.arange(1, len(r) - 1) / 10, atol=1e-9)
    tn = time_normalise(r, 40)
    assert tn.shape == (40, 2) and tn[0, 0] == r[0, 0] and tn[-1, 0] == r[-1, 0]


def test_teleop_resume_next_episode_index(tmp_path):
    ds = Dataset.open(tmp_path / "ds", create=True)
    record(ds, "A", 0)
    ds2 = Dataset.open(tmp_path / "ds")
    out, _ = record(ds2, "C", 1)
    assert out.episode.index == 1 and ds2.tasks == ["A", "C"]
    with pytest.raises(Exception, match="no episode 5"):
        ds2.read_episode(5)


def test_teleop_data_files_rotate(tmp_path):
    ds = Dataset.open(tmp_path / "ds", create=True)
    ds.data_file_bytes = 1  # every episode starts a new data file
    sent = [record(ds, lab, i)[1] for i, lab in enumerate("ABC")]
    files = sorted((tmp_path / "ds/data/chunk-000").glob("file-*.parquet"))
    assert [f.name for f in files] == ["file-000.parquet", "file-001.parquet", "file-002.parquet"]
    again = Dataset.open(tmp_path / "ds")
    for k, fr in enumerate(sent):
        assert again.episodes[k].file == files[k]
        ep = again.read_episode(k)
        assert list(ep["index"]) == list(
            range(again.episodes[k].from_index, again.episodes[k].to_index)
        )
        np.testing.assert_allclose(ep["observation.state"], [f["state"] for f in fr], atol=1e-6)
