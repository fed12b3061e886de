"""Run a small sweep in a fresh process (used by test_sweep.py for multi-device runs).

usage: python sweep_worker.py OUT.json [COORDINATOR NUM_PROCESSES PROCESS_ID]
"""

import json
import sys

import jax

jax.config.update("jax_enable_x64", True)
if len(sys.argv) > 2:
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address=sys.argv[2], num_processes=int(sys.argv[3]),
                               process_id=int(sys.argv[4]))

from granular_jax.sweep import sweep  # noqa: E402

ds = sweep([10.0, 40.0, 150.0], [1.0, 10.0], progress=False)
out = dict(devices=len(jax.devices()), local_devices=len(jax.local_devices()), processes=jax.process_count(),
           theta_start=ds.theta_start.values.ravel().tolist(), theta_stop=ds.theta_stop.values.ravel().tolist())
if jax.process_index() == 0:
    with open(sys.argv[1], "w") as f:
        json.dump(out, f)
