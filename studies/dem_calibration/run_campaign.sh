#!/bin/sh
# The recalibration campaign of studies/dem_calibration (issue 10, section 3; resumable: rerun the same
# command; stage states are npz records in studies/dem_calibration/state/ and committed). Each ladder starts
# from the steady flow at 24 deg of the Fig. 3 campaign (studies/dem_fig3/state, its s24 stage).
# HS="30 40": only those thicknesses (default all four; done stages load). Pinned to core ${CORE:-0} with one XLA thread. FROZEN=dir: run the code of a `git archive` of one
# commit (FROZEN/COMMIT names it), so that every stage is made by the same code while the tree changes.
# OUT=dir (default studies/dem_calibration), ARGS="...": more options of dem_calibration.py, e.g. the
# longer steadiness window of thick layers: OUT=studies/dem_calibration/window1 ARGS="--window 1.0".
set -e
cd "$(dirname "$0")/../.."
SRC=.
[ -n "$FROZEN" ] && export PYTHONPATH="$FROZEN" && SRC="$FROZEN"
for h in ${HS:-10 20 30 40}; do
  echo "== --h $h  $(date -u +%FT%TZ)  code: $(cat "$SRC/COMMIT" 2>/dev/null || git rev-parse --short HEAD)"
  taskset -c "${CORE:-0}" env XLA_FLAGS="--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1" \
    python "$SRC/studies/dem_calibration/dem_calibration.py" --out "${OUT:-studies/dem_calibration}" --packings 2 --lx 40 --float32 \
    --h "$h" $ARGS
done
echo "== done $(date -u +%FT%TZ)"
