"""`robotctl dataset show`: a text summary and a PNG plot of a dataset's brain view.

The plot has one column per primitive (A, B, C) and two panels per column: the six joint
angles (degrees, for people) and the four X^ex hand coordinates (cm), against brain step,
every episode of that label overlaid. Drawn with robotctl.plotting (matplotlib, Agg).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from robotctl.defaults import N_JOINTS
from robotctl.robot.config import JOINT_NAMES
from robotctl.robot.kinematics import XEX_NAMES
from teleop.brainview import dataset_views
from teleop.schema import LABELS


def summary(ds) -> str:
    eps = ds.episodes
    lines = [
        f"dataset {ds.root}: LeRobot {ds.info['codebase_version']}, {ds.fps} fps, "
        f"{len(eps)} episodes, {ds.info['total_frames']} frames, tasks {', '.join(ds.tasks)}"
    ]
    for lab in LABELS:
        sel = [e for e in eps if e.label == lab]
        if not sel:
            lines.append(f"  {lab}: no episodes")
            continue
        d = np.array([e.duration_s for e in sel])
        n = np.array([e.length for e in sel])
        rec = sum(e.recovered for e in sel)
        lines.append(
            f"  {lab}: {len(sel)} episodes, duration {d.mean():.2f} +- {d.std():.2f} s "
            f"({d.min():.2f}..{d.max():.2f}), {n.sum()} frames"
            + (f", {rec} recovered" if rec else "")
        )
    if eps:
        lo = np.full(N_JOINTS, np.inf)
        hi = np.full(N_JOINTS, -np.inf)
        for e in eps:
            q = ds.read_episode(e.index)["observation.state"]
            lo, hi = np.minimum(lo, q.min(0)), np.maximum(hi, q.max(0))
        lines.append("  measured joint ranges (deg):")
        for name, a, b in zip(JOINT_NAMES, np.degrees(lo), np.degrees(hi), strict=True):
            lines.append(f"    {name:<17} {a:7.1f} .. {b:7.1f}")
    pending = ds.pending_journals()
    if pending:
        lines.append(
            f"  {len(pending)} interrupted episode journal(s) pending: run "
            f"`robotctl teleop recover --dataset {ds.root}`"
        )
    return "\n".join(lines)


def figure(ds):
    """The brain-view figure of `ds` (robotctl.plotting's Figure): one column per primitive,
    joints (deg) above, the partner's hand tips (cm) below, every episode overlaid."""
    from robotctl.plotting import colour, figure

    views, labels = dataset_views(ds)
    steps = views.shape[1] if len(views) else 0
    fig, axes = figure(
        2, len(LABELS), title=f"{ds.root}: brain view per primitive (10 Hz, {steps} steps)",
        sharex=True,
    )  # fmt: skip
    for col, lab in enumerate(LABELS):
        sel = [v for v, lb in zip(views, labels, strict=True) if lb == lab]
        top, bottom = axes[0][col], axes[1][col]
        for k, v in enumerate(sel):
            for j, name in enumerate(JOINT_NAMES):
                top.plot(np.degrees(v[:, j]), color=colour(j), lw=0.9, alpha=0.75,
                         label=name if k == 0 else None)  # fmt: skip
            for j, name in enumerate(XEX_NAMES):
                bottom.plot(100 * v[:, 6 + j], color=colour(j), lw=0.9, alpha=0.75,
                            label=name if k == 0 else None)  # fmt: skip
        top.set_title(f"{lab} ({len(sel)} episodes): joints")
        bottom.set_title(f"{lab}: partner hand tips")
        top.set_ylabel("deg")
        bottom.set_ylabel("cm")
        bottom.set_xlabel("brain step")
        for ax in (top, bottom):
            ax.grid(alpha=0.3)
            if not sel:
                ax.text(0.5, 0.5, "no episodes", ha="center", va="center",
                        transform=ax.transAxes, color="0.5")  # fmt: skip
    for row in axes:  # one legend per row, right of the row, from a panel that has curves
        with_curves = [ax for ax in row if ax.lines]
        if with_curves:
            handles, names = with_curves[0].get_legend_handles_labels()
            row[-1].legend(handles, names, fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1))
    return fig


def plot(ds, path: Path) -> Path:
    """Write the PNG plot of every episode's brain view, grouped by primitive."""
    from robotctl.plotting import save_png

    return save_png(figure(ds), path)
