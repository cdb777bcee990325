"""Every notebook in notebooks/ runs top to bottom (its asserts are checks)."""

from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOKS = sorted((Path(__file__).resolve().parent.parent / "notebooks").glob("*.ipynb"))


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_executes(path):
    nb = nbformat.read(path, as_version=4)
    NotebookClient(nb, timeout=300, kernel_name="python3",
                   resources={"metadata": {"path": str(path.parent)}}).execute()


def test_each_layer_has_its_notebook():
    assert {"planner_cbf.ipynb", "srb_model.ipynb", "a1_full_order.ipynb", "estimator.ipynb",
            "robots.ipynb", "formations.ipynb"} <= {p.name for p in NOTEBOOKS}
