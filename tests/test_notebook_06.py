"""Executes notebooks/06_inertia_vs_nonlocal.ipynb at its small size (GRANULAR_JAX_SMALL=1: h/d = 10, 40 at
1 deg/s, the four models at A = 0.48 and A = 0).

``python benchmarks/bench_continuum.py --nonlocal --only notebook`` times the same run.
"""

import pathlib

import nbformat
import pytest
from nbclient import NotebookClient

NB = pathlib.Path(__file__).resolve().parents[1] / "notebooks" / "06_inertia_vs_nonlocal.ipynb"


def run_notebook(path):
    """Execute the notebook in ``path`` (small size); returns its concatenated text output."""
    import os

    os.environ["GRANULAR_JAX_SMALL"] = "1"
    nb = nbformat.read(NB, as_version=4)
    NotebookClient(nb, timeout=900, kernel_name="python3", resources={"metadata": {"path": str(path)}}).execute()
    return "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []))


def check_output(text, path):
    """The notebook's printed numbers against closed forms: h_stop(20 deg) = pi A / (2 sqrt(tan 20 - mu_s)) d
    (1.898 d at A = 0.48); at h = 10 d, 1 deg/s, the local quasi-static hysteresis is eq 7 at u_t = 0.1 m/s
    minus arctan(mu_s), and the shares printed are the differences of the four hysteresis values."""
    import math
    import re

    import jax

    jax.config.update("jax_enable_x64", True)
    from granular_jax import Material, Rheology
    from granular_jax.rheology import theta_start_qs

    hs = float(re.search(r"h_stop\(20 deg\) = ([0-9.eE+-]+) d", text).group(1))
    assert hs == pytest.approx(0.5 * math.pi * 0.48 / math.sqrt(math.tan(math.radians(20.0)) - 0.274), rel=1e-9)
    vals = dict(re.findall(r"'(local_qs|local|nonlocal_qs|nonlocal)': (-?[0-9.]+)", text))
    H = {k: float(v) for k, v in vals.items()}
    assert set(H) == {"local_qs", "local", "nonlocal_qs", "nonlocal"}, text
    qs = math.degrees(float(theta_start_qs(10 * 0.75e-3, 0.1, Rheology(), Material()))) - math.degrees(math.atan(0.274))
    assert H["local_qs"] == pytest.approx(qs, abs=1e-3)  # printed to 3 decimals
    m = re.search(r"h = 10 d, 1 deg/s: inertia accounts for (-?[0-9.]+) deg, nonlocality for (-?[0-9.]+) deg, "
                  r"both together (-?[0-9.]+) deg", text)
    assert m, text
    for got, want in zip(m.groups(), (H["local"] - H["local_qs"], H["nonlocal_qs"] - H["local_qs"],
                                      H["nonlocal"] - H["local_qs"])):
        assert float(got) == pytest.approx(want, abs=6e-3)  # rounding of the printed values
    assert H["nonlocal_qs"] > H["local_qs"]  # a 10 d layer is within a few h_stop: nonlocality raises the gap
    assert (pathlib.Path(path) / "figures" / "inertia_vs_nonlocal.png").stat().st_size > 10000


def test_notebook_06_runs(tmp_path, monkeypatch):
    monkeypatch.setenv("GRANULAR_JAX_SMALL", "1")
    check_output(run_notebook(tmp_path), tmp_path)
