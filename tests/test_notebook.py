"""The calibration notebook executes top to bottom (quick settings) and its assertions hold."""
import os
import pathlib

import nbformat
import pytest
from nbclient import NotebookClient

NB = pathlib.Path(__file__).parents[1] / "notebooks" / "calibrate_gc.ipynb"


def test_calibration_notebook_runs(tmp_path, monkeypatch):
    monkeypatch.setenv("JSPH_NOTEBOOK_QUICK", "1")
    monkeypatch.setenv("JAX_PLATFORMS", "cpu")
    nb = nbformat.read(NB, as_version=4)
    client = NotebookClient(nb, timeout=900, kernel_name="python3",
                            resources={"metadata": {"path": str(tmp_path)}})
    client.execute()
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
              if o.get("output_type") == "error"]
    assert not errors
