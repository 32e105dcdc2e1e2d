"""Conditional probability tables: one array per variable, a plain dict (a JAX pytree).

Axis order is fixed by the network: ``tables[name]`` has shape ``network.table_shape(name)``,
i.e. the parents in declared order, then the variable itself; each row (last axis) sums to 1.
A leading *draw* axis -- ``(n_draws, *table_shape)`` for every table -- holds posterior draws;
every query in :mod:`hbm.infer` accepts it and answers with a leading draw axis.
"""

from __future__ import annotations

from typing import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from hbm.networks import LAG, Network, lag_source

Tables = dict[str, jax.Array]

ROW_TOLERANCE = 1e-6


def uniform(network: Network, dtype=jnp.float32) -> Tables:
    """Tables whose every row is the uniform distribution."""
    return {
        v.name: jnp.full(network.table_shape(v.name), 1.0 / v.card, dtype=dtype)
        for v in network.variables
    }


#: the smallest padded length of a gamma draw: one compiled sampler serves every small table
MIN_GAMMA_DRAWS = 16384


def dirichlet_rows(key: jax.Array, concentration, dtype=jnp.float32) -> jax.Array:
    """A Dirichlet draw of every row (last axis) of ``concentration``: the very numbers of
    ``softmax(jax.random.loggamma(key, concentration))``, in log space so tiny concentrations
    cannot give 0/0.

    ``jax.random.loggamma`` compiles a gamma sampler for every new shape (1-2 s each on 2 cores;
    a tiny demo compiled 24 of them, 47 s). Here the concentrations are flattened and padded to
    a power of two of at least :data:`MIN_GAMMA_DRAWS`, so a handful of compiled samplers serve
    every table of a run; the key's stream is a prefix of the padded one's, so the draws are
    unchanged (``tests/test_tables.py``)."""
    a = np.asarray(concentration, dtype=np.dtype(dtype))
    if a.ndim == 0:
        raise ValueError("concentration needs a last axis of states")
    n = a.size
    flat = np.ones(max(MIN_GAMMA_DRAWS, 1 << max(n - 1, 0).bit_length()), a.dtype)
    flat[:n] = a.reshape(-1)
    return jax.nn.softmax(np.asarray(_loggamma(key, flat))[:n].reshape(a.shape), axis=-1)


@jax.jit
def _loggamma(key, a):
    return jax.random.loggamma(key, a, dtype=a.dtype)


def host_rng(key: jax.Array) -> np.random.Generator:
    """A numpy Generator seeded from a PRNG key (reproducible from the key)."""
    return np.random.default_rng(np.asarray(jax.random.key_data(key)).astype(np.uint64).tolist())


def log_dirichlet_draws(rng: np.random.Generator, a: np.ndarray) -> np.ndarray:
    """log of a Dirichlet draw of every row of ``a`` (float64, last axis). A gamma variate of
    shape a < 1 is drawn as Gamma(a + 1) * U^(1/a) in log space, so tiny concentrations neither
    underflow nor lose their shape. numpy's sampler, not ``jax.random.loggamma``: on the CPU the
    latter's rejection loop costs ~0.5 us a variate, 20 times numpy's."""
    a = np.asarray(a, np.float64)
    small = a < 1
    g = np.log(rng.standard_gamma(np.where(small, a + 1, a)))
    g = np.where(small, g + np.log(rng.random(a.shape)) / a, g)
    m = g.max(-1, keepdims=True)
    return g - (m + np.log(np.exp(g - m).sum(-1, keepdims=True)))


def dirichlet_draws(key: jax.Array, concentration, dtype=jnp.float32) -> jax.Array:
    """A Dirichlet draw of every row (last axis) of ``concentration``, drawn on the host by
    :func:`log_dirichlet_draws` from the Generator of ``key`` -- what posterior table draws use
    (subject tables, new subjects' tables, a Dirichlet posterior's draws): no compilation per
    shape, and 20 times faster than :func:`dirichlet_rows` on the CPU. (:func:`dirichlet_rows`,
    JAX's own stream, stays for :func:`random` and the simulator, whose draws are the data.)

    A Dirichlet draw is positive; an entry that underflows to zero in ``dtype`` (concentrations
    like BDeu's 0.006, or a new subject's ``kappa mu`` from a short chain) is set to the
    smallest normal number, so that no evidence becomes impossible under a draw."""
    a = np.asarray(concentration, np.float64)
    if a.ndim == 0:
        raise ValueError("concentration needs a last axis of states")
    if not np.all((a > 0) & np.isfinite(a)):
        bad = np.argwhere(~((a > 0) & np.isfinite(a)))[0]
        raise ValueError(f"Dirichlet concentrations must be finite and > 0; got {a[tuple(bad)]!r} at {tuple(bad)}")
    d = jnp.asarray(np.exp(log_dirichlet_draws(host_rng(key), a)), dtype)  # float64 only under x64
    return jnp.maximum(d, jnp.finfo(d.dtype).tiny)


def random(network: Network, key: jax.Array, concentration: float = 1.0, n_draws: int | None = None,
           dtype=jnp.float32) -> Tables:
    """Tables with rows drawn from a symmetric Dirichlet(``concentration``).

    Args:
        key: a JAX PRNG key (split internally, one sub-key per variable).
        n_draws: if given, a leading draw axis of that size.

    Sampled in log space (log-gamma, then softmax) so that small concentrations give valid
    rows instead of 0/0.
    """
    if concentration <= 0:
        raise ValueError(f"concentration must be > 0, got {concentration}")
    keys = jax.random.split(key, len(network))
    lead = () if n_draws is None else (int(n_draws),)
    out = {}
    for k, v in zip(keys, network.variables):
        shape = lead + network.table_shape(v.name)
        out[v.name] = dirichlet_rows(k, np.full(shape, concentration), dtype=dtype)
    return out


def draw_axis(network: Network, tables: Mapping[str, jax.Array]) -> int | None:
    """Size of the leading draw axis of ``tables``, or None if they have none.

    Raises:
        ValueError: a table missing or extra, a table of the wrong shape, or tables that do not
            agree on the draw axis -- naming the variable.
    """
    missing = [n for n in network.names if n not in tables]
    if missing:
        raise ValueError(f"tables lack variables {missing}")
    extra = [n for n in tables if n not in network]
    if extra:
        raise ValueError(f"tables have unknown variables {extra}; network has {network.names}")
    lead: int | None | str = "unset"
    first = None
    for v in network.variables:
        shape = tuple(np.shape(tables[v.name]))
        expected = network.table_shape(v.name)
        if shape == expected:
            this = None
        elif len(shape) == len(expected) + 1 and shape[1:] == expected:
            this = shape[0]
        else:
            raise ValueError(
                f"table {v.name!r}: shape {shape}, expected {expected} (parents "
                f"{v.parents} then {v.name}) or (n_draws, *{expected})"
            )
        if lead == "unset":
            lead, first = this, v.name
        elif this != lead:
            raise ValueError(
                f"table {v.name!r}: draw axis {this} does not match table {first!r} ({lead})"
            )
    return None if lead == "unset" else lead


def validate(network: Network, tables: Mapping[str, jax.Array], atol: float = ROW_TOLERANCE) -> int | None:
    """Check shapes, finiteness, non-negativity and row sums; return the draw-axis size.

    Tables under a JAX trace (inside ``jit``) are checked for shape only.

    Raises:
        ValueError: naming the variable and the first offending row (parent states by label).
    """
    n_draws = draw_axis(network, tables)
    for v in network.variables:
        t = tables[v.name]
        if isinstance(t, jax.core.Tracer):
            continue
        a = np.asarray(t)
        if not np.issubdtype(a.dtype, np.floating):
            raise TypeError(f"table {v.name!r}: dtype {a.dtype}, expected floating point")
        bad = ~np.isfinite(a)
        if bad.any():
            raise ValueError(f"table {v.name!r}: non-finite entry at {_row_label(network, v.name, a, bad, n_draws)}")
        bad = a < 0
        if bad.any():
            raise ValueError(f"table {v.name!r}: negative entry at {_row_label(network, v.name, a, bad, n_draws)}")
        sums = a.sum(axis=-1, keepdims=True)
        bad = np.broadcast_to(np.abs(sums - 1.0) > atol, a.shape)
        if bad.any():
            idx = np.argwhere(bad)[0]
            raise ValueError(
                f"table {v.name!r}: row {_row_label(network, v.name, a, bad, n_draws, entry=False)} sums to "
                f"{float(sums[tuple(idx[:-1])][0]):.9g}, not 1 (tolerance {atol})"
            )
    return n_draws


def _row_label(network: Network, name: str, a: np.ndarray, bad: np.ndarray, n_draws, entry=True) -> str:
    idx = [int(i) for i in np.argwhere(bad)[0]]
    parts = []
    if n_draws is not None:
        parts.append(f"draw={idx.pop(0)}")
    v = network[name]
    for p, i in zip(v.parents, idx):
        parts.append(f"{p}={network[p].states[i]}")
    if entry:
        parts.append(f"{name}={v.states[idx[-1]]}")
    elif not v.parents and n_draws is None:
        parts.append("root")
    return "[" + ", ".join(parts) + "]"


def _persistence(network: Network, persistence, who: str) -> dict:
    """``{name: rho}`` of the variables with their own lag: one ``rho`` for all of them or a
    mapping, each in [0, 1) (a ValueError from ``who`` naming the variable otherwise)."""
    own = [v.name for v in network.variables if v.name + LAG in v.parents]
    rhos = persistence if isinstance(persistence, Mapping) else {n: persistence for n in own}
    bad = [n for n in rhos if n not in own]
    if bad:
        raise ValueError(f"{who}: {bad} have no lag of themselves in network {network.name!r} (those that do: {own})")
    out = {}
    for n, rho in rhos.items():
        out[n] = float(rho)
        if not 0 <= out[n] < 1:
            raise ValueError(f"{who}: persistence of {n!r} must be in [0, 1), got {out[n]}")
    return out


def with_persistence(network: Network, tables: Mapping[str, jax.Array], persistence) -> Tables:
    """Tables whose levels last: every variable ``X`` with its own lag ``X[t-1]`` as a parent
    keeps its previous state with probability ``rho`` more, ``(1 - rho) * row + rho * [x' = x]``
    at ``X[t-1] = x`` (the ``<start>`` rows unchanged). ``rho`` in [0, 1): 0 leaves the tables as
    they are; a level then lasts ``1 / (1 - rho)`` samples or more on average. ``persistence`` is
    one ``rho`` for all such variables or ``{name: rho}``."""
    out = dict(tables)
    for n, rho in _persistence(network, persistence, "with_persistence").items():
        t = np.asarray(tables[n], np.float64)
        ax = network.parents(n).index(n + "[t-1]") + t.ndim - len(network.table_shape(n))
        card = network[n].card
        stay = np.zeros((card + 1, card))
        stay[np.arange(card), np.arange(card)] = 1.0
        shape = [1] * t.ndim
        shape[ax], shape[-1] = card + 1, card
        start = np.zeros(card + 1, bool)
        start[-1] = True
        keep = start.reshape(shape[:-1] + [1])
        mixed = (1 - rho) * t + rho * stay.reshape(shape)
        out[n] = jnp.asarray(np.where(keep, t, mixed), dtype=jnp.asarray(tables[n]).dtype)
    return out


def lift(network: Network, static_tables: Mapping[str, jax.Array], persistence=0.0) -> Tables:
    """A dynamic network's tables from those of its static counterpart
    (:meth:`Network.without_lags`): each row copied along the lag axes (so the previous sample
    does not matter), then :func:`with_persistence`. Because a row ``r`` is the stationary
    distribution of ``(1 - rho) r + rho I``, every sample's marginal stays the static table's
    row: the persistence changes how long levels last, not how often they occur."""
    static = network.without_lags()
    draw_axis(static, static_tables)
    out = {}
    for v in network.variables:
        t = jnp.asarray(static_tables[v.name])
        lead = t.ndim - len(static.table_shape(v.name))
        for i, p in enumerate(v.parents):
            if lag_source(p) is not None:
                t = jnp.expand_dims(t, lead + i)
                t = jnp.repeat(t, network[p].card, axis=lead + i)
        out[v.name] = t
    own = [v.name for v in network.variables if v.name + "[t-1]" in v.parents]
    if own and (isinstance(persistence, Mapping) or persistence):
        out = with_persistence(network, out, persistence)
    return out


def row_concentrations(network: Network, kappa) -> dict:
    """How tightly each row of a subject's tables follows the population's: ``{name: array of
    the table's row shape}`` (``network.table_shape(name)[:-1]``), a subject's row being
    ``Dirichlet(kappa_row * population row)``.

    ``kappa``: one number for every row, or ``{name: number or array broadcastable to the row
    shape}`` naming every table. Every value finite and > 0, or ``inf`` (subjects share the
    population's rows).

    Raises:
        ValueError: a table missing or unknown, a shape that does not broadcast, a value that is
            not > 0 (naming the table).
    """
    if not isinstance(kappa, Mapping):
        kappa = {n: kappa for n in network.names}
    missing = [n for n in network.names if n not in kappa]
    extra = sorted(set(kappa) - set(network.names))
    if missing or extra:
        raise ValueError(f"row concentrations: tables {missing} missing, {extra} not in network {network.name!r}")
    out = {}
    for n in network.names:
        rows = network.table_shape(n)[:-1]
        try:
            a = np.broadcast_to(np.asarray(kappa[n], np.float64), rows).copy()
        except (ValueError, TypeError):
            raise ValueError(f"row concentrations of table {n!r}: {np.shape(kappa[n])} does not broadcast to its "
                             f"rows {rows}") from None
        if np.isnan(a).any() or (a <= 0).any():
            raise ValueError(f"row concentrations of table {n!r}: every value must be > 0 (or inf), "
                             f"got {a[np.isnan(a) | (a <= 0)].ravel()[0]}")
        out[n] = a
    return out


def lasting_concentrations(network: Network, kappa, persistence) -> dict:
    """Row concentrations (:func:`row_concentrations`) for subjects whose levels last: of a
    dynamic network whose tables are static rows lifted along time (:func:`lift`), with the
    same spread between subjects as the static rows at ``kappa``.

    A lifted row at a real previous state ``x`` is ``(1 - rho) r + rho e_x``. Drawn at
    ``kappa``, its small switching part ``(1 - rho) r`` would scatter as if at ``kappa (1 -
    rho)``: subjects would differ far more in how often a level occurs than the static rows say.
    At ``kappa / (1 - rho)`` the draw is ``Dirichlet(kappa r + kappa rho / (1 - rho) e_x)``:
    the switching part scatters as ``Dirichlet(kappa r)`` does, and the subjects' stationary
    marginals as the static subjects' rows (measured in docs/results.md). The ``<start>`` rows
    (``r`` itself) and every variable without its own lag, or at ``rho = 0``, keep ``kappa``
    (one number, or per table and row as :func:`row_concentrations`). ``persistence`` as
    :func:`with_persistence`.
    """
    out = row_concentrations(network, kappa)
    for n, rho in _persistence(network, persistence, "lasting_concentrations").items():
        ax = network.parents(n).index(n + LAG)
        real = np.arange(network[n].card + 1) < network[n].card  # the last code is <start>
        shape = [1] * out[n].ndim
        shape[ax] = len(real)
        out[n] = np.where(real.reshape(shape), out[n] / (1 - rho), out[n])
    return out


def unroll(network: Network, tables: Mapping[str, jax.Array], n_samples: int) -> Tables:
    """Tables of :meth:`Network.unroll` ``(n_samples)``: sample 0 reads every lagged parent's
    ``<start>`` row (the lag axis dropped), later samples the rows of the real previous states.
    A leading draw axis is kept."""
    lead = 0 if draw_axis(network, tables) is None else 1
    out = {}
    for v in network.variables:
        t = jnp.asarray(tables[v.name])
        if v.plate == "trial":
            out[v.name] = t
            continue
        lag_axes = [lead + i for i, p in enumerate(v.parents) if lag_source(p) is not None]
        first, later = t, t
        for ax in reversed(lag_axes):  # right to left, so the remaining axes keep their positions
            first = jnp.take(first, t.shape[ax] - 1, axis=ax)
            later = jax.lax.slice_in_dim(later, 0, t.shape[ax] - 1, axis=ax)
        for k in range(int(n_samples)):
            out[f"{v.name}_{k}"] = first if k == 0 else later
    return out


def to_xarray(network: Network, tables: Mapping[str, jax.Array]) -> dict:
    """Labelled views: ``{name: xarray.DataArray}`` with dims = parents then the variable
    (``draw`` first if present) and coords = state labels."""
    import xarray as xr

    n_draws = draw_axis(network, tables)
    out = {}
    for v in network.variables:
        dims = tuple(v.parents) + (v.name,)
        coords = {d: list(network[d].states) for d in dims}
        if n_draws is not None:
            dims = ("draw",) + dims
            coords["draw"] = np.arange(n_draws)
        out[v.name] = xr.DataArray(np.asarray(tables[v.name]), dims=dims, coords=coords,
                                   name=f"P({v.name}|{','.join(v.parents)})" if v.parents else f"P({v.name})")
    return out


def from_arrays(network: Network, arrays: Mapping[str, object], dtype=jnp.float32) -> Tables:
    """Tables from plain nested lists / numpy arrays, validated."""
    missing = [n for n in network.names if n not in arrays]
    if missing:
        raise ValueError(f"arrays lack variables {missing}")
    tables = {n: jnp.asarray(np.asarray(arrays[n], dtype=np.float64), dtype=dtype) for n in network.names}
    validate(network, tables)
    return tables

