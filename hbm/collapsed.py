"""The posterior predictive of a grasp when the tables' rows are Dirichlet: integrate exactly
what can be integrated, sample only the rest.

Tables whose rows are Dirichlet arise three ways here, all as :class:`DirichletTables`:

* a conjugate posterior (one component, concentration = prior pseudo-counts + counts);
* a *new* subject of the hierarchical model (one component per posterior draw of ``mu, kappa``,
  concentration ``kappa * mu``);
* the oracle for a new subject (one component: the true ``kappa * mu``).

The exact answer after sample ``t`` of a grasp is

    ``P(h | data_1..t) ∝ E_tables[ P(h, data_1..t | tables) ]``

for every hypothesis ``h`` (a joint state of the trial-level variables that are not observed:
the query and any hidden ones). Under a fixed ``h`` the table rows split into three kinds:

* **trial rows** (the tables of trial-level variables): each used once per grasp, so the
  expectation of its one factor is the row's mean, ``a / sum(a)`` -- exact.
* **closed rows** (an observed sample-level variable whose parents are all known under ``h``:
  trial-level, or observed at the sample): every use of the row is observed, so the row
  integrates to a Dirichlet-multinomial, computed one sample at a time as
  ``(a_k + n_k) / (sum(a) + n)`` with the counts of the samples before -- exact.
* **open rows** (the tables of a latent sample-level variable and of its children): coupled
  through the unobserved sequence, they are the only part sampled. Two ways:

  - the **collapsed particle filter** (:mod:`hbm.particles`, the default): particles carry the
    latent values as Dirichlet counts and weigh each sample by its exact predictive
    probability; no table value is ever drawn;
  - **importance sampling** (``method="importance"``): the open rows drawn from a mixture of
    proposals fitted to the grasp under each hypothesis (:func:`_proposals`: the prior plus
    half the grasp's expected counts under that hypothesis, with a share ``DEFENSIVE`` from the
    prior itself), the latent variables summed out of each sample exactly (the filter's
    per-sample terms); with several components, each evaluation's component drawn from a pilot
    estimate of its weight (:func:`_allocation`), and with one, a second stage fitted to the
    first's weighted draws (:func:`_adapt`). Every grasp, component and draw is evaluated in
    one compiled program (:func:`_open_kernel`).

So the only Monte Carlo error left is that of the open rows; with no latent sample variable the
answer is exact (one evaluation per component). Compared with drawing every table
(:func:`hbm.infer.predictive`), the rows that carried the most noise -- the trial rows and the
rows seen at every sample, whose likelihood is sharpest -- are integrated. docs/architecture.md
("The collapsed predictive") has the two samplers' errors and times side by side.

Monte Carlo error: the particle filter's ``se`` is the delta-method error over its independent
replicates (:data:`hbm.particles.REPLICATES`), its ``ess`` the particles' effective number.
Importance sampling's units are the evaluations (independent when allocated or with one
component) or, spread evenly over several components, the components (a component's inner
draws averaged into it); ``se`` is the delta-method standard error of the self-normalised
estimate over those units, and ``ess`` their effective number. With ``target_se`` the budget
adapts: the grasps whose error at their last valid sample is above it run again with more draws
(:func:`predictive`).
"""

from __future__ import annotations

import functools
import itertools
import warnings
from dataclasses import dataclass
from typing import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from hbm import infer
from hbm.networks import Network, Variable, lag_source
from hbm.tables import dirichlet_draws
from hbm.tables import host_rng as _generator
from hbm.tables import log_dirichlet_draws as _log_dirichlet_draw


@dataclass(frozen=True)
class DirichletTables:
    """Random tables: an equal-weight mixture of ``D`` components; in component ``d`` every row
    of table ``name`` is independently ``Dirichlet(concentration[name][d, *parents])``. Any
    network, dynamic ones included (:meth:`sample`, :meth:`mean`); :func:`predictive` integrates
    rows of static networks only.

    Raises:
        ValueError: a table missing or of the wrong shape, components that disagree in number,
            or a concentration that is not finite and positive (naming the table).
    """

    network: Network
    concentration: dict

    def __post_init__(self):
        conc, d = {}, None
        for n in self.network.names:
            if n not in self.concentration:
                raise ValueError(f"DirichletTables: no concentration for table {n!r}")
            a = np.asarray(self.concentration[n], np.float64)
            want = self.network.table_shape(n)
            if a.shape[1:] != want:
                raise ValueError(f"DirichletTables: table {n!r} has shape {a.shape}; expected (components, *{want})")
            if d is None:
                d = a.shape[0]
            elif a.shape[0] != d:
                raise ValueError(f"DirichletTables: table {n!r} has {a.shape[0]} components, others {d}")
            if not np.all(np.isfinite(a)) or np.any(a <= 0):
                raise ValueError(f"DirichletTables: table {n!r} has a concentration that is not finite and > 0")
            conc[n] = a
        extra = sorted(set(self.concentration) - set(self.network.names))
        if extra:
            raise ValueError(f"DirichletTables: tables {extra} are not in network {self.network.name!r}")
        if d == 0:
            raise ValueError("DirichletTables: no components")
        object.__setattr__(self, "concentration", conc)

    @property
    def n_components(self) -> int:
        return next(iter(self.concentration.values())).shape[0]

    def mean(self) -> dict:
        """Each component's mean tables, ``{name: (D, *shape)}``, float64."""
        return {n: a / a.sum(-1, keepdims=True) for n, a in self.concentration.items()}

    def sample(self, key: jax.Array, n: int, dtype=jnp.float32) -> dict:
        """``n`` table draws ``{name: (n, *shape)}``; draw ``i`` is from component ``i mod D``
        when ``n >= D``, else from component ``i * D // n`` -- ``n`` components evenly spaced, not
        the first ``n`` (a hierarchical posterior's components are its draws chain by chain, so
        the first ``n`` can be one chain's)."""
        if int(n) < 1:
            raise ValueError(f"number of draws must be >= 1, got {n}")
        return _draw(self.concentration, list(self.network.names), draw_components(int(n), self.n_components), key,
                     dtype)


def draw_components(n: int, d: int) -> np.ndarray:
    """The component of each of ``n`` draws of a ``d``-component mixture: ``i mod d`` when
    ``n >= d``, else ``i * d // n`` (``n`` evenly spaced components, each once)."""
    return np.arange(n) % d if n >= d else (np.arange(n) * d) // n


def _draw(conc: Mapping, names, comp: np.ndarray, key, dtype=jnp.float32) -> dict:
    """Dirichlet draws of the named tables, one per entry of ``comp`` (its component), in log
    space (:func:`hbm.tables.dirichlet_draws`, which keeps every entry positive in ``dtype``), so
    tiny concentrations cannot give 0/0 and no grasp becomes impossible under every draw."""
    return {n: dirichlet_draws(k, conc[n][comp], dtype=dtype)
            for k, n in zip(jax.random.split(key, max(len(names), 1)), names)}


def _earlier(c: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """For every position along the last axis, how many earlier valid positions hold the same
    value of ``c``."""
    shape, t = c.shape, c.shape[-1]
    flat = np.where(valid, c, -1).reshape(-1, t)
    order = np.argsort(flat, axis=1, kind="stable")
    s = np.take_along_axis(flat, order, axis=1)
    pos = np.broadcast_to(np.arange(t), s.shape)
    new = np.ones(s.shape, bool)
    new[:, 1:] = s[:, 1:] != s[:, :-1]
    start = np.maximum.accumulate(np.where(new, pos, 0), axis=1)
    out = np.empty(s.shape, np.int64)
    np.put_along_axis(out, order, pos - start, axis=1)
    return out.reshape(shape)


@dataclass(frozen=True)
class _Plan:
    hyp: tuple          # unobserved trial-level variables, network order
    trial: tuple        # tables at their mean
    closed: tuple       # integrated sample rows (Dirichlet-multinomial)
    open: tuple         # sampled
    evidence: dict      # evidence for the filter


def plan(network: Network, evidence: Mapping, query: Sequence[str]) -> _Plan:
    """Which tables are at their mean, integrated, or sampled for this evidence and query."""
    ev = infer._weighting_evidence(network, evidence, query)
    relevant = set(network.ancestors(set(ev) | set(query)))
    hyp = tuple(n for n in network.order if n in relevant and network.plate(n) == "trial" and n not in ev)
    known = {n for n in network.names if network.plate(n) == "trial"} | {n for n in ev if network.plate(n) == "sample"}
    trial, closed, open_ = [], [], []
    for n in network.order:
        if n not in relevant:
            continue
        if network.plate(n) == "trial":
            trial.append(n)
        elif n in ev and all(p in known for p in network.parents(n)):
            closed.append(n)
        else:
            open_.append(n)
    return _Plan(hyp, tuple(trial), tuple(closed), tuple(open_), ev)


class _Closed:
    """What the Dirichlet-multinomial terms of one closed table read, for every configuration of
    its unobserved trial-level parents: each sample's cell and row, the counts of the same cell
    and row before it ``(cfg, *batch, time)``; :meth:`log_terms` turns them into cumulative log
    terms ``(D, *cfg, *batch, time)``."""

    def __init__(self, network: Network, name: str, hyp: Sequence[str], ev: Mapping, batch, t: int, valid):
        v = network[name]
        self.name = name
        self.hp = tuple(p for p in v.parents if p in hyp)
        shape = network.table_shape(name)
        self.k = shape[-1]
        cfgs = list(itertools.product(*(range(network[p].card) for p in self.hp)))
        full = tuple(batch) + (t,)
        rows = np.zeros((len(cfgs),) + full, np.int64)
        for ci, cfg in enumerate(cfgs):
            fixed = dict(zip(self.hp, cfg))
            idx = []
            for p in v.parents:
                if p in fixed:
                    x = np.full(full, fixed[p])
                elif network.plate(p) == "trial":
                    x = np.broadcast_to(np.asarray(ev[p])[..., None] if np.ndim(ev[p]) == len(batch) else ev[p], full)
                else:
                    x = np.broadcast_to(np.asarray(ev[p]), full)
                idx.append(x)
            rows[ci] = np.ravel_multi_index(idx, shape[:-1]) if idx else 0
        val = np.broadcast_to(np.asarray(ev[name]), full)
        self.valid = np.broadcast_to(valid, rows.shape)
        self.cell = rows * self.k + val
        self.rows = rows
        self.n_cell = _earlier(self.cell, self.valid)
        self.n_row = _earlier(rows, self.valid)
        self.cfg_shape = tuple(network[p].card for p in self.hp)

    def log_terms(self, conc: np.ndarray) -> np.ndarray:
        """``(D, *cfg, *batch, time)``: log P(this table's samples 1..t | h) per component."""
        d = conc.shape[0]
        a = conc.reshape(d, -1)
        a_row = conc.reshape(d, -1, self.k).sum(-1)
        term = np.log(a[:, self.cell] + self.n_cell) - np.log(a_row[:, self.rows] + self.n_row)
        term = np.where(self.valid, term, 0.0)
        out = np.cumsum(term, axis=-1)
        return out.reshape((d,) + self.cfg_shape + out.shape[2:])


#: An adaptive budget's growth: each rerun of the grasps above ``target_se`` has this many times
#: the last run's draws (:func:`predictive`).
GROWTH = 4
#: An adaptive budget's default ceiling, as a multiple of ``n_draws`` (:func:`predictive`).
MAX_GROWTH = 64


class BudgetWarning(UserWarning):
    """Grasps whose Monte Carlo error is still above ``target_se`` at the largest budget
    :func:`predictive` may spend (``max_draws``)."""


def predictive(tables: DirichletTables, evidence: Mapping[str, object], query=("B", "S"), *,
               key: jax.Array, n_draws: int = 4000, mask=None, chunk: int = 256,
               allocate: bool = True, method: str = "particles", target_se: float | None = None,
               max_draws: int | None = None, devices=None) -> infer.Predictive:
    """Answers along a grasp under Dirichlet tables, rows integrated where they can be.

    Args:
        tables: the tables' distribution (:class:`DirichletTables`).
        evidence, query, mask: as :func:`hbm.infer.filter`; ``query`` names trial-level variables.
        key: PRNG key of the inner draws of the open rows.
        n_draws: the Monte Carlo budget per grasp. For the particle filter, particles per
            hypothesis (rounded up to a multiple of its replicates; above 8 x 1,000, passes of 8
            filters, :data:`hbm.particles.PER_REPLICATE`); they spread over every component.
            For importance sampling, evaluations (a component and a draw of the open rows
            each; at least 2). Which components importance sampling averages over: with
            ``allocate``, all of them when ``D <= n_draws``, else ``n_draws`` evenly spaced ones;
            without, all of them when ``D <= n_draws / 2`` (each ``n_draws // D`` times), else
            ``n_draws / 2`` evenly spaced ones (twice each). A subset is a fixed choice: its
            error against the full mixture is not in ``se``. Without open rows one evaluation
            per component suffices and the answer is exact.
        method: how the open rows are integrated: ``"particles"``, the collapsed particle
            filter (:mod:`hbm.particles`; ``n_draws`` particles per hypothesis), or
            ``"importance"``, importance sampling from a proposal fitted to each grasp
            (``n_draws`` evaluations; see the module docstring). Measured in
            docs/architecture.md; either is exact in the limit.
        allocate: importance sampling with several components: draw each grasp's
            evaluations' components from a pilot estimate of their weight (:func:`_allocation`;
            the pilot costs one evaluation per component); false: spread them evenly (above).
        chunk: table draws per batch where they go through :func:`hbm.infer.predictive` (a
            dynamic network's latent chain); the static open-row path bounds its memory by
            :data:`OPEN_BUDGET` instead.
        target_se: an adaptive budget: after the run at ``n_draws``, every grasp whose largest
            Monte Carlo standard error at its last valid sample -- over the answer's cells and
            each query variable's marginal (where the estimator gives it, else bounded by the
            sum of its cells' errors) -- is above ``target_se`` runs again with :data:`GROWTH`
            times the draws on a fresh key, until none is or the next budget would pass
            ``max_draws`` (default :data:`MAX_GROWTH` x ``n_draws``; grasps still above warn,
            :class:`BudgetWarning`). A rerun grasp's answer and error are its last run's alone:
            that run's draws are independent of the run whose error chose it (its keys come
            from a branch of ``key`` no run at ``n_draws`` uses). Every answer kept is still
            one whose own error estimate passed the target -- optional stopping: the reported
            errors are somewhat optimistic (docs/architecture.md, "An adaptive budget").
            ``None``: one run.
        devices: split the grasps over several devices (:mod:`hbm.shard`): a sequence of JAX
            devices or their number; ``None`` (default) or one device: as JAX places it. The
            particle filter and the exact sum run their compiled programs on each device's share
            of the grasps (each grasp still on its own key), and table draws weighted through
            :func:`hbm.infer.predictive` split their draws: the answers are one device's up to
            floating-point rounding. Importance sampling runs on one device only.

    Returns:
        a :class:`hbm.infer.Predictive` with ``mean``, ``ess`` and ``se`` (see the module
        docstring for the units of ``ess`` and ``se``); with ``target_se``, ``budget``, each
        grasp's draws.
    """
    top = _budget_limits(target_se, max_draws, n_draws)   # checked before any work
    devices = _devices(devices, method)
    out = _predictive(tables, evidence, query, key=key, n_draws=n_draws, mask=mask, chunk=chunk,
                      allocate=allocate, method=method, devices=devices)
    if target_se is None:
        return out
    return _adaptive(tables, evidence, query, out, key=key, n_draws=n_draws, mask=mask, chunk=chunk,
                     allocate=allocate, method=method, target_se=float(target_se), top=top, devices=devices)


def _devices(devices, method: str):
    """``devices`` checked (:func:`hbm.shard.devices_of`) before any work: a tuple of several
    devices, or ``None`` for one."""
    from hbm import shard

    if devices is None:
        return None
    devices = shard.devices_of(devices)
    if len(devices) > 1 and method == "importance":
        raise ValueError("devices: importance sampling (method='importance') runs on one device; use the "
                         "particle filter (method='particles', the default) to split grasps over devices")
    return devices if len(devices) > 1 else None


#: The branch of ``key`` that an adaptive budget's reruns draw from (:func:`_adaptive`): a fold-in
#: no fixed-budget run hands out (those split ``key`` into one key per grasp, and
#: ``fold_in(key, i)`` is ``split(key, n)[i]`` under JAX's partitionable threefry).
RERUN_BRANCH = 0x7FFF_FFF0


def _budget_limits(target_se, max_draws, n_draws) -> int | None:
    """The adaptive budget's ceiling, after checking ``target_se`` and ``max_draws``."""
    if target_se is None:
        if max_draws is not None:
            raise ValueError("max_draws bounds an adaptive budget: give target_se too")
        return None
    if isinstance(target_se, bool) or not isinstance(target_se, (int, float, np.floating, np.integer)) \
            or not np.isfinite(target_se) or target_se <= 0:
        raise ValueError(f"target_se must be a positive number, got {target_se!r}")
    top = int(n_draws) * MAX_GROWTH if max_draws is None else int(max_draws)
    if top < int(n_draws):
        raise ValueError(f"max_draws ({max_draws}) is below n_draws ({n_draws})")
    return top


def worst_se(pred: infer.Predictive, n_query: int, last: np.ndarray | None = None) -> np.ndarray:
    """Each grasp's largest Monte Carlo standard error at sample ``last`` (``(*batch,)`` indices;
    default its final sample): over the cells of the answer and each of the ``n_query`` query
    variables' marginals -- their own errors where ``pred`` has them (``marginal_se``, not NaN),
    else the sum of their cells' errors, a bound (the standard deviation of a sum is at most the sum of
    the standard deviations)."""
    se = np.asarray(pred.se, np.float64)
    batch = se.shape[:se.ndim - n_query - 1]
    flat = int(np.prod(batch, dtype=int))
    t = se.shape[len(batch)]
    idx = np.full(flat, t - 1) if last is None else np.asarray(last).reshape(flat)
    cells = se.reshape((flat, t) + se.shape[len(batch) + 1:])[np.arange(flat), idx]       # (G, *q)
    worst = cells.reshape(flat, -1).max(-1)
    for j in range(n_query):
        m = cells.sum(axis=tuple(1 + i for i in range(n_query) if i != j)) if n_query > 1 else cells
        if pred.marginal_se is not None:  # the estimator's own, where it gave it (NaN: not there)
            own = np.asarray(pred.marginal_se[j], np.float64)
            own = own.reshape((flat, t) + own.shape[len(batch) + 1:])[np.arange(flat), idx]
            m = np.where(np.isfinite(own), own, m)
        worst = np.maximum(worst, m.reshape(flat, -1).max(-1))
    return worst.reshape(batch)


def _flat_evidence(network: Network, evidence: Mapping, batch: tuple, t: int) -> dict:
    """Evidence over a flat batch of grasps: sample-level (and per-sample trial-level) arrays
    ``(G, T)``, trial-level ones ``(G,)``."""
    full, flat = batch + (t,), int(np.prod(batch, dtype=int))
    out = {}
    for n, e in evidence.items():
        e = np.asarray(e)
        if network.plate(n) == "sample" or e.ndim == len(full):
            out[n] = np.broadcast_to(e, full).reshape(flat, t)
        else:
            out[n] = np.broadcast_to(e, batch).reshape(flat)
    return out


def _adaptive(tables, evidence, query, out, *, key, n_draws, mask, chunk, allocate, method, target_se,
              top, devices=None) -> infer.Predictive:
    """:func:`predictive`'s adaptive budget (its ``target_se``, ceiling ``top``), from the first
    run's ``out``. A grasp whose error is NaN counts as above the target."""
    branch = jax.random.fold_in(key, RERUN_BRANCH)
    network = tables.network
    query = infer._check_names(network, evidence, query)
    nq = len(query)
    mean = np.array(out.mean, np.float32)
    batch, t = mean.shape[:mean.ndim - nq - 1], mean.shape[mean.ndim - nq - 1]
    flat = int(np.prod(batch, dtype=int))
    full = tuple(batch) + (t,)
    valid = np.ones((flat, t), bool) if mask is None else np.broadcast_to(np.asarray(mask), full).reshape(flat, t)
    last = np.where(valid.any(-1), t - 1 - np.argmax(valid[:, ::-1], axis=-1), t - 1)

    def flat_of(x, per_sample):  # (*batch[, T], ...) -> (G[, T], ...)
        x = np.asarray(x)
        return x.reshape((flat, t) + x.shape[len(full):]) if per_sample else x.reshape((flat,) + x.shape[len(batch):])

    ev = _flat_evidence(network, evidence, tuple(batch), t)
    mean = flat_of(mean, True)
    se = flat_of(np.array(out.se, np.float32), True).copy()
    ess = flat_of(np.array(out.ess, np.float32), True).copy()
    marg = None if out.marginal_se is None else [flat_of(np.array(m, np.float32), True).copy()
                                                 for m in out.marginal_se]
    budget = np.full(flat, int(n_draws), np.int64)
    worst = worst_se(infer.Predictive(mean, ess, se=se, marginal_se=marg), nq, last)
    n, round_ = int(n_draws), 0
    while True:
        redo = np.flatnonzero(~(worst <= target_se))
        if redo.size == 0 or n * GROWTH > top:
            break
        n *= GROWTH
        round_ += 1
        sub = _predictive(tables, {k: v[redo] for k, v in ev.items()}, query, key=jax.random.fold_in(branch, round_),
                          n_draws=n, mask=valid[redo], chunk=chunk, allocate=allocate, method=method,
                          devices=devices)
        mean[redo], se[redo], ess[redo] = np.asarray(sub.mean), np.asarray(sub.se), np.asarray(sub.ess)
        if marg is not None:   # a run without marginal errors: NaN, its grasps bounded by their cells'
            for j, m in enumerate(marg):
                m[redo] = np.nan if sub.marginal_se is None else np.asarray(sub.marginal_se[j])
        budget[redo] = n
        worst[redo] = worst_se(infer.Predictive(sub.mean, sub.ess, se=sub.se, marginal_se=sub.marginal_se), nq,
                               last[redo])
    over = np.flatnonzero(~(worst <= target_se))
    if over.size:
        where = [str(tuple(int(i) for i in np.unravel_index(g, batch))) if len(batch) > 1 else str(int(g))
                 for g in over[:5]]
        warnings.warn(f"{over.size} of {flat} grasps have a Monte Carlo error above target_se={target_se:g} at "
                      f"{n} draws, the largest budget within max_draws={top} (up to {np.nanmax(worst):.3g}; batch "
                      f"indices {', '.join(where)}{', ...' if over.size > 5 else ''})", BudgetWarning, stacklevel=3)

    def back(x):
        return x.reshape(full + x.shape[2:])

    return infer.Predictive(back(mean), back(ess), se=back(se),
                            marginal_se=None if marg is None else tuple(back(m) for m in marg),
                            budget=budget.reshape(batch))


def _predictive(tables: DirichletTables, evidence: Mapping[str, object], query=("B", "S"), *,
                key: jax.Array, n_draws: int = 4000, mask=None, chunk: int = 256,
                allocate: bool = True, method: str = "particles", devices=None) -> infer.Predictive:
    """:func:`predictive` with a fixed budget; ``devices`` as checked by :func:`_devices`."""
    if not isinstance(tables, DirichletTables):
        raise TypeError(f"tables must be DirichletTables, got {type(tables).__name__}")
    network = tables.network
    if method not in ("particles", "importance"):
        raise ValueError(f"method must be 'particles' or 'importance', got {method!r}")
    if network.dynamic:
        return _dynamic(tables, evidence, query, key=key, n_draws=n_draws, mask=mask, chunk=chunk, method=method,
                        devices=devices)
    query = infer._check_names(network, evidence, query)
    for q in query:
        if network.plate(q) != "trial":
            raise ValueError(f"query variable {q!r} is sample-level; the predictive answers trial-level questions")
    if int(n_draws) < 1:
        raise ValueError(f"n_draws must be >= 1, got {n_draws}")
    if method == "importance" and int(n_draws) < 2:
        raise ValueError(f"importance sampling needs n_draws >= 2 for its Monte Carlo error, got {n_draws}")
    ev = {n: np.asarray(infer._check_codes(network, n, e)) for n, e in evidence.items()}
    p = plan(network, ev, query)
    sample_ev = [n for n in p.evidence if network.plate(n) == "sample"]
    if not sample_ev:
        raise ValueError("the predictive needs sample-level evidence (the time axis)")
    full = tuple(np.broadcast_shapes(*(ev[n].shape for n in sample_ev)))
    batch, t = full[:-1], full[-1]
    if mask is not None:
        m = np.asarray(mask)
        if m.dtype != bool:
            raise TypeError(f"mask must be boolean, got dtype {m.dtype}")
        valid = np.broadcast_to(m, full)
    else:
        valid = np.ones(full, bool)
    if not p.open:  # exact: no Monte Carlo error, infinitely many effective draws
        mean_ = _exact(network, p, tables, ev, valid, batch, t, query, devices)
        return infer.Predictive(mean_, np.full(mean_.shape[:len(batch) + 1], np.inf, np.float32),
                                se=np.zeros_like(mean_))
    n_comp = tables.n_components
    n_draws = int(n_draws)
    if method == "particles" or n_comp == 1:
        # the particles spread over every component (an unbiased draw of the equal mixture)
        comps, inner = np.arange(n_comp), n_draws
    elif allocate:  # the pilot costs one evaluation per component: at most n_draws of them
        comps, inner = _spread(n_comp, n_draws), n_draws
    else:  # at least two inner draws per component, for its within-component variance
        comps = _spread(n_comp, max(1, n_draws // 2))
        inner = max(2, n_draws // len(comps))
    flat = int(np.prod(batch, dtype=int))
    if flat == 0:
        raise ValueError(f"no grasps to answer: the evidence's batch shape is {batch}")
    ev_flat = {n: np.broadcast_to(e if network.plate(n) == "sample" or e.ndim == len(full) else e[..., None],
                                  full).reshape((flat, t)) for n, e in ev.items()}
    if method == "particles":
        from hbm import particles

        out = particles.predictive(network, p, tables, ev_flat, valid.reshape(flat, t), query, key, comps, n_draws,
                                   batch, devices=devices)
    else:
        out = _open(network, p, tables, ev_flat, valid.reshape(flat, t), query, key, comps,
                    n_draws if allocate else len(comps) * inner, allocate, batch)
    return infer.Predictive(*(x.reshape(batch + x.shape[1:]) for x in (out.mean, out.ess)),
                            se=out.se.reshape(batch + out.se.shape[1:]),
                            marginal_se=None if out.marginal_se is None else
                            tuple(x.reshape(batch + x.shape[1:]) for x in out.marginal_se))


def _spread(n: int, k: int) -> np.ndarray:
    """``min(n, k)`` evenly spaced indices of ``n`` components (all of them when ``k >= n``)."""
    if k >= n:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, k).round().astype(int))


def _dynamic(tables: DirichletTables, evidence: Mapping, query, *, key, n_draws, mask, chunk,
             method: str = "particles", devices=None) -> infer.Predictive:
    """:func:`predictive` of a dynamic network. When every lagged parent's variable is in the
    evidence and the mask only cuts a grasp's end, the lagged parent ``X[t-1]`` is an observed
    variable like any other -- ``X`` shifted by one sample, ``<start>`` first -- and the grasp is
    a static network's (each lagged reference a root of its own, whose identical rows in every
    component and hypothesis cancel from the answer): the rows are integrated as there, exactly
    where nothing is latent. A grasp whose mask has a gap leaves the lagged variable unobserved
    there: of one component, its lagged part is factored out and only its own rows drawn
    (:func:`_factored`). Otherwise (a latent chain such as ``P[t-1]``, or gaps under several
    components) ``n_draws`` Dirichlet draws weighted by each grasp's likelihood
    (:func:`hbm.infer.predictive`)."""
    network = tables.network
    query = infer._check_names(network, evidence, query)
    ev = {n: np.asarray(infer._check_codes(network, n, e)) for n, e in evidence.items()}
    lags = list(network.lagged)
    if any(lag_source(p) not in ev for p in lags):
        return infer.predictive(network, tables.sample(key, n_draws), evidence, query, mask=mask, chunk=chunk,
                                devices=devices)
    if mask is not None:
        m = np.asarray(mask)
        sample_ev = [n for n in ev if network.plate(n) == "sample"]
        full = np.broadcast_shapes(m.shape, *(ev[n].shape for n in sample_ev))
        m = np.broadcast_to(m, full)
        cut = np.all(m[..., 1:] <= m[..., :-1], axis=-1) if m.dtype == bool else np.ones(full[:-1], bool)
        if not cut.all():  # each grasp on its own path: exact unless its mask has a gap
            return _split(tables, ev, query, cut, m, full, key=key, n_draws=n_draws, chunk=chunk, method=method,
                          devices=devices)
    names = set(network.names)
    alias = {}
    for p in lags:  # an identifier for each lagged reference
        a = f"{lag_source(p)}_prev"
        while a in names or a in alias.values():
            a += "_"
        alias[p] = a
    roots = [Variable(alias[p], network[p].states, "sample", (), network[p].doc) for p in lags]
    static = Network(tuple(roots) + tuple(Variable(v.name, v.states, v.plate, tuple(alias.get(q, q) for q in v.parents),
                                                   v.doc) for v in network.variables), name=network.name + "_shifted")
    conc = dict(tables.concentration)
    for p in lags:
        conc[alias[p]] = np.ones((tables.n_components, network[p].card))
    for p in lags:
        x = ev[lag_source(p)]
        start = np.full(x.shape[:-1] + (1,), network[p].card - 1, x.dtype)
        ev[alias[p]] = np.concatenate([start, x[..., :-1]], axis=-1)
    return predictive(DirichletTables(static, conc), ev, query, key=key, n_draws=n_draws, mask=mask, chunk=chunk,
                      method=method, devices=devices)


def _split(tables, ev, query, cut, mask, full, *, key, n_draws, chunk, method="particles",
           devices=None) -> infer.Predictive:
    """:func:`_dynamic` for a batch in which some grasps' masks have gaps: those grasps get
    weighted draws, the others the exact path; the answers put back in batch order."""
    network = tables.network
    batch, t = full[:-1], full[-1]
    flat = int(np.prod(batch, dtype=int))
    ev_flat = _flat_evidence(network, ev, batch, t)
    m_flat, ok = mask.reshape(flat, t), cut.reshape(flat)
    q = tuple(network[n].card for n in query)
    mean, se = np.zeros((flat, t) + q, np.float32), np.zeros((flat, t) + q, np.float32)
    ess = np.zeros((flat, t), np.float32)
    marg = [np.full((flat, t, c), np.nan, np.float32) for c in q]     # NaN where a part gives none
    k_exact, k_draws = jax.random.split(key)
    for rows, k in ((np.flatnonzero(ok), k_exact), (np.flatnonzero(~ok), k_draws)):
        if rows.size == 0:
            continue
        sub = {n: e[rows] for n, e in ev_flat.items()}
        if ok[rows[0]]:
            pr = _dynamic(tables, sub, query, key=k, n_draws=n_draws, mask=m_flat[rows], chunk=chunk, method=method,
                          devices=devices)
        else:
            pr = _factored(tables, sub, query, m_flat[rows], key=k, n_draws=n_draws, chunk=chunk, method=method,
                           devices=devices)
        mean[rows], ess[rows] = np.asarray(pr.mean), np.asarray(pr.ess)
        se[rows] = np.asarray(pr.se)
        for mj, x in zip(marg, pr.marginal_se or ()):
            mj[rows] = np.asarray(x)
    return infer.Predictive(mean.reshape(batch + mean.shape[1:]), ess.reshape(batch + (t,)),
                            se=se.reshape(batch + se.shape[1:]),
                            marginal_se=tuple(mj.reshape(batch + mj.shape[1:]) for mj in marg))


def sample_groups(network: Network) -> list:
    """The sample-level variables in groups that share no table row and no latent link: the
    connected components of the graph joining each sample-level variable to its sample-level
    parents (a lagged parent's variable included). Given the trial-level variables, one subject's
    tables and samples of different groups are independent. Network order, each group too."""
    sample = list(network.in_plate("sample"))
    root = {n: n for n in sample}

    def find(x):
        while root[x] != x:
            root[x] = root[root[x]]
            x = root[x]
        return x

    for v in sample:
        for p in network.parents(v):
            src = lag_source(p) or p
            if src in root:
                root[find(v)] = find(src)
    groups = {}
    for n in sample:
        groups.setdefault(find(n), []).append(n)
    return [tuple(g) for g in groups.values()]


def _part(network: Network, names) -> Network:
    """The sub-network of every trial-level variable and the sample-level ``names``."""
    keep = set(network.in_plate("trial")) | set(names)
    return Network(tuple(v for v in network.variables if v.name in keep), name=f"{network.name}_part")


def _factored(tables: DirichletTables, ev: Mapping, query, mask, *, key, n_draws, chunk,
              method: str = "particles", devices=None) -> infer.Predictive:
    """:func:`_dynamic` for grasps whose masks have gaps, so that a lagged variable is unobserved
    inside them. Of one component (known tables' distribution: the oracle), the sample-level
    groups without a lag (:func:`sample_groups`) are independent of the lagged ones given the
    trial-level variables ``H``: ``P(H | data) ~ P(H | data_static) P(H | data_lagged) / P(H)``,
    every factor with the trial rows at their mean (exact: one trial reads each row once). The
    static part is integrated as any static network (exact rows, the particle filter for a
    latent variable), the lagged part by weighted draws of its own sample-level rows only, the
    trial rows at their mean there too (:func:`hbm.infer.predictive`: few rows, so few draws
    carry it). Monte Carlo error: the lagged part's by the delta method of the self-normalised
    estimate of the combined answer, each draw's answer times the static part's ratio; the
    static part's added in quadrature, its cells' relative errors taken as independent (each
    hypothesis has its own particle system), through the normalisation. Several components (a
    hierarchical posterior) couple the parts through the component: then the whole network's
    tables are drawn and weighted."""
    network = tables.network
    lagged = {lag_source(p) for p in network.lagged} | {v.name for v in network.variables if network.lags(v.name)}
    groups = sample_groups(network)
    chain = [n for g in groups if set(g) & lagged for n in g]
    rest = [n for g in groups if not set(g) & lagged for n in g]
    hidden = tuple(n for n in network.order if network.plate(n) == "trial" and n not in ev)
    if tables.n_components > 1 or not any(n in ev for n in rest) or not set(query) <= set(hidden):
        return infer.predictive(network, tables.sample(key, n_draws), ev, query, mask=mask, chunk=chunk,
                                devices=devices)
    trial_ev = {n: e for n, e in ev.items() if network.plate(n) == "trial"}
    k_rest, k_chain = jax.random.split(key)
    net_r, net_c = _part(network, rest), _part(network, chain)
    part_r = predictive(DirichletTables(net_r, {n: tables.concentration[n] for n in net_r.names}),
                        {**trial_ev, **{n: ev[n] for n in rest if n in ev}}, hidden, key=k_rest, n_draws=n_draws,
                        mask=mask, method=method, devices=devices)
    tab_c = DirichletTables(net_c, {n: tables.concentration[n] for n in net_c.names})
    draws = tab_c.sample(k_chain, n_draws)
    mean = tables.mean()
    for n in net_c.in_plate("trial"):  # read once per trial: their mean is exact, drawing them only adds noise
        draws[n] = jnp.broadcast_to(jnp.asarray(mean[n][0], draws[n].dtype), draws[n].shape)
    # P(H | trial-level evidence) at the mean trial rows, (G, *H)
    trial = _Plan(hidden, tuple(n for n in network.order if network.plate(n) == "trial"), (), (), {})
    cards, hcfg = _hypotheses(network, hidden)
    log_prior = _trial_prior(network, trial, {n: m[:1] for n, m in mean.items()}, trial_ev, hcfg, (len(mask),))[0]
    prior = np.exp(log_prior - log_prior.max(0)).T                                   # (G, H)
    prior = (prior / prior.sum(-1, keepdims=True)).reshape((len(mask),) + cards)
    p_r = np.asarray(part_r.mean, np.float64)
    se_r = np.asarray(part_r.se, np.float64)
    ev_c = {**trial_ev, **{n: ev[n] for n in chain if n in ev}}
    g, t = mask.shape
    n_h = int(np.prod(prior.shape[1:]))
    step = max(1, (1 << 23) // (int(n_draws) * t * n_h))     # grasps per chunk: the draws' answers kept
    # draws per filter call: as many as those kept answers' bound allows (every call is checked and
    # dispatched on the host; at the caller's 256 a grasp of the demo's oracle took 32 of them)
    per_call = max(int(chunk), min(int(n_draws), (1 << 23) // (step * t * n_h)))
    mean_q = se_q = ess = None
    for s0 in range(0, g, step):
        sl = slice(s0, s0 + step)
        pc = infer.predictive(net_c, draws, {k: np.asarray(v)[sl] for k, v in ev_c.items()}, hidden,
                              mask=mask[sl], chunk=per_call, keep_draws=True, devices=devices)
        out = _combine(p_r[sl], se_r[sl], prior[sl], np.asarray(pc.draws, np.float64),
                       np.asarray(pc.weights, np.float64), hidden, query)
        if mean_q is None:
            mean_q = np.zeros((g,) + out[0].shape[1:], np.float32)
            se_q = np.zeros_like(mean_q)
            ess = np.zeros((g, t), np.float32)
        mean_q[sl], se_q[sl] = out
        ess[sl] = np.minimum(np.asarray(part_r.ess)[sl], np.asarray(pc.ess))
    return infer.Predictive(mean_q, ess, se=se_q)


def _combine(p_r, se_r, prior, q_d, w_d, hidden, query):
    """The answer ``P(Q | data) ~ sum_H:Q r(H) sum_d w_d q_d(H)`` with ``r = p_r / prior``, and
    its standard error. ``p_r, se_r`` ``(G, T, *H)``; ``prior`` ``(G, *H)``; ``q_d`` the lagged
    part's draws' answers ``(D, G, T, *H)`` with normalised weights ``w_d`` ``(D, G, T)``."""
    g, t = p_r.shape[:2]
    hshape = p_r.shape[2:]
    n_h = int(np.prod(hshape))
    pri = prior.reshape(g, 1, n_h)
    r = np.where(pri > 0, p_r.reshape(g, t, n_h) / np.where(pri > 0, pri, 1.0), 0.0)      # (G, T, H)
    a = r[None] * q_d.reshape(q_d.shape[:3] + (n_h,))                                    # (D, G, T, H)
    b = a.sum(-1)                                                                        # (D, G, T)
    num = np.einsum("dgt,dgth->gth", w_d, a)
    den = np.einsum("dgt,dgt->gt", w_d, b)
    bad = ~(den > 0)
    if bad.any():  # both parts rule every hypothesis out (in float64: no underflow hides it)
        raise FloatingPointError(f"collapsed._factored: the static and lagged parts of {int(bad.sum())} "
                                 f"grasp-samples give no hypothesis a positive probability together")
    post = num / den[..., None]                                                          # (G, T, H)
    # the query's cells: each H cell's index into the query's joint
    kept = [i for i, n in enumerate(hidden) if n in query]
    cells = np.array(list(itertools.product(*(range(c) for c in hshape))), np.int64).reshape(n_h, len(hidden))
    qcards = tuple(hshape[hidden.index(n)] for n in query)
    qidx = np.ravel_multi_index(tuple(cells[:, hidden.index(n)] for n in query), qcards) if kept else np.zeros(n_h, int)
    n_q = int(np.prod(qcards))
    onehot = (qidx[:, None] == np.arange(n_q)[None]).astype(np.float64)                  # (H, Q)
    post_q = post @ onehot                                                               # (G, T, Q)
    a_q = a @ onehot                                                                     # (D, G, T, Q)
    # lagged part: self-normalised delta method, sum_d w_d^2 (a_d - post b_d)^2 / (sum_d w_d b_d)^2
    var_c = np.einsum("dgt,dgtq->gtq", w_d ** 2, (a_q - post_q[None] * b[..., None]) ** 2) / den[..., None] ** 2
    # static part: relative errors rho_h of its cells, independent, through the normalisation
    rho = np.where(p_r > 0, se_r / np.where(p_r > 0, p_r, 1.0), 0.0).reshape(g, t, n_h)
    var_r = np.einsum("gthq,gth->gtq", (post[..., None] * (onehot[None, None] - post_q[:, :, None, :])) ** 2,
                      rho ** 2)
    se = np.sqrt(var_c + var_r)
    return post_q.reshape((g, t) + qcards).astype(np.float32), se.reshape((g, t) + qcards).astype(np.float32)


#: grasps per call of the compiled exact sum (memory: components x hypotheses x grasps, float64)
EXACT_GRASPS = 64


def _bucket(n: int) -> int:
    """``n`` rounded up to the next of 1, 2, 3, 4, 6, 8, 12, 16, 24, ...: padded shapes repeat
    across folds and studies, so the compiled sum is reused (at most a third is padding)."""
    b = 1
    while b < n:
        b = b * 3 // 2 if b >= 2 and (b & (b - 1)) == 0 else (1 << b.bit_length() if b > 1 else 2)
    return b


def _trial_prior(network: Network, p: _Plan, mean: Mapping, ev: Mapping, hcfg: np.ndarray, batch) -> np.ndarray:
    """``log P_d(h, trial evidence)`` with the trial tables at each component's mean,
    ``(D, H, grasps)``; ``hcfg`` ``(H, len(p.hyp))`` lists the hypotheses."""
    hyp = p.hyp
    n_h = len(hcfg)
    g = int(np.prod(batch, dtype=int))
    d = next(iter(mean.values())).shape[0]
    prior = np.zeros((d, n_h, g))
    for n in p.trial:
        idx = []
        for v in network.parents(n) + (n,):
            if v in hyp:
                idx.append(np.broadcast_to(hcfg[:, hyp.index(v)][:, None], (n_h, g)))
            else:
                e = np.asarray(ev[v])
                e = e if e.ndim == len(batch) else e[..., 0]
                idx.append(np.broadcast_to(np.broadcast_to(e, batch).reshape(1, g), (n_h, g)))
        flat = np.ravel_multi_index(idx, network.table_shape(n))
        prior += np.log(mean[n].reshape(d, -1)[:, flat])
    return prior


def _hypotheses(network: Network, hyp: Sequence[str]) -> tuple[tuple, np.ndarray]:
    """The hypotheses' cards and every joint state of them, ``(H, len(hyp))``, in C order."""
    cards = tuple(network[h].card for h in hyp)
    n_h = int(np.prod(cards, dtype=int))
    return cards, np.array(list(itertools.product(*(range(c) for c in cards))), np.int64).reshape(n_h, len(hyp))


def _hypothesis_map(network: Network, hyp: Sequence[str], hcfg: np.ndarray, parents: Sequence[str]) -> np.ndarray:
    """``(H,)`` for each hypothesis the flat index of its states of ``parents`` (hypothesis
    variables, in the table's parent order); zeros when there are none."""
    if not parents:
        return np.zeros(len(hcfg), np.int32)
    return np.ravel_multi_index(tuple(hcfg[:, hyp.index(q)] for q in parents),
                                tuple(network[q].card for q in parents)).astype(np.int32)


def _exact(network: Network, p: _Plan, tables: DirichletTables, ev: Mapping, valid: np.ndarray, batch, t: int,
           query, devices: tuple | None = None) -> np.ndarray:
    """The answers when every relevant sample row is closed: for each hypothesis h,

        ``log P_d(h, data_1..t) = log P_d(h, trial evidence) + sum over closed tables of the
        Dirichlet-multinomial terms of samples 1..t``

    for every component d, then ``P(h | data_1..t) ∝ sum_d exp(...)`` -- no filter, no draws.
    The trial part is small and computed here; the closed terms and the sum over components run
    in one compiled float64 program (:func:`_exact_sum`) over padded (bucketed) shapes. The
    grasps go through it sorted by length, so that each call stops at the end of its longest
    grasp instead of the batch's. With ``devices`` each call's grasps are split over them
    (:func:`_exact_on`), up to :data:`EXACT_GRASPS` a device."""
    hyp = p.hyp
    cards, hcfg = _hypotheses(network, hyp)
    g = int(np.prod(batch, dtype=int))
    if g == 0:
        raise ValueError(f"no grasps to answer: the evidence's batch shape is {batch}")
    d = tables.n_components
    valid_b = np.broadcast_to(valid, tuple(batch) + (t,))
    valid = valid_b.reshape(g, t)
    # each grasp's length: one past its last valid sample (the answer holds after it)
    length = np.where(valid.any(-1), t - np.argmax(valid[:, ::-1], axis=-1), 0)
    order = np.argsort(length, kind="stable")
    prior = _trial_prior(network, p, tables.mean(), ev, hcfg, batch)[:, :, order]
    # shapes padded to buckets: components (weight zero), grasps (impossible, so ignored) and
    # samples (not valid) -- the compiled sum is reused across folds, priors and studies
    dp, tp = _bucket(d), _bucket(t)
    n_dev = 1 if devices is None else len(devices)
    gb = min(_bucket(-(-g // n_dev)), EXACT_GRASPS) * n_dev
    gp = -(-g // gb) * gb
    prior = np.pad(prior, ((0, dp - d), (0, 0), (0, gp - g)), constant_values=-np.inf)

    def pad(x, fill=0):  # (..., *batch, T) -> (..., gp, tp), grasps in length order
        x = x.reshape(x.shape[:x.ndim - len(batch) - 1] + (g, t))[..., order, :]
        return np.pad(x, [(0, 0)] * (x.ndim - 2) + [(0, gp - g), (0, tp - t)], constant_values=fill)

    closed, concs, own, ks, hmaps = [], [], [], [], []
    for n in p.closed:
        c = _Closed(network, n, hyp, ev, batch, t, valid_b)
        own.append(tables.concentration[n].reshape(d, -1))
        concs.append(np.pad(own[-1], ((0, dp - d), (0, 0)), constant_values=1.0))
        closed.append(tuple(pad(x).astype(dt) for x, dt in ((c.cell, np.int32), (c.rows, np.int32),
                                                             (c.n_cell, np.float64), (c.n_row, np.float64))))
        hmaps.append(tuple(int(i) for i in _hypothesis_map(network, hyp, hcfg, c.hp)))
        ks.append(c.k)
    block = _block(own, ks, tp)  # the padded components' (weight zero) are 1.0: left out
    valid_p = pad(valid_b, False).astype(bool)
    length_p = np.pad(length[order], (0, gp - g))
    parts = []
    with jax.enable_x64(True):
        concs_j = tuple(jnp.asarray(a) for a in concs)
        run = _exact_on(devices, tuple(ks), tuple(hmaps), block)
        for s0 in range(0, gp, gb):
            sl = slice(s0, s0 + gb)
            prior_j = jnp.asarray(prior[:, :, sl])
            closed_j = tuple(tuple(x[:, sl] for x in c) for c in closed)
            steps = max(1, int(length_p[sl].max()))
            parts.append(np.asarray(run(prior_j, concs_j, closed_j, jnp.asarray(valid_p[sl]), steps)))
    log_joint = np.empty((len(hcfg), g, t))
    log_joint[:, order] = np.concatenate(parts, axis=1)[:, :g, :t]                # (H, G, T), batch order
    if not np.all(np.isfinite(log_joint).any(axis=0)):
        gi, ti = (int(i) for i in np.argwhere(~np.isfinite(log_joint).any(axis=0))[0])
        idx = tuple(int(i) for i in np.unravel_index(gi, batch)) + (ti,)
        raise ValueError(f"evidence has probability zero under every table draw at (*batch, time) index {idx}; "
                         f"the posterior is undefined there")
    top = log_joint.max(axis=0, keepdims=True)
    post = np.exp(log_joint - top)
    post = post / post.sum(axis=0, keepdims=True)
    post = np.moveaxis(post, 0, -1).reshape(tuple(batch) + (t,) + cards)
    return _to_query(post, hyp, query).astype(np.float32)


@functools.lru_cache(maxsize=16)
def _exact_on(devices: tuple | None, ks: tuple, hmaps: tuple, block: int):
    """:func:`_exact_sum` (``block`` > 0) or :func:`_exact_sum_log` as one function of
    ``(prior, concs, closed, valid, steps)``; with ``devices``, the grasps (axis 2 of ``prior``,
    1 of ``closed``, 0 of ``valid``) split over them (``shard_map``: each device runs the same
    program on its share, reading nothing of the others')."""
    maps = tuple(np.asarray(h, np.int32) for h in hmaps)

    def run(prior, concs, closed, valid, steps):
        if block:
            return _exact_sum(prior, concs, closed, valid, steps, ks=ks, hmaps=hmaps, block=block)
        return _exact_sum_log(prior, concs, tuple(c + (jnp.asarray(h),) for c, h in zip(closed, maps)), valid, ks)

    if devices is None:
        return run
    from jax.sharding import PartitionSpec as P

    from hbm import shard

    grasp = P(None, "grasp")
    specs = (P(None, None, "grasp"), P(), grasp, P("grasp"), P())
    return jax.jit(shard.shard_map(run, devices, "grasp", specs, grasp))


def _to_query(x: np.ndarray, hyp: Sequence[str], query: Sequence[str]) -> np.ndarray:
    """``(..., *hypothesis cards)`` -> ``(..., *query cards)``: the hypothesis variables that are
    not queried summed out, the rest in the query's order."""
    lead = x.ndim - len(hyp)
    other = tuple(lead + j for j, h in enumerate(hyp) if h not in query)
    if other:
        x = x.sum(axis=other)
    kept = [h for h in hyp if h in query]
    return np.moveaxis(x, [lead + kept.index(q) for q in query], list(range(lead, lead + len(query))))


#: the longest run of samples whose Dirichlet-multinomial factors :func:`_exact_sum` multiplies
#: before taking one logarithm; shortened (:func:`_block`) where small concentrations could make
#: the product underflow
EXACT_BLOCK = 16
#: the smallest product of factors a block may reach (float64 is normal down to ~2.2e-308)
_PRODUCT_FLOOR = 1e-250
#: the largest product of one sample's numerators or denominators over the closed tables
_PRODUCT_CEILING = 1e300


def _block(concs: Sequence[np.ndarray], ks: Sequence[int], t: int) -> int:
    """How many samples' factors :func:`_exact_sum` may multiply in float64 before one log.

    Each sample's factor of a closed table is ``(a_cell + n_cell) / (a_row + n_row) >=
    min(a) / (max(a_row) + t)``, for every component and hypothesis; a block's product of them
    over all tables must stay above :data:`_PRODUCT_FLOOR`, so nothing underflows and no digit is
    lost. Returns the longest block (a power of two up to :data:`EXACT_BLOCK`) that guarantees
    it, or 0 -- then the sums run in logs (:func:`_exact_sum_log`) -- where even one sample
    cannot (with five tables, concentrations below ~1e-50), or where the product of all tables'
    denominators, divided only once per sample, could overflow (row totals above ~1e60)."""
    log_floor = log_top = 0.0
    for a, k in zip(concs, ks):
        a_row = a.reshape(a.shape[0], -1, k).sum(-1)
        log_floor += np.log(a.min()) - np.log(a_row.max() + t)
        log_top += np.log(a_row.max() + t)
    if log_top > np.log(_PRODUCT_CEILING):
        return 0
    block = EXACT_BLOCK
    while block >= 1 and block * log_floor < np.log(_PRODUCT_FLOOR):
        block //= 2
    return block


@functools.partial(jax.jit, static_argnames=("ks", "hmaps", "block"))
def _exact_sum(prior, concs, closed, valid, steps, *, ks, hmaps, block):
    """``log sum_d exp(log P_d(h, data_1..t))`` for every sample t, ``(H, grasps, samples)``.

    ``prior``: ``(D, H, G)``; per closed table its flat concentrations ``(D, rows * k)`` in
    ``concs``, its number of states in ``ks``, each hypothesis' configuration of its hypothesis
    parents in ``hmaps`` and in ``closed`` ``(cell, row, n_cell, n_row)``: the cell and row of
    every sample under each configuration ``(C, G, T)`` and the counts of the same cell and row
    before it. The Dirichlet-multinomial factor of sample t is ``(a_cell + n_cell) / (a_row +
    n_row)``.

    Samples go in blocks of ``block``: at a block's start the log joint ``L`` of every
    component is turned into weights ``exp(L - max L)``; within it each sample multiplies the
    running product ``R`` of every component by its factors (all tables' numerators and
    denominators, one division), and the answer is ``max L + log sum_d w_d R_d``; at its end
    ``L += log R``. So the work per sample and component is a few multiplications, and there is
    one log and one exp per component per block (:func:`_block` keeps ``R`` from underflowing).
    Only the first ``steps`` samples (dynamic) are computed; later answers repeat the last, as a
    grasp's answer holds over samples that are not valid (an answer held across a block's end is
    recomputed from the new weights: equal to float64 rounding). Components are the minor axis, so every
    gather reads contiguous rows."""
    d, h, g = prior.shape
    t = valid.shape[-1]
    nb = -(-t // block)
    a_cells = tuple(a.T for a in concs)                                                # (cells, D)
    a_rows = tuple(a.reshape(d, -1, k).sum(-1).T for a, k in zip(concs, ks))           # (rows, D)
    identity = tuple(range(h))

    def blocks(x):  # (..., T) -> (nb, block, ...)
        x = jnp.pad(x, [(0, 0)] * (x.ndim - 1) + [(0, nb * block - t)])
        x = jnp.moveaxis(x.reshape(x.shape[:-1] + (nb, block)), (-2, -1), (0, 1))
        return x

    def per_hypothesis(x, hmap):  # (C, G, D) -> (H, G, D), or (1, G, D) to broadcast
        return x if x.shape[0] == 1 or hmap == identity else x[np.asarray(hmap)]

    xs_all = (tuple(tuple(blocks(x) for x in c) for c in closed), blocks(valid))

    def one_block(b, state):
        log_joint, out = state                                                          # (H, G, D)
        top = jnp.max(log_joint, axis=-1, keepdims=True)
        top = jnp.where(jnp.isfinite(top), top, 0.0)                                    # impossible h
        w = jnp.exp(log_joint - top)

        def step(r, xs):
            per_table, ok = xs
            num = den = 1.0
            for (cell, row, n_cell, n_row), a, a_row, hmap in zip(per_table, a_cells, a_rows, hmaps):
                num = num * per_hypothesis(a[cell] + n_cell[..., None], hmap)
                den = den * per_hypothesis(a_row[row] + n_row[..., None], hmap)
            r = jnp.where(ok[:, None], r * (num / den), r)
            return r, top[..., 0] + jnp.log(jnp.sum(w * r, axis=-1))

        xs = jax.tree_util.tree_map(lambda x: jax.lax.dynamic_index_in_dim(x, b, keepdims=False), xs_all)
        r, ans = jax.lax.scan(step, jnp.ones_like(log_joint), xs)                       # (block, H, G)
        out = jax.lax.dynamic_update_index_in_dim(out, ans, b, axis=0)
        return log_joint + jnp.log(r), out

    init = (jnp.moveaxis(prior, 0, -1), jnp.zeros((nb, block, h, g), prior.dtype))
    _, out = jax.lax.fori_loop(0, (steps + block - 1) // block, one_block, init)
    out = out.reshape(nb * block, h, g)
    out = jnp.where(jnp.arange(nb * block)[:, None, None] < steps, out, out[steps - 1][None])
    return jnp.moveaxis(out[:t], 0, -1)


@functools.partial(jax.jit, static_argnames=("ks",))
def _exact_sum_log(prior, concs, closed, valid, ks):
    """:func:`_exact_sum` in logs, one sample at a time, for concentrations so small that a
    product of factors could underflow: ``closed`` as there with each table's ``hmap`` ``(H,)``
    appended. One step per sample carries each table's running log terms ``(D, C, G)``."""
    a_rows = tuple(a.reshape(a.shape[0], -1, k).sum(-1) for a, k in zip(concs, ks))

    def step(cums, xs):
        per_table, ok = xs
        j, out = prior, []
        for (cell, row, n_cell, n_row), a, a_row, cum, (*_, hmap) in zip(per_table, concs, a_rows, cums, closed):
            term = jnp.log((a[:, cell] + n_cell) / (a_row[:, row] + n_row))       # (D, C, G)
            cum = cum + jnp.where(ok, term, 0.0)
            out.append(cum)
            j = j + cum[:, hmap]
        return tuple(out), jax.nn.logsumexp(j, axis=0)

    d, _, g = prior.shape
    init = tuple(jnp.zeros((d, c[0].shape[0], g), prior.dtype) for c in closed)
    xs = (tuple(tuple(jnp.moveaxis(x, -1, 0) for x in c[:4]) for c in closed), jnp.moveaxis(valid, -1, 0))
    _, out = jax.lax.scan(step, init, xs)                                        # (T, H, G)
    return jnp.moveaxis(out, 0, -1)


#: Proposal of the open rows for a grasp under hypothesis h: ``Dirichlet(a + TEMPER * expected
#: counts given h)``, the expected counts from every sample's own posterior under the mean tables.
#: Half the counts make the proposal wider than the grasp's posterior, so the weights stay bounded
#: while the expected counts are within a factor of two of the true ones.
TEMPER = 0.5
#: Share of evaluations whose open rows are drawn from their prior (defensive importance
#: sampling): the weight p / ((1 - e) q + e p) of any draw is at most 1 / e.
DEFENSIVE = 0.1
#: Least share of the hypothesis-conditional proposals each hypothesis gets (:func:`_open`), so
#: that a hypothesis the mean tables nearly rule out is still proposed for.
HYPOTHESIS_FLOOR = 0.1


def _proposals(network: Network, p: _Plan, tables: DirichletTables, ev: Mapping,
               valid: np.ndarray) -> tuple[dict, np.ndarray]:
    """The proposal's counts: ``{open table: (grasps, H, *table_shape)}`` TEMPER times the
    expected counts of each grasp under each hypothesis, and ``(grasps, H)`` the grasp's
    posterior of the hypotheses after its last sample, both under the components' average mean
    tables.

    The counts are per hypothesis because the rows that every hypothesis reads (the children of a
    latent variable: Eq. 1's force rows under P) take the grasp's counts in different places under
    different hypotheses (strong: into the rows of P = high; light: P = low). An average over the
    hypotheses would propose between the modes of an ambiguous grasp and cover neither. A row
    indexed by hypothesis variables (Eq. 1's P rows under B and S) has the counts of its own
    hypothesis under every one."""
    mean = {n: np.asarray(m.mean(0), np.float32) for n, m in tables.mean().items()}
    n_g, t = valid.shape
    hyp = p.hyp
    nh = len(hyp)
    _, hcfg = _hypotheses(network, hyp)
    n_h = len(hcfg)
    post_h, _ = infer.filter(network, mean, {n: ev[n] for n in p.evidence}, hyp, semantics="trial",
                             mask=valid, log_evidence=True, on_impossible="nan")
    g = np.asarray(post_h, np.float64)[:, -1].reshape(n_g, -1)
    g = np.where(np.isfinite(g), g, 1.0 / n_h)                                   # (grasps, H)
    rows = {n: e.reshape(-1) for n, e in ev.items()}
    g_idx = np.broadcast_to(np.arange(n_g)[:, None], (n_g, t))
    out = {}
    for n in p.open:
        fam = network.parents(n) + (n,)
        latent = tuple(v for v in fam if v not in ev and network.plate(v) == "sample")
        joint = np.asarray(infer.posterior(network, mean, rows, hyp + latent), np.float64)
        joint = joint.reshape((n_g * t, n_h) + joint.shape[1 + nh:])
        lat_axes = tuple(range(2, joint.ndim))
        cond = joint / np.maximum(joint.sum(axis=lat_axes, keepdims=True), 1e-300)   # P(latent | h, sample)
        cond = cond.reshape((n_g, t) + cond.shape[1:]) * valid.reshape((n_g, t) + (1,) * (cond.ndim - 1))
        counts = np.zeros((n_g, n_h) + network.table_shape(n))
        for h in range(n_h):
            val = dict(zip(hyp, hcfg[h]))
            for cfg in itertools.product(*(range(network[v].card) for v in latent)):
                val.update(zip(latent, cfg))
                idx = tuple(np.full((n_g, t), val[v]) if v in val else np.broadcast_to(ev[v], (n_g, t)) for v in fam)
                np.add.at(counts, (g_idx, np.full((n_g, t), h)) + idx, cond[(slice(None), slice(None), h) + cfg])
        # a row indexed by hypothesis variables is read under those values only: it keeps its own
        # counts under every hypothesis (summed over the family's hypothesis members, which the
        # row fixes); only the hypothesis variables outside the family move the counts.
        in_fam = tuple(1 + j for j, v in enumerate(hyp) if v in fam)
        if in_fam:
            c = counts.reshape((n_g,) + tuple(network[v].card for v in hyp) + counts.shape[2:])
            counts = np.broadcast_to(c.sum(axis=in_fam, keepdims=True), c.shape).reshape(counts.shape)
        out[n] = TEMPER * counts
    return out, g


#: Evaluations x grasps x samples x hypotheses in one call of the compiled open-row kernel
#: (:func:`_open`); bounds its memory (a few tens of bytes per element).
OPEN_BUDGET = 1 << 22


def _open(network: Network, p: _Plan, tables: DirichletTables, ev: Mapping, valid: np.ndarray, query, key,
          comps: np.ndarray, n_eval: int, allocate: bool, batch=None) -> infer.Predictive:
    """The importance-sampled answers when some rows are open, every grasp at once.

    ``ev``: ``{name: (grasps, T)}`` codes; ``valid``: ``(grasps, T)``. Each grasp gets
    ``n_eval`` evaluations: a component of ``comps`` and a draw of the open rows from the
    grasp's own proposal (:func:`_proposals`; a share :data:`DEFENSIVE` from the prior), weighted;
    the closed rows are integrated per component and the latent variables summed out of each
    sample. The components are spread evenly (``allocate`` false: ``n_eval / len(comps)`` each,
    a stratified mixture) or drawn from the grasp's own allocation (:func:`_allocation`). All of
    it runs in compiled programs over padded shapes (grasps in chunks of a power of two, samples
    bucketed), so folds and studies reuse them. Grasp ``i``'s draws come from
    ``split(key, grasps)[i]`` whatever the chunking (drawn on the host: see
    :func:`_log_dirichlet_draw`)."""
    flat, t = valid.shape
    props, g = _proposals(network, p, tables, ev, valid)
    hyp = p.hyp
    cards, hcfg = _hypotheses(network, hyp)
    n_h = len(hcfg)
    conc, mean = tables.concentration, tables.mean()
    n_c = len(comps)
    allocate = bool(allocate) and n_c > 1
    iid = allocate or n_c == 1          # independent evaluations
    adapt = n_c == 1 and n_eval >= ADAPT_MIN_DRAWS    # measured: a mixture's first stage fits too poorly
    inner = n_eval if iid else n_eval // n_c
    n_e = n_eval - n_eval // 4 if adapt else (n_eval if iid else n_c * inner)
    stages = (n_eval // 4, n_e) if adapt else (n_e,)
    even = np.repeat(np.arange(n_c), n_e // n_c).astype(np.int32) if not allocate else np.zeros(n_e, np.int32)
    tp = _bucket(t)
    gb = 1 << max(0, int(OPEN_BUDGET // (n_e * tp * n_h)).bit_length() - 1)
    gb = min(gb, 1 << max(0, flat - 1).bit_length())
    gp = -(-flat // gb) * gb
    # the mixture proposal: m = 0 the prior, m = 1 + h the proposal fitted under hypothesis h
    pi = np.concatenate([np.full((flat, 1), DEFENSIVE),
                         (1 - DEFENSIVE) * ((1 - HYPOTHESIS_FLOOR) * g + HYPOTHESIS_FLOOR / n_h)], axis=1)
    pi = _pad_rows(pi / pi.sum(1, keepdims=True), gp)
    pilot_props = {n: _pad_rows(np.einsum("gh,gh...->g...", g, c), gp) for n, c in props.items()}
    props = {n: _pad_rows(np.concatenate([np.zeros_like(c[:, :1]), c], axis=1), gp) for n, c in props.items()}

    def pad(x, fill=0):  # (..., grasps, T) -> (..., gp, tp); padded grasps copy grasp 0
        x = np.concatenate([x, np.repeat(x[..., :1, :], gp - flat, axis=-2)], axis=-2) if gp > flat else x
        return np.pad(x, [(0, 0)] * (x.ndim - 1) + [(0, tp - t)], constant_values=fill)

    # the grasp's observations as the per-sample terms read them: sample codes (gp, 1, tp), trial (gp, 1, 1)
    obs = {n: (pad(ev[n]).astype(np.int32)[:, None] if network.plate(n) == "sample"
               else pad(ev[n])[:, None, :1].astype(np.int32)) for n in p.evidence}
    ok = pad(valid, False).astype(bool)
    prior = _trial_prior(network, p, {n: m[comps] for n, m in mean.items()}, ev, hcfg, (flat,))   # (C, H, G)
    prior = _pad_rows(np.moveaxis(prior, 2, 0), gp)                                              # (gp, C, H)
    open_maps, closed_in, closed_maps, ks = [], [], [], []
    for n in p.open:
        parents = network.parents(n)
        hmap = _hypothesis_map(network, hyp, hcfg, tuple(q for q in parents if q in hyp))
        open_maps.append((tuple(j for j, q in enumerate(parents) if q not in hyp), tuple(hmap.tolist())))
    for n in p.closed:
        c = _Closed(network, n, hyp, ev, (flat,), t, valid)
        hmap = _hypothesis_map(network, hyp, hcfg, c.hp)
        closed_in.append((pad(c.cell).astype(np.int32), pad(c.rows).astype(np.int32),
                          pad(c.n_cell).astype(np.float64), pad(c.n_row).astype(np.float64)))
        closed_maps.append(tuple(hmap.tolist()))
        ks.append(c.k)
    keys = jax.random.split(key, flat)
    conc_c = {n: conc[n][comps] for n in p.open}
    read = {n: ev[n] for n in p.evidence}  # what the kernel observes; anything else is summed out
    # Only the rows a grasp's likelihood can read are drawn (:func:`_read_rows`); the others
    # (another object's rows, say) are uniform placeholders that neither the likelihood nor the
    # weights read (their proposal is their prior: no counts).
    used = {n: np.stack([_read_rows(network, n, read, valid, min(i, flat - 1)) for i in range(gp)]) for n in p.open}
    floor = {n: -(1 - 1e-3) * conc_c[n].min(0) for n in p.open}    # a + c > 0 for every component

    def draws(rows, rngs, log_z, prop, pi_, n):
        """``n`` evaluations of each grasp of the chunk ``rows``: components (even, or from
        its allocation given the pilot's ``log_z``) and open rows from the mixture proposal
        ``pi_``/``prop``, from the grasp's own stream ``rngs[j]``."""
        out = {q: np.full((len(rows), n) + network.table_shape(q), -np.log(network[q].card), np.float32)
               for q in p.open}
        comp = np.broadcast_to(even[:n], (len(rows), n)).copy()
        log_iw = np.zeros((len(rows), n))
        for j, i in enumerate(rows):
            rng = rngs[j]
            if allocate:
                comp[j], log_iw[j] = _allocation(rng, log_z[j], n)
            m = rng.choice(len(pi_[j]), size=n, p=pi_[j])
            for q in p.open:
                k = network[q].card
                a = conc_c[q][comp[j]].reshape(n, -1, k)[:, used[q][i]]
                a_q = a + prop[q][j].reshape(len(pi_[j]), -1, k)[m][:, used[q][i]]
                o = out[q][j].reshape(n, -1, k)
                o[:, used[q][i]] = _log_dirichlet_draw(rng, a_q)
        return out, comp, log_iw

    kernels = {n: _open_kernel(network, hyp, tuple(query), p.open, tuple(sorted(obs)), int(inner) if not iid else n,
                               not iid, tuple(ks), tuple(closed_maps), tuple(open_maps)) for n in set(stages)}
    parts = []
    with jax.enable_x64(True):
        shared = ({n: jnp.asarray(conc_c[n]) for n in p.open},
                  tuple(jnp.asarray(conc[n][comps].reshape(n_c, -1)) for n in p.closed))
        for s0 in range(0, gp, gb):
            sl = slice(s0, s0 + gb)
            rows = range(s0, s0 + gb)
            rngs = [_generator(keys[min(i, flat - 1)]) for i in rows]
            args = (jnp.asarray(prior[sl]), {n: jnp.asarray(e[sl]) for n, e in obs.items()}, jnp.asarray(ok[sl]),
                    tuple(tuple(jnp.asarray(x[:, sl]) for x in c) for c in closed_in))
            log_z = (np.asarray(kernels[n_e][1](*shared, {n: jnp.asarray(c[sl]) for n, c in pilot_props.items()},
                                                *args)) if allocate else None)
            prop = {n: props[n][sl] for n in p.open}
            for stage, n in enumerate(stages):
                log_th, comp, log_iw = draws(rows, rngs, log_z, prop, pi[sl], n)
                out = [np.asarray(x) for x in kernels[n][0](
                    *shared, log_th, {q: jnp.asarray(prop[q]) for q in p.open}, jnp.asarray(np.log(pi[sl])),
                    *args, jnp.asarray(comp), jnp.asarray(log_iw))]
                if stage + 1 < len(stages):
                    prop = _adapt(network, p.open, hyp, hcfg, log_th, out[-1], prop, {q: used[q][sl] for q in p.open},
                                  {q: conc_c[q][comp] for q in p.open}, floor)
            parts.append(out[:-1])
    acc = [np.concatenate([pt[j] for pt in parts])[:flat, :t] for j in range(len(parts[0]))]
    return _finish(acc, inner if not iid else n_e, batch)


#: Fewest evaluations per grasp for which the proposal adapts (:func:`_adapt`): below it, the
#: first stage's quarter would be too few draws to fit anything.
ADAPT_MIN_DRAWS = 200
#: The adapted proposal's variance over the first stage's weighted variance: wider than the
#: posterior, so that its tails cover the posterior's.
ADAPT_INFLATE = 1.5
#: Fewest effective first-stage draws under a hypothesis for its rows' proposal to adapt.
ADAPT_MIN_ESS = 20.0


def _adapt(network: Network, open_: Sequence[str], hyp: Sequence[str], hcfg: np.ndarray, log_th: Mapping,
           final: np.ndarray, prop: Mapping, used: Mapping, conc: Mapping, floor: Mapping) -> dict:
    """The second stage's proposal counts, fitted to the first stage's weighted draws.

    The first stage's quarter of the budget only fits the proposal: the answer, its ``se`` and
    its ``ess`` come from the second stage's three quarters.

    Under each hypothesis h the first stage's draws, weighted by their importance weights for h
    at the grasp's last sample (``final``: ``(grasps, E, H)`` log weights), are a sample of the
    open rows' posterior given h and the whole grasp. Each row the grasp reads gets the
    Dirichlet with that sample's mean and ``ADAPT_INFLATE`` times its variance (the precision
    from the summed variances), stored as counts over the components' mean concentration
    ``base`` (so a component's proposal is ``a_c + counts``, at least ``floor``). A row keeps its
    first-stage counts where fewer than :data:`ADAPT_MIN_ESS` effective draws speak for it. As in
    :func:`_proposals`, a row indexed by hypothesis variables is fitted under its own
    hypothesis, and only the hypothesis variables outside a table's family select among fits."""
    cards = tuple(network[v].card for v in hyp)
    n_h = len(hcfg)
    lw = final - final.max(1, keepdims=True)
    w = np.where(np.isfinite(lw), np.exp(lw), 0.0)                           # (G, E, H)
    tot = w.sum(1, keepdims=True)
    w = w / np.where(tot > 0, tot, 1.0)
    ess = 1.0 / np.maximum((w * w).sum(1), 1e-300)                           # (G, H)
    out = {}
    for n in open_:
        k = network[n].card
        fam = network.parents(n) + (n,)
        th = np.exp(np.asarray(log_th[n], np.float64)).reshape(final.shape[0], final.shape[1], -1, k)  # (G, E, R, k)
        m1 = np.einsum("geh,gerk->ghrk", w, th)
        m2 = np.einsum("geh,gerk->ghrk", w, th * th)
        var = np.maximum(m2 - m1 * m1, 0.0).sum(-1) * ADAPT_INFLATE         # (G, H, R)
        s = np.maximum((m1 * (1 - m1)).sum(-1) / np.maximum(var, 1e-300) - 1.0, 1.0)
        base = np.einsum("geh,gerk->ghrk", w, np.asarray(conc[n], np.float64).reshape(th.shape))
        fit = s[..., None] * m1 - base                                       # counts over the prior
        fit = np.maximum(fit, floor[n].reshape(1, 1, -1, k))
        old = prop[n][:, 1:].reshape(fit.shape)
        good = (ess >= ADAPT_MIN_ESS)[:, :, None] & used[n][:, None, :]      # (G, H, R)
        new = np.where(good[..., None], fit, old)
        # rows indexed by hypothesis variables: each row's fit under its own hypothesis
        in_fam = [j for j, v in enumerate(hyp) if v in fam]
        if in_fam:
            shape = network.table_shape(n)
            parents = network.parents(n)
            rows = np.array(list(itertools.product(*(range(c) for c in shape[:-1]))), np.int64).reshape(-1, len(parents))
            own = hcfg[:, None, :].repeat(len(rows), 1).copy()              # (H, R, len(hyp))
            for j in in_fam:
                own[:, :, j] = rows[None, :, parents.index(hyp[j])]
            h_own = np.ravel_multi_index(tuple(own[..., j] for j in range(len(hyp))), cards)   # (H, R)
            new = new[:, h_own, np.arange(len(rows))[None, :]]
        out[n] = np.concatenate([prop[n][:, :1], new.reshape((new.shape[0], n_h) + prop[n].shape[2:])], axis=1)
    return out


#: Share of a grasp's evaluations whose component is drawn uniformly when the components are
#: allocated by their pilot weights (:func:`_allocation`): a component's importance weight
#: ``1 / (C pi)`` is then at most ``1 / ALLOCATE_DEFENSIVE``, however wrong the pilot.
ALLOCATE_DEFENSIVE = 0.1


def _allocation(rng: np.random.Generator, log_z: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``n`` components drawn for one grasp, and the log of their importance weights.

    The mixture's components (posterior draws of a hierarchical prior) share a grasp's evidence
    unevenly: an unusual grasp can rest on a few of them, and evaluations spread evenly spend
    most of the budget where the weight is negligible. So each evaluation's component is drawn
    from ``pi = (1 - e) softmax(log_z) + e / C`` -- ``log_z`` the pilot's estimate of each
    component's evidence (:func:`_open_kernel`), ``e`` :data:`ALLOCATE_DEFENSIVE` -- and
    weighted by ``1 / (C pi)``: an unbiased importance sampler of the equal-weight mixture
    whatever the pilot, its evaluations independent (so the delta-method error over them
    holds), and exact in the limit."""
    c = len(log_z)
    z = np.asarray(log_z, np.float64)
    fin = np.isfinite(z)
    if fin.any():
        w = np.where(fin, np.exp(z - z[fin].max()), 0.0)
        pi = (1 - ALLOCATE_DEFENSIVE) * w / w.sum() + ALLOCATE_DEFENSIVE / c
    else:
        pi = np.full(c, 1.0 / c)
    pi = pi / pi.sum()
    comp = np.sort(rng.choice(c, size=n, p=pi)).astype(np.int32)
    return comp, -np.log(c * pi[comp])


def _read_rows(network: Network, name: str, ev: Mapping, valid: np.ndarray, i: int) -> np.ndarray:
    """``(rows,)`` which rows of table ``name`` grasp ``i``'s likelihood can read under some
    hypothesis and latent state: a parent observed at the trial level fixes its value, one
    observed at the samples allows the values of its valid samples, an unobserved one allows
    all. Decided from the evidence alone -- not from the proposal's counts, which underflow
    to zero for a hypothesis the whole grasp rules out although its first samples read it."""
    allowed = []
    for q in network.parents(name):
        m = np.zeros(network[q].card, bool)
        if q not in ev:
            m[:] = True
        elif network.plate(q) == "trial":
            m[np.unique(np.asarray(ev[q])[i])] = True
        else:
            m[np.unique(np.asarray(ev[q])[i][valid[i]])] = True
        allowed.append(m)
    out = np.ones((), bool)
    for m in allowed:
        out = np.logical_and.outer(out, m)
    return out.reshape(-1)


def _pad_rows(x: np.ndarray, n: int) -> np.ndarray:
    """``x`` with its leading axis padded to ``n`` by copies of its first row."""
    return np.concatenate([x, np.repeat(x[:1], n - len(x), axis=0)]) if n > len(x) else x


def _closed_terms(closed, conc, ok, t: int, n_c: int, n_h: int, ks, maps, dtype="float64"):
    """Each component's Dirichlet-multinomial log terms of the closed rows, ``(C, T, H)``, traced
    inside a kernel: ``closed`` one grasp's ``(cell, row, n_cell, n_row)`` per closed table
    (``(cfg, T)`` each, see :class:`_Closed`), ``conc`` their ``(C, cells)`` concentrations,
    ``ks`` their cards, ``maps`` each hypothesis's configuration of the table's hypothesis
    parents; invalid samples (``ok`` false) add nothing."""
    out = jnp.zeros((n_c, t, n_h), dtype)
    for (cell, row, n_cell, n_row), a, k, hmap in zip(closed, conc, ks, maps):
        a_row = a.reshape(n_c, -1, k).sum(-1)
        term = jnp.log((a[:, cell] + n_cell) / (a_row[:, row] + n_row))   # (C, cfg, T)
        term = jnp.where(ok, term, 0.0)
        out = out + jnp.swapaxes(term[:, jnp.asarray(hmap)], 1, 2)
    return out


@functools.lru_cache(maxsize=64)
def _open_kernel(network: Network, hyp: tuple, query: tuple, open_: tuple, observed: tuple, inner: int,
                 grouped: bool, ks: tuple, closed_maps: tuple, open_maps: tuple):
    """The compiled evaluation of a chunk of grasps (see :func:`_open`): per grasp, the running
    sums of the weighted answers over its evaluations (see :func:`_finish`), float64.

    Under a hypothesis h and one draw of the open rows, the samples are independent (trial
    semantics of a static network), so the log joint after sample t is the prior plus the
    running sum of per-sample terms -- the open tables' factor with the latent sample
    variables summed out (``infer._sample_terms``, the filter's own), and each closed table's
    Dirichlet-multinomial term -- with no filter recursion to run."""
    from jax.scipy.special import gammaln

    cards = tuple(network[h].card for h in hyp)
    n_h = int(np.prod(cards, dtype=int))
    q_cards = tuple(network[q].card for q in query)
    other = tuple(j for j, h in enumerate(hyp) if h not in query)
    kept = [h for h in hyp if h in query]
    q_order = [kept.index(q) for q in query]

    def to_query(x):  # (..., H) -> (..., *query cards)
        x = x.reshape(x.shape[:-1] + cards)
        lead = x.ndim - len(hyp)
        if other:
            x = x.sum(axis=tuple(lead + j for j in other))
        return jnp.moveaxis(x, [lead + j for j in q_order], list(range(lead, lead + len(query))))

    def log_lik(lt, obs, t):  # one draw's per-sample log P(open evidence | h), (T, H)
        (terms,) = infer._sample_terms(network, lt, open_, obs, hyp, (1, t), None, [lambda a: a])
        x = terms.table[terms.index] if terms.table is not None else terms.values
        return x.reshape(t, n_h)

    lb = lambda x: gammaln(x.sum(-1)) - gammaln(x).sum(-1)   # noqa: E731 -- log 1 / B(x)
    # open tables whose family holds every hypothesis variable: their proposal is the same under
    # every hypothesis (:func:`_proposals`)
    fixed = {n for n in open_ if all(h in network.parents(n) + (n,) for h in hyp)}

    def ratio_of(log_th, a, prop):
        """log q(theta) - log p(theta) for one Dirichlet proposal ``a + prop``, summed over the
        rows each hypothesis reads, ``(E, H)``; ``a``: the evaluations' prior concentrations."""
        ratio = 0.0
        for n, (free, hmap) in zip(open_, open_maps):
            r = lb(a[n] + prop[n]) - lb(a[n]) + (prop[n] * log_th[n].astype(jnp.float64)).sum(-1)   # (E, *parents)
            if free:
                r = r.sum(axis=tuple(1 + j for j in free))
            ratio = ratio + r.reshape(r.shape[0], -1)[:, jnp.asarray(hmap)]
        return ratio

    def mixture_ratio(log_th, conc_open, comp, prop, log_pi):
        """log q(theta) - log p(theta) under the mixture proposal ``sum_m pi_m Dirichlet(a +
        prop_m)`` (m = 0 the prior itself), marginal on the rows each hypothesis reads,
        ``(E, H)``. The Dirichlet constants are computed per component, then gathered; a table
        whose proposal is the same under every hypothesis is computed once."""
        n_m = log_pi.shape[0]
        same = jnp.zeros((comp.shape[0], n_h), jnp.float64)     # the tables in ``fixed``, m >= 1
        each = jnp.zeros((comp.shape[0], n_m - 1, n_h), jnp.float64)
        for n, (free, hmap) in zip(open_, open_maps):
            a = conc_open[n]                                                    # (C, *shape)
            k = a.shape[-1]
            lt = log_th[n].astype(jnp.float64).reshape(log_th[n].shape[0], -1, k)   # (E, rows, k)
            if n in fixed:
                c = prop[n][1]
                x = (lb(a + c) - lb(a))[comp] + jnp.einsum("rk,erk->er", c.reshape(-1, k), lt).reshape(
                    (-1,) + c.shape[:-1])                                       # (E, *parents)
                lead = 1
            else:
                c = prop[n][1:]
                x = (lb(a[:, None] + c[None]) - lb(a)[:, None])[comp] + jnp.einsum(
                    "mrk,erk->emr", c.reshape(n_m - 1, -1, k), lt).reshape((-1, n_m - 1) + c.shape[1:-1])
                lead = 2
            if free:
                x = x.sum(axis=tuple(lead + j for j in free))
            x = x.reshape(x.shape[:lead] + (-1,))[..., jnp.asarray(hmap)]
            if n in fixed:
                same = same + x
            else:
                each = each + x
        r = jnp.concatenate([jnp.zeros_like(same)[:, None], same[:, None] + each], axis=1)   # (E, M, H)
        return jax.nn.logsumexp(log_pi[None, :, None] + r, axis=1)

    def closed_terms(closed, closed_conc, ok, t, n_c):
        return _closed_terms(closed, closed_conc, ok, t, n_c, n_h, ks, closed_maps)

    def one(log_th, prop, log_pi, prior, obs, ok, closed, comp, log_iw, conc_open, closed_conc):
        n_e = comp.shape[0]
        t = ok.shape[-1]
        ratio = mixture_ratio(log_th, conc_open, comp, prop, log_pi)
        ell = jax.vmap(log_lik, in_axes=(0, None, None))(log_th, obs, t)     # (E, T, H) float32
        ell = jnp.where(ok[0][:, None], ell.astype(jnp.float64), 0.0)
        step = ell + closed_terms(closed, closed_conc, ok, t, prior.shape[0])[comp]             # (E, T, H)
        joint = prior[comp][:, None, :] + jax.lax.associative_scan(jnp.add, step, axis=1)
        joint = joint - ratio[:, None, :] + log_iw[:, None, None]
        joint = jnp.where(jnp.isnan(joint), -jnp.inf, joint)
        log_w = jax.nn.logsumexp(joint, axis=-1)                                  # (E, T)
        fin = jnp.isfinite(log_w)
        share = jnp.where(fin[..., None], jnp.exp(joint - jnp.where(fin, log_w, 0.0)[..., None]), 0.0)
        share = to_query(share)                                                   # (E, T, *q)
        top = jnp.max(log_w, axis=0)
        w = jnp.where(fin, jnp.exp(log_w - jnp.where(jnp.isfinite(top), top, 0.0)), 0.0)
        extra = (1,) * len(q_cards)
        b = w
        a_ = w.reshape(w.shape + extra) * share
        bx = b.reshape(b.shape + extra)
        sums = [a_.sum(0), b.sum(0), (a_ * a_).sum(0), (a_ * bx).sum(0), (b * b).sum(0)]
        final = joint[:, -1]                     # (E, H): each evaluation's log weights at the end
        if grouped:  # evaluations in blocks of ``inner`` per component (a stratified mixture)
            n_c = n_e // inner
            am = a_.reshape((n_c, inner) + a_.shape[1:]).mean(1)
            bm = b.reshape((n_c, inner) + b.shape[1:]).mean(1)
            bmx = bm.reshape(bm.shape + extra)
            sums += [inner * (am * am).sum(0), inner * (am * bmx).sum(0), inner * (bm * bm).sum(0)]
        else:
            sums += [jnp.zeros_like(sums[0]), jnp.zeros_like(sums[0]), jnp.zeros_like(sums[1])]
        return sums + [final]

    def pilot_one(prop, prior, obs, ok, closed, conc_open, closed_conc):
        """``(C,)`` log of one importance weight per component, at the mean of its proposal: a
        deterministic estimate of the component's share of the grasp's evidence."""
        t = ok.shape[-1]
        a = {n: conc_open[n] for n in open_}
        q = {n: a[n] + prop[n] for n in open_}
        log_th = {n: (jnp.log(q[n]) - jnp.log(q[n].sum(-1, keepdims=True))).astype(jnp.float32) for n in open_}
        ell = jax.vmap(log_lik, in_axes=(0, None, None))(log_th, obs, t)     # (C, T, H)
        ell = jnp.where(ok[0][:, None], ell.astype(jnp.float64), 0.0)
        total = (ell + closed_terms(closed, closed_conc, ok, t, prior.shape[0])).sum(1) + prior - ratio_of(log_th, a, prop)
        total = jnp.where(jnp.isnan(total), -jnp.inf, total)
        return jax.nn.logsumexp(total, axis=-1)

    def run(conc_open, closed_conc, log_th, prop, log_pi, prior, obs, ok, closed, comp, log_iw):
        closed = tuple(tuple(jnp.moveaxis(x, 1, 0) for x in c) for c in closed)   # grasp axis first
        return jax.vmap(one, in_axes=(0, 0, 0, 0, 0, 0, 0, 0, 0, None, None))(
            log_th, prop, log_pi, prior, obs, ok[:, None], closed, comp, log_iw, conc_open, closed_conc)

    def pilot(conc_open, closed_conc, prop, prior, obs, ok, closed):
        closed = tuple(tuple(jnp.moveaxis(x, 1, 0) for x in c) for c in closed)
        return jax.vmap(pilot_one, in_axes=(0, 0, 0, 0, 0, None, None))(
            prop, prior, obs, ok[:, None], closed, conc_open, closed_conc)

    return jax.jit(run), jax.jit(pilot)


def _finish(acc, inner: int, batch=None) -> infer.Predictive:
    """Mean, effective number of evaluations and the delta-method Monte Carlo error over the
    inner draws (the components are a fixed mixture). ``acc``'s leading axis is the flattened
    ``batch`` (named in the error of an impossible grasp)."""
    sa, sb, saa, sab, sbb, ga, gab, gb = acc
    if np.any(sb == 0):
        g, s = (int(i) for i in np.argwhere(sb == 0)[0])
        idx = (np.unravel_index(g, batch) if batch is not None else (g,)) + (s,)
        idx = tuple(int(i) for i in idx)
        raise ValueError(f"evidence has probability zero under every table draw at (*batch, time) index {idx}; "
                         f"the posterior is undefined there")
    extra = (1,) * (sa.ndim - sb.ndim)
    z = sb.reshape(sb.shape + extra)
    p = sa / z
    # residuals r = a - p b: their within-component sum of squares
    within = (saa - 2 * p * sab + p**2 * sbb.reshape(z.shape)) - (ga - 2 * p * gab + p**2 * gb.reshape(z.shape))
    f = inner / (inner - 1) if inner > 1 else 0.0
    var = np.maximum(within, 0.0) * f / z**2
    return infer.Predictive(p.astype(np.float32), (sb**2 / sbb).astype(np.float32), se=np.sqrt(var).astype(np.float32))


def from_posterior(posterior) -> DirichletTables | None:
    """The tables of a fitted posterior as :class:`DirichletTables` where they are Dirichlet:
    a conjugate posterior (one component), or a *new* subject of a hierarchical posterior (one
    component per posterior draw, concentration ``kappa * mu``, as in the model). ``None`` for
    posteriors whose draws are not Dirichlet rows (pooled MCMC with latent variables)."""
    from hbm import fit, learn
    from hbm.model import CONCENTRATION_FLOOR

    if isinstance(posterior, learn.DirichletPosterior):
        return DirichletTables(posterior.network, {n: np.asarray(a, np.float64)[None]
                                                   for n, a in posterior.concentration.items()})
    if isinstance(posterior, fit.MCMCPosterior) and posterior.hierarchical:
        conc = {}
        for n in posterior.network.names:
            mu = posterior._stack(f"mu_{n}").astype(np.float64)
            kappa = posterior._stack(f"kappa_{n}").astype(np.float64).reshape((-1,) + (1,) * (mu.ndim - 1))
            conc[n] = kappa * mu + CONCENTRATION_FLOOR
        return DirichletTables(posterior.network, conc)
    return None


def known(network: Network, population: Mapping, kappa, floor: float | None = None) -> DirichletTables:
    """A new subject's tables when the population tables and the concentration are known (the
    simulator's truth): every row ``Dirichlet(max(kappa * row, floor))``, one component -- the
    reference ``oracle_new_subject``. ``kappa``: one number, or per table and row
    (:func:`hbm.tables.row_concentrations`), as the simulator drew the subjects. ``floor``
    defaults to the simulator's."""
    from hbm.tables import row_concentrations

    if floor is None:
        from features.simulate import CONCENTRATION_FLOOR as floor
    if not isinstance(kappa, Mapping) and (not np.isfinite(kappa) or kappa <= 0):
        raise ValueError(f"kappa must be finite and > 0 for a new subject's tables, got {kappa}")
    conc = row_concentrations(network, kappa)
    for n, c in conc.items():
        if not np.isfinite(c).all():
            raise ValueError(f"kappa of table {n!r} must be finite for a new subject's tables (inf: every subject "
                             f"has the population's row, which no Dirichlet row of this kind holds)")
    return DirichletTables(network, {n: np.maximum(conc[n][..., None] * np.asarray(population[n], np.float64),
                                                   floor)[None] for n in network.names})
