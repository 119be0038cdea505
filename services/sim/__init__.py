"""MuJoCo simulation: task arena (MJCF), vectorised env, gymnasium wrapper, sim worker service."""

import os

# MuJoCo picks its GL backend when first imported; headless machines need EGL (or OSMesa), and an
# explicit MUJOCO_GL from the user wins.
os.environ.setdefault("MUJOCO_GL", "egl")
