"""The command-line contract (spec §5) and the study's input handling."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from ffjax.study import random_pairs, read_pairs
from ffjax.system import planar2


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "ffjax.cli", *args], capture_output=True, text=True, timeout=600)


def test_reference_json_contract():
    out = run_cli("reference", "--system", "planar2", "--start", "0.5", "0.3", "--goal", "0.8", "0.6", "--time", "4", "--json")
    assert out.returncode == 0, out.stderr
    d = json.loads(out.stdout)
    assert d["reference"] == "ok"
    assert d["cost_straight"] > 0 and d["peak_torque"] > 0
    assert d["final_position_error"] < 1e-9 and d["final_velocity_error"] < 1e-9


def test_cli_reports_bad_input_clearly():
    out = run_cli("reference", "--system", "planar2", "--start", "3", "0", "--goal", "0.8", "0.6", "--json")
    assert out.returncode == 2
    assert "start point [3.0, 0.0] is unreachable" in out.stderr
    out = run_cli("solve", "--system", "nope", "--start", "0.5", "0.3", "--goal", "0.8", "0.6", "--json")
    assert out.returncode == 2 and "unknown system 'nope'" in out.stderr
    pair = ("--system", "planar2", "--start", "0.5", "0.3", "--goal", "0.8", "0.6")
    out = run_cli("solve", *pair, "--time", "free", "--json")
    assert out.returncode == 2 and "--time free needs --time-weight" in out.stderr
    out = run_cli("solve", *pair, "--time", "4", "--time-weight", "0.01", "--json")
    assert out.returncode == 2 and "--time-weight goes with --time free" in out.stderr
    out = run_cli("solve", *pair, "--time", "4", "--goal-time", "3", "--json")
    assert out.returncode == 2 and "--goal-time goes with --time free" in out.stderr
    out = run_cli("solve", *pair, "--time", "free", "--time-weight", "0.01", "--goal-time", "3", "--json")
    assert out.returncode == 2 and "--goal-time goes with --goal-velocity" in out.stderr
    out = run_cli("solve", *pair, "--time", "free", "--time-weight", "0.01", "--goal-velocity", "0.1", "--json")
    assert out.returncode == 2 and "goal_velocity must have shape (2,)" in out.stderr
    out = run_cli("solve", *pair, "--cost", "nope", "--json")
    assert out.returncode == 2 and "invalid choice: 'nope'" in out.stderr
    out = run_cli("solve", *pair, "--shooting", "rk8", "--shooting-steps", "0", "--json")
    assert out.returncode == 2 and "shooting_steps must be an integer >= 1" in out.stderr
    out = run_cli("solve", *pair, "--shooting", "rk5", "--json")
    assert out.returncode == 2 and "invalid choice: 'rk5'" in out.stderr


def test_random_pairs_lie_in_the_paper_rectangle_and_are_seeded():
    a = random_pairs("planar2", 50, 0)
    assert a.shape == (50, 4)
    assert np.all(a[:, [0, 2]] >= 0.4) and np.all(a[:, [0, 2]] <= 1.0)
    assert np.all(a[:, [1, 3]] >= 0.2) and np.all(a[:, [1, 3]] <= 0.8)
    np.testing.assert_array_equal(a, random_pairs("planar2", 50, 0))


def test_pairs_file_errors(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("start_x,start_y,goal_x,goal_y\n0.5,0.3,0.8,0.6\n0.5,abc,0.8,0.6\n")
    with pytest.raises(ValueError, match=r"bad.csv, line 3: malformed row"):
        read_pairs(str(bad), planar2())
    hdr = tmp_path / "hdr.csv"
    hdr.write_text("sx,sy,gx,gy\n0.5,0.3,0.8,0.6\n")
    with pytest.raises(ValueError, match="header must contain start_x,start_y,goal_x,goal_y"):
        read_pairs(str(hdr), planar2())
    good = tmp_path / "good.csv"
    good.write_text("start_x,start_y,goal_x,goal_y\n0.5,0.3,0.8,0.6\n3.0,0.3,0.8,0.6\n")
    np.testing.assert_array_equal(read_pairs(str(good), planar2()), [[0.5, 0.3, 0.8, 0.6], [3.0, 0.3, 0.8, 0.6]])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's pthread_setattr_default_np")
def test_entry_point_gives_new_threads_large_stacks():
    """The CLI enlarges the default thread stack before XLA starts its compile threads (an
    8 MiB stack overflowed compiling the lemur4 collocation stage): a thread started after
    it reports the new size through ``pthread_getattr_np``."""
    import ctypes
    import threading

    from ffjax.cli import THREAD_STACK_BYTES, large_thread_stacks

    libc = ctypes.CDLL(None)
    libc.pthread_self.restype = ctypes.c_ulong
    libc.pthread_getattr_np.argtypes = [ctypes.c_ulong, ctypes.c_void_p]
    sizes = []

    def own_stack():
        attr, size = ctypes.create_string_buffer(256), ctypes.c_size_t()
        assert libc.pthread_getattr_np(libc.pthread_self(), attr) == 0
        libc.pthread_attr_getstacksize(attr, ctypes.byref(size))
        libc.pthread_attr_destroy(attr)
        sizes.append(size.value)

    def new_thread_stack():
        t = threading.Thread(target=own_stack)
        t.start()
        t.join()
        return sizes.pop()

    # conftest already called it: set a small default first, so the size seen is this call's
    assert large_thread_stacks(1 << 20)
    assert new_thread_stack() < 2 << 20
    assert large_thread_stacks()
    assert new_thread_stack() >= THREAD_STACK_BYTES


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/self/maps")
def test_entry_point_runs_jax_decompositions_on_one_openblas_thread():
    """In a fresh process (no ``OPENBLAS_NUM_THREADS``), the CLI's set-up makes every
    OpenBLAS single-threaded: numpy's, loaded before it, and scipy's, which jax's CPU
    decompositions load after it (its busy-waiting threads slowed the collocation SQP 9x
    on a busy 2-core machine).  Without the set-up both report 2 threads on the 2-core
    machine."""
    script = (
        "import ctypes, os\n"
        "from ffjax.cli import serial_lapack\n"
        "assert serial_lapack()\n"
        "import jax, jax.numpy as jnp\n"
        "jnp.linalg.eigvalsh(jnp.eye(4)).block_until_ready()\n"
        "libs = {line.split()[-1] for line in open('/proc/self/maps') if 'scipy_openblas' in line.split()[-1]}\n"
        "counts = []\n"
        "for path in libs:\n"
        "    lib = ctypes.CDLL(path)\n"
        "    for name in ('scipy_openblas_get_num_threads', 'scipy_openblas_get_num_threads64_'):\n"
        "        if hasattr(lib, name):\n"
        "            counts.append(getattr(lib, name)())\n"
        "print(sorted(counts))\n")
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    out = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    counts = eval(out.stdout.strip().splitlines()[-1])
    assert counts and all(c == 1 for c in counts), counts


@pytest.mark.parametrize("flags", [None, "--xla_force_host_platform_device_count=1"])
def test_entry_point_makes_one_cpu_device_per_core(flags):
    """In a fresh process the CLI's set-up gives jax one CPU device per available core (a
    study's chunk is split over them); an ``XLA_FLAGS`` that sets the count is kept."""
    script = (
        "import os\n"
        "from ffjax.cli import cpu_devices\n"
        "set_it = cpu_devices()\n"
        "import jax\n"
        "print(set_it, len(jax.local_devices()), len(os.sched_getaffinity(0)))\n")
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    if flags:
        env["XLA_FLAGS"] = flags
    env["JAX_PLATFORMS"] = "cpu"
    out = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    set_it, devices, cores = out.stdout.split()
    if flags:
        assert (set_it, devices) == ("False", "1")
    else:
        assert set_it == str(int(cores) > 1) and int(devices) == int(cores)


def test_verbose_logs_the_solver_stages_on_stderr(capsys):
    import logging

    from ffjax.cli import log_stages, main

    for command in ("solve", "study", "plot"):
        with pytest.raises(SystemExit) as done:
            main([command, "--help"])
        assert done.value.code == 0 and "--verbose" in capsys.readouterr().out
    logger = logging.getLogger("ffjax")
    level, handlers = logger.level, list(logger.handlers)
    try:
        log_stages()
        log_stages()  # a second call adds no second handler
        logging.getLogger("ffjax.collocation_stage").info("multiple shooting: %d RK4 steps", 800)
        logging.getLogger("jax").info("not ours")
        err = capsys.readouterr().err
        assert err.count("ffjax.collocation_stage: multiple shooting: 800 RK4 steps") == 1 and "not ours" not in err
    finally:
        logger.setLevel(level)
        logger.handlers[:] = handlers
