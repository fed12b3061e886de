#!/bin/sh
# The Fig. 3 DEM campaign of studies/dem_fig3 (resumable: rerun the same command; stage states are
# saved as npz records in studies/dem_fig3/state/ and committed, so a later session goes on where this one stopped).
# Pinned to core ${CORE:-1} with one XLA thread. FROZEN=dir: import granular_jax (and run the
# benchmark scripts) from there, a `git archive` of one commit, so that every stage is made by
# the same code while the working tree changes (FROZEN/COMMIT names it).
set -e
cd "$(dirname "$0")/../.."
SRC=.
[ -n "$FROZEN" ] && export PYTHONPATH="$FROZEN" && SRC="$FROZEN"
# Jobs in order (done: "--rates 10 --h 10,20", "--rates 1 --h 10", "--rates 10 --h 30"; done stages
# load from state/, a ramp cut off mid-stage resumes from its .part.npz); each job's rows join
# angles.csv beside the others.
for job in "--rates 10 --h 40" "--rates 1 --h 20" "--rates 1 --h 30" "--rates 1 --h 40" "--rates 0.1 --h 10"; do
  echo "== $job  $(date -u +%FT%TZ)  code: $(cat "$SRC/COMMIT" 2>/dev/null || git rev-parse --short HEAD)"
  taskset -c "${CORE:-1}" env XLA_FLAGS="--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1" \
    python "$SRC/studies/dem_fig3/dem_fig3.py" --out studies/dem_fig3 --packings 4 --lx 40 --float32 $job
done
echo "== done $(date -u +%FT%TZ)"
