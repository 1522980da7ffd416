"""Compute a test's arrays in a fresh Python interpreter.

In a pytest worker that had compiled much of the suite before, jaxlib 0.10.2's CPU backend
segfaulted on the worker's main thread (faulthandler: ``backend_compile_and_load``)
compiling lemur4's straight line (an 18 MB executable; three clean-clone suites) and, in
the last seven clean-clone suites in a row (to 2026-12-24), ``tests/test_direct.py``'s
direct transcription; once it segfaulted writing planar2's straight line to the persistent
cache (``compilation_cache.put_executable_and_time``).  Never in a fresh process (1 MiB and
4 MiB main-thread stacks included).  The worker survived each time only because xdist
started another and ran the file again.  A crash in the child fails the test that asked
with the child's output instead.  The child sets up as the entry points do, without the
suite's cache (no ``JAX_*`` variables)."""

import json
import os
import subprocess
import sys

import numpy as np

CHILD = """
import importlib, json, sys
from ffjax.cli import large_thread_stacks, serial_lapack
large_thread_stacks(); serial_lapack()
import jax
jax.config.update("jax_enable_x64", True)
import numpy as np
sys.path.insert(0, sys.argv[1])
function = getattr(importlib.import_module(sys.argv[2]), sys.argv[3])
np.savez(sys.argv[4], **function(*json.loads(sys.argv[5])))
"""


def arrays_in_child(module: str, function: str, args: list, tmp_path, timeout: float = 900) -> dict:
    """``module.function(*args)`` (a module of ``tests/``, JSON arguments) run in a fresh
    interpreter; it returns a dict of arrays, which come back as numpy arrays."""
    out = tmp_path / f"{function}.npz"
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_")}
    proc = subprocess.run([sys.executable, "-c", CHILD, os.path.dirname(__file__), module, function, str(out),
                           json.dumps(args)], capture_output=True, text=True, timeout=timeout, env=env)
    assert proc.returncode == 0, f"child exited with {proc.returncode}:\n{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}"
    with np.load(out) as saved:
        return dict(saved)
