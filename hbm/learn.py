"""Learning conditional tables from labelled demonstrations.

Data layout
-----------
``data`` maps variable names to integer state codes. Trial-level variables (plate ``"trial"``)
have shape ``trial_shape`` -- typically ``(n_trials,)``; sample-level variables have shape
``(*trial_shape, *sample_shape)`` -- typically ``(n_trials, n_samples)``. Trial-level values may
instead be repeated per sample (same shape as the sample-level arrays); pass ``trial_axes`` (the
number of leading axes that index trials) and they are checked to be constant along the rest.
An optional boolean ``mask`` of the sample-level shape marks valid samples (padding, dropouts).

Counting follows the plates: a trial-level table counts each trial once; a sample-level table
counts each valid sample once, its trial-level parents broadcast along the samples. Flat data
with one row per observation (as pgmpy takes it) is the special case ``sample_shape == ()``.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Mapping

import jax
import jax.numpy as jnp
import numpy as np
from scipy.special import gammaln

from hbm import priors as _priors
from hbm.networks import Network, lag_source
from hbm.tables import Tables, dirichlet_draws

Counts = dict[str, np.ndarray]


def _as_codes(network: Network, name: str, value) -> np.ndarray:
    if isinstance(value, jax.core.Tracer):
        raise TypeError(f"data {name!r}: learning runs on concrete arrays, not inside jit")
    a = np.asarray(value)
    if a.dtype == bool or not np.issubdtype(a.dtype, np.integer):
        raise TypeError(f"data {name!r}: state codes must be integers, got dtype {a.dtype}")
    card = network[name].card
    if a.size and (a.min() < 0 or a.max() >= card):
        bad = np.argwhere((a < 0) | (a >= card))[0]
        raise ValueError(
            f"data {name!r}: code {int(a[tuple(bad)])} at index {tuple(int(i) for i in bad)} is out of "
            f"range 0..{card - 1} (states {network[name].states})"
        )
    return a


def prepare(network: Network, data: Mapping[str, object], mask=None, trial_axes: int | None = None,
            require: tuple[str, ...] | None = None):
    """Validate ``data`` and bring it to the plate layout.

    Returns ``(codes, mask, trial_shape, sample_shape)`` where trial-level codes have shape
    ``trial_shape`` and sample-level codes ``trial_shape + sample_shape``.

    Raises:
        ValueError / TypeError: unknown or missing variable, non-integer or out-of-range codes,
            shapes that do not fit the plates, trial-level values that vary within a trial.
    """
    unknown = [n for n in data if n not in network]
    if unknown:
        raise ValueError(f"data has unknown variables {unknown}; network has {network.names}")
    require = network.names if require is None else require
    missing = [n for n in require if n not in data]
    if missing:
        raise ValueError(
            f"data lacks variables {missing}; conjugate learning needs every variable labelled "
            f"(for a latent power level use hbm.learn.em or the NumPyro model)"
        )
    codes = {n: _as_codes(network, n, data[n]) for n in data}
    trial_names = [n for n in codes if network.plate(n) == "trial"]
    sample_names = [n for n in codes if network.plate(n) == "sample"]

    sample_full = None
    if sample_names:
        try:
            sample_full = np.broadcast_shapes(*(codes[n].shape for n in sample_names))
        except ValueError:
            raise ValueError(
                "sample-level data shapes do not broadcast: "
                + ", ".join(f"{n}{codes[n].shape}" for n in sample_names)
            ) from None
    if trial_axes is None:
        if trial_names:
            trial_axes = min(codes[n].ndim for n in trial_names)
        else:
            # no trial-level data: every axis but the last indexes trials
            trial_axes = max(len(sample_full) - 1, 0) if sample_full is not None else 0
    if sample_full is not None and len(sample_full) < trial_axes:
        raise ValueError(f"sample-level data has {len(sample_full)} axes, fewer than trial_axes={trial_axes}")

    trial_shape = None
    for n in trial_names:
        a = codes[n]
        if a.ndim < trial_axes:
            raise ValueError(f"data {n!r}: shape {a.shape} has fewer than {trial_axes} trial axes")
        if a.ndim > trial_axes:
            rest = tuple(range(trial_axes, a.ndim))
            first = a[(Ellipsis,) + (slice(0, 1),) * len(rest)]
            varies = np.any(a != first, axis=rest)
            if varies.any():
                where = tuple(int(i) for i in np.argwhere(varies)[0])
                raise ValueError(f"data {n!r}: trial-level value varies within trial {where}")
            a = first.reshape(a.shape[:trial_axes])
        trial_shape = a.shape if trial_shape is None else trial_shape
        if a.shape != trial_shape:
            raise ValueError(f"data {n!r}: trial shape {a.shape} differs from {trial_shape} of {trial_names[0]!r}")
        codes[n] = a
    if trial_shape is None:
        trial_shape = () if sample_full is None else tuple(sample_full[:trial_axes])
    sample_shape = ()
    if sample_full is not None:
        if tuple(sample_full[:trial_axes]) != tuple(trial_shape):
            raise ValueError(
                f"sample-level data of shape {sample_full} does not start with the trial shape {trial_shape}"
            )
        sample_shape = tuple(sample_full[trial_axes:])
        for n in sample_names:
            codes[n] = np.broadcast_to(codes[n], sample_full)
    if mask is not None:
        m = np.asarray(mask)
        if m.dtype != bool:
            raise TypeError(f"mask must be boolean, got dtype {m.dtype}")
        full = tuple(trial_shape) + sample_shape
        try:
            m = np.broadcast_to(m, full)
        except ValueError:
            raise ValueError(f"mask of shape {m.shape} does not broadcast to the sample shape {full}") from None
        mask = m
    return codes, mask, tuple(trial_shape), sample_shape


def counts(network: Network, data: Mapping[str, object], mask=None, trial_axes: int | None = None,
           weights=None) -> Counts:
    """Sufficient statistics: ``counts[name][pa..., x]`` = number of (valid) occurrences of
    parents ``pa`` with ``name = x``, trial-level tables counted per trial, sample-level per sample.

    ``weights`` (optional, sample-level shape) scale each sample's contribution.

    A dynamic network's table with a lagged parent ``X[t-1]`` counts transitions along the last
    (time) axis: the first sample of a trial at ``X[t-1] = <start>``, later ones at the previous
    sample's X. With a mask, a sample whose previous sample is masked is left out of those tables
    (its previous state is unknown; every other table still counts it): with padding at the ends
    of trials nothing is lost, with gaps inside them the conjugate posterior ignores the
    transitions across each gap.
    """
    codes, mask, trial_shape, sample_shape = prepare(network, data, mask, trial_axes)
    full = trial_shape + sample_shape
    if network.dynamic and not sample_shape:
        raise ValueError(f"counts: network {network.name!r} is dynamic (lagged parents {network.lagged}); its "
                         f"sample-level data needs a time axis (*trials, time) to read the previous sample")
    previous_valid = None
    if network.dynamic and mask is not None:
        # a transition counts only if the previous sample was seen too (the first reads <start>)
        previous_valid = np.concatenate([np.ones(full[:-1] + (1,), bool), mask[..., :-1]], axis=-1)
    w_sample = None
    if mask is not None or weights is not None:
        w_sample = np.ones(full)
        if mask is not None:
            w_sample = w_sample * mask
        if weights is not None:
            w_sample = w_sample * np.broadcast_to(np.asarray(weights, dtype=np.float64), full)
    out: Counts = {}
    for v in network.variables:
        names = v.parents + (v.name,)
        shape = network.table_shape(v.name)
        if v.plate == "trial":
            arrays = [codes[n] for n in names]
            w = None
        else:
            arrays = [_lagged(codes[lag_source(n)], network[n].card - 1) if lag_source(n) is not None
                      else codes[n] if network.plate(n) == "sample"
                      else np.broadcast_to(codes[n].reshape(trial_shape + (1,) * len(sample_shape)), full)
                      for n in names]
            w = w_sample
            if previous_valid is not None and network.lags(v.name):
                w = w * previous_valid
        flat = np.ravel_multi_index(tuple(a.ravel() for a in arrays), shape) if arrays[0].size else np.zeros(0, int)
        c = np.bincount(flat, weights=None if w is None else w.ravel(), minlength=int(np.prod(shape)))
        out[v.name] = c.astype(np.float64).reshape(shape)
    return out


def expected_counts(network: Network, tables, data: Mapping[str, object], mask=None,
                    trial_axes: int | None = None) -> tuple[Counts, float]:
    """Expected sufficient statistics of a dynamic network's tables given data with latent
    variables (those absent from ``data``), and the log likelihood ``log P(data | tables)``.

    ``E[n(x, pa) | data] = theta(x | pa) * d log P(data) / d theta(x | pa)`` -- the log likelihood
    is linear in the counts of every table entry, so its gradient with respect to the tables
    (by automatic differentiation of the exact forward algorithm of
    :func:`hbm.infer.filter`, in float64) gives the posterior expected counts: forward-backward
    without writing the backward pass. The E-step of :func:`hbm.fit.em` for dynamic networks.
    """
    ev = dynamic_evidence(network, data, mask, trial_axes)
    with double_precision():
        # zero entries (an EM mode can have them) floored at 1e-300: log 0 would make the gradient
        # 0 * inf; the floor changes the likelihood by a relative 1e-300 per use
        t64 = {k: jnp.asarray(np.maximum(np.asarray(tables[k], np.float64), 1e-300)) for k in network.names}
        loglik, grad = _loglik_and_grad(ev.key)(t64, *ev.arrays)
        loglik = float(loglik)
        out = {k: np.asarray(t64[k]) * np.asarray(grad[k]) for k in network.names}
    if not np.isfinite(loglik):
        raise ValueError("expected_counts: the data have probability zero under the tables")
    return out, loglik


@dataclass(frozen=True)
class DynamicEvidence:
    """A dynamic network's data flattened to ``(trials, time)`` for the forward algorithm:
    ``key`` (hashable: network and variable names) and ``arrays`` (sample codes, trial codes,
    mask or None)."""

    key: tuple
    arrays: tuple


def dynamic_evidence(network: Network, data: Mapping[str, object], mask=None,
                     trial_axes: int | None = None) -> DynamicEvidence:
    """Validate a dynamic network's data (variables absent from ``data`` are latent) and lay it
    out for :func:`dynamic_log_likelihood`."""
    if not network.dynamic:
        raise ValueError(f"network {network.name!r} has no lags; this path is for dynamic networks")
    codes, mask, trial_shape, sample_shape = prepare(network, data, mask, trial_axes, require=())
    if len(sample_shape) != 1:
        raise ValueError(f"sample-level data needs exactly one time axis after the trial axes, "
                         f"got sample shape {sample_shape}")
    sample_names = tuple(sorted(n for n in codes if network.plate(n) == "sample"))
    trial_names = tuple(sorted(n for n in codes if network.plate(n) == "trial"))
    if not sample_names:
        raise ValueError("the data have no sample-level variable")
    n = int(np.prod(trial_shape))
    sev = {k: jnp.asarray(codes[k].reshape(n, -1), jnp.int32) for k in sample_names}
    tev = {k: jnp.asarray(codes[k].reshape(n), jnp.int32) for k in trial_names}
    m = None if mask is None else jnp.asarray(mask.reshape(n, -1))
    return DynamicEvidence((network, sample_names, trial_names, m is not None), (sev, tev, m))


@functools.lru_cache(maxsize=64)
def dynamic_log_likelihood(key: tuple):
    """``loglik(tables, sev, tev, mask)``: the summed exact log likelihood of every trial by the
    forward algorithm (latent chains summed out), differentiable; ``key`` from
    :func:`dynamic_evidence`."""
    from hbm import infer

    network, sample_names, trial_names, with_mask = key
    fn = infer._dynamic_filter_fn(network, (), sample_names, trial_names, with_mask, False, None, True)

    def loglik(tables, sev, tev, mask):
        _, hi, tail = fn(tables, sev, tev, mask, jnp.asarray(1.0, next(iter(tables.values())).dtype))
        return jnp.sum(hi[:, -1] + tail[:, -1])

    return loglik


def double_precision():
    """A context in which JAX computes in float64 (restored on exit)."""
    return jax.enable_x64(True)   # a context manager from jax 0.8 (pyproject's floor)


@functools.lru_cache(maxsize=64)
def _loglik_and_grad(key: tuple):
    return jax.jit(jax.value_and_grad(dynamic_log_likelihood(key)))


def _lagged(a: np.ndarray, start: int) -> np.ndarray:
    """The previous sample's codes along the last axis, ``start`` at the first."""
    return np.concatenate([np.full(a.shape[:-1] + (1,), start, a.dtype), a[..., :-1]], axis=-1)


@dataclass(frozen=True)
class DirichletPosterior:
    """Posterior over every table row: ``Dirichlet(concentration[name][pa])``.

    Attributes:
        network: the network the tables belong to.
        concentration: ``{name: array of the table's shape}``, prior pseudo-counts + counts.
        prior_concentration: the prior's pseudo-counts alone.
        prior: name of the prior used.
    """

    network: Network
    concentration: dict
    prior_concentration: dict
    prior: str = "custom"

    @property
    def counts(self) -> Counts:
        return {n: self.concentration[n] - self.prior_concentration[n] for n in self.network.names}

    def mean(self, dtype=jnp.float32) -> Tables:
        """Posterior mean tables: ``alpha / alpha.sum(-1)`` row by row."""
        return {n: jnp.asarray(a / a.sum(-1, keepdims=True), dtype=dtype)
                for n, a in self.concentration.items()}

    def mode(self, dtype=jnp.float32) -> Tables:
        """MAP tables where every pseudo-count is >= 1 (else the row's mean is used)."""
        out = {}
        for n, a in self.concentration.items():
            ok = np.all(a >= 1, axis=-1, keepdims=True)
            m = np.where(ok, a - 1, a)
            s = m.sum(-1, keepdims=True)
            m = np.where(s > 0, m / np.where(s > 0, s, 1), 1.0 / a.shape[-1])
            out[n] = jnp.asarray(m, dtype=dtype)
        return out

    def sample(self, key: jax.Array, n: int, dtype=jnp.float32) -> Tables:
        """``n`` independent draws of every table, leading draw axis: ``(n, *table_shape)``.

        Drawn in log space (:func:`hbm.tables.dirichlet_draws`), so tiny concentrations cannot give 0/0.
        """
        if int(n) < 1:
            raise ValueError(f"number of draws must be >= 1, got {n}")
        keys = jax.random.split(key, len(self.network))
        out = {}
        for k, name in zip(keys, self.network.names):
            a = np.asarray(self.concentration[name])
            out[name] = dirichlet_draws(k, np.broadcast_to(a, (int(n),) + a.shape), dtype=dtype)
        return out

    def log_marginal_likelihood(self) -> float:
        """log p(data | prior), the Dirichlet-multinomial evidence summed over every row.

        With ``BDeu`` this is the BDeu score of the network structure on the data.
        """
        total = 0.0
        for n in self.network.names:
            a0 = self.prior_concentration[n]
            a1 = self.concentration[n]
            total += float(np.sum(gammaln(a0.sum(-1)) - gammaln(a1.sum(-1)))
                           + np.sum(gammaln(a1) - gammaln(a0)))
        return total

    KIND = "dirichlet-posterior"

    def save(self, path, overwrite: bool = False) -> None:
        """Write as NetCDF: ``concentration_X`` and ``prior_X`` per table (labelled dims), the
        network spec and prior name in the attributes."""
        import json
        from pathlib import Path

        import xarray as xr

        from hbm.networks import to_spec
        from hbm.tables import to_xarray

        path = Path(path)
        if path.exists() and not overwrite:
            raise FileExistsError(f"{path} exists; pass overwrite=True to replace it")
        conc = to_xarray(self.network, self.concentration)
        prior = to_xarray(self.network, self.prior_concentration)
        ds = xr.Dataset({**{f"concentration_{n}": a for n, a in conc.items()},
                         **{f"prior_{n}": a for n, a in prior.items()}},
                        attrs={"hbm_kind": self.KIND, "hbm_prior": self.prior, "hbm_network_name": self.network.name,
                               "hbm_network": json.dumps(to_spec(self.network))})
        tmp = path.with_name(path.name + ".tmp")
        ds.to_netcdf(tmp, engine="h5netcdf")
        tmp.replace(path)

    @classmethod
    def load(cls, path) -> "DirichletPosterior":
        import json

        import xarray as xr

        from hbm.networks import from_spec

        with xr.open_dataset(str(path), engine="h5netcdf") as ds:
            if ds.attrs.get("hbm_kind") != cls.KIND:
                raise ValueError(f"{path}: not a Dirichlet posterior file")
            net = from_spec(json.loads(ds.attrs["hbm_network"]), name=ds.attrs.get("hbm_network_name", "network"))
            missing = [f"{k}_{n}" for n in net.names for k in ("concentration", "prior") if f"{k}_{n}" not in ds]
            if missing:
                raise ValueError(f"{path}: not a complete posterior (no {missing[:3]})")
            for n in net.names:  # the stored labels must be the network's: a tampered spec would remap codes
                da = ds[f"concentration_{n}"]
                for dim in da.dims:
                    if dim in net and dim in da.coords and tuple(str(x) for x in da[dim].values) != net[dim].states:
                        raise ValueError(f"{path}: the states of {dim!r} in the table of {n!r} "
                                         f"{tuple(str(x) for x in da[dim].values)} are not the network's "
                                         f"{net[dim].states}; the file is inconsistent")
            conc = {n: np.asarray(ds[f"concentration_{n}"].values, np.float64) for n in net.names}
            prior = {n: np.asarray(ds[f"prior_{n}"].values, np.float64) for n in net.names}
            for n in net.names:
                if conc[n].shape != net.table_shape(n):
                    raise ValueError(f"{path}: table {n!r} has shape {conc[n].shape}, the network's {net.table_shape(n)}")
                bad = ~np.isfinite(conc[n]) | (conc[n] <= 0)
                if bad.any():
                    raise ValueError(f"{path}: concentration of {n!r} at {tuple(int(i) for i in np.argwhere(bad)[0])} "
                                     f"is {conc[n][tuple(np.argwhere(bad)[0])]!r}; Dirichlet concentrations are "
                                     f"finite and > 0")
            name = str(ds.attrs.get("hbm_prior", "custom"))
            if name == "hierarchical":
                raise ValueError(f"{path}: a Dirichlet (pooled) posterior cannot be of the hierarchical prior; "
                                 f"its hbm_prior attribute is wrong")
            return cls(net, conc, prior, name)

    def to_xarray(self) -> dict:
        """Concentrations as labelled ``xarray.DataArray`` s (dims: parents, then the variable)."""
        from hbm.tables import to_xarray

        return to_xarray(self.network, self.concentration)


def conjugate(network: Network, data: Mapping[str, object], prior: _priors.Prior | str = "uniform",
              mask=None, trial_axes: int | None = None) -> DirichletPosterior:
    """Exact posterior of every table from fully labelled data: ``Dirichlet(prior + counts)``.

    Args:
        network: the network.
        data: name -> integer codes (see the module docstring for shapes).
        prior: a :class:`hbm.priors.Prior` or its name.
        mask: optional boolean validity of each sample.
        trial_axes: number of leading axes that index trials, when trial-level data is repeated
            per sample.
    """
    prior = _priors.get(prior)
    if prior.hierarchical:
        raise ValueError("prior 'hierarchical' learns subject-level tables by NUTS, not a conjugate posterior: "
                         "use hbm.fit.fit(..., 'hierarchical', key=..., subjects=...)")
    alpha = prior.concentration(network)
    c = counts(network, data, mask=mask, trial_axes=trial_axes)
    conc = {n: alpha[n] + c[n] for n in network.names}
    return DirichletPosterior(network, conc, alpha, prior.name)
