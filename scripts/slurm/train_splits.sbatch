#!/bin/bash
# The ten Washington RGB-D trials as a Slurm array job, one split per task, then one eval job
# that starts when every task has finished well. Submit from the repository's top, with the
# resources of your cluster on the command line (they override the lines below):
#
#   CONFIG=configs/wrgbd.toml sbatch --partition=gpu --cpus-per-task=8 --mem=16G \
#       scripts/slurm/train_splits.sbatch
#
# Every task trains into the config's [train] output, each into its own split_<N>/ folder: the
# tasks do not interfere, and a second `train` of a split that is running is refused (its
# split_<N>/train.lock names the holder's process and host). A task that was killed is resumed
# by resubmitting it (`sbatch --array=<N> ...`): `--resume` continues after its last checkpoint.
# Run `rcfusion check --config "$CONFIG"` once before submitting. The tool uses every core
# it is given.
#
# The environment it reads:
#   CONFIG     the config (configs/wrgbd.toml)
#   RCFUSION   the binary (target/release/rcfusion)
#   SPLITS     the splits the eval reports (the array's range, <first>-<last> task); set it
#              when resubmitting part of the array, e.g. SPLITS=1-10 sbatch --array=3 ...
#   EVAL_PARTITION, EVAL_ACCOUNT, EVAL_QOS, EVAL_CPUS, EVAL_MEM, EVAL_TIME
#              the eval job's partition, account, QOS, CPUs, memory (sbatch --mem) and time
#              limit; each is the array's own unless set.
#SBATCH --job-name=rcfusion-train
#SBATCH --array=1-10
#SBATCH --cpus-per-task=16
#SBATCH --mem=24G
#SBATCH --time=3-00:00:00
#SBATCH --output=slurm-%x-%A_%a.out

set -euo pipefail

# >>> queue_after_array: shared with the scripts `rcfusion sweep --slurm` writes.
# Queues the shell command $2 as job $1, to start once every task of this array job has
# succeeded (and to be dropped if one fails: resubmitting that task queues it again). It asks
# for the array's partition, account, QOS, CPUs, memory and time limit unless EVAL_PARTITION,
# EVAL_ACCOUNT, EVAL_QOS, EVAL_CPUS, EVAL_MEM or EVAL_TIME say otherwise. A refusal is reported
# with the command that queues it by hand, and does not stop the task.
queue_after_array() {
    local name=$1 command=$2
    local -a options=(--job-name="$name" --output="slurm-%x-%j.out")
    local partition=${EVAL_PARTITION:-${SLURM_JOB_PARTITION:-}}
    local account=${EVAL_ACCOUNT:-${SLURM_JOB_ACCOUNT:-}}
    local qos=${EVAL_QOS:-${SLURM_JOB_QOS:-}}
    local cpus=${EVAL_CPUS:-${SLURM_CPUS_PER_TASK:-}}
    local mem=${EVAL_MEM:-${SLURM_MEM_PER_NODE:-}}
    local time=${EVAL_TIME:-$(squeue --noheader --jobs="$SLURM_JOB_ID" --format=%l 2>/dev/null || true)}
    if [ -n "$partition" ]; then options+=(--partition="$partition"); fi
    if [ -n "$account" ]; then options+=(--account="$account"); fi
    if [ -n "$qos" ]; then options+=(--qos="$qos"); fi
    if [ -n "$cpus" ]; then options+=(--cpus-per-task="$cpus"); fi
    if [ -n "$mem" ]; then
        options+=(--mem="$mem")
    elif [ -n "${SLURM_MEM_PER_CPU:-}" ]; then
        options+=(--mem-per-cpu="$SLURM_MEM_PER_CPU")
    fi
    case $time in
        "" | UNLIMITED | INVALID | NOT_SET) ;;
        *) options+=(--time="$time") ;;
    esac
    local queued
    if queued=$(sbatch --parsable --dependency="afterok:$SLURM_ARRAY_JOB_ID" --kill-on-invalid-dep=yes \
        "${options[@]}" --wrap="$command" 2>&1); then
        echo "queued $name (job $queued) to start once every task of job $SLURM_ARRAY_JOB_ID has succeeded"
    else
        echo "could not queue $name: $queued" >&2
        echo "the tasks go on; once they have all finished, queue it by hand from $PWD with:" >&2
        echo "  sbatch $(printf '%q ' "${options[@]}")--wrap=$(printf '%q' "$command")" >&2
    fi
}
# <<< queue_after_array

CONFIG=${CONFIG:-configs/wrgbd.toml}
RCFUSION=${RCFUSION:-target/release/rcfusion}

if [ -z "${SLURM_ARRAY_TASK_ID:-}" ]; then
    echo "submit with sbatch: this script is one task of an array job" >&2
    exit 2
fi
SPLITS=${SPLITS:-$SLURM_ARRAY_TASK_MIN-$SLURM_ARRAY_TASK_MAX}

# The first task queues the eval of the splits.
if [ "$SLURM_ARRAY_TASK_ID" = "$SLURM_ARRAY_TASK_MIN" ]; then
    queue_after_array rcfusion-eval "$(printf '%q ' "$RCFUSION" eval --config "$CONFIG" --splits "$SPLITS")"
fi

exec "$RCFUSION" train --config "$CONFIG" --split "$SLURM_ARRAY_TASK_ID" --resume
