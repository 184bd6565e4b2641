"""Episode commits in a helper process, so the servo loop keeps its GIL while parquet is written.

A commit rewrites the dataset's data file and metadata (~50-300 ms of mostly GIL-holding
pyarrow and numpy work); done in the recorder's process it would stretch the controller's
cycles between episodes. `CommitWorker` starts `python -m teleop.commit_worker` once per
session (imports paid once) and sends it one JSON line per journal; the worker answers one
JSON line. The protocol is idempotent like the commit itself: if the recorder dies, the
worker finishes the commit it has (or is killed: then `teleop recover` redoes it) and exits
on end of input.

    request:  {"root": DIR, "journal": PATH, "min_duration_s": S}
    answer:   {"ok": true, "action": ..., "index": K, "frames": N}
              {"ok": false, "kind": "EpisodeError", "error": MESSAGE}
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from robotctl.procs import python_module
from teleop import errors


class CommitWorker:
    def __init__(self):
        self.proc = python_module(
            "teleop.commit_worker", stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
        )

    def commit(self, root: Path, journal: Path, min_duration_s: float) -> dict:
        req = {"root": str(root), "journal": str(journal), "min_duration_s": min_duration_s}
        try:
            self.proc.stdin.write(json.dumps(req) + "\n")
            self.proc.stdin.flush()
            line = self.proc.stdout.readline()
        except OSError as e:
            raise errors.TeleopError(f"commit worker (PID {self.proc.pid}) failed: {e}") from None
        if not line:
            raise errors.TeleopError(
                f"commit worker (PID {self.proc.pid}) died (exit {self.proc.poll()}); the "
                f"journal {journal} is kept: run `robotctl teleop recover`"
            )
        ans = json.loads(line)
        if not ans["ok"]:
            cls = getattr(errors, ans.get("kind", ""), errors.TeleopError)
            if not (isinstance(cls, type) and issubclass(cls, errors.TeleopError)):
                cls = errors.TeleopError
            raise cls(ans["error"])
        return ans

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.stdin.close()
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()  # by PID (Popen.kill), never by name
                self.proc.wait()


def _serve() -> None:
    from teleop.dataset import Dataset
    from teleop.session import commit_journal

    for line in sys.stdin:
        req = json.loads(line)
        try:
            ds = Dataset.open(req["root"])
            out = commit_journal(ds, Path(req["journal"]), min_duration_s=req["min_duration_s"])
            ans = {"ok": True, "action": out.action, "index": out.episode.index,
                   "frames": out.frames_journaled}  # fmt: skip
        except errors.TeleopError as e:
            ans = {"ok": False, "kind": type(e).__name__, "error": str(e)}
        except Exception as e:  # noqa: BLE001 - reported to the recorder, which decides
            ans = {"ok": False, "kind": "TeleopError", "error": f"{type(e).__name__}: {e}"}
        sys.stdout.write(json.dumps(ans) + "\n")
        sys.stdout.flush()


if __name__ == "__main__":
    _serve()
