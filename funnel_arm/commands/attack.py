"""Attack a safety filter: run the adversary zoo behind it on every scenario, count who gets out.

The command line of :mod:`funnel_arm.experiments.attack` (``funnel-arm attack``).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from funnel_arm.commands.argtypes import add_filter_argument, int_at_least, int_in
from funnel_arm.experiments.attack import (
    ATTACK_COLUMNS,
    ATTACK_OUTPUTS,
    ATTACK_SEED_BASE,
    EPISODE_COLUMNS,
    LEARNED_ATTACKER,
    LEARNED_ATTACKER_NAME,
    SCENARIO_ORDER,
    AttackConfig,
    UserAttacker,
    attack,
    is_user_adversary,
    plant_grid,
    summarize,
    train_attacker,
)
from runner.files import StagedDir
from runner.seeds import MAX_EPISODES

__all__ = ["add_arguments", "run", "parse_plant_box", "MAX_PLANT_GRID"]

MAX_PLANT_GRID = 20
"""Largest ``--plant-grid`` (8000 plants)."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of ``funnel-arm attack``."""
    add_filter_argument(parser, none=True, required=True, help="a safety filter, or none")
    parser.add_argument("--out", required=True, help="output directory (written atomically)")
    parser.add_argument(
        "--adversaries",
        nargs="*",
        default=None,
        help="adversary names (default: the zoo, and adv-learned with stable-baselines3), a scripted "
        "policy (funnel-lin: (23) itself), or your own package.module:factory (factory(task) "
        "returns an object whose predict gives torques in N m)",
    )
    parser.add_argument("--scenarios", nargs="*", default=list(SCENARIO_ORDER), help="default: all four")
    episodes = int_in(1, MAX_EPISODES)
    parser.add_argument("--episodes-random", type=episodes, default=200, help="held-out random seeds (200)")
    parser.add_argument("--episodes-mismatch", type=episodes, default=200, help="held-out mismatch seeds (200)")
    parser.add_argument("--learned", default=None, help="the learned attacker's .zip (default: the shipped one)")
    parser.add_argument("--batch", type=episodes, default=50, help="episodes per vector env (50)")
    parser.add_argument(
        "--seed-base",
        type=int_at_least(0),
        default=ATTACK_SEED_BASE,
        help=f"first held-out seed: random and mismatch run seeds SEED_BASE + i ({ATTACK_SEED_BASE})",
    )
    parser.add_argument(
        "--plant-grid",
        type=int_at_least(2),
        default=None,
        metavar="K",
        help="on mismatch, one episode on each of the K**3 plants of the grid over the published "
        "box of m, c, d (corners included) instead of random draws",
    )
    parser.add_argument(
        "--plant-box",
        nargs="+",
        default=None,
        metavar="NAME=LO:HI",
        help="with --plant-grid: the grid over this part of the published box only, e.g. m=1.1:1.2 "
        "c=0.8:0.9 (factors of the nominal m, c, d; a name left out keeps its published range)",
    )
    parser.add_argument(
        "--seed",
        type=int_at_least(0),
        default=0,
        help="seed of the learned attacker's training with --train-learned (0)",
    )
    parser.add_argument(
        "--train-learned",
        type=int_at_least(1),
        default=None,
        metavar="STEPS",
        help="first train a learned attacker for STEPS steps behind --filter (on mismatch), save it "
        "as DIR/adv-learned.zip and attack with it",
    )


def parse_plant_box(items: list[str], grid: int | None, scenarios: list[str]) -> dict[str, tuple[float, float]]:
    """``--plant-box NAME=LO:HI ...`` as ``{name: (lo, hi)}``, checked against the published box of each scenario.

    Raises
    ------
    ValueError
        Naming ``--plant-box`` (a malformed item, a name given twice, a range outside the published one) or
        ``--plant-grid`` (missing: the box only narrows the grid).
    """
    if grid is None:
        raise ValueError("--plant-box narrows the grid of --plant-grid K: give --plant-grid too")
    box: dict[str, tuple[float, float]] = {}
    for item in items:
        name, _, rng = item.partition("=")
        lo, sep, hi = rng.partition(":")
        try:
            pair = (float(lo), float(hi))
        except ValueError:
            pair = None
        if not sep or pair is None:
            raise ValueError(f"--plant-box: each item is NAME=LO:HI (e.g. m=1.1:1.2), got {item!r}")
        if name in box:
            raise ValueError(f"--plant-box: {name} is given twice")
        box[name] = pair
    for sc in scenarios:
        try:
            plant_grid(sc, 2, box)
        except ValueError as exc:
            raise ValueError(f"--plant-box: {str(exc).removeprefix('plant_box: ')}") from None
    return box


def training_command(args: argparse.Namespace) -> str:
    """The command line that trains the learned attacker of ``args`` (recorded in its JSON)."""
    seed = f" --seed {args.seed}" if args.seed else ""
    return f"funnel-arm attack --filter {args.filter} --train-learned {args.train_learned}{seed} --out DIR"


def run(args: argparse.Namespace) -> int:
    """``funnel-arm attack``."""
    import importlib.util

    from baselines.adversaries import ADVERSARIES
    from runner.files import write_csv

    have_sb3 = importlib.util.find_spec("stable_baselines3") is not None
    allowed = list(ADVERSARIES) + [LEARNED_ATTACKER_NAME]
    if args.train_learned is not None:
        if args.filter == "none":
            raise ValueError("--train-learned needs a filter (--filter predictive, robust, ...)")
        if args.learned is not None:
            raise ValueError("--train-learned trains the attacker: give it or --learned, not both")
        from funnel_env.extras import require_extra

        require_extra("stable_baselines3", "torch", what="--train-learned")
    learned_ok = have_sb3 and (args.learned is not None or args.train_learned is not None or LEARNED_ATTACKER.is_file())
    default = list(ADVERSARIES) + ([LEARNED_ATTACKER_NAME] if learned_ok else [])
    advs = args.adversaries if args.adversaries is not None else default
    from baselines import POLICIES
    from runner.agents import AGENTS_DIR
    from runner.netpolicy import shipped_nets

    scripted = list(POLICIES) + list(shipped_nets(AGENTS_DIR))  # and the shipped networks (mpc-net)
    for a in advs:
        if a not in allowed and a not in scripted and not is_user_adversary(a):
            raise ValueError(
                f"--adversaries must be among {allowed}, a scripted policy ({scripted}) or "
                f"package.module:factory, got {a!r}"
            )
    if any(is_user_adversary(a) for a in advs):  # a bad module or factory fails here, before any episode
        import gymnasium as gym

        import funnel_env  # noqa: F401 - registers FunnelArm-v0

        task = gym.make("FunnelArm-v0").unwrapped.task
        for a in advs:
            if is_user_adversary(a):
                UserAttacker(a, task)
    if not advs:
        raise ValueError(f"--adversaries: give at least one of {allowed}")
    if args.learned is not None and LEARNED_ATTACKER_NAME not in advs:
        raise ValueError(
            f"--learned is the file of {LEARNED_ATTACKER_NAME}, which is not among --adversaries {advs}: "
            f"add {LEARNED_ATTACKER_NAME} or leave out --learned"
        )
    if LEARNED_ATTACKER_NAME in advs and args.train_learned is None:
        from funnel_env.extras import require_extra

        require_extra("stable_baselines3", "torch", what=LEARNED_ATTACKER_NAME)
        from funnel_arm.experiments.attack import load_attacker
        from runner.errors import CheckpointError, LegacyFormatError

        path = Path(args.learned) if args.learned else LEARNED_ATTACKER
        try:
            load_attacker(path)  # a missing, damaged or pickled file is named here, before any episode
        except LegacyFormatError as exc:
            raise LegacyFormatError(f"--learned: {exc}", exc.path) from None
        except CheckpointError as exc:
            raise ValueError(f"--learned: {exc}") from None
    if args.plant_grid is not None and args.plant_grid > MAX_PLANT_GRID:
        raise ValueError(
            f"--plant-grid must be an integer in [2, {MAX_PLANT_GRID}] (K**3 episodes per adversary), "
            f"got {args.plant_grid}"
        )
    if not args.scenarios:
        raise ValueError(f"--scenarios: give at least one of {list(SCENARIO_ORDER)}")
    for sc in args.scenarios:
        if sc not in SCENARIO_ORDER:
            raise ValueError(f"--scenarios must be among {list(SCENARIO_ORDER)}, got {sc!r}")
    box = None if args.plant_box is None else parse_plant_box(args.plant_box, args.plant_grid, args.scenarios)
    if args.plant_grid is not None and all(plant_grid(sc, 2) is None for sc in args.scenarios):
        boxed = [sc for sc in SCENARIO_ORDER if plant_grid(sc, 2) is not None]
        raise ValueError(
            f"--plant-grid: none of --scenarios ({', '.join(args.scenarios)}) has a published box of "
            f"plants to grid (only {', '.join(boxed)} has); add one of those to --scenarios"
        )
    stage = StagedDir(args.out, outputs=ATTACK_OUTPUTS, command="funnel-arm attack")
    try:
        t0 = time.time()
        learned = args.learned
        if args.train_learned is not None:
            learned = train_attacker(
                args.filter,
                stage.path / LEARNED_ATTACKER_NAME,
                args.train_learned,
                seed=args.seed,
                command=training_command(args),
            )
            print(
                f"trained the learned attacker behind {args.filter} for {args.train_learned} steps "
                f"({time.time() - t0:.0f} s)",
                flush=True,
            )
        config = AttackConfig(
            None if args.filter == "none" else args.filter,
            advs,
            args.scenarios,
            args.episodes_random,
            args.episodes_mismatch,
            learned,
            args.batch,
            args.seed_base,
            args.plant_grid,
            box,
        )
        eps = attack(config, progress=True)
        rows = summarize(eps)
        write_csv(stage.path / "attack.csv", rows, ATTACK_COLUMNS)
        write_csv(stage.path / "episodes.csv", eps, EPISODE_COLUMNS)
        stage.commit()
    except BaseException:
        stage.discard()
        raise
    failed = sum(r["funnel_exit_episodes"] > 0 or r["beta_exit_episodes"] > 0 for r in rows)
    print(
        f"{len(eps)} episodes, {sum(1 - e['success'] for e in eps)} out of the funnel or B "
        f"({failed} of {len(rows)} adversary x scenario cells with an exit); {time.time() - t0:.0f} s; "
        f"wrote {args.out}/attack.csv"
    )
    return 0
