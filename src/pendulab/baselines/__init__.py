"""Baselines beside the paper's REINFORCE: PPO from Stable-Baselines3 (``docs/ppo.md``).

``import pendulab.baselines`` needs neither Stable-Baselines3 nor torch: they are imported
inside the functions that use them, and a missing one is a one-line
:class:`~pendulab.errors.PendulabError` saying how to install the ``sb3`` extra.

* :class:`PPOConfig`: every hyper-parameter in one place (``ppo_config``);
* :func:`train_ppo`: one agent per seed until the paper's threshold (``ppo``);
* :func:`policy_from_sb3`: an SB3 actor as an exact ``pendulab.policy/1`` controller
  (``sb3_policy``).
"""

from pendulab.baselines.ppo import EpisodeLog, PPOResult, PPOSeedResult, train_ppo
from pendulab.baselines.ppo_config import PPOConfig
from pendulab.baselines.sb3_policy import INSTALL_SB3, policy_from_sb3, require_sb3

__all__ = ["INSTALL_SB3", "EpisodeLog", "PPOConfig", "PPOResult", "PPOSeedResult",
           "policy_from_sb3", "require_sb3", "train_ppo"]
