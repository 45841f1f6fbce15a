"""Snapshot the command line's messages on bad input, to check that a refactoring changes none of them.

Not a test (pytest does not collect it): a script, run once on the tree before a change and once after::

    python tests/cli_errors_snapshot.py --out /tmp/errors-before.json      # on the old tree
    python tests/cli_errors_snapshot.py --out /tmp/errors-after.json       # on the new tree
    python tests/cli_errors_snapshot.py --diff /tmp/errors-before.json /tmp/errors-after.json

Each case runs one ``funnel-arm`` command on a bad value of one flag (0, negative, not a number, an unknown
name, a missing or foreign path, an ``--out`` that holds something else, ...) in a fresh temporary directory
and records its exit code and stderr (with the temporary directory written ``{tmp}`` and the tree's root
``{root}``, so that two checkouts compare; progress bars off). ``--diff`` masks the progress lines that
a snapshot may hold all the same. A case that runs longer
than ``--timeout`` seconds is recorded as such. ``--diff`` prints every case whose exit code or stderr differs
(and the cases only one file has) and exits 1 if any does. ``--only`` runs the cases whose name starts with
one of the given prefixes (``--only train sweep``).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

FLOATS = {"zero": "0", "neg": "-1", "nan": "nan", "inf": "inf", "word": "x", "empty": "", "huge": "1e400"}
INTS = {"zero": "0", "neg": "-1", "frac": "1.5", "word": "x", "empty": "", "hex": "0x10", "huge": "10" * 10}
OUTS = {"file": "{tmp}/a-file", "under-file": "{tmp}/a-file/sub", "foreign": "{tmp}/foreign", "empty": ""}

# command -> (the arguments that make a cheap valid run, {flag: {case: value}})
COMMANDS: dict[str, tuple[list[str], dict[str, dict[str, str]]]] = {
    "evaluate": (
        ["--policy", "lqr", "--horizon", "0.1", "--episodes", "1", "--out", "{tmp}/out"],
        {
            "--policy": {
                "unknown": "bogus",
                "module": "x:y",
                "colon": "a:",
                "attr": "examples.my_controller:nope",
                "dir": "train/agents",
                "missing-zip": "{tmp}/no.zip",
                "bad-zip": "{tmp}/bad.zip",
            },
            "--scenario": {"unknown": "moon", "empty": ""},
            "--episodes": INTS,
            "--seed": {"neg": "-3", "word": "x", "frac": "1.5"},
            "--dt": {**FLOATS, "not-multiple": "0.007"},
            "--horizon": {**FLOATS, "not-multiple": "0.015"},
            "--out": OUTS,
            "--filter": {"unknown": "bogus", "empty": ""},
            "--residual": {"missing": "{tmp}/no.zip", "bad-zip": "{tmp}/bad.zip"},
            "--residual-bound": {**FLOATS},
        },
    ),
    "compare": (
        [
            "--policies",
            "lqr",
            "--agents",
            "--scenarios",
            "paper",
            "--no-plots",
            "--horizon",
            "0.1",
            "--out",
            "{tmp}/out",
        ],
        {
            "--policies": {"unknown": "nope", "module": "x:y", "none": "--agents"},
            "--policy": {"module": "no.such:f", "attr": "examples.my_controller:nope"},
            "--agents": {"missing": "no/such/agent.zip", "bad-zip": "{tmp}/bad.zip"},
            "--scenarios": {"unknown": "moon", "none": "--no-plots"},
            "--episodes-random": INTS,
            "--episodes-mismatch": {"zero": "0", "neg": "-1", "word": "x", "huge": "10" * 10},
            "--dt": {**FLOATS, "not-multiple": "0.007"},
            "--horizon": {**FLOATS, "not-multiple": "0.015"},
            "--retrain-timesteps": {"zero": "0", "neg": "-1", "word": "x"},
            "--workers": {"neg": "-1", "word": "x", "frac": "1.5"},
            "--runs": {"missing": "{tmp}/no-runs", "file": "{tmp}/a-file"},
            "--filter": {"unknown": "bogus"},
            "--residual": {"missing": "{tmp}/no.zip"},
            "--residual-bound": {"zero": "0", "neg": "-1", "nan": "nan", "word": "x"},
            "--out": OUTS,
        },
    ),
    "robustness": (
        [
            "--policies",
            "lqr",
            "--criteria",
            "delay",
            "--levels",
            "2",
            "--seeds",
            "1",
            "--horizon",
            "0.2",
            "--no-map",
            "--no-plots",
            "--workers",
            "0",
            "--out",
            "{tmp}/out",
        ],
        {
            "--policies": {"unknown": "nope", "bad-zip": "{tmp}/bad.zip", "module": "x:y"},
            "--criteria": {"unknown": "moon"},
            "--levels": {"zero": "0", "neg": "-1", "word": "x", "one": "1"},
            "--seeds": {"zero": "0", "neg": "-1", "word": "x"},
            "--scenario": {"unknown": "moon", "empty": ""},
            "--workers": {"neg": "-1", "word": "x", "frac": "1.5"},
            "--horizon": {**FLOATS, "not-multiple": "0.015"},
            "--dt": {**FLOATS, "not-multiple": "0.007"},
            "--out": OUTS,
        },
    ),
    "attack": (
        ["--filter", "none", "--adversaries", "adv-bang", "--scenarios", "paper", "--out", "{tmp}/out"],
        {
            "--filter": {"unknown": "bogus", "empty": ""},
            "--adversaries": {"unknown": "adv-nope"},
            "--scenarios": {"unknown": "moon"},
            "--episodes-random": {"zero": "0", "neg": "-1", "word": "x", "huge": "10" * 10},
            "--episodes-mismatch": {"zero": "0", "word": "x"},
            "--batch": {"zero": "0", "neg": "-1", "word": "x", "huge": "10" * 10},
            "--seed-base": {"neg": "-1", "word": "x"},
            "--plant-grid": {"one": "1", "zero": "0", "word": "x", "no-mismatch": "3"},
            "--plant-box": {"word": "x", "bad-pair": "mass:1"},
            "--seed": {"neg": "-1", "word": "x"},
            "--learned": {"missing": "{tmp}/no.zip", "bad-zip": "{tmp}/bad.zip"},
            "--train-learned": {"zero": "0", "neg": "-1", "word": "x"},
            "--out": OUTS,
        },
    ),
    "oracle": (
        ["--policy", "lqr", "--horizon", "0.1", "--episodes", "1", "--out", "{tmp}/out"],
        {
            "--scenario": {"unknown": "moon", "empty": ""},
            "--episodes": {"zero": "0", "neg": "-1", "word": "x", "huge": "10" * 10},
            "--seed": {"neg": "-1", "word": "x"},
            "--dt": {**FLOATS, "not-multiple": "0.007"},
            "--horizon": {**FLOATS, "not-multiple": "0.015"},
            "--workers": {"neg": "-1", "word": "x"},
            "--policy": {"unknown": "bogus", "module": "x:y"},
            "--out": OUTS,
        },
    ),
    "aggregate": (
        ["--runs-csv", "{tmp}/runs.csv", "--no-plots", "--out", "{tmp}/out"],
        {
            "--runs-csv": {
                "missing": "{tmp}/no.csv",
                "dir": "{tmp}/foreign",
                "garbage": "{tmp}/a-file",
                "empty": "{tmp}/empty.csv",
            },
            "--reps": {"small": "99", "zero": "0", "neg": "-1", "word": "x"},
            "--out": OUTS,
        },
    ),
    "reproduce": (
        ["--horizon", "0.05", "--out", "{tmp}/out"],
        {
            "--mode": {"unknown": "fast"},
            "--dt": {**FLOATS, "not-multiple": "0.007"},
            "--horizon": FLOATS,
            "--scenario": {"unknown": "moon"},
            "--seed": {"neg": "-1", "word": "x", "frac": "1.5"},
            "--controllers": {"unknown": "pid", "empty": "", "comma": ",", "twice": "lin,lin", "foo": "foo"},
            "--rhs": {"unknown": "slow"},
            "--method": {"unknown": "FOO"},
            "--rtol": FLOATS,
            "--atol": {"zero": "0", "neg": "-1", "nan": "nan", "word": "x"},
            "--u-max": {"zero": "0", "neg": "-1", "inf": "inf", "word": "x"},
            "--gain-cap": {"one": "1", "half": "0.5", "zero": "0", "nan": "nan", "word": "x"},
            "--out": OUTS,
        },
    ),
    "animate": (
        ["--policies", "lqr", "--out", "{tmp}/out.gif"],
        {
            "--policies": {"unknown": "bogus", "empty": "", "module": "x:y"},
            "--scenario": {"unknown": "moon"},
            "--seed": {"neg": "-1", "word": "x"},
            "--every": {"zero": "0", "neg": "-1", "word": "x"},
            "--scale": {"zero": "0", "neg": "-1", "nan": "nan", "word": "x"},
            "--out": {"suffix": "{tmp}/out.txt", "dir": "{tmp}/foreign", "under-file": "{tmp}/a-file/x.gif"},
        },
    ),
    "verify": ([], {"--quick": {"value": "x"}, "--bogus": {"flag": "1"}}),
    "convert-agent": (
        ["{tmp}/bad.zip", "--out", "{tmp}/out"],
        {
            "--algo": {"unknown": "dqn"},
            "--normalizer": {"missing": "{tmp}/no.pkl", "garbage": "{tmp}/a-file"},
            "--env-kwarg": {"unknown": "bogus=1", "novalue": "novalue", "bad-value": "dt=0"},
            "--out": {"file": "{tmp}/a-file", "foreign": "{tmp}/foreign"},
        },
    ),
    "train": (
        ["--timesteps", "1", "--out", "{tmp}/out"],
        {
            "--algo": {"unknown": "dqn"},
            "--scenario": {"unknown": "moon", "empty": ""},
            "--timesteps": INTS,
            "--seed": {"neg": "-1", "word": "x", "frac": "1.5"},
            "--n-envs": {"zero": "0", "neg": "-1", "word": "x", "huge": "100000000"},
            "--hyperparams": {"missing": "{tmp}/no.yml", "garbage": "{tmp}/a-file"},
            "--eval-freq": {"neg": "-1", "word": "x"},
            "--eval-episodes": {"zero": "0", "neg": "-1", "word": "x"},
            "--checkpoint-freq": {"neg": "-1", "word": "x"},
            "--env-kwarg": {
                "unknown": "bogus=1",
                "open": "x0=[0,",
                "word": "x0=abcd",
                "dt": "dt=0",
                "u-max": "u_max=-1",
                "novalue": "novalue",
                "noname": "=1",
                "bool": "normalize_action=no",
            },
            "--residual": {"unknown": "bogus"},
            "--residual-bound": {"zero": "0", "neg": "-1", "nan": "nan", "word": "x"},
            "--filter": {"unknown": "bogus"},
            "--out": {"file": "{tmp}/a-file", "under-file": "{tmp}/a-file/sub", "foreign": "{tmp}/foreign"},
        },
    ),
    "sweep": (
        ["--algos", "ppo", "--seeds", "0", "--timesteps", "1", "--out", "{tmp}/out"],
        {
            "--algos": {"unknown": "dqn", "empty": ""},
            "--seeds": {"word": "x", "huge": "0-999999", "backwards": "5-1", "neg": "-1", "empty": ""},
            "--timesteps": {"zero": "0", "neg": "-1", "word": "x"},
            "--eval-freq": {"neg": "-1"},
            "--eval-episodes": {"zero": "0"},
            "--checkpoint-freq": {"neg": "-1"},
            "--n-envs": {"zero": "0", "huge": "100000000"},
            "--hyperparams": {"missing": "{tmp}/no.yml"},
            "--workers": {"neg": "-1", "word": "x"},
            "--out": {"file": "{tmp}/a-file", "foreign": "{tmp}/foreign"},
        },
    ),
    "tune": (
        ["--trials", "1", "--timesteps", "1", "--study-dir", "{tmp}/study"],
        {
            "--algo": {"unknown": "dqn"},
            "--trials": {"zero": "0", "word": "x"},
            "--timesteps": {"zero": "0", "neg": "-1"},
            "--workers": {"zero": "0", "word": "x"},
            "--seed": {"neg": "-1"},
            "--seeds-per-trial": {"zero": "0"},
            "--scenario": {"unknown": "moon"},
            "--evaluations": {"zero": "0"},
            "--eval-episodes": {"zero": "0"},
            "--heartbeat": {"zero": "0"},
            "--study-dir": {"file": "{tmp}/a-file", "foreign": "{tmp}/foreign"},
            "--storage": {"scheme": "nosuch://x"},
        },
    ),
    "distill": (
        ["--rounds", "1", "--episodes-per-round", "1", "--steps", "1", "--out", "{tmp}/out"],
        {
            "--rounds": {"zero": "0", "word": "x"},
            "--episodes-per-round": {"zero": "0"},
            "--steps": {"zero": "0", "neg": "-1"},
            "--hidden": {"zero": "0", "word": "x"},
            "--lr": {"zero": "0", "neg": "-1", "nan": "nan", "word": "x"},
            "--batch": {"zero": "0"},
            "--seed": {"neg": "-1"},
            "--seeds": {"word": "x", "backwards": "5-1"},
            "--scenario": {"unknown": "moon"},
            "--horizon": {"zero": "0", "neg": "-1", "nan": "nan", "not-multiple": "0.015"},
            "--workers": {"neg": "-1"},
            "--out": {"file": "{tmp}/a-file", "foreign": "{tmp}/foreign"},
        },
    ),
}

# name -> arguments after ``funnel-arm``: what one flag's bad value does not cover
EXTRA: dict[str, list[str]] = {
    "unknown-command": ["nonsense"],
    "evaluate-no-policy": ["evaluate", "--horizon", "0.1"],
    "evaluate-unknown-flag": ["evaluate", "--policy", "lqr", "--bogus"],
    "evaluate-filter-and-residual": [
        "evaluate",
        "--policy",
        "lqr",
        "--horizon",
        "0.1",
        "--residual",
        "{tmp}/bad.zip",
        "--filter",
        "predictive",
        "--out",
        "{tmp}/out",
    ],
    "evaluate-residual-bound-alone": ["evaluate", "--policy", "lqr", "--horizon", "0.1", "--residual-bound", "1"],
    "evaluate-oracle-both": ["evaluate", "--policy", "lqr", "--horizon", "0.1", "--no-oracle", "--solve-oracle"],
    "compare-retrain-timesteps-zero": ["compare", "--out", "{tmp}/out", "--retrain", "--retrain-timesteps", "0"],
    "compare-no-policies-no-agents": ["compare", "--policies", "--agents", "--no-plots", "--out", "{tmp}/out"],
    "compare-oracle-both": [
        "compare",
        "--policies",
        "lqr",
        "--agents",
        "--no-oracle",
        "--solve-oracle",
        "--out",
        "{tmp}/out",
    ],
    "compare-residual-bound-alone": [
        "compare",
        "--policies",
        "lqr",
        "--agents",
        "--residual-bound",
        "1",
        "--out",
        "{tmp}/out",
    ],
    "compare-ray-workers": ["compare", "--policies", "lqr", "--agents", "--workers", "1", "--out", "{tmp}/out"],
    "robustness-quick-and-levels": ["robustness", "--quick", "--levels", "2", "--out", "{tmp}/out"],
    "robustness-ray-bad": [
        "robustness",
        "--ray-address",
        "nowhere:1",
        "--quick",
        "--policies",
        "lqr",
        "--out",
        "{tmp}/out",
    ],
    "robustness-criterion-levels": [
        "robustness",
        "--policies",
        "lqr",
        "--criteria",
        "delay",
        "noise",
        "--levels",
        "2",
        "3",
        "4",
        "--out",
        "{tmp}/out",
    ],
    "attack-no-filter": ["attack", "--out", "{tmp}/out"],
    "attack-plant-grid-no-mismatch": [
        "attack",
        "--filter",
        "none",
        "--adversaries",
        "adv-bang",
        "--scenarios",
        "paper",
        "--plant-grid",
        "3",
        "--out",
        "{tmp}/out",
    ],
    "attack-learned-and-train": [
        "attack",
        "--filter",
        "none",
        "--learned",
        "{tmp}/bad.zip",
        "--train-learned",
        "5",
        "--out",
        "{tmp}/out",
    ],
    "oracle-no-out": ["oracle", "--policy", "lqr", "--horizon", "0.1"],
    "aggregate-no-runs": ["aggregate", "--out", "{tmp}/out"],
    "reproduce-sampled-dt": ["reproduce", "--mode", "sampled", "--dt", "0.007"],
    "reproduce-sampled-controllers": ["reproduce", "--mode", "sampled", "--controllers", "lin,pid"],
    "convert-agent-missing": ["convert-agent", "{tmp}/no.zip", "--out", "{tmp}/out"],
    "convert-agent-dir": ["convert-agent", "{tmp}/foreign", "--out", "{tmp}/out"],
    "convert-agent-no-out": ["convert-agent", "{tmp}/bad.zip"],
    "train-resume-missing": ["train", "--timesteps", "1", "--resume", "--out", "{tmp}/out"],
    "train-residual-bound-alone": ["train", "--timesteps", "1", "--residual-bound", "1", "--out", "{tmp}/out"],
    "train-filter-ppo": ["train", "--algo", "ppo", "--timesteps", "1", "--filter", "predictive", "--out", "{tmp}/out"],
    "sweep-ray-workers": [
        "sweep",
        "--algos",
        "ppo",
        "--seeds",
        "0",
        "--timesteps",
        "1",
        "--workers",
        "2",
        "--ray-address",
        "nowhere:1",
        "--out",
        "{tmp}/out",
    ],
    "tune-storage-and-dir": [
        "tune",
        "--trials",
        "1",
        "--storage",
        "sqlite:///{tmp}/s.db",
        "--study-dir",
        "{tmp}/study",
    ],
    "distill-ray-bad": ["distill", "--rounds", "1", "--ray-address", "nowhere:1", "--out", "{tmp}/out"],
}

RUNS_CSV = "algo,seed,final_mean_reward\nppo,0,1.0\n"  # too few rows to aggregate: its own message


def cases() -> dict[str, list[str]]:
    """Every case: ``name -> argv`` (with ``{tmp}`` for the case's temporary directory)."""
    out = {}
    for cmd, (base, flags) in COMMANDS.items():
        for flag, values in flags.items():
            for kind, value in values.items():
                out[f"{cmd} {flag} {kind}"] = [cmd, *base, flag, value]  # a "--x" value: the flag given none
    out.update(EXTRA)
    return out


def _fixtures(tmp: Path) -> None:
    (tmp / "a-file").write_text("x")
    (tmp / "foreign").mkdir()
    (tmp / "foreign" / "notes.txt").write_text("mine")
    (tmp / "bad.zip").write_bytes(b"not a zip file")
    (tmp / "runs.csv").write_text(RUNS_CSV)
    (tmp / "empty.csv").write_text("")


def run_case(argv: list[str], timeout: float) -> dict[str, object]:
    """Run ``funnel-arm ARGV`` in a fresh temporary directory: ``{"rc": ..., "stderr": ...}``."""
    with tempfile.TemporaryDirectory() as tmp:
        _fixtures(Path(tmp))
        args = [a.replace("{tmp}", tmp) for a in argv]
        env = {
            **os.environ,
            "PYTHONPATH": str(ROOT),
            "OMP_NUM_THREADS": "1",
            "PYTHONWARNINGS": "ignore",
            "TQDM_DISABLE": "1",
        }
        try:
            proc = subprocess.run(
                [sys.executable, "-m", "funnel_arm.cli", *args],
                cwd=ROOT,
                env=env,
                capture_output=True,
                text=True,
                timeout=timeout,
            )
        except subprocess.TimeoutExpired:
            return {"rc": "timeout", "stderr": ""}
        return {"rc": proc.returncode, "stderr": proc.stderr.replace(tmp, "{tmp}").replace(str(ROOT), "{root}")}


_PROGRESS = re.compile(r"\d+%\|[^|\n]*\|[^\r\n]*|\d+/\d+ jobs done, [\d.]+ s")
"""What differs from run to run by nature: a progress bar's line, the jobs done and the seconds so far."""


def _masked(case: dict) -> dict:
    return {**case, "stderr": _PROGRESS.sub("<progress>", case["stderr"])}


def diff(a: dict[str, dict], b: dict[str, dict]) -> list[str]:
    """One paragraph per case that differs between two snapshots (progress lines masked, :data:`_PROGRESS`)."""
    lines = []
    for name in sorted(set(a) | set(b)):
        if name not in a or name not in b:
            lines.append(f"{name}: only in {'the first' if name in a else 'the second'}")
        elif _masked(a[name]) != _masked(b[name]):
            lines.append(
                f"{name}:\n  - rc {a[name]['rc']}: {a[name]['stderr']!r}\n  + rc {b[name]['rc']}: {b[name]['stderr']!r}"
            )
    return lines


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, help="write the snapshot (JSON) here")
    p.add_argument("--diff", nargs=2, type=Path, metavar=("A", "B"), help="compare two snapshots")
    p.add_argument("--only", nargs="+", help="run the cases whose name starts with one of these")
    p.add_argument("--jobs", type=int, default=2, help="cases run at once (default 2)")
    p.add_argument("--timeout", type=float, default=120.0, help="seconds per case (default 120)")
    p.add_argument("--list", action="store_true", help="print the cases and exit")
    args = p.parse_args(argv)
    if args.diff:
        a, b = (json.loads(f.read_text()) for f in args.diff)
        lines = diff(a, b)
        print("\n".join(lines) if lines else f"{len(a)} cases, all equal")
        return 1 if lines else 0
    todo = {n: v for n, v in cases().items() if not args.only or any(n.startswith(o) for o in args.only)}
    if args.list:
        print("\n".join(f"{n}: {' '.join(v)}" for n, v in todo.items()), f"\n{len(todo)} cases", sep="")
        return 0
    if args.out is None:
        p.error("--out or --diff is required")
    with ThreadPoolExecutor(max(1, args.jobs)) as pool:
        results = dict(zip(todo, pool.map(lambda v: run_case(v, args.timeout), todo.values()), strict=True))
    args.out.write_text(json.dumps(results, indent=1, sort_keys=True) + "\n")
    slow = [n for n, r in results.items() if r["rc"] == "timeout"]
    print(f"{len(results)} cases into {args.out}" + (f"; timed out: {', '.join(slow)}" if slow else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
