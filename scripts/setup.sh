#!/usr/bin/env bash
# Set up vlnav on a fresh Debian/Ubuntu machine: rendering libraries, a virtual environment, the package.
# Idempotent: a second run only checks. Used by `make pipeline`, `make test` and .ci/run.
set -euo pipefail
cd "$(dirname "$0")/.."

VENV=${VLNAV_VENV:-.venv}
PYTHON=${PYTHON:-python3}

# Headless MuJoCo rendering through EGL (notes: libegl1 libgl1-mesa-dri libopengl0).
missing=()
for pkg in libegl1 libgl1-mesa-dri libopengl0; do
    dpkg -s "$pkg" >/dev/null 2>&1 || missing+=("$pkg")
done
if [ ${#missing[@]} -gt 0 ]; then
    if [ "$(id -u)" = 0 ]; then SUDO=""; else SUDO="sudo"; fi
    echo "setup: installing ${missing[*]}" >&2
    $SUDO apt-get update -qq && $SUDO apt-get install -y -qq "${missing[@]}" >/dev/null
fi

if [ ! -x "$VENV/bin/python" ]; then
    echo "setup: creating $VENV" >&2
    "$PYTHON" -m venv "$VENV"
fi
if ! "$VENV/bin/python" -c "import vlnav.common, vlnav.services, torch, zenoh, mujoco, transformers, pytest, xdist, mypy, tensorboard, av, pyarrow, kubernetes_validate" 2>/dev/null \
        || [ ! -x "$VENV/bin/ruff" ]; then
    echo "setup: installing dependencies (about a minute)" >&2
    "$VENV/bin/pip" install -q --upgrade pip
    # The CPU wheel: an unpinned torch would pull a multi-GB CUDA build. Users with a GPU install their own first.
    "$VENV/bin/python" -c "import torch" 2>/dev/null || "$VENV/bin/pip" install -q "torch==${VLNAV_TORCH_VERSION:-2.13.0}"
    "$VENV/bin/pip" install -q -e ".[test,tensorboard,video,dataset]"
fi
echo "setup: ready ($VENV)" >&2
