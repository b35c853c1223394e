#!/usr/bin/env bash
# Set up, then run the main job on built-in data: `afp demo` (the whole AFP loop on a simulated task,
# direct vs AFP, report in runs/demo/report.html). Extra args go to `afp demo`, e.g. --quick.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
. .venv/bin/activate
export HF_HUB_OFFLINE=1 MUJOCO_GL="${MUJOCO_GL:-egl}" PYOPENGL_PLATFORM="${PYOPENGL_PLATFORM:-egl}"
exec afp demo "$@"
