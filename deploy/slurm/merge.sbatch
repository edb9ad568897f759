#!/usr/bin/env bash
# The merge of a Monte Carlo study run by deploy/slurm/montecarlo.sbatch: combines OUT/shard-0 ..
# OUT/shard-(SHARDS-1) into OUT/merged (`quadbatch merge --overwrite`, so a rerun after a retried
# shard replaces the previous result). deploy/slurm/submit.sh submits it with
# --dependency=afterany on the array: it runs even when a shard failed or was cancelled (afterok
# would leave it pending forever), and then fails naming what is missing, so that the shard can be
# retried (SHARDS=M deploy/slurm/submit.sh --array=K) and merged again.
#
# Settings from the environment: SHARDS (required), OUT (default results/study), QUADBATCH
# (default: quadbatch on PATH). The shard folders are named one by one rather than globbed, so
# stale folders of an earlier run with more shards are never picked up.
#SBATCH --job-name=quadbatch-mc-merge
#SBATCH --ntasks=1
#SBATCH --cpus-per-task=1
#SBATCH --time=01:00:00
set -euo pipefail

[[ "${SHARDS:-}" =~ ^[1-9][0-9]*$ ]] ||
    { echo "merge.sbatch: SHARDS='${SHARDS:-}' is not a whole number >= 1" >&2; exit 2; }
OUT=${OUT:-results/study}
QUADBATCH=${QUADBATCH:-quadbatch}
shards=()
for ((k = 0; k < SHARDS; k++)); do
    shards+=("$OUT/shard-$k")
done
exec "$QUADBATCH" merge "$OUT/merged" "${shards[@]}" --overwrite
