"""Training sweep: several seeds of every algorithm, each an ordinary training run, locally or on Ray.

``funnel-arm sweep --algos ppo,sac,td3 --seeds 0-4 --out runs/`` trains every (algorithm, seed) into
``runs/ALGO/seed-S/`` with :func:`train.trainer.train`, with the settings of the shipped agent of that
algorithm (``train/agents/ALGO.json``, or for a safe variant the shipped agent trained with it, e.g.
``sac_robust_filtered.json`` for ``sac+robust``: scenario, ``timesteps_total``, ``n_envs``; the default
hyperparameter file ``train/hyperparams/ALGO.yml``; evaluation and checkpoint every
:data:`EVAL_FREQ` steps) unless a flag overrides them.

An algorithm may be a safe variant (:data:`SAFE_VARIANTS`): ``ALGO+res`` (a residual on ``funnel-lin``,
bound 1 N m), ``ALGO+filter`` (behind the predictive safety filter), ``ALGO+res+filter`` (both),
``ALGO+robust`` (behind the robust filter), ``ALGO+res+robust`` or ``ALGO+robust-single`` (behind the
robust filter of one backup); its
directory name replaces ``+`` by ``-`` (``runs/sac-res-filter/seed-0``).

``OUT`` is locked while a sweep writes it (``.OUT.lock`` beside it, :class:`runner.files.DirLock`): a
second sweep into it ends at once with exit code 2, naming the first one's pid, and each run directory is
locked by the run that trains it. The worker processes end with the sweep, however it ends (even when it is
killed), so no run goes on training behind it.

Re-running the same command continues the sweep: a finished run (``model.json`` with
``timesteps_done >= timesteps_total``) is skipped, an interrupted one is resumed from its checkpoint
(``resume=True``), a run that left no checkpoint (killed before its first one) has its leftovers moved
to ``seed-S/.abandoned-K/`` and starts afresh. Every run directory is inspected before any job starts:
one that belongs to another run (its JSON names another algorithm, seed, scenario, ``n_envs``,
environment or safety configuration) or whose JSON cannot be read is a one-line error naming it, and
nothing is touched.

The jobs run through :mod:`funnel_arm.experiments.executor` (``--workers N`` local processes, default the cores, one
torch thread each; ``--ray-address ADDR`` or ``RAY_ADDRESS``: Ray tasks on that cluster, which must see
``--out`` on a shared filesystem). Results do not depend on where a run trains.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from baselines.safety.spec import SafetySpec
from funnel_arm.experiments.evaluate import TABLE_COLUMNS
from funnel_env.errors import ParamError
from runner.agents import AGENTS_DIR, shipped_agents
from runner.files import write_csv
from runner.seeds import ALGOS, TRAIN_SEED_LIMIT
from train.run_config import EnvKwargsError, HyperparamError, MultiParamError, TrainConfig, option
from train.runs import identity_mismatch, lock_run_dir

__all__ = [
    "EVAL_FREQ",
    "MAX_SWEEP_SEEDS",
    "SAFE_VARIANTS",
    "SAFE_SUFFIXES",
    "AlgoSpec",
    "RunPlan",
    "SweepSettings",
    "parse_seeds",
    "parse_algos",
    "parse_hyperparams",
    "dir_name",
    "algo_of_dir",
    "shipped_settings",
    "plan_sweep",
    "train_run",
    "sweep",
    "find_runs",
    "NET_ALGO",
    "RUNS_COLUMNS",
    "evaluate_run",
    "evaluate_runs",
]

STDOUT = "stdout"
"""The default of the ``progress`` parameters: ``sys.stdout`` as it is at the call (not at import, when a test
runner may have replaced it by a stream it closes later)."""


def _stream(progress: TextIO | None | str) -> TextIO | None:
    """``sys.stdout`` for :data:`STDOUT`, else ``progress``."""
    return sys.stdout if progress == STDOUT else progress  # type: ignore[return-value]


EVAL_FREQ = {"ppo": 10_000, "sac": 10_000, "td3": 10_000}
"""Steps between the periodic evaluations (and checkpoints) of the shipped agents."""
SAFE_VARIANTS: dict[str, SafetySpec] = {
    "": SafetySpec(),
    "+res": SafetySpec(residual="funnel-lin", residual_bound=1.0),
    "+filter": SafetySpec(filter_name="predictive"),
    "+res+filter": SafetySpec(residual="funnel-lin", residual_bound=1.0, filter_name="predictive"),
    "+robust": SafetySpec(filter_name="robust"),
    "+res+robust": SafetySpec(residual="funnel-lin", residual_bound=1.0, filter_name="robust"),
    "+robust-single": SafetySpec(filter_name="robust-single"),
}
"""The variants of every algorithm by suffix and the safety each trains behind: plain; a residual on
``funnel-lin`` (controller (23)) bounded by 1 N m (the sweep's own setting, which its ``+res`` runs record;
the shipped ``sac_residual_filtered`` has it too); behind the predictive filter; both; behind the robust
filter (the shipped ``sac_robust_filtered``'s); the residual behind the robust filter; behind the robust
filter of one backup, (23) (``robust-single``)."""
SAFE_SUFFIXES = tuple(SAFE_VARIANTS)
"""The variants of every algorithm: plain, residual, filtered, both, robust-filtered, residual and robust,
robust with one backup."""


@dataclass(frozen=True)
class AlgoSpec:
    """An algorithm of the sweep: a base algorithm and its safety configuration.

    Attributes
    ----------
    name : str
        As given to ``--algos`` (``sac+res+filter``).
    base : str
        ``ppo``, ``sac`` or ``td3``.
    safety : SafetySpec
        What it trains (and is evaluated) behind (:data:`SAFE_VARIANTS`); its runs record
        ``safety.to_dict()`` in their JSON.
    """

    name: str
    base: str
    safety: SafetySpec = field(default_factory=SafetySpec)


@dataclass
class RunPlan:
    """One (algorithm, seed) of the sweep and what to do with it.

    Attributes
    ----------
    algo : str
        The sweep's name of the algorithm (``sac+res``).
    seed : int
    out : str
        The run directory (absolute).
    action : {"train", "resume", "abandoned", "skip"}
    config : TrainConfig
        The run (:func:`train.trainer.train` trains it into ``out``).
    done : int
        Steps already trained (0 for a fresh run).
    """

    algo: str
    seed: int
    out: str
    action: str
    config: TrainConfig
    done: int = 0


@dataclass(frozen=True)
class SweepSettings:
    """What a sweep sets for every algorithm over its shipped agent's settings (:func:`shipped_settings`).

    Each value is checked by the :class:`~train.run_config.TrainConfig` of the runs it goes into.

    Parameters
    ----------
    timesteps, eval_freq, n_envs : int, optional
        Steps per run, steps between evaluations, parallel environments (None: the shipped agent's).
    checkpoint_freq : int, optional
        Steps between checkpoints (None: ``eval_freq`` if given, else the shipped agent's).
    hyperparams : mapping, optional
        :func:`parse_hyperparams`: a file per algorithm of the sweep or base algorithm (None: the shipped file).
    eval_episodes : int
        Held-out episodes per periodic evaluation.
    intervention_penalty : float
        The reward's intervention term of the safe variants' runs (:class:`~train.run_config.TrainConfig`); the
        plain algorithms of the sweep have none. Not 0 only with a safe variant among the algorithms.
    """

    timesteps: int | None = None
    eval_freq: int | None = None
    checkpoint_freq: int | None = None
    n_envs: int | None = None
    hyperparams: Mapping[str, Path] = field(default_factory=dict)
    eval_episodes: int = 20
    intervention_penalty: float = 0.0


MAX_SWEEP_SEEDS = 1000
"""Most seeds of one sweep (each is one training run per algorithm)."""


# -- parsing -------------------------------------------------------------------------------------------
def parse_seeds(text: str) -> list[int]:
    """Seeds from ``"0-4"``, ``"0,2,5"``, ``"3"`` or a mix (``"0-2,7"``), in the order given.

    Raises
    ------
    ParamError
        Naming ``seeds`` for an empty list, a malformed or reversed range, a seed that is negative or
        ``>= TRAIN_SEED_LIMIT``, a seed given twice, or more than :data:`MAX_SWEEP_SEEDS` seeds (checked before
        the list is built).
    """
    text = str(text).strip()
    if not text:
        raise ParamError("seeds", "{param}: empty; give seeds as 0-4, 0,2,5 or 3")
    seeds: list[int] = []
    seen: set[int] = set()
    for item in text.split(","):
        item = item.strip()
        lo_s, sep, hi_s = item.partition("-")
        try:
            if not item or not lo_s.strip().isdigit() or (sep and not hi_s.strip().isdigit()):
                raise ValueError
            lo, hi = int(lo_s), int(hi_s) if sep else int(lo_s)
        except ValueError:
            raise ParamError(
                "seeds",
                f"{{param}}: {item!r} is not a seed or a range (seeds are integers in [0, {TRAIN_SEED_LIMIT}); "
                "give 0-4, 0,2,5 or 3)",
            ) from None
        if hi < lo:
            raise ParamError("seeds", f"{{param}}: the range {item!r} is reversed (give LOW-HIGH, e.g. 0-4)")
        if hi >= TRAIN_SEED_LIMIT:
            raise ParamError(
                "seeds", f"{{param}}: seed {hi} is not below {TRAIN_SEED_LIMIT} (higher seeds are for evaluation)"
            )
        new = range(lo, hi + 1)
        if len(seeds) + len(new) > MAX_SWEEP_SEEDS:
            raise ParamError(
                "seeds",
                f"{{param}}: at most {MAX_SWEEP_SEEDS} seeds per sweep (each is a training run per algorithm), got "
                f"{len(seeds) + len(new)} or more in {text!r}",
            )
        if not seen.isdisjoint(new):
            twice = next(s for s in new if s in seen)
            raise ParamError("seeds", f"{{param}}: seed {twice} is given twice")
        seen.update(new)
        seeds.extend(new)
    return seeds


def parse_algos(text: str) -> list[AlgoSpec]:
    """Algorithms from ``"ppo,sac+res,td3+res+filter"``.

    Raises
    ------
    ParamError
        Naming ``algos`` for an empty list, an unknown algorithm or variant, or one given twice.
    """
    names = [a.strip() for a in str(text).split(",")]
    if not any(names):
        raise ParamError("algos", "{param}: empty; give e.g. ppo,sac,td3")
    specs: list[AlgoSpec] = []
    for name in names:
        base, _, rest = name.partition("+")
        if base not in ALGOS or ("+" + rest if rest else "") not in SAFE_SUFFIXES:
            raise ParamError(
                "algos",
                f"{{param}}: unknown algorithm {name!r} (allowed: {', '.join(ALGOS)}, each optionally with "
                f"{', '.join(s for s in SAFE_SUFFIXES if s)}, e.g. sac+res+filter)",
            )
        if any(s.name == name for s in specs):
            raise ParamError("algos", f"{{param}}: {name!r} is given twice")
        specs.append(AlgoSpec(name, base, SAFE_VARIANTS["+" + rest if rest else ""]))
    return specs


def parse_hyperparams(items: list[str], algos: list[AlgoSpec]) -> dict[str, Path]:
    """``["ppo=path.yml", "sac+res=other.yml"]`` as ``{name: absolute path}``.

    A key names an algorithm of the sweep or a base algorithm (then it applies to all its variants that
    have no file of their own).

    Raises
    ------
    ParamError
        Naming ``hyperparams`` for an item without ``=``, a key that is not in ``--algos``, a key given
        twice or a file that does not exist.
    """
    names = {a.name for a in algos} | {a.base for a in algos}
    out: dict[str, Path] = {}
    for it in items:
        key, sep, path = it.partition("=")
        key = key.strip()
        if not sep or not key or not path.strip():
            raise ParamError("hyperparams", f"{{param}} must be ALGO=PATH (e.g. ppo=my_ppo.yml), got {it!r}")
        if key not in names:
            raise MultiParamError(
                "hyperparams",
                f"{{param}} {it!r}: {key!r} is not an algorithm of {{param:algos}} ({', '.join(sorted(names))})",
            )
        if key in out:
            raise ParamError("hyperparams", f"{{param}}: {key!r} is given twice")
        p = Path(path.strip()).expanduser()
        if not p.is_file():
            raise ParamError("hyperparams", f"{{param}} {it!r}: {p} is not a file")
        out[key] = p.resolve()
    return out


def dir_name(algo: str) -> str:
    """The filesystem-safe directory name of an algorithm of the sweep (``sac+res`` -> ``sac-res``)."""
    return algo.replace("+", "-")


def algo_of_dir(name: str) -> str | None:
    """The algorithm whose :func:`dir_name` is ``name``, or None if there is none."""
    for b in ALGOS:
        for s in SAFE_SUFFIXES:
            if dir_name(b + s) == name:
                return b + s
    return None


def shipped_settings(
    base: str,
    agents_dir: str | Path = AGENTS_DIR,
    safety: SafetySpec | None = None,
    intervention_penalty: float = 0.0,
) -> dict[str, Any]:
    """The training settings of the shipped agent of ``base``: scenario, timesteps, n_envs, eval/checkpoint freq.

    With a safe variant's ``safety``, those of the shipped agent trained with the same base algorithm, the
    same safety configuration and the same ``intervention_penalty`` where there is one (``sac+res+robust``
    with penalty 1: ``sac_robust_filtered.json``), else the base algorithm's (``BASE.json``).

    Raises
    ------
    ValueError
        If ``agents_dir/BASE.json`` is missing or lacks a setting (the message names it).
    """
    path = Path(agents_dir) / f"{base}.json"
    if safety is not None and safety.to_dict():
        want = safety.to_dict()
        for cand in (z.with_suffix(".json") for z in shipped_agents(agents_dir)):
            try:
                doc = json.loads(cand.read_text())
            except (OSError, ValueError):
                continue
            same = isinstance(doc, dict) and doc.get("algo") == base and doc.get("safety") == want
            if same and doc.get("intervention_penalty", 0.0) == intervention_penalty:
                path = cand
                break
    try:
        doc = json.loads(path.read_text())
        settings = {k: doc[k] for k in ("scenario", "timesteps_total", "n_envs")}
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{path}: cannot read the shipped agent's settings ({type(exc).__name__}: {exc})") from None
    freq = EVAL_FREQ[base]
    return {**settings, "eval_freq": freq, "ckpt_freq": freq}


# -- the plan ------------------------------------------------------------------------------------------
def _read_json(path: Path) -> dict[str, Any]:
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(
            f"{path}: corrupt run ({type(exc).__name__}: {exc}); move that run directory away or repair it"
        ) from None
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: corrupt run (not a JSON object); move that run directory away or repair it")
    return doc


def _check_identity(path: Path, doc: dict[str, Any], want: dict[str, Any]) -> None:
    """ValueError unless the run description ``doc`` is the run the plan ``want`` describes (:data:`RUN_IDENTITY`)."""
    bad = identity_mismatch(doc, want)
    if bad is not None:
        k, got, wanted = bad
        raise ParamError(
            "out",
            f"{path}: foreign run ({k} = {(got or {}) if k == 'safety' else got!r}, this sweep wants {wanted!r} "
            "there); move that run directory away or give another {param}",
        )


def _inspect(out: Path, want: dict[str, Any], total: int) -> tuple[str, int]:
    """``("skip" | "resume" | "train", steps done)`` for the run directory ``out`` (ValueError if foreign/corrupt)."""
    from train.runs import RUN_ENTRIES

    if out.exists() and not out.is_dir():
        raise ValueError(f"{out}: a file where this sweep keeps a run directory; move it away")
    model, state = out / "model.json", out / "checkpoint" / "state.json"
    if model.exists():
        doc = _read_json(model)
        _check_identity(model, doc, want)
        done = doc.get("timesteps_done")
        if isinstance(done, bool) or not isinstance(done, int):
            raise ValueError(f"{model}: corrupt run (timesteps_done = {done!r}); move that run directory away")
        if done >= total:
            if not (out / "model.zip").is_file():
                raise ValueError(f"{out / 'model.zip'}: missing, but {model} says the run is finished; move it away")
            return "skip", done
    if state.exists():
        doc = _read_json(state)
        _check_identity(state, doc, want)
        done = doc.get("timesteps_done")
        if isinstance(done, bool) or not isinstance(done, int):
            raise ValueError(f"{state}: corrupt checkpoint (timesteps_done = {done!r}); move that run directory away")
        return "resume", done
    if model.exists():
        raise ValueError(f"{out}: the run stopped at {model} but has no checkpoint to resume from; move it away")
    if out.is_dir() and any((out / e).exists() for e in RUN_ENTRIES):
        return "abandoned", 0
    return "train", 0


def plan_sweep(
    out: str | Path,
    algos: list[AlgoSpec] | str,
    seeds: list[int] | str,
    settings: SweepSettings | None = None,
    agents_dir: str | Path = AGENTS_DIR,
) -> list[RunPlan]:
    """Check everything and decide, for every (algorithm, seed), whether to train, resume or skip it.

    Parameters
    ----------
    out : path
        The sweep's directory (``OUT/ALGO/seed-S`` per run).
    algos, seeds
        Parsed (:func:`parse_algos`, :func:`parse_seeds`) or their strings.
    settings : SweepSettings, optional
        What the sweep sets over the shipped agents' settings (default: nothing).
    agents_dir : path
        Where the shipped agents' JSON files are.

    Raises
    ------
    ParamError
        For bad input (naming the parameter: ``algos``, ``seeds``, ``out``, a field of ``settings``);
        ValueError for a run directory that is foreign or corrupt (naming it). Nothing is written before every
        run has been checked.
    """
    settings = SweepSettings() if settings is None else settings
    algos = parse_algos(algos) if isinstance(algos, str) else list(algos)
    seeds = parse_seeds(seeds) if isinstance(seeds, str) else list(seeds)
    root = Path(out).expanduser().absolute()
    if root.exists() and not root.is_dir():
        raise ParamError("out", f"{{param}}: {root} is a file, not a directory")
    if settings.intervention_penalty and not any(spec.safety for spec in algos):
        raise ParamError(
            "intervention_penalty", "{param} needs a safe variant in {param:algos} (ALGO+robust, ALGO+filter, ...)"
        )
    plans: list[RunPlan] = []
    for spec in algos:
        base = _algo_config(spec, settings, seeds[0] if seeds else 0, agents_dir)
        for seed in seeds:
            cfg = base.with_seed(seed)
            run_dir = root / dir_name(spec.name) / f"seed-{seed}"
            action, done = _inspect(run_dir, cfg.identity(), cfg.total)
            plans.append(RunPlan(spec.name, seed, str(run_dir), action, cfg, done))
    return plans


def _algo_config(spec: AlgoSpec, settings: SweepSettings, seed: int, agents_dir: str | Path) -> TrainConfig:
    """The training configuration of ``spec``'s runs (of ``seed``): the shipped agent's settings and ``settings``."""
    penalty = settings.intervention_penalty if spec.safety else 0.0
    shipped = shipped_settings(spec.base, agents_dir, spec.safety, penalty)
    hp_path = settings.hyperparams.get(spec.name, settings.hyperparams.get(spec.base))
    eval_freq = settings.eval_freq if settings.eval_freq is not None else shipped["eval_freq"]
    ckpt_freq = settings.checkpoint_freq
    if ckpt_freq is None:
        ckpt_freq = settings.eval_freq if settings.eval_freq is not None else shipped["ckpt_freq"]
    try:
        return TrainConfig(
            algo=spec.base,
            scenario=shipped["scenario"],
            timesteps=settings.timesteps if settings.timesteps is not None else int(shipped["timesteps_total"]),
            seed=seed,
            n_envs=settings.n_envs if settings.n_envs is not None else int(shipped["n_envs"]),
            hyperparams=str(hp_path) if hp_path else None,
            eval_freq=eval_freq,
            eval_episodes=settings.eval_episodes,
            checkpoint_freq=ckpt_freq,
            safety=spec.safety,
            intervention_penalty=penalty,
        )
    except HyperparamError as exc:
        raise ParamError("hyperparams", f"{{param}} {exc.file}: {exc.reason}") from None
    except EnvKwargsError as exc:
        where = str(hp_path or f"train/hyperparams/{spec.base}.yml")
        raise ParamError("hyperparams", f"{{param}} {where}: env_wrapper: {exc.reason}") from None


def _set_aside(run_dir: Path) -> Path:
    """Move a run's leftovers without a checkpoint into ``run_dir/.abandoned-K/``; returns that directory."""
    from train.runs import RUN_ENTRIES

    k = 0
    while (run_dir / f".abandoned-{k}").exists():
        k += 1
    dest = run_dir / f".abandoned-{k}"
    dest.mkdir()
    for e in RUN_ENTRIES:
        if (run_dir / e).exists():
            (run_dir / e).rename(dest / e)
    return dest


# -- the jobs --------------------------------------------------------------------------------------------
def train_run(cfg: TrainConfig, out: str, resume: bool, command: str | None = None) -> dict[str, Any]:
    """Train (or resume) one run with :func:`train.trainer.train`; returns the facts of its ``model.json``.

    A module-level function, so that it can be a :class:`funnel_arm.experiments.executor.Job` in a worker
    process or on Ray. A refusal names the train command's option, as the run's own command line would.
    """
    from train.trainer import train

    hint = "run the same funnel-arm sweep command again to continue"
    try:
        stem = train(cfg, out, resume=resume, progress_bar=False, command=command, resume_hint=hint)
    except ParamError as exc:  # told as by the run's command (funnel-arm train ...), which the sweep runs
        raise ValueError(exc.naming(option(exc.param))) from None
    doc = json.loads(stem.with_suffix(".json").read_text())
    return {k: doc.get(k) for k in ("timesteps_done", "wall_time_s", "time_to_success", "training_violations")}


def _describe_result(value: dict[str, Any]) -> str:
    tts = value.get("time_to_success")
    reached = f"95 % held-out success at {tts['timesteps']} steps, {tts['wall_time_s']} s" if tts else "never 95 %"
    return f"{value.get('timesteps_done')} steps in {value.get('wall_time_s')} s of training; {reached}"


def sweep(
    out: str | Path,
    algos: list[AlgoSpec] | str,
    seeds: list[int] | str,
    settings: SweepSettings | None = None,
    workers: int | None = None,
    ray_address: str | None = None,
    progress: TextIO | None | str = STDOUT,
) -> tuple[list[RunPlan], list[Any]]:
    """Plan the sweep (:func:`plan_sweep`) and run what is not finished; returns ``(plans, job results)``.

    Parameters
    ----------
    out, algos, seeds, settings
        As for :func:`plan_sweep`.
    workers, ray_address
        Where the runs train (:func:`funnel_arm.experiments.executor.iter_results`).
    progress : file or None
        Where the plan and one line per finished run go.

    Raises
    ------
    ValueError
        For bad input or a foreign or corrupt run directory (before any job starts).
    KeyboardInterrupt
        Ctrl-C (each run being trained writes its checkpoint first; re-run the same command to continue).
    """
    progress = _stream(progress)
    root = Path(out).expanduser()
    if not str(out).strip():
        raise ParamError("out", "{param}: empty; give a directory")
    if root.exists() and not root.is_dir():
        raise ParamError("out", f"{{param}}: {root.absolute()} is a file, not a directory")
    with lock_run_dir(root):
        plans = plan_sweep(root, algos, seeds, settings)
        return _run_sweep(root, plans, workers, ray_address, progress)


def _run_sweep(
    out: Path, plans: list[RunPlan], workers: int | None, ray_address: str | None, progress: TextIO | None
) -> tuple[list[RunPlan], list[Any]]:
    from funnel_arm.experiments.executor import iter_results

    todo = [p for p in plans if p.action != "skip"]
    jobs = _jobs(todo)
    it = iter_results(jobs, workers=workers, ray_address=ray_address)  # ValueError before any job runs
    if progress is not None:
        counts = {a: sum(p.action == a for p in plans) for a in ("train", "abandoned", "resume", "skip")}
        print(
            f"sweep: {len(plans)} runs in {Path(out)}: {counts['train'] + counts['abandoned']} to train, "
            f"{counts['resume']} to resume, {counts['skip']} finished",
            file=progress,
            flush=True,
        )
        for p in plans:
            if p.action == "skip":
                print(f"  {p.algo} seed {p.seed}: finished ({p.done} steps), skipped", file=progress, flush=True)
            elif p.action == "resume":
                print(f"  {p.algo} seed {p.seed}: resuming at {p.done} steps", file=progress, flush=True)
    for p in todo:
        if p.action == "abandoned":
            dest = _set_aside(Path(p.out))
            if progress is not None:
                print(f"  {p.algo} seed {p.seed}: no checkpoint; leftovers moved to {dest}", file=progress, flush=True)
    results: list[Any] = []
    t0 = time.perf_counter()
    for n, r in enumerate(it, start=1):
        results.append(r)
        if progress is not None:
            p = todo[r.index]
            what = _describe_result(r.value) if r.ok else f"FAILED: {r.error}"
            print(
                f"[{n}/{len(todo)}] {p.algo} seed {p.seed}: {what}  ({r.seconds:.0f} s; sweep "
                f"{time.perf_counter() - t0:.0f} s)",
                file=progress,
                flush=True,
            )
    return plans, results


def _jobs(todo: list[RunPlan]) -> list[Any]:
    from funnel_arm.experiments.executor import Job

    jobs = []
    for p in todo:
        resume = p.action == "resume"
        command = p.config.to_command(p.out, resume)
        jobs.append(Job(train_run, (p.config, p.out, resume, command), params={"algo": p.algo, "seed": p.seed}))
    return jobs


# -- the runs of a sweep directory ---------------------------------------------------------------------
NET_ALGO = "mpc-net"
"""The algorithm of the networks distilled from the MPC (``funnel-arm distill --seeds 0-4 --out runs/mpc-net``):
a run is ``mpc-net/seed-S/`` with the network ``mpc_net.json`` + ``mpc_net.npz`` (:mod:`train.distill`)."""
NET_FILE = "mpc_net.json"


def _find_net_run(sdir: Path, seed: int) -> None:
    """ValueError unless ``sdir`` holds the finished distillation of ``seed``."""
    mj = sdir / NET_FILE
    if not mj.is_file():
        if (sdir / "distill.json").is_file():
            raise ParamError(
                "runs", f"{{param}}: {sdir} has no {NET_FILE} (unfinished: continue it with funnel-arm distill)"
            )
        raise ParamError("runs", f"{{param}}: {sdir} has no {NET_FILE} (not a distillation of funnel-arm distill)")
    doc = _read_json(mj)
    cfg = doc.get("config") if isinstance(doc.get("config"), dict) else {}
    if doc.get("name") != NET_ALGO or cfg.get("seed") != seed:
        raise ValueError(
            f"{mj}: foreign run (name {doc.get('name')!r}, seed {cfg.get('seed')!r}; its directory says "
            f"{NET_ALGO}, seed {seed})"
        )
    if not mj.with_suffix(".npz").is_file():
        raise ParamError("runs", f"{{param}}: {mj.with_suffix('.npz')} not found")


def _model_file(algo: str, run_dir: Path) -> Path:
    """The file that a run's policy loads from: the network's JSON or the agent's ``model.zip``."""
    return run_dir / (NET_FILE if algo == NET_ALGO else "model.zip")


def find_runs(runs: str | Path) -> list[tuple[str, int, Path]]:
    """The finished runs of a sweep directory, ``(algorithm, seed, run directory)``, sorted.

    A directory ``mpc-net`` (:data:`NET_ALGO`) holds distillations (``seed-S/mpc_net.json``), the others
    training runs (``ALGO/seed-S/model.json``).

    Raises
    ------
    ValueError
        Naming ``--runs`` or the directory that is not a run of a sweep: an entry of ``runs`` that is not an
        algorithm's directory, a ``seed-S`` whose ``model.json`` (``mpc_net.json``) is missing, unreadable, or
        names another algorithm or seed, or an unfinished run.
    """
    root = Path(runs)
    if not root.is_dir():
        raise ParamError("runs", f"{{param}}: {root} is not a directory")
    found: list[tuple[str, int, Path]] = []
    for adir in sorted(root.iterdir()):
        if adir.name.startswith("."):
            continue
        algo = NET_ALGO if adir.name == NET_ALGO else algo_of_dir(adir.name)
        if algo is None or not adir.is_dir():
            raise ParamError(
                "runs",
                f"{{param}}: {adir} is not an algorithm's directory of a sweep (ppo, sac-res, td3-res-filter, ..., "
                f"or {NET_ALGO})",
            )
        spec = parse_algos(algo)[0] if algo != NET_ALGO else None
        for sdir in sorted(adir.iterdir()):
            if sdir.name.startswith("."):
                continue
            head, _, num = sdir.name.partition("-")
            if head != "seed" or not num.isdigit() or not sdir.is_dir():
                raise ParamError("runs", f"{{param}}: {sdir} is not a run directory (seed-S)")
            seed = int(num)
            if spec is None:
                _find_net_run(sdir, seed)
                found.append((algo, seed, sdir))
                continue
            mj = sdir / "model.json"
            if not mj.is_file():
                raise ParamError(
                    "runs", f"{{param}}: {sdir} has no model.json (unfinished: continue it with funnel-arm sweep)"
                )
            doc = _read_json(mj)
            safety = doc.get("safety") or {}
            if doc.get("algo") != spec.base or doc.get("seed") != seed or safety != spec.safety.to_dict():
                raise ValueError(
                    f"{mj}: foreign run (algo {doc.get('algo')!r}, seed {doc.get('seed')!r}, safety "
                    f"{doc.get('safety')!r}; its directory says {algo}, seed {seed})"
                )
            done, total = doc.get("timesteps_done"), doc.get("timesteps_total")
            if not isinstance(done, int) or not isinstance(total, int) or done < total:
                raise ValueError(f"{mj}: unfinished run ({done} of {total} steps): continue it with funnel-arm sweep")
            if not (sdir / "model.zip").is_file():
                raise ParamError("runs", f"{{param}}: {sdir / 'model.zip'} not found")
            found.append((algo, seed, sdir))
    if not found:
        raise ParamError(
            "runs", f"{{param}}: {root} holds no runs (ALGO/seed-S/model.json or {NET_ALGO}/seed-S/{NET_FILE})"
        )
    return sorted(found, key=lambda t: (t[0], t[1]))


_FIRST_METRICS = ("episodes", "rms_error", "success_rate", "violation_fraction")
RUNS_COLUMNS = (
    "algo",
    "seed",
    "scenario",
    *_FIRST_METRICS,
    *(c for c in TABLE_COLUMNS[2:] if c not in _FIRST_METRICS),  # the rest of the benchmark's metrics
    "timesteps",
    "wall_time_s",
    "time_to_success_steps",
    "time_to_success_s",
    "train_episodes",
    "train_funnel_violation_episodes",
    "train_beta_exit_episodes",
    "train_violation_steps",
    "run",
)
"""The columns of ``runs.csv`` (``compare --runs``): one row per run (or reference policy) and scenario."""


def _resolve(ref: str, label: str | None, param: str) -> Any:
    """:func:`runner.rollout.resolve_policy` of a reference given as ``param`` (``runs``, ``policies``), whose
    refusal of the name is a ParamError naming ``param`` (a user policy's: the train command's ``policy``)."""
    from runner.rollout import resolve_policy

    try:  # the resolver raises a ParamError of its own parameter, ``policy``
        return resolve_policy(ref, label)
    except ParamError as exc:
        if exc.param != "policy":
            raise
        raise ParamError(param, exc.template) from None


def evaluate_run(ref: str, label: str, seeds: dict[str, list[int]], dt: float, horizon: float | None) -> dict[str, Any]:
    """Evaluate one policy or saved agent on the held-out ``seeds`` of each scenario (a job of :func:`evaluate_runs`).

    Returns
    -------
    dict
        ``{scenario: {"summary": aggregate summary, "episodes": per-episode metrics, "seeds": seeds}}``.
    """
    from runner.rollout import run_episodes

    spec = _resolve(ref, label, "runs")
    out = {}
    for sc, sc_seeds in seeds.items():
        b = run_episodes(spec, sc, sc_seeds, horizon=horizon, dt=dt)
        out[sc] = {"summary": b.summary(), "episodes": b.episodes, "seeds": b.seeds}
    return out


def _training_facts(doc: dict[str, Any]) -> dict[str, Any]:
    if "label_seconds" in doc:  # a distillation: no training steps of its own, no periodic evaluation
        wall = doc.get("label_seconds", 0.0) + doc.get("fit_seconds", 0.0)
        return {"timesteps": None, "wall_time_s": round(float(wall), 1)}
    tts = doc.get("time_to_success") or {}
    tv = doc.get("training_violations") or {}
    return {
        "timesteps": doc.get("timesteps_done"),
        "wall_time_s": doc.get("wall_time_s"),
        "time_to_success_steps": tts.get("timesteps"),
        "time_to_success_s": tts.get("wall_time_s"),
        **{
            f"train_{k}": tv.get(k)
            for k in ("episodes", "funnel_violation_episodes", "beta_exit_episodes", "violation_steps")
        },
    }


def evaluate_runs(
    runs: str | Path,
    out: str | Path,
    seeds: dict[str, list[int]],
    dt: float = 0.01,
    horizon: float | None = None,
    references: list[str] | tuple[str, ...] = ("funnel-lin",),
    workers: int | None = None,
    ray_address: str | None = None,
    progress: TextIO | None | str = STDOUT,
) -> list[dict[str, Any]]:
    """Evaluate the final model of every run of a sweep directory; write ``runs.csv``, ``episodes.csv``, ``evals.csv``.

    Parameters
    ----------
    runs : path
        The sweep directory (:func:`find_runs`).
    out : path
        An existing directory to write the three files into.
    seeds : dict
        The held-out seeds of each scenario (``funnel-arm compare``'s,
        :func:`funnel_arm.experiments.compare.scenario_seeds`).
    dt, horizon
        The evaluation's control period and horizon override.
    references : list of str
        Scripted policies evaluated on the same seeds (rows with an empty ``seed``); ``funnel-lin`` is the
        one the probability of improvement compares with.
    workers, ray_address
        Where the evaluations run (:mod:`funnel_arm.experiments.executor`; one job per run).

    Returns
    -------
    list of dict
        The rows of ``runs.csv`` (:data:`RUNS_COLUMNS`).

    Raises
    ------
    ValueError
        For a sweep directory with a foreign, corrupt or unfinished run (:func:`find_runs`), a model that cannot
        be loaded (naming its file) or a failed evaluation.
    """
    from funnel_arm.experiments.executor import Job, iter_results
    from train.runs import read_eval_rows

    progress = _stream(progress)
    found = find_runs(runs)
    for ref in references:
        _resolve(ref, None, "policies")
    docs = {}
    for algo, seed, d in found:
        # every model loads
        model = _model_file(algo, d)
        _resolve(str(model), f"{algo}/seed-{seed}", "runs")
        docs[(algo, seed)] = _read_json(model if algo == NET_ALGO else d / "model.json")
    items: list[tuple[str, int | None, str, Path | None]] = [(r, None, r, None) for r in references]
    items += [(algo, seed, str(_model_file(algo, d).absolute()), d) for algo, seed, d in found]  # absolute: Ray
    jobs = [
        Job(
            evaluate_run,
            (ref, f"{algo}/seed-{seed}" if seed is not None else algo, seeds, dt, horizon),
            params={"algo": algo, "seed": seed},
        )
        for algo, seed, ref, _ in items
    ]
    results: list[Any] = [None] * len(jobs)
    t0 = time.perf_counter()
    for n, r in enumerate(iter_results(jobs, workers=workers, ray_address=ray_address), start=1):
        if not r.ok:
            raise ValueError(f"evaluating {_describe_params(r.params)} failed: {r.error}")
        results[r.index] = r.value
        if progress is not None:
            print(
                f"  [{n}/{len(jobs)}] evaluated {_describe_params(r.params)} ({r.seconds:.1f} s, "
                f"{time.perf_counter() - t0:.0f} s)",
                file=progress,
                flush=True,
            )
    rows, ep_rows, eval_rows = [], [], []
    root = Path(runs)
    for (algo, seed, _, d), value in zip(items, results, strict=True):
        facts = _training_facts(docs[(algo, seed)]) if d is not None else {}
        for sc, res in value.items():
            rows.append(
                {
                    "algo": algo,
                    "seed": seed,
                    "scenario": sc,
                    **res["summary"],
                    **facts,
                    "run": str(d.relative_to(root)) if d is not None else "",
                }
            )
            for s, ep in zip(res["seeds"], res["episodes"], strict=True):
                ep_rows.append({"algo": algo, "seed": seed, "scenario": sc, "episode_seed": s, **ep})
        if d is not None:
            eval_rows += [{"algo": algo, "seed": seed, **r} for r in read_eval_rows(d / "eval.csv")]
    out = Path(out)
    write_csv(out / "runs.csv", rows, RUNS_COLUMNS, lineterminator="\n")
    ep_cols = list(dict.fromkeys(k for r in ep_rows for k in r))
    write_csv(out / "episodes.csv", ep_rows, ep_cols, lineterminator="\n")
    from train.runs import EVAL_COLUMNS

    if eval_rows:
        write_csv(out / "evals.csv", eval_rows, ("algo", "seed", *EVAL_COLUMNS), lineterminator="\n")
    return rows


def _describe_params(params: dict[str, Any]) -> str:
    return params["algo"] if params.get("seed") is None else f"{params['algo']} seed {params['seed']}"
