"""The notebooks run top to bottom (as scripts, quick sizes); their own asserts check them."""

import os
import pathlib
import runpy
import subprocess
import sys

import matplotlib
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("[0-9][0-9]_*.py"))
# Each notebook runs on the pytest-xdist worker of the test file that compiles the same
# programs (same solver options, pair and batch size): 01's quick study is test_study.py's
# (chunks of 2, 100 steps, fast path only), 02's costs are test_costs.py's, 03's free-time
# solve and scan are test_free_time.py's; 04 (a study, then a multi-start) is on 01's
# worker: in test_solver.py's group it ran before that file (collection order) and
# compiled its batch-4 stages and the study programs again (616 s instead of 137 s).
GROUPS = {"01": "study", "02": "costs", "03": "free_time", "04": "study"}
# 02-04 run in the worker's own interpreter (``runpy``, as ``__main__``), so the programs
# that file compiled are found in memory, not traced and lowered again for a cache lookup:
# 02 after test_costs.py's three solves took 37 s in one process, 121 s as a subprocess
# reading the worker's persistent cache (every program a hit), 358 s in the suite
# (2-core CPU, 2026-12-21).  01 keeps its own process: it compiles lemur4's straight line,
# which has crashed a worker (tests/test_reference.py runs it in child processes too),
# and it checks that a fresh interpreter needs nothing the suite set up (float64 on, the
# thread stacks, one OpenBLAS thread).
IN_PROCESS = {"02", "03", "04"}


def test_all_four_notebooks_exist():
    assert [p.stem[:2] for p in NOTEBOOKS] == ["01", "02", "03", "04"]


def _quick_env(tmp_path) -> dict:
    """The notebooks' quick sizes, their figures written to ``tmp_path``."""
    return {"FFJAX_NOTEBOOK_QUICK": "1", "FFJAX_NOTEBOOK_OUT": str(tmp_path)}


def _run_in_this_process(path, tmp_path, monkeypatch, request):
    import matplotlib.pyplot as plt

    # Programs the test files did not compile stay in memory: a cache write here aborted a
    # worker (notebook 03, 2026-12-21); nothing else reads them.
    request.getfixturevalue("no_cache_writes_in_this_test")
    for name, value in _quick_env(tmp_path).items():
        monkeypatch.setenv(name, value)
    monkeypatch.chdir(tmp_path)
    matplotlib.use("Agg")
    try:
        runpy.run_path(str(path), run_name="__main__")
    finally:
        plt.close("all")


def _run_in_a_subprocess(path, tmp_path):
    env = dict(os.environ, **_quick_env(tmp_path), MPLBACKEND="Agg",
               PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.run([sys.executable, str(path)], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=1800)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]


@pytest.mark.parametrize("path", [pytest.param(p, id=p.stem, marks=pytest.mark.xdist_group(GROUPS.get(p.stem[:2], "notebooks")))
                                  for p in NOTEBOOKS])
def test_notebook_runs(path, tmp_path, monkeypatch, request):
    if path.stem[:2] in IN_PROCESS:
        _run_in_this_process(path, tmp_path, monkeypatch, request)
    else:
        _run_in_a_subprocess(path, tmp_path)
    assert list(tmp_path.glob("*.png")), "the notebook saved no figure"
