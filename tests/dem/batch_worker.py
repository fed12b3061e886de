"""A small DEM batch, run in this process (:func:`run`) or in a fresh one with several host
devices (used by test_batch_devices.py).

usage: python batch_worker.py PACKING.npz OUT.npz ANGLES
"""

import sys

import jax
import numpy as np

from granular_jax.dem.io import load_sim
from granular_jax.dem.runs import advance, batch_sims
from granular_jax.protocol import Protocol


def run(packing: str, angles) -> dict:
    """A batch of the packing at each of ``angles`` [deg] advanced three chunks of two blocks
    (of a fixed length: one compilation): positions, velocities, step counters and the number
    of devices holding the batch."""
    sim = load_sim(packing)[0]
    b = batch_sims([sim] * len(angles), [Protocol.constant(float(a)) for a in angles])
    b.blocks_per_chunk, b.max_block_steps = 2, b.block_steps
    advance(b, 3)
    return dict(pos=np.asarray(b.state.pos), vel=np.asarray(b.state.vel), step=np.asarray(b.state.step),
                devices=len(b.state.pos.sharding.device_set))


if __name__ == "__main__":
    jax.config.update("jax_enable_x64", True)
    np.savez(sys.argv[2], **run(sys.argv[1], sys.argv[3].split(",")))
