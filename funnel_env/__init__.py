"""funnel-arm: output tracking of a non-minimum phase, underactuated robot arm (Berger & Lanza, IFAC 2021).

Importing the package registers ``FunnelArm-v0`` with Gymnasium::

    import gymnasium as gym
    import funnel_env  # noqa: F401

    env = gym.make("FunnelArm-v0")                      # the paper's case study
    env = gym.make("FunnelArm-v0", scenario="random")   # randomised disturbance and target

Importing the package first pins the CPU code paths of numpy, torch, numba and OpenBLAS, so that results
match on any x86-64 CPU (:mod:`funnel_env.numerics`; ``FUNNEL_ARM_NATIVE_MATH=1`` opts out).
"""

# First, before gymnasium loads numpy: the variables are read once, when each numeric library loads.
from funnel_env import numerics as _numerics  # isort: skip

_numerics.pin()
from gymnasium.envs.registration import register, registry  # noqa: E402

from funnel_env.env import OBS_INDEX, OBS_NAMES, FunnelArmEnv, TaskSpec  # noqa: E402
from funnel_env.params import PAPER_PARAMS, ArmParams  # noqa: E402
from funnel_env.scenarios import SCENARIOS, Scenario, get_scenario  # noqa: E402

__all__ = [
    "ArmParams",
    "PAPER_PARAMS",
    "FunnelArmEnv",
    "TaskSpec",
    "OBS_NAMES",
    "OBS_INDEX",
    "SCENARIOS",
    "Scenario",
    "get_scenario",
    "__version__",
]

__version__ = "0.1.0"

if "FunnelArm-v0" not in registry:
    register(
        id="FunnelArm-v0",
        entry_point="funnel_env.env:FunnelArmEnv",
        vector_entry_point="funnel_env.vector:FunnelArmVectorEnv",
    )
