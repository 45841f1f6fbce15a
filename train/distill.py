"""DAgger: a network distilled from the MPC on the learner's own states (``funnel-arm distill``).

Round ``r`` of ``rounds`` (Ross, Gordon & Bagnell 2011; Pan et al. 2018):

1. run ``episodes`` episodes of the training scenario (seeds drawn from the training range
   ``[0, TRAIN_SEED_LIMIT)``, never the evaluation seeds), each step applying the MPC's torque with
   probability ``beta_r`` and the current network's otherwise (round 0: the MPC only);
2. label every visited state with the MPC's torque. The MPC runs beside the episode, so its memory at each
   state is what it would be there: its last state is the previous one, its last torque (from which it
   estimates the disturbance) the torque that was applied, its warm start the plan of the previous state;
3. add the states and labels to the dataset of all rounds;
4. fit the MLP (:class:`~runner.netpolicy.MLP`, tanh) to the whole dataset: ``steps`` Adam steps on
   minibatches, from the previous round's weights (one torch thread, seeded by ``(seed, r)``).

The input normalisation is fixed from round 0's data. Each finished round is a checkpoint
``DIR/rounds/round-RR.npz`` (its new states and labels and the network after it, written atomically); a
run restarted on the same ``DIR`` continues after the last finished round, and gives the same network bit
for bit as an uninterrupted run. The episodes of a round are independent jobs: :func:`dagger` takes a
``map_episodes`` that runs them (in this process by default; the command line runs them on local worker
processes or Ray).
"""

from __future__ import annotations

import dataclasses
import json
import re
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from funnel_env.errors import ParamError
from runner.files import atomic_write, write_json
from runner.netpolicy import MLP, N_FEATURES, features, load_net, save_net
from runner.seeds import ENV_ID, TRAIN_SEED_LIMIT

__all__ = [
    "DistillConfig",
    "EXPERT",
    "default_betas",
    "run_episode",
    "fit",
    "dagger",
    "load_rounds",
    "check_out",
    "seed_runs",
    "CONFIG_FILE",
    "NET_NAME",
]

CONFIG_FILE = "distill.json"
"""The run's configuration in its directory (a restart must match it)."""

NET_NAME = "mpc_net"
"""The final network's file stem in the run directory."""


def default_betas(rounds: int) -> list[float]:
    """The MPC's share per round: 1, 0.5, 0.25, then 0."""
    return [(1.0, 0.5, 0.25)[r] if r < 3 else 0.0 for r in range(rounds)]


EXPERT: dict[str, Any] = {"interval": 0.01}
"""The expert's keyword arguments by default: the real-time MPC on 40 intervals of 10 ms, which tracks about 1 %
closer to the oracle than its default 20 ms grid (labelling is not bound to the control period)."""


@dataclass(frozen=True)
class DistillConfig:
    """What a distillation is (every field is recorded in ``DIR/distill.json``).

    Parameters
    ----------
    rounds : int
        DAgger rounds, >= 1.
    episodes : int
        Episodes per round, >= 1.
    seed : int
        Seeds the episode seeds, the mixing and the fit, in [0, TRAIN_SEED_LIMIT).
    scenario : str
        The training scenario (its episode seeds drawn from the training range).
    horizon : float, optional
        The training episodes' length in s (default the scenario's); longer than the scenario's 3 s, the
        episodes show the network the states after the reference's end (the ``long`` scenario runs 8 s).
    hidden : tuple of int
        Hidden layer widths.
    steps : int
        Adam steps per round, >= 1.
    lr : float
        Adam's learning rate, > 0.
    batch : int
        Minibatch rows, >= 1.
    betas : tuple of float, optional
        The probability of applying the MPC's torque in each round (default :func:`default_betas`).
    expert : dict
        Keyword arguments of the expert ``make_policy("mpc", task, **expert)`` (default :data:`EXPERT`).
    """

    rounds: int = 8
    episodes: int = 15
    seed: int = 0
    scenario: str = "random"
    horizon: float | None = None
    hidden: tuple[int, ...] = (256, 256)
    steps: int = 4000
    lr: float = 1e-3
    batch: int = 256
    betas: tuple[float, ...] | None = None
    expert: dict[str, Any] = field(default_factory=lambda: dict(EXPERT))

    def __post_init__(self) -> None:
        from funnel_env.scenarios import get_scenario

        for name in ("rounds", "episodes", "steps", "batch"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ParamError(name, f"{{param}} must be an integer >= 1, got {v!r}")
        if (
            isinstance(self.seed, bool)
            or not isinstance(self.seed, (int, np.integer))
            or not (0 <= self.seed < TRAIN_SEED_LIMIT)
        ):
            raise ParamError("seed", f"{{param}} must be an integer in [0, {TRAIN_SEED_LIMIT}), got {self.seed!r}")
        try:
            get_scenario(self.scenario)
        except ValueError as exc:
            raise ParamError("scenario", f"{{param}}: {exc}") from None
        if self.horizon is not None:
            from funnel_env.env import FunnelArmEnv

            try:
                FunnelArmEnv(self.scenario, horizon=self.horizon)
            except ValueError as exc:  # the environment's message names the horizon and its grid
                raise ParamError("horizon", f"{{param}}: {exc}") from None
        if not self.hidden or any(int(h) < 1 for h in self.hidden):
            raise ParamError("hidden", f"{{param}} must be widths >= 1, got {self.hidden!r}")
        if not (float(self.lr) > 0.0 and np.isfinite(self.lr)):
            raise ParamError("lr", f"{{param}} must be a finite number > 0, got {self.lr!r}")
        if self.betas is not None and (
            len(self.betas) != self.rounds or any(not 0.0 <= float(b) <= 1.0 for b in self.betas)
        ):
            raise ParamError(
                "betas", f"{{param}} must be {self.rounds} numbers in [0, 1] (one per round), got {self.betas!r}"
            )

    def beta(self, r: int) -> float:
        """The MPC's share in round ``r`` (round 0 always 1: there is no network yet)."""
        return 1.0 if r == 0 else float((self.betas or default_betas(self.rounds))[r])

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["hidden"] = list(self.hidden)
        d["betas"] = [self.beta(r) for r in range(self.rounds)]
        return d


# -- one episode: rollout and labels ---------------------------------------------------------------------
_EXPERTS: dict[str, Any] = {}


def _expert(task: Any, scenario: str, kwargs: dict[str, Any]) -> Any:
    """The MPC for ``task``, built once per process (its per-episode state is reset by the caller)."""
    from baselines import make_policy

    key = json.dumps([scenario, task.horizon, kwargs], sort_keys=True)
    if key not in _EXPERTS:
        _EXPERTS[key] = make_policy("mpc", task, **kwargs)
    return _EXPERTS[key]


def run_episode(
    net: dict[str, NDArray] | None,
    seed: int,
    beta: float,
    mix_seed: int,
    scenario: str = "random",
    expert: dict[str, Any] | None = None,
    horizon: float | None = None,
) -> dict[str, Any]:
    """One episode of the mixed policy, every state labelled by the MPC.

    Parameters
    ----------
    net : dict of ndarray or None
        The learner (:meth:`MLP.arrays`); None: the MPC acts at every step.
    seed : int
        The episode's seed.
    beta : float
        The probability of applying the MPC's torque at a step (else the learner's).
    mix_seed : int
        Seeds the per-step choice between the MPC and the learner.
    scenario : str
    expert : dict, optional
        Keyword arguments of ``make_policy("mpc", ...)`` (default :data:`EXPERT`).
    horizon : float, optional
        The episode's length (default the scenario's).

    Returns
    -------
    dict
        ``X`` (steps, N_FEATURES) float32, ``y`` (steps,) the MPC's ``u / u_max``, ``learner`` (steps,) bool:
        the step applied the learner's torque; ``seed``, ``steps``, ``success``.
    """
    import gymnasium as gym

    import funnel_env  # noqa: F401 - registers the env

    env = gym.make(ENV_ID, scenario=scenario, **({} if horizon is None else {"horizon": float(horizon)}))
    obs, _ = env.reset(seed=int(seed))
    task = env.unwrapped.task
    u_max, t_end = task.u_max, float(task.scenario.reference.tf)
    mpc = _expert(task, scenario, dict(EXPERT if expert is None else expert))
    mpc.reset(1)
    learner = None if net is None else MLP.from_arrays(net)
    rng = np.random.default_rng(int(mix_seed))
    x_prev, u_prev = obs[1:5].astype(float), 0.0
    X, y, by_learner = [], [], []
    violated = False
    while True:
        row = features(obs[None], x_prev[None], np.array([u_prev]), u_max, t_end)
        a_mpc = mpc.act(obs)
        u_mpc = float(a_mpc[0]) * (u_max if task.normalize_action else 1.0)
        use_learner = learner is not None and rng.random() >= beta
        u = float(np.clip(float(learner.infer(row)[0]) * u_max, -u_max, u_max)) if use_learner else u_mpc
        mpc._u_prev[0] = u  # the MPC's last-input memory: the torque applied (its disturbance estimate uses it)
        X.append(row[0])
        y.append(u_mpc / u_max)
        by_learner.append(use_learner)
        x_prev, u_prev = obs[1:5].astype(float), u
        obs, _, term, trunc, info = env.step(task.torque_to_action(np.array([u]))[0:1])
        violated |= bool(info.get("violation", False))
        if term or trunc:
            break
    env.close()
    success = bool(trunc and not term and not violated)
    return {
        "X": np.asarray(X, np.float32),
        "y": np.asarray(y, np.float32),
        "learner": np.asarray(by_learner),
        "seed": int(seed),
        "steps": len(y),
        "success": success,
    }


# -- the fit -----------------------------------------------------------------------------------------------
def _torch_mlp(hidden: Sequence[int]) -> Any:
    from torch import nn

    layers, n_in = [], N_FEATURES
    for h in hidden:
        layers += [nn.Linear(n_in, int(h)), nn.Tanh()]
        n_in = int(h)
    layers.append(nn.Linear(n_in, 1))
    return nn.Sequential(*layers)


def fit(
    X: NDArray, y: NDArray, mean: NDArray, std: NDArray, config: DistillConfig, seed: int, init: MLP | None = None
) -> MLP:
    """``config.steps`` Adam steps of the mean squared error on minibatches of ``config.batch`` rows of ``(X, y)``
    (an MLP of ``config.hidden``, learning rate ``config.lr``), from ``init`` if given.

    One torch thread; the initial weights (without ``init``) and the minibatches come from a generator
    seeded by ``seed``, so a fit is repeatable bit for bit on one machine.
    """
    import torch

    torch.set_num_threads(1)
    gen = torch.Generator().manual_seed(int(seed))
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(seed))
        model = _torch_mlp(config.hidden)
    linears = [m for m in model if isinstance(m, torch.nn.Linear)]
    if init is not None:
        with torch.no_grad():
            for lin, w, b in zip(linears, init.weights, init.biases, strict=True):
                lin.weight.copy_(torch.from_numpy(np.ascontiguousarray(w.T)))
                lin.bias.copy_(torch.from_numpy(b))
    xt = (torch.from_numpy(np.asarray(X, np.float32)) - torch.from_numpy(mean)) / torch.from_numpy(std)
    yt = torch.from_numpy(np.asarray(y, np.float32))[:, None]
    opt = torch.optim.Adam(model.parameters(), lr=config.lr)
    n = xt.shape[0]
    for _ in range(int(config.steps)):
        idx = torch.randint(n, (int(config.batch),), generator=gen)
        loss = torch.mean((model(xt[idx]) - yt[idx]) ** 2)
        opt.zero_grad()
        loss.backward()
        opt.step()
    ws = [lin.weight.detach().numpy().T.copy() for lin in linears]
    bs = [lin.bias.detach().numpy().copy() for lin in linears]
    return MLP(ws, bs, mean, std)


def normalisation(X: NDArray) -> tuple[NDArray, NDArray]:
    """Mean and standard deviation of the input columns (1 where a column is constant)."""
    mean = X.mean(axis=0).astype(np.float32)
    std = X.std(axis=0).astype(np.float32)
    std[~(std > 1e-6)] = 1.0
    return mean, std


# -- the loop ----------------------------------------------------------------------------------------------
def round_path(out: Path, r: int) -> Path:
    return Path(out) / "rounds" / f"round-{r:02d}.npz"


def _save_round(path: Path, data: dict[str, NDArray], net: MLP, info: dict[str, Any]) -> None:
    arrays = {**data, **{f"net_{k}": v for k, v in net.arrays().items()}}

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)

    atomic_write(path, write)
    write_json(path.with_suffix(".json"), info)


def load_rounds(out: str | Path) -> list[tuple[dict[str, NDArray], MLP, dict[str, Any]]]:
    """The finished rounds in ``out``: ``(data, network, info)`` each, in round order (stops at a gap)."""
    rounds = []
    r = 0
    while round_path(Path(out), r).is_file() and round_path(Path(out), r).with_suffix(".json").is_file():
        p = round_path(Path(out), r)
        with np.load(p, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files if not k.startswith("net_")}
            net = MLP.from_arrays({k[4:]: z[k] for k in z.files if k.startswith("net_")})
        rounds.append((data, net, json.loads(p.with_suffix(".json").read_text())))
        r += 1
    return rounds


def _sequential(fn: Callable[..., Any], kwargs_list: list[dict[str, Any]]) -> list[Any]:
    return [fn(**kw) for kw in kwargs_list]


def episode_jobs(config: DistillConfig, r: int, net: MLP | None) -> list[dict[str, Any]]:
    """The keyword arguments of :func:`run_episode` for the episodes of round ``r``."""
    rng = np.random.default_rng([config.seed, r])
    seeds = rng.integers(0, TRAIN_SEED_LIMIT, config.episodes)
    mix = rng.integers(0, 2**63 - 1, config.episodes)
    arrays = None if net is None else net.arrays()
    return [
        {
            "net": arrays,
            "seed": int(s),
            "beta": config.beta(r),
            "mix_seed": int(m),
            "scenario": config.scenario,
            "expert": config.expert,
            "horizon": config.horizon,
        }
        for s, m in zip(seeds, mix, strict=True)
    ]


def check_out(config: DistillConfig, out: str | Path) -> int:
    """The rounds finished in ``out`` (0 for a new run), or a ParamError naming ``out`` if it cannot hold this
    run: a file, a directory of other files, or a distillation of another configuration."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ParamError("out", f"{{param}}: {out} is a file, not a directory")
    if out.is_dir() and any(out.iterdir()) and not (out / CONFIG_FILE).is_file():
        raise ParamError(
            "out",
            f"{{param}}: {out} holds files that are not a distillation (no {CONFIG_FILE}); give a new or empty "
            "directory",
        )
    cfg_path = out / CONFIG_FILE
    if cfg_path.is_file():
        try:
            old = json.loads(cfg_path.read_text())
        except ValueError:
            raise ParamError("out", f"{{param}}: {cfg_path} is damaged (not JSON)") from None
        new = config.to_dict()
        if old != new:
            diff = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
            raise ParamError("out", f"{{param}}: {out} holds a distillation with other settings ({', '.join(diff)})")
    return len(load_rounds(out)) if out.is_dir() else 0


def seed_runs(config: DistillConfig, out: str | Path, seeds: Sequence[int]) -> list[tuple[DistillConfig, Path, int]]:
    """The distillations of several seeds, ``out/seed-S`` each (the layout of a training sweep), checked.

    Each is an ordinary distillation of ``config`` with ``seed = S`` (:func:`dagger` on ``out/seed-S``). Every
    one is checked before any starts, so that a bad one loses nothing.

    Parameters
    ----------
    config : DistillConfig
        The settings of every seed (its own ``seed`` is replaced).
    out : str or Path
        The directory of the seeds' runs: new, empty, or holding ``seed-S`` directories only (and hidden
        lock files).
    seeds : sequence of int
        Distinct seeds, each in ``[0, TRAIN_SEED_LIMIT)``.

    Returns
    -------
    list of (DistillConfig, Path, int)
        Per seed in the order given: its configuration, its run directory and its rounds already finished.

    Raises
    ------
    ParamError
        No seeds, a seed twice or out of range (naming ``seeds``); ``out`` a file or holding something other
        than seed directories, or a seed directory that cannot hold its run (:func:`check_out`; naming ``out``).
    """
    seeds = list(seeds)
    if not seeds:
        raise ParamError("seeds", "{param}: empty; give at least one seed")
    if len(set(seeds)) != len(seeds):
        raise ParamError("seeds", f"{{param}}: a seed is given twice in {seeds!r}")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ParamError("out", f"{{param}}: {out} is a file, not a directory")
    if out.is_dir():
        for entry in sorted(out.iterdir()):
            if not entry.name.startswith(".") and not (entry.is_dir() and re.fullmatch(r"seed-\d+", entry.name)):
                raise ParamError(
                    "out",
                    f"{{param}}: {out} holds {entry.name}, which is not a seed's distillation (seed-S); give a new "
                    "or empty directory",
                )
    runs = []
    for s in seeds:
        try:
            cfg = dataclasses.replace(config, seed=s)
        except ValueError as exc:
            raise ParamError("seeds", f"{{param}}: {exc}") from None
        run_dir = out / f"seed-{int(s)}"
        runs.append((cfg, run_dir, check_out(cfg, run_dir)))
    return runs


def dagger(
    config: DistillConfig,
    out: str | Path,
    map_episodes: Callable[[Callable[..., Any], list[dict[str, Any]]], list[dict[str, Any]]] | None = None,
    command: str = "",
    log: Callable[[str], None] | None = None,
) -> tuple[MLP, dict[str, Any]]:
    """Run (or continue) a distillation in ``out``; returns the final network and its JSON description.

    Parameters
    ----------
    config : DistillConfig
    out : str or Path
        The run directory: ``distill.json``, ``rounds/round-RR.{npz,json}``, at the end ``mpc_net.{json,npz}``.
        A directory that holds a run continues it (its ``distill.json`` must match ``config``).
    map_episodes : callable, optional
        ``map_episodes(run_episode, kwargs_list)`` returns the episodes' results in order (default: one after
        the other in this process).
    command : str
        Recorded in the network's JSON.
    log : callable, optional
        Called with one line per finished round.

    Raises
    ------
    ParamError
        Naming ``out``: ``out`` is a file, holds files that a distillation does not write, or holds a run of another
        configuration.
    """
    out = Path(out)
    check_out(config, out)
    run = map_episodes or _sequential
    cfg_path = out / CONFIG_FILE
    if not cfg_path.is_file():
        write_json(cfg_path, config.to_dict())
    done = load_rounds(out)
    data = [d for d, _, _ in done]
    infos = [i for _, _, i in done]
    net = done[-1][1] if done else None
    mean, std = (net.mean, net.std) if net is not None else (None, None)
    for r in range(len(done), config.rounds):
        t0 = time.perf_counter()
        episodes = run(run_episode, episode_jobs(config, r, net if r > 0 else None))
        t_label = time.perf_counter() - t0
        new = {
            "X": np.concatenate([e["X"] for e in episodes]),
            "y": np.concatenate([e["y"] for e in episodes]),
            "learner": np.concatenate([e["learner"] for e in episodes]),
            "seed": np.concatenate([np.full(e["steps"], e["seed"]) for e in episodes]),
        }
        data.append(new)
        if mean is None:
            mean, std = normalisation(new["X"])
        X = np.concatenate([d["X"] for d in data])
        y = np.concatenate([d["y"] for d in data])
        t1 = time.perf_counter()
        net = fit(
            X, y, mean, std, config, seed=int(np.random.default_rng([config.seed, r, 1]).integers(2**62)), init=net
        )
        t_fit = time.perf_counter() - t1
        pred = net(X)
        info = {
            "round": r,
            "beta": config.beta(r),
            "episodes": len(episodes),
            "labels": int(len(new["y"])),
            "labels_total": int(len(y)),
            "learner_steps": int(new["learner"].sum()),
            "successful_episodes": int(sum(e["success"] for e in episodes)),
            "train_rms_error": float(np.sqrt(np.mean((pred - y) ** 2))),
            "label_seconds": round(t_label, 2),
            "fit_seconds": round(t_fit, 2),
        }
        _save_round(round_path(out, r), new, net, info)
        infos.append(info)
        if log is not None:
            log(
                f"round {r + 1}/{config.rounds}: beta {info['beta']:g}, {info['successful_episodes']}/"
                f"{info['episodes']} episodes successful, {info['labels_total']} labels, fit rms "
                f"{info['train_rms_error']:.4f} (u/u_max), {t_label:.0f} s labelling, {t_fit:.0f} s fitting"
            )
    assert net is not None
    meta = {
        "name": "mpc-net",
        "kind": "dagger distillation of the MPC",
        "command": command,
        "expert": {"policy": "mpc", **config.expert},
        "config": config.to_dict(),
        "labels": int(sum(len(d["y"]) for d in data)),
        "label_seconds": round(sum(i["label_seconds"] for i in infos), 1),
        "fit_seconds": round(sum(i["fit_seconds"] for i in infos), 1),
        "rounds": infos,
    }
    save_net(out / NET_NAME, net, meta)
    return load_net(out / NET_NAME)
