#!/usr/bin/env bash
# The paper's presets on one GPU, end to end, in at most 8 minutes (docs/benchmarks.md, "The
# paper's presets on a GPU"):
#   1. a CHID training file of PAIRS pairs (chid-generate, one worker per core);
#   2. the loader's rate on it (bench/loading.py: chid.PairBatches threads against DataLoader
#      workers, pairs/s);
#   3. prnet-train --preset paper (VGG-16, batch 32; AMP on CUDA) for about STEPS steps, one epoch
#      of the file streamed by the threaded loader;
#   4. the same under torchrun --standalone --nproc-per-node 1 (the launch path of a DDP run);
#   5. policy-train --preset paper (two DenseNet-121 trunks, 224 px) for PUSH push steps and no
#      grasp steps. policy-train has no device option: it trains on the CPU wherever it runs, and
#      the line says so.
# Each stage prints its steps/s and loader rates and, with nvidia-smi, the GPU's peak memory in
# use while it ran (sampled every 0.2 s); every stage is stopped at its share of the 8 minutes
# (STAGE_S seconds) and reports what it finished. A stage that fails ends the script non-zero.
#
# --dry-run: tiny sizes on the CPU (CUDA_VISIBLE_DEVICES=""), the same commands but for the
# policy's preset (cpu: the paper's takes minutes per push step on a CPU); the test suite runs it
# (tests/bench/test_gpu_check.py). Nothing is asserted about the numbers.
#
# Run:  bash bench/gpu_check.sh [--dry-run] [--out DIR]
#       (PAIRS, STEPS, PUSH, WORKERS, STAGE_S in the environment override the sizes; the toolkit
#       installed, pip install -e ".[rl]", so that its commands are on PATH; PYTHON: which python)
set -euo pipefail

dry=0
out=""
while [ $# -gt 0 ]; do
    case "$1" in
        --dry-run) dry=1 ;;
        --out) out="${2:?--out needs a folder}"; shift ;;
        -h|--help) sed -n '2,23p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
        *) echo "gpu_check.sh: unknown argument $1 (--dry-run, --out DIR)" >&2; exit 2 ;;
    esac
    shift
done

here="$(cd "$(dirname "$0")" && pwd)"
py="${PYTHON:-python}"
cores="$(getconf _NPROCESSORS_ONLN)"   # not nproc, which counts OMP_NUM_THREADS
if [ "$dry" = 1 ]; then
    export CUDA_VISIBLE_DEVICES=""
    pairs="${PAIRS:-40}" steps="${STEPS:-2}" push="${PUSH:-2}" workers="${WORKERS:-1}"
    stage_s="${STAGE_S:-300}" size_args=(--input-size 96 --batch-size 4)
    # the paper's DenseNet-121 pair takes minutes per push step on a CPU, its held-out
    # evaluation at the end far longer: the dry run checks the stage with the cpu preset
    policy_preset=cpu
else
    # STEPS steps of the paper's batch of 32, the 10% of scenes held out for validation aside
    steps="${STEPS:-300}" push="${PUSH:-200}" workers="${WORKERS:-8}" stage_s="${STAGE_S:-100}"
    pairs="${PAIRS:-$(( steps * 32 * 10 / 9 + 64 ))}" size_args=() policy_preset=paper
fi
if [ -z "$out" ]; then
    out="$(mktemp -d -t gpu_check.XXXXXX)"
fi
mkdir -p "$out"
start=$SECONDS

"$py" -c 'import torch, sys
cuda = torch.cuda.is_available()
print(f"gpu_check: torch {torch.__version__}, device " + (torch.cuda.get_device_name(0) if cuda else "cpu")
      + f", {sys.argv[1]} cores" + (" (dry run)" if sys.argv[2] == "1" else ""))' "$cores" "$dry"

# peak GPU memory (MiB) while a command runs: nvidia-smi samples it into a file
peak_mem() {   # peak_mem FILE -> "N MiB" or "n/a"
    if [ -s "$1" ]; then sort -n "$1" | tail -n 1 | awk '{print $1 " MiB"}'; else echo "n/a"; fi
}
staged() {     # staged NAME COMMAND...: run with a time limit, sampling the GPU's memory
    local name="$1"; shift
    local mem="$out/$name.mem" sampler="" rc=0
    : > "$mem"
    if command -v nvidia-smi >/dev/null 2>&1 && [ "$dry" = 0 ]; then
        nvidia-smi --query-gpu=memory.used --format=csv,noheader,nounits -lms 200 > "$mem" &
        sampler=$!
    fi
    local t0=$SECONDS
    timeout --signal=INT "$stage_s" "$@" > "$out/$name.log" 2>&1 || rc=$?
    [ -n "$sampler" ] && kill "$sampler" 2>/dev/null && wait "$sampler" 2>/dev/null || true
    echo $(( SECONDS - t0 )) > "$out/$name.seconds"
    if [ "$rc" != 0 ] && [ "$rc" != 124 ] && [ "$rc" != 130 ]; then
        echo "gpu_check: $name failed (exit $rc); the end of $out/$name.log:" >&2
        tail -n 20 "$out/$name.log" >&2
        exit 1
    fi
    [ "$rc" = 0 ] || echo "gpu_check: $name stopped at its ${stage_s} s (STAGE_S)"
}

# 1. the data
chid-generate --split train --pairs "$pairs" --shard-size 64 --workers "$cores" \
    --out "$out/train.h5" --quiet > "$out/generate.log" 2>&1 \
    || { echo "gpu_check: chid-generate failed:" >&2; tail -n 20 "$out/generate.log" >&2; exit 1; }
echo "data: $pairs training pairs in $(( SECONDS - start )) s"

# 2. the loader
staged loading "$py" "$here/loading.py" --file "$out/train.h5" --limit 4000 --workers 0 "$workers" --epochs 1 \
    --batch-size 32
grep -E "^(num_workers=[0-9]+, per pair|threads=)" "$out/loading.log" | cut -d";" -f1 | sed "s/^/loader: /" || true

# 3-4. PR-Net, the paper preset, one epoch of about $steps steps
train_args=(--train "$out/train.h5" --preset paper --epochs 1 --workers "$workers" --quiet
            "${size_args[@]}")
report_prnet() {   # report_prnet NAME RUN_FOLDER
    "$py" - "$1" "$2" "$(cat "$out/$1.seconds")" "$(peak_mem "$out/$1.mem")" <<'EOF'
import csv, json, sys
name, run, seconds, mem = sys.argv[1:]
try:
    row = list(csv.DictReader(open(f"{run}/metrics.csv")))[-1]
    batch = json.load(open(f"{run}/config.json"))["config"]["batch_size"]
except (OSError, IndexError):
    print(f"{name}: no epoch finished in {seconds} s (see {run}); peak GPU memory {mem}")
    sys.exit(0)
rate = float(row["train_pairs_per_s"])
print(f"{name}: {rate / batch:.2f} steps/s ({rate:.0f} pairs/s, batch {batch}), "
      f"{float(row['data_wait_share']):.1%} of the epoch waiting for data, "
      f"validation accuracy {float(row['val_acc']):.3f}; peak GPU memory {mem}; {seconds} s in all")
EOF
}
staged prnet-train prnet-train --out "$out/prnet" "${train_args[@]}"
report_prnet prnet-train "$out/prnet"
staged torchrun torchrun --standalone --nproc-per-node 1 --no-python prnet-train \
    --out "$out/prnet-torchrun" "${train_args[@]}"
report_prnet torchrun "$out/prnet-torchrun"

# 5. the policy, the paper preset (the cpu preset in a dry run)
staged policy-train policy-train --preset "$policy_preset" --out "$out/policy" --push-steps "$push" \
    --grasp-steps 0 --threads "$cores" --no-progress
"$py" - "$out/policy" "$push" "$(cat "$out/policy-train.seconds")" "$(peak_mem "$out/policy-train.mem")" \
    "$policy_preset" <<'EOF'
import csv, sys
run, push, seconds, mem, preset = sys.argv[1:]
try:
    rows = [r for r in csv.DictReader(open(f"{run}/metrics.csv"))]
except OSError:
    rows = []
steps = max((int(float(r["step"])) for r in rows if r.get("step")), default=0)
rates = [float(r["steps_per_s"]) for r in rows if r.get("steps_per_s")]
rate = f"{sum(rates) / len(rates):.2f} push steps/s over its episodes" if rates else "no rate logged"
done = f"{steps} of {push} push steps logged" if rows else "no episode logged"
print(f"policy-train --preset {preset}: {done} in {seconds} s, {rate}, on the CPU (policy-train "
      f"has no device option); peak GPU memory {mem}")
EOF
echo "gpu_check: done in $(( SECONDS - start )) s; files in $out"
