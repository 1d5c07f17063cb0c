#!/usr/bin/env bash
# One-shot set-up on a fresh machine: system GL libraries (when root), a virtualenv in .venv,
# and the project with its dev extras at the pinned versions. Safe to run again.
# Usage: scripts/setup.sh [--bake]   (--bake also installs anny, to re-bake the default body)
set -euo pipefail
cd "$(dirname "$0")/.."

apt_pkgs=(libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1 xvfb xauth)
missing=()
for p in "${apt_pkgs[@]}"; do dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p"); done
if [ ${#missing[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "setup: installing ${missing[*]}"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null
  else
    echo "setup: warning: missing system packages ${missing[*]} (offscreen rendering needs them)" >&2
  fi
fi

PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
extras="dev"
[ "${1:-}" = "--bake" ] && extras="dev,bake"
.venv/bin/python -m pip install -q --disable-pip-version-check -c constraints.txt -e ".[${extras}]"
echo "setup: ready (.venv/bin/ngif --help)"
