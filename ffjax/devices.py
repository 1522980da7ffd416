"""A batch of pairs spread over the local devices: each device solves its own pairs.

Every stage of :func:`ffjax.solve` is one jitted function over the batch.  With several
local devices (GPUs, or CPU devices from ``XLA_FLAGS=--xla_force_host_platform_device_count=N``,
which the command line sets to the number of cores) the stage body runs under
``jax.shard_map`` on a one-axis mesh ``"pairs"``: device ``d`` gets lanes
``d*m .. (d+1)*m - 1`` of the batch (``m = B / devices``) and runs the body on them alone, so
its root-finding loops stop with its own slowest pair and nothing is exchanged between
devices.  Inputs sharded over the devices were not enough: the stages start from host
arrays, and through GSPMD a while loop over a sharded batch is not split, so a study on two
CPU devices took as long as on one (64 planar2 pairs, 2-core CPU: 137.8 s and 139.7 s).

A batch that the number of devices does not divide runs on one device, as before.  On a
CPU the bodies take their lanes one at a time (``ffjax.solution._over_batch``): jaxlib
0.10.2's batched CPU decompositions wait for XLA's CPU thread pool, which the devices'
programs occupy, and a study on two CPU devices hung in them.
"""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import PartitionSpec

AXIS = "pairs"


def pairs_mesh() -> jax.sharding.Mesh | None:
    """A one-axis mesh over the local devices, or ``None`` with a single device."""
    devices = jax.local_devices()
    return None if len(devices) == 1 else jax.sharding.Mesh(np.asarray(devices), (AXIS,))


def mesh_size(mesh: jax.sharding.Mesh | None) -> int:
    return 1 if mesh is None else int(mesh.size)


def over_devices(mesh: jax.sharding.Mesh | None, body, *args):
    """``body(*args)``, the leading (pair) axis of every argument and output split over
    ``mesh``'s devices (``None`` arguments pass through).  Without a mesh, or where the
    batch is not a multiple of the devices, ``body(*args)`` on one device."""
    n = mesh_size(mesh)
    if n == 1 or jax.tree.leaves(args)[0].shape[0] % n:
        return body(*args)
    spec = PartitionSpec(AXIS)
    # check_vma off: the bodies' while loops carry per-pair state only; nothing in them is
    # replicated across devices.
    return jax.shard_map(body, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False)(*args)


def spread(width: int, n: int) -> np.ndarray:
    """Slots of ``width`` lanes on ``n`` devices that deal the first lanes of a call out in
    turn (lane ``j`` to device ``j % n``): a call holding fewer pairs than lanes (the
    continuation's, padded) gives every device its share instead of all to the first."""
    if n == 1 or width % n:
        return np.arange(width)
    j = np.arange(width)
    return (j % n) * (width // n) + j // n
