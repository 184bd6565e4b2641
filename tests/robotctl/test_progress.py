"""robotctl.progress: bars only on a terminal unless asked, and printed lines above the bars."""

import io
import re
import sys

import pytest

from robotctl import progress


class FakeTerminal(io.StringIO):
    """What a terminal receives (stdout and stderr both go to it)."""

    def isatty(self):
        return True


def screen(text: str) -> list[str]:
    """The lines a terminal shows after `text`: \\r, \\n and the cursor-up / erase-line escape
    sequences tqdm uses; every other character overwrites the cell under the cursor."""
    rows, r, c = [[]], 0, 0
    for tok in re.findall(r"\x1b\[(\d*)([A-Za-z])|(.)", text, flags=re.S):
        n, cmd, ch = tok
        if cmd == "A":
            r = max(0, r - int(n or 1))
        elif cmd == "K":
            del rows[r][c:]
        elif cmd:
            raise AssertionError(f"unexpected escape {cmd!r}")
        elif ch == "\r":
            c = 0
        elif ch == "\n":
            r, c = r + 1, 0
            while len(rows) <= r:
                rows.append([])
        else:
            row = rows[r]
            row.extend(" " * (c + 1 - len(row)))
            row[c] = ch
            c += 1
    return ["".join(row).rstrip() for row in rows]


@pytest.fixture
def tty(monkeypatch):
    """Returns a function that points stdout and stderr at a fresh fake terminal: called in
    the test itself, since pytest's capture sets both again between setup and the test."""

    def attach() -> FakeTerminal:
        term = FakeTerminal()
        monkeypatch.setattr(sys, "stdout", term)
        monkeypatch.setattr(sys, "stderr", term)
        return term

    return attach


def test_bars_only_on_a_terminal_unless_asked(tty, monkeypatch):
    tty()
    assert progress.shown(None) and not progress.shown(False)
    piped = io.StringIO()
    monkeypatch.setattr("sys.stderr", piped)
    assert not progress.shown(None) and progress.shown(True)
    with progress.bar(total=4, desc="quiet") as b:
        b.update(4)
    assert piped.getvalue() == ""
    with progress.bar(total=4, desc="asked", enabled=True) as b:
        b.update(4)
    assert "asked: 100%" in piped.getvalue() and "4/4" in piped.getvalue()


def test_printed_lines_scroll_above_the_bars(tty):
    term = tty()
    with progress.bar(total=3, desc="outer") as outer, progress.stdout_above_bars(None):
        print("line one")
        outer.update(1)
        with progress.bar(total=2, desc="inner") as inner:
            print("line two", flush=True)
            inner.update(2)
            print("a warning", file=sys.stderr)
        outer.update(2)
        print("line three")
    rows = [r for r in screen(term.getvalue()) if r]
    assert rows[:4] == ["line one", "line two", "a warning", "line three"], rows
    assert rows[4].startswith("outer: 100%") and "3/3" in rows[4], rows  # the outer bar stays
    assert len(rows) == 5, rows  # and the inner one is gone


def test_without_routing_lines_run_into_the_bar(tty):
    """What stdout_above_bars prevents (and proof that screen() sees it)."""
    term = tty()
    with progress.bar(total=3, desc="outer") as outer:
        outer.update(1)
        print("line one")
    rows = [r for r in screen(term.getvalue()) if r]
    assert any("outer" in r and "line one" in r for r in rows), rows
