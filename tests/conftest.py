"""Shared fixtures come from the vlnav_testing plugin (tests/vlnav_testing.py)."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

pytest_plugins = ["vlnav_testing"]
