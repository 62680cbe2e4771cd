"""The notebooks of examples/notebooks/ run top to bottom at their CI size, and are stored without outputs.

Each runs in a fresh Jupyter kernel (nbclient, the kernel of this interpreter) in a copy of examples/, so what
it writes (its runs/ folder) stays out of the checkout. The notebooks check their own figures (assert
statements against closed forms and against the library's other roads to the same number); a failing one is a
cell error here. Their run times are measured by this test (printed with -s) and listed in docs/testing.md.
"""
import os
import shutil
import time

import nbformat
import pytest
from nbclient import NotebookClient

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
NOTEBOOKS = sorted(f for f in os.listdir(os.path.join(ROOT, "examples", "notebooks")) if f.endswith(".ipynb"))


def read(name):
    return nbformat.read(os.path.join(ROOT, "examples", "notebooks", name), as_version=4)


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_stored_without_outputs_and_at_the_ci_size(name):
    nb = read(name)
    nbformat.validate(nb)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code, f"{name}: no code cell"
    for c in code:
        assert not c.outputs and c.execution_count is None, f"{name}: outputs are stored (strip them before committing)"
    # the one switch between the CI size and the real size, first of all code
    assert code[0].source.strip().startswith('SIZE = "ci"'), f"{name}: its first code cell must be SIZE = \"ci\""


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_runs_at_the_ci_size(name, tmp_path):
    shutil.copytree(os.path.join(ROOT, "examples"), tmp_path / "examples", ignore=shutil.ignore_patterns("runs"))
    folder = tmp_path / "examples" / "notebooks"
    nb = nbformat.read(str(folder / name), as_version=4)
    t0 = time.perf_counter()
    # the kernel inherits this process's environment: the session's compilation cache (tests/conftest.py)
    try:
        NotebookClient(nb, timeout=900, kernel_name="python3", resources={"metadata": {"path": str(folder)}}).execute()
    finally:
        nbformat.write(nb, str(tmp_path / name))  # the executed notebook, outputs and all, to read after a failure
    print(f"{name}: {time.perf_counter() - t0:.1f} s")
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "error"]
    assert not errors
    # every figure was drawn (a notebook that shows nothing has failed at what it is for)
    images = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if "image/png" in o.get("data", {})]
    assert images, f"{name}: no figure"
