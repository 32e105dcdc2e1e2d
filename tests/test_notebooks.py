"""Every notebook runs top to bottom (small settings) and is stored without outputs."""

import os
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))
#: Notebooks whose kernel keeps XLA's backend optimisation (tests/conftest.py turns it off for the
#: rest): they compute more than they compile. 06 at level 0 took 37.8 s, 21.6 s at the default
#: (2026-12-21, 2 cores, empty compile caches); 01-05 were as fast or faster at level 0.
OPTIMISED = {"06-time-and-calibration"}


def test_the_notebooks_exist():
    assert [p.stem for p in NOTEBOOKS] == ["01-quickstart", "02-features", "03-priors-and-pooling",
                                          "04-uncertainty-on-held-out-subjects", "05-your-own-recordings",
                                          "06-time-and-calibration"]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_runs_and_is_stored_clean(path, monkeypatch):
    nb = nbformat.read(path, as_version=4)
    for cell in nb.cells:
        if cell.cell_type == "code":
            assert not cell.outputs and cell.execution_count is None, f"{path.name} is stored with outputs"
    ours = os.environ.get("GRASP_HBM_TEST_XLA_ADDED", "").split(",")
    if path.stem in OPTIMISED and "xla_backend_optimization_level" in ours:   # a caller's level wins
        flags = [f for f in os.environ.get("XLA_FLAGS", "").split() if "xla_backend_optimization_level" not in f]
        monkeypatch.setenv("XLA_FLAGS", " ".join(flags))    # the kernel inherits this process's environment
    NotebookClient(nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(path.parent)}}).execute()
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "error"]
    assert not errors
