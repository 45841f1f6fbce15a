"""Shared helpers of the tests: optional extras, tiny hyperparameters, tiny trained agents, results without timings.

With only ``pip install -e .`` (gymnasium, numpy, scipy) the tests that need an optional extra are
skipped, each saying which extra to install (:func:`require`); the test files that import a missing test
tool (hypothesis, sympy) are not collected, as the report header says.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from types import ModuleType

import pytest

import funnel_env  # noqa: F401  # first: it pins the numerics before a test module imports numpy or torch


def _missing_test_tools() -> dict[str, list[str]]:
    """The missing test tools of the dev extra (hypothesis, sympy), each with the test files that import it."""
    import importlib.util
    import re

    missing = {}
    for tool in ("hypothesis", "sympy"):
        if importlib.util.find_spec(tool) is None:
            pattern = re.compile(rf"^(from|import) {tool}\b", re.M)
            here = Path(__file__).parent
            found = (f for f in here.rglob("test_*.py") if pattern.search(f.read_text()))
            missing[tool] = sorted(str(f.relative_to(here)) for f in found)
    return missing


_MISSING_TOOLS = _missing_test_tools()
collect_ignore = sorted({f for files in _MISSING_TOOLS.values() for f in files})


def pytest_report_header(config: pytest.Config) -> list[str]:
    """Say which test files are not collected for want of a test tool (``pip install -e '.[dev]'`` has them)."""
    return [f"{tool} is not installed: not collected: {' '.join(files)}" for tool, files in _MISSING_TOOLS.items()]


EXTRA_MODULES = {"rl": ("stable_baselines3", "torch", "yaml"), "plots": ("matplotlib",), "fast": ("numba",)}
EXTRA_MODULES["render"] = ("pygame",)
EXTRA_MODULES["opt"] = ("casadi",)
EXTRA_MODULES["stats"] = ("rliable",)
_OPT_POLICIES = {"mpc", "mpc-funnel"}  # the scripted policies that need the opt extra (casadi)


def _has(module: str) -> bool:
    import importlib.util

    return importlib.util.find_spec(module) is not None


def policy_params(names: object) -> list[object]:
    """``names`` sorted, as pytest parameters; those that need the opt extra skip without casadi, and are slow
    (the MPC solves a nonlinear program at every step)."""
    reason = "needs the opt extra (casadi): pip install 'funnel-arm[opt]'"
    skip = not _has("casadi")
    marks = {
        n: [pytest.mark.skipif(skip, reason=reason), pytest.mark.slow] if n in _OPT_POLICIES else []
        for n in sorted(names)
    }
    return [pytest.param(n, marks=m) for n, m in marks.items()]


def usable_policies(names: object) -> list[str]:
    """``names`` sorted, without those whose extra is not installed (``mpc`` without casadi)."""
    return [n for n in sorted(names) if _has("casadi") or n not in _OPT_POLICIES]


def require(extra: str) -> ModuleType:
    """Skip the calling test (or module) unless every module of the optional ``extra`` imports.

    Returns the first module of the extra.
    """
    mods = [
        pytest.importorskip(m, reason=f"needs the {extra} extra ({m}): pip install 'funnel-arm[{extra}]'")
        for m in EXTRA_MODULES[extra]
    ]
    return mods[0]


# small buffers and short rollouts so that a run of a few hundred steps takes seconds
TINY = {
    "sac": {"buffer_size": 2000, "learning_starts": 100, "batch_size": 64},
    "td3": {"buffer_size": 2000, "learning_starts": 100, "batch_size": 64},
    "ppo": {"n_envs": 2, "n_steps": 64, "batch_size": 64, "n_epochs": 2},
}


def tiny_hyperparams(tmp_path: Path, algo: str, **overrides: object) -> Path:
    """A copy of the shipped hyperparameters with tiny buffers and networks (and ``overrides``)."""
    require("rl")
    import yaml

    from train.config import load_hyperparams

    hp = load_hyperparams(algo)
    hp.update(TINY[algo])
    hp["policy_kwargs"] = "dict(net_arch=[16, 16])"
    hp.update(overrides)
    path = tmp_path / f"{algo}.yml"
    path.write_text(yaml.safe_dump({"FunnelArm-v0": hp}))
    return path


def tiny_agent(directory: Path, algo: str, steps: int, seed: int, name: str) -> Path:
    """Train a tiny agent (quality irrelevant) into ``directory/name``; returns its stem ``.../model``."""
    require("rl")
    from train.run_config import TrainConfig
    from train.trainer import train

    hp = tiny_hyperparams(directory, algo)
    return train(
        TrainConfig(algo=algo, scenario="random", timesteps=steps, seed=seed, hyperparams=hp, eval_freq=0),
        directory / name,
        progress_bar=False,
    )


@pytest.fixture(scope="session")
def rl_extra() -> None:
    """Skip the test unless the rl extra (stable-baselines3, torch, pyyaml) is installed."""
    require("rl")


@pytest.fixture(scope="session")
def make_tiny_hyperparams() -> Callable[..., Path]:
    """:func:`tiny_hyperparams` (skips without the rl extra)."""
    require("rl")
    return tiny_hyperparams


@pytest.fixture(scope="session")
def make_tiny_agent() -> Callable[..., Path]:
    """:func:`tiny_agent` (skips without the rl extra)."""
    require("rl")
    return tiny_agent


# -- results ----------------------------------------------------------------------------------------
def results_of(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    """The header and rows of a results CSV file without its timing columns (:data:`funnel_env.metrics.TIMING_COLUMNS`).

    What two runs of the same results agree on: compare these, not the files' bytes.
    """
    import csv

    from funnel_env.metrics import TIMING_COLUMNS, without_timing

    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        rows = [without_timing(r) for r in reader]
    return [c for c in reader.fieldnames or [] if c not in TIMING_COLUMNS], rows


# -- the command line --------------------------------------------------------------------------------
def assert_user_error(rc: int, err: str, *words: str) -> str:
    """Exit code 2 and exactly one line on stderr (no traceback) containing every one of ``words``."""
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1, (rc, err)
    for w in words:
        assert w in lines[0], (w, lines[0])
    assert "Traceback" not in err
    return lines[0]


@pytest.fixture
def cli(capsys: pytest.CaptureFixture[str]) -> Callable[[list[str]], tuple[int, str, str]]:
    """``cli(argv)`` runs ``funnel-arm ARGV`` in-process: (exit code, stdout, stderr).

    Parser errors leave through ``SystemExit``; their code is returned like the others.
    """
    from funnel_arm.cli import main

    def run(argv: list[str]) -> tuple[int, str, str]:
        try:
            rc = main(argv)
        except SystemExit as exc:
            rc = exc.code
        cap = capsys.readouterr()
        return rc, cap.out, cap.err

    return run


@pytest.fixture(name="user_error")
def user_error_fixture() -> Callable[..., str]:
    """:func:`assert_user_error`."""
    return assert_user_error


@pytest.fixture
def ctrl_c_raises() -> object:
    """Python's own SIGINT handler (``KeyboardInterrupt``) for one test, restored after it.

    A process started in the background by a non-interactive shell inherits SIGINT ignored, and Python
    then keeps it ignored; the tests that send themselves a Ctrl-C need the handler a terminal gives.
    """
    import signal

    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
