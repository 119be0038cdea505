"""Learner: behaviour-cloning policy, its training, checkpoints and the online stream joiner.

Submodules are imported explicitly (``services.learner.model`` etc.) so that importing the package does
not pull in torch.
"""
