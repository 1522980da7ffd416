"""A batch split over devices (:mod:`ffjax.devices`): each device runs the stage body on its
own lanes, the results equal the one-device run, and the continuation's calls deal their
lanes out over the devices.  The two-device checks run in a child interpreter with two
forced CPU devices (the suite's own process has one)."""

import os
import subprocess
import sys

import numpy as np
import pytest

from ffjax import solution as fs
from ffjax.devices import spread

ROOT = os.path.join(os.path.dirname(__file__), "..")


@pytest.mark.parametrize("width,n", [(8, 2), (12, 4), (6, 3), (4, 1)])
def test_spread_deals_lanes_out_in_turn(width, n):
    slots = spread(width, n)
    assert sorted(slots) == list(range(width))  # a permutation of the call's slots
    per_device = width // n
    np.testing.assert_array_equal(slots // per_device, np.arange(width) % n)  # lane j on device j % n
    # Within a device the lanes keep their order.
    for d in range(n):
        assert list(np.diff(slots[d::n])) == [1] * (per_device - 1)


def test_spread_leaves_an_undivided_width_in_order():
    np.testing.assert_array_equal(spread(7, 2), np.arange(7))


def test_padded_groups_over_devices_return_the_same_lanes():
    """``_in_padded_groups`` with the lanes dealt out over 2 devices returns, lane for lane,
    what it returns on one; the real lanes of a short call sit on both devices' halves."""
    halves = []

    def stage(a, z):
        real = ~np.isnan(z[:, 0])
        halves.append((real[:a.shape[0] // 2].sum(), real[a.shape[0] // 2:].sum()))
        return a[:, 0] * 10.0 + a[:, 1], np.where(real, z.sum(axis=1), -1.0)

    a = np.arange(40.0).reshape(20, 2)
    z = np.arange(60.0).reshape(20, 3)
    lanes = np.array([7, 1, 8, 3, 4, 11, 19])
    one = fs._in_padded_groups(stage, 4, lanes, a, z, nan_padded=1)
    halves.clear()
    two = fs._in_padded_groups(stage, 4, lanes, a, z, nan_padded=1, devices=2)
    for x, y in zip(one, two):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(two[0], a[lanes, 0] * 10.0 + a[lanes, 1])
    assert halves == [(2, 2), (2, 1)]  # 4 lanes, then 3 lanes and a padding one


def test_continuation_width_is_a_multiple_of_the_devices():
    cfg = fs.SingleShooting(continuation_group=3)
    assert fs._continuation_width(cfg, 8, 2) == 4
    assert fs._continuation_width(cfg, 8, 4) == 4
    assert fs._continuation_width(cfg, 8, 1) == 3
    assert fs._continuation_width(cfg, 9, 2) == 3  # a batch the devices do not divide runs on one


CHILD = r"""
import jax, jax.numpy as jnp, numpy as np
jax.config.update("jax_enable_x64", True)
from ffjax.devices import over_devices, pairs_mesh
assert len(jax.local_devices()) == 2
mesh = pairs_mesh()

def one(v):
    # A loop whose trip count differs per lane, as the root finds' do.
    return jax.lax.while_loop(lambda c: c[0] < v, lambda c: (c[0] + 1.0, c[1] * 0.5 + 1.0), (0.0, v))[1]

def body(x):  # the device that ran each lane, and the batch the body saw
    return jax.vmap(one)(x), jnp.full(x.shape, jax.lax.axis_index("pairs")), jnp.full(x.shape, x.shape[0])

x = jnp.array([3.0, 9.0, 1.0, 5.0, 2.0, 7.0])
values, device, seen = jax.jit(lambda x: over_devices(mesh, body, x))(x)
np.testing.assert_array_equal(np.asarray(values), np.asarray(jax.vmap(one)(x)))
assert np.asarray(device).tolist() == [0, 0, 0, 1, 1, 1], device  # lanes 0-2 on device 0, 3-5 on 1
assert np.asarray(seen).tolist() == [3] * 6, seen                 # each device saw its 3 lanes
assert len(values.sharding.device_set) == 2
odd = jax.jit(lambda x: over_devices(mesh, lambda y: (jax.vmap(one)(y), jnp.full(y.shape, y.shape[0])), x))(x[:5])
np.testing.assert_array_equal(np.asarray(odd[0]), np.asarray(jax.vmap(one)(x[:5])))
assert np.asarray(odd[1]).tolist() == [5] * 5                     # 5 lanes: one device, one batch
print("ok")
"""


def test_over_devices_splits_the_batch_in_a_two_device_process():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    run = subprocess.run([sys.executable, "-c", CHILD], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0 and run.stdout.strip().endswith("ok"), run.stderr[-3000:]


SLOTS_CHILD = r"""
import jax, jax.numpy as jnp, numpy as np
jax.config.update("jax_enable_x64", True)
from ffjax.devices import over_devices, pairs_mesh
from ffjax.slots import run_in_slots
mesh = pairs_mesh()
compiles = []
jax.monitoring.register_event_duration_secs_listener(
    lambda event, duration, **_: compiles.append(event) if event == "/jax/core/compile/backend_compile_duration" else None)

def one(z0, fresh, s, stop):  # a root find that needs z0[0] trials, each adding 1 to z[1]
    s = jax.tree.map(lambda a, b: jnp.where(fresh, a, b), dict(it=jnp.asarray(0), z=z0), s)
    s = jax.lax.while_loop(lambda c: (c["it"] < stop) & (c["it"] < c["z"][0]),
                           lambda c: dict(it=c["it"] + 1, z=c["z"] + jnp.array([0.0, 1.0])), s)
    done = ~(s["it"] < s["z"][0])
    return s, done, s["z"], jnp.zeros(()), jnp.zeros((), int), s["it"] - 1

@jax.jit
def program(z0, fresh, state, stop):
    return over_devices(mesh, jax.vmap(one), z0, fresh, state, stop)

calls = []  # compile events so far, after each call

def advance(xs, goals, z0, fresh, state, stop_at, ds):
    out = program(jnp.asarray(z0), jnp.asarray(fresh), jax.tree.map(jnp.asarray, state), jnp.asarray(stop_at))
    calls.append(len(compiles))
    assert len(out[0]["it"].sharding.device_set) == 2
    return jax.tree.map(np.asarray, out)

needs = [3, 1, 4, 1, 5, 9, 2]
jobs = [(i, np.zeros(1), np.array([float(n), 10.0 * i])) for i, n in enumerate(needs)]
seen = {}
run_in_slots(advance, dict(it=np.asarray(0), z=np.zeros(2)), 4, jobs, np.zeros((7, 1)), None, 2,
             lambda lane, z, r, code, its: seen.__setitem__(lane, (z, its)))
assert sorted(seen) == list(range(7))
for i, n in enumerate(needs):
    z, its = seen[i]
    assert its == n - 1 and z.tolist() == [n, 10.0 * i + n], (i, z, its)
assert len(calls) > 3 and calls[0] > 0 and calls[-1] == calls[0], calls  # host state in and out: compiled once
print("ok")
"""


def test_refilled_slots_over_two_devices_compile_once():
    """``ffjax.slots`` with a program split over 2 devices: every job gets its own trials,
    and the state's round trip through the host keeps one compilation."""
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    run = subprocess.run([sys.executable, "-c", SLOTS_CHILD], cwd=ROOT, env=env, capture_output=True, text=True,
                         timeout=300)
    assert run.returncode == 0 and run.stdout.strip().endswith("ok"), run.stderr[-3000:]
