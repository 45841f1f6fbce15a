"""The robustness job cache holds only what this code computed: its key covers the source that runs the jobs
and the numeric libraries' versions, and an entry with values out of range is run again, never copied.
"""

from __future__ import annotations

import csv
import json
import sys

import pytest

from funnel_arm.cli import main
from tests.conftest import results_of

TINY = ["--policies", "lqr", "--criteria", "dt", "--seeds", "2", "--horizon", "0.2", "--workers", "0"]
TINY += ["--no-map", "--no-plots", "--levels", "dt=0.01,0.02,0.05"]


def _read(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _interrupted_run(out, monkeypatch, capsys):
    """A run whose job at dt = 0.02 fails: the two others stay in OUT.partial's cache; returns run_cell's calls."""
    import funnel_arm.experiments.robustness as rb

    real, calls = rb.run_cell, []

    def broken(ref, env, seeds, scenario, horizon):
        calls.append(env.get("dt"))
        if env.get("dt") == 0.02:
            raise RuntimeError("broken")
        return real(ref, env, seeds, scenario, horizon)

    monkeypatch.setattr(rb, "run_cell", broken)
    assert main(["robustness", "--out", str(out), *TINY]) == 1
    monkeypatch.setattr(rb, "run_cell", lambda *a: (calls.append(a[1].get("dt")), real(*a))[1])
    calls.clear()
    capsys.readouterr()
    return calls


def test_a_change_of_the_code_runs_every_cached_job_again(tmp_path, monkeypatch, capsys):
    import funnel_arm.experiments.executor as ex

    out = tmp_path / "rob"
    calls = _interrupted_run(out, monkeypatch, capsys)
    monkeypatch.setattr(ex, "code_digest", lambda: "0" * 64)  # what an edit of LQR's gain does to the digest
    assert main(["robustness", "--out", str(out), *TINY]) == 0
    assert sorted(calls) == [0.01, 0.02, 0.05]  # nothing computed by the old code is mixed in
    assert "other code" in capsys.readouterr().err


def test_the_code_digest_follows_the_source_and_the_library_versions(tmp_path, monkeypatch):
    import funnel_arm.experiments.executor as ex

    assert "funnel_env" in ex.CODE_PACKAGES and "numpy" in ex.NUMERIC_LIBRARIES and "torch" in ex.NUMERIC_LIBRARIES
    pkg = tmp_path / "fake_pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("GAIN = 1.0\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(ex, "CODE_PACKAGES", ("fake_pkg",))
    first = ex.code_digest.__wrapped__()
    assert ex.code_digest.__wrapped__() == first
    (pkg / "__init__.py").write_text("GAIN = 1.5\n")
    assert ex.code_digest.__wrapped__() != first
    edited = ex.code_digest.__wrapped__()
    monkeypatch.setattr(ex, "_version", lambda dist: "9.9" if dist == "numpy" else "1.0")
    assert ex.code_digest.__wrapped__() != edited
    assert ex.code_digest() == ex.code_digest()  # computed once per process
    assert sys.modules.get("fake_pkg") is None  # hashed, not imported


@pytest.mark.parametrize(
    "change",
    [{"success_rate": 7.5}, {"rms_error": -1.0}, {"episodes": 999}, {"success_rate": "high"}, {"extra": 1}],
    ids=["rate above 1", "negative error", "wrong count", "text", "unknown key"],
)
def test_a_cache_entry_with_garbage_values_is_run_again(change, tmp_path, monkeypatch, capsys):
    out = tmp_path / "rob"
    calls = _interrupted_run(out, monkeypatch, capsys)
    cached = sorted((tmp_path / "rob.partial" / "jobs").glob("*.json"))
    assert len(cached) == 2
    value = json.loads(cached[0].read_text())
    cached[0].write_text(json.dumps({**value, **change}))
    assert main(["robustness", "--out", str(out), *TINY]) == 0
    assert len(calls) == 2  # the failed job and the damaged one
    assert "no valid result" in capsys.readouterr().err
    rows = _read(out / "robustness.csv")
    assert len(rows) == 3 and all(0 <= float(r["success_rate"]) <= 1 for r in rows)
    fresh = tmp_path / "fresh"
    assert main(["robustness", "--out", str(fresh), *TINY]) == 0
    assert results_of(fresh / "robustness.csv") == results_of(out / "robustness.csv")  # the CPU times aside
