#!/bin/sh
# The paper's laboratory protocol (Section III) on the open chute with the Pouliquen-Forterre law of
# Pouliquen & Forterre (2002) glass beads (the package's defaults, nothing fitted): h_start 10-40 d,
# 0.1 and 1 deg/s, u_t = 0.02, 0.05, 0.1 m/s, each a sequence of 3 runs (the paper's "the process is
# then repeated"), with the 0.25 s reaction time and without it. Default chute: 1 m, camera at 0.5 m,
# 0.1 m window, 200 cells, free outlet; the run ends with the window at rest (u_stop = 0).
# Then `python lab_table.py` writes the table. One XLA thread.
set -e
cd "$(dirname "$0")"
for T in 0 0.25; do
  [ -f "reaction_$T/erosion.csv" ] && continue
  /usr/bin/time -f "cpu_s: %U+%S wall_s: %e" env XLA_FLAGS="--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1" \
    python -m granular_jax.cli erosion --friction pouliquen --h-start 10:40:10 --rate 0.1,1 --ut 0.02,0.05,0.1 \
    --reaction-s $T --repeat 3 --out "reaction_$T"
done
