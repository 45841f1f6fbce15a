"""Flags only in the command line: the env, the controllers, the studies and training neither parse arguments nor
name flags.

The library packages (``funnel_env``, ``baselines``, ``runner``, ``train``, ``funnel_arm/experiments``,
``funnel_arm/plots.py``) name their parameters in messages (:class:`funnel_env.errors.ParamError`); the command
line (``funnel_arm/cli.py``) prints each command's flag in their place. This test reads the packages' source: no
``import argparse``, and no string that names a ``--flag`` other than documentation (docstrings and comments) and
spelled-out command lines (``funnel-arm compare --runs DIR``: how a result is made, which names a command).
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

from funnel_arm.cli import COMMANDS

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("funnel_env", "baselines", "runner", "train", "funnel_arm/experiments", "funnel_arm/plots.py")
EXEMPT: dict[str, set[str] | None] = {}
"""Files left out of the scan (None), or the functions of a file left out."""
FLAG = re.compile(r"(?<![\w-])--[a-z]")
"""A command-line option: ``--out``, ``--policy NAME`` (not ``a--b`` or a ``---`` rule)."""
_NAMES = "|".join(sorted(map(re.escape, COMMANDS), key=len, reverse=True))
COMMAND_LINE = re.compile(rf"(?:\bfunnel-arm\s+|^)(?:{_NAMES})\b[^:;()]*")
"""A spelled-out command line, ``funnel-arm COMMAND ...`` (or a text that begins with ``COMMAND ...``), up to a
``:``, ``;`` or parenthesis: it names a command, and its flags are the command's."""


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


def _exempt_lines(tree: ast.AST, functions: set[str]) -> set[int]:
    """The lines of the functions named ``functions``."""
    lines: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.name in functions:
            lines.update(range(node.lineno, (node.end_lineno or node.lineno) + 1))
    return lines


def offences(source: str, name: str = "<source>", exempt: set[str] = frozenset()) -> list[str]:
    """``FILE:LINE: what`` for every ``argparse`` import and every non-documentation string naming a flag (outside
    the functions named ``exempt``)."""
    tree = ast.parse(source, name)
    docs = _docstrings(tree)
    skip = _exempt_lines(tree, set(exempt))
    found = []
    for node in ast.walk(tree):
        if getattr(node, "lineno", None) in skip:
            continue
        if isinstance(node, ast.Import):
            mods = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            mods = [node.module or ""]
        else:
            mods = []
        if any(m == "argparse" or m.startswith("argparse.") for m in mods):
            found.append(f"{name}:{node.lineno}: imports argparse")
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docs:
            if FLAG.search(COMMAND_LINE.sub("", node.value)):
                found.append(f"{name}:{node.lineno}: names a flag in {node.value!r}")
    return found


def _sources() -> list[Path]:
    paths = (sorted((ROOT / pkg).rglob("*.py")) if (ROOT / pkg).is_dir() else [ROOT / pkg] for pkg in PACKAGES)
    return [p for ps in paths for p in ps if EXEMPT.get(str(p.relative_to(ROOT)), ()) is not None]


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
    print("note: funnel-arm compare: see --runs")  # the command line ends at the colon
    return f"{flag}: ok"  # a comment naming --out is documentation
'''
    found = offences(bad)
    assert [f.split(": ", 1)[1].split(" in ")[0] for f in found] == [
        "imports argparse",
        "imports argparse",
        "names a flag",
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

RECORDED = "funnel-arm compare --runs runs --out docs/results"  # a command line: how a result is made
LABEL = "compare --runs: funnel-lin rows"
WHAT = f"{RECORDED} (a runs.csv of funnel-arm compare --runs)"

def retrain(x):
    raise ValueError("--retrain-timesteps must be >= 1")  # a function left out
'''
    assert offences(good, exempt={"retrain"}) == []
    assert len(offences(good)) == 1  # the function, when it is not left out


def test_no_argparse_and_no_flag_names_below_the_command_line():
    sources = _sources()
    assert len(sources) > 20  # the packages are there
    found = []
    for p in sources:
        rel = str(p.relative_to(ROOT))
        found += offences(p.read_text(), rel, EXEMPT.get(rel) or set())
    assert found == [], "\n".join(found)
