"""MkDocs hook: one API reference page per nav entry ``api/<module>.md``, generated, not stored.

A nav entry such as ``- funnel_env.env: api/funnel_env.env.md`` whose file does not exist becomes a
page that holds only ``::: funnel_env.env`` (rendered by mkdocstrings). Adding a module to the API
reference is therefore one line in ``mkdocs.yml``. A file that does exist under ``docs/api/`` is used
as it is (``api/index.md``, or a page with more text than the module's docstrings).
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

from mkdocs.structure.files import File, Files

API_DIR = "api/"


def _nav_paths(nav: Any) -> Iterator[str]:
    """Every page path named in the nav configuration (nested lists and dicts)."""
    if isinstance(nav, str):
        yield nav
    elif isinstance(nav, dict):
        for value in nav.values():
            yield from _nav_paths(value)
    elif isinstance(nav, list):
        for item in nav:
            yield from _nav_paths(item)


def on_files(files: Files, config: Any) -> Files:
    """Add a generated page for every ``api/<module>.md`` of the nav that has no file."""
    for path in _nav_paths(config["nav"]):
        if not (path.startswith(API_DIR) and path.endswith(".md")) or files.get_file_from_path(path):
            continue
        module = path[len(API_DIR) : -len(".md")]
        files.append(File.generated(config, path, content=f"::: {module}\n"))
    return files
