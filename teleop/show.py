"""`robotctl dataset show`: a text summary and an SVG plot of a dataset's brain view.

The plot has one column per primitive (A, B, C) and two panels per column: the six joint
angles (degrees, for people) and the four X^ex hand coordinates (cm), against brain step,
every episode of that label overlaid. SVG is written by hand: no plotting dependency.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from robotctl.defaults import BRAIN_HZ, N_JOINTS, N_XEX
from robotctl.robot.config import JOINT_NAMES
from robotctl.robot.kinematics import XEX_NAMES
from teleop.brainview import dataset_views
from teleop.schema import LABELS

_COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b")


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


def _panel(x0, y0, w, h, curves, title, unit) -> list[str]:
    """One axes box with polylines; curves: list of (values (T,), colour)."""
    out = [f'<rect x="{x0}" y="{y0}" width="{w}" height="{h}" fill="none" stroke="#888"/>']
    out.append(f'<text x="{x0 + 4}" y="{y0 - 6}" font-size="12">{title} ({unit})</text>')
    allv = np.concatenate([c for c, _ in curves]) if curves else np.zeros(1)
    lo, hi = float(allv.min()), float(allv.max())
    if hi - lo < 1e-9:
        lo, hi = lo - 1, hi + 1
    pad = 0.05 * (hi - lo)
    lo, hi = lo - pad, hi + pad
    for v, frac in ((hi, 0.0), (lo, 1.0), ((lo + hi) / 2, 0.5)):
        out.append(
            f'<text x="{x0 - 4}" y="{y0 + frac * h + 4:.1f}" font-size="9" '
            f'text-anchor="end">{v:.1f}</text>'
        )
    for vals, colour in curves:
        t = len(vals)
        pts = " ".join(
            f"{x0 + w * i / max(t - 1, 1):.1f},{y0 + h * (hi - v) / (hi - lo):.1f}"
            for i, v in enumerate(vals)
        )
        out.append(
            f'<polyline points="{pts}" fill="none" stroke="{colour}" '
            'stroke-width="0.8" opacity="0.7"/>'
        )
    return out


def plot(ds, path: Path) -> Path:
    """Write the SVG plot of every episode's brain view, grouped by primitive."""
    views, labels = dataset_views(ds)
    w, h, mx, my = 300, 180, 60, 40
    width = mx + 3 * (w + mx)
    height = my + 2 * (h + my) + 40
    svg = [
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" '
        'font-family="sans-serif">',
        f'<rect width="{width}" height="{height}" fill="white"/>',
        f'<text x="{mx}" y="20" font-size="14">{ds.root}: brain view per primitive '
        f"({BRAIN_HZ:g} Hz, {views.shape[1] if len(views) else 0} steps)</text>",
    ]
    for col, lab in enumerate(LABELS):
        x0 = mx + col * (w + mx)
        sel = [v for v, lb in zip(views, labels, strict=True) if lb == lab]
        joints = [(np.degrees(v[:, j]), _COLOURS[j]) for v in sel for j in range(N_JOINTS)]
        hands = [(100 * v[:, N_JOINTS + j], _COLOURS[j]) for v in sel for j in range(N_XEX)]
        svg += _panel(x0, my + 20, w, h, joints, f"{lab} ({len(sel)}): joints", "deg")
        svg += _panel(x0, my + h + my + 20, w, h, hands, f"{lab}: partner hand tips", "cm")
    ly = height - 14
    for j, name in enumerate(JOINT_NAMES):
        svg.append(
            f'<text x="{mx + j * 150}" y="{ly}" font-size="10" fill="{_COLOURS[j]}">'
            f"{name} / {XEX_NAMES[j] if j < N_XEX else ''}</text>"
        )
    svg.append("</svg>")
    path = Path(path)
    path.write_text("\n".join(svg))
    return path
