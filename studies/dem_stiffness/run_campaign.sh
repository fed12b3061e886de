#!/bin/sh
# The stiffness campaign of studies/dem_stiffness (resumable: rerun the same command; rows
# already in stiffness.csv are skipped, stage states are kept in studies/dem_stiffness/state/).
# Pinned to core 1 with one XLA thread; softest first so the cheap rows land first.
# FROZEN=dir: import granular_jax from there (a `git archive` of a commit), so that every
# row is made by the same code while the working tree changes.
set -e
cd "$(dirname "$0")/../.."
[ -n "$FROZEN" ] && export PYTHONPATH="$FROZEN"
# / 10 in float64 (float32 cannot resolve its overlaps, see granular_jax/dem/system.py).
for job in "--scales 1e4 --float32" "--scales 1e3 --float32" "--scales 1e2 --float32" "--scales 1e4" "--scales 1e1"; do
  echo "== $job  $(date -u +%FT%TZ)"
  taskset -c 1 env XLA_FLAGS="--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1" \
    python studies/dem_stiffness/dem_stiffness.py --out studies/dem_stiffness --steady24-s 5 --steady22-s 3 $job
done
echo "== done $(date -u +%FT%TZ)"
