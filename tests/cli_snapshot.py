"""Snapshot every study command's output, to check that a refactoring changes none of it.

Not a test (pytest does not collect it): a script, run once on the tree before a change and once after::

    python tests/cli_snapshot.py --out /tmp/snap-before      # on the old tree
    python tests/cli_snapshot.py --out /tmp/snap-after       # on the new tree
    python tests/cli_snapshot.py --diff /tmp/snap-before /tmp/snap-after

Each case runs one ``funnel-arm`` command (compare, evaluate, robustness --quick, reproduce, aggregate,
oracle) into its own directory and keeps its stdout, stderr, exit code and every file it wrote.
``--diff`` compares two snapshots byte for byte, after masking what differs from run to run by nature:
wall times (the ``*_s``/``*time*``/``wall*`` columns of CSV and JSON files, ``in 12.3 s``-style figures and
episodes/s in the printed text, the rows of printed tables named ``wall*`` or ``*_s``, and the progress lines
``k/N jobs done``, printed every 10 s, but the last), the CPU times per control step
(:data:`funnel_env.metrics.TIMING_COLUMNS`, in files and in printed and Markdown tables), the absolute output
paths and the PNG figures' bytes
(compared by presence only: matplotlib writes its version into them). It prints every file that differs and
exits 1 if any does.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import io
import json
import os
import re
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this tree's packages, as in the cases it runs
from funnel_env.metrics import TIMING_COLUMNS  # noqa: E402

# name -> the arguments after ``funnel-arm``; ``{out}`` is the case's output directory
CASES: dict[str, list[str]] = {
    "compare": ["compare", "--out", "{out}/results"],
    "evaluate-lin": [
        "evaluate",
        "--policy",
        "funnel-lin",
        "--scenario",
        "random",
        "--episodes",
        "5",
        "--out",
        "{out}/eval",
    ],
    "evaluate-sac-filtered": [
        "evaluate",
        "--policy",
        "sac",
        "--scenario",
        "mismatch",
        "--episodes",
        "3",
        "--filter",
        "predictive",
        "--out",
        "{out}/eval",
    ],
    "evaluate-random-robust": [
        "evaluate",
        "--policy",
        "random",
        "--scenario",
        "mismatch",
        "--episodes",
        "2",
        "--filter",
        "robust",
        "--no-oracle",
    ],
    "evaluate-bad-dt": ["evaluate", "--policy", "funnel-lin", "--dt", "-1"],
    "robustness-quick": ["robustness", "--quick", "--workers", "2", "--out", "{out}/rob"],
    "reproduce": ["reproduce", "--out", "{out}/repro"],
    "reproduce-sampled": [
        "reproduce",
        "--mode",
        "sampled",
        "--dt",
        "0.01",
        "--controllers",
        "lin,naive,lqr",
        "--out",
        "{out}/repro",
    ],
    "aggregate": ["aggregate", "--runs-csv", "docs/results/seeds/runs.csv", "--reps", "200", "--out", "{out}/agg"],
    "oracle-read": ["oracle", "--scenario", "random", "--episodes", "3", "--out", "{out}/oracle"],
    "attack-bad": ["attack", "--filter", "nope", "--out", "{out}/attack"],
}

_TIME_COLUMN = re.compile(r"(^|_)(time|wall|seconds|elapsed|solve_s|train_s|walltime)|_s$|time_", re.I)
_TIME_TEXT = re.compile(
    r" *\d+(\.\d+)?\s*(s|ms|min|seconds)\b|\d+:\d\d(:\d\d)?|\d+(\.\d+)?it/s|\d+(\.\d+)?s/it|\d+(\.\d+)? episodes/s"
)
_TIMED_ROW = re.compile(r"^(wall\w*|\w+_s)$")
"""The name of a row of wall times in a printed table (``wall_s`` of ``funnel-arm reproduce``)."""
_PROGRESS = re.compile(r"^\s*(\d+)/(\d+) jobs done,\s*<T>$")
"""A progress line, printed every 10 s of wall time (how many depends on the machine's speed) and at the end."""


def run_cases(out: Path, only: list[str] | None) -> None:
    """Run every case (or the named ones) into ``out/NAME/``."""
    root = Path(__file__).resolve().parents[1]
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", TQDM_DISABLE="1")
    for name, argv in CASES.items():
        if only and name not in only:
            continue
        case = out / name
        case.mkdir(parents=True, exist_ok=False)
        args = [a.format(out=case) for a in argv]
        proc = subprocess.run(
            [sys.executable, "-m", "funnel_arm", *args], cwd=root, env=env, capture_output=True, text=True
        )
        (case / "_stdout.txt").write_text(proc.stdout)
        (case / "_stderr.txt").write_text(proc.stderr)
        (case / "_rc.txt").write_text(f"{proc.returncode}\n")
        print(f"{name}: exit {proc.returncode}", flush=True)


def _timed(column: str) -> bool:
    """A column of times: wall times (by its name) or the CPU times per control step."""
    return column in TIMING_COLUMNS or bool(_TIME_COLUMN.search(column))


def _mask_table_line(line: str, header: list[int] | int | None) -> tuple[str, list[int] | int | None]:
    """Mask the timing cells of a printed (aligned) or Markdown table; ``header``: what the table's header said."""
    body = line.rstrip("\n")
    if line.startswith("|"):
        cells = body.split("|")
        if any(c.strip() in TIMING_COLUMNS for c in cells):
            return line, [i for i, c in enumerate(cells) if c.strip() in TIMING_COLUMNS]
        if isinstance(header, list) and not set(body) <= set("|-"):
            cells = [" <T> " if i in header else c for i, c in enumerate(cells)]
            return "|".join(cells) + "\n", header
        return line, header if body else None
    words = body.split()
    if TIMING_COLUMNS[0] in words:  # an aligned table: the timing columns are its last
        at = body.index(TIMING_COLUMNS[0])
        return body[:at] + " ".join(TIMING_COLUMNS) + "\n", at
    if isinstance(header, int) and body.strip():
        return body[:header].rstrip() + " <T>\n", header
    return line, None


def _mask_text(text: str, case: Path) -> str:
    text = _TIME_TEXT.sub("<T>", text.replace(str(case), "<OUT>"))
    lines = []
    header: list[int] | int | None = None
    for line in text.splitlines(keepends=True):
        key = line.split(maxsplit=1)[0] if line.strip() else ""
        progress = _PROGRESS.match(line.rstrip("\n"))
        if progress and progress.group(1) != progress.group(2):  # the last one (N/N) is kept
            continue
        line, header = _mask_table_line(line, header)
        lines.append(f"{key} <T>\n" if _TIMED_ROW.match(key) else line)
    return "".join(lines)


def _mask_csv(text: str) -> str:
    rows = list(csv.reader(io.StringIO(text)))
    if not rows:
        return text
    timed = [i for i, col in enumerate(rows[0]) if _timed(col)]
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    for k, row in enumerate(rows):
        writer.writerow(["<T>" if (k and i in timed) else v for i, v in enumerate(row)])
    return buf.getvalue()


def _mask_json(value):
    if isinstance(value, dict):
        return {k: ("<T>" if _timed(k) else _mask_json(v)) for k, v in value.items()}
    if isinstance(value, list):
        return [_mask_json(v) for v in value]
    return value


def _normalised(path: Path, case: Path) -> bytes:
    if path.suffix in {".png", ".pdf", ".svg"}:
        return b"<figure>"
    raw = path.read_bytes()
    if path.suffix in {".npz", ".zip", ".pkl"}:
        return hashlib.sha256(raw).hexdigest().encode()
    text = raw.decode("utf-8", errors="replace").replace(str(case), "<OUT>")
    if path.suffix == ".csv":
        return _mask_csv(text).encode()
    if path.suffix == ".json":
        return json.dumps(_mask_json(json.loads(text)), sort_keys=True, indent=1).encode()
    return _mask_text(text, case).encode()


def snapshot(out: Path) -> dict[str, bytes]:
    """Every file of a snapshot, masked, keyed by its path relative to ``out``."""
    files = {}
    for case in sorted(p for p in out.iterdir() if p.is_dir()):
        for path in sorted(case.rglob("*")):
            if path.is_file() and not path.name.startswith(".") and ".lock" not in path.name:
                files[str(path.relative_to(out))] = _normalised(path, case)
    return files


def diff(before: Path, after: Path) -> int:
    """Print every file that differs between two snapshots; 1 if any does, else 0."""
    a, b = snapshot(before), snapshot(after)
    bad = 0
    for key in sorted(set(a) | set(b)):
        if key not in a or key not in b:
            print(f"only in {'after' if key in b else 'before'}: {key}")
            bad += 1
        elif a[key] != b[key]:
            print(f"differs: {key}")
            bad += 1
    print(f"{len(set(a) | set(b))} files compared, {bad} differ")
    return 1 if bad else 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, help="snapshot directory to write (must not exist)")
    parser.add_argument("--only", nargs="+", choices=sorted(CASES), help="run only these cases")
    parser.add_argument("--diff", nargs=2, type=Path, metavar=("BEFORE", "AFTER"), help="compare two snapshots")
    args = parser.parse_args()
    if args.diff:
        return diff(*args.diff)
    if not args.out:
        parser.error("give --out DIR or --diff BEFORE AFTER")
    run_cases(args.out, args.only)
    return 0


if __name__ == "__main__":
    sys.exit(main())
