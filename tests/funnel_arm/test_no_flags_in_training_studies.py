"""The training studies name parameters, not flags: the sweep and tuning (``funnel_arm/experiments``).

The scan is :func:`tests.test_no_flags_below_cli.offences` (every string that is not documentation).
"""

from __future__ import annotations

from pathlib import Path

from tests.funnel_arm.test_no_flags_below_cli import offences

ROOT = Path(__file__).resolve().parents[2]
STUDIES = ("funnel_arm/experiments/sweep.py", "funnel_arm/experiments/tune.py")


def test_the_scan_sees_a_flag_in_a_study():
    bad = 'def plan(out):\n    raise ValueError(f"--out: {out} is a file")\n'
    assert len(offences(bad)) == 1


def test_no_flag_names_in_the_training_studies():
    found = [f for rel in STUDIES for f in offences((ROOT / rel).read_text(), rel)]
    assert found == [], "\n".join(found)
