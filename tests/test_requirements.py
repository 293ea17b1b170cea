"""Requirement tags do not drift: every tag a module's docstring defines (``PIPE-3``,
``DAEMON-7``, ...) is named by some test, every tag a test names is defined by a
module, and every test file a module cites exists.

A module defines its tags in its docstring, in a paragraph that starts
``Requirements`` (optionally followed by the test files that check them, in
parentheses). A test names a tag anywhere in its text: ``X-4`` or a range ``X-1..3``.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("flightsw", "hil", "ground")
TAG = re.compile(r"\b([A-Z]{2,9})-(\d+)(?:\.\.(\d+))?\b")
NOT_TAGS = {"UTF", "SHA", "CRC", "ISO", "RFC", "IEEE", "DEVICE"}   # UTF-8, SHA-256, ...
CITED = re.compile(r"\btests/[\w/]+\.py\b|\btests/[\w/]+/")


def tags_in(text: str) -> set[str]:
    out = set()
    for m in TAG.finditer(text):
        kind, lo, hi = m.group(1), int(m.group(2)), m.group(3)
        if kind in NOT_TAGS:
            continue
        for k in range(lo, int(hi) + 1 if hi else lo + 1):
            out.add(f"{kind}-{k}")
    return out


def requirement_paragraphs(path: Path) -> list[str]:
    doc = ast.get_docstring(ast.parse(path.read_text())) or ""
    return [p for p in re.split(r"\n\s*\n", doc) if p.lstrip().startswith("Requirement")]


def defined() -> dict[str, Path]:
    out: dict[str, Path] = {}
    for pkg in PACKAGES:
        for path in sorted((REPO / pkg).rglob("*.py")):
            for para in requirement_paragraphs(path):
                for tag in tags_in(para):
                    assert tag not in out, f"{tag} defined twice: {out[tag]} and {path}"
                    out[tag] = path
    return out


def named_by_tests() -> dict[str, set[Path]]:
    out: dict[str, set[Path]] = {}
    for path in sorted((REPO / "tests").rglob("*.py")):
        if path.name == Path(__file__).name:
            continue
        for tag in tags_in(path.read_text()):
            out.setdefault(tag, set()).add(path)
    return out


def test_the_tags_are_found():
    # (a parser that finds nothing would pass the tests below)
    d = defined()
    assert {"PIPE-3", "DAEMON-9", "LINK-6", "REL-8", "GROUND-4", "RUN-3"} <= set(d)
    assert len(d) > 60


def test_every_defined_tag_is_named_by_a_test():
    named = named_by_tests()
    missing = sorted(f"{tag} ({path.relative_to(REPO)})" for tag, path in defined().items()
                     if tag not in named)
    assert not missing, "defined but named by no test: " + ", ".join(missing)


def test_every_tag_a_test_names_is_defined():
    d = defined()
    unknown = sorted(f"{tag} ({', '.join(str(p.relative_to(REPO)) for p in sorted(paths))})"
                     for tag, paths in named_by_tests().items() if tag not in d)
    assert not unknown, "named by tests but defined by no module: " + ", ".join(unknown)


def test_every_cited_test_file_exists():
    gone = []
    for pkg in PACKAGES:
        for path in sorted((REPO / pkg).rglob("*.py")):
            for cited in set(CITED.findall(path.read_text())):
                if not (REPO / cited).exists():
                    gone.append(f"{path.relative_to(REPO)} cites {cited}")
    for path in [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]:
        for cited in set(CITED.findall(path.read_text())):
            if not (REPO / cited).exists():
                gone.append(f"{path.relative_to(REPO)} cites {cited}")
    assert not gone, "; ".join(sorted(gone))
