import contextlib
import os

import pytest

from ffjax.cli import large_thread_stacks, serial_lapack

# One OpenBLAS thread per process (before jax loads scipy's OpenBLAS): the two workers keep
# both cores busy, and OpenBLAS's busy-waiting threads then slowed the SQP's decompositions 9x.
serial_lapack()
# The thread stacks the entry points give (before XLA starts its threads): the suite runs
# the library as the command line and the notebooks configure it.
large_thread_stacks()

import jax  # noqa: E402

# Entry points enable float64; the library never does at import.
jax.config.update("jax_enable_x64", True)

# The persistent compilation cache is for the subprocesses (the command line, a study's
# processes, notebook 01): one folder per pytest-xdist worker, named to them through the
# environment, so the runs of one test file read what the first compiled.  jax's cache
# writes an entry in place (no lock unless a size limit is set), so a second process reading
# that entry mid-write would deserialize a partial executable; the worker waits on its
# subprocesses, so no two processes ever share a folder at the same time.
CACHE_DIR = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".jax_cache",
                                         os.environ.get("PYTEST_XDIST_WORKER", "main")))
os.environ["JAX_COMPILATION_CACHE_DIR"] = CACHE_DIR
os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "1"
# The workers themselves use none (``FFJAX_SUITE_WORKER_CACHE=1`` turns it on, for warm
# reruns on a developer's machine): jax 0.10.2's CPU runtime has segfaulted inside its cache
# writes, and once in a read, in seven clean-clone runs (tests/run_suite.sh reran those tests),
# and in a clean clone a worker's cache saved 477 s of compilation in all (2026-12-22,
# commit 9cbbfe2), 432 s of it programs that two tests compiled again and again (the
# re-integration of test_direct.py, now one compiled function; free_time's scan at other
# times of motion, now traced; both found in memory since).
if os.environ.get("FFJAX_SUITE_WORKER_CACHE") == "1":
    jax.config.update("jax_compilation_cache_dir", CACHE_DIR)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
else:
    jax.config.update("jax_enable_compilation_cache", False)


@contextlib.contextmanager
def persistent_cache_writes_off():
    """Compile in memory only inside the block (it matters where the workers use the cache,
    ``FFJAX_SUITE_WORKER_CACHE=1``).  jax 0.10.2 (CPU) has aborted or segfaulted
    inside its persistent-cache write (``compilation_cache.put_executable_and_time``) in
    long-lived workers: twice for the collocation stage's executables, once (2026-12-21,
    a clean clone) for notebook 03's homotopy run in the worker's interpreter.  (The
    straight lines of ``tests/test_reference.py``, whose compilation (lemur4) or cache
    write (planar2, once) segfaulted in workers, are compiled in child processes.)"""
    previous = jax.config.jax_persistent_cache_min_compile_time_secs
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1e9)  # checked at every write
    try:
        yield
    finally:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", previous)


@pytest.fixture(scope="module")
def no_persistent_cache_writes():
    """No cache writes while a module's tests run: no subprocess reads the programs of the
    files that compile the largest ones (``persistent_cache_writes_off``)."""
    with persistent_cache_writes_off():
        yield


@pytest.fixture
def no_cache_writes_in_this_test():
    """``persistent_cache_writes_off`` for one test."""
    with persistent_cache_writes_off():
        yield


# Absolute at import: tests change the working directory (the notebooks run in theirs), and
# a relative path then failed the hook, an INTERNALERROR that ended the session (CI, 2026-12-21).
SUITE_PASSED = os.path.abspath(os.environ["FFJAX_SUITE_PASSED"]) if os.environ.get("FFJAX_SUITE_PASSED") else None


def pytest_runtest_logreport(report):
    """Where ``tests/run_suite.sh`` asks (``FFJAX_SUITE_PASSED``), each test that passed or
    was skipped, one node id a line: after a run cut short the script runs every other test
    again (an xdist session can end at a crash without running the rest)."""
    if SUITE_PASSED and ((report.when == "call" and report.passed) or report.skipped):
        with open(SUITE_PASSED, "a") as fh:
            fh.write(report.nodeid + "\n")
