"""Spreading batch axes over all local devices with JAX's own sharding machinery.

The batch axis is what to shard: MAP-Elites evaluation batches, CMA-ES populations and
the replicate axis of every experiment. :func:`batch_map` turns a function of a
batch-first array tree (``f(x[B, ...]) -> y[B, ...]``) into one that runs each device's
slice of the batch on that device with :func:`jax.shard_map` over a 1-D
:class:`jax.sharding.Mesh` of all visible devices. The computation of one batch element
is unchanged, so results equal a single-device run element for element.

With one visible device (``devices="auto"`` on a laptop) the function is returned as
it is: nothing changes for single-device users.

Several hosts: call ``jax.distributed.initialize()`` first on every host (one process
per host); ``jax.devices()`` then lists every device of every host and the mesh spans
them all. Each process must call the mapped function with the same global inputs.
"""

from __future__ import annotations

import os
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxmdrl.utils import check

BATCH_AXIS = "batch"


def request_cpu_devices(n: int | None = None) -> bool:
    """Ask XLA for ``n`` CPU devices (default: one per core) so that :func:`batch_map`
    can spread a batch over a multi-core CPU (each device runs on its own thread).

    Works only before JAX has started its backends (call it first thing in a command);
    it changes nothing when ``XLA_FLAGS`` already sets the count, when the backends are
    already up, or on a machine with one core. Returns True when the request took effect.
    """
    from jax._src import xla_bridge  # the one place that knows whether backends started

    if n is None:  # the cores this process may run on (taskset, cgroups), else all
        n = (len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
             else os.cpu_count() or 1)
    n = int(n)
    flags = os.environ.get("XLA_FLAGS", "")
    if (n <= 1 or "xla_force_host_platform_device_count" in flags
            or xla_bridge.backends_are_initialized()):
        return False
    os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={n}".strip()
    return True


def batch_mesh(devices: str | int | list = "auto") -> Mesh | None:
    """A 1-D mesh named ``"batch"`` over the chosen devices, or None for one device.

    Args:
      devices: ``"auto"``/``"all"`` (every device ``jax.devices()`` lists), an int (the
        first N devices), ``1``/``"one"`` (no sharding), or an explicit list of devices.
    """
    if isinstance(devices, str):
        check(devices in ("auto", "all", "one"),
              f"devices must be 'auto', 'all', 'one', an int or a list, not {devices!r}")
        devs = jax.devices() if devices != "one" else jax.devices()[:1]
    elif isinstance(devices, int):
        avail = jax.devices()
        check(1 <= devices <= len(avail),
              f"asked for {devices} devices but {len(avail)} are visible "
              "(on a CPU, XLA_FLAGS=--xla_force_host_platform_device_count=N makes N)")
        devs = avail[:devices]
    else:
        devs = list(devices)
    if len(devs) <= 1:
        return None
    return Mesh(np.array(devs), (BATCH_AXIS,))


def num_shards(mesh: Mesh | None) -> int:
    return 1 if mesh is None else mesh.devices.size


def shard_batch(fn: Callable, mesh: Mesh | None) -> Callable:
    """``fn`` with its leading (batch) axis split over ``mesh``; for use inside ``jit``.

    Each device runs ``fn`` on its ``B / n`` slice (``jax.shard_map``), so nothing but the
    outputs crosses devices. B must be a multiple of the number of devices (use
    :func:`batch_map` for any B). With ``mesh=None`` this is ``fn`` itself.
    """
    if mesh is None:
        return fn
    n = num_shards(mesh)
    spec = PartitionSpec(BATCH_AXIS)
    mapped = jax.shard_map(fn, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False)

    def run(*args):
        sizes = {leaf.shape[0] for leaf in jax.tree.leaves(args)}
        check(len(sizes) == 1, f"all inputs must share one batch size, got sizes {sorted(sizes)}")
        b = next(iter(sizes))
        check(b % n == 0, f"batch size {b} is not a multiple of the {n} devices: pick a "
                          f"batch size divisible by {n} (or devices='one')")
        return mapped(*args)

    return run


def batch_map(fn: Callable, devices: str | int | list | Mesh | None = "auto") -> Callable:
    """Wrap a batch-first ``fn`` so its leading axis is split over devices.

    Every input leaf of ``fn`` must have the same leading (batch) size B, and every output
    leaf must be batch-first too. B need not divide the number of devices: inputs are
    padded by repeating their last element and outputs are cut back to B.

    The returned function is jitted; on one device it is ``jax.jit(fn)``.
    """
    mesh = devices if isinstance(devices, Mesh) or devices is None else batch_mesh(devices)
    if mesh is None:
        return jax.jit(fn)
    n = num_shards(mesh)
    mapped = shard_batch(fn, mesh)

    @jax.jit
    def run(*args):
        leaves = jax.tree.leaves(args)
        check(len(leaves) > 0, "batch_map needs at least one array argument")
        sizes = {leaf.shape[0] for leaf in leaves}
        check(len(sizes) == 1, f"all inputs must share one batch size, got sizes {sorted(sizes)}")
        b = sizes.pop()
        pad = (-b) % n
        if pad:
            args = jax.tree.map(
                lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], pad, axis=0)], axis=0), args)
        out = mapped(*args)
        return jax.tree.map(lambda y: y[:b], out) if pad else out

    return run


def replicate_sharding(mesh: Mesh | None):
    """A sharding that keeps an array whole on every device of ``mesh`` (e.g. an archive)."""
    if mesh is None:
        return None
    return NamedSharding(mesh, PartitionSpec())
