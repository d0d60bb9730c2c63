#!/usr/bin/env bash
# Builds benchmarks/gpu_kit/: the wheels that a bare, offline GPU machine (Python 3.12, PyTorch 2.11, tensorboard,
# numpy, h5py, imageio, nothing else) lacks to run ppo.py on state-based PickCube-v1, PushCube-v1 and StackCube-v1,
# in at most 60 MiB, the most that can be brought to it with the repo. Runs here, with network (PyPI); needs python3.12
# (its pip), gcc and nm. benchmarks/gpu_check.sh installs the kit on the GPU machine:
#   bash benchmarks/gpu_kit.sh        # prints each wheel's size and the total; PYTHON=/path/to/python3.12 to pick one
#   pip install --no-index --no-deps --target DIR benchmarks/gpu_kit/*.whl && PYTHONPATH=DIR python ppo.py ...
#
# Downloads are kept in benchmarks/.gpu_kit_cache/ and not fetched again; the kit is rebuilt from them on every run,
# byte for byte the same (SHA256SUMS in the kit lists the wheels' hashes). Both folders are git-ignored.
#
# What is in it: every wheel below as PyPI has it, except three rebuilt by benchmarks/gpu_kit_wheels.py (version
# labelled +gpukit, LZMA-compressed, own RECORD):
#   mani-skill  all its code; of its meshes, textures and environment maps only what the three tasks load (strace of
#               each task's reset, steps and video): the Panda's franka_description, panda_wristcam's d415.stl
#               (StackCube-v1's default robot), the table scene's table.glb and the grid textures. The other robots,
#               scenes and environment maps (default.hdr: 23 MB) are left out.
#   sapien      without its C++ headers, the stereo-depth sensor's pattern images, the macOS Vulkan loader and the
#               OpenImageDenoise denoiser (22 MB). libsvulkan2.so links the denoiser's library, so a stub of it is
#               built here with the 12 functions libsvulkan2 imports (oidnNewCUDADevice, ...): each prints an error
#               and aborts. Only the ray-tracing shader's denoiser calls them; ManiSkill's default shaders never do.
#   imageio-ffmpeg  0.6.0 unchanged but LZMA-compressed: its ffmpeg binary (80 MB) writes RecordEpisode's videos.
# Declared dependencies left out, none of which these tasks import (checked by running them, with videos, trajectories
# and --evaluate, in a python3.12 venv holding only the GPU machine's packages and the kit):
#   mplib (motion planning demos), nvidia-ml-py (torch imports pynvml only inside try), pyperclip (SAPIEN's viewer,
#   imported when used), importlib_resources (Python < 3.9 only), tabulate, hf-xet (huggingface_hub's Xet downloads,
#   imported when used), psutil (imageio's ffmpeg extra; nothing imports it). An import of any of them would fail there.
# Stubbed (gpu_kit_stubs, from gpu_kit_wheels.py): modules that ManiSkill imports at module level (`import
# mani_skill.envs` registers every task) but that these tasks never use. Importing works; using anything raises
# NotInGPUKit (an ImportError) naming the package, so a guarded import (trimesh's `try: from scipy.spatial import
# cKDTree`) sees the module as absent. In ppo.py runs of PickCube-v1 and StackCube-v1 with every access to a stub
# logged (training, evaluation, video), the only ones were trimesh's 10 guarded imports of scipy at its import:
#   cv2 (opencv-python, 76 MB: the digital-twin tasks), matplotlib (place_sphere.py, notebook helpers,
#   pytorch_kinematics' IK plots), IPython (notebook helpers), scipy (34 MB: Rotation for OpenCabinetDrawer, and
#   scipy.linalg for arm_pytorch_utilities' sqrtm).
# Not in the kit: SAPIEN's PhysX GPU library (libPhysXGpu_64.so), which GPU simulation needs and SAPIEN downloads
# from GitHub on first use; it is not on PyPI (gpu_check.sh takes it as PHYSX_GPU_ZIP). The GPU machine must also have
# libX11.so.6 (libsvulkan2.so links it; manylinux counts it a system library) and the NVIDIA driver's Vulkan ICD:
# gpu_check.sh's probes say what is missing. Without a git executable GitPython refuses to import (ManiSkill imports
# it to write trajectories) unless GIT_PYTHON_REFRESH=quiet, which ppo.py sets itself.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3.12}
KIT=benchmarks/gpu_kit
CACHE=benchmarks/.gpu_kit_cache
KIT_LIMIT_MIB=60                  # what a GPU call can bring, less room for the repo's own files
GLIBC_MINOR=28                    # manylinux_2_28, PyTorch 2.11's own floor: the GPU machine's glibc is at least 2.28
TARGET=(--python-version 3.12 --implementation cp --abi cp312)
# pip matches --platform tags exactly: name every manylinux tag up to glibc 2.$GLIBC_MINOR, and the legacy aliases
for minor in $(seq "$GLIBC_MINOR" -1 5); do TARGET+=(--platform "manylinux_2_${minor}_x86_64"); done
TARGET+=(--platform manylinux2014_x86_64 --platform manylinux2010_x86_64 --platform manylinux1_x86_64)
# One pinned version each: the project's tested versions, where PyPI has them for CPython 3.12.
WHEELS=(
  gymnasium==1.4.0 cloudpickle==3.1.3 farama-notifications==0.0.6   # gymnasium and its deps
  tyro==1.0.17 docstring-parser==0.18.0 typeguard==4.7.0            # tyro and its deps
  dacite==1.9.3 transforms3d==0.4.2 trimesh==5.2.5 lxml==6.2.1 pyyaml==6.0.4 tqdm==4.70.1 defusedxml==0.7.1
  gitpython==3.2.1 gitdb==4.0.12 smmap==5.0.3                       # RecordEpisode records the commit of mani_skill
  requests==2.34.2 urllib3==2.8.0 idna==3.22 charset-normalizer==3.5.3 certifi==2026.10.19.post1   # sapien.physx
  # mani_skill.utils.download_asset imports huggingface_hub at module level
  huggingface-hub==2.7.0 httpx2==2.18.1 httpcore2==2.18.1 anyio==4.16.0 h11==0.16.0 click==8.5.1 truststore==0.10.5
  pytorch-kinematics==0.7.6 arm-pytorch-utilities==0.5.0 pytorch-seed==0.2.0   # the controllers' module imports it
)
REBUILT=(mani-skill==3.0.1 sapien==3.0.3 imageio-ffmpeg==0.6.0)
MANISKILL_ASSETS=(                # the only meshes/textures kept (archive-name globs)
  "mani_skill/assets/robots/panda/franka_description/*"
  "mani_skill/assets/robots/panda/realsense2_description/meshes/d415.stl"
  "mani_skill/utils/scene_builder/table/assets/table.glb"
  "mani_skill/utils/building/assets/grid_texture*.png"
)
SAPIEN_DROP=("sapien/include/*" "sapien/oidn_library/*" "sapien/sensor/assets/*" "sapien/vulkan_library/*.dylib")

die() { echo "error: $*" >&2; exit 1; }
"$PYTHON" -c 'import sys; assert sys.version_info[:2] == (3, 12)' 2>/dev/null \
  || die "'$PYTHON' is not a working Python 3.12; install python3.12 or set PYTHON=/path/to/python3.12"
for tool in gcc nm; do
  command -v $tool >/dev/null || die "$tool not found (it builds the denoiser stub): apt-get install gcc binutils"
done

wheel_in_cache() {  # the cached wheel of NAME==VERSION, if any (wheel names spell the project name with underscores)
  local name=${1%%==*} version=${1##*==}
  find "$CACHE" -maxdepth 1 -iname "${name//-/_}-${version}-*.whl" | head -n 1
}
mkdir -p "$CACHE"
for spec in "${WHEELS[@]}" "${REBUILT[@]}"; do
  if [ -z "$(wheel_in_cache "$spec")" ]; then
    echo "[kit] downloading $spec"
    "$PYTHON" -m pip download -q --no-deps --only-binary=:all: "${TARGET[@]}" -d "$CACHE" "$spec" \
      || die "pip could not download $spec for CPython 3.12 manylinux x86_64"
    [ -n "$(wheel_in_cache "$spec")" ] || die "pip downloaded $spec but no matching wheel is in $CACHE"
  fi
done

build=$(mktemp -d)
trap 'rm -rf "$build" "$KIT.tmp"' EXIT
rm -rf "$KIT.tmp" && mkdir -p "$KIT.tmp"
for spec in "${WHEELS[@]}"; do cp "$(wheel_in_cache "$spec")" "$KIT.tmp/"; done

# The OpenImageDenoise stub: libOpenImageDenoise.so.2 with every oidn* function libsvulkan2.so imports, and the empty
# core library that sapien/_oidn_tricks.py loads before it.
sapien_whl=$(wheel_in_cache "${REBUILT[1]}")
"$PYTHON" -c 'import sys, zipfile; open(sys.argv[3], "wb").write(zipfile.ZipFile(sys.argv[1]).read(sys.argv[2]))' \
  "$sapien_whl" sapien.libs/libsvulkan2.so "$build/libsvulkan2.so"
mapfile -t oidn < <(nm -D --undefined-only "$build/libsvulkan2.so" | awk '$2 ~ /^oidn/ {print $2}' | sort)
[ ${#oidn[@]} -gt 0 ] || die "libsvulkan2.so imports no oidn* function: this sapien needs no denoiser stub, revisit"
{
  cat <<'EOF'
#include <stdio.h>
#include <stdlib.h>
static void missing(const char *f) {
  fprintf(stderr, "error: %s: SAPIEN's OpenImageDenoise denoiser is not in ppo.py's GPU kit (benchmarks/gpu_kit.sh); "
                  "install the full sapien wheel to use it\n", f);
  abort();
}
EOF
  for f in "${oidn[@]}"; do echo "void *$f(void) { missing(\"$f\"); return 0; }"; done
} > "$build/oidn_stub.c"
echo 'int oidn_core_stub;' > "$build/oidn_core_stub.c"
gcc -shared -fPIC -O2 -s -Wl,-soname,libOpenImageDenoise.so.2 -o "$build/libOpenImageDenoise.so.2.0.1" \
  "$build/oidn_stub.c"
gcc -shared -fPIC -O2 -s -Wl,-soname,libOpenImageDenoise_core.so.2.0.1 -o "$build/libOpenImageDenoise_core.so.2.0.1" \
  "$build/oidn_core_stub.c"

echo "[kit] rebuilding mani-skill, sapien and imageio-ffmpeg (LZMA: a minute or two)"
WHEELTOOL=("$PYTHON" benchmarks/gpu_kit_wheels.py)
keep=(); for g in "${MANISKILL_ASSETS[@]}"; do keep+=(--drop-assets-except "$g"); done
"${WHEELTOOL[@]}" trim "$(wheel_in_cache "${REBUILT[0]}")" "$KIT.tmp" "${keep[@]}"
drop=(); for g in "${SAPIEN_DROP[@]}"; do drop+=(--drop "$g"); done
"${WHEELTOOL[@]}" trim "$sapien_whl" "$KIT.tmp" "${drop[@]}" \
  --add "sapien/oidn_library/libOpenImageDenoise.so.2.0.1=$build/libOpenImageDenoise.so.2.0.1" \
  --add "sapien/oidn_library/libOpenImageDenoise_core.so.2.0.1=$build/libOpenImageDenoise_core.so.2.0.1"
"${WHEELTOOL[@]}" trim "$(wheel_in_cache "${REBUILT[2]}")" "$KIT.tmp"
"${WHEELTOOL[@]}" stubs "$KIT.tmp"
(cd "$KIT.tmp" && sha256sum -- *.whl > SHA256SUMS)

rm -rf "$KIT" && mv "$KIT.tmp" "$KIT"
echo "[kit] $KIT:"
(cd "$KIT" && ls -l -- *.whl | awk '{printf "  %8.2f MiB  %s\n", $5 / 1048576, $9}')
total=$(du -cb "$KIT"/* | tail -n 1 | cut -f1)
total_mib=$(awk -v b="$total" 'BEGIN {printf "%.1f", b / 1048576}')
[ "$total" -le $((KIT_LIMIT_MIB * 1048576)) ] || die "the kit is $total_mib MiB, over its $KIT_LIMIT_MIB MiB limit"
echo "[kit] total $total_mib MiB of $KIT_LIMIT_MIB MiB ($(ls "$KIT"/*.whl | wc -l) wheels)"
