"""Every notebook of notebooks/ runs top to bottom in smoke mode and shows at least one figure.

The notebooks are kept as jupytext "percent" scripts; each is converted with jupytext and executed
by nbclient in a fresh IPython kernel with ``BIOIMP_SMOKE=1`` (every size shrunk) and
``BIOIMP_NOTEBOOK_OUT`` set to a temporary directory. The kernel is the interpreter running the
tests (a kernel spec written for ``sys.executable``), so it sees this environment's packages
whatever kernel specs the machine or the user has installed.
"""

import json
import os
import pathlib
import sys
import time

import jupytext
import nbclient
import pytest
from jupyter_client.kernelspec import KernelSpecManager
from jupyter_client.manager import AsyncKernelManager

NOTEBOOKS_DIR = pathlib.Path(__file__).resolve().parent.parent / "notebooks"
NOTEBOOKS = sorted(NOTEBOOKS_DIR.glob("[0-9]*.py"))
CELL_TIMEOUT_S = 600  # generous: a smoke notebook takes well under a minute


def _kernel_manager(kernels_dir: pathlib.Path) -> AsyncKernelManager:
    """A kernel manager whose ``python3`` kernel runs ``sys.executable``."""
    spec_dir = kernels_dir / "python3"
    spec_dir.mkdir(parents=True, exist_ok=True)
    spec = {
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "Python 3 (tests)",
        "language": "python",
    }
    (spec_dir / "kernel.json").write_text(json.dumps(spec))
    specs = KernelSpecManager(kernel_dirs=[str(kernels_dir)])
    km = AsyncKernelManager(kernel_name="python3", kernel_spec_manager=specs)
    assert km.kernel_spec.argv[0] == sys.executable
    return km


def _has_figure(nb) -> bool:
    return any(
        "image/png" in out.get("data", {})
        for cell in nb.cells
        if cell.cell_type == "code"
        for out in cell.get("outputs", [])
    )


def test_notebooks_are_found():
    assert [p.name for p in NOTEBOOKS] == [
        "01_quickstart.py",
        "02_sweep.py",
        "03_sensitivity.py",
        "04_fitting.py",
        "05_robustness.py",
    ]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_runs_in_smoke_mode(path, tmp_path):
    nb = jupytext.read(path)
    out = tmp_path / "out"
    env = {
        **os.environ,
        "BIOIMP_SMOKE": "1",
        "BIOIMP_NOTEBOOK_OUT": str(out),
        "MPLBACKEND": "module://matplotlib_inline.backend_inline",  # as Jupyter shows them
    }
    client = nbclient.NotebookClient(
        nb,
        km=_kernel_manager(tmp_path / "kernels"),
        kernel_name="python3",
        timeout=CELL_TIMEOUT_S,
        resources={"metadata": {"path": str(NOTEBOOKS_DIR)}},  # cwd, as in Jupyter
    )
    t0 = time.perf_counter()
    client.execute(env=env, cleanup_kc=True)  # a failing cell raises CellExecutionError
    print(f"{path.name}: {time.perf_counter() - t0:.1f} s in smoke mode")
    assert _has_figure(nb), f"{path.name} showed no figure (no image/png output)"
    # everything the notebook wrote is under BIOIMP_NOTEBOOK_OUT
    assert out.is_dir() and any(out.iterdir())
