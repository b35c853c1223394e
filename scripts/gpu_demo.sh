#!/usr/bin/env bash
# Device side of the gpu preset's hand-off (afp/demo/gpu.py says why and how):
#   bash scripts/gpu_demo.sh receive | run | fetch NAME
# A load's files move into .gpu/in; the first load's wheels (what the device image lacks for a fine-tune)
# are installed once into .gpu/site, without their dependencies: the image's torch and numpy are used.
set -euo pipefail
export AFP_CALL_T0=${AFP_CALL_T0:-$(date +%s)}  # when the call began: the run's deadline leaves time to return
cd "$(dirname "$0")/.."
G=${AFP_GPU_DIR:-.gpu}
mkdir -p "$G/in"
for d in "$G"/load*/; do
  [ -d "$d" ] || continue
  mv -f "$d"* "$G/in/" && rmdir "$d"
done
if compgen -G "$G/in/*.whl" >/dev/null && [ ! -f "$G/site/.installed" ]; then
  rm -rf "$G/site.tmp" "$G/site"  # into a temporary first: a failed install leaves nothing that looks installed
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target "$G/site.tmp" "$G"/in/*.whl
  touch "$G/site.tmp/.installed" && mv "$G/site.tmp" "$G/site"
fi
case $G in /*) SITE=$G/site ;; *) SITE=$PWD/$G/site ;; esac
export PYTHONPATH="$SITE:$PWD:$PWD/plugins/afp-adapter-pi0/src:$PWD/integrations/lerobot-train/src${PYTHONPATH:+:$PYTHONPATH}"
export HF_HUB_OFFLINE=1 PYTHONUNBUFFERED=1 AFP_GPU_DIR="$G"
exec python3 scripts/gpu_demo.py "$@"
