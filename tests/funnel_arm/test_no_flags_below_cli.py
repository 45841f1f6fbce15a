"""Flags only in the command line: the env, the controllers and training neither parse arguments nor name flags.

The library packages (``funnel_env``, ``baselines``, ``runner``, ``train``) name their parameters in messages; the
commands (``funnel_arm/commands/``) pass the flag names (``flag=``, ``user_flag=``, ``flags=``), so that the
command line's messages name the flags. This test reads the packages' source: no ``import argparse``, and no
string that names a ``--flag`` other than documentation (docstrings and comments).
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("funnel_env", "baselines", "runner", "train")
FLAG = re.compile(r"(?<![\w-])--[a-z]")
"""A command-line option: ``--out``, ``--policy NAME`` (not ``a--b`` or a ``---`` rule)."""


def _docstrings(tree: ast.AST) -> set[int]:
    """The ids of the string constants that are documentation: a statement that is only a string."""
    ids = set()
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        for stmt in body if isinstance(body, list) else []:  # a lambda's body is an expression
            doc = isinstance(stmt, ast.Expr) and isinstance(stmt.value, ast.Constant)
            if doc and isinstance(stmt.value.value, str):
                ids.add(id(stmt.value))
    return ids


def offences(source: str, name: str = "<source>") -> list[str]:
    """``FILE:LINE: what`` for every ``argparse`` import and every non-documentation string naming a flag."""
    tree = ast.parse(source, name)
    docs = _docstrings(tree)
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            mods = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            mods = [node.module or ""]
        else:
            mods = []
        if any(m == "argparse" or m.startswith("argparse.") for m in mods):
            found.append(f"{name}:{node.lineno}: imports argparse")
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docs:
            if FLAG.search(node.value):
                found.append(f"{name}:{node.lineno}: names a flag in {node.value!r}")
    return found


def _sources() -> list[Path]:
    return sorted(p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py"))


def test_the_scan_sees_every_kind_of_offence():
    """The scan finds what it must (so that a clean result means something) and passes documentation."""
    bad = '''
import argparse
from argparse import Namespace

def f(out, flag="--out"):
    """Documented: ``--out DIR``."""
    if not out:
        raise ValueError(f"--out {out!r}: empty")
    print("continue with --resume")
    return f"{flag}: ok"  # a comment naming --out is documentation
'''
    found = offences(bad)
    assert [f.split(": ", 1)[1].split(" in ")[0] for f in found] == [
        "imports argparse",
        "imports argparse",
        "names a flag",
        "names a flag",
        "names a flag",
    ], found
    good = '''
"""Module docs: ``funnel-arm train --out DIR``."""
X = 1
"""Attribute docs: ``--resume`` continues."""

def f(out, flag="out"):
    """``--out`` in a docstring."""
    raise ValueError(f"{flag}: {out} a-b --- a--b")
'''
    assert offences(good) == []


def test_no_argparse_and_no_flag_names_below_the_command_line():
    sources = _sources()
    assert len(sources) > 20  # the packages are there
    found = [f for p in sources for f in offences(p.read_text(), str(p.relative_to(ROOT)))]
    assert found == [], "\n".join(found)
