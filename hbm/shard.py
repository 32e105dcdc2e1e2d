"""Batched queries split over several devices (``jax.sharding``).

:func:`hbm.infer.filter` and :func:`hbm.infer.predictive` take ``devices=``: a sequence of JAX
devices (or an int, the first ``n`` of ``jax.devices()``) over which one axis of the batch is
split -- the grasp axis (the first batch axis of the evidence) or, for table draws, the draw
axis. The compiled program is the same one the single-device call runs; JAX's partitioner
runs it on every device on its slice of the axis (a one-axis :class:`jax.sharding.Mesh`,
everything else replicated). Grasps and draws are independent in every query, so the answers
do not depend on the split: the axis is padded to a multiple of the number of devices with
copies of its first entry, and the padding is cut off the answers.

On one machine the host CPU can pose as several devices
(``XLA_FLAGS=--xla_force_host_platform_device_count=4``, set before JAX is imported): that is
how the tests check that 1 and 4 devices give the same answers. docs/scaling.md says how to
run on a GPU and on several hosts.
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import numpy as np

AXES = ("grasp", "draw")


def devices_of(devices) -> tuple:
    """``devices`` as a tuple of JAX devices: a sequence of devices, or an int ``n`` (the first
    ``n`` of ``jax.devices()``); an error names what is wrong."""
    import jax

    have = jax.devices()
    if isinstance(devices, (int, np.integer)) and not isinstance(devices, bool):
        n = int(devices)
        if not 1 <= n <= len(have):
            raise ValueError(f"devices={n}: this process has {len(have)} {have[0].platform} device(s); on a "
                             f"CPU set XLA_FLAGS=--xla_force_host_platform_device_count={max(n, 1)} before "
                             f"importing JAX to pose as {max(n, 1)}")
        return tuple(have[:n])
    out = tuple(devices)
    if not out:
        raise ValueError("devices: an empty sequence; pass at least one device")
    bad = [d for d in out if d not in have]
    if bad:
        raise ValueError(f"devices: {bad[0]!r} is not a device of this process ({have})")
    if len(set(out)) != len(out):
        raise ValueError(f"devices: {list(out)} names a device twice")
    return out


def mesh(devices, axis: str):
    """A one-axis mesh named ``axis`` over ``devices`` (any name: the filters' ``AXES``, NUTS's
    chains)."""
    from jax.sharding import Mesh

    return Mesh(np.asarray(devices_of(devices), dtype=object), (axis,))


def _pad(a: np.ndarray, n_to: int, axis: int) -> np.ndarray:
    """``a`` padded along ``axis`` to ``n_to`` with copies of its first entry."""
    n = a.shape[axis]
    if n == n_to:
        return a
    return np.concatenate([a, np.take(a, np.zeros(n_to - n, np.intp), axis=axis)], axis=axis)


def _global(a: np.ndarray, sharding):
    """A ``jax.Array`` laid out by ``sharding``, each device given its own slice of the host
    array (``jax.make_array_from_callback``: with several processes, as under
    ``jax.distributed``, each process fills only the devices it addresses)."""
    import jax

    a = np.asarray(a)
    return jax.make_array_from_callback(a.shape, sharding, lambda index: a[index])


class Placed(NamedTuple):
    """Arguments of a filter laid out over a mesh, and how to cut its answers back."""

    tables: dict
    sample: dict
    trial: dict
    mask: object
    n: int           # the split axis's length before padding
    out_axis: int    # where that axis is in the answers


def place(devices, split: str, tables: dict, sample: dict, trial: dict, mask, full: tuple, n_draws,
          trial_has_time: bool) -> Placed:
    """Lay the filter's arguments out over ``devices``: ``split="grasp"`` shards the first batch
    axis of every evidence array and the mask (broadcast to the full batch first) and replicates
    the tables; ``split="draw"`` shards the tables' leading draw axis and replicates the
    evidence. ``full`` is ``(*batch, time)``; trial-level evidence is ``(*batch,)``, or
    ``(*batch, 1 or time)`` where ``trial_has_time``."""
    from jax.sharding import NamedSharding, PartitionSpec

    if split not in AXES:
        raise ValueError(f"split must be one of {AXES}, got {split!r}")
    m = mesh(devices, split)
    k = m.devices.size
    split_all = NamedSharding(m, PartitionSpec(split))
    whole = NamedSharding(m, PartitionSpec())

    def up(n):
        return -(-n // k) * k

    if split == "grasp":
        if len(full) < 2:
            raise ValueError(f"split='grasp' needs a batch axis of grasps in the evidence, shape (grasps, ..., time); "
                             f"the evidence is {full}")
        n = full[0]
        batch = full[:-1]

        def lay(a, shape):
            return _global(_pad(np.broadcast_to(np.asarray(a), shape), up(n), 0), split_all)

        sample = {v: lay(e, full) for v, e in sample.items()}
        trial = {v: lay(e, batch + ((e.shape[-1],) if trial_has_time else ())) for v, e in trial.items()}
        mask = None if mask is None else lay(mask, full)
        tables = {v: _global(t, whole) for v, t in tables.items()}
        return Placed(tables, sample, trial, mask, n, 0 if n_draws is None else 1)
    if n_draws is None:
        raise ValueError("split='draw' needs tables with a leading draw axis (n_draws, ...)")
    tables = {v: _global(_pad(np.asarray(t), up(n_draws), 0), split_all) for v, t in tables.items()}
    sample = {v: _global(e, whole) for v, e in sample.items()}
    trial = {v: _global(e, whole) for v, e in trial.items()}
    mask = None if mask is None else _global(mask, whole)
    return Placed(tables, sample, trial, mask, n_draws, 0)


def cut(out, placed: Placed):
    """The answers (an array or a tuple of arrays) without the padding of the split axis."""
    import jax

    def one(a):
        return jax.lax.slice_in_dim(a, 0, placed.n, axis=placed.out_axis)

    return tuple(one(a) for a in out) if isinstance(out, tuple) else one(out)


def shard_map(f, devices, axis: str, in_specs, out_specs):
    """``f`` run on every device of a one-axis mesh on its share (``jax.shard_map``; older JAX:
    ``jax.experimental.shard_map``), without the replication check: the package's kernels use
    no collective, and their scan carries start replicated and end per device."""
    import jax

    m = mesh(devices, axis)
    if hasattr(jax, "shard_map"):
        return jax.shard_map(f, mesh=m, in_specs=in_specs, out_specs=out_specs, check_vma=False)
    from jax.experimental.shard_map import shard_map as older

    return older(f, mesh=m, in_specs=in_specs, out_specs=out_specs, check_rep=False)


def sharded(devices: Sequence | int | None) -> bool:
    """Whether ``devices`` asks for a split (more than one device)."""
    return devices is not None and len(devices_of(devices)) > 1


__all__ = ["devices_of", "mesh", "place", "cut", "sharded", "shard_map", "AXES"]
