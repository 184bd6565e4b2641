"""Joint trajectory files for `robotctl run`: times in seconds from the start, angles in rad.

Two formats:
- `.npz` with arrays `t` (N,) and `q` (N, 6) in the robot config's joint order (optional
  `joint_names` (6,) str to state and check that order);
- `.csv` with a header `t,<joint name>,...` naming all six joints (any column order), one row
  per point, seconds and radians.

A bad file is refused with TrajectoryFileError naming the file, the field and the problem.
"""

from __future__ import annotations

import csv
import zipfile
import zlib
from pathlib import Path

import numpy as np

from robotctl.buffer.servo_buffer import TrajectoryRejected, validate_trajectory
from robotctl.errors import RobotctlError


class TrajectoryFileError(RobotctlError):
    """A trajectory file cannot be played: the message names the file, field and problem."""


def load_trajectory(path: str | Path, joint_names: tuple[str, ...]):
    """(t (N,), q (N, J)) with t starting at >= 0, strictly increasing, all finite."""
    p = Path(path)
    if not p.exists():
        raise TrajectoryFileError(f"{p}: no such file")
    if p.suffix == ".npz":
        t, q = _load_npz(p, joint_names)
    elif p.suffix == ".csv":
        t, q = _load_csv(p, joint_names)
    else:
        raise TrajectoryFileError(f"{p}: unknown trajectory format {p.suffix!r} (.npz or .csv)")
    try:
        t, q = validate_trajectory(t, q, len(joint_names))
    except TrajectoryRejected as e:
        raise TrajectoryFileError(f"{p}: {e}") from None
    if t[0] < 0:
        raise TrajectoryFileError(f"{p}: t: times are seconds from the start, got t[0]={t[0]}")
    return t, q


# What a damaged or foreign .npz raises in np.load or on reading a member: a truncated
# archive (BadZipFile, zlib.error, EOFError), an object array (ValueError: no pickles).
_NPZ_ERRORS = (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error)


def _load_npz(p: Path, joint_names):
    try:
        data = np.load(p, allow_pickle=False)
    except _NPZ_ERRORS as e:
        raise TrajectoryFileError(f"{p}: not a readable .npz: {e}") from None
    if not isinstance(data, np.lib.npyio.NpzFile):
        raise TrajectoryFileError(f"{p}: a single .npy array, not an .npz with fields t and q")
    with data:
        for k in ("t", "q"):
            if k not in data:
                raise TrajectoryFileError(f"{p}: field {k!r} missing (has {sorted(data.files)})")
        fields = {}
        for k in ("t", "q", "joint_names"):
            if k in data:
                try:
                    fields[k] = data[k]
                except _NPZ_ERRORS as e:
                    raise TrajectoryFileError(f"{p}: field {k!r} unreadable: {e}") from None
        if "joint_names" in fields:
            names = tuple(str(x) for x in np.atleast_1d(fields["joint_names"]))
            if names != tuple(joint_names):
                raise TrajectoryFileError(
                    f"{p}: joint_names {names} do not match the robot's order {joint_names}"
                )
        return fields["t"], fields["q"]


def _load_csv(p: Path, joint_names):
    try:
        with p.open(newline="") as f:
            rows = list(csv.reader(f))
    except (OSError, UnicodeDecodeError) as e:
        raise TrajectoryFileError(f"{p}: cannot read: {e}") from None
    if not rows:
        raise TrajectoryFileError(f"{p}: empty file")
    head = [h.strip() for h in rows[0]]
    want = ["t", *joint_names]
    missing = [h for h in want if h not in head]
    unknown = [h for h in head if h not in want]
    if missing or unknown:
        raise TrajectoryFileError(
            f"{p}: header: missing {missing}, unknown {unknown} (expected {','.join(want)})"
        )
    cols = [head.index(h) for h in want]
    vals = np.empty((len(rows) - 1, len(want)))
    for n, row in enumerate(rows[1:]):
        if len(row) != len(head):
            raise TrajectoryFileError(
                f"{p}: line {n + 2}: {len(row)} fields, header has {len(head)}"
            )
        for k, c in enumerate(cols):
            try:
                vals[n, k] = float(row[c])
            except ValueError:
                raise TrajectoryFileError(
                    f"{p}: line {n + 2}, column {want[k]!r}: not a number: {row[c]!r}"
                ) from None
    return vals[:, 0], vals[:, 1:]


def save_trajectory(path: str | Path, t, q, joint_names: tuple[str, ...]) -> Path:
    """Write a .npz or .csv trajectory (for tests, demos and people)."""
    p = Path(path)
    t = np.asarray(t, dtype=float)
    q = np.asarray(q, dtype=float)
    if p.suffix == ".npz":
        np.savez(p, t=t, q=q, joint_names=np.array(joint_names))
    elif p.suffix == ".csv":
        with p.open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["t", *joint_names])
            for ti, qi in zip(t, q, strict=True):
                w.writerow([repr(float(ti)), *(repr(float(x)) for x in qi)])
    else:
        raise TrajectoryFileError(f"{p}: unknown trajectory format {p.suffix!r} (.npz or .csv)")
    return p
