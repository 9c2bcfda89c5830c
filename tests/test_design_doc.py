"""docs/design.md is the design of record: every "docs/design.md section N" cited anywhere in the
repository names a section that exists, and nothing cites a design file outside the repository."""
from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
CITE = re.compile(r"design\.md[\s,()]*(?:sections?\s+|§\s*)([0-9][0-9.,–\- and]*)")


def _text_files():
    try:
        out = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=ROOT,
                             capture_output=True, text=True, check=True).stdout.split()
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("needs a git checkout")
    for rel in out:
        p = ROOT / rel
        if p.suffix in (".py", ".md", ".toml", ".txt", ".cfg", "") and p.is_file():
            try:
                yield rel, p.read_text()
            except UnicodeDecodeError:
                continue


def test_every_cited_section_exists():
    design = (ROOT / "docs" / "design.md").read_text()
    sections = {int(m) for m in re.findall(r"^## (\d+)\. ", design, re.M)}
    assert sections == set(range(1, 12))
    bad, count = [], 0
    for rel, text in _text_files():
        if rel == "docs/design.md":
            continue
        for m in CITE.finditer(text):
            count += 1
            line = text.count("\n", 0, m.start()) + 1
            for n in map(int, re.findall(r"\d+", m.group(1))):
                if n not in sections:
                    bad.append(f"{rel}:{line}: section {n}")
    assert count > 100 and not bad, bad


def test_nothing_refers_outside_the_repository():
    pattern = re.compile(r"DESIGN\.md|\.\./shared|paper/[\w.-]+\.(?:txt|pdf)")
    hits = [f"{rel}: {m.group(0)}" for rel, text in _text_files()
            if rel != "tests/test_design_doc.py" for m in pattern.finditer(text)]
    assert not hits, hits
