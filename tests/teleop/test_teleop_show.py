"""`robotctl dataset show --plot`: a PNG of every episode's brain view, per primitive."""

import numpy as np
import pytest
from PIL import Image
from teleop_helpers import small_dataset

from robotctl.cli.main import main
from robotctl.plotting import DPI, PANEL_IN
from robotctl.robot.kinematics import XEX_NAMES
from teleop.brainview import dataset_views
from teleop.show import figure

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    # two episodes each of A and B, none of C: the C column must say so
    return small_dataset(tmp_path_factory.mktemp("show") / "ds", per_label=2, labels="AB")


def _saturated_pixels(img: np.ndarray, bbox) -> int:
    """Coloured (not white, grey or black) pixels inside a display-space bbox: curves only,
    since frames, grid, ticks and text are drawn in greys."""
    h = img.shape[0]
    x0, x1 = int(bbox.x0) + 2, int(bbox.x1) - 2
    y0, y1 = h - int(bbox.y1) + 2, h - int(bbox.y0) - 2  # display y grows upwards
    rgb = img[y0:y1, x0:x1, :3].astype(int)
    return int(((rgb.max(axis=2) - rgb.min(axis=2)) > 60).sum())


def test_show_plot_writes_the_brain_view_png(ds, tmp_path, capsys):
    out = tmp_path / "demos.png"
    assert main(["dataset", "show", "--dataset", str(ds.root), "--plot", str(out)]) == 0
    assert f"plot: {out}" in capsys.readouterr().out
    assert out.read_bytes()[:8] == PNG_MAGIC
    img = np.asarray(Image.open(out).convert("RGB"))
    assert img.shape[:2] == (round(2 * PANEL_IN[1] * DPI), round(3 * PANEL_IN[0] * DPI))

    # What is drawn: each episode's joints (deg) above and partner hand tips (cm) below,
    # exactly the brain view's values, in the column of its label.
    fig = figure(ds)
    axes = fig.axes
    views, labels = dataset_views(ds)
    for col, lab in enumerate("ABC"):
        top, bottom = axes[col], axes[3 + col]
        sel = [v for v, lb in zip(views, labels, strict=True) if lb == lab]
        assert len(top.lines) == 6 * len(sel) and len(bottom.lines) == 4 * len(sel)
        for k, v in enumerate(sel):
            for j in range(6):
                np.testing.assert_allclose(top.lines[6 * k + j].get_ydata(), np.degrees(v[:, j]))
            for j in range(4):
                got = bottom.lines[4 * k + j].get_ydata()
                np.testing.assert_allclose(got, 100 * v[:, 6 + j])
    (legend,) = [ax.get_legend() for ax in axes[3:] if ax.get_legend() is not None]
    assert [t.get_text() for t in legend.get_texts()] == list(XEX_NAMES)
    assert any("no episodes" in t.get_text() for t in axes[2].texts)

    # And it is in the file: curves in the A and B panels, none in the empty C panels.
    fig.canvas.draw()  # the same layout as the saved file (same figure, same dpi)
    counts = [_saturated_pixels(img, ax.get_window_extent()) for ax in axes]
    for i in (0, 1, 3, 4):
        assert counts[i] > 2000, counts
    assert counts[2] == counts[5] == 0, counts


def test_show_plot_refuses_other_formats(ds, tmp_path, capsys):
    out = tmp_path / "demos.svg"
    assert main(["dataset", "show", "--dataset", str(ds.root), "--plot", str(out)]) == 2
    err = capsys.readouterr().err
    assert str(out) in err and ".png" in err
    assert not out.exists()
