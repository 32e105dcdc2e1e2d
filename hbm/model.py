"""The factorised joint of a network as a NumPyro model, generated from the spec.

Every row of every table gets a Dirichlet prior; the data enter through sufficient statistics,
so the cost of one log-density evaluation does not grow with the number of samples:

* a table whose family (the variable and its parents) is fully observed contributes
  ``sum(counts * log theta)`` -- exactly the categorical likelihood of the data;
* tables that involve *latent* sample-level variables (the power level P, usually unlabelled)
  contribute ``sum_c n_c log sum_latent prod(theta)`` over the distinct combinations ``c`` of the
  observed variables in those tables, P summed out exactly by the same variable-elimination code
  as :mod:`hbm.infer`.

Two structures:

* pooled (``subjects=None``): ``theta_X[pa] ~ Dirichlet(alpha_X[pa])``; site ``theta_X`` with
  dims ``(*parents, X)``.
* hierarchical: population tables ``mu_X[pa] ~ Dirichlet(alpha_X[pa])``, a concentration per
  table ``kappa_X ~ LogNormal(log(kappa_loc), kappa_scale)``, and subject tables
  ``theta_X[s, pa] ~ Dirichlet(kappa_X * mu_X[pa])``; sites ``mu_X``, ``kappa_X``, ``theta_X``
  (dims ``(subject, *parents, X)``). A new subject's tables are ``Dirichlet(kappa * mu)`` draws.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist

from hbm.infer import _eliminate, _gather
from hbm.learn import prepare
from hbm.special import lgamma
from hbm.networks import Network
from hbm.tables import dirichlet_draws

#: Added to ``kappa * mu`` so that no subject-level Dirichlet concentration is exactly zero.
CONCENTRATION_FLOOR = 1e-6
#: Hyperprior of the per-table concentration kappa: LogNormal(log(KAPPA_LOC), KAPPA_SCALE) -- a
#: median of 20 pseudo-observations per row, with subjects from near-identical (kappa ~ 150,
#: +2 sd) to very different (kappa ~ 3, -2 sd).
KAPPA_LOC = 20.0
KAPPA_SCALE = 1.0


@dataclass(frozen=True)
class Stats:
    """Sufficient statistics, per group (subject), of data for a network.

    Attributes:
        network: the network.
        groups: group labels (subjects), or ``("all",)`` when pooled.
        latent: names of latent sample-level variables.
        counts: ``{name: (n_groups, *table_shape)}`` for tables whose family is fully observed.
        latent_tables: tables whose factor involves a latent variable.
        combo_vars: observed variables read by ``latent_tables``.
        combos: ``(n_combos, len(combo_vars))`` distinct observed combinations.
        combo_counts: ``(n_groups, n_combos)`` how often each occurs, per group.
    """

    network: Network
    groups: tuple
    latent: tuple
    counts: dict
    latent_tables: tuple
    combo_vars: tuple
    combos: np.ndarray
    combo_counts: np.ndarray

    @property
    def n_groups(self) -> int:
        return len(self.groups)

    def empty_rows(self) -> dict:
        """``{name: boolean (*parent cards)}``: rows of fully observed tables with no data at all."""
        return {n: c.sum(axis=(0, -1)) == 0 for n, c in self.counts.items()}


def sufficient_stats(network: Network, data: Mapping[str, object], latent: Sequence[str] = (),
                     subjects=None, mask=None, trial_axes: int | None = None) -> Stats:
    """Counts of ``data`` for the NumPyro model.

    Args:
        data: name -> codes as for :func:`hbm.learn.conjugate`; ``latent`` variables are absent.
        latent: sample-level variables that are not observed (e.g. ``("P",)``).
        subjects: optional ``(n_trials,)`` labels; one group of counts per distinct label (sorted).
    """
    latent = tuple(latent)
    if network.dynamic:
        return _dynamic_stats(network, data, latent, subjects, mask, trial_axes)
    for n in latent:
        if n not in network:
            raise ValueError(f"latent: unknown variable {n!r}")
        if network.plate(n) != "sample":
            raise ValueError(f"latent: {n!r} is trial-level; only sample-level variables can be latent")
        if n in data:
            raise ValueError(f"variable {n!r} is declared latent but present in the data")
    observed = tuple(n for n in network.names if n not in latent)
    codes, mask, trial_shape, sample_shape = prepare(network, data, mask, trial_axes, require=observed)
    full = trial_shape + sample_shape
    if subjects is None:
        groups, gidx = ("all",), np.zeros(trial_shape, int)
    else:
        s = np.asarray(subjects)
        if s.shape != trial_shape:
            raise ValueError(f"subjects has shape {s.shape}, expected one label per trial {trial_shape}")
        groups, gidx = np.unique(s, return_inverse=True)
        groups, gidx = tuple(str(g) for g in groups), gidx.reshape(trial_shape)
    n_groups = len(groups)

    def per_sample(n):
        a = codes[n]
        if network.plate(n) == "trial" and sample_shape:
            a = np.broadcast_to(a.reshape(trial_shape + (1,) * len(sample_shape)), full)
        return a

    g_sample = np.broadcast_to(gidx.reshape(trial_shape + (1,) * len(sample_shape)), full)
    w = None if mask is None else mask
    latent_tables = tuple(n for n in network.names
                          if any(x in latent for x in network.parents(n) + (n,)))
    counts = {}
    for v in network.variables:
        if v.name in latent_tables:
            continue
        names = v.parents + (v.name,)
        shape = network.table_shape(v.name)
        if v.plate == "trial":
            arrays, g, wt = [codes[n] for n in names], gidx, None
        else:
            arrays, g, wt = [per_sample(n) for n in names], g_sample, w
        flat = np.ravel_multi_index((g.ravel(),) + tuple(a.ravel() for a in arrays), (n_groups,) + shape)
        c = np.bincount(flat, weights=None if wt is None else wt.ravel().astype(float),
                        minlength=n_groups * int(np.prod(shape)))
        counts[v.name] = c.astype(np.float64).reshape((n_groups,) + shape)
    combo_vars = tuple(sorted({x for n in latent_tables for x in network.parents(n) + (n,) if x not in latent}))
    if latent_tables:
        rows = np.stack([per_sample(n).ravel() for n in combo_vars], axis=1) if combo_vars else \
            np.zeros((int(np.prod(full)), 0), int)
        keep = np.ones(len(rows), bool) if w is None else w.ravel()
        combos, inverse = np.unique(rows[keep], axis=0, return_inverse=True)
        inverse = inverse.ravel()
        cc = np.zeros((n_groups, len(combos)))
        np.add.at(cc, (g_sample.ravel()[keep], inverse), 1.0)
    else:
        combos, cc = np.zeros((0, 0), int), np.zeros((n_groups, 0))
    return Stats(network, groups, latent, counts, latent_tables, combo_vars, combos.astype(np.int32), cc)


def _dynamic_stats(network, data, latent, subjects, mask, trial_axes) -> Stats:
    """A dynamic network's counts per subject (:func:`hbm.learn.counts`: transitions along time),
    which are sufficient statistics when nothing is latent."""
    from hbm.learn import counts

    if latent:
        raise ValueError(f"the NumPyro model of the dynamic network {network.name!r} ({network.lag_links}) with latent "
                         f"{list(latent)}: a latent chain has no sufficient statistics smaller than the sequences; "
                         f"the pooled model sums it out by the forward algorithm (hbm.fit.mcmc without subjects), "
                         f"the hierarchical one is not built yet")
    if trial_axes not in (None, 1):
        raise ValueError(f"a dynamic network's counts per subject take one trial axis, got trial_axes={trial_axes}")
    n_trials = len(np.asarray(data[network.in_plate("trial")[0]] if network.in_plate("trial")
                              else data[network.names[0]]))
    if subjects is None:
        groups, gidx = ("all",), np.zeros(n_trials, int)
    else:
        s = np.asarray(subjects)
        if s.shape != (n_trials,):
            raise ValueError(f"subjects has shape {s.shape}, expected one label per trial ({n_trials},)")
        groups, gidx = np.unique(s, return_inverse=True)
        groups = tuple(str(g) for g in groups)
    per = [counts(network, {n: np.asarray(a)[gidx == g] for n, a in data.items()},
                  mask=None if mask is None else np.asarray(mask)[gidx == g]) for g in range(len(groups))]
    stacked = {n: np.stack([c[n] for c in per]) for n in network.names}
    return Stats(network, groups, (), stacked, (), (), np.zeros((0, 0), np.int32), np.zeros((len(groups), 0)))


def log_likelihood(stats: Stats, log_theta: Mapping[str, jax.Array], group: int | None = None) -> jax.Array:
    """``log p(data | tables)`` from sufficient statistics, for one group's tables (or, with
    ``group=None`` and a leading group axis on every table, summed over groups)."""
    if group is None:
        per_group = jax.vmap(lambda lt, g: _group_loglik(stats, lt, g))(
            log_theta, jnp.arange(stats.n_groups))
        return per_group.sum()
    return _group_loglik(stats, log_theta, group)


def _group_loglik(stats: Stats, log_theta, g):
    ll = 0.0
    for n, c in stats.counts.items():
        ll = ll + jnp.sum(jnp.asarray(c)[g] * log_theta[n])
    if stats.latent_tables and stats.combos.shape[0]:
        observed = {v: jnp.asarray(stats.combos[:, j]) for j, v in enumerate(stats.combo_vars)}
        factors = [_gather(stats.network, n, log_theta[n], observed, 1) for n in stats.latent_tables]
        per_combo = _eliminate(factors, (), stats.network.cards, 1).reshape(-1)
        ll = ll + jnp.sum(jnp.asarray(stats.combo_counts)[g] * per_combo)
    return ll


def _safe_log(p):
    return jnp.log(jnp.clip(p, jnp.finfo(p.dtype).tiny, 1.0))


def pooled_model(stats: Stats, alpha: Mapping[str, np.ndarray]):
    """NumPyro model: one set of tables for all data, Dirichlet(alpha) on every row."""
    net = stats.network
    log_theta = {}
    for v in net.variables:
        theta = numpyro.sample(f"theta_{v.name}", dist.Dirichlet(jnp.asarray(alpha[v.name])))
        log_theta[v.name] = _safe_log(theta)
    counts_all = Stats(net, ("all",), stats.latent, {n: c.sum(0, keepdims=True) for n, c in stats.counts.items()},
                       stats.latent_tables, stats.combo_vars, stats.combos,
                       stats.combo_counts.sum(0, keepdims=True))
    numpyro.factor("loglik", _group_loglik(counts_all, log_theta, 0))


def dynamic_pooled_model(evidence, alpha: Mapping[str, np.ndarray]):
    """NumPyro model of a dynamic network: Dirichlet(alpha) on every row, and the data's exact
    log likelihood by the forward algorithm (latent chains summed out), per trial -- a dynamic
    network's sufficient statistics are the sequences themselves.
    ``evidence``: :func:`hbm.learn.dynamic_evidence`."""
    from hbm.learn import dynamic_log_likelihood

    net = evidence.key[0]
    theta = {v.name: numpyro.sample(f"theta_{v.name}", dist.Dirichlet(jnp.asarray(alpha[v.name])))
             for v in net.variables}
    theta = {n: jnp.clip(t, jnp.finfo(t.dtype).tiny, 1.0) for n, t in theta.items()}
    numpyro.factor("loglik", dynamic_log_likelihood(evidence.key)(theta, *evidence.arrays))


def hierarchical_model(stats: Stats, alpha: Mapping[str, np.ndarray], kappa_loc: float = KAPPA_LOC,
                       kappa_scale: float = KAPPA_SCALE):
    """NumPyro model: subject tables Dirichlet(kappa * mu) around population tables mu."""
    net = stats.network
    log_theta = {}
    for v in net.variables:
        mu = numpyro.sample(f"mu_{v.name}", dist.Dirichlet(jnp.asarray(alpha[v.name])))
        kappa = numpyro.sample(f"kappa_{v.name}", dist.LogNormal(jnp.log(kappa_loc), kappa_scale))
        with numpyro.plate("subject", stats.n_groups, dim=-(mu.ndim)):
            theta = numpyro.sample(f"theta_{v.name}", dist.Dirichlet(kappa * mu + CONCENTRATION_FLOOR))
        log_theta[v.name] = _safe_log(theta)
    numpyro.factor("loglik", log_likelihood(stats, log_theta))


def collapsed_hierarchical_model(stats: Stats, alpha: Mapping[str, np.ndarray], kappa_loc: float = KAPPA_LOC,
                                 kappa_scale: float = KAPPA_SCALE):
    """The hierarchical model with the subject tables integrated out analytically.

    With every family observed, ``p(counts_s | mu, kappa) = prod_rows B(kappa mu + n) / B(kappa mu)``
    (Dirichlet-multinomial), so NUTS samples only ``mu`` and ``kappa`` -- no funnel between
    kappa and the subject tables -- and the subject tables are drawn afterwards, exactly, from
    their conditional ``Dirichlet(kappa mu + counts_s)`` (:func:`draw_subject_tables`).
    Only for statistics without latent tables.
    """
    if stats.latent_tables:
        raise ValueError("the collapsed model needs every family observed; use hierarchical_model")
    ll = 0.0
    for v in stats.network.variables:
        mu = numpyro.sample(f"mu_{v.name}", dist.Dirichlet(jnp.asarray(alpha[v.name])))
        kappa = numpyro.sample(f"kappa_{v.name}", dist.LogNormal(jnp.log(kappa_loc), kappa_scale))
        c = jnp.asarray(stats.counts[v.name])  # (groups, *rows, card)
        a = kappa * mu + CONCENTRATION_FLOOR
        ll = ll + jnp.sum(lgamma(a.sum(-1)) - lgamma(a.sum(-1) + c.sum(-1)))
        ll = ll + jnp.sum(lgamma(a + c) - lgamma(a))
    numpyro.factor("loglik", ll)


@dataclass(frozen=True)
class Packing:
    """Rows of all tables of one cardinality packed into one array, so that a model has one
    Dirichlet site per cardinality instead of one per table: fewer, larger operations, which
    compile and run much faster for the small tables of a grasp network.

    Attributes:
        names: table names in network order (kappa index).
        cards: the distinct cardinalities, ascending.
        members: per cardinality, ``(name, first row, n_rows)`` of each table packed there.
        table_index: per cardinality, ``(n_rows,)`` the table (index into ``names``) of each row.
    """

    names: tuple
    cards: tuple
    members: dict
    table_index: dict

    @classmethod
    def of(cls, network: Network) -> "Packing":
        members, index = {}, {}
        for i, n in enumerate(network.names):
            k = network[n].card
            rows = int(np.prod(network.table_shape(n)[:-1]))
            start = sum(m[2] for m in members.get(k, []))
            members.setdefault(k, []).append((n, start, rows))
            index.setdefault(k, []).extend([i] * rows)
        cards = tuple(sorted(members))
        return cls(tuple(network.names), cards, {k: tuple(members[k]) for k in cards},
                   {k: np.asarray(index[k], np.int32) for k in cards})

    def pack(self, arrays: Mapping[str, np.ndarray], lead: int = 0) -> dict:
        """``{card: (*lead, rows, card)}`` from per-table arrays ``(*lead, *table_shape)``."""
        out = {}
        for k in self.cards:
            parts = []
            for n, _, rows in self.members[k]:
                a = np.asarray(arrays[n])
                parts.append(a.reshape(a.shape[:lead] + (rows, k)))
            out[k] = np.concatenate(parts, axis=lead)
        return out

    def unpack(self, packed: Mapping[int, np.ndarray], network: Network) -> dict:
        """Inverse of :meth:`pack` on arrays ``(..., rows, card)``."""
        out = {}
        for k in self.cards:
            a = np.asarray(packed[k])
            for n, start, rows in self.members[k]:
                out[n] = a[..., start:start + rows, :].reshape(a.shape[:-2] + network.table_shape(n))
        return out


def collapsed_hierarchical_batch_model(counts: Mapping[int, np.ndarray], alpha: Mapping[int, np.ndarray],
                                       table_index: Mapping[int, np.ndarray], n_tables: int,
                                       kappa_loc: float = KAPPA_LOC, kappa_scale: float = KAPPA_SCALE):
    """Several independent collapsed hierarchical models in one, on :class:`Packing` arrays:
    ``counts[k]`` is ``(n_batch, n_groups, rows, k)``, ``alpha[k]`` ``(rows, k)``. Each batch
    member (e.g. a cross-validation fold) has its own population rows ``mu_card<k>``
    ``(n_batch, rows, k)`` and one concentration per table, ``kappa`` ``(n_batch, n_tables)``.

    The density is the product of the members' :func:`collapsed_hierarchical_model` densities.
    :func:`hbm.fit.mcmc_folds` runs it with one member at a time (``n_batch = 1``), each member's
    own chains on its own density, all members in one compiled program; NUTS on the product of
    several would also sample each member's posterior exactly, but with one trajectory for all
    (docs/architecture.md, "NUTS per part"). A group without data contributes exactly nothing, so
    members with fewer groups are padded with empty ones.
    """
    n_batch = next(iter(counts.values())).shape[0]
    kappa = numpyro.sample("kappa", dist.LogNormal(jnp.log(kappa_loc), kappa_scale).expand((n_batch, n_tables)))
    ll = 0.0
    for k, c in counts.items():
        c = jnp.asarray(c)
        a0 = jnp.broadcast_to(jnp.asarray(alpha[k]), (n_batch,) + c.shape[2:])
        mu = numpyro.sample(f"mu_card{k}", dist.Dirichlet(a0))
        a = (kappa[:, jnp.asarray(table_index[k])][..., None] * mu + CONCENTRATION_FLOOR)[:, None]  # group axis
        ll = ll + jnp.sum(lgamma(a.sum(-1)) - lgamma(a.sum(-1) + c.sum(-1)))
        ll = ll + jnp.sum(lgamma(a + c) - lgamma(a))
    numpyro.factor("loglik", ll)


def draw_subject_tables(stats: Stats, samples: Mapping[str, jax.Array], key: jax.Array) -> dict:
    """Subject tables from their exact conditional, one draw per posterior draw of mu, kappa.

    ``samples``: ``{"mu_X": (..., *table_shape), "kappa_X": (...)}``; returns
    ``{"theta_X": (..., n_groups, *table_shape)}``.
    """
    out = {}
    for k, v in zip(jax.random.split(key, len(stats.network)), stats.network.names):
        mu = jnp.asarray(samples[f"mu_{v}"])
        kappa = jnp.asarray(samples[f"kappa_{v}"])
        lead = kappa.ndim
        a = kappa.reshape(kappa.shape + (1,) * (mu.ndim - lead)) * mu + CONCENTRATION_FLOOR
        a = jnp.expand_dims(a, lead) + jnp.asarray(stats.counts[v], a.dtype)
        out[f"theta_{v}"] = dirichlet_draws(k, a, a.dtype)
    return out


def dims_and_coords(network: Network, hierarchical: bool, groups: Sequence[str] = ()):
    """ArviZ ``dims`` and ``coords`` for the model's sites (state labels as coordinates)."""
    coords = {v.name: list(v.states) for v in network.variables}
    coords.update({r: list(network[r].states) for r in network.lagged})
    dims = {}
    for v in network.variables:
        axes = list(v.parents) + [v.name]
        if hierarchical:
            dims[f"mu_{v.name}"] = axes
            dims[f"kappa_{v.name}"] = []
            dims[f"theta_{v.name}"] = ["subject"] + axes
        else:
            dims[f"theta_{v.name}"] = axes
    if hierarchical:
        coords["subject"] = list(groups)
    return dims, coords
