"""Shared pieces of vlnav: task definition, wire messages, key expressions, the zenoh bus."""

__version__ = "0.1.0"

import os as _os

# MuJoCo picks its GL backend when first imported; headless machines need EGL (or OSMesa), and an explicit
# MUJOCO_GL from the user wins. Set here because every process imports common before any mujoco user.
_os.environ.setdefault("MUJOCO_GL", "egl")
