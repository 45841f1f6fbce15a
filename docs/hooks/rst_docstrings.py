"""Griffe extension for the docs: the reStructuredText bits of our docstrings, as Markdown.

The docstrings are numpydoc and read well in a terminal; mkdocstrings renders their text as Markdown.
Before it does, this extension rewrites

* simple tables (columns framed by lines of ``===``) into Markdown pipe tables, and
* Sphinx roles (``:class:`~a.b.C```, ``:func:`f```, ...) into inline code (``C``, ``f``),

so that the same docstring serves ``help()`` and the docs site. The source files are not changed.
"""

from __future__ import annotations

import re
from typing import Any

from griffe import Extension

_SEPARATOR = re.compile(r"^\s*=+(\s+=+)+\s*$")
_ROLE = re.compile(r":(?:py:)?(?:mod|class|func|meth|attr|data|obj|exc|const):`~?([^`]+)`")


def _role(match: re.Match[str]) -> str:
    target = match.group(1)
    tilde = match.group(0).split("`", 1)[1].startswith("~")
    return f"``{target.rsplit('.', 1)[-1] if tilde else target}``"


def _cells(line: str, starts: list[int]) -> list[str]:
    bounds = [*starts[1:], None]
    return [line[a:b].strip() if b is not None else line[a:].strip() for a, b in zip(starts, bounds, strict=True)]


def _table(block: list[str]) -> list[str]:
    """A simple table (its lines, separators included) as Markdown table lines."""
    starts = [m.start() for m in re.finditer(r"=+", block[0])]
    seps = [i for i, line in enumerate(block) if _SEPARATOR.match(line)]
    header: list[str] = [""] * len(starts)
    body = block[1:-1]
    if len(seps) == 3:
        header = [" ".join(c) for c in zip(*(_cells(x, starts) for x in block[1 : seps[1]]), strict=True)]
        body = block[seps[1] + 1 : -1]
    rows: list[list[str]] = []
    for line in body:
        if not line.strip():
            continue
        cells = _cells(line, starts)
        if rows and not cells[0]:
            rows[-1] = [f"{a} {b}".strip() for a, b in zip(rows[-1], cells, strict=True)]
        else:
            rows.append(cells)

    def fmt(cells: list[str]) -> str:
        return "| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |"

    return [fmt(header), "|" + "---|" * len(starts), *(fmt(r) for r in rows)]


def rst_to_markdown(text: str) -> str:
    """Rewrite the simple tables and Sphinx roles of a docstring as Markdown."""
    lines = text.splitlines()
    out: list[str] = []
    i = 0
    while i < len(lines):
        line = lines[i]
        if _SEPARATOR.match(line):
            j = i + 1
            closing = None
            seps = 1
            while j < len(lines):
                if _SEPARATOR.match(lines[j]):
                    seps += 1
                    closing = j
                    if seps == 3 or j + 1 == len(lines) or not lines[j + 1].strip():
                        break
                j += 1
            if closing is not None:
                if out and out[-1].strip():
                    out.append("")
                out.extend(_table(lines[i : closing + 1]))
                out.append("")
                i = closing + 1
                continue
        out.append(line[:-1] if line.endswith("::") and not line.endswith(":::") else line)
        i += 1
    return _ROLE.sub(_role, "\n".join(out))


class RstDocstrings(Extension):
    """Apply :func:`rst_to_markdown` to every docstring griffe loads."""

    def on_instance(self, *, obj: Any, **kwargs: Any) -> None:
        if obj.docstring is not None:
            obj.docstring.value = rst_to_markdown(obj.docstring.value)
