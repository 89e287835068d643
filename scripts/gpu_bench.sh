#!/usr/bin/env bash
# The device machine's figures of the README (Speed), one JSON line each, into $OUT (default
# ./gpu-bench). Two parts, each short enough for one call on a lent machine:
#
#   PART=gpu: `rcfusion bench` on wgpu, and on CUDA where RCFUSION_CUDA names a binary built with
#             `--features cuda`, beside the same network in PyTorch CUDA eager: inference at
#             batch 64 and 1 and a training step at batch 64, 224², D = 512, M = 50, 51 classes,
#             into $OUT/gpu.jsonl (PyTorch's lines carry its peak GPU memory).
#   PART=cpu: `rcfusion bench` on flex at 2, 4, 8 and 16 threads (inference at batch 32 and 1, a
#             training step at batch 32) beside PyTorch CPU at the same thread counts, into
#             $OUT/cpu-<threads>.jsonl: how the plans scale past the two cores of CI's machines.
#
#     RCFUSION=target/release/rcfusion PART=gpu bash scripts/gpu_bench.sh
#
# Meant for a machine with a GPU, its Vulkan driver and PyTorch with CUDA installed; a prebuilt
# binary can be given as RCFUSION (it is built otherwise).
set -uo pipefail
cd "$(dirname "$0")/.."
out=${OUT:-gpu-bench}
part=${PART:-gpu}
mkdir -p "$out"
bin=${RCFUSION:-target/release/rcfusion}
[ -x "$bin" ] || cargo build --release
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader >"$out/gpu.txt" 2>&1 || true
grep -m1 'model name' /proc/cpuinfo >"$out/cpu.txt" 2>&1 || true
nproc >>"$out/cpu.txt"

# One rcfusion bench run ($1 binary, $2 config, $3 mode, $4 batch, $5 steps) appended to $6;
# a failure is a line that says so.
rcfusion_bench() {
    timeout 240 "$1" bench --config "$2" --mode "$3" --batch "$4" --steps "$5" --json \
        >>"$6" 2>>"$out/rcfusion.log" ||
        echo "{\"mode\":\"$3\",\"batch\":$4,\"config\":\"$2\",\"error\":\"exit $?\"}" >>"$6"
}

# One PyTorch run ($1 device, $2 mode, $3 batch, $4 steps) appended to $5.
pytorch_bench() {
    timeout 180 python3 scripts/bench_pytorch.py --device "$1" --mode "$2" --batch "$3" --steps "$4" \
        >>"$5" 2>>"$out/pytorch.log" ||
        echo "{\"mode\":\"$2\",\"batch\":$3,\"backend\":\"pytorch-$1\",\"error\":\"exit $?\"}" >>"$5"
}

case $part in
gpu)
    results="$out/gpu.jsonl"
    : >"$results"
    printf 'backend = "wgpu"\n' >"$out/wgpu.toml"
    printf 'backend = "cuda"\n' >"$out/cuda.toml"
    # The first steps compile and autotune kernels; --steps 5 leaves a median of settled ones.
    for run in "infer 64" "infer 1" "train 64"; do
        set -- $run
        rcfusion_bench "$bin" "$out/wgpu.toml" "$1" "$2" 5 "$results"
        if [ -n "${RCFUSION_CUDA:-}" ]; then
            rcfusion_bench "$RCFUSION_CUDA" "$out/cuda.toml" "$1" "$2" 5 "$results"
        fi
        pytorch_bench cuda "$1" "$2" 5 "$results"
    done
    ;;
cpu)
    printf 'backend = "flex"\n' >"$out/flex.toml"
    for threads in 2 4 8 16; do
        results="$out/cpu-$threads.jsonl"
        : >"$results"
        for run in "infer 32" "infer 1" "train 32"; do
            set -- $run
            RAYON_NUM_THREADS=$threads rcfusion_bench "$bin" "$out/flex.toml" "$1" "$2" 3 "$results"
            OMP_NUM_THREADS=$threads pytorch_bench cpu "$1" "$2" 3 "$results"
        done
    done
    ;;
*)
    echo "PART is gpu or cpu, not $part" >&2
    exit 2
    ;;
esac
cat "$out"/*.jsonl
