"""Helpers for the teleop tests: synthetic journal frames and a journalling child process."""

from __future__ import annotations

import sys
import time

import numpy as np

from hil_sim.operator import demonstration


def demo_frames(label: str, seed: int, fps: float = 125.0, t0: float = 100.0) -> list[dict]:
    """Journal frames of one scripted demonstration, as if the OP2 tracked it exactly."""
    demo = demonstration(label, np.random.default_rng(seed))
    n = int(demo.total * fps) + 1
    t = np.arange(n) / fps
    q = demo.posture(t)
    return [
        {
            "frame_index": i,
            "t": t0 + t[i],
            "state": q[i],
            "action": q[i],
            "master": q[i],
            "target": q[i],
            "servo_ok": np.ones(6),
            "master_ok": np.ones(6),
        }
        for i in range(n)
    ]


def small_dataset(root, per_label: int = 2, labels: str = "ABC"):
    """A dataset of `per_label` committed scripted demonstrations of each of `labels`."""
    from teleop.dataset import Dataset
    from teleop.journal import JournalWriter
    from teleop.session import commit_journal, journal_header, next_journal

    ds = Dataset.open(root, create=True)
    for i in range(per_label):
        for lab in labels:
            k, path = next_journal(ds)
            w = JournalWriter(path, journal_header(k, lab, 125, {}, {}))
            for fr in demo_frames(lab, 10 * i + ord(lab)):
                w.append(fr)
            w.close()
            commit_journal(ds, path)
    return Dataset.open(root)


def child_main(root: str, episodes: int, fps: float) -> None:
    """Record `episodes` synthetic episodes into `root`, printing progress; killed by tests."""
    from teleop.dataset import Dataset
    from teleop.journal import JournalWriter
    from teleop.session import commit_journal, journal_header, next_journal

    ds = Dataset.open(root, create=True)
    for e in range(episodes):
        label = "ABC"[e % 3]
        k, path = next_journal(ds)
        w = JournalWriter(path, journal_header(k, label, fps, {}, {}), sync_interval=0.05)
        for fr in demo_frames(label, e):
            w.append(fr)
            time.sleep(0.002)  # 4x the servo rate: the writer thread batches every 50 ms
            if fr["frame_index"] % 25 == 0:
                print(f"written {k} {w.frames_written}", flush=True)
        w.close()
        print(f"closed {k} {w.frames_written}", flush=True)
        commit_journal(ds, path)
        print(f"committed {k}", flush=True)


if __name__ == "__main__":
    child_main(sys.argv[1], int(sys.argv[2]), float(sys.argv[3]))
