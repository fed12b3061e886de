"""The Fig. 4 campaign's packings: the settled layers (8 deg, at rest) of the Fig. 3 campaign's
``settle`` stage, h = 10, 20, 30, 40 d, 4 packings each (L_x = 40 d, stiffness / 100, float32),
written one packing per file in the package's packing format (``granular_jax.dem.io.save_state``),
so that ``granular-jax dem run`` starts its 1 deg/s start ramps from the very layers whose
0.1 m/s start angles are in ``studies/dem_fig3/angles.csv``.

    PYTHONPATH=FROZEN python studies/dem_fig4/packings_from_fig3.py STATE_DIR studies/dem_fig4/packings

STATE_DIR holds the Fig. 3 campaign's stage files ``h{h}_100_float32_settle.pkl`` (commit a9ffd98,
``docs/dem_fig3/state``); run once, with that commit's code on PYTHONPATH.
"""

import os
import sys

import jax

jax.config.update("jax_enable_x64", False)


def main(state_dir, out):
    import importlib.util
    import pickle  # the Fig. 3 campaign's own stage files, read once (this package writes no pickles)

    spec = importlib.util.spec_from_file_location("_stages", os.path.join(os.environ["PYTHONPATH"], "benchmarks",
                                                                         "_stages.py"))
    stages = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(stages)
    restore = stages.restore

    from granular_jax.dem.io import packing_meta, save_state
    from granular_jax.dem.runs import member
    from granular_jax.params import Contact, Material

    os.makedirs(out, exist_ok=True)
    for h in (10, 20, 30, 40):
        with open(os.path.join(state_dir, f"h{h}_100_float32_settle.pkl"), "rb") as f:
            snap, info = pickle.load(f)
        sim = restore(snap)
        for k in range(sim.state.pos.shape[0]):
            m = member(sim, k)
            meta = packing_meta(dict(h_over_d=float(h), lx_over_d=40.0, seed=1000 * k, n_mobile=int(m.chute.n_mobile),
                                     source=f"studies/dem_fig3 settle stage (commit a9ffd98), packing {k}",
                                     rest_deg=8.0), Material(), Contact(), 100.0, 0.1)
            path = os.path.join(out, f"h{h}_p{k}.npz")
            save_state(path, m, meta, kind="packing")
            print(f"wrote {path}: {int(m.chute.n_mobile)} grains")


if __name__ == "__main__":
    main(*sys.argv[1:3])
