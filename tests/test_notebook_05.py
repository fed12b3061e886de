"""Executes notebooks/05_erosion.ipynb at its small size (GRANULAR_JAX_SMALL=1).

Its two compiled open-chute batches take about two minutes on one core;
``python benchmarks/bench_erosion.py --only notebook`` times the same run.
"""

import pathlib

import nbformat
from nbclient import NotebookClient

NB = pathlib.Path(__file__).resolve().parents[1] / "notebooks" / "05_erosion.ipynb"


def run_notebook(path):
    """Execute the notebook in ``path`` (small size); returns its concatenated text output."""
    import os

    os.environ["GRANULAR_JAX_SMALL"] = "1"
    nb = nbformat.read(NB, as_version=4)
    NotebookClient(nb, timeout=900, kernel_name="python3", resources={"metadata": {"path": str(path)}}).execute()
    return "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []))


def test_notebook_05_runs(tmp_path, monkeypatch):
    monkeypatch.setenv("GRANULAR_JAX_SMALL", "1")
    text = run_notebook(tmp_path)
    assert "thresholds alone" in text and "theta_start = " in text
    assert (tmp_path / "figures" / "05_figure6.png").exists()
    assert (tmp_path / "figures" / "05_history.png").exists()
