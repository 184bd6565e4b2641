"""The README and docs/ stand on their own: every link resolves inside a clone of the repository.

A user who clones the repository has nothing beside it, so a link to a sibling folder, an
absolute path or a web page is a dead end in their copy; so is a link to a heading that was
renamed. Checked: every markdown link target in README.md and docs/*.md exists inside the
repository (its #anchor, if any, names a heading of the target), and every repository path
written as code (`robotctl/bus/op2_bus.py`) exists, so a moved file cannot leave a stale
path in the docs.
"""

from __future__ import annotations

import re
import unicodedata
from pathlib import Path
from urllib.parse import unquote

import pytest

ROOT = Path(__file__).resolve().parents[1]
TOP_DIRS = ("robotctl", "brain", "teleop", "hil_sim", "tests", "benchmarks", "docs")

FENCE = re.compile(r"^(```|~~~).*?^\1[^\n]*$", re.M | re.S)
CODE_SPAN = re.compile(r"(`+)(.+?)\1", re.S)
INLINE_LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\]]*\])*\]\(\s*<?([^)\s>]*)>?(?:\s+\"[^\"]*\")?\s*\)")
REF_LINK = re.compile(r"^ {0,3}\[[^\]]+\]:\s*<?(\S+?)>?(?:\s+.*)?$", re.M)
HEADING = re.compile(r"^ {0,3}(#{1,6})\s+(.*?)\s*#*\s*$", re.M)
# A repository path in a code span: a top-level folder, then plain path characters (globs,
# placeholders like <robot> and shell text are left alone).
REPO_PATH = re.compile(rf"^(?:{'|'.join(TOP_DIRS)})/[\w./-]*$")


def doc_files() -> list[Path]:
    return [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def prose(text: str) -> str:
    """The text without fenced or indented code blocks (their brackets are not links)."""
    text = FENCE.sub("", text)
    return "\n".join(line for line in text.splitlines() if not re.match(r"( {4}|\t)", line))


def slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = CODE_SPAN.sub(lambda m: m.group(2), heading)
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", text)  # a link in a heading: its text
    keep = []
    for ch in text.lower():
        cat = unicodedata.category(ch)
        if ch in " -" or cat[0] in "LMN" or cat == "Pc":
            keep.append("-" if ch == " " else ch)
    return "".join(keep)


def anchors(text: str) -> set[str]:
    """The anchors of a markdown text's headings (a repeated heading gets -1, -2, ...)."""
    seen: dict[str, int] = {}
    out = set()
    for m in HEADING.finditer(prose(text)):
        s = slug(m.group(2))
        n = seen.get(s, 0)
        seen[s] = n + 1
        out.add(s if n == 0 else f"{s}-{n}")
    return out


def link_problems(doc: Path, text: str) -> list[str]:
    """Every link of `text` (the content of `doc`) that does not resolve inside ROOT."""
    where = doc.relative_to(ROOT)
    body = CODE_SPAN.sub("", prose(text))
    targets = [m.group(1) for m in INLINE_LINK.finditer(body)]
    targets += [m.group(1) for m in REF_LINK.finditer(body)]
    bad = []
    for target in targets:
        if not target:
            bad.append(f"{where}: empty link target")
            continue
        if re.match(r"[a-zA-Z][\w+.-]*:", target) or target.startswith(("/", "\\")):
            bad.append(f"{where}: link to {target!r} points outside the repository")
            continue
        path_part, _, anchor = target.partition("#")
        if not path_part:  # an anchor in this same text
            if unquote(anchor) not in anchors(text):
                bad.append(f"{where}: link to {target!r}: no heading with that anchor here")
            continue
        dest = (doc.parent / unquote(path_part)).resolve()
        try:
            dest.relative_to(ROOT)
        except ValueError:
            bad.append(f"{where}: link to {target!r} leaves the repository ({dest})")
            continue
        if not dest.exists():
            bad.append(f"{where}: link to {target!r}: {dest.relative_to(ROOT)} does not exist")
            continue
        if anchor and dest.suffix == ".md" and unquote(anchor) not in anchors(dest.read_text()):
            bad.append(
                f"{where}: link to {target!r}: no heading with that anchor in "
                f"{dest.relative_to(ROOT)}"
            )
    return bad


def path_problems(doc: Path, text: str) -> list[str]:
    """Paths written as code spans that do not exist: repository paths (from the top), and
    relative ones (`../x`, from the document) that do not resolve inside the repository."""
    where = doc.relative_to(ROOT)
    bad = []
    for m in CODE_SPAN.finditer(prose(text)):
        span = m.group(2).strip()
        if REPO_PATH.match(span) and not (ROOT / span).exists():
            bad.append(f"{where}: `{span}` does not exist in the repository")
        elif span.startswith(("./", "../")):
            dest = (doc.parent / span).resolve()
            if not dest.is_relative_to(ROOT):
                bad.append(f"{where}: `{span}` points outside the repository")
            elif not dest.exists():
                bad.append(f"{where}: `{span}` does not exist in the repository")
    return bad


def test_every_link_resolves_inside_the_repository():
    files = doc_files()
    assert len(files) > 5  # README and the docs were found
    bad = [b for f in files for b in link_problems(f, f.read_text())]
    assert not bad, "broken or outside links:\n" + "\n".join(bad)


def test_every_repository_path_in_the_docs_exists():
    bad = [b for f in doc_files() for b in path_problems(f, f.read_text())]
    assert not bad, "stale paths:\n" + "\n".join(bad)


def test_the_docs_have_links_to_check():
    """Not vacuous: the parser finds the README's links to the docs."""
    readme = ROOT / "README.md"
    body = CODE_SPAN.sub("", prose(readme.read_text()))
    found = {m.group(1) for m in INLINE_LINK.finditer(body)}
    assert {"docs/architecture.md", "docs/where.md", "docs/results.md"} <= found


@pytest.mark.parametrize(
    "doc,link,why",
    [
        ("README.md", "[design](../shared/design/pvrnn.md)", "leaves the repository"),
        ("docs/planted.md", "[design](../../shared/design/pvrnn.md)", "leaves the repository"),
        ("docs/planted.md", "[x](../shared/design/pvrnn.md)", "does not exist"),
        ("docs/planted.md", "[x](missing.md)", "does not exist"),
        ("docs/planted.md", "[x](controller.md#no-such-heading)", "no heading with that anchor"),
        ("docs/planted.md", "[x](#nowhere)", "no heading with that anchor"),
        ("docs/planted.md", "[x](https://example.org/manual)", "points outside the repository"),
        ("docs/planted.md", "[x](/etc/passwd)", "points outside the repository"),
        ("docs/planted.md", "![fig](figure.png)", "does not exist"),
        ("docs/planted.md", "\n[x]: ../../outside.md\n", "leaves the repository"),
    ],
)
def test_a_bad_link_is_reported(doc, link, why):
    bad = link_problems(ROOT / doc, f"# Planted\n\nSee {link} for more.\n")
    assert len(bad) == 1 and why in bad[0], bad


def test_good_links_and_code_are_not_reported():
    doc = ROOT / "docs" / "planted.md"
    text = (
        "# Planted\n\n## A heading (with `code`, punctuation: and/slashes.py)\n\n"
        "[arch](architecture.md#the-servo-rate-buffer), [readme](../README.md),\n"
        "[here](#a-heading-with-code-punctuation-andslashespy), [top](#planted),\n"
        "[safety](controller.md#safety-and-the-safe-states), [tests](../tests/)\n\n"
        "Code is not a link: `[x](nowhere.md)`\n\n    [y](also-nowhere.md)\n\n"
        "```\n[z](fenced-nowhere.md)\n```\n"
    )
    assert link_problems(doc, text) == []


def test_a_repeated_heading_gets_a_numbered_anchor():
    assert anchors("# Run\n\n## Run\n\n## Run\n") == {"run", "run-1", "run-2"}


def test_a_stale_path_is_reported():
    doc = ROOT / "docs" / "planted.md"
    text = "The bus: `robotctl/bus_codec.py`; the loop: `robotctl/control/robot_loop.py`.\n"
    assert path_problems(doc, text) == [
        "docs/planted.md: `robotctl/bus_codec.py` does not exist in the repository"
    ]


def test_a_path_outside_the_repository_is_reported():
    text = "Design: `../shared/design/` (architecture). Tests: `./tests/`.\n"
    assert path_problems(ROOT / "README.md", text) == [
        "README.md: `../shared/design/` points outside the repository"
    ]
