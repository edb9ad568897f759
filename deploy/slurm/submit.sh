#!/usr/bin/env bash
# Submits a Monte Carlo study to Slurm: the shards as an array job (montecarlo.sbatch, one task
# per shard) and the merge (merge.sbatch) once the array has ended, with the same settings.
#
#   SHARDS=16 OUT=$PWD/results/study deploy/slurm/submit.sh [--array=LIST] [SBATCH OPTIONS...]
#
# Settings (environment): SHARDS (required), SCENARIO, OUT, DRONES, SEED, BACKEND (default cpu),
# QUADBATCH; see montecarlo.sbatch. The first submission into OUT records them in OUT/study.env;
# a later one (a retry) takes unset settings from that record and refuses different ones, so a
# retried shard belongs to the same study.
# --array=LIST picks the shards to (re)run, e.g. --array=3 or --array=1,5-6 (default
# 0-(SHARDS-1)); indices must lie in 0..SHARDS-1 and steps (0-15:2) are refused. Other options
# go to the array's sbatch (--cpus-per-task=16, --gres=gpu:1, --partition=...); for both jobs use
# sbatch's own variables (SBATCH_PARTITION, SBATCH_ACCOUNT). Logs: OUT/logs/.
# Prints the two job ids; exits 2 with a one-line message on a bad setting, or when the
# controller says no node can run the tasks as requested (sbatch --test-only).
set -euo pipefail

here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
fail() {
    echo "submit.sh: $*" >&2
    exit 2
}
command -v sbatch >/dev/null || fail "sbatch not found: run this on a Slurm login node"

array=
extra=()
while [ $# -gt 0 ]; do
    case "$1" in
        --array=*) array=${1#--array=} ;;
        --array | -a)
            [ $# -ge 2 ] || fail "$1 needs a list of shard indices"
            array=$2
            shift
            ;;
        *) extra+=("$1") ;;
    esac
    shift
done

[ -n "${SHARDS:-}" ] || fail "set SHARDS, the study's shard count (also for a retry of one shard)"
[[ "$SHARDS" =~ ^[1-9][0-9]*$ ]] || fail "SHARDS=$SHARDS is not a whole number >= 1"
OUT=$(realpath -m "${OUT:-results/study}")

# Settings of an earlier submission into OUT: unset ones are taken from it, others must agree.
record="$OUT/study.env"
recorded() { sed -n "s/^$1=//p" "$record" | tail -n 1; }
given_scenario=${SCENARIO:+$(realpath -m "$SCENARIO")}
if [ -f "$record" ]; then
    for var in SHARDS SCENARIO DRONES SEED BACKEND; do
        was=$(recorded "$var")
        now=${!var:-}
        [ "$var" = SCENARIO ] && now=$given_scenario
        if [ -z "$now" ]; then
            printf -v "$var" '%s' "$was"
            [ "$var" = SCENARIO ] && given_scenario=$was
        elif [ "$now" != "$was" ]; then
            fail "$record records $var=$was, not $now: a retry must use its study's settings (for a new study use a fresh OUT)"
        fi
    done
fi
SCENARIO=${given_scenario:-$(realpath -m scenarios/robustness_f450.toml)}
BACKEND=${BACKEND:-cpu}
[ -f "$SCENARIO" ] || fail "SCENARIO=$SCENARIO: no such file"
for var in DRONES SEED; do
    [ -z "${!var:-}" ] || [[ "${!var}" =~ ^[0-9]+$ ]] || fail "$var=${!var} is not a whole number"
done
case "$BACKEND" in
    cpu | gpu | auto | reference) ;;
    *) fail "BACKEND=$BACKEND: use cpu, gpu, auto or reference" ;;
esac
# Resolved here, where the user's PATH is known: a compute node's PATH may lack it.
bin=$(command -v "${QUADBATCH:-quadbatch}") ||
    fail "QUADBATCH=${QUADBATCH:-quadbatch}: not found (put it on PATH or set QUADBATCH=/path/to/quadbatch)"
QUADBATCH=$(realpath "$bin")

# The array's indices are shard indices: ranges and lists only, inside 0..SHARDS-1.
last=$((SHARDS - 1))
array=${array:-0-$last}
list=${array%\%*} # a throttle (%4) limits how many run at once; it is kept as given
[[ "$array" =~ ^[0-9,-]+(%[1-9][0-9]*)?$ ]] ||
    fail "--array=$array: give shard indices as a list of ranges, e.g. 0-$last or 3,5-6 (no steps)"
IFS=, read -r -a items <<<"$list"
for item in "${items[@]}"; do
    [[ "$item" =~ ^([0-9]+)(-([0-9]+))?$ ]] || fail "--array=$array: '$item' is not an index or a range a-b"
    lo=$((10#${BASH_REMATCH[1]}))
    hi=$((10#${BASH_REMATCH[3]:-$lo}))
    [ "$lo" -le "$hi" ] || fail "--array=$array: the range $item runs backwards"
    [ "$hi" -le "$last" ] || fail "--array=$array: index $hi is past the last shard (SHARDS=$SHARDS takes 0-$last)"
done

task_args=(--export=ALL --array="$array" --output="$OUT/logs/%x-%A_%a.log" "${extra[@]}"
           "$here/montecarlo.sbatch")
# sbatch accepts a request that no node of the partition can meet (more CPUs than any node has)
# and leaves it pending forever; --test-only asks the controller first, with the same options.
if ! probe=$(sbatch --test-only "${task_args[@]}" 2>&1); then
    fail "no node can run these tasks: sbatch --test-only says '$(printf '%s' "$probe" | tr '\n' ' ' | sed 's/ *$//')' (lower --cpus-per-task or choose another partition)"
fi
mkdir -p "$OUT/logs"
if [ ! -f "$record" ]; then
    printf 'SHARDS=%s\nSCENARIO=%s\nDRONES=%s\nSEED=%s\nBACKEND=%s\n' \
        "$SHARDS" "$SCENARIO" "${DRONES:-}" "${SEED:-}" "$BACKEND" >"$record"
fi
export SHARDS SCENARIO OUT DRONES="${DRONES:-}" SEED="${SEED:-}" BACKEND QUADBATCH

jid=$(sbatch --parsable "${task_args[@]}")
jid=${jid%%;*}
mid=$(sbatch --parsable --export=ALL --dependency="afterany:$jid" --output="$OUT/logs/%x-%j.log" \
    "$here/merge.sbatch")
mid=${mid%%;*}
echo "array job $jid: shards $array of $SHARDS into $OUT/shard-*"
echo "merge job $mid: runs when array job $jid has ended, into $OUT/merged (logs in $OUT/logs)"
