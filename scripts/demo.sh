#!/usr/bin/env bash
# Set up, then run the main job on built-in data. Extra args go to the command.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
. .venv/bin/activate
export HF_HUB_OFFLINE=1 MUJOCO_GL="${MUJOCO_GL:-egl}" PYOPENGL_PLATFORM="${PYOPENGL_PLATFORM:-egl}"
if afp demo --help >/dev/null 2>&1; then
  exec afp demo "$@"
fi
# Until `afp demo` lands: a real end-to-end AFP fine-tune of the ACT plugin on the built-in toy dataset.
out=${AFP_DEMO_OUT:-runs/demo}
rm -rf "$out"
afp toydata --out "$out/data" --episodes 12 --frames 20 --size 64
afp finetune --adapter act --dataset "$out/data" --output-dir "$out/afp" --steps 200 --batch-size 16 \
  --set afp.lam=10 --set optim.lr=3e-4 --set log_every=10 --set save_every=100 "$@"
echo "demo done: logs $out/afp/log.jsonl, curves $out/afp/curves.png, policy $out/afp/policy"
