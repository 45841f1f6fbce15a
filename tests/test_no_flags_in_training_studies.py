"""The training studies name parameters, not flags: the sweep and tuning (``funnel_arm/experiments``).

The scan is :func:`tests.test_no_flags_below_cli.offences`. The sweep's evaluation of a sweep directory
(``evaluate_run``, ``evaluate_runs``: ``compare --runs``) still passes flag names to the policy resolver of
:mod:`runner.rollout`, which takes them; it is left out until the resolver names its own parameters.
"""

from __future__ import annotations

import ast
from pathlib import Path

from tests.test_no_flags_below_cli import offences

ROOT = Path(__file__).resolve().parents[1]
STUDIES = ("funnel_arm/experiments/sweep.py", "funnel_arm/experiments/tune.py")
LEFT_OUT = {"evaluate_run", "evaluate_runs"}  # the resolver's flag parameters (see the module docstring)


def _source_without(path: Path, names: set[str]) -> str:
    """The module's source with the functions ``names`` removed (blank lines in their place)."""
    text = path.read_text()
    lines = text.splitlines(keepends=True)
    for node in ast.parse(text).body:
        if isinstance(node, ast.FunctionDef) and node.name in names:
            first = min([node.lineno, *(d.lineno for d in node.decorator_list)])
            for i in range(first - 1, node.end_lineno):
                lines[i] = "\n"
    return "".join(lines)


def test_the_scan_sees_a_flag_in_a_study():
    bad = 'def plan(out):\n    raise ValueError(f"--out: {out} is a file")\n'
    assert len(offences(bad)) == 1
    assert offences(_source_without(ROOT / STUDIES[0], set())) != []  # the left-out functions hold some


def test_no_flag_names_in_the_training_studies():
    found = []
    for rel in STUDIES:
        found += offences(_source_without(ROOT / rel, LEFT_OUT), rel)
    assert found == [], "\n".join(found)
