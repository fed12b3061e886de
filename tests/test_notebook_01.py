"""Executes notebooks/01_continuum_start_stop.ipynb on a reduced grid (GRANULAR_JAX_SMALL=1)."""

import pathlib

import nbformat
from nbclient import NotebookClient

NB = pathlib.Path(__file__).resolve().parents[1] / "notebooks" / "01_continuum_start_stop.ipynb"


def test_notebook_01_runs_small(monkeypatch, tmp_path):
    monkeypatch.setenv("GRANULAR_JAX_SMALL", "1")
    nb = nbformat.read(NB, as_version=4)
    NotebookClient(nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}).execute()
    outs = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []))
    assert "free plug 18.680 deg, model at 150 d 18.67" in outs
    assert (tmp_path / "figures" / "figure3.png").exists()
