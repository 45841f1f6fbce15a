"""The README and the docs: the one results table the README repeats, its links, and the API pages of the nav."""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
DOCS = ROOT / "docs"
TABLE_HEADER = "| policy | paper: RMS × oracle (success) |"
README_MAX_BYTES = 10_000
PAGE_MAX_BYTES = 15_000


def _table(text: str, header: str) -> list[str]:
    """The lines of the Markdown table whose first line starts with ``header``."""
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(header))
    end = next((i for i in range(start, len(lines)) if not lines[i].startswith("|")), len(lines))
    return lines[start:end]


def _pages() -> list[Path]:
    """The docs' own pages: every Markdown file under docs/ but the shipped results (data) in docs/results/."""
    return sorted(p for p in DOCS.rglob("*.md") if p.relative_to(DOCS).parts[0] != "results")


def test_readme_results_table_is_the_ceiling_pages():
    """The README's rms_over_oracle table is docs/ceiling.md's, row for row (the one figure table stated twice)."""
    readme = _table((ROOT / "README.md").read_text(encoding="utf-8"), TABLE_HEADER)
    ceiling = _table((ROOT / "docs" / "ceiling.md").read_text(encoding="utf-8"), TABLE_HEADER)
    assert len(readme) > 3
    assert readme == ceiling


def test_readme_links_resolve():
    """Every relative link of the README names a file of the repository (anchors aside)."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    targets = [t for t in re.findall(r"\]\(([^)\s]+)\)", text) if not re.match(r"[a-z]+:", t) and not t.startswith("#")]
    assert targets
    missing = [t for t in targets if not (ROOT / t.split("#", 1)[0]).exists()]
    assert not missing, f"README links to missing files: {missing}"


def test_api_pages_of_the_nav_name_existing_modules():
    """Each ``api/<module>.md`` of mkdocs.yml's nav names a module that exists (a moved module needs its nav line)."""
    config = (ROOT / "mkdocs.yml").read_text(encoding="utf-8")
    modules = [m for m in re.findall(r"^\s*- [\w.]+: api/([\w.]+)\.md\s*$", config, flags=re.MULTILINE) if m != "index"]
    assert len(modules) > 10
    missing = [m for m in modules if importlib.util.find_spec(m) is None]
    assert not missing, f"mkdocs.yml's nav names modules that do not exist: {missing}"


def test_readme_and_pages_are_short():
    """README.md is at most 10 kB and every docs page at most 15 kB (a page that grows is split by topic)."""
    sizes = {p.relative_to(ROOT).as_posix(): p.stat().st_size for p in [ROOT / "README.md", *_pages()]}
    assert len(sizes) > 10
    limits = {name: README_MAX_BYTES if name == "README.md" else PAGE_MAX_BYTES for name in sizes}
    too_long = {name: size for name, size in sizes.items() if size > limits[name]}
    assert not too_long, f"pages over their limit (bytes): {too_long}"


def test_every_page_is_in_the_nav():
    """Each docs page is reachable from mkdocs.yml's nav (a split page needs its nav line)."""
    config = (ROOT / "mkdocs.yml").read_text(encoding="utf-8")
    nav = set(re.findall(r":\s*([\w./-]+\.md)\s*$", config, flags=re.MULTILINE))
    pages = {p.relative_to(DOCS).as_posix() for p in _pages()}
    assert len(pages) > 10
    missing = sorted(pages - nav)
    assert not missing, f"docs pages missing from mkdocs.yml's nav: {missing}"
