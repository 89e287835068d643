#!/bin/bash
# The ten Washington RGB-D trials as a Slurm array job, one split per task, then one eval job
# that starts when every task has finished well. Submit from the repository's top:
#
#   CONFIG=configs/wrgbd.toml sbatch scripts/slurm/train_splits.sbatch
#
# Every task trains into the config's [train] output, each into its own split_<N>/ folder: the
# tasks do not interfere, and a second `train` of a split that is running is refused (its
# split_<N>/train.lock names the holder). A task that was killed is resumed by resubmitting:
# `--resume` continues after its last finished epoch. Run `rcfusion check --config "$CONFIG"`
# once before submitting. Adjust the resources to your cluster; the tool uses every core it is
# given.
#SBATCH --job-name=rcfusion-train
#SBATCH --array=1-10
#SBATCH --cpus-per-task=16
#SBATCH --mem=24G
#SBATCH --time=3-00:00:00
#SBATCH --output=slurm-%x-%A_%a.out

set -euo pipefail
CONFIG=${CONFIG:-configs/wrgbd.toml}
RCFUSION=${RCFUSION:-target/release/rcfusion}

if [ -z "${SLURM_ARRAY_TASK_ID:-}" ]; then
    echo "submit with sbatch: this script is one task of an array job" >&2
    exit 2
fi

# The first task queues the eval, to run once every task of this array has succeeded.
if [ "$SLURM_ARRAY_TASK_ID" = "${SLURM_ARRAY_TASK_MIN:-1}" ]; then
    sbatch --dependency="afterok:${SLURM_ARRAY_JOB_ID}" --job-name=rcfusion-eval \
        --cpus-per-task="${SLURM_CPUS_PER_TASK:-16}" --mem=24G --time=12:00:00 \
        --output="slurm-%x-%j.out" \
        --wrap="$RCFUSION eval --config $CONFIG --splits 1-10"
fi

exec "$RCFUSION" train --config "$CONFIG" --split "$SLURM_ARRAY_TASK_ID" --resume
