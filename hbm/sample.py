"""Ancestral sampling from a network with known tables: the ground truth of every oracle test.

Trial-level variables are drawn once per trial, sample-level ones once per sample, in
topological order, each from its table row at its parents' drawn states. In a dynamic network
(lagged parents) the samples are drawn one time step after another, a lagged parent reading the
previous sample's value (``<start>`` at the first).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from hbm.networks import Network, lag_source
from hbm.tables import validate


def ancestral(network: Network, tables, key: jax.Array, n_trials: int, n_samples: int,
              fixed: dict | None = None) -> dict[str, np.ndarray]:
    """Draw ``n_trials`` trials of ``n_samples`` samples each.

    Args:
        tables: ``{name: table}`` without a draw axis.
        key: JAX PRNG key (split once per variable).
        fixed: optional ``{trial-level name: int array (n_trials,)}`` of values to clamp instead of
            drawing (e.g. a balanced design over behaviours); descendants are drawn given them.

    Returns:
        ``{name: int32 array}``: ``(n_trials,)`` for trial-level, ``(n_trials, n_samples)`` for
        sample-level variables -- the layout :func:`hbm.learn.conjugate` takes.
    """
    if validate(network, tables) is not None:
        raise ValueError("ancestral sampling takes tables without a draw axis")
    if n_trials < 1 or n_samples < 1:
        raise ValueError(f"n_trials and n_samples must be >= 1, got {n_trials}, {n_samples}")
    fixed = dict(fixed or {})
    for n, v in fixed.items():
        if n not in network or network.plate(n) != "trial":
            raise ValueError(f"fixed: {n!r} is not a trial-level variable")
        a = np.asarray(v)
        if a.shape != (n_trials,) or not np.issubdtype(a.dtype, np.integer) or a.min() < 0 or a.max() >= network[n].card:
            raise ValueError(f"fixed {n!r}: need {n_trials} integer codes in 0..{network[n].card - 1}")
    keys = dict(zip(network.order, jax.random.split(key, len(network))))
    out: dict[str, jax.Array] = {}
    for name in network.order:
        v = network[name]
        if network.dynamic and v.plate == "sample":
            continue
        if name in fixed:
            out[name] = jnp.asarray(fixed[name], dtype=jnp.int32)
            continue
        shape = (n_trials,) if v.plate == "trial" else (n_trials, n_samples)
        idx = tuple(
            out[p] if network.plate(p) == v.plate or v.plate == "trial" else out[p][:, None]
            for p in v.parents
        )
        logits = jnp.log(jnp.asarray(tables[name], jnp.float32))  # explicit: same draws with x64 on or off
        logits = logits[idx] if idx else logits
        logits = jnp.broadcast_to(logits, shape + (v.card,))
        out[name] = jax.random.categorical(keys[name], logits, axis=-1).astype(jnp.int32)
    if network.dynamic:
        out.update(_sample_chain(network, tables, keys, out, n_trials, n_samples))
    return {n: np.asarray(out[n]) for n in network.names}


def _sample_chain(network: Network, tables, keys, trial_values, n_trials: int, n_samples: int):
    """The sample-level variables of a dynamic network, drawn along time by ``lax.scan``."""
    names = tuple(n for n in network.order if network.plate(n) == "sample")
    logs = {n: jnp.log(jnp.asarray(tables[n], jnp.float32)) for n in names}
    sources = tuple(sorted({lag_source(p) for n in names for p in network.lags(n)}))
    step_keys = {n: jax.random.split(keys[n], n_samples) for n in names}

    def step(prev, ks):
        now = {}
        for n in names:
            idx = tuple(prev[lag_source(p)] if lag_source(p) is not None
                        else now[p] if network.plate(p) == "sample" else trial_values[p]
                        for p in network[n].parents)
            logits = logs[n][idx] if idx else jnp.broadcast_to(logs[n], (n_trials, network[n].card))
            now[n] = jax.random.categorical(ks[n], logits, axis=-1).astype(jnp.int32)
        return {s: now[s] for s in sources}, now

    start = {s: jnp.full((n_trials,), network[s].card, jnp.int32) for s in sources}
    _, seq = jax.lax.scan(step, start, step_keys)
    return {n: jnp.swapaxes(seq[n], 0, 1) for n in names}
