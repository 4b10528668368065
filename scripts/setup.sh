#!/usr/bin/env bash
# One-shot, idempotent setup for a fresh Debian 12/13 machine (run as root, or with sudo available).
#   - Mesa lavapipe >= 24.3 (CPU Vulkan driver SAPIEN needs even for state observations)
#   - a virtual environment (.venv by default, VENV=... to change), torch 2.13.0 CPU first, then the package.
# Usage: bash scripts/setup.sh [--test]      (--test adds the test extras)
set -euo pipefail
cd "$(dirname "$0")/.."

VENV=${VENV:-.venv}
EXTRAS=""
[ "${1:-}" = "--test" ] && EXTRAS="[test]"

SUDO=""
[ "$(id -u)" -ne 0 ] && command -v sudo >/dev/null && SUDO=sudo

mesa_ok() {
  # lavapipe ships as libvulkan_lvp.so; the package version is Mesa's version
  local v
  v=$(dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null || true)
  [ -n "$v" ] && dpkg --compare-versions "$v" ge 24.3
}

if ! mesa_ok; then
  . /etc/os-release
  apt_target=()
  case "${VERSION_CODENAME:-}" in
    bookworm)
      list=/etc/apt/sources.list.d/torchrl-playbook-backports.list
      if [ ! -f "$list" ]; then
        echo "deb http://deb.debian.org/debian bookworm-backports main" | $SUDO tee "$list" >/dev/null
      fi
      apt_target=(-t bookworm-backports)
      ;;
    trixie|forky|sid|"") ;;
    *) echo "setup.sh: untested distribution '${VERSION_CODENAME}', trying its own mesa-vulkan-drivers" >&2 ;;
  esac
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${apt_target[@]}" \
    mesa-vulkan-drivers libvulkan1 >/dev/null
  mesa_ok || { echo "setup.sh: Mesa >= 24.3 could not be installed" >&2; exit 1; }
fi

PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null || PY=python3
if ! "$PY" -c "import ensurepip, venv" 2>/dev/null; then  # Debian splits venv out of python3
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq python3-venv python3-dev >/dev/null
fi
[ -x "$VENV/bin/python" ] || "$PY" -m venv "$VENV"

pip_quiet() {  # pip, minus the local mirror's "location is ignored" chatter; keeps pip's exit status
  "$VENV/bin/python" -m pip "$@" 2>&1 | { grep -v "is ignored: it is neither a file nor a directory" || true; }
  return "${PIPESTATUS[0]}"
}
# torch first, pinned to the CPU build on local disk; a bare 'torch' dependency would pull a CUDA build.
"$VENV/bin/python" -c "import torch, sys; sys.exit(torch.__version__.split('+')[0] != '2.13.0')" 2>/dev/null \
  || pip_quiet install -q torch==2.13.0
# the package and its dependencies; skipped when an editable install of this tree with these extras is there
stamp="$VENV/.torchrl_playbook-installed${EXTRAS}"
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
  pip_quiet install -q -e ".${EXTRAS}"
  touch "$stamp"
fi
echo "setup.sh: ready ($VENV)"
