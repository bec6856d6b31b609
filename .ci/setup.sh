#!/usr/bin/env bash
# Set up .venv for 4-Doodle: torch first and pinned (so pip never swaps in a multi-GB CUDA build),
# then the project with its model and dev extras (diffusers, transformers, pytest, ruff, mypy, bpy 5.0),
# and .venv45 with Blender 4.5 LTS as a module for the tests.
# Idempotent: a second run with the same pyproject.toml and setup script does nothing.
# pip byte-compiles every wheel it installs (a minute here): without it, where the environment sets
# PYTHONDONTWRITEBYTECODE (as this project's machines do), every process, every Blender and every
# worker the tests start would compile torch, diffusers and bpy from source again.
set -euo pipefail
cd "$(dirname "$0")/.."

PYTHON=${PYTHON:-python3.11}
command -v "$PYTHON" >/dev/null 2>&1 || PYTHON=python3
"$PYTHON" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))' || {
  echo "setup: Python 3.11 is needed (the bpy module is built for it); set PYTHON=/path/to/python3.11" >&2
  exit 1
}
TORCH=${DOODLE4D_TORCH:-torch==2.13.0}
stamp=".venv/.doodle4d-setup"
want="$(cat pyproject.toml .ci/setup.sh | sha256sum | cut -d' ' -f1) $TORCH"
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then
  exit 0
fi
# Blender 4.5 LTS as a module, without torch (like a stock Blender): the tests run the extension in
# both 4.5 and 5.0, with .venv's Python as the worker backend. Its wheels install beside .venv's
# (pip unpacks and compiles on one core), into a log shown if they fail.
[ -x .venv45/bin/python ] || "$PYTHON" -m venv .venv45
.venv45/bin/python -m pip install --quiet "bpy==4.5.*" numpy > .venv45/setup.log 2>&1 &
bpy45=$!
[ -x .venv/bin/python ] || "$PYTHON" -m venv .venv
.venv/bin/python -m pip install --quiet --upgrade pip
.venv/bin/python -m pip install --quiet "$TORCH"
.venv/bin/python -m pip install --quiet -e ".[models,dev,cluster]"
.venv/bin/python -c "import torch, diffusers, transformers, bpy, pytest"
if ! wait "$bpy45"; then
  cat .venv45/setup.log >&2
  echo "setup: installing bpy 4.5 into .venv45 failed (above)" >&2
  exit 1
fi
# the project itself without its dependencies (no torch, as in a stock Blender): the Blender-side
# test scripts import doodle4d.operators from it
.venv45/bin/python -m pip install --quiet --no-deps -e .
.venv45/bin/python -c "import bpy, sys; sys.exit(bpy.app.version[:2] != (4, 5))"
echo "$want" > "$stamp"
