"""The notebooks run top to bottom (as scripts, quick sizes); their own asserts check them."""

import os
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("[0-9][0-9]_*.py"))
# Each notebook runs on the pytest-xdist worker of the test file that compiles the same
# programs (same solver options, pair and batch size), so its subprocess finds them in that
# worker's persistent cache (conftest) instead of compiling them again: 01's quick study is
# test_study.py's (chunks of 2, 100 steps, fast path only), 02's costs are test_costs.py's,
# 03's free-time solve and scan are test_free_time.py's; 04 (a study, then a multi-start)
# is on 01's worker: in test_solver.py's group it ran before that file (collection order)
# and compiled its batch-4 stages and the study programs again (616 s instead of 137 s).
GROUPS = {"01": "study", "02": "costs", "03": "free_time", "04": "study"}


def test_all_four_notebooks_exist():
    assert [p.stem[:2] for p in NOTEBOOKS] == ["01", "02", "03", "04"]


@pytest.mark.parametrize("path", [pytest.param(p, id=p.stem, marks=pytest.mark.xdist_group(GROUPS.get(p.stem[:2], "notebooks")))
                                  for p in NOTEBOOKS])
def test_notebook_runs(path, tmp_path):
    env = dict(os.environ, FFJAX_NOTEBOOK_QUICK="1", FFJAX_NOTEBOOK_OUT=str(tmp_path), MPLBACKEND="Agg",
               PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.run([sys.executable, str(path)], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=1800)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert list(tmp_path.glob("*.png")), "the notebook saved no figure"
