#!/bin/sh
# New steady ladders for rows of factors.csv (resumable: rerun the same command; stage states are npz
# records under OUT, committed while a campaign runs). Per thickness: the pour and the steady flow at 24 deg
# (dem_fig3.py --until-s24, 2 packings, L_x = 40 d, float32, stiffness / 100), then a ladder of steady
# runs from it (dem_calibration.py: each angle from the nearest one run before it on its side of 24 deg,
# until steady by the drift test and the momentum balance over a WINDOW-second window, at most MAXS s, then
# measured over 1 s), as the calibration's ladders (studies/dem_calibration).
#   the thickness row:   ANGLES=24,22,20 studies/dem_table2/run_ladder.sh   (HS="60 80", OUT=.../thick)
#   the range row:       OUT=studies/dem_table2/range_low HS=20 ANGLES=24,22,20,19,18,17 studies/dem_table2/run_ladder.sh
# CORE=0; FROZEN=dir: the code of one commit (`git archive COMMIT | tar -x -C dir`, FROZEN/COMMIT names
# it), so that every stage is made by the same code while the tree changes.
set -e
cd "$(dirname "$0")/../.."
SRC=.
[ -n "$FROZEN" ] && export PYTHONPATH="$FROZEN" && SRC="$FROZEN"
OUT=${OUT:-studies/dem_table2/thick}
for h in ${HS:-60 80}; do
  echo "== --h $h -> $OUT  $(date -u +%FT%TZ)  code: $(cat "$SRC/COMMIT" 2>/dev/null || git rev-parse --short HEAD)"
  taskset -c "${CORE:-0}" env XLA_FLAGS="--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1" \
    python "$SRC/studies/dem_fig3/dem_fig3.py" --h "$h" --packings 2 --lx 40 --float32 --pour-s 0.6 \
    --until-s24 --out "$OUT/prep"
  taskset -c "${CORE:-0}" env XLA_FLAGS="--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1" \
    python "$SRC/studies/dem_calibration/dem_calibration.py" --out "$OUT" --packings 2 --lx 40 --float32 \
    --window "${WINDOW:-1.0}" --max-s "${MAXS:-8}" --angles "${ANGLES:-24,25,23,22,21,20}" --h "$h" \
    --from-state "$OUT/prep/state"
done
echo "== done $(date -u +%FT%TZ)"
