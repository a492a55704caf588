"""The notebooks execute (at reduced size, GCJAX_QUICK=1) so they cannot rot."""

from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOKS = sorted((Path(__file__).parent.parent / "notebooks").glob("*.ipynb"))
# what each notebook must print when it ran through (its own checks are asserts in its cells)
EXPECTED = {"gradient_studies": "relative difference", "after_a_run": "VTU files; point data",
            "design_walkthrough": "verified: the optimised hard layout steers"}


@pytest.mark.slow  # ~75 s of compiles: in the slow run (the README's separate command)
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_executes(path, monkeypatch):
    monkeypatch.setenv("GCJAX_QUICK", "1")
    notebook = nbformat.read(path, as_version=4)
    NotebookClient(notebook, timeout=900, kernel_name="python3", resources={"metadata": {"path": str(path.parent)}}
                   ).execute()
    outputs = [o for cell in notebook.cells if cell.cell_type == "code" for o in cell.get("outputs", [])]
    assert not [o for o in outputs if o.get("output_type") == "error"]
    assert any(EXPECTED[path.stem] in o.get("text", "") for o in outputs)
    assert any("image/png" in o.get("data", {}) for o in outputs)  # figures inline
