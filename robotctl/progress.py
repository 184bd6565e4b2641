"""Progress bars for long commands (training, recording, the demo), one policy for all.

Bars are tqdm's, on stderr, so stdout stays the command's result. `enabled`: None (the
default) shows them only when stderr is a terminal; True shows them anyway (`--progress`,
e.g. to watch a run through a pipe), redrawn at most once a second off a terminal so a log
file does not fill with updates; False never. A bar opened inside another (the training bar
in a demo stage) is removed when it closes; an outermost one stays as its final line.
tqdm is imported on first use: `robotctl --help` does not pay for it.
"""

from __future__ import annotations

import contextlib
import io
import sys

# The stream bars are drawn on while stdout_above_bars() has replaced sys.stdout/sys.stderr.
_bar_stream = None


def _terminal(stream) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):  # a replaced or closed stream
        return False


def shown(enabled: bool | None) -> bool:
    """Whether a bar with this `enabled` setting is drawn."""
    return _terminal(_bar_stream or sys.stderr) if enabled is None else bool(enabled)


def bar(
    total: float | None = None,
    desc: str = "",
    unit: str = "it",
    enabled: bool | None = None,
    initial: float = 0,
    **kw,
):
    """A tqdm bar (a silent one when not shown); use it as a context manager or close() it."""
    from tqdm import tqdm

    stream = _bar_stream or sys.stderr
    kw.setdefault("leave", None)  # None: leave only the outermost bar (position 0)
    return tqdm(
        total=total,
        desc=desc,
        unit=unit,
        initial=initial,
        file=stream,
        disable=not shown(enabled),
        dynamic_ncols=True,
        mininterval=0.1 if _terminal(stream) else 1.0,
        **kw,
    )


class _AboveBars(io.TextIOBase):
    """A text stream that writes whole lines to `out` with the bars cleared first and drawn
    again after, so that lines scroll up above the bars instead of through them."""

    def __init__(self, out, bars):
        self.out, self.bars, self.pending = out, bars, ""

    def writable(self) -> bool:
        return True

    def write(self, s: str) -> int:
        from tqdm import tqdm

        self.pending += s
        done, nl, self.pending = self.pending.rpartition("\n")
        if nl:
            with tqdm.external_write_mode(file=self.bars):
                self.out.write(done + nl)
                self.out.flush()
        return len(s)

    def flush(self) -> None:
        self.out.flush()

    def isatty(self) -> bool:
        return _terminal(self.out)

    def fileno(self) -> int:
        return self.out.fileno()

    def close_pending(self) -> None:
        if self.pending:
            self.write("\n")


@contextlib.contextmanager
def stdout_above_bars(enabled: bool | None):
    """While bars are shown, route print() and Python-level stderr writes (warnings, log
    records) through _AboveBars; bars opened meanwhile draw on the real stderr."""
    global _bar_stream
    if not shown(enabled) or _bar_stream is not None:
        yield
        return
    real_out, real_err = sys.stdout, sys.stderr
    out, err = _AboveBars(real_out, real_err), _AboveBars(real_err, real_err)
    _bar_stream = real_err
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            yield
    finally:
        _bar_stream = None
        for s in (out, err):
            s.close_pending()
