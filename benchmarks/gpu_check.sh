#!/usr/bin/env bash
# GPU check (issue 15): on a bare, offline GPU machine with Python 3.12 and PyTorch, installs the kit that
# benchmarks/gpu_kit.sh built (benchmarks/gpu_kit/, brought along with the repo), probes Vulkan, then runs ppo.py:
#   (a) smoke: PushCube-v1 with the GPU defaults, stopped by SIGINT after SMOKE_S seconds
#   (b) train: upstream's PickCube-v1 command (1024 envs, 8 epochs, 32 minibatches, 10M steps), stopped by SIGINT
#       after TRAIN_S seconds (ppo.py finishes the iteration, saves last_ckpt.pt and exits 130)
#   (c) evaluate: --evaluate --checkpoint of that last_ckpt.pt
#   (d) resume: --resume of it for RESUME_S seconds, stopped by SIGINT again; checks it went on from the saved step
#   (e) pixels: PushCube-v1 --obs-mode rgb on CPU simulation with the networks on the GPU, evaluating every iteration
#       (the eval envs rebuild their scenes at each), for RGB_S seconds; the GPU's memory in use from the first
#       evaluation to the end, sampled every 2 s (upstream issue #1157: it grew with each reconfiguration there)
# and writes a summary (GPU and driver, Vulkan device, SPS, steps and minutes to eval success_once >= 0.9, each step's
# exit code) to stdout and to gpu_check_summary.txt in $OUT/gpu_check if OUT is set, else in runs/gpu_check_<time>.
# Before the runs it stops with the reason when SAPIEN finds no Vulkan device. Without SAPIEN's PhysX GPU library
# (SAPIEN downloads it on first use, which an offline machine cannot; PHYSX_GPU_ZIP=linux-so.zip brings it, see the
# PhysX GPU section), or without CUDA, it still runs all four steps, on CPU simulation with the networks and the
# update on the GPU where torch sees one, and its summary says that GPU simulation was not checked.
# The kit is installed only where PY cannot import mani_skill already (a machine set up with setup.sh: PY=.venv/bin/python).
#   bash benchmarks/gpu_check.sh                      # on the GPU machine (PY=python3 by default)
#   GPU_CHECK_STANDIN="--sim-backend cpu --num-envs 8 --num-eval-envs 2 --eval-freq 5" SMOKE_S=45 TRAIN_S=90 \
#     RESUME_S=45 STOP_GRACE_S=45 PY=/tmp/kit-venv/bin/python bash benchmarks/gpu_check.sh   # on CPU simulation
# GPU_CHECK_STANDIN is appended to every ppo.py command (a flag given last wins). The budgets are wall-clock seconds
# from each ppo.py's start; a run that has not exited STOP_GRACE_S after its SIGINT is killed. Exit status 0 when
# every step ended as planned.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-python3}
KIT=benchmarks/gpu_kit
STANDIN=${GPU_CHECK_STANDIN:-}
SMOKE_S=${SMOKE_S:-60}            # (a)
TRAIN_S=${TRAIN_S:-150}           # (b)
EVAL_S=${EVAL_S:-60}              # (c): a cap; an evaluation of 8 envs takes seconds
RESUME_S=${RESUME_S:-60}          # (d)
RGB_S=${RGB_S:-90}                # (e)
STOP_GRACE_S=${STOP_GRACE_S:-30}  # after a SIGINT: the iteration's rest (an evaluation too), its checkpoint, the close
TOTAL_S=${TOTAL_S:-570}           # the five steps' worst case must fit in this (9.5 minutes)
SIGINT_EXIT=130                   # ppo.py's exit status after a SIGINT stop (128 + SIGINT)
PICK=(--env-id PickCube-v1 --num-envs 1024 --update-epochs 8 --num-minibatches 32 --total-timesteps 10_000_000)

die() { echo "error: $*" >&2; exit 1; }
worst=$((SMOKE_S + TRAIN_S + EVAL_S + RESUME_S + RGB_S + 5 * STOP_GRACE_S))
[ "$worst" -le "$TOTAL_S" ] || die "the budgets add up to $worst s (STOP_GRACE_S after each), over TOTAL_S=$TOTAL_S"
command -v timeout >/dev/null || die "timeout (coreutils) not found: it stops each run at its budget"
"$PY" -c 'import torch' 2>/dev/null || die "'$PY' cannot import torch: the check needs the GPU machine's PyTorch"
need_kit=1
"$PY" -c 'import mani_skill, sapien' 2>/dev/null && need_kit=0
if [ $need_kit = 1 ]; then
  "$PY" -c 'import sys; assert sys.version_info[:2] == (3, 12)' 2>/dev/null \
    || die "the kit's wheels are for CPython 3.12: '$PY' is not a working Python 3.12 (set PY=...)"
  compgen -G "$KIT/*.whl" >/dev/null || die "no $KIT/*.whl: build it with 'bash benchmarks/gpu_kit.sh', bring it"
fi

stamp=gpu_check_$(date +%Y%m%d_%H%M%S)
report=${OUT:+$OUT/gpu_check}
report=${report:-runs/$stamp}
mkdir -p "$report"
summary=$report/gpu_check_summary.txt
: > "$summary"
say() { echo "$*" | tee -a "$summary"; }
site=$(mktemp -d -t gpu_kit_site.XXXXXX)
trap 'rm -rf "$site"' EXIT

commit=$(git rev-parse --short HEAD 2>/dev/null || echo unknown)
say "# ppo.py GPU check, $(date -u '+%Y-%m-%d %H:%M UTC'), $(hostname), commit $commit"
if command -v nvidia-smi >/dev/null; then
  say "GPU: $(nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader 2>&1 | paste -sd ';')"
else
  say "GPU: no nvidia-smi"
fi
torch_line='import torch as t; print(f"{t.__version__} (CUDA {t.version.cuda}), available: {t.cuda.is_available()}")'
say "torch: $("$PY" -c "$torch_line")"

if [ $need_kit = 1 ]; then
  echo "[check] installing the kit into $site"
  "$PY" -m pip install -q --no-index --no-deps --target "$site" "$KIT"/*.whl > "$report/kit_install.log" 2>&1 \
    || die "pip could not install $KIT into $site (see $report/kit_install.log)"
  export PYTHONPATH="$site${PYTHONPATH:+:$PYTHONPATH}"
  say "kit: $(ls "$KIT"/*.whl | wc -l) wheels, $(du -sh "$KIT" | cut -f1), installed by pip --no-index --no-deps --target"
else
  say "kit: not needed ($PY imports mani_skill $("$PY" -c 'import mani_skill; print(mani_skill.__version__)'))"
fi

# --------------------------------------------------------------------------------------------------------- Vulkan
vulkan_probe() {  # prints SAPIEN's device summary and the device it picks; fails with SAPIEN's reason
  "$PY" - <<'EOF' 2>&1
import sys
try:
    import sapien
    print(sapien.render.get_device_summary().strip())
    device = sapien.render.RenderSystem().device
except Exception as e:  # an ImportError (a missing system library: libX11.so.6) or SAPIEN's RuntimeError
    sys.exit(f"{type(e).__name__}: {e}")
print(f"picked: {device.name} (pci {device.pci_string}, cuda {device.is_cuda()})")
EOF
}
icd_library_links() {  # ICD_JSON: what its driver library lacks (ldd's "not found" lines), or that it links
  local lib path missing
  lib=$(sed -n 's/.*"library_path" *: *"\([^"]*\)".*/\1/p' "$1")
  path=$lib
  [[ "$lib" = /* ]] || path=$(ldconfig -p | awk -v l="$lib" '$1 == l {print $NF; exit}' || true)
  [ -n "$path" ] && [ -e "$path" ] || { echo "$lib: not found"; return; }
  missing=$(ldd "$path" 2>/dev/null | awk '/not found/ {print $1}' | paste -sd ' ' || true)
  if [ -n "$missing" ]; then echo "$path: lacks $missing"; else echo "$path: links (every library found)"; fi
}
if ! probe=$(vulkan_probe); then
  # The NVIDIA driver's ICD may be installed but not registered where the Vulkan loader looks
  icd=$(find /usr/share/vulkan/icd.d /etc/vulkan/icd.d /usr/local/share/vulkan/icd.d /usr/lib/x86_64-linux-gnu/nvidia \
          /usr/lib64/nvidia /usr/lib/nvidia /usr/local/nvidia -maxdepth 4 -name 'nvidia_icd*.json' 2>/dev/null \
        | head -n 1 || true)
  retried=""
  if [ -n "$icd" ]; then
    echo "[check] Vulkan: no device at first; retrying with VK_DRIVER_FILES=$icd"
    export VK_DRIVER_FILES=$icd VK_ICD_FILENAMES=$icd
    probe=$(vulkan_probe) && retried=ok || retried=failed
  fi
  if [ "$retried" != ok ]; then
    say "Vulkan: no device SAPIEN accepts; stopping before any run. SAPIEN said:"
    echo "$probe" | tail -n 5 | sed 's/^/  /' | tee -a "$summary"
    say "  NVIDIA ICD json: ${icd:-none in /usr/share/vulkan/icd.d, /etc/vulkan/icd.d or the driver folders}"
    [ -z "$icd" ] || say "  its driver library: $(icd_library_links "$icd")"
    exit 1
  fi
  say "Vulkan: found after registering the NVIDIA ICD $icd (VK_DRIVER_FILES, VK_ICD_FILENAMES)"
fi
say "Vulkan (SAPIEN):"
echo "$probe" | sed 's/^/  /' | tee -a "$summary"

# ------------------------------------------------------------------------------------------------------- PhysX GPU
# GPU simulation needs SAPIEN's PhysX GPU library, which SAPIEN downloads on first use (sapien/physx/__init__.py) into
# ~/.sapien/physx/<its PhysX version>/: an offline machine must be given it (PHYSX_GPU_ZIP, that release's linux-so.zip)
cuda=$("$PY" -c 'import torch; print(int(torch.cuda.is_available()))')
no_gpu_sim=""  # why GPU simulation is not checked, where it is not
if [[ " $STANDIN " = *" --sim-backend cpu "* || " $STANDIN " = *" --sim-backend=cpu "* ]]; then
  say "PhysX GPU: not needed (GPU_CHECK_STANDIN: CPU simulation)"
else
  physx_dir=$("$PY" -c 'import pathlib, sapien.physx as p; print(pathlib.Path.home() / ".sapien/physx" / p.version())')
  physx_lib=$physx_dir/libPhysXGpu_64.so
  if [ ! -f "$physx_lib" ] && [ -n "${PHYSX_GPU_ZIP:-}" ]; then
    mkdir -p "$physx_dir" && "$PY" -m zipfile -e "$PHYSX_GPU_ZIP" "$physx_dir" \
      || die "cannot unzip PHYSX_GPU_ZIP=$PHYSX_GPU_ZIP into $physx_dir"
  fi
  if [ ! -f "$physx_lib" ]; then
    no_gpu_sim="no PhysX GPU library $physx_lib"
    say "PhysX GPU: no $physx_lib. SAPIEN downloads it from GitHub on the first GPU simulation, which an offline" \
      "machine cannot: to check GPU simulation, bring the linux-so.zip of release ${physx_dir##*/} of SAPIEN's" \
      "physx-precompiled builds (its URL is in sapien/physx/__init__.py) and rerun with PHYSX_GPU_ZIP=/path/to/it"
  elif [ "$cuda" != 1 ]; then
    no_gpu_sim="torch sees no CUDA"
  else
    # enable_gpu() loads the driver as "libcuda.so", a name that containers often lack (only libcuda.so.1)
    if ! ldconfig -p 2>/dev/null | awk '$1 == "libcuda.so" {found = 1} END {exit !found}'; then
      cuda1=$(ldconfig -p 2>/dev/null | awk '$1 == "libcuda.so.1" {print $NF; exit}' || true)
      if [ -n "$cuda1" ]; then
        mkdir -p "$site/lib" && ln -sf "$cuda1" "$site/lib/libcuda.so"
        export LD_LIBRARY_PATH="$site/lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
        say "PhysX GPU: no libcuda.so, only $cuda1: linked it as $site/lib/libcuda.so (LD_LIBRARY_PATH)"
      fi
    fi
    enabled=$("$PY" -c 'import sapien.physx as p; p.enable_gpu(); print(p.is_gpu_enabled())' 2>&1 | tail -n 1) || true
    [ "$enabled" = True ] || { say "PhysX GPU: $physx_lib does not load: $enabled"; exit 1; }
    say "PhysX GPU: $physx_lib (enable_gpu: ok)"
  fi
fi
if [ -n "$no_gpu_sim" ]; then
  # the four steps on CPU simulation instead, sized by the CPU preset's rule (8 envs a core, at most 64), with the
  # networks and the update on the GPU where torch sees one; GPU_CHECK_STANDIN, later on the line, still wins
  cpu_envs=$(( $(nproc) * 8 > 64 ? 64 : $(nproc) * 8 ))
  STANDIN="--sim-backend cpu --num-envs $cpu_envs $STANDIN"
  say "GPU simulation: NOT checked ($no_gpu_sim); the runs use CPU simulation ($cpu_envs envs) with the networks" \
    "and the update on $([ "$cuda" = 1 ] && echo "the GPU (cuda:0)" || echo "the CPU (torch sees no CUDA)")"
fi

# ------------------------------------------------------------------------------------------------------------ runs
declare -A code=()
ppo() {  # STEP BUDGET_S FLAGS...: ppo.py with the stand-in flags last, SIGINT at the budget; its log in the report
  local step=$1 budget=$2; shift 2
  local start=$SECONDS rc=0
  echo "[check] ($step) ppo.py $* $STANDIN   (SIGINT after ${budget}s)"
  # shellcheck disable=SC2086  # STANDIN is a list of flags
  timeout --foreground --preserve-status -s INT -k "$STOP_GRACE_S" "$budget" \
    "$PY" ppo.py "$@" $STANDIN > "$report/$step.log" 2>&1 || rc=$?
  code[$step]=$rc
  say "($step) exit $rc after $((SECONDS - start)) s: ppo.py $* $STANDIN"
  { grep -E '^(iter |done:|resumed |run |error)' "$report/$step.log" || true; } | tail -n 2 | sed 's/^/      /' \
    | tee -a "$summary"
}
ckpt_step() {  # CHECKPOINT: its global step and completed iterations
  "$PY" - "$1" <<'EOF'
import sys, torch
c = torch.load(sys.argv[1], map_location="cpu", weights_only=True)
print(c["global_step"], c["iteration"])
EOF
}
eval_metrics() {  # EVAL_JSON: its numbers on one line
  "$PY" - "$1" <<'EOF'
import json, sys
print(", ".join(f"{k} {v:.3g}" for k, v in json.load(open(sys.argv[1])).items() if isinstance(v, (int, float))))
EOF
}

ppo smoke "$SMOKE_S" --env-id PushCube-v1 --exp-name "${stamp}_smoke"
ppo train "$TRAIN_S" "${PICK[@]}" --exp-name "${stamp}_pick"
run=runs/${stamp}_pick
"$PY" benchmarks/summarize.py "runs/${stamp}_smoke" "$run" > "$report/summarize.txt" 2>&1 || true
ckpt=$run/last_ckpt.pt
if [ -f "$ckpt" ]; then
  read -r saved_step saved_iter < <(ckpt_step "$ckpt")
  ppo evaluate "$EVAL_S" --env-id PickCube-v1 --evaluate --checkpoint "$ckpt"
  [ ! -f "$run/last_ckpt.eval.json" ] || say "      eval: $(eval_metrics "$run/last_ckpt.eval.json")"
  ppo resume "$RESUME_S" --resume "$ckpt"
  read -r end_step end_iter < <(ckpt_step "$ckpt")
  first=$(grep -m 1 -oE '^iter [0-9]+/[0-9]+ \| step [0-9]+' "$report/resume.log" || true)
  batch=$((saved_step / (saved_iter > 0 ? saved_iter : 1)))
  if [ "$first" = "" ] || ! echo "$first" | grep -q "^iter $((saved_iter + 1))/.* step $((saved_step + batch))$"; then
    code[resume_from_saved_step]=1
  else
    code[resume_from_saved_step]=0
  fi
  say "      resume: saved at iteration $saved_iter (step $saved_step); the resumed run's first line:" \
    "'${first:-none}'; its last_ckpt.pt: iteration $end_iter (step $end_step)"
else
  say "(evaluate, resume) skipped: the train step left no $ckpt"
  code[evaluate]=skipped code[resume]=skipped
fi

# (e): from the first evaluation (ppo.py's first iter line comes after it) on, the memory in use on GPU 0
gpu_memory() { nvidia-smi --query-gpu=memory.used --format=csv,noheader,nounits -i 0 2>/dev/null || true; }
: > "$report/rgb_gpu_memory.txt"
if command -v nvidia-smi >/dev/null; then
  (while sleep 2; do
    mib=$(gpu_memory)  # a number, or [N/A] where the driver does not say
    grep -qs '^iter ' "$report/rgb.log" && [[ $mib =~ ^[0-9]+$ ]] && echo "$SECONDS $mib" >> "$report/rgb_gpu_memory.txt"
  done) &
  sampler=$!
fi
ppo rgb "$RGB_S" --env-id PushCube-v1 --obs-mode rgb --sim-backend cpu --eval-freq 1 --exp-name "${stamp}_rgb"
[ -z "${sampler:-}" ] || kill "$sampler" 2>/dev/null || true
evaluations=$(grep -c '^iter ' "$report/rgb.log" || true)
if [ -s "$report/rgb_gpu_memory.txt" ]; then
  read -r _ first_mb < "$report/rgb_gpu_memory.txt"
  read -r _ last_mb < <(tail -n 1 "$report/rgb_gpu_memory.txt")
  say "      GPU memory in use: $first_mb MiB after the first evaluation, $last_mb MiB at the end, after" \
    "$evaluations iterations, an evaluation before each (it rebuilds the eval envs' scenes): grew by $((last_mb - first_mb)) MiB"
else
  say "      GPU memory: not sampled ($(command -v nvidia-smi >/dev/null && echo "no iteration ended" || echo "no nvidia-smi"))"
fi

say "Training figures (benchmarks/summarize.py, eval success_once >= 0.9; before the resume):"
sed 's/^/  /' "$report/summarize.txt" | tee -a "$summary"
# the planned exit: SIGINT stops for the trainings, 0 for the evaluation (0 too if a training ends before its budget)
ok=1
for step in smoke train resume rgb; do [[ "${code[$step]}" =~ ^(0|$SIGINT_EXIT)$ ]] || ok=0; done
[ "${code[evaluate]}" = 0 ] && [ "${code[resume_from_saved_step]:-1}" = 0 ] || ok=0
say "exit codes: smoke ${code[smoke]}, train ${code[train]}, evaluate ${code[evaluate]}, resume ${code[resume]}," \
  "rgb ${code[rgb]} (planned: $SIGINT_EXIT or 0, $SIGINT_EXIT or 0, 0, $SIGINT_EXIT or 0, $SIGINT_EXIT or 0);" \
  "resume went on from the saved step:" \
  "$([ "${code[resume_from_saved_step]:-1}" = 0 ] && echo yes || echo NO)"
for dir in "runs/${stamp}_smoke" "$run" "runs/${stamp}_rgb"; do  # the curves and the evaluation, so that they come back with $OUT
  mkdir -p "$report/tb/${dir##*/}"
  cp "$dir"/events.out.tfevents.* "$dir"/*.eval.json "$report/tb/${dir##*/}/" 2>/dev/null || true
done
say "result: $([ $ok = 1 ] && echo PASS || echo FAIL)${no_gpu_sim:+ (GPU simulation NOT checked: $no_gpu_sim)};" \
  "logs and this summary in $report; runs in runs/${stamp}_*"
[ $ok = 1 ]
