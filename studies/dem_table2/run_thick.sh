#!/bin/sh
# The thickness row of factors.csv beyond 40 d (resumable: rerun the same command; stage states are npz
# records under studies/dem_table2/thick/, committed while the campaign runs). Per thickness: the pour and
# the steady flow at 24 deg (dem_fig3.py --until-s24, 2 packings, L_x = 40 d, float32, stiffness / 100),
# then the calibration ladder from it (dem_calibration.py: 24, 25, 23, 22, 21, 20 deg, each until steady by
# the drift test and the momentum balance over a 1 s window, at most 8 s, then measured over 1 s), as the
# calibration's h = 30 and 40 d ladders (studies/dem_calibration/window1) but for --max-s 8.
# HS="60 80" (default), CORE=0, FROZEN=dir: the code of one commit (`git archive COMMIT | tar -x -C dir`,
# FROZEN/COMMIT names it), so that every stage is made by the same code while the tree changes.
set -e
cd "$(dirname "$0")/../.."
SRC=.
[ -n "$FROZEN" ] && export PYTHONPATH="$FROZEN" && SRC="$FROZEN"
OUT=studies/dem_table2/thick
for h in ${HS:-60 80}; do
  echo "== --h $h  $(date -u +%FT%TZ)  code: $(cat "$SRC/COMMIT" 2>/dev/null || git rev-parse --short HEAD)"
  taskset -c "${CORE:-0}" env XLA_FLAGS="--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1" \
    python "$SRC/studies/dem_fig3/dem_fig3.py" --h "$h" --packings 2 --lx 40 --float32 --pour-s 0.6 \
    --until-s24 --out "$OUT/prep"
  taskset -c "${CORE:-0}" env XLA_FLAGS="--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1" \
    python "$SRC/studies/dem_calibration/dem_calibration.py" --out "$OUT" --packings 2 --lx 40 --float32 \
    --window 1.0 --max-s 8 --h "$h" --from-state "$OUT/prep/state"
done
echo "== done $(date -u +%FT%TZ)"
