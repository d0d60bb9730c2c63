#!/usr/bin/env bash
# Sets up a Debian/Ubuntu machine for ppo.py: a venv in .venv with the locked versions (a CPU torch where there is no
# NVIDIA GPU) and, when SAPIEN finds no Vulkan device it accepts, Mesa's lavapipe CPU driver (Mesa >= 23).
#   bash setup.sh                  # trainer only, from requirements.lock (the versions the README's results ran on)
#   bash setup.sh --dev            # also pytest and ruff, for the tests and CI, from requirements-dev.lock
#   bash setup.sh --floors [--dev] # requirements.txt's floors (requirements-dev.txt's) instead: newer versions allowed
set -euo pipefail
cd "$(dirname "$0")"
DEV=0; FLOORS=0
for arg in "$@"; do
  case "$arg" in
    --dev) DEV=1 ;;
    --floors) FLOORS=1 ;;
    *) echo "error: unknown flag '$arg' (usage: bash setup.sh [--dev] [--floors])" >&2; exit 1 ;;
  esac
done
if [ "$FLOORS" = 1 ]; then REQ=requirements.txt; [ "$DEV" = 0 ] || REQ=requirements-dev.txt
else REQ=requirements.lock; [ "$DEV" = 0 ] || REQ=requirements-dev.lock; fi
PY=${PYTHON:-python3}
SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO=sudo
log() { echo "[setup] $*"; }

if [ ! -x .venv/bin/python ]; then
  log "creating .venv with $($PY --version)"
  $PY -m venv .venv || { echo "error: '$PY -m venv' failed; install python3-venv (apt-get install python3-venv)" >&2; exit 1; }
fi
PIP=(.venv/bin/python -m pip install -q)

# torch first, so that the requirements find it installed: the lock's torch==X (no local label) is met by the CPU
# build X+cpu as well as by the CUDA build X, and pip then fetches neither again nor any CUDA library.
if [ "$FLOORS" = 1 ]; then
  TORCH_GPU="torch>=2.13.0"; TORCH_CPU=torch
  torch_ok() { .venv/bin/python -c "import torch" 2>/dev/null; }
else
  TORCH_VER=$(sed -n 's/^torch==\([^ ;]*\).*/\1/p' "$REQ")
  [ -n "$TORCH_VER" ] || { echo "error: $REQ pins no torch" >&2; exit 1; }
  TORCH_GPU="torch==$TORCH_VER"; TORCH_CPU="torch==$TORCH_VER"
  # a torch of another version (say from an earlier --floors run) would make pip replace it with PyPI's CUDA build
  torch_ok() {
    [ "$(.venv/bin/python -c "import importlib.metadata as m; print(m.version('torch').split('+')[0])" 2>/dev/null)" \
      = "$TORCH_VER" ]
  }
fi
if ! torch_ok; then
  if command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L >/dev/null 2>&1; then
    log "NVIDIA GPU found: installing torch with CUDA ($TORCH_GPU)"
    "${PIP[@]}" "$TORCH_GPU"
  else
    # The CPU build is ~200 MB instead of several GB of CUDA libraries. Some machines carry it locally (pip find-links);
    # elsewhere it comes from PyTorch's CPU index.
    log "no NVIDIA GPU: installing a CPU build of torch"
    "${PIP[@]}" "torch==${TORCH_VER:-2.13.0}+cpu" 2>/dev/null \
      || "${PIP[@]}" "$TORCH_CPU" --index-url https://download.pytorch.org/whl/cpu
  fi
fi
log "installing $REQ"
"${PIP[@]}" -r "$REQ"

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
