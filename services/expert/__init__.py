"""vlnav expert service: the privileged experts (pursuit, PPO) that answer the sim's observation batches.

The face (what the rest of vlnav imports, as ``from vlnav.services.expert import make_expert``): ``ServeConfig``
and ``ExpertEvalConfig`` (settings), ``default_checkpoint`` (the repository's PPO checkpoint of a profile),
``Expert`` and ``make_expert`` (an expert policy by name), ``PPOExpert``, ``StateVecEnv`` (the SB3 vector env
over privileged states) and ``state_features`` (the policy inputs of privileged states). Names are imported
when first used, so importing this package loads no torch, numpy or mujoco.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from vlnav.common import faces

if TYPE_CHECKING:
    from vlnav.services.expert.config import ExpertEvalConfig, ServeConfig, default_checkpoint
    from vlnav.services.expert.features import features as state_features
    from vlnav.services.expert.policies import Expert
    from vlnav.services.expert.policies import make as make_expert
    from vlnav.services.expert.ppo import PPOExpert
    from vlnav.services.expert.sb3_env import StateVecEnv

__all__ = [
    "Expert",
    "ExpertEvalConfig",
    "PPOExpert",
    "ServeConfig",
    "StateVecEnv",
    "default_checkpoint",
    "make_expert",
    "state_features",
]

_WHERE = {
    "ExpertEvalConfig": "config",
    "ServeConfig": "config",
    "default_checkpoint": "config",
    "state_features": "features:features",
    "Expert": "policies",
    "make_expert": "policies:make",
    "PPOExpert": "ppo",
    "StateVecEnv": "sb3_env",
}

__getattr__, __dir__ = faces.lazy(__name__, _WHERE)
