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
  through the unobserved sequence, they are the only part sampled -- by importance sampling from
  a proposal fitted to each grasp (:func:`_proposals`: the prior plus half the grasp's expected
  counts, with a share ``DEFENSIVE`` of draws from the prior itself) -- and given them the latent
  sequence is summed out exactly by :func:`hbm.infer.filter`.

So the only Monte Carlo error left is that of the open rows; with no latent sample variable the
answer is exact (one evaluation per component). Compared with drawing every table
(:func:`hbm.infer.predictive`), the rows that carried the most noise -- the trial rows and the
rows seen at every sample, whose likelihood is sharpest -- are integrated.

Monte Carlo error: the units are the components (posterior draws; the inner draws of one
component are averaged into it) or, with a single component, the inner draws. The reported
``se`` is the delta-method standard error of the self-normalised estimate over those units, and
``ess`` their effective number.
"""

from __future__ import annotations

import functools
import itertools
from dataclasses import dataclass
from typing import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from hbm import infer
from hbm.networks import Network, Variable, lag_source
from hbm.tables import dirichlet_rows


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
        """``n`` table draws ``{name: (n, *shape)}``; draw ``i`` is from component ``i mod D``."""
        if int(n) < 1:
            raise ValueError(f"number of draws must be >= 1, got {n}")
        comp = np.arange(int(n)) % self.n_components
        return _draw(self.concentration, list(self.network.names), comp, key, dtype)


def _draw(conc: Mapping, names, comp: np.ndarray, key, dtype=jnp.float32) -> dict:
    """Dirichlet draws of the named tables, one per entry of ``comp`` (its component), in log
    space (log-gamma then softmax), so tiny concentrations cannot give 0/0. A Dirichlet draw is
    positive; an entry that underflows to zero in ``dtype`` (concentrations like BDeu's 0.006)
    is set to the smallest normal number, so no grasp becomes impossible under every draw."""
    out = {}
    for k, n in zip(jax.random.split(key, max(len(names), 1)), names):
        d = dirichlet_rows(k, conc[n][comp], dtype=dtype)
        out[n] = jnp.where(d > 0, d, jnp.finfo(d.dtype).tiny)
    return out


def _generator(key: jax.Array) -> np.random.Generator:
    """A numpy Generator seeded from a PRNG key (reproducible from the key)."""
    return np.random.default_rng(np.asarray(jax.random.key_data(key)).astype(np.uint64).tolist())


def _dirichlet(rng: np.random.Generator, a: np.ndarray) -> np.ndarray:
    """Dirichlet draws of every row of ``a`` (float64, last axis), in log space: a gamma variate
    of shape a < 1 is drawn as Gamma(a + 1) * U^(1/a), so tiny concentrations neither underflow
    to 0/0 nor lose their shape."""
    a = np.asarray(a, np.float64)
    small = a < 1
    g = np.log(rng.standard_gamma(np.where(small, a + 1, a)))
    g = np.where(small, g + np.log(rng.random(a.shape)) / a, g)
    g = g - g.max(-1, keepdims=True)
    e = np.exp(g)
    return e / e.sum(-1, keepdims=True)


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
    """The Dirichlet-multinomial terms of one closed table, for every state of its unobserved
    trial-level parents: ``(D, *cfg, batch, time)`` cumulative log terms."""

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


def predictive(tables: DirichletTables, evidence: Mapping[str, object], query=("B", "S"), *,
               key: jax.Array, n_draws: int = 4000, mask=None, chunk: int = 256) -> infer.Predictive:
    """Answers along a grasp under Dirichlet tables, rows integrated where they can be.

    Args:
        tables: the tables' distribution (:class:`DirichletTables`).
        evidence, query, mask: as :func:`hbm.infer.filter`; ``query`` names trial-level variables.
        key: PRNG key of the inner draws of the open rows.
        n_draws: the number of filter evaluations (component x inner draw) -- the Monte Carlo
            budget. With ``D`` components, each gets ``ceil(n_draws / D)`` inner draws; when
            ``D > n_draws`` an evenly spaced subset of ``n_draws`` components is used. Without
            open rows one evaluation per component suffices and the answer is exact.
        chunk: filter evaluations per batch (memory).

    Returns:
        a :class:`hbm.infer.Predictive` with ``mean``, ``ess`` and ``se`` (see the module
        docstring for the units of ``ess`` and ``se``).
    """
    if not isinstance(tables, DirichletTables):
        raise TypeError(f"tables must be DirichletTables, got {type(tables).__name__}")
    network = tables.network
    if network.dynamic:
        return _dynamic(tables, evidence, query, key=key, n_draws=n_draws, mask=mask, chunk=chunk)
    query = infer._check_names(network, evidence, query)
    for q in query:
        if network.plate(q) != "trial":
            raise ValueError(f"query variable {q!r} is sample-level; the predictive answers trial-level questions")
    if int(n_draws) < 1:
        raise ValueError(f"n_draws must be >= 1, got {n_draws}")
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
        mean_ = _exact(network, p, tables, ev, valid, batch, t, query)
        return infer.Predictive(mean_, np.full(mean_.shape[:len(batch) + 1], np.inf, np.float32),
                                se=np.zeros_like(mean_))
    conc = tables.concentration
    mean = tables.mean()
    n_comp = tables.n_components
    n_draws = int(n_draws)
    if n_comp == 1:
        comps, inner = np.zeros(1, int), n_draws
    else:  # at least two inner draws per component, for its within-component variance
        inner = max(2, -(-n_draws // n_comp))
        keep = min(n_comp, max(1, n_draws // inner))
        comps = np.unique(np.linspace(0, n_comp - 1, keep).round().astype(int))
    # a batch holds whole components (or, with one component, a share of its inner draws)
    if len(comps) == 1:
        per = max(1, min(inner, int(chunk)))
        batches = [(comps, min(per, inner - s)) for s in range(0, inner, per)]
        width = (1, per)
    else:
        step = max(1, min(len(comps), int(chunk) // inner))
        batches = [(comps[s:s + step], inner) for s in range(0, len(comps), step)]
        width = (step, inner)
    run = dict(network=network, p=p, conc=conc, mean=mean, comps=comps, inner=inner, batches=batches,
               width=width, query=query, t=t)
    # open rows: each grasp gets its own proposal, so grasps are evaluated one at a time
    flat = int(np.prod(batch, dtype=int))
    if flat == 0:
        raise ValueError(f"no grasps to answer: the evidence's batch shape is {batch}")
    ev_flat = {n: np.broadcast_to(e if network.plate(n) == "sample" or e.ndim == len(full) else e[..., None],
                                  full).reshape((flat, t)) for n, e in ev.items()}
    valid_flat = valid.reshape(flat, t)
    props = _proposals(network, p, tables, ev_flat, valid_flat)
    parts = []
    for i, k in zip(range(flat), jax.random.split(key, max(flat, 1))):
        ev_i = {n: e[i:i + 1] for n, e in ev_flat.items()}
        acc = _evaluate(ev=ev_i, valid=valid_flat[i:i + 1], mask=valid_flat[i:i + 1] if mask is not None else None,
                        batch=(1,), key=k, proposal={n: c[i] for n, c in props.items()}, **run)
        parts.append(acc)
    acc = [np.concatenate([pt[j] for pt in parts]) for j in range(len(parts[0]))]
    out = _finish(acc, inner)
    return infer.Predictive(*(x.reshape(batch + x.shape[1:]) for x in (out.mean, out.ess)),
                            se=out.se.reshape(batch + out.se.shape[1:]))


def _dynamic(tables: DirichletTables, evidence: Mapping, query, *, key, n_draws, mask, chunk) -> infer.Predictive:
    """:func:`predictive` of a dynamic network. When every lagged parent's variable is in the
    evidence and the mask only cuts a grasp's end, the lagged parent ``X[t-1]`` is an observed
    variable like any other -- ``X`` shifted by one sample, ``<start>`` first -- and the grasp is
    a static network's (each lagged reference a root of its own, whose identical rows in every
    component and hypothesis cancel from the answer): the rows are integrated as there, exactly
    where nothing is latent. Otherwise (a latent chain such as ``P[t-1]``, or a gap inside a
    grasp) ``n_draws`` Dirichlet draws weighted by each grasp's likelihood
    (:func:`hbm.infer.predictive`)."""
    network = tables.network
    query = infer._check_names(network, evidence, query)
    ev = {n: np.asarray(infer._check_codes(network, n, e)) for n, e in evidence.items()}
    lags = list(network.lagged)
    if any(lag_source(p) not in ev for p in lags):
        return infer.predictive(network, tables.sample(key, n_draws), evidence, query, mask=mask, chunk=chunk)
    if mask is not None:
        m = np.asarray(mask)
        sample_ev = [n for n in ev if network.plate(n) == "sample"]
        full = np.broadcast_shapes(m.shape, *(ev[n].shape for n in sample_ev))
        m = np.broadcast_to(m, full)
        cut = np.all(m[..., 1:] <= m[..., :-1], axis=-1) if m.dtype == bool else np.ones(full[:-1], bool)
        if not cut.all():  # each grasp on its own path: exact unless its mask has a gap
            return _split(tables, ev, query, cut, m, full, key=key, n_draws=n_draws, chunk=chunk)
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
    return predictive(DirichletTables(static, conc), ev, query, key=key, n_draws=n_draws, mask=mask, chunk=chunk)


def _split(tables, ev, query, cut, mask, full, *, key, n_draws, chunk) -> infer.Predictive:
    """:func:`_dynamic` for a batch in which some grasps' masks have gaps: those grasps get
    weighted draws, the others the exact path; the answers put back in batch order."""
    network = tables.network
    batch, t = full[:-1], full[-1]
    flat = int(np.prod(batch, dtype=int))
    ev_flat = {n: (np.broadcast_to(e, full).reshape(flat, t) if network.plate(n) == "sample"
                   else np.broadcast_to(e, batch).reshape(flat)) for n, e in ev.items()}
    m_flat, ok = mask.reshape(flat, t), cut.reshape(flat)
    q = tuple(network[n].card for n in query)
    mean, se = np.zeros((flat, t) + q, np.float32), np.zeros((flat, t) + q, np.float32)
    ess = np.zeros((flat, t), np.float32)
    k_exact, k_draws = jax.random.split(key)
    for rows, k in ((np.flatnonzero(ok), k_exact), (np.flatnonzero(~ok), k_draws)):
        sub = {n: e[rows] for n, e in ev_flat.items()}
        if ok[rows[0]]:
            pr = _dynamic(tables, sub, query, key=k, n_draws=n_draws, mask=m_flat[rows], chunk=chunk)
        else:
            pr = infer.predictive(network, tables.sample(k, n_draws), sub, query, mask=m_flat[rows], chunk=chunk)
        mean[rows], ess[rows] = np.asarray(pr.mean), np.asarray(pr.ess)
        se[rows] = np.asarray(pr.se)
    return infer.Predictive(mean.reshape(batch + mean.shape[1:]), ess.reshape(batch + (t,)),
                            se=se.reshape(batch + se.shape[1:]))


#: grasps per call of the compiled exact sum (memory: components x hypotheses x grasps, float64)
EXACT_GRASPS = 64


def _bucket(n: int) -> int:
    """``n`` rounded up to the next of 1, 2, 3, 4, 6, 8, 12, 16, 24, ...: padded shapes repeat
    across folds and studies, so the compiled sum is reused (at most a third is padding)."""
    b = 1
    while b < n:
        b = b * 3 // 2 if b >= 2 and (b & (b - 1)) == 0 else (1 << b.bit_length() if b > 1 else 2)
    return b


def _exact(network: Network, p: _Plan, tables: DirichletTables, ev: Mapping, valid: np.ndarray, batch, t: int,
           query) -> np.ndarray:
    """The answers when every relevant sample row is closed: for each hypothesis h,

        ``log P_d(h, data_1..t) = log P_d(h, trial evidence) + sum over closed tables of the
        Dirichlet-multinomial terms of samples 1..t``

    for every component d, then ``P(h | data_1..t) ∝ sum_d exp(...)`` -- no filter, no draws.
    The trial part is small and computed here; the closed terms and the sum over components run
    in one compiled float64 program (:func:`_exact_sum`) over padded (bucketed) shapes."""
    hyp = p.hyp
    cards = tuple(network[h].card for h in hyp)
    n_h = int(np.prod(cards, dtype=int))
    hcfg = np.array(list(itertools.product(*(range(c) for c in cards))), np.int64).reshape(n_h, len(hyp))
    g = int(np.prod(batch, dtype=int))
    if g == 0:
        raise ValueError(f"no grasps to answer: the evidence's batch shape is {batch}")
    d = tables.n_components
    mean = tables.mean()
    # log P_d(h, trial evidence): the trial tables at their means, (D, H, G)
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
    # shapes padded to buckets: components (weight zero), grasps (copies of the first) and
    # samples (not valid) -- the compiled sum is reused across folds, priors and studies
    dp, tp = _bucket(d), _bucket(t)
    gb = min(_bucket(g), EXACT_GRASPS)
    gp = -(-g // gb) * gb
    prior = np.pad(prior, ((0, dp - d), (0, 0), (0, gp - g)), constant_values=-np.inf)

    def pad(x, fill=0):  # (..., *batch, T) -> (..., gp, tp)
        x = x.reshape(x.shape[:x.ndim - len(batch) - 1] + (g, t))
        return np.pad(x, [(0, 0)] * (x.ndim - 2) + [(0, gp - g), (0, tp - t)], constant_values=fill)

    closed, concs, ks = [], [], []
    for n in p.closed:
        c = _Closed(network, n, hyp, ev, batch, t, valid)
        hmap = np.zeros(n_h, np.int32)
        if c.hp:
            hmap = np.ravel_multi_index(tuple(hcfg[:, hyp.index(q)] for q in c.hp), c.cfg_shape).astype(np.int32)
        concs.append(np.pad(tables.concentration[n].reshape(d, -1), ((0, dp - d), (0, 0)), constant_values=1.0))
        closed.append((pad(c.cell).astype(np.int32), pad(c.rows).astype(np.int32),
                       pad(c.n_cell).astype(np.float64), pad(c.n_row).astype(np.float64), hmap))
        ks.append(c.k)
    valid_p = pad(np.asarray(valid).reshape(g, t), False).astype(bool)
    parts = []
    with jax.enable_x64(True):
        concs_j = tuple(jnp.asarray(a) for a in concs)
        for s0 in range(0, gp, gb):
            sl = slice(s0, s0 + gb)
            parts.append(np.asarray(_exact_sum(
                jnp.asarray(prior[:, :, sl]), concs_j,
                tuple((cl[:, sl], rw[:, sl], nc[:, sl], nr[:, sl], hm) for cl, rw, nc, nr, hm in closed),
                jnp.asarray(valid_p[sl]), tuple(ks))))
    log_joint = np.concatenate(parts, axis=1)[:, :g, :t]                      # (H, G, T)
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


def _to_query(x: np.ndarray, hyp: Sequence[str], query: Sequence[str]) -> np.ndarray:
    """``(..., *hypothesis cards)`` -> ``(..., *query cards)``: the hypothesis variables that are
    not queried summed out, the rest in the query's order."""
    lead = x.ndim - len(hyp)
    other = tuple(lead + j for j, h in enumerate(hyp) if h not in query)
    if other:
        x = x.sum(axis=other)
    kept = [h for h in hyp if h in query]
    return np.moveaxis(x, [lead + kept.index(q) for q in query], list(range(lead, lead + len(query))))


@functools.partial(jax.jit, static_argnames=("ks",))
def _exact_sum(prior, concs, closed, valid, ks):
    """``log sum_d exp(log P_d(h, data_1..t))`` for every sample t, ``(H, grasps, samples)``.

    ``prior``: ``(D, H, G)``; per closed table its flat concentrations ``(D, rows * k)`` in
    ``concs``, its number of states in ``ks`` and in ``closed`` ``(cell, row, n_cell, n_row,
    hmap)``: the cell and row of every sample under each configuration of the table's hypothesis
    parents ``(C, G, T)``, the counts of the same cell and row before it, and each hypothesis'
    configuration ``(H,)``. One step per sample carries each table's running log terms
    ``(D, C, G)``: the Dirichlet-multinomial factor of sample t is
    ``(a_cell + n_cell) / (a_row + n_row)``."""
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


#: Proposal of the open rows for a grasp: ``Dirichlet(a + TEMPER * expected counts)``, the
#: expected counts from every sample's own posterior under the mean tables. Half the counts make
#: the proposal wider than the grasp's posterior, so the weights stay bounded while the
#: expected counts are within a factor of two of the true ones.
TEMPER = 0.5
#: Share of evaluations whose open rows are drawn from their prior (defensive importance
#: sampling): the weight p / ((1 - e) q + e p) of any draw is at most 1 / e.
DEFENSIVE = 0.1


def _proposals(network: Network, p: _Plan, tables: DirichletTables, ev: Mapping, valid: np.ndarray) -> dict:
    """``{open table: (grasps, *table_shape)}`` expected counts per grasp (times TEMPER), under
    the components' average mean tables.

    For every valid sample, the posterior of the table's latent family members given the
    sample's evidence and each hypothesis; averaged over the hypotheses with the grasp's own
    posterior of them, except for the family's hypothesis members, which stay fixed: the row of
    a hypothesis gets the counts it would have under that hypothesis."""
    mean = {n: np.asarray(m.mean(0), np.float32) for n, m in tables.mean().items()}
    n_g, t = valid.shape
    hyp = p.hyp
    nh = len(hyp)
    # the grasp's posterior of the hypotheses after its last sample
    post_h, _ = infer.filter(network, mean, {n: ev[n] for n in p.evidence}, hyp, semantics="trial",
                             mask=valid, log_evidence=True, on_impossible="nan")
    g = np.asarray(post_h, np.float64)[:, -1]
    g = np.where(np.isfinite(g), g, 1.0 / np.prod(g.shape[1:]))           # (grasps, *hyp)
    rows = {n: e.reshape(-1) for n, e in ev.items()}
    out = {}
    for n in p.open:
        fam = network.parents(n) + (n,)
        latent = tuple(v for v in fam if v not in ev and network.plate(v) == "sample")
        fixed_h = [j for j, h in enumerate(hyp) if h in fam]
        joint = np.asarray(infer.posterior(network, mean, rows, hyp + latent), np.float64)
        lat_axes = tuple(range(1 + nh, joint.ndim))
        cond = joint / np.maximum(joint.sum(axis=lat_axes, keepdims=True), 1e-300)   # P(latent | h, sample)
        cond = cond.reshape((n_g, t) + cond.shape[1:])
        w = g
        if fixed_h:  # condition the grasp's posterior on the hypothesis members of the family
            w = w / np.maximum(w.sum(axis=tuple(1 + j for j in range(nh) if j not in fixed_h), keepdims=True), 1e-300)
        w = w.reshape((n_g, 1) + w.shape[1:] + (1,) * len(latent))
        resp = (cond * w)
        free = tuple(2 + j for j in range(nh) if j not in fixed_h)
        resp = resp.sum(axis=free) if free else resp                        # (grasps, t, *fixed hyp, *latent)
        resp = resp * valid.reshape((n_g, t) + (1,) * (resp.ndim - 2))
        members = tuple(hyp[j] for j in fixed_h) + latent
        counts = np.zeros((n_g,) + network.table_shape(n))
        g_idx = np.broadcast_to(np.arange(n_g)[:, None], (n_g, t))
        for cfg in itertools.product(*(range(network[v].card) for v in members)):
            val = dict(zip(members, cfg))
            idx = tuple(np.full((n_g, t), val[v]) if v in val else
                        np.broadcast_to(ev[v], (n_g, t)) for v in fam)
            np.add.at(counts, (g_idx,) + idx, resp[(slice(None), slice(None)) + cfg])
        out[n] = TEMPER * counts
    return out


def _log_dirichlet(theta: np.ndarray, a: np.ndarray) -> np.ndarray:
    """log Dirichlet density of every row (last axis), float64."""
    from scipy.special import gammaln

    return gammaln(a.sum(-1)) - gammaln(a).sum(-1) + ((a - 1) * np.log(np.maximum(theta, 1e-300))).sum(-1)


def _evaluate(network, p, conc, mean, comps, inner, batches, width, query, t, ev, valid, mask, batch, key,
              proposal):
    """Running sums of the weighted answers over every batch of evaluations (see _accumulate),
    the open rows drawn from each grasp's ``proposal`` (the exact path is :func:`_exact`)."""
    closed = [_Closed(network, n, p.hyp, ev, batch, t, valid) for n in p.closed]
    nh = len(p.hyp)
    nb = len(batch)
    acc, top = None, None
    for bi, (kb, (cs, m)) in enumerate(zip(jax.random.split(key, len(batches)), batches)):
        # pad to a fixed width so the filter compiles once; padding gets weight zero
        cu = np.concatenate([cs, np.full(width[0] - len(cs), cs[0])])
        comp = np.repeat(cu, width[1])
        draw = {}
        for n in network.names:
            if n in p.closed:  # integrated below; a uniform table is a constant factor
                draw[n] = np.full((len(comp),) + network.table_shape(n), 1.0 / network[n].card, np.float32)
            elif n not in p.open:
                draw[n] = mean[n][comp].astype(np.float32)
        rng = _generator(kb)
        # defensive mixture: with probability DEFENSIVE an evaluation's open rows come from
        # their prior, else from the grasp's proposal -- the weights stay below 1 / DEFENSIVE
        prop = {n: conc[n] + proposal[n][None] for n in p.open}
        pick = rng.random(len(comp)) < DEFENSIVE
        for n in p.open:
            a = prop[n][comp]
            a[pick] = conc[n][comp[pick]]
            draw[n] = _dirichlet(rng, a)
        post, log_ev = infer.filter(network, draw, {n: ev[n] for n in p.evidence}, p.hyp, semantics="trial", mask=mask,
                                    log_evidence=True, on_impossible="nan")
        with np.errstate(divide="ignore", invalid="ignore"):
            joint = np.log(np.asarray(post, np.float64)) + log_ev.reshape(log_ev.shape + (1,) * nh)
        joint = np.where(np.isnan(joint), -np.inf, joint)
        lp = lq = 0.0  # importance weights, over the rows each hypothesis uses
        for n in p.open:
            th = np.asarray(draw[n], np.float64)
            lp = lp + _rows_of_hypotheses(network, n, _log_dirichlet(th, conc[n][comp]), p.hyp, nb)
            lq = lq + _rows_of_hypotheses(network, n, _log_dirichlet(th, prop[n][comp]), p.hyp, nb)
        joint = joint + lp - np.logaddexp(np.log1p(-DEFENSIVE) + lq, np.log(DEFENSIVE) + lp)
        joint = joint.reshape(width + joint.shape[1:])            # (comp, inner, *batch, time, *hyp)
        for c in closed:
            joint = joint + _align_closed(c, c.log_terms(conc[c.name][cu]), p.hyp, network, nb)[:, None]
        joint[len(cs):] = -np.inf
        joint[:, m:] = -np.inf
        log_w = _logsumexp(joint, axis=tuple(range(joint.ndim - nh, joint.ndim)))   # (comp, inner, *batch, time)
        with np.errstate(invalid="ignore", over="ignore"):
            share = np.exp(joint - log_w.reshape(log_w.shape + (1,) * nh))
        share = np.where(np.isfinite(log_w).reshape(log_w.shape + (1,) * nh), share, 0.0)
        share = _to_query(share, p.hyp, query)
        flat = log_w.reshape((-1,) + log_w.shape[2:])
        if top is None:
            top = np.full(flat.shape[1:], -np.inf)
        top, scale, w = infer._reference(top, flat)
        w = w.reshape(log_w.shape)
        acc = _accumulate(acc, scale, w, share, grouped=len(comps) > 1)
    return acc


def _rows_of_hypotheses(network, name, lr, hyp, nb):
    """Per-row log ratios ``(evals, *parent cards)`` summed over the rows a hypothesis uses --
    every row but those fixed by a hypothesis variable (other rows' ratios are 0 or cancel:
    see :func:`_proposals`) -- as ``(evals, *[1]*nb, 1, *[card or 1 per hypothesis var])``."""
    parents = network.parents(name)
    hp = [j for j, q in enumerate(parents) if q in hyp]
    rest = tuple(1 + j for j in range(len(parents)) if j not in hp)
    x = lr.sum(axis=rest) if rest else lr
    order = sorted(range(len(hp)), key=lambda k: hyp.index(parents[hp[k]]))
    x = np.transpose(x, (0,) + tuple(1 + k for k in order))
    shape = (x.shape[0],) + (1,) * (nb + 1) + tuple(network[h].card if h in [parents[j] for j in hp] else 1
                                                     for h in hyp)
    return x.reshape(shape)


def _align_closed(c: "_Closed", lt: np.ndarray, hyp, network, nb: int) -> np.ndarray:
    """``(comp, *cfg, *batch, time)`` -> ``(comp, *batch, time, *[card or 1 per hypothesis var])``."""
    k = len(c.hp)
    lt = np.moveaxis(lt, list(range(1, 1 + k)), list(range(lt.ndim - k, lt.ndim)))
    order = sorted(range(k), key=lambda j: hyp.index(c.hp[j]))   # parent order -> hypothesis order
    lt = np.transpose(lt, tuple(range(2 + nb)) + tuple(2 + nb + j for j in order))
    return lt.reshape(lt.shape[:2 + nb] + tuple(network[h].card if h in c.hp else 1 for h in hyp))


def _accumulate(acc, scale, w, share, grouped: bool):
    """Running float64 sums over evaluations, rescaled to the new reference maximum by ``scale``:
    ``b = w`` (an evaluation's weight) and ``a = w * share`` (its weight on each answer);
    sums of a, b, a^2, ab, b^2 and -- grouped by component -- of the component means' squares
    times the group size (for the within-component variance)."""
    extra = (1,) * (share.ndim - w.ndim)
    b = w
    a = w.reshape(w.shape + extra) * share
    m = w.shape[1]
    bm, am = b.mean(1), a.mean(1)
    bx = b.reshape(b.shape + extra)
    parts = [a.sum((0, 1)), b.sum((0, 1)), (a * a).sum((0, 1)), (a * bx).sum((0, 1)), (b * b).sum((0, 1))]
    if grouped:
        bmx = bm.reshape(bm.shape + extra)
        parts += [m * (am * am).sum(0), m * (am * bmx).sum(0), m * (bm * bm).sum(0)]
    else:
        parts += [np.zeros_like(parts[0]), np.zeros_like(parts[0]), np.zeros_like(parts[1])]
    if acc is None:
        return parts
    s1 = scale.reshape(scale.shape + extra)
    factors = [s1, scale, s1**2, s1**2, scale**2, s1**2, s1**2, scale**2]
    return [old * f + new for old, f, new in zip(acc, factors, parts)]


def _finish(acc, inner: int) -> infer.Predictive:
    """Mean, effective number of evaluations and the delta-method Monte Carlo error over the
    inner draws (the components are a fixed mixture)."""
    sa, sb, saa, sab, sbb, ga, gab, gb = acc
    if np.any(sb == 0):
        idx = tuple(int(i) for i in np.argwhere(sb == 0)[0])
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


def _logsumexp(x: np.ndarray, axis) -> np.ndarray:
    m = np.max(x, axis=axis, keepdims=True)
    m = np.where(np.isfinite(m), m, 0.0)
    with np.errstate(divide="ignore"):
        return np.squeeze(np.log(np.sum(np.exp(x - m), axis=axis, keepdims=True)) + m, axis=axis)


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


def known(network: Network, population: Mapping, kappa: float, floor: float | None = None) -> DirichletTables:
    """A new subject's tables when the population tables and the concentration are known (the
    simulator's truth): every row ``Dirichlet(max(kappa * row, floor))``, one component -- the
    reference ``oracle_new_subject``. ``floor`` defaults to the simulator's."""
    if floor is None:
        from features.simulate import CONCENTRATION_FLOOR as floor
    if not np.isfinite(kappa) or kappa <= 0:
        raise ValueError(f"kappa must be finite and > 0 for a new subject's tables, got {kappa}")
    return DirichletTables(network, {n: np.maximum(kappa * np.asarray(population[n], np.float64), floor)[None]
                                     for n in network.names})
