"""Executes notebooks/04_debias.ipynb at its small size (GRANULAR_JAX_SMALL=1).

nbformat / nbclient are imported plainly, as in the other notebook tests: without the test extra
this file fails to collect instead of skipping.
"""

import pathlib

import nbformat
from nbclient import NotebookClient

NB = pathlib.Path(__file__).resolve().parents[1] / "notebooks" / "04_debias.ipynb"


def test_notebook_04_runs(tmp_path, monkeypatch):
    monkeypatch.setenv("GRANULAR_JAX_SMALL", "1")
    nb = nbformat.read(NB, as_version=4)
    NotebookClient(nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}).execute()
    text = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []))
    assert "mu_s = 0.3" in text and "inertia-free angle" in text
    assert (tmp_path / "figures" / "04_debias.png").exists()
