"""A benchmark variant in a process of its own (its own compilation): the script again with
``--worker``, its results read back from the files it wrote."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))


def run_worker(script: str, args: list[str], out: str) -> tuple[dict, dict]:
    """Run ``python script --worker *args --out out`` with the repository on its path; returns
    the JSON it wrote to ``out.json`` and the arrays of ``out.npz`` (empty where it wrote none)."""
    cmd = [sys.executable, os.path.abspath(script), "--worker", *args, "--out", out]
    subprocess.run(cmd, check=True, env=dict(os.environ, PYTHONPATH=os.path.dirname(HERE)))
    with open(out + ".json") as fh:
        info = json.load(fh)
    arrays = {}
    if os.path.exists(out + ".npz"):
        with np.load(out + ".npz") as data:
            arrays = {k: data[k] for k in data.files}
    return info, arrays


def save_worker(out: str, arrays: dict, **info) -> None:
    """In the worker: ``arrays`` to ``out.npz`` and ``info`` with the device it ran on to
    ``out.json``, as :func:`run_worker` reads them back."""
    import jax

    np.savez(out, **{k: np.asarray(v) for k, v in arrays.items()})
    with open(out + ".json", "w") as fh:
        json.dump(dict(info, backend=jax.default_backend(), device=str(jax.devices()[0].device_kind),
                       devices=len(jax.devices()), jax=jax.__version__), fh)
