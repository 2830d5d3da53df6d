"""Design notes are cited by their repository path, and every cited one exists."""

from __future__ import annotations

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SOURCES = [
    p for d in ("ppsr_core", "server", "ppsr_cli", "bench") for p in (REPO / d).rglob("*.py")
]


def test_every_cited_design_note_is_in_the_repository() -> None:
    cited = {
        (str(p.relative_to(REPO)), m)
        for p in SOURCES
        for m in re.findall(r"docs/[\w./-]+\.md", p.read_text(encoding="utf-8"))
    }
    assert cited, "the timing and adaptive-sync notes are cited somewhere"
    assert [c for c in cited if not (REPO / c[1]).is_file()] == []


def test_no_note_is_cited_by_a_bare_name_or_a_machine_path() -> None:
    bad = []
    for p in SOURCES:
        text = p.read_text(encoding="utf-8")
        bad += [(p.name, m) for m in re.findall(r"(?<![\w/])[\w-]+\.md\b", text)]
        # a machine's absolute path (the pattern is split so this file does not match itself)
        bad += [(p.name, m) for m in re.findall("/" + r"work/\S+\.md", text)]
    assert [b for b in bad if b[1] != "README.md"] == []
