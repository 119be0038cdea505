"""Learner: behaviour-cloning policy, offline and online training, checkpoints, and the student actor.

config.py (every command's settings, which are its options), model.py (BCPolicy), train.py (offline
train_bc, `vlnav learner train`), data.py (npz / MCAP arrays), checkpoint.py (safetensors + JSON, atomic;
PolicyUpdate blobs), joiner.py (EmbBatch + expert ActBatch by ids), online.py (replay buffer and optimiser
steps), service.py (`vlnav learner serve`), student.py (`vlnav student`), commands.py (the COMMANDS). Its
benchmark is services/bench/learner.py.

Submodules are imported explicitly (``services.learner.model`` etc.) so that importing the package does
not pull in torch.
"""
