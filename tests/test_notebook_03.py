"""Executes notebooks/03_calibration.ipynb at its smallest size (GRANULAR_JAX_SMALL=1): the shipped
DEM flow-curve table -> calibrate (local, steady) -> continuum -> comparison with DEM angles."""

import pathlib

import nbformat
from nbclient import NotebookClient

ROOT = pathlib.Path(__file__).resolve().parents[1]
NB = ROOT / "notebooks" / "03_calibration.ipynb"


def test_notebook_03_runs_small(monkeypatch, tmp_path):
    monkeypatch.setenv("GRANULAR_JAX_SMALL", "1")
    monkeypatch.setenv("GRANULAR_JAX_REPO", str(ROOT))
    nb = nbformat.read(NB, as_version=4)
    NotebookClient(nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}).execute()
    outs = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []))
    assert "12 runs" in outs and "local: mu_s = " in outs and "steady: mu_s = " in outs
    assert "theta_start h = 8 d" in outs and "theta_stop h = 12 d" in outs
    assert (tmp_path / "results03" / "compare" / "compare.png").exists()
    assert (tmp_path / "results03" / "cal_local" / "calibration.png").exists()
