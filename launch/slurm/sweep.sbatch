#!/bin/bash
# One part of an `auvnet sweep` per Slurm array task; `auvnet sweep-merge` then joins the
# parts into the same sweep.json, runs.csv and figures as the sweep run on one machine.
#
# Submit from the repository's root, with the array 0..N-1 for N parts, the output folder,
# then the sweep's own arguments (the scenario, --runs, --strategies, --set, ... but not
# --out or --shard):
#
#   parts=$(sbatch --parsable --array=0-31 launch/slurm/sweep.sbatch out/big \
#       launch/scenarios/collab13.toml --runs 2000 --absent --thresholds 0.9)
#   sbatch --dependency=afterok:$parts --wrap \
#       "./target/release/auvnet sweep-merge out/big/part-* --out out/big/merged"
#
# Each task writes out/big/part-I/shard.json (and its log to out/big/logs/part-I.log). The
# merge refuses parts of different sweeps, a missing part and a part given twice, so a
# failed task is re-run alone with `sbatch --array=I ...` and the merge submitted again.
# A task runs its share of the runs on its --cpus-per-task cores (one run per core).
# AUVNET may name the binary (default ./target/release/auvnet, built beforehand: every
# task must run the same build, which the parts' fingerprints check).
#
#SBATCH --job-name=auvnet-sweep
#SBATCH --cpus-per-task=4
#SBATCH --mem-per-cpu=1G
#SBATCH --time=04:00:00
#SBATCH --output=/dev/null

set -euo pipefail

if [ $# -lt 2 ]; then
    echo "usage: sbatch --array=0-(N-1) $0 OUT_DIR SCENARIO [sweep arguments...]" >&2
    exit 2
fi
out=$1
shift
: "${SLURM_ARRAY_TASK_ID:?not an array task: submit with sbatch --array=0-(N-1)}"
: "${SLURM_ARRAY_TASK_COUNT:?not an array task: submit with sbatch --array=0-(N-1)}"
if [ "${SLURM_ARRAY_TASK_MIN:-0}" != 0 ] \
    || [ "${SLURM_ARRAY_TASK_MAX:-$((SLURM_ARRAY_TASK_COUNT - 1))}" != $((SLURM_ARRAY_TASK_COUNT - 1)) ]; then
    echo "the array must be 0-(N-1) with every index, e.g. --array=0-31" >&2
    exit 2
fi
auvnet=${AUVNET:-./target/release/auvnet}
part="$SLURM_ARRAY_TASK_ID/$SLURM_ARRAY_TASK_COUNT"
mkdir -p "$out/logs"
# One rayon thread per core Slurm gave the task, not per core of the node.
export RAYON_NUM_THREADS=${SLURM_CPUS_PER_TASK:-1}
exec "$auvnet" sweep "$@" --shard "$part" --out "$out/part-$SLURM_ARRAY_TASK_ID" \
    >"$out/logs/part-$SLURM_ARRAY_TASK_ID.log" 2>&1
