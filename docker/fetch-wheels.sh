#!/usr/bin/env bash
# Put every wheel the image needs into docker/wheels/ (part of the build context), so that the image build
# installs offline (`pip install --no-index`) and takes the CPU torch wheel rather than PyPI's multi-GB CUDA
# build. Versions follow this checkout's venv when there is one (the image runs what the tests ran).
#
#   docker/fetch-wheels.sh              # python/pip: $PYTHON (default .venv/bin/python, else python3)
#
# The wheels are for CPython 3.11 on manylinux x86_64 (Debian bookworm's python3).
set -euo pipefail
cd "$(dirname "$0")/.."

py="${PYTHON:-}"
if [[ -z "$py" ]]; then
    if [[ -x .venv/bin/python ]]; then py=.venv/bin/python; else py=python3; fi
fi
dest=docker/wheels
mkdir -p "$dest"

reqs="$(mktemp)"; cons="$(mktemp)"
trap 'rm -f "$reqs" "$cons"' EXIT
"$py" - "$reqs" <<'PY'
import sys, tomllib
deps = tomllib.load(open("pyproject.toml", "rb"))["project"]["dependencies"]
open(sys.argv[1], "w").write("\n".join(deps) + "\n")
PY
# Pin to the venv's versions (without the editable project itself).
"$py" -m pip freeze --exclude-editable 2>/dev/null | grep -v -E '^(-e |vlnav)' > "$cons" || true
torch_pin="${VLNAV_TORCH_VERSION:-2.13.0}"
"$py" -m pip download --quiet --dest "$dest" --only-binary=:all: --python-version 3.11 \
    --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
    --platform linux_x86_64 --platform any \
    -c "$cons" "torch==$torch_pin" setuptools wheel -r "$reqs"
# A CUDA torch from the index would drag in nvidia-* wheels: refuse it (the image is CPU-only by default).
if ls "$dest" | grep -q '^nvidia_'; then
    echo "fetch-wheels: CUDA wheels were fetched (nvidia_*); use a CPU torch wheel (see docs/deployment.md)" >&2
    exit 1
fi
echo "$(ls "$dest"/*.whl | wc -l) wheels, $(du -sh "$dest" | cut -f1) in $dest"
