"""Pinned numerics (:mod:`funnel_env.numerics`) and ``funnel-arm verify`` (:mod:`funnel_arm.experiments.verify`).

The pinning is checked in fresh processes (the variables act only before the libraries load), with the
environment set the other way, so each test fails if the pin does not override it.
"""

from __future__ import annotations

import csv
import json
import os
import platform
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import require

ROOT = Path(__file__).resolve().parents[2]
X86 = platform.machine().lower() in ("x86_64", "amd64")
# The CPU code paths another CPU would take (and that a user's shell may hold).
NATIVE_PATHS = {"ATEN_CPU_CAPABILITY": "avx2", "MKL_CBWR": "AUTO", "NUMBA_CPU_NAME": "host", "MKL_NUM_THREADS": "2"}

PROBE = """
import json, os, sys
import funnel_env
import numpy, torch, numba.core.config
from numba.core.registry import cpu_target
from funnel_env import numerics
st = numerics.status()
st["torch"] = str(torch.backends.cpu.get_cpu_capability())
st["magic"] = list(cpu_target.target_context.codegen().magic_tuple())
st["env"] = {k: os.environ.get(k) for k in ("MKL_CBWR", "MKL_NUM_THREADS", "ATEN_CPU_CAPABILITY", "NUMBA_CPU_NAME")}
print(json.dumps(st))
"""


def _probe(extra_env: dict[str, str], code: str = PROBE) -> dict:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    env.pop("FUNNEL_ARM_NATIVE_MATH", None)
    env.update(extra_env)
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, env=env, check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def _cpu_has(flag: str) -> bool:
    try:
        return flag in Path("/proc/cpuinfo").read_text().split()
    except OSError:
        return False


@pytest.mark.slow  # fresh processes that import torch and numba
def test_import_pins_before_torch_numpy_numba_load() -> None:
    require("rl")
    require("fast")
    st = _probe(NATIVE_PATHS)
    assert st["numerics"] == "pinned", st
    assert st["torch"] == "DEFAULT"
    assert st["env"] == {
        "MKL_CBWR": "COMPATIBLE",
        "MKL_NUM_THREADS": "1",
        "ATEN_CPU_CAPABILITY": "default",
        "NUMBA_CPU_NAME": "generic",
    }
    assert st["numba_cpu_name"] == "generic"
    # numba's cache index keys every compiled kernel on this tuple (triple, CPU name, features)
    assert st["magic"][1:] == ["generic", ""], st["magic"]
    if X86:
        assert st["numpy_dispatch_enabled"] == [], st  # numpy's SIMD loops above its baseline are off


@pytest.mark.slow  # fresh processes that import torch and numba
def test_native_opt_out_keeps_the_environment() -> None:
    require("rl")
    if not _cpu_has("avx2"):
        pytest.skip("this CPU has no AVX2 kernels in ATen to opt back into")
    st = _probe({**NATIVE_PATHS, "FUNNEL_ARM_NATIVE_MATH": "1"})
    assert st["numerics"] == "native"
    assert st["torch"] == "AVX2"
    assert st["env"]["MKL_CBWR"] == "AUTO"


def test_a_library_imported_first_is_named_and_warned_about() -> None:
    code = """
import json, warnings
import numpy
import funnel_env
from funnel_env import numerics
with warnings.catch_warnings(record=True) as w:
    warnings.simplefilter("always")
    numerics.pin(warn=True)
st = numerics.status()
print(json.dumps({"numerics": st["numerics"], "native": st["native_libraries"], "warned": [str(x.message) for x in w],
                  "line": numerics.describe()}))
"""
    st = _probe({}, code)
    assert st["numerics"] == "partial" and "numpy" in st["native"]
    assert len(st["warned"]) == 1 and "numpy" in st["warned"][0] and "import funnel_env first" in st["warned"][0]
    assert st["line"].startswith("numerics: partial")


def test_this_test_process_is_pinned() -> None:
    """conftest imports funnel_env first, so the in-process CLI tests run pinned (and write no numerics.json)."""
    from funnel_env import numerics

    assert numerics.status()["numerics"] == "pinned", numerics.status()


def _evaluate(tmp: Path, name: str, extra_env: dict[str, str], *args: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", **extra_env}
    if "FUNNEL_ARM_NATIVE_MATH" not in extra_env:
        env.pop("FUNNEL_ARM_NATIVE_MATH", None)
    cmd = [sys.executable, "-m", "funnel_arm", "evaluate", *args, "--no-oracle", "--out", str(tmp / name)]
    return subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=env, check=True)


@pytest.mark.slow  # fresh processes that import torch and numba
def test_the_opt_out_marks_the_results(tmp_path: Path) -> None:
    args = ("--policy", "funnel-lin", "--scenario", "paper", "--episodes", "1")
    pinned = _evaluate(tmp_path, "pinned", {}, *args)
    native = _evaluate(tmp_path, "native", {"FUNNEL_ARM_NATIVE_MATH": "1"}, *args)
    assert not (tmp_path / "pinned" / "numerics.json").exists()
    assert "numerics:" not in pinned.stderr
    doc = json.loads((tmp_path / "native" / "numerics.json").read_text())
    assert doc["numerics"] == "native"
    assert "numerics: native (FUNNEL_ARM_NATIVE_MATH=1" in native.stderr
    _evaluate(tmp_path, "native", {}, *args)  # a pinned run into the same --out: the mark goes
    assert not (tmp_path / "native" / "numerics.json").exists()


def _metric_columns(path: Path) -> list[list[str]]:
    from funnel_arm.experiments.verify import skipped_column

    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    keep = [i for i, c in enumerate(rows[0]) if not skipped_column(c)]
    return [[r[i] for i in keep] for r in rows]


@pytest.mark.slow
@pytest.mark.parametrize(
    ("policy", "episodes"),
    [("train/agents/sac.zip", 10), ("train/agents/sac_robust_filtered.zip", 3), ("mpc", 1)],
    ids=["sac", "sac_robust_filtered", "mpc"],
)
def test_results_do_not_depend_on_the_cpu_code_paths(tmp_path: Path, policy: str, episodes: int) -> None:
    """Two runs that differ only in the CPU code paths another CPU would take give byte-identical metrics."""
    require("rl")
    if policy == "mpc":
        require("opt")
    args = ("--policy", policy, "--scenario", "mismatch", "--episodes", str(episodes))
    _evaluate(tmp_path, "a", {"ATEN_CPU_CAPABILITY": "avx2", "MKL_CBWR": "AUTO"}, *args)
    _evaluate(tmp_path, "b", {"ATEN_CPU_CAPABILITY": "default", "MKL_CBWR": "COMPATIBLE"}, *args)
    a, b = _metric_columns(tmp_path / "a" / "episodes.csv"), _metric_columns(tmp_path / "b" / "episodes.csv")
    assert len(a) == episodes + 1
    assert a == b


# --- verify ----------------------------------------------------------------------------------------


def _tiny_sample():
    """A real regeneration of one funnel-lin episode of a ``compare --runs`` evaluation (about a second)."""
    from funnel_arm.experiments import verify as v

    return v.Sample(
        "tiny",
        "docs/results/seeds/episodes.csv",
        ("algo", "seed", "scenario", "episode_seed"),
        v._reference_runs({"paper": [2000000]}, "episodes"),
        "test",
        quick=True,
    )


def _shipped_copy(root: Path, sample) -> Path:
    """Make ``root/FILE`` hold what the sample regenerates now (plus a foreign row), as a shipped file would."""
    work = root / "work"
    work.mkdir()
    made = sample.regenerate(work)
    target = root / sample.file
    target.parent.mkdir(parents=True, exist_ok=True)
    with open(made, newline="") as fh:
        rows = list(csv.DictReader(fh))
    other = {**rows[0], "scenario": "long", "rms_error": "0.5"}  # a row the sample does not regenerate
    with open(target, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]), lineterminator="\n")
        w.writeheader()
        w.writerows([*rows, other])
    shutil.rmtree(work)
    return target


def _change_number(path: Path, column: str) -> None:
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    x = float(rows[0][column])
    rows[0][column] = repr(x * (1 + 1e-12))
    assert rows[0][column] != repr(x)
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]), lineterminator="\n")
        w.writeheader()
        w.writerows(rows)


def test_verify_passes_on_an_unchanged_file_and_finds_a_changed_number(tmp_path: Path) -> None:
    from funnel_arm.experiments.verify import verify

    sample = _tiny_sample()
    target = _shipped_copy(tmp_path, sample)
    (rep,) = verify([sample], root=tmp_path)
    assert rep.equal and rep.rows == 1 and rep.cells > 10, rep
    _change_number(target, "effort")
    (rep,) = verify([sample], root=tmp_path)
    assert not rep.equal and rep.differing == 1
    assert 5e-13 < rep.max_rel_diff < 2e-12 and "effort" in rep.worst


def test_verify_skips_timing_and_wall_clock_columns(tmp_path: Path) -> None:
    from funnel_arm.experiments.verify import compare_files

    head = "policy,rms_error,cpu_us_step,step_time_median\n"
    (tmp_path / "a.csv").write_text(head + "p,0.1,12.5,0.01\n")
    (tmp_path / "b.csv").write_text(head + "p,0.1,13.0,0.02\n")
    assert compare_files(tmp_path / "a.csv", tmp_path / "b.csv", ("policy",))[:3] == (1, 1, 0)
    (tmp_path / "b.csv").write_text(head + "p,0.2,13.0,0.02\n")
    rows, cells, diff, worst, _ = compare_files(tmp_path / "a.csv", tmp_path / "b.csv", ("policy",))
    assert (rows, cells, diff) == (1, 1, 1) and worst == pytest.approx(0.5)


def test_verify_command_exit_codes(tmp_path: Path, cli, monkeypatch: pytest.MonkeyPatch) -> None:
    from funnel_arm.commands import verify as cmd
    from funnel_arm.experiments import verify as v

    sample = _tiny_sample()
    target = _shipped_copy(tmp_path, sample)
    monkeypatch.setattr(v, "ROOT", tmp_path)
    monkeypatch.setattr(cmd, "select_samples", lambda quick: [sample])
    rc, out, _ = cli(["verify", "--quick"])
    assert rc == 0 and "bit-equal" in out, out
    _change_number(target, "rms_error")
    rc, out, _ = cli(["verify", "--quick"])
    assert rc == 1 and "DIFFERENT: 1 of" in out and "rms_error" in out, out
    target.unlink()
    rc, _, err = cli(["verify", "--quick"])
    assert rc == 2 and "shipped file not found" in err


@pytest.mark.slow
def test_verify_quick_passes_on_the_shipped_results(cli) -> None:
    """``funnel-arm verify --quick`` (the CI check) against the shipped results."""
    require("rl")
    require("opt")
    rc, out, _ = cli(["verify", "--quick"])
    assert rc == 0, out


def test_numpy_features_to_disable_are_ones_it_accepts(monkeypatch: pytest.MonkeyPatch) -> None:
    """numpy >= 2.4 takes its four dispatch groups on any CPU; older numpy only the features this CPU has."""
    from funnel_env import numerics

    if not X86:
        pytest.skip("the numpy setting is for x86-64")
    monkeypatch.setattr(numerics, "_numpy_version", lambda: (2, 4))
    assert numerics._numpy_disabled() == "X86_V3 X86_V4 AVX512_ICL AVX512_SPR"
    monkeypatch.setattr(numerics, "_numpy_version", lambda: (1, 26))
    monkeypatch.setattr(numerics, "_cpu_flags", lambda: {"ssse3", "sse4_1", "sse4_2", "popcnt", "avx", "fma", "avx2"})
    assert numerics._numpy_disabled() == "SSSE3 SSE41 POPCNT SSE42 AVX FMA3 AVX2"
    monkeypatch.setattr(numerics, "_cpu_flags", lambda: None)
    assert numerics._numpy_disabled() is None
    assert "NPY_DISABLE_CPU_FEATURES" not in numerics.pinned_environment()
