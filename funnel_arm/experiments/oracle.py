"""``funnel-arm oracle``: the optimal-control lower bound of the tracking error, for many episodes.

``funnel-arm oracle --scenario S --episodes N [--seed K] [--workers W] [--ray-address A] --out DIR``
solves the oracle's problem (:mod:`baselines.oracle`: the whole episode known, the env's own
integrator, IPOPT) for the seeds ``K .. K + N - 1`` of scenario ``S`` in parallel (local worker
processes or Ray tasks, :mod:`funnel_arm.experiments.executor`) and writes into ``DIR``

* ``oracle.csv``: one row per episode (:data:`baselines.oracle.ORACLE_KEYS`: IPOPT's status, RMS error,
  max funnel ratio, min B margin, max |u|, solve time, ...);
* ``torques.npz``: the torque sequence of each episode under the key ``SCENARIO_SEED_DT_HORIZON``.

Both files are rewritten after every solved episode (the torques first), merged under a lock with what is on
disk then, so several runs may write one ``DIR``. Episodes already in ``DIR`` (same scenario, seed, dt and
horizon, with their torques) are not solved again, so an interrupted run resumes where it stopped. Rows of
other scenarios in ``DIR`` are kept: one directory holds the oracle of every scenario (the shipped
one is ``docs/results/oracle/``, which ``funnel-arm compare`` and ``evaluate`` read,
:func:`oracle_rows`). The seeds default to the held-out seeds of ``funnel-arm compare``.
"""

from __future__ import annotations

import csv
import math
import sys
import time
from pathlib import Path
from typing import Any

from funnel_arm.experiments.executor import Job, iter_results
from funnel_env.errors import ParamError
from funnel_env.extras import require_extra
from runner.files import DirLock, atomic_write, write_csv
from runner.seeds import MAX_EPISODES

__all__ = [
    "ORACLE_DIR",
    "solve_episode",
    "read_oracle",
    "solve_many",
    "oracle_rows",
    "oracle_episodes",
    "rms_over_oracle",
    "oracle_summary_episodes",
    "shipped_mpc_episodes",
    "MPC_DIR",
    "policy_episode",
    "run_policy_many",
    "read_episodes",
    "torque_key",
]

ORACLE_DIR = Path(__file__).resolve().parents[2] / "docs" / "results" / "oracle"
"""The shipped oracle results (``oracle.csv``, ``torques.npz``) of the held-out seeds of every scenario."""


def torque_key(scenario: str, seed: int, dt: float, horizon: float) -> str:
    """The key of an episode's torques in ``torques.npz``."""
    return f"{scenario}_{int(seed)}_{float(dt):g}_{float(horizon):g}"


def solve_episode(scenario: str, seed: int, dt: float, horizon: float | None) -> tuple[dict[str, Any], list[float]]:
    """One oracle solve (a job for :mod:`funnel_arm.experiments.executor`): its ``oracle.csv`` row and its torques."""
    from baselines.oracle import solve_oracle

    res = solve_oracle(scenario, seed, dt=dt, horizon=horizon)
    return res.row(), [float(u) for u in res.u]


def _parse(row: dict[str, str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in row.items():
        if k in ("scenario", "status"):
            out[k] = v
        elif k in ("seed", "iterations", "violations", "steps"):
            out[k] = int(float(v))
        elif k in ("converged", "success", "left_B", "completed"):
            out[k] = v == "True"
        else:
            out[k] = float(v) if v not in ("", "None") else None
    return out


def _read_rows(path: Path, parse: Any) -> list[dict[str, Any]]:
    """``parse`` of every row of the CSV file ``path`` (empty if there is none)."""
    if not path.exists():
        return []
    with path.open(newline="") as fh:
        return [parse(r) for r in csv.DictReader(fh)]


def read_oracle(directory: str | Path) -> list[dict[str, Any]]:
    """The rows of ``DIR/oracle.csv`` (empty if there is none)."""
    return _read_rows(Path(directory) / "oracle.csv", _parse)


def _same(row: dict[str, Any], scenario: str, dt: float, horizon: float) -> bool:
    return (
        row["scenario"] == scenario
        and math.isclose(row["dt"], dt, rel_tol=1e-12)
        and math.isclose(row["horizon"], horizon, rel_tol=1e-12)
    )


def _write(directory: Path, rows: list[dict[str, Any]], torques: dict[str, Any]) -> None:
    """Write ``torques.npz``, then ``oracle.csv``, each atomically (a kill between leaves no row without torques)."""
    import numpy as np

    from baselines.oracle import ORACLE_KEYS

    directory.mkdir(parents=True, exist_ok=True)
    rows = sorted(rows, key=lambda r: (r["scenario"], r["dt"], r["horizon"], r["seed"]))
    arrays = {k: np.asarray(v, dtype=float) for k, v in sorted(torques.items())}
    atomic_write(directory / "torques.npz", lambda tmp: np.savez_compressed(tmp, **arrays))
    write_csv(directory / "oracle.csv", rows, ORACLE_KEYS)


def _merge(directory: Path, row: dict[str, Any], key: str, u: list[float]) -> None:
    """Add one solved episode to ``DIR``'s files as they are on disk now, under a lock (several runs may share DIR)."""
    directory.mkdir(parents=True, exist_ok=True)
    try:
        lock = DirLock(directory / "oracle.csv", wait=True).acquire()
    except ParamError as exc:  # the directory of solve_many's out
        raise exc.renamed("out") from None
    with lock:
        torques = _read_torques(directory)
        torques[key] = u
        rows = [r for r in read_oracle(directory) if torque_key(r["scenario"], r["seed"], r["dt"], r["horizon"]) != key]
        _write(directory, [*rows, row], torques)


def _check_seeds(seeds: Any) -> None:
    if len(seeds) > MAX_EPISODES:
        raise ValueError(f"seeds: at most {MAX_EPISODES} episodes per call, got {len(seeds)}")


def _read_torques(directory: Path) -> dict[str, Any]:
    import numpy as np

    path = directory / "torques.npz"
    if not path.exists():
        return {}
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def _horizon_of(scenario: str, horizon: float | None) -> float:
    from funnel_env.scenarios import get_scenario

    return float(get_scenario(scenario).horizon if horizon is None else horizon)


def solve_many(
    scenario: str,
    seeds: list[int],
    out: str | Path,
    dt: float = 0.01,
    horizon: float | None = None,
    workers: int | None = None,
    ray_address: str | None = None,
    progress: bool = True,
) -> list[dict[str, Any]]:
    """Solve the oracle for ``seeds`` of ``scenario`` (those not yet in ``out``) and write the results.

    Returns the rows of ``scenario`` at ``dt``, ``horizon`` for ``seeds`` (solved now or before), in seed
    order. A seed whose solve raised is reported on stderr and has no row.
    """
    from funnel_env.scenarios import get_scenario

    get_scenario(scenario)
    _check_seeds(seeds)
    directory = Path(out)
    if directory.exists() and not directory.is_dir():
        raise ParamError("out", f"{{param}}: {directory} exists and is not a directory")
    hz = _horizon_of(scenario, horizon)
    rows = read_oracle(directory)
    torques = _read_torques(directory)
    done = {
        r["seed"] for r in rows if _same(r, scenario, dt, hz) and torque_key(scenario, r["seed"], dt, hz) in torques
    }
    todo = [int(s) for s in seeds if int(s) not in done]
    jobs = [Job(solve_episode, (scenario, s, dt, horizon), params={"scenario": scenario, "seed": s}) for s in todo]
    bar = _bar(len(jobs), f"oracle {scenario}") if progress else None
    failed = []
    try:
        for res in iter_results(jobs, workers=workers, ray_address=ray_address):
            if res.ok:
                row, u = res.value
                _merge(directory, row, torque_key(scenario, row["seed"], dt, hz), u)
            else:
                failed.append(res)
                print(f"oracle: {scenario} seed {res.params['seed']} failed: {res.error}", file=sys.stderr)
            if bar is not None:
                bar.update(1)
                bar.set_postfix_str(f"last {res.seconds:.1f} s")
    finally:
        if bar is not None:
            bar.close()
    if not jobs and not directory.joinpath("oracle.csv").exists():
        _write(directory, rows, torques)
    wanted = {int(s) for s in seeds}
    mine = [r for r in read_oracle(directory) if _same(r, scenario, dt, hz) and r["seed"] in wanted]
    return sorted(mine, key=lambda r: r["seed"])


POLICY_KEYS = (
    "policy",
    "scenario",
    "seed",
    "dt",
    "horizon",
    "fallbacks",
    "step_time_median",
    "step_time_max",
    "cpu_us_median",
    "cpu_us_p99",
)
"""The first columns of a policy's ``episodes.csv`` (``--policy``); the metrics of
:func:`funnel_env.metrics.summarize` follow."""


def policy_episode(policy: str, scenario: str, seed: int, dt: float, horizon: float | None) -> dict[str, Any]:
    """One closed-loop episode of the scripted ``policy`` in ``FunnelArm-v0`` (a job): its ``episodes.csv`` row.

    ``fallbacks`` is the policy's count of failed solves (the MPC's, 0 for others); the step times are the
    wall time of ``act`` per control step in s, ``cpu_us_median`` and ``cpu_us_p99`` its CPU time
    (``time.process_time``) per control step in µs (:data:`funnel_env.metrics.TIMING_COLUMNS`).
    """
    import numpy as np

    from baselines import make_policy
    from funnel_env.env import FunnelArmEnv
    from funnel_env.metrics import EpisodeRecorder, cpu_stats

    env = FunnelArmEnv(scenario, dt=dt, **({} if horizon is None else {"horizon": horizon}))
    obs, _ = env.reset(seed=int(seed))
    pi = make_policy(policy, env.task)
    rec = EpisodeRecorder(env.dt, env.horizon)
    times, cpu = [], []
    while True:
        t0, c0 = time.perf_counter(), time.process_time_ns()
        a = pi.act(obs)
        times.append(time.perf_counter() - t0)
        cpu.append((time.process_time_ns() - c0) / 1000.0)
        obs, _, term, trunc, info = env.step(a)
        rec.add(info)
        if term or trunc:
            break
    head = {"policy": policy, "scenario": scenario, "seed": int(seed), "dt": env.dt, "horizon": env.horizon}
    head.update(
        fallbacks=int(getattr(pi, "fallbacks", 0)),
        step_time_median=float(np.median(times)),
        step_time_max=float(np.max(times)),
        **cpu_stats(cpu),
    )
    return {**head, **rec.summary()}


def read_episodes(directory: str | Path) -> list[dict[str, Any]]:
    """The rows of ``DIR/episodes.csv`` (a policy's episodes, ``--policy``; empty if there is none)."""
    return _read_rows(Path(directory) / "episodes.csv", _parse_episode)


def _write_episodes(directory: Path, rows: list[dict[str, Any]]) -> None:
    from funnel_env.metrics import METRIC_KEYS

    directory.mkdir(parents=True, exist_ok=True)
    rows = sorted(rows, key=lambda r: (r["policy"], r["scenario"], r["dt"], r["horizon"], r["seed"]))
    write_csv(directory / "episodes.csv", rows, POLICY_KEYS + METRIC_KEYS)


def _merge_write(directory: Path, row: dict[str, Any]) -> list[dict[str, Any]]:
    """Add ``row`` to ``DIR/episodes.csv`` as it is on disk now, under a lock (several runs may share DIR)."""
    import fcntl

    directory.mkdir(parents=True, exist_ok=True)
    with (directory / ".episodes.lock").open("w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        key = ("policy", "scenario", "seed", "dt", "horizon")
        rows = [r for r in read_episodes(directory) if tuple(r[k] for k in key) != tuple(row[k] for k in key)]
        rows.append(row)
        _write_episodes(directory, rows)
    return rows


def run_policy_many(
    policy: str,
    scenario: str,
    seeds: list[int],
    out: str | Path,
    dt: float = 0.01,
    horizon: float | None = None,
    workers: int | None = None,
    ray_address: str | None = None,
) -> list[dict[str, Any]]:
    """Run ``policy`` closed loop on ``seeds`` of ``scenario`` (those not yet in ``out``), in parallel, resumable."""
    _check_seeds(seeds)
    directory = Path(out)
    hz = _horizon_of(scenario, horizon)
    rows = read_episodes(directory)
    done = {r["seed"] for r in rows if r["policy"] == policy and _same(r, scenario, dt, hz)}
    todo = [int(s) for s in seeds if int(s) not in done]
    jobs = [Job(policy_episode, (policy, scenario, s, dt, horizon), params={"seed": s}) for s in todo]
    bar = _bar(len(jobs), f"{policy} {scenario}")
    try:
        for res in iter_results(jobs, workers=workers, ray_address=ray_address):
            if res.ok:
                rows = _merge_write(directory, res.value)
            else:
                print(f"{policy}: {scenario} seed {res.params['seed']} failed: {res.error}", file=sys.stderr)
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    wanted = {int(s) for s in seeds}
    mine = [r for r in rows if r["policy"] == policy and _same(r, scenario, dt, hz) and r["seed"] in wanted]
    return sorted(mine, key=lambda r: r["seed"])


def _bar(total: int, desc: str) -> Any:
    if not total:
        return None
    try:
        from tqdm.auto import tqdm
    except ImportError:  # pragma: no cover - tqdm comes with the rl extra
        return None
    return tqdm(total=total, desc=desc, unit="episode", file=sys.stderr)


def oracle_rows(
    scenario: str,
    seeds: list[int],
    dt: float = 0.01,
    horizon: float | None = None,
    directory: str | Path = ORACLE_DIR,
    compute_missing: bool = True,
    workers: int | None = None,
) -> list[dict[str, Any]]:
    """The oracle's rows for ``seeds``: read from ``directory``, the missing ones solved (into ``directory``).

    With ``compute_missing=False`` the missing seeds are left out. CasADi is needed only to solve.
    """
    hz = _horizon_of(scenario, horizon)
    have = {r["seed"]: r for r in read_oracle(directory) if _same(r, scenario, dt, hz)}
    missing = [s for s in seeds if int(s) not in have]
    if missing and compute_missing:
        require_extra("casadi", what="solving the oracle for the seeds missing from the shipped results")
        solve_many(scenario, missing, directory, dt, horizon, workers=workers, progress=True)
        have = {r["seed"]: r for r in read_oracle(directory) if _same(r, scenario, dt, hz)}
    return [have[int(s)] for s in seeds if int(s) in have]


MPC_DIR = Path(__file__).resolve().parents[2] / "docs" / "results" / "mpc"
"""Shipped results of the MPC (``episodes.csv`` of ``funnel-arm oracle --policy mpc --scenario S --episodes N
--out docs/results/mpc``), which ``funnel-arm compare`` shows instead of running the MPC (slow)."""


def oracle_episodes(
    scenario: str,
    seeds: list[int],
    dt: float = 0.01,
    horizon: float | None = None,
    cache: str | Path | None = None,
    compute_missing: bool = True,
    directory: str | Path = ORACLE_DIR,
) -> dict[int, dict[str, Any]]:
    """The oracle's row of each seed: from the shipped ``directory`` or ``cache``, the rest solved into ``cache``.

    Seeds that cannot be had (no ``cache`` to solve into, ``compute_missing=False``, CasADi not installed, a
    failed solve) are left out; a note on stdout says so (stderr is kept for errors).
    """
    hz = _horizon_of(scenario, horizon)
    have: dict[int, dict[str, Any]] = {}
    for d in [directory] + ([cache] if cache is not None else []):
        torques = None
        for r in read_oracle(d):
            if _same(r, scenario, dt, hz) and r["seed"] not in have:
                if r.get("tv_per_s") is None:  # a row written before the metric existed: from its torques
                    torques = _read_torques(Path(d)) if torques is None else torques
                    r["tv_per_s"] = _tv_per_s(torques.get(torque_key(scenario, r["seed"], dt, hz)), dt)
                have[r["seed"]] = r
    missing = [int(s) for s in seeds if int(s) not in have]
    if missing and compute_missing and cache is not None:
        try:
            require_extra("casadi", what="solving the oracle for seeds missing from the shipped results")
        except ImportError as exc:
            print(f"note: no oracle row for {len(missing)} {scenario} seeds: {exc}")
        else:
            print(f"solving the oracle for {len(missing)} {scenario} seeds not in {directory}")
            for r in solve_many(scenario, missing, cache, dt, horizon, workers=0, progress=False):
                have[r["seed"]] = r
    elif missing:
        print(
            f"note: the oracle row of {scenario} covers {len(seeds) - len(missing)} of {len(seeds)} seeds "
            "(solve_oracle solves the others)"
        )
    return {int(s): have[int(s)] for s in seeds if int(s) in have}


def _tv_per_s(u: Any, dt: float) -> float | None:
    """The torque's total variation per second (:func:`funnel_env.metrics.summarize`'s), None without torques."""
    import numpy as np

    if u is None or len(u) == 0:
        return None
    return float(np.sum(np.abs(np.diff(np.asarray(u, dtype=float)))) / (len(u) * dt))


def rms_over_oracle(rms: dict[int, float], oracle: dict[int, dict[str, Any]]) -> float | None:
    """A policy's mean RMS error over the seeds that the oracle has, divided by the oracle's mean on them."""
    common = [s for s in rms if s in oracle]
    if not common:
        return None
    den = sum(oracle[s]["rms_error"] for s in common) / len(common)
    num = sum(rms[s] for s in common) / len(common)
    return num / den if den > 0 else None


def oracle_summary_episodes(oracle: dict[int, dict[str, Any]]) -> list[dict[str, Any]]:
    """The oracle's rows as per-episode metric dicts (:data:`funnel_env.metrics.METRIC_KEYS`), in seed order."""
    from funnel_env.metrics import METRIC_KEYS

    return [{k: oracle[s].get(k) for k in METRIC_KEYS} for s in sorted(oracle)]  # tv_per_s: absent from old files


def _parse_episode(row: dict[str, str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in row.items():
        if v in ("True", "False"):
            out[k] = v == "True"
        elif v in ("", "None"):
            out[k] = None
        elif k in ("policy", "scenario"):
            out[k] = v
        elif k in ("seed", "steps", "violations", "fallbacks"):
            out[k] = int(float(v))
        else:
            try:
                out[k] = float(v)
            except ValueError:
                out[k] = v
    return out


def shipped_mpc_episodes(
    scenario: str, seeds: list[int], directory: str | Path = MPC_DIR, policy: str = "mpc"
) -> list[dict[str, Any]] | None:
    """The shipped episodes of ``policy`` (``mpc``, ``mpc-funnel``) on ``scenario`` for exactly ``seeds`` (None
    unless every seed is there).

    They were run at the default control period (0.01 s) and each scenario's own horizon.
    """
    hz = _horizon_of(scenario, None)
    rows = [r for r in read_episodes(directory) if r["policy"] == policy and _same(r, scenario, 0.01, hz)]
    by_seed = {r["seed"]: r for r in rows}
    if not all(int(s) in by_seed for s in seeds):
        return None
    return [by_seed[int(s)] for s in seeds]
