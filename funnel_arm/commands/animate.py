"""``funnel-arm animate``: one episode of several policies side by side, as an animated GIF or WebP.

The frames are the env's own ``rgb_array`` renderer (:mod:`funnel_env.rendering`, the ``render`` extra);
the file is written by :func:`funnel_arm.plots.write_animation` (Pillow, which the ``plots`` extra brings).
The README's animation is ``funnel-arm animate --out docs/figures/paper.gif``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from funnel_arm.commands.argtypes import finite_float, int_at_least
from funnel_env.scenarios import SCENARIOS

__all__ = ["PARAM_FLAGS", "add_arguments", "run"]

PARAM_FLAGS = {"policy": "--policies", "factory": "--policies"}
"""The flags of the library's parameters that are spelled otherwise (the rest: each option's ``dest``)."""

ANIMATION_SUFFIXES = (".gif", ".webp")
"""The file types that ``--out`` may name."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``funnel-arm animate``."""
    parser.add_argument("--out", type=Path, required=True, help="the animation file, NAME.gif or NAME.webp")
    parser.add_argument(
        "--policies",
        default="mpc,funnel-lin",
        help="comma-separated policies side by side: scripted names, shipped agents' names or saved agents' "
        "paths (default mpc,funnel-lin)",
    )
    parser.add_argument("--scenario", choices=sorted(SCENARIOS), default="paper")
    parser.add_argument("--seed", type=int_at_least(0), default=0, help="the episode's seed, >= 0 (default 0)")
    parser.add_argument(
        "--every", type=int_at_least(1), default=3, help="keep every N-th control step's frame (default 3)"
    )
    parser.add_argument(
        "--scale", type=finite_float(0.0, hi=1.0), default=0.5, help="panel size over the frame's, in (0, 1]"
    )


def run(args: argparse.Namespace) -> int:
    """Run ``funnel-arm animate``: check every flag, record each policy's episode, write the file."""
    from funnel_env.extras import require_extra
    from runner.files import atomic_write, probe_write
    from runner.rollout import policy_reference, resolve_policy

    out: Path = args.out
    if out.suffix.lower() not in ANIMATION_SUFFIXES:
        raise ValueError(f"--out must end in {' or '.join(ANIMATION_SUFFIXES)}, got {str(out)!r}")
    if out.is_dir():
        raise ValueError(f"--out {str(out)!r} is a directory; give a file NAME.gif or NAME.webp")
    if not out.parent.is_dir():
        raise ValueError(f"--out: the directory {str(out.parent)!r} does not exist")
    probe_write(out.parent)
    names = [p.strip() for p in args.policies.split(",") if p.strip()]
    if not names:
        raise ValueError("--policies must name at least one policy")
    require_extra("pygame", "PIL", what="the animation")
    refs = [policy_reference(n) for n in names]
    specs = [resolve_policy(ref, label) for label, ref in refs]

    from funnel_arm.experiments.animate import record_frames
    from funnel_arm.plots import write_animation

    recordings = []
    for spec in specs:
        rec = record_frames(spec, args.scenario, args.seed, args.every)
        print(f"{rec.label:<24s} {len(rec.frames):4d} frames  success {rec.success!s:<5s}  rms {rec.rms_error:.3e}")
        recordings.append(rec)
    dt = float(recordings[0].times[1] - recordings[0].times[0]) if len(recordings[0].times) > 1 else 0.01
    # written beside --out and moved into place: never a half-written file
    atomic_write(out, lambda tmp: write_animation(recordings, tmp, fps=1.0 / dt, scale=args.scale))
    print(f"wrote {out} ({out.stat().st_size / 1024:.0f} KiB)")
    return 0
