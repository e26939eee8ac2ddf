"""The documentation is the repository's own: no reference to a file outside it, every
link and every file path it names exists."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = sorted((ROOT / "docs").glob("*.md"))
# names of the material the project was once built from, which the repository does not hold
OUTSIDE = re.compile(r"DESIGN\.md|REFERENCE\.md|shared/|seeds/|/work/")


def _tracked() -> list[Path]:
    out = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    return [ROOT / line for line in out.splitlines() if line]


def test_docs_exist() -> None:
    assert {p.name for p in DOCS} >= {"architecture.md", "certificate.md", "paper.md", "budgets.md"}


def test_nothing_refers_to_files_outside_the_repository() -> None:
    here = Path(__file__).resolve()
    bad = []
    for path in _tracked():
        if path.resolve() == here or not path.is_file():
            continue
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue
        for n, line in enumerate(text.splitlines(), 1):
            if OUTSIDE.search(line):
                bad.append(f"{path.relative_to(ROOT)}:{n}: {line.strip()[:100]}")
    assert not bad, "references to files outside the repository:\n" + "\n".join(bad)


@pytest.mark.parametrize("doc", [*DOCS, ROOT / "README.md"], ids=lambda p: p.name)
def test_links_and_paths_exist(doc: Path) -> None:
    """Markdown links resolve, and every repository path in backticks (`planner/dcc.py`,
    `tests/test_dcc.py`, `planner/cells/`) names a file or directory that exists."""
    text = doc.read_text(encoding="utf-8")
    missing = []
    for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", text):
        if "://" not in target and not (doc.parent / target).exists():
            missing.append(f"link {target}")
    for path in re.findall(r"`((?:planner|controller|service|clients|sim|bench|tests|docs)/[\w./-]*)`", text):
        if not (ROOT / path).exists():
            missing.append(f"path {path}")
    assert not missing, f"{doc.relative_to(ROOT)}: " + ", ".join(missing)
