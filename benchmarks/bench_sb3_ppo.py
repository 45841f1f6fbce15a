"""Time stable-baselines3 PPO on the batched SB3 adapter against PPO on ``DummyVecEnv``, in one run.

Both agents are built as ``funnel-arm train --algo ppo`` builds them: the hyperparameters of
``train/hyperparams/ppo.yml`` (``n_envs`` 8, ``n_steps`` 512, 10 epochs of minibatches of 128, ...), the
training environment keyword arguments, VecNormalize, seed 0, one torch thread. One uses
:func:`train.sb3_vec.make_sb3_vec_env` (the package's batched env behind SB3's ``VecEnv`` interface), the
other SB3's ``DummyVecEnv`` over ``gym.make("FunnelArm-v0")`` environments (``make_vec_env``), at the
same ``n_envs``. Each first learns one rollout untimed (imports, numba compilation, first allocations);
then ``--repeats`` timings of ``--steps`` steps each alternate between the two (so that both see the same
machine load), and the report gives, for each, the median steps per second of the whole of ``learn``
(what SB3 reports as ``time/fps``: collecting rollouts and the gradient updates) and of the rollout
collection alone, and the ratios.

Usage: ``funnel-arm bench-sb3`` (or ``python -m benchmarks.bench_sb3_ppo``) ``--steps 8192 --repeats 3``.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time
from dataclasses import dataclass, field
from typing import Any

from funnel_arm.commands.argtypes import int_at_least
from funnel_env.extras import require_extra
from funnel_env.numerics import describe

__all__ = ["PPOBenchResult", "build_ppo", "time_learn", "benchmark", "format_report", "add_arguments", "run", "main"]

KINDS = ("adapter", "dummy")
LABELS = {"adapter": "batched SB3 adapter (make_sb3_vec_env)", "dummy": "DummyVecEnv over gym.make"}


@dataclass
class PPOBenchResult:
    """Steps per second of every timing (in the order they ran), per kind: whole ``learn`` and rollouts only."""

    n_envs: int
    steps: int
    total: dict[str, list[float]] = field(default_factory=lambda: {k: [] for k in KINDS})
    rollout: dict[str, list[float]] = field(default_factory=lambda: {k: [] for k in KINDS})

    def median(self, what: str, kind: str) -> float:
        """The median of ``what`` (``"total"`` or ``"rollout"``) steps per second of ``kind``."""
        return statistics.median(getattr(self, what)[kind])


def build_ppo(kind: str, n_envs: int | None = None, seed: int = 0) -> Any:
    """A PPO agent as ``funnel-arm train --algo ppo`` builds it, on the adapter or on ``DummyVecEnv``."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    import funnel_env  # noqa: F401 - registers FunnelArm-v0
    from runner.seeds import ENV_ID
    from train.config import load_hyperparams, split_hyperparams
    from train.wrappers import TRAINING_DEFAULTS

    torch.set_num_threads(1)
    hp = split_hyperparams(load_hyperparams("ppo"))
    n = int(n_envs or hp["n_envs"])
    env_kwargs = {**TRAINING_DEFAULTS, **hp["env_kwargs"], "scenario": "random"}
    if kind == "adapter":
        from train.sb3_vec import make_sb3_vec_env

        venv = make_sb3_vec_env(n, seed, monitor=True, **env_kwargs)
    elif kind == "dummy":
        venv = make_vec_env(ENV_ID, n_envs=n, seed=seed, env_kwargs=env_kwargs, vec_env_cls=DummyVecEnv)
    else:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    if hp["normalize"] is not None:
        venv = VecNormalize(venv, **{"gamma": hp["algo_kwargs"].get("gamma", 0.99), **hp["normalize"]})
    return PPO(env=venv, seed=seed, verbose=0, device="cpu", **hp["algo_kwargs"])


def time_learn(model: Any, steps: int) -> tuple[float, float]:
    """``model.learn(steps)`` (continuing): steps per second of the whole call and of the rollout collection."""
    from stable_baselines3.common.callbacks import BaseCallback

    class RolloutTimer(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.seconds = 0.0
            self.t0 = 0.0

        def _on_rollout_start(self) -> None:
            self.t0 = time.perf_counter()

        def _on_rollout_end(self) -> None:
            self.seconds += time.perf_counter() - self.t0

        def _on_step(self) -> bool:
            return True

    cb = RolloutTimer()
    before = model.num_timesteps
    t0 = time.perf_counter()
    model.learn(steps, callback=cb, reset_num_timesteps=False, progress_bar=False)
    elapsed = time.perf_counter() - t0
    done = model.num_timesteps - before
    return done / elapsed, done / cb.seconds


def benchmark(steps: int = 8192, repeats: int = 3, n_envs: int | None = None) -> PPOBenchResult:
    """Warm both agents up (one untimed rollout each), then alternate ``repeats`` timings of ``steps`` steps."""
    models = {k: build_ppo(k, n_envs) for k in KINDS}
    per_rollout = models["adapter"].n_steps * models["adapter"].n_envs
    for m in models.values():
        m.learn(per_rollout, reset_num_timesteps=False, progress_bar=False)
    res = PPOBenchResult(models["adapter"].n_envs, steps)
    for r in range(repeats):
        for k in KINDS if r % 2 == 0 else KINDS[::-1]:
            total, rollout = time_learn(models[k], steps)
            res.total[k].append(total)
            res.rollout[k].append(rollout)
    for m in models.values():
        m.get_env().close()
    return res


def format_report(res: PPOBenchResult) -> str:
    """The report: median steps/s of each kind (whole learn and rollouts only), and the ratios."""
    import stable_baselines3
    import torch

    lines = [
        f"SB3 PPO on FunnelArm-v0 (train/hyperparams/ppo.yml, n_envs {res.n_envs}, {res.steps} steps per timing, "
        f"{len(res.total['adapter'])} interleaved timings each; median)",
        f"python {platform.python_version()}, stable-baselines3 {stable_baselines3.__version__}, torch "
        f"{torch.__version__} (1 thread), {platform.machine()}",
    ]
    for k in KINDS:
        lines.append(
            f"  {LABELS[k]:<40s} {res.median('total', k):8.0f} steps/s (learn)  "
            f"{res.median('rollout', k):8.0f} steps/s (rollouts only)"
        )
    lines.append(
        f"  ratio adapter / DummyVecEnv: {res.median('total', 'adapter') / res.median('total', 'dummy'):.2f}x (learn), "
        f"{res.median('rollout', 'adapter') / res.median('rollout', 'dummy'):.2f}x (rollouts only)"
    )
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``funnel-arm bench-sb3``."""
    parser.add_argument("--steps", type=int_at_least(1), default=8192, help="steps per timing (default 8192)")
    parser.add_argument("--repeats", type=int_at_least(1), default=3, help="timings of each (default 3)")
    parser.add_argument("--n-envs", type=int_at_least(1), default=None, help="environments (default: the file's, 8)")


def run(args: argparse.Namespace) -> int:
    """``funnel-arm bench-sb3``."""
    require_extra("yaml", "stable_baselines3", "torch", what="the SB3 benchmark")
    print(describe())
    print(format_report(benchmark(args.steps, args.repeats, args.n_envs)))
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m benchmarks.bench_sb3_ppo``."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
