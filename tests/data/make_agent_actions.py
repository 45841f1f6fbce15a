"""Write ``agent_actions.npz``: the actions of every shipped agent in its pickled format (SB3 ``.zip`` + ``.pkl``).

The weights-only files that replaced them must give the same actions bit for bit
(``tests/runner/test_agent_format.py``).
The pickled files are in the project's history (``git show REV:train/agents/sac.zip``); with them in place, run
``python tests/data/make_agent_actions.py`` once (with the project on ``PYTHONPATH``: importing ``funnel_env`` first
pins the numerics, as the tests do). It loads them with stable-baselines3 and ``pickle`` directly.

Observations: 256 rows (one full block of the batched network, so that the block size does not enter), drawn
with ``numpy.random.default_rng(7)``, scale 2, the first 32 rows times 50 (saturated actions). Agents:
``observations`` are normalised with the agent's VecNormalize statistics, then ``model.predict(...,
deterministic=True)``; the learned attacker (no normalisation) gets them as float32. An agent trained in the data
format (no ``converted`` in its JSON, e.g. ``sac_robust_filtered``) has no pickled original and no entry.
"""

from __future__ import annotations

import pickle
from pathlib import Path

import funnel_env  # noqa: F401 - pins the numerics (funnel_env.numerics) before numpy and torch load

# isort: split
import numpy as np

ROOT = Path(__file__).resolve().parents[2]


def observations() -> np.ndarray:
    """The 256 observations of the fixture."""
    obs = np.random.default_rng(7).normal(scale=2.0, size=(256, 17))
    obs[:32] *= 50.0
    return obs


def main() -> None:
    import stable_baselines3 as sb3
    import torch

    torch.set_num_threads(1)  # as the agents are loaded for evaluation
    obs = observations()
    out: dict[str, np.ndarray] = {"observations": obs}
    classes = {"ppo": sb3.PPO, "sac": sb3.SAC, "td3": sb3.TD3}
    for zpath in sorted((ROOT / "train" / "agents").glob("*.zip")):
        cls = classes[zpath.stem.split("_")[0]]
        model = cls.load(zpath, device="cpu")
        x = obs
        if zpath.with_suffix(".pkl").is_file():
            with open(zpath.with_suffix(".pkl"), "rb") as fh:
                x = pickle.load(fh).normalize_obs(obs)
        out[zpath.stem] = model.predict(x, deterministic=True)[0]
    attacker = sb3.PPO.load(ROOT / "train" / "attackers" / "adv-learned.zip", device="cpu")
    out["adv-learned"] = attacker.predict(obs.astype(np.float32), deterministic=True)[0]
    np.savez(Path(__file__).with_name("agent_actions.npz"), **out)
    print(", ".join(f"{k} {v.shape}" for k, v in out.items()))


if __name__ == "__main__":
    main()
