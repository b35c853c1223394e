#!/usr/bin/env bash
# Set up (scripts/setup.sh --dev), lint (ruff check, config in pyproject.toml) and run the whole test suite,
# plugins included. Extra args go to pytest. A lint finding fails the run before any test starts.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh --dev
. .venv/bin/activate
export HF_HUB_OFFLINE=1 MUJOCO_GL="${MUJOCO_GL:-egl}" PYOPENGL_PLATFORM="${PYOPENGL_PLATFORM:-egl}"
echo "[test] ruff check ."
ruff check .
set +e
python -m pytest -q "$@"
rc=$?
set -e
# pytest exit 5 = no tests collected: that is a failure for us, not a pass.
exit $rc
