"""Re-run a documented sample of the shipped results and report, per file, bit-equal or the largest difference.

The command line of :mod:`funnel_arm.experiments.verify` (``funnel-arm verify [--quick]``). Exit code 0
when every sample is bit-equal, 1 when one differs, 2 for a user error (a shipped file missing).
"""

from __future__ import annotations

import argparse
import time

from funnel_arm.experiments.verify import format_report, select_samples, verify

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``funnel-arm verify``."""
    parser.add_argument("--quick", action="store_true", help="the quick sample (under 2 min)")
    parser.add_argument("--list", action="store_true", help="print the sample (file, rows, command) and exit")


def run(args: argparse.Namespace) -> int:
    """``funnel-arm verify``: 0 if every sampled file is bit-equal, 1 if one differs."""
    from funnel_env import numerics

    samples = select_samples(args.quick)
    if args.list:
        for s in samples:
            print(f"{s.file}  [{s.name}]{'  (quick)' if s.quick else ''}\n    made by: {s.command}")
        return 0
    print(numerics.describe(), flush=True)
    t0 = time.time()
    reports = verify(samples, progress=lambda rep: print(format_report(rep), flush=True))
    bad = [r for r in reports if not r.equal]
    what = "quick sample" if args.quick else "full sample"
    if bad:
        print(
            f"verify ({what}): {len(bad)} of {len(reports)} samples differ from the shipped results "
            f"({time.time() - t0:.0f} s)"
        )
        return 1
    print(f"verify ({what}): all {len(reports)} samples bit-equal to the shipped results ({time.time() - t0:.0f} s)")
    return 0
