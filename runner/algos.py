"""The stable-baselines3 algorithms that ``funnel-arm train`` can use, by name."""

from __future__ import annotations

from typing import Any

from runner.seeds import ALGOS

__all__ = ["ALGOS", "algo_class"]


def algo_class(algo: str, what: str = "algo") -> Any:
    """The stable-baselines3 class for ``algo``.

    Parameters
    ----------
    algo : {"ppo", "sac", "td3"}
        The algorithm's name (case-insensitive).
    what : str
        What to name in the error message (a flag, or the file the name was read from).

    Returns
    -------
    type
        ``stable_baselines3.PPO``, ``SAC`` or ``TD3``.

    Raises
    ------
    ValueError
        If ``algo`` is not one of :data:`ALGOS`.
    """
    name = str(algo).lower()
    if name not in ALGOS:
        raise ValueError(f"{what}: algo must be one of {list(ALGOS)}, got {algo!r}")
    import stable_baselines3 as sb3

    return {"ppo": sb3.PPO, "sac": sb3.SAC, "td3": sb3.TD3}[name]
