"""Posterior inference beyond the conjugate case: NUTS on the NumPyro model, EM point estimates.

* :func:`mcmc` -- NUTS on :mod:`hbm.model` (pooled or hierarchical, latent P summed out on
  sufficient statistics); returns an :class:`MCMCPosterior` holding ArviZ ``InferenceData``
  with dims named after the parents and state labels as coords. Diagnostics (R-hat, bulk and
  tail ESS, divergences) are computed and a run that does not meet them warns with the figures.
* :func:`em` -- maximum a posteriori tables with latent variables by expectation-maximisation.
* :func:`fit` -- one interface over the named priors: ``"uniform"``, ``"jeffreys"``,
  ``"bdeu"``, ``"k2"``, ``"informative"`` (conjugate when everything is labelled, else NUTS) and
  ``"hierarchical"`` (NUTS on the subject-pooled model).
"""

from __future__ import annotations

import functools
import itertools
import json
import warnings
from dataclasses import dataclass
from typing import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from hbm import model as _model
from hbm import priors as _priors
from hbm.learn import double_precision as _double_precision
from hbm.networks import Network, from_spec, to_spec
from hbm.tables import dirichlet_draws

RHAT_MAX = 1.01
ESS_MIN = 400


@dataclass(frozen=True)
class NutsSettings:
    """How NUTS runs: warmup and kept draws per chain, chains, the target acceptance rate, how
    chains share the devices (``None``: in parallel when there are enough devices, else
    vectorised) and the log-normal prior on each table's concentration ``kappa`` (hierarchical).
    :func:`mcmc`, :func:`mcmc_folds` and :func:`fit` take it as ``nuts=`` and any field as a
    keyword that overrides it."""

    num_warmup: int = 500
    num_samples: int = 1000
    num_chains: int = 4
    target_accept: float = 0.9
    chain_method: str | None = None
    kappa_loc: float = _model.KAPPA_LOC
    kappa_scale: float = _model.KAPPA_SCALE

    def chains_on(self, n_devices: int) -> str:
        """The chain method used with ``n_devices`` devices: :attr:`chain_method`, or by default
        parallel when there are at least as many devices as chains, else vectorised."""
        return self.chain_method or ("parallel" if n_devices >= self.num_chains else "vectorized")

    def replace(self, **changes) -> "NutsSettings":
        """These settings with some changed; an unknown name is a ``TypeError`` naming it."""
        import dataclasses

        unknown = sorted(set(changes) - {f.name for f in dataclasses.fields(self)})
        if unknown:
            raise TypeError(f"unknown NUTS setting(s) {unknown}; known: "
                            f"{[f.name for f in dataclasses.fields(self)]}")
        return dataclasses.replace(self, **changes)


def _population_prior(prior, hierarchical):
    """``(pseudo-counts prior, hierarchical)``: a :class:`hbm.priors.Hierarchical` prior runs the
    hierarchical model with its base prior on the population tables."""
    prior = _priors.get(prior)
    if prior.hierarchical:
        if hierarchical is False:
            raise ValueError("prior 'hierarchical' with hierarchical=False: a pooled model has no subject tables")
        return prior.base, True
    return prior, bool(hierarchical)




class ConvergenceWarning(UserWarning):
    """MCMC diagnostics below the thresholds (R-hat > 1.01, ESS < 400, or divergences)."""


@dataclass(frozen=True)
class MCMCPosterior:
    """Posterior draws of the tables, as ArviZ ``InferenceData``.

    Attributes:
        network: the network.
        idata: ``posterior`` group with sites ``theta_X`` (pooled) or ``mu_X``, ``kappa_X``,
            ``theta_X`` (hierarchical, ``theta`` with a leading ``subject`` dim).
        hierarchical: which of the two.
        subjects: subject labels of the hierarchical model's groups.
    """

    network: Network
    idata: object
    hierarchical: bool
    subjects: tuple = ()
    prior: str = ""

    def _stack(self, site: str) -> np.ndarray:
        a = self.idata.posterior[site].values  # (chain, draw, ...)
        return a.reshape((-1,) + a.shape[2:])

    def tables(self, subject: str | None = None, key: jax.Array | None = None) -> dict:
        """Table draws ``{name: (n_draws, *table_shape)}``.

        Pooled model: its tables. Hierarchical: a known ``subject``'s own tables; with
        ``subject=None`` a *new* subject's -- one ``Dirichlet(kappa * mu)`` draw per posterior
        draw (needs ``key``), the posterior predictive with the subject deviation integrated out.

        Raises:
            ValueError: unknown subject; a subject asked of the pooled model; no key for a new one.
        """
        net = self.network
        if not self.hierarchical:
            if subject is not None:
                raise ValueError("the pooled model has no subject-level tables; fit with prior='hierarchical'")
            return {n: jnp.asarray(self._stack(f"theta_{n}")) for n in net.names}
        if subject is not None:
            if subject not in self.subjects:
                raise ValueError(f"unknown subject {subject!r}; the model knows {self.subjects}")
            i = self.subjects.index(subject)
            return {n: jnp.asarray(self._stack(f"theta_{n}")[:, i]) for n in net.names}
        if key is None:
            raise ValueError("a new subject's tables are random draws: pass key=jax.random.key(...)")
        out = {}
        for k, n in zip(jax.random.split(key, len(net)), net.names):
            mu = self._stack(f"mu_{n}")
            kappa = self._stack(f"kappa_{n}").reshape((-1,) + (1,) * (mu.ndim - 1))
            out[n] = dirichlet_draws(k, kappa * mu + _model.CONCENTRATION_FLOOR)
        return out

    def population(self) -> dict:
        """Hierarchical model: draws of the population tables ``mu``."""
        if not self.hierarchical:
            raise ValueError("population tables exist only in the hierarchical model")
        return {n: jnp.asarray(self._stack(f"mu_{n}")) for n in self.network.names}

    def diagnostics(self) -> dict:
        """:func:`diagnostics` of the draws, computed once (ArviZ takes ~2 s on a small model)."""
        if "_diagnostics" not in self.__dict__:  # the draws never change: cache past the frozen fields
            self.__dict__["_diagnostics"] = diagnostics(self.idata)
        return dict(self.__dict__["_diagnostics"])

    def save(self, path) -> None:
        """Write as NetCDF (ArviZ); the network spec and model kind are in the posterior's attrs."""
        self.idata.to_netcdf(str(path))

    @classmethod
    def load(cls, path) -> "MCMCPosterior":
        import arviz as az

        idata = az.from_netcdf(str(path))
        if "posterior" not in idata.groups():
            raise ValueError(f"{path}: not a posterior file (no posterior group; kind marker unknown)")
        a = idata.posterior.attrs
        if "hbm_network" not in a:
            raise ValueError(f"{path}: not an hbm posterior (no network in its attributes)")
        net = from_spec(json.loads(a["hbm_network"]), name=a.get("hbm_network_name", "network"))
        return cls(net, idata, bool(a["hbm_hierarchical"]), tuple(json.loads(a["hbm_subjects"])),
                   a.get("hbm_prior", ""))


def diagnostics(idata) -> dict:
    """Worst R-hat, lowest bulk and tail ESS over all sites and entries, and the divergences.

    The rank-normalised split R-hat and the bulk and tail ESS of Vehtari et al. (2021), as
    ArviZ computes them (``az.rhat``, ``az.ess(method="bulk" | "tail")``), but for every entry
    of every site at once (:func:`rank_diagnostics`): ArviZ loops over the entries in Python,
    22 s of a demo's 7 fits against well under a second here; ``tests/test_fit.py`` checks the
    two agree."""
    post = idata.posterior
    arrays = [np.asarray(post[v].values, np.float64) for v in post.data_vars]
    if arrays:
        x = np.concatenate([a.reshape(a.shape[:2] + (-1,)) for a in arrays], axis=-1)
        rhat, ess_b, ess_t = rank_diagnostics(x)
    else:
        rhat = ess_b = ess_t = np.zeros(0)

    def worst(a, f) -> float:  # over the defined entries; NaN (R-hat of one chain) if none, without a warning
        a = a[np.isfinite(a)]
        return float(f(a)) if a.size else float("nan")

    div = int(idata.sample_stats["diverging"].values.sum()) if "diverging" in idata.sample_stats else 0
    return {"r_hat_max": worst(rhat, np.max), "ess_bulk_min": worst(ess_b, np.min),
            "ess_tail_min": worst(ess_t, np.min), "divergences": div}


def rank_diagnostics(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rank-normalised split R-hat, bulk ESS and tail ESS of every column of ``x``
    ``(chain, draw, K)`` -- ArviZ 0.x's formulas (arviz.stats.diagnostics: ``_rhat_rank``,
    ``_ess_bulk``, ``_ess_tail``), vectorised over the columns. NaN where ArviZ gives NaN (a
    column with NaN, fewer than 4 draws; R-hat of fewer than 2 chains)."""
    x = np.asarray(x, np.float64)
    n_chain, n_draw, k = x.shape
    if n_draw < 4:
        nan = np.full(k, np.nan)
        return nan, nan.copy(), nan.copy()
    bad = np.isnan(x).any(axis=(0, 1))
    x = np.where(bad, 0.0, x)
    split = _split_chains(x)
    with np.errstate(divide="ignore", invalid="ignore"):
        z = _z_scale(split)   # ranked once: the bulk R-hat and the bulk ESS read the same ranks
        bulk = _rhat(z)
        tail = _rhat(_z_scale(np.abs(split - np.median(split.reshape(-1, k), axis=0))))
        rhat = np.where(np.isnan(tail), bulk, np.maximum(bulk, tail))  # Python's max(bulk, tail), as ArviZ
        rhat = np.where(bad | (n_chain < 2), np.nan, rhat)
        ess_bulk = np.where(bad, np.nan, _ess(z))
        flat = np.sort(x.reshape(-1, k), axis=0)
        tails = []
        for prob in (0.05, 0.95):
            q = _mquantile(flat, prob)
            tails.append(_ess(_split_chains((x <= q).astype(np.float64))))
        ess_tail = np.where(bad, np.nan, np.minimum(*tails))
    return rhat, ess_bulk, ess_tail


def _split_chains(x):
    half = x.shape[1] // 2
    return np.concatenate([x[:, :half], x[:, x.shape[1] - half:]], axis=0)


def _z_scale(x):
    from scipy import special, stats

    c, n, k = x.shape
    # ranked along contiguous rows (a column per row), then back: the same ranks, faster
    rank = stats.rankdata(np.ascontiguousarray(x.reshape(c * n, k).T), method="average", axis=1).T
    rank = (rank - 3 / 8) / (c * n - 2 * 3 / 8 + 1)
    return special.ndtri(rank).reshape(c, n, k)  # = scipy.stats.norm.ppf, without its checks


def _rhat(x):
    n = x.shape[1]
    chain_mean = x.mean(axis=1)
    within = np.var(x, axis=1, ddof=1).mean(axis=0)
    between = n * np.var(chain_mean, axis=0, ddof=1)
    return np.sqrt((between / within + n - 1) / n)


def _mquantile(sorted_x, p: float):
    """scipy's ``mquantiles(alphap=1, betap=1)`` (ArviZ's quantile) of each sorted column."""
    n = sorted_x.shape[0]
    aleph = n * p + (1 + p * (1.0 - 1 - 1))
    j = int(np.floor(np.clip(aleph, 1, n - 1)))
    gamma = float(np.clip(aleph - j, 0, 1))
    return (1.0 - gamma) * sorted_x[j - 1] + gamma * sorted_x[j]


def _ess(x):
    """ArviZ's ``_ess`` (Geyer's initial positive and monotone sequences) of every column."""
    from scipy.fft import next_fast_len

    n_chain, n, k = x.shape
    const = (x.max(axis=(0, 1)) - x.min(axis=(0, 1))) < np.finfo(float).resolution
    m = next_fast_len(2 * n)
    centred = x - x.mean(axis=1, keepdims=True)
    f = np.fft.rfft(centred, n=m, axis=1)
    f *= np.conjugate(f)
    acov = np.fft.irfft(f, n=m, axis=1)[:, :n] / n
    mean_acov = acov.mean(axis=0)                      # (n, k): the mean over chains, per lag
    mean_var = mean_acov[0] * n / (n - 1.0)
    var_plus = mean_var * (n - 1.0) / n
    if n_chain > 1:
        var_plus = var_plus + np.var(x.mean(axis=1), axis=0, ddof=1)
    rho = np.zeros((n, k))
    rho[0] = 1.0
    even = np.ones(k)
    odd = 1.0 - (mean_var - mean_acov[1]) / var_plus
    rho[1] = odd
    t = np.ones(k, np.int64)
    tt = 1
    active = np.ones(k, bool)
    while tt < n - 3:
        active &= (even + odd) > 0.0
        if not active.any():
            break
        e = 1.0 - (mean_var - mean_acov[tt + 1]) / var_plus
        o = 1.0 - (mean_var - mean_acov[tt + 2]) / var_plus
        even, odd = np.where(active, e, even), np.where(active, o, odd)
        keep = active & ((e + o) >= 0)
        rho[tt + 1] = np.where(keep, e, rho[tt + 1])
        rho[tt + 2] = np.where(keep, o, rho[tt + 2])
        t = np.where(active, tt + 2, t)
        tt += 2
    max_t = t - 2
    cols = np.arange(k)
    last = np.minimum(max_t + 1, n - 1)
    rho[last, cols] = np.where((even > 0) & (max_t + 1 < n), even, rho[last, cols])
    tt = 1
    while tt <= max_t.max() - 2:
        go = (tt <= max_t - 2) & ((rho[tt + 1] + rho[tt + 2]) > (rho[tt - 1] + rho[tt]))
        mid = (rho[tt - 1] + rho[tt]) / 2.0
        rho[tt + 1] = np.where(go, mid, rho[tt + 1])
        rho[tt + 2] = np.where(go, mid, rho[tt + 2])
        tt += 2
    lag = np.arange(n)[:, None]
    head = np.where(lag <= max_t, rho, 0.0).sum(axis=0)
    tail = np.where(lag == max_t + 1, rho, 0.0).sum(axis=0)
    total = n_chain * n
    tau = np.maximum(-1.0 + 2.0 * head + tail, 1 / np.log10(total))
    ess = total / tau
    ess = np.where(np.isnan(rho).any(axis=0), np.nan, ess)
    return np.where(const, float(x[..., 0].size), ess)


def mcmc(network: Network, data: Mapping[str, object], key: jax.Array, prior: _priors.Prior | str = "uniform", *,
         latent: Sequence[str] = (), subjects=None, hierarchical: bool | None = None, nuts: NutsSettings | None = None,
         mask=None, trial_axes: int | None = None, progress: bool = True, init: str | Mapping | None = "auto",
         **settings) -> MCMCPosterior:
    """NUTS on the network's NumPyro model, on sufficient statistics of ``data``.

    Args:
        key: PRNG key of the run (chains are seeded from it).
        prior: Dirichlet pseudo-counts on every row (pooled) or on the population rows
            (hierarchical); the prior ``"hierarchical"`` (:class:`hbm.priors.Hierarchical`) is
            the hierarchical model with its base prior.
        hierarchical: subject-level tables around population tables (default: as the prior
            says).
        nuts, settings: :class:`NutsSettings`, and any of its fields as keywords
            (``num_warmup=300``) overriding them.
        latent: unlabelled sample-level variables, summed out exactly (e.g. ``("P",)``).
        subjects: ``(n_trials,)`` subject labels; required when ``hierarchical``. With every
            family observed the subject tables are integrated out for NUTS and drawn exactly
            afterwards (:func:`hbm.model.collapsed_hierarchical_model`); with latent variables
            they are sampled explicitly.
        progress: show a progress bar (NumPyro's, or the per-part sampler's for the collapsed
            hierarchical model).
        init: ``"auto"`` starts every chain at the EM point estimate when there are latent
            variables (the posterior can have several modes; EM with the informative prior
            finds the one the prior names) and at NumPyro's default otherwise; ``None`` always
            the default; or a mapping ``{name: table}`` of starting tables (pooled model).

    Warns:
        ConvergenceWarning: R-hat above 1.01, bulk or tail ESS below 400, or any divergence --
            with the figures.
        UserWarning: a table row without any data (its posterior is its prior), naming it.
    """
    from numpyro.infer import MCMC, NUTS

    s = (nuts or NutsSettings()).replace(**settings)
    prior, hierarchical = _population_prior(prior, hierarchical)
    if network.dynamic and not hierarchical:
        return _mcmc_dynamic(network, data, key, prior, tuple(latent), s, mask, trial_axes, progress, init)
    if hierarchical and subjects is None:
        raise ValueError("hierarchical model needs subjects: one label per trial")
    if hierarchical and not latent and trial_axes is None:
        # every family observed: the collapsed model, packed (one site per cardinality), which
        # compiles and runs faster than one site per table -- the same target
        return mcmc_folds(network, [(data, subjects, mask)], key, prior, nuts=s, progress=progress, stacklevel=3)[0]
    stats = _model.sufficient_stats(network, data, latent, subjects if hierarchical else None, mask, trial_axes)
    _warn_empty_rows(network, stats)
    alpha = prior.concentration(network)
    collapsed = hierarchical and not stats.latent_tables
    if hierarchical:
        fn = _model.collapsed_hierarchical_model if collapsed else _model.hierarchical_model
        kwargs = {"kappa_loc": s.kappa_loc, "kappa_scale": s.kappa_scale}
    else:
        fn, kwargs = _model.pooled_model, {}
    key, k_theta = jax.random.split(key)
    num_chains = s.num_chains
    chain_method = s.chains_on(jax.local_device_count())
    init_strategy = None
    if init == "auto" and stats.latent_tables and not hierarchical:
        init = em(network, data, key, prior, latent=latent, mask=mask, trial_axes=trial_axes).tables
    if isinstance(init, Mapping):
        init_strategy = _start_at(network, init)
    kernel = NUTS(fn, target_accept_prob=s.target_accept) if init_strategy is None else \
        NUTS(fn, target_accept_prob=s.target_accept, init_strategy=init_strategy)
    run = MCMC(kernel, num_warmup=s.num_warmup, num_samples=s.num_samples,
               num_chains=num_chains, chain_method=chain_method, progress_bar=progress)
    # float64: with thousands of counts per row the float32 rounding of the log density is
    # large enough to make NUTS shrink its step and hit the maximum tree depth (measured: 1023
    # leapfrog steps per draw in float32 vs 15 in float64 at 300 samples per trial)
    with _double_precision():
        run.run(key, stats, alpha, **kwargs)
        samples = run.get_samples(group_by_chain=True)
        theta = _model.draw_subject_tables(stats, samples, k_theta) if collapsed else {}
        theta = {k: np.asarray(v) for k, v in theta.items()}
        dims, coords = _model.dims_and_coords(network, hierarchical, stats.groups)
        idata = _inference_data(run, {k: v for k, v in dims.items() if not (collapsed and k.startswith("theta_"))},
                                coords)
    if collapsed:
        import xarray as xr

        for site, a in theta.items():
            d = ["chain", "draw"] + dims[site]
            idata.posterior[site] = xr.DataArray(a, dims=d,
                                                 coords={x: coords[x] for x in dims[site]})
    return _posterior(network, idata, hierarchical, stats.groups if hierarchical else (), prior.name, num_chains)


def _mcmc_dynamic(network, data, key, prior, latent, s, mask, trial_axes, progress, init) -> MCMCPosterior:
    """Pooled NUTS for a dynamic network: the forward algorithm's exact log likelihood, latent
    chains summed out (:func:`hbm.model.dynamic_pooled_model`); started at the EM estimate when
    something is latent (``init="auto"``), as for static networks."""
    from numpyro.infer import MCMC, NUTS

    from hbm import learn

    _check_latent(network, data, latent)
    alpha = prior.concentration(network)
    evidence = learn.dynamic_evidence(network, data, mask, trial_axes)
    if init == "auto":
        init = em(network, data, key, prior, latent=latent, mask=mask, trial_axes=trial_axes).tables if latent else None
    kwargs = {"target_accept_prob": s.target_accept}
    if isinstance(init, Mapping):
        kwargs["init_strategy"] = _start_at(network, init)
    chain_method = s.chains_on(jax.local_device_count())
    run = MCMC(NUTS(_model.dynamic_pooled_model, **kwargs), num_warmup=s.num_warmup, num_samples=s.num_samples,
               num_chains=s.num_chains, chain_method=chain_method, progress_bar=progress)
    with _double_precision():
        run.run(key, evidence, alpha)
        dims, coords = _model.dims_and_coords(network, False)
        idata = _inference_data(run, dims, coords)
    return _posterior(network, idata, False, (), prior.name, s.num_chains)


def _inference_data(run, dims, coords):
    """ArviZ InferenceData of a finished NumPyro run: the posterior draws and the sampler's
    statistics, as ``az.from_numpyro`` names them. Not ``az.from_numpyro`` itself: it traces the
    model once more to find observed sites (there are none: the likelihood is a ``factor``) and
    so draws every table from its prior op by op, one XLA compilation per table shape (28 s of
    a short pooled run with P latent under load)."""
    import arviz as az

    samples = {k: np.asarray(v) for k, v in run.get_samples(group_by_chain=True).items()}
    rename = {"potential_energy": "lp", "adapt_state.step_size": "step_size", "num_steps": "n_steps",
              "accept_prob": "acceptance_rate"}
    stats = {}
    for name, value in run.get_extra_fields(group_by_chain=True).items():
        if isinstance(value, (dict, tuple)):
            continue
        value = np.asarray(value)
        stats[rename.get(name, name)] = -value if name == "potential_energy" else value
        if name == "num_steps":
            stats["tree_depth"] = np.log2(value).astype(int) + 1
    return az.from_dict(posterior=samples, sample_stats=stats, dims=dims, coords=coords)


def _start_at(network: Network, init: Mapping):
    """NumPyro's start at the given tables (entries floored at 1e-4, rows renormalised)."""
    from numpyro.infer import init_to_value

    values = {}
    for n in network.names:
        t = np.clip(np.asarray(init[n], np.float64), 1e-4, None)
        values[f"theta_{n}"] = t / t.sum(-1, keepdims=True)
    return init_to_value(values=values)


def _check_latent(network: Network, data: Mapping, latent: Sequence[str]) -> None:
    present = [n for n in latent if n in data]
    if present:
        raise ValueError(f"latent variables {present} are in the data; leave them out")
    missing = [n for n in network.names if n not in data and n not in latent]
    if missing:
        raise ValueError(f"data lack {missing}, which are not declared latent")


def _posterior(network, idata, hierarchical, subjects, prior_name, num_chains, label="", stacklevel=3):
    idata.posterior.attrs.update({
        "hbm_network": json.dumps(to_spec(network)), "hbm_network_name": network.name,
        "hbm_hierarchical": int(hierarchical), "hbm_subjects": json.dumps(list(subjects)),
        "hbm_prior": prior_name})
    post = MCMCPosterior(network, idata, hierarchical, tuple(subjects), prior_name)
    d = post.diagnostics()
    if num_chains > 1 and (d["r_hat_max"] > RHAT_MAX or d["ess_bulk_min"] < ESS_MIN
                           or d["ess_tail_min"] < ESS_MIN or d["divergences"] > 0):
        warnings.warn(f"MCMC{label} may not have converged: max R-hat {d['r_hat_max']:.3f} (want <= {RHAT_MAX}), "
                      f"min bulk ESS {d['ess_bulk_min']:.0f}, min tail ESS {d['ess_tail_min']:.0f} "
                      f"(want >= {ESS_MIN}), {d['divergences']} divergences", ConvergenceWarning,
                      stacklevel=stacklevel)
    return post


def mcmc_folds(network: Network, parts: Sequence, key: jax.Array, prior: _priors.Prior | str = "uniform", *,
               nuts: NutsSettings | None = None, progress: bool = True, stacklevel: int = 2, **settings) -> list:
    """Hierarchical NUTS on several data sets at once -- e.g. the training sets of the
    leave-one-subject-out folds -- in a single run of the sampler.

    Every data set gets its own population tables and concentrations, and its own chains on its
    own collapsed hierarchical density (:func:`hbm.model.collapsed_hierarchical_batch_model` of
    that set alone; :func:`_nuts_per_part`), so each set's draws target exactly what :func:`mcmc`
    with ``hierarchical=True`` targets on that set alone. All sets' chains run in one compiled
    program: the compilation and the per-step overhead are paid once, and each set's trajectories
    are as long as its own posterior needs (a single NUTS run on the product of the densities
    made every set take the steps of the hardest: 26.6 leapfrog steps a draw against 15.8 on the
    demo's seven training sets).

    Args:
        parts: a sequence of ``(data, subjects)`` or ``(data, subjects, mask)``: fully labelled
            codes as for :func:`mcmc`, one subject label per trial, optional sample validity.
        prior: pseudo-counts on the population rows (``"hierarchical"``: its base prior).
        nuts, settings: as for :func:`mcmc`.

    Returns:
        One :class:`MCMCPosterior` per part, each with its own diagnostics (a
        :class:`ConvergenceWarning` names the part that misses them).
    """
    import arviz as az

    s = (nuts or NutsSettings()).replace(**settings)
    prior, _ = _population_prior(prior, True)
    if not parts:
        raise ValueError("mcmc_folds needs at least one data set")
    stats = []
    for i, part in enumerate(parts):
        if len(part) not in (2, 3):
            raise ValueError(f"part {i}: expected (data, subjects) or (data, subjects, mask), got {len(part)} items")
        data, subjects, mask = (tuple(part) + (None,))[:3]
        st = _model.sufficient_stats(network, data, (), np.asarray(subjects), mask)
        _warn_empty_rows(network, st)
        stats.append(st)
    n_groups = max(st.n_groups for st in stats)

    def padded(c):
        return np.concatenate([c, np.zeros((n_groups - c.shape[0],) + c.shape[1:])]) if c.shape[0] < n_groups else c

    packing = _model.Packing.of(network)
    counts = packing.pack({n: np.stack([padded(st.counts[n]) for st in stats]) for n in network.names}, lead=2)
    alpha = packing.pack(prior.concentration(network))
    num_chains = s.num_chains
    chain_method = s.chains_on(jax.local_device_count())
    key, k_theta = jax.random.split(key)
    with _double_precision():
        raw, diverging = _nuts_per_part(counts, alpha, packing.table_index, len(network), key, s, chain_method,
                                        progress)
        mus = packing.unpack({k: raw[f"mu_card{k}"] for k in packing.cards}, network)
        samples = {f"mu_{n}": mus[n] for n in network.names}
        samples.update({f"kappa_{n}": raw["kappa"][..., j] for j, n in enumerate(network.names)})
        # every part's subject tables from their exact conditional Dirichlet(kappa mu + counts_s),
        # one log-gamma draw per cardinality for all parts at once (few, large operations)
        theta_packed = {}
        for kc, kk in zip(packing.cards, jax.random.split(k_theta, len(packing.cards))):
            kap = raw["kappa"][..., packing.table_index[kc]][..., None]  # (chain, draw, part, rows, 1)
            a = kap * raw[f"mu_card{kc}"] + _model.CONCENTRATION_FLOOR
            a = a[:, :, :, None] + counts[kc][None, None]                 # (chain, draw, part, group, rows, k)
            theta_packed[kc] = np.asarray(dirichlet_draws(kk, a))
        thetas = packing.unpack(theta_packed, network)
        out = []
        for i, st in enumerate(stats):
            own = {name: v[:, :, i] for name, v in samples.items()}
            theta = {f"theta_{name}": t[:, :, i, :st.n_groups] for name, t in thetas.items()}
            dims, coords = _model.dims_and_coords(network, True, st.groups)
            idata = az.from_dict(posterior={**own, **theta}, sample_stats={"diverging": diverging[:, :, i]},
                                 dims=dims, coords=coords)
            out.append(_posterior(network, idata, True, st.groups, prior.name, num_chains,
                                  label=f" (part {i})" if len(stats) > 1 else "", stacklevel=stacklevel + 1))
    return out


def _nuts_per_part(counts, alpha, table_index, n_tables: int, key: jax.Array, s: NutsSettings, chain_method: str,
                   progress: bool) -> tuple[dict, np.ndarray]:
    """NUTS on every part of :func:`hbm.model.collapsed_hierarchical_batch_model` separately:
    each part's chains run on that part's density alone, with their own step size, mass matrix
    and trajectories, all parts and chains in one compiled program (``vmap``; with
    ``chain_method="parallel"``, the chains split over that many devices, ``shard_map``).

    Why not one NUTS run on the product density (as NumPyro's ``MCMC`` would run it): a
    trajectory of the product must suit every part at once -- one step size for all, a tree as
    deep as the part that needs the deepest -- so on the demo's seven training sets it took
    26.6 leapfrog steps a draw where the parts alone take 15.8 (docs/architecture.md, "NUTS per
    part"). The draws target each part's posterior exactly as before.

    The program is built once per network structure and settings (:func:`_nuts_program`) and
    kept, so a second fit of the same shapes in a process neither traces NUTS again (seconds)
    nor looks up its compilation.

    Returns ``({"kappa": (chain, draw, part, n_tables), "mu_card<k>": (chain, draw, part, rows,
    k)}, diverging (chain, draw, part))`` as numpy arrays. Chain ``c`` of part ``p`` runs on
    ``split(fold_in(key, p), chains)[c]``, started uniformly in (-2, 2) in the unconstrained
    space (NumPyro's ``init_to_uniform``): a part's draws do not depend on the other parts."""
    if chain_method not in ("vectorized", "parallel", "sequential"):   # sequential: run vectorised here
        raise ValueError(f"chain_method must be 'vectorized', 'parallel' or 'sequential', got {chain_method!r}")
    n_parts = next(iter(counts.values())).shape[0]
    n_chains, total = int(s.num_chains), int(s.num_warmup) + int(s.num_samples)
    devices = jax.local_devices()
    sharded = chain_method == "parallel" and n_chains > 1 and len(devices) >= n_chains
    if chain_method == "parallel" and n_chains > 1 and not sharded:   # as NumPyro's MCMC: run anyway, say so
        warnings.warn(f"chain_method='parallel' needs {n_chains} devices, there are {len(devices)}; "
                      f"the chains run vectorised on one", UserWarning, stacklevel=4)
    index = tuple((int(k), tuple(int(i) for i in np.asarray(v))) for k, v in sorted(table_index.items()))
    program, bar_of = _nuts_program(index, int(n_tables), int(s.num_warmup), int(s.num_samples), n_chains,
                                    float(s.target_accept), float(s.kappa_loc), float(s.kappa_scale),
                                    tuple(devices[:n_chains]) if sharded else None, bool(progress))
    cs = {k: jnp.asarray(v) for k, v in counts.items()}
    al = {k: jnp.asarray(v) for k, v in alpha.items()}
    keys = jnp.stack([jax.random.split(jax.random.fold_in(key, i), n_chains) for i in range(n_parts)], axis=1)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=total, desc=f"NUTS, {n_parts} part{'s' if n_parts > 1 else ''} x {n_chains} chains",
                   unit="it")
    bar_of["bar"] = bar   # the program's callbacks feed whichever bar is here (display only)
    try:
        z, div = program(keys, cs, al)
        out = {n: np.asarray(v) for n, v in z.items()}
        div = np.asarray(div)
        if bar is not None:
            bar.update(total - bar.n)
    finally:
        if bar is not None:
            bar.close()
        if bar_of.get("bar") is bar:   # another call's bar, set meanwhile, is left to that call
            bar_of["bar"] = None
    return out, div


@functools.lru_cache(maxsize=16)
def _nuts_program(index: tuple, n_tables: int, n_warm: int, n_keep: int, n_chains: int, target_accept: float,
                  kappa_loc: float, kappa_scale: float, devices: tuple | None, progress: bool):
    """:func:`_nuts_per_part`'s compiled program ``(keys (chains, parts), counts, alpha) ->
    (draws, diverging)`` for one network structure (``index``: the packed rows' tables, as
    sorted ``(cardinality, table indices)`` pairs) and one set of settings, and the holder of
    its progress bar (``{"bar": tqdm or None}``, set by the caller around each call). ``jit``
    traces it again only for new shapes (another number of parts or subjects)."""
    from numpyro import handlers
    from numpyro.distributions.transforms import biject_to
    from numpyro.infer.hmc import hmc
    from numpyro.infer.util import potential_energy

    from hbm import shard

    model = _model.collapsed_hierarchical_batch_model
    table_index = {k: np.asarray(v, np.int32) for k, v in index}
    kw = {"kappa_loc": kappa_loc, "kappa_scale": kappa_scale}
    total = n_warm + n_keep
    every = max(1, total // 20)
    sharded = devices is not None
    bar_of = {"bar": None}

    def args(c, alpha):  # one part's counts {k: (groups, rows, k)} as the batch model's arguments
        return ({k: v[None] for k, v in c.items()}, alpha, table_index, n_tables)

    def tick(i):  # the bar shows the iterations done (callbacks can arrive out of order)
        bar = bar_of["bar"]
        if bar is not None:
            bar.update(max(0, min(int(i) + 1, total) - bar.n))

    def run(keys, c, alpha):  # keys (chains, parts)
        # the kernels made per trace: NumPyro's keep a reference to the potential they last built,
        # which would otherwise keep a trace's values alive with the kept program
        init_kernel, sample_kernel = hmc(
            potential_fn_gen=lambda c, alpha: (lambda z: potential_energy(model, args(c, alpha), kw, z)),
            algo="NUTS")
        supports = {}

        def unconstrained(one):  # traced abstractly: the sites' supports and unconstrained shapes
            tr = handlers.trace(handlers.seed(model, 0)).get_trace(*args(one, alpha), **kw)
            supports.update({n: site["fn"].support for n, site in tr.items()
                             if site["type"] == "sample" and not site["is_observed"]})
            return {n: biject_to(supports[n]).inv(tr[n]["value"]) for n in supports}

        one = {k: jax.ShapeDtypeStruct(v.shape[1:], v.dtype) for k, v in c.items()}
        shapes = {n: v.shape for n, v in jax.eval_shape(unconstrained, one).items()}
        sites = sorted(shapes)
        # chains x parts as one axis, chain-major, each entry with its part's counts: one vmap
        # (under a vmap of a vmap, tracing NUTS took 6.2 s against 3.3 s on the demo's shapes)
        n_c, n_p = keys.shape[:2]
        keys = keys.reshape((n_c * n_p,) + keys.shape[2:])
        c = {k: jnp.broadcast_to(v[None], (n_c,) + v.shape).reshape((n_c * n_p,) + v.shape[1:]) for k, v in c.items()}

        def start(k, cc):
            k0, k1 = jax.random.split(k)
            z0 = {n: jax.random.uniform(kk, shapes[n], minval=-2.0, maxval=2.0)
                  for n, kk in zip(sites, jax.random.split(k0, len(sites)))}
            return init_kernel(z0, n_warm, target_accept_prob=target_accept, model_args=(cc, alpha), rng_key=k1)

        state = jax.vmap(start)(keys, c)

        def step(state, i):
            state = jax.vmap(lambda st, cc: sample_kernel(st, model_args=(cc, alpha)))(state, c)
            if progress:   # one device reports (under shard_map every device would)
                first = jax.lax.axis_index("chain") == 0 if sharded else True
                jax.lax.cond((i % every == every - 1) & first, lambda: jax.debug.callback(tick, i), lambda: None)
            return state, (state.z, state.diverging)

        # one loop over warmup and draws (traced once: tracing NUTS takes seconds); the warmup's kept out
        _, (z, div) = jax.lax.scan(step, state, jnp.arange(n_warm + n_keep))   # (iteration, chain x part, ...)

        def back(v):  # (draw, chain x part, ...) -> (chain, draw, part, ...)
            return jnp.moveaxis(v[n_warm:].reshape((n_keep, n_c, n_p) + v.shape[2:]), 0, 1)

        return {n: biject_to(supports[n])(back(v))[:, :, :, 0] for n, v in z.items()}, back(div)

    if sharded:
        from jax.sharding import PartitionSpec

        split, whole = PartitionSpec("chain"), PartitionSpec()
        return jax.jit(shard.shard_map(run, list(devices), "chain", (split, whole, whole), (split, split))), bar_of
    return jax.jit(run), bar_of


def load_posterior(path):
    """Read a posterior written by ``save`` of :class:`hbm.learn.DirichletPosterior` or of
    :class:`MCMCPosterior`, whichever the file holds."""
    import xarray as xr

    from hbm import learn

    try:
        with xr.open_dataset(str(path), engine="h5netcdf") as ds:
            kind = ds.attrs.get("hbm_kind")
    except (OSError, ValueError):
        kind = None
    if kind == learn.DirichletPosterior.KIND:
        return learn.DirichletPosterior.load(path)
    return MCMCPosterior.load(path)


def table_draws(posterior, key: jax.Array, n: int, subject: str | None = None) -> dict:
    """``n`` table draws ``{name: (n, ...)}`` from any posterior: Dirichlet draws of a conjugate
    posterior; MCMC draws (thinned evenly to ``n`` where there are more); for the hierarchical
    model a known ``subject``'s tables or, by default, ``n`` of a *new* subject's (several per
    posterior draw of ``mu, kappa`` when ``n`` exceeds the number of draws)."""
    from hbm import learn

    if isinstance(posterior, learn.DirichletPosterior):
        if subject is not None:
            raise ValueError("a pooled posterior has no subject-level tables")
        return posterior.sample(key, n)
    if posterior.hierarchical and subject is None:
        # one new-subject draw per posterior draw and round, as many rounds as it takes
        total = posterior.idata.posterior.sizes["chain"] * posterior.idata.posterior.sizes["draw"]
        rounds = [posterior.tables(key=k) for k in jax.random.split(key, -(-int(n) // total))]
        return {name: jnp.concatenate([r[name] for r in rounds])[:n] for name in posterior.network.names}
    tabs = posterior.tables(subject)
    total = next(iter(tabs.values())).shape[0]
    idx = np.linspace(0, total - 1, min(n, total)).round().astype(int)
    return {name: jnp.asarray(t)[idx] for name, t in tabs.items()}


def _warn_empty_rows(network: Network, stats) -> None:
    for n, empty in stats.empty_rows().items():
        if empty.any():
            idx = tuple(int(i) for i in np.argwhere(empty)[0])
            row = ", ".join(f"{p}={network[p].states[i]}" for p, i in zip(network.parents(n), idx))
            warnings.warn(f"table {n!r}: {int(empty.sum())} row(s) without data, e.g. [{row or 'root'}]; "
                          f"their posterior is the prior", UserWarning, stacklevel=3)


@dataclass(frozen=True)
class EMResult:
    """Tables at a (local) maximum of the posterior, and the log posterior at each iteration."""

    tables: dict
    log_posterior: tuple
    converged: bool


def em(network: Network, data: Mapping[str, object], key: jax.Array, prior: _priors.Prior | str = "informative", *,
       latent: Sequence[str], n_iter: int = 500, tol: float = 1e-9, mask=None,
       trial_axes: int | None = None) -> EMResult:
    """Point estimate with latent variables by EM, on sufficient statistics.

    E-step: the posterior of the latent variables for each distinct observed combination (their
    Markov blanket is observed), in float64. M-step: the posterior mode
    ``(alpha - 1 + expected counts)`` per row where every alpha >= 1, else the posterior mean
    ``alpha + expected counts``. The start is the prior mean perturbed by a draw from ``key``.
    The log posterior (up to a constant; ``log_posterior`` holds it before each update) never
    decreases for the mode update.

    A dynamic network (lagged parents): the E-step is forward-backward over the latent chains,
    computed as the gradient of the exact forward algorithm (:func:`hbm.learn.expected_counts`,
    float64), per trial rather than per distinct combination.
    """
    prior = _priors.get(prior)
    alpha = prior.concentration(network)
    if network.dynamic:
        return _em_dynamic(network, data, alpha, _em_start(network, alpha, key), tuple(latent), n_iter, tol,
                           mask, trial_axes)
    stats = _model.sufficient_stats(network, data, latent, None, mask, trial_axes)
    _warn_empty_rows(network, stats)
    tables = _em_start(network, alpha, key)
    latent = tuple(latent)
    lat_configs = list(itertools.product(*(range(network[v].card) for v in latent)))
    combos = {v: stats.combos[:, j] for j, v in enumerate(stats.combo_vars)}
    weights = stats.combo_counts[0]
    family_index = []  # per latent configuration: each latent table's entry index per combo
    for lat in lat_configs:
        values = dict(combos)
        values.update({v: np.full(len(weights), s) for v, s in zip(latent, lat)})
        family_index.append({n: tuple(values[x] for x in network.parents(n) + (n,)) for n in stats.latent_tables})
    trace = []
    converged = False
    for _ in range(n_iter):
        # E-step in float64: posterior of the latent configuration for each observed combination
        logs = {n: np.log(np.maximum(tables[n], 1e-300)) for n in network.names}
        logw = np.stack([sum(logs[n][fi[n]] for n in stats.latent_tables) for fi in family_index], axis=-1) \
            if len(weights) else np.zeros((0, len(lat_configs)))
        top = logw.max(-1, keepdims=True) if len(weights) else logw
        lse = (top + np.log(np.exp(logw - top).sum(-1, keepdims=True)))[..., 0] if len(weights) else np.zeros(0)
        q = np.exp(logw - lse[:, None]) if len(weights) else logw
        loglik = float(np.sum(weights * lse)) + sum(float(np.sum(stats.counts[n][0] * logs[n])) for n in stats.counts)
        logprior = sum(float(np.sum((alpha[n] - 1) * logs[n])) for n in network.names)
        trace.append(loglik + logprior)
        if len(trace) > 1 and abs(trace[-1] - trace[-2]) < tol * max(1.0, abs(trace[-1])):
            converged = True
            break
        expected = {n: stats.counts[n][0].copy() for n in stats.counts}
        for n in stats.latent_tables:
            expected[n] = np.zeros(network.table_shape(n))
        for j, fi in enumerate(family_index):
            for n in stats.latent_tables:
                np.add.at(expected[n], fi[n], weights * q[:, j])
        tables = _m_step(network, alpha, expected)
    return EMResult({n: jnp.asarray(t, dtype=jnp.float32) for n, t in tables.items()}, tuple(trace), converged)


def _em_start(network: Network, alpha, key) -> dict:
    """The prior mean, each entry perturbed by a factor in [0.9, 1.1] drawn from ``key``."""
    tables = {}
    for k, n in zip(jax.random.split(key, len(network)), network.names):
        noise = np.asarray(jax.random.uniform(k, alpha[n].shape, jnp.float32, minval=0.9, maxval=1.1))
        t = alpha[n] / alpha[n].sum(-1, keepdims=True) * noise
        tables[n] = t / t.sum(-1, keepdims=True)
    return tables


def _m_step(network: Network, alpha, expected) -> dict:
    """Posterior mode row by row (the mean where some alpha < 1)."""
    new = {}
    for n in network.names:
        a = alpha[n] + expected[n]
        mode_ok = np.all(alpha[n] >= 1, axis=-1, keepdims=True)
        m = np.where(mode_ok, a - 1, a)
        sm = m.sum(-1, keepdims=True)
        new[n] = np.where(sm > 0, m / np.where(sm > 0, sm, 1), 1.0 / a.shape[-1])
    return new


def _em_dynamic(network, data, alpha, tables, latent, n_iter, tol, mask, trial_axes) -> EMResult:
    """EM for a dynamic network: the E-step is forward-backward, as the gradient of the exact
    forward algorithm's log likelihood (:func:`hbm.learn.expected_counts`)."""
    from hbm import learn

    _check_latent(network, data, latent)
    trace, converged = [], False
    for _ in range(n_iter):
        expected, loglik = learn.expected_counts(network, tables, data, mask=mask, trial_axes=trial_axes)
        logs = {n: np.log(np.maximum(np.asarray(tables[n], np.float64), 1e-300)) for n in network.names}
        trace.append(loglik + sum(float(np.sum((alpha[n] - 1) * logs[n])) for n in network.names))
        if len(trace) > 1 and abs(trace[-1] - trace[-2]) < tol * max(1.0, abs(trace[-1])):
            converged = True
            break
        tables = _m_step(network, alpha, expected)
    return EMResult({n: jnp.asarray(t, dtype=jnp.float32) for n, t in tables.items()}, tuple(trace), converged)


def fit(network: Network, data: Mapping[str, object], prior: str | _priors.Prior = "uniform", *,
        key: jax.Array | None = None, latent: Sequence[str] = (), subjects=None, **mcmc_kwargs):
    """One interface over the named priors (:mod:`hbm.priors`).

    A hierarchical prior runs NUTS on the subject-level model (needs ``subjects`` and ``key``);
    any other prior gives the exact conjugate posterior when nothing is ``latent``, else NUTS
    on the pooled model with the latent variables summed out. ``mcmc_kwargs`` go to
    :func:`mcmc` (``nuts=``, ``mask=``, ``num_warmup=``, ...).

    Returns:
        :class:`hbm.learn.DirichletPosterior` or :class:`MCMCPosterior`; both have
        ``.sample``-style access to table draws (``sample(key, n)`` / ``tables(...)``).
    """
    from hbm import learn

    prior = _priors.get(prior)
    if prior.hierarchical:
        if key is None:
            raise ValueError("prior 'hierarchical' runs MCMC: pass key=jax.random.key(...)")
        return mcmc(network, data, key, prior, latent=latent, subjects=subjects, **mcmc_kwargs)
    if not latent:
        return learn.conjugate(network, data, prior)
    if key is None:
        raise ValueError("a latent variable needs MCMC: pass key=jax.random.key(...)")
    return mcmc(network, data, key, prior, latent=latent, **mcmc_kwargs)


PRIORS = _priors.NAMES
