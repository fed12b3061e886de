"""Regenerate the small synthetic tables in tests/data from the package's own models
(:func:`granular_jax.synthetic.write_test_tables`):

    python tests/data/make_synthetic.py

runs.csv / local.csv: eq 6 and mu = mu_s + beta I at mu_s = 0.274, beta = 0.93 (noiseless);
angles.csv: continuum start/stop angles at mu_s = 0.3, beta = 0.8, n_cells = 32
(h = 10, 40, 120 d; 1 and 10 deg/s; u_t = 0.1 m/s; arrest).
"""

import os

import jax

from granular_jax.synthetic import write_test_tables

if __name__ == "__main__":
    jax.config.update("jax_enable_x64", True)
    write_test_tables(os.path.dirname(os.path.abspath(__file__)))
