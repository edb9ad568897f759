#!/usr/bin/env bash
# One shard of a Monte Carlo study, as one task of a Slurm array: task k simulates shard k of
# SHARDS (`quadbatch run --shard k/SHARDS`), the k-th contiguous slice of the drone indices, into
# OUT/shard-k. Submit it with deploy/slurm/submit.sh, which also submits the merge
# (deploy/slurm/merge.sbatch), checks the array against SHARDS and sends the logs to OUT/logs:
#
#   SHARDS=16 OUT=$PWD/results/study deploy/slurm/submit.sh        # the study, then the merge
#   SHARDS=16 OUT=$PWD/results/study deploy/slurm/submit.sh --array=3   # retry shard 3, merge again
#
# Settings come from the environment (submit.sh exports them; see docs/montecarlo.md):
#   SHARDS     shard count M of the study (required): the array task id is the shard index, so a
#              retry of one index (--array=3) still knows M
#   SCENARIO   scenario file (default scenarios/robustness_f450.toml)
#   OUT        results folder, on a file system every node sees (default results/study)
#   DRONES     drones of the whole study (default: the scenario's sim.drones)
#   SEED       seed (default: the scenario's sim.seed)
#   BACKEND    cpu | gpu | auto (default cpu: every shard of one study must use the same engine,
#              and `auto` on a cluster mixing GPU and CPU nodes gives shards different engines,
#              which the merge refuses; for GPUs set BACKEND=gpu and request one with --gres=gpu:1)
#   QUADBATCH  the binary (default: quadbatch on PATH)
# Every task of one study must see the same SCENARIO, DRONES, SEED, BACKEND and SHARDS.
#
# 2 CPUs per task run on any node; raise it for bigger nodes on the command line
# (submit.sh --cpus-per-task=16): quadbatch runs one thread per CPU of the allocation
# (SLURM_CPUS_PER_TASK; RAYON_NUM_THREADS overrides it). sbatch accepts a request larger than
# every node of the partition and leaves the tasks pending forever; submit.sh refuses it.
#SBATCH --job-name=quadbatch-mc
#SBATCH --ntasks=1
#SBATCH --cpus-per-task=2
#SBATCH --time=01:00:00
set -euo pipefail

fail() {
    echo "montecarlo.sbatch: $*" >&2
    exit 2
}
[ -n "${SLURM_ARRAY_TASK_ID:-}" ] ||
    fail "submit as an array job: SHARDS=M deploy/slurm/submit.sh (or sbatch --array=0-(M-1))"
[ -n "${SHARDS:-}" ] || fail "SHARDS (the study's shard count) is not set"
[[ "$SHARDS" =~ ^[1-9][0-9]*$ ]] || fail "SHARDS=$SHARDS is not a whole number >= 1"
# Task ids are shard indices: a stepped array (0-15:2) would leave shards out, and an index past
# the last shard would simulate nothing the merge can use.
if [ "${SLURM_ARRAY_TASK_STEP:-1}" != 1 ]; then
    fail "the array has a step of $SLURM_ARRAY_TASK_STEP: list the shard indices instead (--array=0-$((SHARDS - 1)) or --array=3,7)"
fi
if [ "${SLURM_ARRAY_TASK_MAX:-$SLURM_ARRAY_TASK_ID}" -ge "$SHARDS" ] || [ "$SLURM_ARRAY_TASK_ID" -ge "$SHARDS" ]; then
    fail "array index ${SLURM_ARRAY_TASK_MAX:-$SLURM_ARRAY_TASK_ID} is past the last shard: SHARDS=$SHARDS takes --array=0-$((SHARDS - 1))"
fi

SCENARIO=${SCENARIO:-scenarios/robustness_f450.toml}
OUT=${OUT:-results/study}
BACKEND=${BACKEND:-cpu}
QUADBATCH=${QUADBATCH:-quadbatch}
args=(run "$SCENARIO" --out "$OUT/shard-$SLURM_ARRAY_TASK_ID"
      --shard "$SLURM_ARRAY_TASK_ID/$SHARDS" --backend "$BACKEND" --overwrite)
[ -n "${DRONES:-}" ] && args+=(--drones "$DRONES")
[ -n "${SEED:-}" ] && args+=(--seed "$SEED")
exec "$QUADBATCH" "${args[@]}"
