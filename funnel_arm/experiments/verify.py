"""``funnel-arm verify``: re-run a documented sample of the shipped results and compare them number by number.

The sample is one table, :data:`SAMPLES`: each entry names a shipped file, the function that
regenerates some of its rows (the same library call as the command that made the file, shown in
``command``), the columns that identify a row and the columns compared. Every sample runs in a fresh
temporary directory; its rows are written by the same CSV writer as the shipped file and compared cell
by cell. A cell is *bit-equal* when its text is the same (floats are written with ``repr``, which
round-trips), otherwise its difference is the relative difference ``|a - b| / max(|a|, |b|)`` of the
two numbers (infinite for text that differs or a row that is missing). Timing and wall-clock columns
(:func:`skipped_column`) are never compared.

The quick sample (``quick=True``) is the subset that runs in about a minute on one core; the full one adds
whole scenarios, more levels and seeds (several minutes).
"""

from __future__ import annotations

import csv
import math
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

__all__ = [
    "ROOT",
    "TIMING_PREFIXES",
    "WALL_CLOCK_COLUMNS",
    "Sample",
    "SAMPLES",
    "FileReport",
    "skipped_column",
    "compare_files",
    "select_samples",
    "verify",
]

ROOT = Path(__file__).resolve().parents[2]
"""The project's root: the shipped files of :data:`SAMPLES` are relative to it."""

TIMING_PREFIXES = ("cpu_us",)
"""Columns whose name starts so are timings (CPU time per step): never compared."""

WALL_CLOCK_COLUMNS = frozenset(
    {"solve_time", "step_time_median", "step_time_max", "wall_time_s", "time_to_success_s", "seconds"}
)
"""Wall-clock columns: never compared."""


def skipped_column(name: str) -> bool:
    """True for a timing or wall-clock column (:data:`TIMING_PREFIXES`, :data:`WALL_CLOCK_COLUMNS`)."""
    return name.startswith(TIMING_PREFIXES) or name in WALL_CLOCK_COLUMNS


@dataclass(frozen=True)
class Sample:
    """One entry of the sample: a shipped file and how to regenerate some of its rows.

    Attributes
    ----------
    name : str
        A short label (the report's first column).
    file : str
        The shipped CSV file, relative to :data:`ROOT`.
    key : tuple of str
        The columns that identify a row (the regenerated rows are looked up by them).
    regenerate : callable
        ``regenerate(work)`` writes the regenerated file into the empty directory ``work`` and returns its
        path; the rows it holds are compared with the shipped rows of the same key.
    command : str
        The command that makes the whole shipped file (documentation; ``regenerate`` runs a slice of it).
    columns : tuple of str, optional
        The compared columns (default: every column of the shipped file except the key and
        :func:`skipped_column`).
    quick : bool
        Part of the quick sample.
    """

    name: str
    file: str
    key: tuple[str, ...]
    regenerate: Callable[[Path], Path]
    command: str
    columns: tuple[str, ...] | None = None
    quick: bool = False


@dataclass
class FileReport:
    """The outcome of one sample.

    Attributes
    ----------
    sample : Sample
    rows : int
        Regenerated rows compared.
    cells : int
        Cells compared.
    differing : int
        Cells that are not bit-equal.
    max_rel_diff : float
        The largest relative difference (0.0 when bit-equal; ``inf`` for differing text or a missing row).
    worst : str
        Where the largest difference is (row key and column), empty when bit-equal.
    seconds : float
        Wall time of the regeneration.
    """

    sample: Sample
    rows: int = 0
    cells: int = 0
    differing: int = 0
    max_rel_diff: float = 0.0
    worst: str = ""
    seconds: float = 0.0

    @property
    def equal(self) -> bool:
        """True if every compared cell is bit-equal (and at least one row was compared)."""
        return self.rows > 0 and self.differing == 0


def _read(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        return list(reader.fieldnames or []), list(reader)


def _rel(a: str, b: str) -> float:
    try:
        x, y = float(a), float(b)
    except ValueError:
        return math.inf
    if math.isnan(x) and math.isnan(y):
        return 0.0
    scale = max(abs(x), abs(y))
    return math.inf if not math.isfinite(scale) else abs(x - y) / scale


def compare_files(
    shipped: Path, regenerated: Path, key: Sequence[str], columns: Sequence[str] | None = None
) -> tuple[int, int, int, float, str]:
    """Compare the rows of ``regenerated`` with the rows of ``shipped`` that have the same key.

    Parameters
    ----------
    shipped, regenerated : Path
        CSV files.
    key : sequence of str
        The columns that identify a row.
    columns : sequence of str, optional
        The compared columns (default: the shipped file's, except ``key`` and :func:`skipped_column`).

    Returns
    -------
    tuple
        ``(rows, cells, differing cells, largest relative difference, where)``.

    Raises
    ------
    ValueError
        A key column missing from either file, or a key that is not unique in the shipped file.
    """
    head, rows = _read(shipped)
    _, new_rows = _read(regenerated)
    for k in key:
        if k not in head:
            raise ValueError(f"{shipped}: no column {k!r} (the sample's key)")
    cols = [c for c in (columns or head) if c not in key and not skipped_column(c)]
    index: dict[tuple[str, ...], dict[str, str]] = {}
    for r in rows:
        k = tuple(r[c] for c in key)
        if k in index:
            raise ValueError(f"{shipped}: the key {dict(zip(key, k, strict=True))} is not unique")
        index[k] = r
    n_rows = n_cells = n_diff = 0
    worst, where = 0.0, ""
    for r in new_rows:
        k = tuple(r.get(c, "") for c in key)
        n_rows += 1
        old = index.get(k)
        label = ", ".join(f"{c}={v}" for c, v in zip(key, k, strict=True))
        if old is None:
            n_diff += 1
            if worst < math.inf or not where:
                worst, where = math.inf, f"{label}: no such row in the shipped file"
            continue
        for c in cols:
            n_cells += 1
            a, b = old.get(c) or "", r.get(c) or ""  # a column the regenerated file lacks is empty there
            if a == b:
                continue
            d = _rel(a, b)
            n_diff += 1
            if d > worst or not where:
                worst, where = d, f"{label}, {c}: shipped {a!r}, now {b!r}"
    return n_rows, n_cells, n_diff, worst, where


# --- the regenerating functions -------------------------------------------------------------------


def _compare_rows(scenarios: tuple[str, ...]) -> Callable[[Path], Path]:
    def run(work: Path) -> Path:
        from funnel_arm.experiments.compare import CompareConfig, compare
        from runner.agents import AGENTS_DIR

        names = ("sac_robust_filtered", "sac_filtered", "sac_residual_filtered", "ppo_robust_filtered")
        agents = [AGENTS_DIR / f"{n}.zip" for n in names]
        compare(CompareConfig(("funnel-lin",), tuple(agents), tuple(scenarios)), work / "compare")
        return work / "compare" / "benchmark.csv"

    return run


def _robustness(policies: tuple[str, ...], criterion: str, values: tuple[float, ...]) -> Callable[[Path], Path]:
    def run(work: Path) -> Path:
        from funnel_arm.experiments.robustness import RobustnessConfig, run_robustness

        levels = [f"{criterion}={','.join(f'{v:g}' for v in values)}"]
        out = work / "robustness"
        config = RobustnessConfig(policies, (criterion,), tuple(levels), map_grid=False)
        run_robustness(config, out, workers=0, progress=None)
        return out / "robustness.csv"

    return run


def _oracle(episodes: tuple[tuple[str, int], ...]) -> Callable[[Path], Path]:
    def run(work: Path) -> Path:
        from baselines.oracle import ORACLE_KEYS
        from funnel_arm.experiments.oracle import solve_episode
        from runner.files import write_csv

        rows = [solve_episode(sc, seed, 0.01, None)[0] for sc, seed in episodes]
        write_csv(work / "oracle.csv", rows, ORACLE_KEYS)
        return work / "oracle.csv"

    return run


def _reference_runs(seeds: dict[str, list[int]], what: str, reference: str = "funnel-lin") -> Callable[[Path], Path]:
    """The reference policy's rows of a ``compare --runs`` evaluation (``what``: ``episodes`` or ``runs``)."""

    def run(work: Path) -> Path:
        from funnel_arm.experiments.sweep import RUNS_COLUMNS, evaluate_run
        from runner.files import write_csv

        value = evaluate_run(reference, reference, seeds, 0.01, None)
        if what == "runs":
            rows = [
                {"algo": reference, "seed": None, "scenario": sc, **res["summary"], "run": ""}
                for sc, res in value.items()
            ]
            write_csv(work / "runs.csv", rows, RUNS_COLUMNS, lineterminator="\n")
            return work / "runs.csv"
        rows = [
            {"algo": reference, "seed": None, "scenario": sc, "episode_seed": s, **ep}
            for sc, res in value.items()
            for s, ep in zip(res["seeds"], res["episodes"], strict=True)
        ]
        write_csv(work / "episodes.csv", rows, list(dict.fromkeys(k for r in rows for k in r)), lineterminator="\n")
        return work / "episodes.csv"

    return run


def _mpc(episodes: tuple[tuple[str, int], ...]) -> Callable[[Path], Path]:
    def run(work: Path) -> Path:
        from funnel_arm.experiments.oracle import POLICY_KEYS, policy_episode
        from runner.files import write_csv

        rows = [policy_episode("mpc", sc, seed, 0.01, None) for sc, seed in episodes]
        write_csv(work / "episodes.csv", rows, list(dict.fromkeys([*POLICY_KEYS, *rows[0]])))
        return work / "episodes.csv"

    return run


def _compare_runs_seeds(full: bool) -> dict[str, list[int]]:
    from funnel_arm.experiments.compare import SCENARIO_ORDER, scenario_seeds

    if full:
        return {sc: scenario_seeds(sc, 100, 20) for sc in SCENARIO_ORDER}
    return {"paper": scenario_seeds("paper", 100, 20), "mismatch": scenario_seeds("mismatch", 100, 20)[:5]}


_SEEDS_CMD = "funnel-arm compare --runs runs-long --out docs/results/seeds-long (its funnel-lin rows)"
_ROB_CMD = "funnel-arm robustness --out docs/results/robustness"
_ROB_COLUMNS = ("episodes", "success_rate", "rms_error", "violation_fraction", "beta_exit_fraction", "max_abs_u")

SAMPLES: tuple[Sample, ...] = (
    Sample(
        "compare: benchmark rows (paper)",
        "docs/results/compare-robust/benchmark.csv",
        ("policy", "scenario"),
        _compare_rows(("paper",)),
        "funnel-arm compare --out results --agents train/agents/sac_robust_filtered.zip "
        "train/agents/sac_filtered.zip train/agents/sac_residual_filtered.zip train/agents/ppo_robust_filtered.zip "
        "--policies funnel-lin",
        quick=True,
    ),
    Sample(
        "compare: benchmark rows (long, random, mismatch)",
        "docs/results/compare-robust/benchmark.csv",
        ("policy", "scenario"),
        _compare_rows(("long", "random", "mismatch")),
        "(as above)",
    ),
    Sample(
        "robustness: sac, mismatch_l 0.33 and 1.25",
        "docs/results/robustness/robustness.csv",
        ("policy", "criterion", "value"),
        _robustness(("sac",), "mismatch_l", (0.33, 1.25)),
        _ROB_CMD,
        _ROB_COLUMNS,
        quick=True,
    ),
    Sample(
        "robustness: sac_robust_filtered, mismatch_l 1.25",
        "docs/results/robustness/robustness.csv",
        ("policy", "criterion", "value"),
        _robustness(("sac_robust_filtered",), "mismatch_l", (1.25,)),
        _ROB_CMD,
        _ROB_COLUMNS,
        quick=True,
    ),
    Sample(
        "robustness: sac, sac_robust_filtered, delay 0-8",
        "docs/results/robustness/robustness.csv",
        ("policy", "criterion", "value"),
        _robustness(("sac", "sac_robust_filtered"), "delay", (0, 2, 4, 8)),
        _ROB_CMD,
        _ROB_COLUMNS,
    ),
    Sample(
        "oracle: mismatch seed 2000000",
        "docs/results/oracle/oracle.csv",
        ("scenario", "seed", "dt", "horizon"),
        _oracle((("mismatch", 2000000),)),
        "funnel-arm oracle --scenario mismatch --episodes 20 --workers 2 --out docs/results/oracle",
        quick=True,
    ),
    Sample(
        "oracle: long 2000000, random 2000000-2000001, mismatch 2000001",
        "docs/results/oracle/oracle.csv",
        ("scenario", "seed", "dt", "horizon"),
        _oracle((("long", 2000000), ("random", 2000000), ("random", 2000001), ("mismatch", 2000001))),
        "funnel-arm oracle --scenario S --episodes N --workers 2 --out docs/results/oracle",
    ),
    Sample(
        "compare --runs: funnel-lin episodes (paper, 5 of mismatch)",
        "docs/results/seeds-long/episodes.csv",
        ("algo", "seed", "scenario", "episode_seed"),
        _reference_runs(_compare_runs_seeds(False), "episodes"),
        _SEEDS_CMD,
        quick=True,
    ),
    Sample(
        "compare --runs: funnel-lin episodes (every scenario)",
        "docs/results/seeds-long/episodes.csv",
        ("algo", "seed", "scenario", "episode_seed"),
        _reference_runs(_compare_runs_seeds(True), "episodes"),
        _SEEDS_CMD,
    ),
    Sample(
        "compare --runs: funnel-lin summary rows",
        "docs/results/seeds-long/runs.csv",
        ("algo", "seed", "scenario"),
        _reference_runs(_compare_runs_seeds(True), "runs"),
        _SEEDS_CMD,
    ),
    Sample(
        "mpc: mismatch seed 2000000",
        "docs/results/mpc/episodes.csv",
        ("policy", "scenario", "seed", "dt"),
        _mpc((("mismatch", 2000000),)),
        "funnel-arm oracle --policy mpc --scenario mismatch --episodes 20 --workers 3 --out docs/results/mpc",
    ),
)
"""The documented sample of the shipped results (``funnel-arm verify``; ``quick`` marks the quick subset)."""


def select_samples(quick: bool, samples: Sequence[Sample] = SAMPLES) -> list[Sample]:
    """The quick subset (``quick``) or every sample."""
    return [s for s in samples if s.quick or not quick]


def verify(
    samples: Sequence[Sample],
    root: str | Path | None = None,
    progress: Callable[[FileReport], None] | None = None,
) -> list[FileReport]:
    """Regenerate each sample in a temporary directory and compare it with its shipped file.

    Parameters
    ----------
    samples : sequence of Sample
        What to check (:func:`select_samples`).
    root : path, optional
        The directory the samples' files are relative to (default :data:`ROOT`, the project's root).
    progress : callable, optional
        Called with each sample's report as soon as it is done.

    Returns
    -------
    list of FileReport
        One per sample, in order.

    Raises
    ------
    ValueError
        A shipped file that is missing (naming it).
    """
    root = Path(ROOT if root is None else root)
    for s in samples:
        if not (root / s.file).is_file():
            raise ValueError(f"{root / s.file}: shipped file not found (sample {s.name!r})")
    reports = []
    for s in samples:
        t0 = time.perf_counter()
        with tempfile.TemporaryDirectory(prefix="funnel-arm-verify-") as tmp:
            produced = s.regenerate(Path(tmp))
            rows, cells, diff, worst, where = compare_files(root / s.file, produced, s.key, s.columns)
        rep = FileReport(s, rows, cells, diff, worst, where, time.perf_counter() - t0)
        reports.append(rep)
        if progress is not None:
            progress(rep)
    return reports


def format_report(rep: FileReport) -> str:
    """One line: the sample, its file, bit-equal or the largest relative difference and where."""
    if rep.equal:
        verdict = f"bit-equal ({rep.rows} rows, {rep.cells} cells)"
    elif rep.rows == 0:
        verdict = "DIFFERENT: no rows regenerated"
    else:
        verdict = (
            f"DIFFERENT: {rep.differing} of {rep.cells} cells, largest relative difference "
            f"{rep.max_rel_diff:.3g} ({rep.worst})"
        )
    return f"{rep.sample.file}  [{rep.sample.name}]  {verdict}  {rep.seconds:.0f} s"
