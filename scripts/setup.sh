#!/usr/bin/env bash
# Set up afp in ./.venv from the package registries only: system packages (apt, when root), Python 3.12 venv,
# afp with all extras, the example pi0 plugin, the lerobot-train integration, and robosuite without its numpy<2 'mink' pin (see DESIGN.md).
# Idempotent: a second run only checks. Usage: scripts/setup.sh [--dev]
set -euo pipefail
cd "$(dirname "$0")/.."
DEV=0; [ "${1:-}" = "--dev" ] && DEV=1

need_apt=()
have_pkg() { dpkg-query -W -f='${Status}' "$1" 2>/dev/null | grep -q "install ok installed"; }
if command -v dpkg-query >/dev/null 2>&1; then
  # MuJoCo offscreen rendering on the CPU: EGL through Mesa (llvmpipe), OSMesa as the fallback.
  for p in libegl1 libegl-mesa0 libgl1-mesa-dri libgl1 libosmesa6; do have_pkg "$p" || need_apt+=("$p"); done
  # The annotation tool's browser test drives Debian's chromium (Playwright never downloads a browser here).
  if [ "$DEV" = 1 ]; then have_pkg chromium || need_apt+=(chromium); fi
fi
if [ ${#need_apt[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "[setup] apt-get install ${need_apt[*]}"
    apt-get update -qq >/dev/null && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need_apt[@]}" >/dev/null
  else
    echo "[setup] warning: missing system packages ${need_apt[*]} (install them with apt for rendering/browser tests)" >&2
  fi
fi

PY=$(bash scripts/find-python.sh)
if [ ! -x .venv/bin/python ]; then
  echo "[setup] creating .venv with $PY"
  "$PY" -m venv .venv
fi
. .venv/bin/activate
export PIP_DISABLE_PIP_VERSION_CHECK=1
stamp=.venv/.afp-setup-$(cat pyproject.toml plugins/afp-adapter-pi0/pyproject.toml integrations/lerobot-train/pyproject.toml \
  scripts/setup.sh | sha256sum | cut -c1-16)
if [ ! -f "$stamp" ]; then
  echo "[setup] installing afp[all,dev], the example pi0 plugin and the lerobot-train integration (first run: a few minutes)"
  python -m pip install -q --upgrade pip
  # plugins/afp-adapter-pi0: the worked third-party afp adapter (entry point "pi0");
  # integrations/lerobot-train: the LeRobot plugin lerobot_policy_afp (policy types smolvla_afp / pi05_afp).
  python -m pip install -q -e ".[all,dev]" -e plugins/afp-adapter-pi0 -e integrations/lerobot-train
  # robosuite 1.5.2 pins mink==0.0.5 -> numpy<2, which clashes with lerobot's numpy>=2; robosuite runs on numpy 2.2
  # without mink (only its optional whole-body IK uses it), so install it without dependencies.
  python -m pip install -q --no-deps "robosuite==1.5.2"
  rm -f .venv/.afp-setup-*
  touch "$stamp"
fi
python -c "import afp, lerobot, robosuite, afp_adapter_pi0, lerobot_policy_afp" 2>/dev/null || { echo "[setup] import check failed" >&2; exit 1; }
echo "[setup] ready: $(python --version), afp $(python -c 'import afp; print(afp.__version__)')"
