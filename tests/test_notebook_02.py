"""Executes notebooks/02_dem_chute.ipynb at its smallest size (GRANULAR_JAX_SMALL=1)."""

import pathlib

import nbformat
from nbclient import NotebookClient

NB = pathlib.Path(__file__).resolve().parents[1] / "notebooks" / "02_dem_chute.ipynb"


def test_notebook_02_runs_small(monkeypatch):
    monkeypatch.setenv("GRANULAR_JAX_SMALL", "1")
    nb = nbformat.read(NB, as_version=4)
    NotebookClient(nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(NB.parent)}}).execute()
    outs = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []))
    assert "theta_start" in outs and "Bagnold fit" in outs
