#!/bin/sh
# float32 against float64 at stiffness / 100 (issue 30): the same four packings (h = 20.7 d, L_x = 20 d,
# 395 grains, prepared in float64) run as one ensemble per precision and protocol: steady at 24 and
# 22 deg (3 s, window the second half), a start ramp at 10 deg/s from rest at 8 deg, a stop ramp at
# 10 deg/s from steady flow at 24 deg. Resumable: rerun the same command (a finished run is skipped, a
# run cut off resumes from its checkpoint.npz). FROZEN=dir: the code of one commit. One XLA thread.
set -e
cd "$(dirname "$0")"
SRC=${FROZEN:-../..}
gj() {
  /usr/bin/time -f "cpu_s: %U+%S wall_s: %e" env PYTHONPATH="$SRC" \
    XLA_FLAGS="--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1" python -m granular_jax.cli "$@"
}
mkdir -p packings runs
for s in 0 1 2 3; do
  [ -f packings/pk$s.npz ] || gj dem prepare --h 20.7 --lx 20 --seed $s --out packings/pk$s.npz
done
PK="packings/pk0.npz packings/pk1.npz packings/pk2.npz packings/pk3.npz"
for prec in float32 float64; do
  flag=""; [ $prec = float32 ] && flag="--float32"
  for job in "steady24:--protocol steady --angle 24 --duration 3" "steady22:--protocol steady --angle 22 --duration 3" \
             "start10:--protocol start --rate 10" "stop10:--protocol stop --rate 10"; do
    name=${job%%:*}; args=${job#*:}; out=runs/$prec/$name; mkdir -p runs/$prec
    [ -f "$out/result.json" ] && continue
    resume=""; [ -f "$out/checkpoint.npz" ] && resume="--resume"
    echo "== $prec $name $resume $(date -u +%FT%TZ) code: $(cat "$SRC/COMMIT" 2>/dev/null || git rev-parse --short HEAD)"
    gj dem run $PK $args $flag --checkpoint-every 300 --quiet --out "$out" $resume
  done
done
echo "== done $(date -u +%FT%TZ)"
