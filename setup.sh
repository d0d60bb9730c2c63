#!/usr/bin/env bash
# Sets up a Debian/Ubuntu machine for ppo.py: a venv in .venv with the requirements (a CPU torch where there is no
# NVIDIA GPU) and, when SAPIEN finds no Vulkan device it accepts, Mesa's lavapipe CPU driver (Mesa >= 23).
#   bash setup.sh          # trainer only
#   bash setup.sh --dev    # also pytest, for the tests
set -euo pipefail
cd "$(dirname "$0")"
PY=${PYTHON:-python3}
SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO=sudo
log() { echo "[setup] $*"; }

if [ ! -x .venv/bin/python ]; then
  log "creating .venv with $($PY --version)"
  $PY -m venv .venv || { echo "error: '$PY -m venv' failed; install python3-venv (apt-get install python3-venv)" >&2; exit 1; }
fi
PIP=(.venv/bin/python -m pip install -q)

if ! .venv/bin/python -c "import torch" 2>/dev/null; then
  if command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L >/dev/null 2>&1; then
    log "NVIDIA GPU found: installing torch with CUDA"
    "${PIP[@]}" "torch>=2.13.0"
  else
    # The CPU build is ~200 MB instead of several GB of CUDA libraries. Some machines carry it locally (pip find-links);
    # elsewhere it comes from PyTorch's CPU index.
    log "no NVIDIA GPU: installing a CPU build of torch"
    "${PIP[@]}" "torch==2.13.0+cpu" 2>/dev/null \
      || "${PIP[@]}" torch --index-url https://download.pytorch.org/whl/cpu
  fi
fi
log "installing requirements.txt"
"${PIP[@]}" -r requirements.txt
if [ "${1:-}" = "--dev" ]; then "${PIP[@]}" "pytest>=8"; fi

vulkan_ok() { .venv/bin/python -c "import sapien; sapien.render.RenderSystem()" >/dev/null 2>&1; }
if vulkan_ok; then
  log "Vulkan: SAPIEN found a supported device"
else
  log "Vulkan: SAPIEN found no supported device; installing Mesa's lavapipe driver"
  . /etc/os-release
  if [ "${VERSION_CODENAME:-}" = bookworm ]; then
    # Debian 12's own Mesa 22.3 lacks descriptor indexing, which SAPIEN needs; bookworm-backports carries Mesa 25.
    echo "deb http://deb.debian.org/debian bookworm-backports main" | $SUDO tee /etc/apt/sources.list.d/bookworm-backports.list >/dev/null
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq -t bookworm-backports mesa-vulkan-drivers libvulkan1 >/dev/null
  else
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq mesa-vulkan-drivers libvulkan1 >/dev/null
  fi
  vulkan_ok || { echo "error: SAPIEN still finds no Vulkan device; it needs Mesa >= 23 (lavapipe) or an NVIDIA driver" >&2; exit 1; }
  log "Vulkan: lavapipe installed and accepted by SAPIEN"
fi
log "ready: .venv/bin/python ppo.py --help"
