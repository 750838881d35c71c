"""The notebooks execute top to bottom at reduced size (JSPH_NOTEBOOK_QUICK=1) and their
assertions hold."""
import pathlib

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOKS = pathlib.Path(__file__).parents[1] / "notebooks"


def _execute(name, tmp_path, monkeypatch):
    monkeypatch.setenv("JSPH_NOTEBOOK_QUICK", "1")
    monkeypatch.setenv("JAX_PLATFORMS", "cpu")
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    client = NotebookClient(nb, timeout=900, kernel_name="python3",
                            resources={"metadata": {"path": str(tmp_path)}})
    client.execute()
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
              if o.get("output_type") == "error"]
    assert not errors


def test_calibration_notebook_runs(tmp_path, monkeypatch):
    _execute("calibrate_gc.ipynb", tmp_path, monkeypatch)


def test_cylinder_size_effect_notebook_runs(tmp_path, monkeypatch):
    _execute("cylinder_size_effect.ipynb", tmp_path, monkeypatch)


def test_sphere_table3_notebook_runs(tmp_path, monkeypatch):
    _execute("sphere_table3.ipynb", tmp_path, monkeypatch)


def test_sticking_window_notebook_runs(tmp_path, monkeypatch):
    _execute("sticking_window.ipynb", tmp_path, monkeypatch)


def test_notebooks_open_with_what_they_show_and_how_long():
    for path in sorted(NOTEBOOKS.glob("*.ipynb")):
        first = nbformat.read(path, as_version=4).cells[0]
        assert first.cell_type == "markdown", path.name
        assert "How long it takes" in first.source or "how long" in first.source.lower(), path.name
