"""funnel-arm: output tracking of a non-minimum phase, underactuated robot arm (Berger & Lanza, IFAC 2021).

Importing the package registers ``FunnelArm-v0`` with Gymnasium::

    import gymnasium as gym
    import funnel_env  # noqa: F401

    env = gym.make("FunnelArm-v0")                      # the paper's case study
    env = gym.make("FunnelArm-v0", scenario="random")   # randomised disturbance and target
"""

from gymnasium.envs.registration import register, registry

from funnel_env.env import OBS_INDEX, OBS_NAMES, FunnelArmEnv, TaskSpec
from funnel_env.params import PAPER_PARAMS, ArmParams
from funnel_env.scenarios import SCENARIOS, Scenario, get_scenario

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
