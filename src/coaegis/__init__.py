"""coaegis: co-design of a machine and its controller with deep reinforcement learning.

The installed package is this one name. Its two halves are `coaegis.common`, the library (design
spaces, the Gaussian mixture, PPO, the cases, messages, config; no processes, no transport),
and `coaegis.services`, the processes of a run over Zenoh and the `coaegis` command. Importing
coaegis registers the cases' Gymnasium envs:

    import gymnasium as gym
    import coaegis
    env = gym.make("coaegis/ThermalGlider-v0", render_mode="rgb_array")
"""

from __future__ import annotations

from coaegis.common.envs import GLIDER_ENV_ID, PPF_ENV_ID, SMD_ENV_ID  # (registers the envs)

__version__ = "0.1.0"
__all__ = ["GLIDER_ENV_ID", "PPF_ENV_ID", "SMD_ENV_ID", "__version__"]
