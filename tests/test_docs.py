"""The documentation site: every Python example in docs/ runs, and ``mkdocs build --strict`` passes.

The examples of a page run in order in one namespace (a later block may use an earlier block's
names), in a temporary folder that stands for a checkout's root (``recipes/`` links to the
repository's) with a temporary data root. A block may opt out only with an
HTML comment on the line before its fence that says why (``<!-- docs-test: skip (a signature
listing) -->``). Shell commands (```bash blocks) are not run here: the recipes' tests run them at
smoke sizes (tests/test_trainer_tvi.py, the quick start's own Python example runs the recipe), and
the ``tvirl-data`` commands are tested in tests/test_data_synthetic.py.
"""

from __future__ import annotations

import importlib.util
import re
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
FENCE = re.compile(r"^(?P<indent>[ \t]*)```python[^\n]*\n(?P<body>.*?)^(?P=indent)```[ \t]*$", re.M | re.S)
SKIP = re.compile(r"<!-- docs-test: skip \((?P<why>[^)]+)\) -->\s*$")


def python_blocks(text: str) -> list[tuple[int, str, str | None]]:
    """(line, code, reason to skip or None) of every ```python block of a Markdown page."""
    blocks = []
    for m in FENCE.finditer(text):
        before = text[: m.start()].rstrip("\n").splitlines()
        skip = SKIP.search(before[-1]) if before else None
        body = textwrap.dedent(m.group("body"))
        blocks.append((text[: m.start()].count("\n") + 1, body, skip.group("why") if skip else None))
    return blocks


PAGES = sorted(p for p in DOCS.rglob("*.md") if python_blocks(p.read_text()))


def test_the_extractor_sees_indented_and_skipped_blocks() -> None:
    page = "x\n```python\na = 1\n```\n* item:\n  ```python\n  b = a + 1\n  ```\n<!-- docs-test: skip (why) -->\n```python\nc(\n```\n"
    assert python_blocks(page) == [(2, "a = 1\n", None), (6, "b = a + 1\n", None), (10, "c(\n", "why")]


def test_every_page_with_examples_is_collected() -> None:
    names = {p.name for p in PAGES}
    assert {"use_the_loss.md", "quickstart.md", "concepts.md", "evaluation.md", "data.md"} <= names, names


@pytest.mark.parametrize("page", PAGES, ids=[str(p.relative_to(DOCS)) for p in PAGES])
def test_page_examples_run(page: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "recipes").symlink_to(ROOT / "recipes")  # examples run from a checkout's root
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("TVIRL_DATA_ROOT", str(tmp_path / "datasets"))
    monkeypatch.setenv("MPLBACKEND", "Agg")
    namespace: dict = {"__name__": f"docs_{page.stem}"}
    ran = 0
    for line, code, skip in python_blocks(page.read_text()):
        if skip is None:
            exec(compile(code, f"{page.relative_to(ROOT)}:{line}", "exec"), namespace)  # noqa: S102
            ran += 1
    assert ran, f"{page.name}: every example is skipped"


@pytest.mark.skipif(importlib.util.find_spec("mkdocs") is None, reason="the docs extra (mkdocs) is not installed")
def test_site_builds_with_no_warnings(tmp_path: Path) -> None:
    mkdocs = shutil.which("mkdocs")
    cmd = [mkdocs] if mkdocs else [sys.executable, "-m", "mkdocs"]
    done = subprocess.run([*cmd, "build", "--strict", "-f", str(ROOT / "mkdocs.yml"), "-d", str(tmp_path / "site")],
                          capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert done.returncode == 0, done.stderr[-4000:]
    assert not re.search(r"^WARNING\s+-", done.stderr, re.M), done.stderr[-4000:]
    for page in ("quickstart", "use_the_loss", "api/objectives"):
        assert (tmp_path / "site" / page / "index.html").is_file()
    assert "SegmentalTVILoss" in (tmp_path / "site" / "api" / "objectives" / "index.html").read_text()
