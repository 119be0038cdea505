"""Learner: behaviour-cloning policy, offline and online training, checkpoints, and the student actor.

model.py (BCPolicy), train.py (offline train_bc), data.py (npz / MCAP arrays), checkpoint.py (safetensors +
JSON, atomic; PolicyUpdate blobs), joiner.py (EmbBatch + expert ActBatch by ids), online.py (replay buffer
and optimiser steps), service.py (`vlnav learner serve`), student.py (`vlnav student`), bench.py, commands.py.

Submodules are imported explicitly (``services.learner.model`` etc.) so that importing the package does
not pull in torch.
"""
