"""Learner: behaviour-cloning policy, offline and online training, checkpoints, and the student actor.

config.py (every command's settings, which are its options), model.py (BCPolicy), train.py (offline
train_bc, `vlnav learner train`), data.py (npz / MCAP arrays), checkpoint.py (safetensors + JSON, atomic;
PolicyUpdate blobs), joiner.py (EmbBatch + expert ActBatch by ids), online.py (replay buffer and optimiser
steps), service.py (`vlnav learner serve`), student.py (`vlnav student`), commands.py (the COMMANDS). Its
benchmark is services/bench/learner.py.

The face (what the rest of vlnav imports, as ``from vlnav.services.learner import BCPolicy``): the settings
``LearnerConfig``, ``OfflineConfig``, ``StudentConfig``, ``BCTrainConfig``; ``BCPolicy``; checkpoints
(``save_checkpoint``, ``load_checkpoint``, ``policy_from_bytes``, ``CheckpointError``); offline training
(``train_bc``, ``load_training_data``, ``LOSS_CSV``, ``open_tensorboard``, ``require_tensorboard``); the
services' loops ``run_learner`` and ``run_student`` with ``POLICY_CALL_ROWS``; ``Memory`` (a policy's context);
the task facts of recordings and checkpoints (``task_facts``, ``student_settings``). Names are imported when
first used, so importing this package loads no torch or numpy.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from vlnav.common import faces

if TYPE_CHECKING:
    from vlnav.services.learner.checkpoint import CheckpointError, load_checkpoint, policy_from_bytes, save_checkpoint
    from vlnav.services.learner.config import BCTrainConfig, LearnerConfig, OfflineConfig, StudentConfig
    from vlnav.services.learner.context import Memory
    from vlnav.services.learner.data import load as load_training_data
    from vlnav.services.learner.facts import student_settings, task_facts
    from vlnav.services.learner.model import BCPolicy
    from vlnav.services.learner.service import run as run_learner
    from vlnav.services.learner.student import POLICY_CALL_ROWS
    from vlnav.services.learner.student import run as run_student
    from vlnav.services.learner.train import LOSS_CSV, open_tensorboard, require_tensorboard, train_bc

__all__ = [
    "LOSS_CSV",
    "POLICY_CALL_ROWS",
    "BCPolicy",
    "BCTrainConfig",
    "CheckpointError",
    "LearnerConfig",
    "Memory",
    "OfflineConfig",
    "StudentConfig",
    "load_checkpoint",
    "load_training_data",
    "open_tensorboard",
    "policy_from_bytes",
    "require_tensorboard",
    "run_learner",
    "run_student",
    "save_checkpoint",
    "student_settings",
    "task_facts",
    "train_bc",
]

_WHERE = {
    "CheckpointError": "checkpoint",
    "load_checkpoint": "checkpoint",
    "policy_from_bytes": "checkpoint",
    "save_checkpoint": "checkpoint",
    "BCTrainConfig": "config",
    "LearnerConfig": "config",
    "OfflineConfig": "config",
    "StudentConfig": "config",
    "Memory": "context",
    "load_training_data": "data:load",
    "student_settings": "facts",
    "task_facts": "facts",
    "BCPolicy": "model",
    "run_learner": "service:run",
    "POLICY_CALL_ROWS": "student",
    "run_student": "student:run",
    "LOSS_CSV": "train",
    "open_tensorboard": "train",
    "require_tensorboard": "train",
    "train_bc": "train",
}

__getattr__, __dir__ = faces.lazy(__name__, _WHERE)
