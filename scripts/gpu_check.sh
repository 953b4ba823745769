#!/usr/bin/env bash
# One-GPU check of robust-wam (docs/gpu.md), a few minutes on one GPU:
#   1. every parity case on the device in f32 (FastWAM + Robust-WAM fixtures, umT5 fixture);
#   2. teacher throughput: extract-targets with the tiny fixture teacher (the targets step 4
#      trains on), then a random-weight DINOv3 ViT-B/16 (real shapes) in f32 and bf16;
#   3. finetune steps with queries (configs/robust_tiny.yaml, K = 8) on the device in f32
#      and with model.dtype bf16: step time (metrics.jsonl step_s) and peak memory.
# Peak GPU memory is sampled with nvidia-smi (memory.used, every 0.2 s, minus the reading
# before the step); peak host memory with /usr/bin/time when present.
#
#   scripts/gpu_check.sh [--device cuda|cuda:N|cpu] [--bin PATH] [--out DIR] [--steps N]
#
#   --device  where the models run (default cuda; cpu is a dry run of the script's logic)
#   --bin     a robust-wam binary, or one compressed with xz (NAME.xz) (default: $ROBUST_WAM_BIN, else target-cuda/release/robust-wam
#             for a GPU or target/release/robust-wam for cpu, built with scripts/build_cuda.sh
#             or cargo when missing)
#   --out     where the results go (default: $OUT if set, else runs/gpu_check)
#   --steps   finetune steps per run (default 20; the first is warm-up and not timed)
#
# Writes DIR/gpu_check_results.txt (one `key: value` line per number and a PASS/FAIL line per
# step), DIR/gpu_check_log.txt (every command's output) and DIR/gpu_memory.csv (the samples).
# Exits non-zero when any step failed; later steps still run.
set -uo pipefail

cd "$(dirname "$0")/.."
ROOT=$(pwd)

DEVICE=cuda
BIN=${ROBUST_WAM_BIN:-}
OUTDIR=${OUT:-$ROOT/runs/gpu_check}
STEPS=20
while [[ $# -gt 0 ]]; do
    case "$1" in
        --device) DEVICE=$2; shift ;;
        --bin) BIN=$2; shift ;;
        --out) OUTDIR=$2; shift ;;
        --steps) STEPS=$2; shift ;;
        -h | --help) sed -n '2,22p' "$0"; exit 0 ;;
        *) echo "gpu_check.sh: unknown argument $1 (see --help)" >&2; exit 2 ;;
    esac
    shift
done
[[ "$STEPS" =~ ^[0-9]+$ && "$STEPS" -ge 2 ]] || { echo "gpu_check.sh: --steps must be >= 2" >&2; exit 2; }

mkdir -p "$OUTDIR"
OUTDIR=$(cd "$OUTDIR" && pwd)
RESULTS=$OUTDIR/gpu_check_results.txt
LOG=$OUTDIR/gpu_check_log.txt
MEMCSV=$OUTDIR/gpu_memory.csv
: >"$RESULTS"
: >"$LOG"
echo "step,t_s,memory_used_mib" >"$MEMCSV"
WORK=$(mktemp -d "${TMPDIR:-/tmp}/gpu_check.XXXXXX")
SAMPLER=""
FAILED=()

cleanup() {
    [[ -n "$SAMPLER" ]] && kill "$SAMPLER" 2>/dev/null
    rm -rf "$WORK"
}
trap cleanup EXIT
trap 'echo "gpu_check: interrupted" >&2; exit 130' INT TERM

record() { echo "$*" | tee -a "$RESULTS"; }
# seconds since $1 (a `date +%s.%N` reading)
elapsed() { awk -v a="$1" -v b="$(date +%s.%N)" 'BEGIN { printf "%.2f", b - a }'; }

GPU=0
GPU_INDEX=0
case "$DEVICE" in
    cpu) ;;
    cuda) GPU=1 ;;
    cuda:*) GPU=1; GPU_INDEX=${DEVICE#cuda:} ;;
    *) echo "gpu_check.sh: --device $DEVICE: use cuda, cuda:N or cpu" >&2; exit 2 ;;
esac
HAVE_SMI=0
if [[ $GPU == 1 ]] && command -v nvidia-smi >/dev/null; then HAVE_SMI=1; fi

gpu_mem() {
    nvidia-smi --query-gpu=memory.used --format=csv,noheader,nounits -i "$GPU_INDEX" 2>/dev/null | head -1 | tr -d ' '
}

# mem_start NAME: sample GPU memory in the background into $WORK/mem_NAME.
mem_start() {
    [[ $HAVE_SMI == 1 ]] || return 0
    local name=$1 file=$WORK/mem_$1 t0
    t0=$(date +%s.%N)
    gpu_mem >"$WORK/base_$name"
    (
        while true; do
            m=$(gpu_mem)
            [[ -n "$m" ]] && echo "$name,$(elapsed "$t0"),$m" >>"$file"
            sleep 0.2
        done
    ) &
    SAMPLER=$!
}

# mem_stop NAME: stop sampling; record the peak above the starting reading.
mem_stop() {
    [[ $HAVE_SMI == 1 && -n "$SAMPLER" ]] || return 0
    local name=$1 base peak
    kill "$SAMPLER" 2>/dev/null
    wait "$SAMPLER" 2>/dev/null
    SAMPLER=""
    base=$(cat "$WORK/base_$name" 2>/dev/null)
    cat "$WORK/mem_$name" >>"$MEMCSV" 2>/dev/null
    peak=$(cut -d, -f3 "$WORK/mem_$name" 2>/dev/null | sort -n | tail -1)
    if [[ -n "$peak" && -n "$base" ]]; then
        record "$name.gpu_peak_mib: $((peak - base)) (peak $peak MiB used, $base before)"
    else
        record "$name.gpu_peak_mib: n/a (no nvidia-smi samples)"
    fi
}

TIME_BIN=""
[[ -x /usr/bin/time ]] && TIME_BIN=/usr/bin/time

# run NAME CMD...: run a command, its output to the log and $WORK/NAME.out; PASS/FAIL + wall
# time to the results; the host peak RSS when /usr/bin/time is there. Returns its status.
run() {
    local name=$1 rc t0 t1
    shift
    echo "=== $name: $*" >>"$LOG"
    mem_start "$name"
    t0=$(date +%s.%N)
    if [[ -n "$TIME_BIN" ]]; then
        "$TIME_BIN" -f "host_peak_rss_kb %M" -o "$WORK/$name.time" "$@" >"$WORK/$name.out" 2>&1
    else
        "$@" >"$WORK/$name.out" 2>&1
    fi
    rc=$?
    t1=$(date +%s.%N)
    mem_stop "$name"
    cat "$WORK/$name.out" >>"$LOG"
    local secs
    secs=$(awk -v a="$t0" -v b="$t1" 'BEGIN { printf "%.1f", b - a }')
    if [[ -s "$WORK/$name.time" ]]; then
        record "$name.host_peak_rss_mib: $(($(awk '/host_peak_rss_kb/ {print $2}' "$WORK/$name.time") / 1024))"
    fi
    if [[ $rc == 0 ]]; then
        record "$name: PASS (${secs} s)"
    else
        record "$name: FAIL (exit $rc, ${secs} s; last lines:)"
        tail -5 "$WORK/$name.out" | sed 's/^/    /' | tee -a "$RESULTS"
        FAILED+=("$name")
    fi
    return $rc
}

# ---------------------------------------------------------------------------------------------
record "gpu_check: $(date -u +%Y-%m-%dT%H:%M:%SZ) device=$DEVICE steps=$STEPS"
record "git: $(git rev-parse --short HEAD 2>/dev/null || echo unknown)$(git diff --quiet 2>/dev/null || echo ' (modified)')"
if [[ $GPU == 1 ]]; then
    if [[ $HAVE_SMI == 1 ]]; then
        record "gpu: $(nvidia-smi --query-gpu=name,driver_version,memory.total,compute_cap --format=csv,noheader -i "$GPU_INDEX")"
    else
        record "gpu: nvidia-smi not found (no memory numbers)"
    fi
fi

# --- the binary ------------------------------------------------------------------------------
if [[ -z "$BIN" ]]; then
    if [[ $GPU == 1 ]]; then
        BIN=$ROOT/target-cuda/release/robust-wam
        if [[ ! -x "$BIN" ]]; then
            command -v cargo >/dev/null || { record "binary: FAIL (no $BIN and no cargo to build it; pass --bin)"; exit 1; }
            BIN=$(scripts/build_cuda.sh 2>>"$LOG" | tail -1) || { record "build_cuda: FAIL (see $LOG)"; exit 1; }
        fi
    else
        BIN=$ROOT/target/release/robust-wam
        if [[ ! -x "$BIN" ]]; then
            cargo build --release --bin robust-wam >>"$LOG" 2>&1 || { record "cargo build: FAIL (see $LOG)"; exit 1; }
        fi
    fi
fi
if [[ "$BIN" == *.xz && -f "$BIN" ]]; then # a compressed binary (to fit a size limit)
    xz -dc "$BIN" >"$WORK/robust-wam" && chmod +x "$WORK/robust-wam" || { record "binary: FAIL (could not unpack $BIN)"; exit 1; }
    BIN=$WORK/robust-wam
fi
[[ -x "$BIN" ]] || { record "binary: FAIL ($BIN is not an executable)"; exit 1; }
# The CUDA libraries it links (libcublas, libcublasLt, libcurand, libnvrtc, libcudart): when the
# loader cannot find them, look in the usual places (a CUDA toolkit, the driver's folder, the
# nvidia-* Python wheels PyTorch ships) and put the folders that hold them on LD_LIBRARY_PATH.
missing_libs() { ldd "$BIN" 2>/dev/null | awk '/not found/ {print $1}'; }
if [[ -n "$(missing_libs)" ]]; then
    dirs=()
    for d in /usr/local/cuda/lib64 /usr/local/cuda/targets/x86_64-linux/lib /usr/local/nvidia/lib64 \
        /usr/local/nvidia/lib /usr/lib/x86_64-linux-gnu; do
        [[ -d $d ]] && dirs+=("$d")
    done
    if command -v python3 >/dev/null; then
        while IFS= read -r d; do dirs+=("$d"); done < <(python3 -c '
import glob, os, site, sys
roots = site.getsitepackages() + [site.getusersitepackages()] + sys.path
for r in dict.fromkeys(roots):
    for d in sorted(glob.glob(os.path.join(r, "nvidia", "*", "lib"))):
        print(d)
' 2>/dev/null)
    fi
    add=()
    for lib in $(missing_libs); do
        for d in "${dirs[@]}"; do
            if [[ -e $d/$lib ]]; then
                [[ " ${add[*]} " == *" $d "* ]] || add+=("$d")
                break
            fi
        done
    done
    if [[ ${#add[@]} -gt 0 ]]; then
        LD_LIBRARY_PATH=$(IFS=:; echo "${add[*]}")${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}
        export LD_LIBRARY_PATH
        record "ld_library_path: $LD_LIBRARY_PATH (found the binary's CUDA libraries there)"
    fi
fi
missing=$(ldd "$BIN" 2>/dev/null | grep 'not found' || true)
if [[ -n "$missing" ]]; then
    record "binary: FAIL ($BIN: shared libraries not found; set LD_LIBRARY_PATH to the CUDA libraries it was linked against, see docs/gpu.md):"
    echo "$missing" | sed 's/^/    /' | tee -a "$RESULTS"
    exit 1
fi
record "binary: $BIN ($("$BIN" --version 2>&1))"

export ROBUST_WAM_GENERIC_KERNELS=${ROBUST_WAM_GENERIC_KERNELS:-0}

# --- 1. parity -------------------------------------------------------------------------------
parity_summary() {
    grep -E '^(device|case|  PASS|  FAIL|umT5|worst)' "$WORK/$1.out" | sed 's/^/    /' | tee -a "$RESULTS" >/dev/null
    # the worst max_abs over every row (third from last in both layouts' rows)
    local worst
    worst=$(awk '$NF=="yes" || $NF=="NO" {print $(NF-2)}' "$WORK/$1.out" | sort -g | tail -1)
    record "$1.worst_max_abs: ${worst:-n/a}"
}
run parity_fastwam "$BIN" parity --fixture-dir tests/fixtures/fastwam --case all --device "$DEVICE"
parity_summary parity_fastwam
run parity_umt5 "$BIN" parity --fixture-dir tests/fixtures/umt5 --family umt5 --device "$DEVICE"
parity_summary parity_umt5

# --- 2. teacher throughput -------------------------------------------------------------------
STRIDE=1
[[ $GPU == 1 ]] || STRIDE=8 # a dry run on CPU: every 8th frame
teacher_rate() {
    local line
    line=$(grep -E '^extracted ' "$WORK/$1.out" | tail -1)
    record "$1.images_per_s: $(echo "$line" | sed -n 's/.* s: \([0-9.]*\) images\/s.*/\1/p') ($line)"
}
TARGETS=$WORK/targets_tiny
run teacher_tiny_f32 "$BIN" extract-targets --dataset tests/fixtures/datasets/mw-v30-image \
    --teacher tests/fixtures/dinov3/tiny_a --out "$TARGETS" --device "$DEVICE" --progress none &&
    teacher_rate teacher_tiny_f32

if command -v python3 >/dev/null && python3 scripts/make_random_teacher.py "$WORK/vitb16" >>"$LOG" 2>&1; then
    dts="f32 bf16"
    [[ $GPU == 1 ]] || dts=f32 # CPU bf16 matmuls are widened to f32: nothing to learn there
    for dt in $dts; do
        run "teacher_vitb16_$dt" "$BIN" extract-targets --dataset tests/fixtures/datasets/mw-v30-image \
            --teacher "$WORK/vitb16" --out "$WORK/targets_vitb16_$dt" --device "$DEVICE" --dtype "$dt" \
            --batch-size 64 --frame-stride "$STRIDE" --progress none &&
            teacher_rate "teacher_vitb16_$dt"
    done
else
    record "teacher_vitb16: FAIL (could not write the random ViT-B/16 with scripts/make_random_teacher.py; see $LOG)"
    FAILED+=(teacher_vitb16)
fi

# --- 3. finetune steps with queries, f32 and bf16 -------------------------------------------
step_stats() {
    local metrics=$WORK/run_$1/metrics.jsonl
    [[ -s "$metrics" ]] || { record "$1.step_s: n/a (no $metrics)"; return; }
    python3 - "$metrics" "$1" <<'EOF' | tee -a "$RESULTS"
import json, statistics, sys
rows = [json.loads(l) for l in open(sys.argv[1]) if l.strip()]
rows = [r for r in rows if r.get("kind", "train") == "train" and "step_s" in r]
timed = [r["step_s"] for r in rows[1:]] or [r["step_s"] for r in rows]
name = sys.argv[2]
print(f"{name}.steps_logged: {len(rows)} (last step {rows[-1]['step']}, loss {rows[-1]['loss']:.4f}, align {rows[-1]['loss_align']:.4f})")
print(f"{name}.step_s_median: {statistics.median(timed):.4f} (min {min(timed):.4f}, max {max(timed):.4f}, over {len(timed)} logged steps after the first)")
print(f"{name}.steps_per_s: {1 / statistics.median(timed):.2f}")
print(f"{name}.data_s_median: {statistics.median(r['data_s'] for r in rows):.4f}")
EOF
}
if [[ -d "$TARGETS" ]]; then
    for dt in f32 bf16; do
        run "finetune_$dt" "$BIN" finetune --config configs/robust_tiny.yaml --progress lines \
            --set "train.device=$DEVICE" --set "model.dtype=$dt" --set "data.targets=$TARGETS" \
            --set "train.output_dir=$WORK/run_finetune_$dt" --set "train.steps=$STEPS" \
            --set "train.log_every=1" --set "train.save_every=$STEPS" &&
            step_stats "finetune_$dt"
    done
else
    record "finetune: FAIL (no targets from teacher_tiny_f32)"
    FAILED+=(finetune)
fi

# ---------------------------------------------------------------------------------------------
if [[ ${#FAILED[@]} -gt 0 ]]; then
    record "RESULT: FAIL (${FAILED[*]})"
    exit 1
fi
record "RESULT: PASS"
