"""Run a small DEM batch in a fresh process (used by test_batch_devices.py for several host devices).

usage: python batch_worker.py PACKING.npz OUT.npz ANGLES
A batch of the packing at each of ANGLES (comma-separated, deg) advanced three chunks in
float64; writes the positions and velocities and the number of devices holding the batch.
"""

import sys

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from granular_jax.dem.io import load_sim  # noqa: E402
from granular_jax.dem.runs import advance, batch_sims  # noqa: E402
from granular_jax.protocol import Protocol  # noqa: E402

sims = [load_sim(sys.argv[1], protocol=Protocol.constant(float(a)))[0] for a in sys.argv[3].split(",")]
b = batch_sims(sims)
advance(b, 3)
np.savez(sys.argv[2], pos=np.asarray(b.state.pos), vel=np.asarray(b.state.vel),
         devices=len(b.state.pos.sharding.device_set), step=np.asarray(b.state.step))
