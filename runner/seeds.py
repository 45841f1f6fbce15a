"""The env id, the algorithms' names and the seed ranges that every study shares.

A training run with seed ``S`` (``0 <= S < TRAIN_SEED_LIMIT``) seeds its environments with ``S, S + 1, ...``
and every later training episode is drawn from those generators; every evaluation episode is drawn from its own
seed, at least ``TRAIN_SEED_LIMIT`` (periodic evaluation during training: ``EVAL_SEED_BASE + i``; ``funnel-arm
compare``: ``COMPARE_SEED_BASE + i``), so evaluation seeds never overlap training seeds.
"""

from __future__ import annotations

from typing import Any

from funnel_env.checks import check_int

__all__ = [
    "ALGOS",
    "COMPARE_SEED_BASE",
    "ENV_ID",
    "EVAL_SEED_BASE",
    "MAX_EPISODES",
    "TRAIN_SEED_LIMIT",
    "check_episodes",
]

ENV_ID = "FunnelArm-v0"
ALGOS = ("ppo", "sac", "td3")
TRAIN_SEED_LIMIT = 1_000_000
EVAL_SEED_BASE = 1_000_000
COMPARE_SEED_BASE = 2_000_000
MAX_EPISODES = 10_000
"""Most episodes of one evaluation (they run as one batch: 10000 episodes of LQR on ``random`` peak at 366 MB
against 205 MB for one); also the most oracle solves or policy episodes of one ``funnel-arm oracle`` call."""


def check_episodes(name: str, n: Any) -> int:
    """``n`` if it is an integer in ``[1, MAX_EPISODES]``; else a :class:`~funnel_env.errors.ParamError` of the
    parameter ``name`` that states the range."""
    return check_int(name, n, 1, MAX_EPISODES)
