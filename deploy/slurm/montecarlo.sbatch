#!/usr/bin/env bash
# One Monte Carlo study split over a Slurm array: task k of M simulates the k-th contiguous
# slice of the drone indices (`quadbatch run --shard k/M`) into its own folder. Merge them when
# the array is done (see docs/montecarlo.md):
#
#   jid=$(sbatch --parsable --array=0-15 deploy/slurm/montecarlo.sbatch)
#   sbatch --dependency=afterok:$jid --wrap \
#     'quadbatch merge results/study/merged results/study/shard-*'
#
# Settings come from the environment (sbatch --export or exported before submitting):
#   SCENARIO   scenario file (default scenarios/robustness_f450.toml)
#   OUT        results folder, on a file system every node sees (default results/study)
#   DRONES     drones of the whole study (default: the scenario's sim.drones)
#   SEED       seed (default: the scenario's sim.seed)
#   BACKEND    auto | gpu | cpu (default auto)
#   QUADBATCH  the binary (default: quadbatch on PATH)
# Every task of one study must see the same SCENARIO, DRONES and SEED.
#SBATCH --job-name=quadbatch-mc
#SBATCH --ntasks=1
#SBATCH --cpus-per-task=8
#SBATCH --time=01:00:00
#SBATCH --output=quadbatch-mc-%A_%a.log
set -euo pipefail

: "${SLURM_ARRAY_TASK_ID:?submit as an array job: sbatch --array=0-(M-1)}"
: "${SLURM_ARRAY_TASK_COUNT:?submit as an array job: sbatch --array=0-(M-1)}"
SCENARIO=${SCENARIO:-scenarios/robustness_f450.toml}
OUT=${OUT:-results/study}
BACKEND=${BACKEND:-auto}
QUADBATCH=${QUADBATCH:-quadbatch}
# Array indices must run 0..M-1 so that the task id is the shard index.
if [ -n "${SLURM_ARRAY_TASK_MIN:-}" ] && [ "$SLURM_ARRAY_TASK_MIN" != 0 ]; then
    echo "the array must start at 0 (got $SLURM_ARRAY_TASK_MIN)" >&2
    exit 2
fi

args=(run "$SCENARIO" --out "$OUT/shard-$SLURM_ARRAY_TASK_ID"
      --shard "$SLURM_ARRAY_TASK_ID/$SLURM_ARRAY_TASK_COUNT" --backend "$BACKEND" --overwrite)
[ -n "${DRONES:-}" ] && args+=(--drones "$DRONES")
[ -n "${SEED:-}" ] && args+=(--seed "$SEED")
exec "$QUADBATCH" "${args[@]}"
