"""The training callback: periodic held-out evaluation, the best agent so far, atomic checkpoints, and the count of
funnel and beta violations of the training episodes (stable-baselines3 ``BaseCallback``)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from stable_baselines3.common.callbacks import BaseCallback

from baselines.safety import SafetySpec
from runner.agents import save_agent
from runner.files import replace_dir
from runner.inference import SB3Agent
from runner.rollout import PolicySpec, run_episodes
from runner.seeds import EVAL_SEED_BASE
from train.run_config import TrainConfig
from train.runs import EVAL_COLUMNS, SUCCESS_LEVEL, read_eval_rows, save_checkpoint, write_eval_rows

__all__ = ["TrainCallback", "evaluate_now"]


def evaluate_now(
    model: Any, venv: Any, scenario: str, n_eval: int, env_kwargs: dict[str, Any], safety: SafetySpec | None = None
) -> dict[str, Any]:
    """Evaluate the current model on ``n_eval`` held-out seeds of ``scenario`` and on ``paper``."""
    from stable_baselines3.common.vec_env import VecNormalize

    agent = SB3Agent(model, venv if isinstance(venv, VecNormalize) and venv.norm_obs else None)
    spec = PolicySpec(
        "agent",
        {k: env_kwargs[k] for k in ("normalize_action", "u_max", "dt") if k in env_kwargs},
        agent,
        safety=safety or SafetySpec(),
    )
    seeds = list(range(EVAL_SEED_BASE, EVAL_SEED_BASE + n_eval))
    s = run_episodes(spec, scenario, seeds).summary()
    p = run_episodes(spec, "paper", [EVAL_SEED_BASE]).summary()
    return {
        "timesteps": int(model.num_timesteps),
        "scenario": scenario,
        "episodes": n_eval,
        "rms_error": s["rms_error"],
        "max_abs_error": s["max_abs_error"],
        "violation_fraction": s["violation_fraction"],
        "success_rate": s["success_rate"],
        "min_beta_margin": s["min_beta_margin_min"],
        "max_funnel_ratio": s["max_funnel_ratio_max"],
        "max_abs_u": s["max_abs_u"],
        "paper_success": float(p["success_rate"]),
        "paper_rms_error": p["rms_error"],
    }


def _score(row: dict[str, Any]) -> tuple[float, float, float]:
    """Ordering of evaluations for ``best``: paper success, success rate, then small RMS error."""
    return (row["paper_success"], row["success_rate"], -row["rms_error"])


class TrainCallback(BaseCallback):
    """Periodic evaluation (TensorBoard + ``eval.csv`` + ``best.*``), atomic checkpoints, violation counts.

    Parameters
    ----------
    out : Path
        The run directory.
    cfg : TrainConfig
        The run: its scenario (held-out evaluation on it and on ``paper``), ``eval_freq`` and
        ``checkpoint_freq`` (steps between evaluations and between checkpoints; 0: never), ``eval_episodes``
        (held-out episodes per evaluation) and the training environment's keyword arguments (the evaluation
        takes its task keys).
    state : dict
        The run's state (``checkpoint/state.json``); its ``training_violations`` and ``time_to_success``
        are updated in place.
    meta : callable
        Returns the run's description now (for ``best.json`` and the checkpoints' wall time).
    on_evaluation : callable, optional
        Called with each evaluation row; returning False stops training (a pruned tuning trial).
    """

    def __init__(
        self,
        out: Path,
        cfg: TrainConfig,
        state: dict[str, Any],
        meta: Callable[[], dict[str, Any]],
        on_evaluation: Callable[[dict[str, Any]], bool | None] | None = None,
    ) -> None:
        super().__init__()
        self.out, self.scenario, self.n_eval, self.env_kwargs = (
            Path(out),
            cfg.scenario,
            cfg.eval_episodes,
            cfg.run.env_kwargs,
        )
        self.eval_freq, self.ckpt_freq = cfg.eval_freq, cfg.checkpoint_freq
        self.state, self.meta, self.on_evaluation = state, meta, on_evaluation
        self.last_eval = 0
        self.last_ckpt = 0
        self.best: tuple | None = None
        self.rows: list[dict[str, Any]] = []
        self.episode_flags: list[list[bool]] = []  # per sub-env: (left the funnel, left B) this episode
        self.logged_steps = -1

    def _on_training_start(self) -> None:
        self.last_eval = self.last_ckpt = self.num_timesteps
        # a resumed run continues the log of its checkpoint: rows written after it are dropped
        self.rows = read_eval_rows(self.out / "eval.csv", up_to=self.num_timesteps)
        if self.rows:
            self.best = max(
                _score({k: float(r[k]) for k in ("paper_success", "success_rate", "rms_error")}) for r in self.rows
            )
        if (self.out / "eval.csv").is_file():
            write_eval_rows(self.out / "eval.csv", self.rows)

    def _on_step(self) -> bool:
        self.count_violations(self.locals["infos"], self.locals["dones"])
        if self.eval_freq and self.num_timesteps - self.last_eval >= self.eval_freq:
            self.last_eval = self.num_timesteps
            row = self.evaluate()
            if self.on_evaluation is not None and self.on_evaluation(row) is False:  # e.g. a tuning trial pruned
                return False
        if self.ckpt_freq and self.num_timesteps - self.last_ckpt >= self.ckpt_freq:
            self.last_ckpt = self.num_timesteps
            wall = self.meta()["wall_time_s"]
            state = {**self.state, "wall_time_s": wall}
            replace_dir(self.out / "checkpoint", lambda d: save_checkpoint(self.model, self.training_env, d, state))
        return True

    def count_violations(self, infos: Any, dones: Any) -> None:
        """Add this step of every training sub-env to ``state["training_violations"]``."""
        tv = self.state["training_violations"]
        flags = self.episode_flags
        if len(flags) != len(infos):
            flags[:] = [[False, False] for _ in infos]
        for i, (info, done) in enumerate(zip(infos, dones, strict=True)):
            funnel = not info["funnel_ratio"] < 1.0  # NaN (a non-finite state) counts
            beta = not info["beta_margin"] > 0.0
            if funnel or beta:
                tv["violation_steps"] += 1
            flags[i][0] |= funnel
            flags[i][1] |= beta
            if done:
                tv["episodes"] += 1
                tv["funnel_violation_episodes"] += flags[i][0]
                tv["beta_exit_episodes"] += flags[i][1]
                flags[i] = [False, False]
        if dones.any() or tv["violation_steps"] != self.logged_steps:
            self.logged_steps = tv["violation_steps"]
            for k, v in tv.items():
                self.logger.record(f"train_violations/{k}", v)

    def evaluate(self) -> dict[str, Any]:
        safety = SafetySpec.from_dict(self.state.get("safety"))
        row = evaluate_now(self.model, self.training_env, self.scenario, self.n_eval, self.env_kwargs, safety)
        if self.state.get("time_to_success") is None and row["success_rate"] >= SUCCESS_LEVEL:
            self.state["time_to_success"] = {
                "success_level": SUCCESS_LEVEL,
                "timesteps": int(self.num_timesteps),
                "wall_time_s": self.meta()["wall_time_s"],
            }
        for k in EVAL_COLUMNS[3:]:
            self.logger.record(f"eval/{k}", row[k])
        self.logger.dump(self.num_timesteps)
        self.rows.append(row)
        write_eval_rows(self.out / "eval.csv", self.rows)
        if self.best is None or _score(row) > self.best:
            self.best = _score(row)
            save_agent(self.model, self.training_env, self.out / "best", {**self.meta(), "evaluation": row})
        return row
