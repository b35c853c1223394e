#!/usr/bin/env bash
# Print the path of a Python >= 3.12 interpreter (lerobot 0.6.1 needs 3.12), or fail with a hint.
for cand in "${AFP_PYTHON:-}" python3.12 python3.13 python3; do
  [ -n "$cand" ] || continue
  p=$(command -v "$cand" 2>/dev/null) || continue
  if "$p" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 12) else 1)' 2>/dev/null; then echo "$p"; exit 0; fi
done
# pyenv installs that are not on PATH as shims
for p in "$HOME"/.pyenv/versions/3.1[2-9]*/bin/python3; do
  [ -x "$p" ] && { echo "$p"; exit 0; }
done
echo "error: afp needs Python >= 3.12 (lerobot 0.6.1). Install it (e.g. 'pyenv install 3.12') or set AFP_PYTHON=/path/to/python3.12" >&2
exit 1
