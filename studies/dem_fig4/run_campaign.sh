#!/bin/sh
# The Fig. 4 DEM campaign (resumable: rerun the same command). Every packing of packings/ gets one
# 1 deg/s start ramp from rest at 8 deg, run until the windowed u_top passes 0.2 m/s (the largest
# threshold of Fig. 4); the crossings of every lower threshold are read from its timeseries.csv.
# FROZEN=dir: the code of one commit (`git archive COMMIT | tar -x -C dir`), so that every ramp is
# made by the same code while the working tree changes. One XLA thread, nice 19.
set -e
cd "$(dirname "$0")"
SRC=${FROZEN:-../..}
for h in 10 20 30 40; do
  for k in 0 1 2 3; do
    out=runs/h${h}_p${k}
    [ -f "$out/result.json" ] && continue
    resume=""; [ -f "$out/checkpoint.npz" ] && resume="--resume"
    mkdir -p "$out"
    echo "== h=$h packing=$k $resume $(date -u +%FT%TZ) code: $(cat "$SRC/COMMIT" 2>/dev/null || git rev-parse --short HEAD)"
    /usr/bin/time -f "cpu_s: %U+%S wall_s: %e" env PYTHONPATH="$SRC" \
      XLA_FLAGS="--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1" nice -n 19 \
      python -m granular_jax.cli dem run packings/h${h}_p${k}.npz --protocol start --rate 1 --ut 0.2 \
        --duration 16 --float32 --checkpoint-every 300 --quiet --out "$out" $resume
  done
done
echo "== done $(date -u +%FT%TZ)"
