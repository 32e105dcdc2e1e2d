"""Table draws fitted to each grasp: the whole tables an answer needs, drawn from a mixture fitted
to the grasp it answers instead of from their prior.

The paper's recursion reads every table at every sample, so its posterior predictive
``E[f_t(tables) | grasp so far]`` is a Monte Carlo average over table draws
(:func:`hbm.infer.predictive`), each weighed by the grasp's likelihood ``L_t``. Drawn from a new
subject's prior ``Dirichlet(kappa mu)``, the draws fit the grasp worse and worse as it goes on (a
grasp of 90 samples informs ~15 free entries of Eq. 1: the power row under its hypothesis, the
force rows under each power level, velocity), and the weights collapse onto a few draws.

Here grasp ``g`` gets its own draws, from

    ``q_g(tables | c) = DEFENSIVE Dir(a_c) + (1 - DEFENSIVE) / (J S) sum_j sum_s sum_h pi_gh(t_j) Dir(a_c + n_ghs(t_j))``

for a draw of component ``c`` (its concentrations ``a_c``; one per posterior draw of a
hierarchical prior's ``mu, kappa``): ``n_gh(t)`` are the grasp's expected counts of every table
after its first ``t`` valid samples under hypothesis ``h`` (a joint state of the unobserved
trial-level variables), the latent sample-level values filled in by their posterior under the
components' mean tables, with the open rows' counts scaled by each of :data:`OPEN_COUNTS` (``s``);
``pi_gh(t)`` is that posterior of the hypotheses. The checkpoints ``t_j`` are the fractions
:data:`FRACTIONS` of the grasp's valid samples: the answer after sample ``t`` wants the posterior
given samples ``1..t``, and from the first checkpoint on the mixture has a component at most
twice as wide as that posterior (in counts), before it the prior -- a proposal narrower than its
target would give weights of infinite variance. (The proposal reads the whole grasp, so an
answer's draws depend on later samples too; each answer's estimate is still of its own target.) The prior's share ``DEFENSIVE`` bounds every weight by ``1 / DEFENSIVE`` times the
likelihood. Components of a negligible share are left out (:data:`PRUNE`).

A draw's log weight against its prior is ``log p(tables | c) - log q_g(tables | c)`` (returned
with the draws), exact up to float32 rounding: the component ``c`` is drawn as the prior draws
it, so only the Dirichlet rows given ``c`` enter the ratio, and only the rows some component of
the grasp counts. With that ratio, :func:`hbm.infer.predictive` (``log_weights``, ``per_trial``)
estimates the same posterior predictive as the prior's draws -- the same target, with draws
where the grasp's posterior is.

Measured (docs/architecture.md, "The paper semantics of a new subject"): on the demo's
hierarchical answers (seed 0) 1,000 fitted draws a grasp give a worst-cell standard error at
the last sample of median 0.052 and 95% quantile 0.118, against 0.071 and 0.172 with 8,000 of
the prior's draws shared by the grasps, in less time (2.4-2.6 s against 3.6 s a fold). Where a grasp barely moves its
prior (a conjugate posterior of five training subjects) they gain little, and where the
components are unlike each other, nothing: the answers are then limited by how unevenly the
components explain the grasp, which these draws (spread over the components as the prior's)
do not adapt to.

Example -- a hierarchical posterior ``post`` (:func:`hbm.fit.mcmc`), a held-out subject's
evidence ``ev`` (sample-level ``(grasps, time)``, trial-level ``(grasps,)``) and mask ``m``::

    dist = hbm.collapsed.from_posterior(post)          # the new subject's tables
    pred = hbm.proposal.predictive(dist, ev, ("B", "S"), key=jax.random.key(0), n_draws=1000, mask=m)
    pred.mean, pred.se, pred.ess   # (grasps, time, 4, 2) answers, their Monte Carlo error, effective draws
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from hbm import infer
from hbm.collapsed import DirichletTables, _hypotheses, draw_components, plan
from hbm.tables import host_rng, log_dirichlet_draws

#: The checkpoints of a grasp's counts, as fractions of its valid samples: consecutive ones differ
#: by a factor 2, so every later sample's posterior has a component no more than twice as wide.
FRACTIONS = (1 / 4, 1 / 2, 1.0)
#: The shares of their expected counts that the open rows (a latent variable's and its
#: children's) get, one set of components each. The latent values are uncertain, so the rows'
#: posterior is wider than their expected counts say (a mixture over the latent sequences), and a
#: proposal narrower than its target has weights of infinite variance. Measured (one seed each,
#: 1,000 draws a grasp): 0.75 kept the most effective draws on a hierarchical posterior of the
#: demo (97 at the median grasp's last sample, against 83 with 1.0 and 82 with both 0.5 and 1.0)
#: and as many as both on a rig whose latent phase is poorly identified; one scale costs half
#: the components of two. The closed rows' counts are exact.
OPEN_COUNTS = (0.75,)
#: Share of a grasp's draws from the prior itself (defensive importance sampling).
DEFENSIVE = 0.1
#: Components of a grasp's mixture with less than this share of its largest are left out of it.
PRUNE = 1e-3
#: Grasps answered at once by :func:`predictive` (its draws' memory: draws x grasps x table entries).
GRASP_BLOCK = 64
#: Draws x grasps x components x counted entries in one call of the log-ratio kernel (memory).
RATIO_BUDGET = 1 << 23


@dataclass(frozen=True)
class Mixture:
    """Each grasp's fitted mixture (:func:`fit`): ``counts[table]`` ``(grasps, K, *shape)`` the
    pseudo-counts component ``k`` adds to every draw's concentrations (the prior itself, one of
    them: none; only the tables some component counts are listed), ``log_share`` ``(grasps,
    K)`` the components' log shares (``-inf`` for padding)."""

    tables: DirichletTables
    counts: dict
    log_share: np.ndarray

    def sample(self, key: jax.Array, n: int, dtype=np.float32, with_components: bool = False):
        """``n`` draws for every grasp: ``({name: (n, grasps, *shape)}, (n, grasps))``, the
        draws and their log weights ``log p(tables | c) - log q_g(tables | c)``; with
        ``with_components`` also ``(n, grasps)`` each draw's component ``c`` of :attr:`tables`,
        between the two. Draw ``i`` is of component ``i mod D`` for every grasp when ``n >= D``
        (a component with one draw more than another weighs correspondingly less, so the
        components count alike), else ``i * D // n``: ``n`` components evenly spaced, each once
        (the mixture of those, as a posterior's ``n`` draws stand for it)."""
        n = int(n)
        if n < 1:
            raise ValueError(f"n_draws must be >= 1, got {n}")
        network, tables = self.tables.network, self.tables
        n_g = self.log_share.shape[0]
        rng = host_rng(key)
        d = tables.n_components
        comps = np.broadcast_to(draw_components(n, d)[:, None], (n, n_g))
        cum = np.cumsum(np.exp(self.log_share), axis=1)
        pick = (rng.random((n, n_g, 1)) * cum[None, :, -1:] > cum[None]).sum(-1)   # (n, grasps): q_g's component
        pick = np.minimum(pick, cum.shape[1] - 1)
        out, logs = {}, {}
        for name in network.names:
            a = tables.concentration[name][comps]                                  # (n, grasps, *shape)
            c = self.counts.get(name)
            conc = a + c[np.arange(n_g)[None], pick] if c is not None else a
            lt = log_dirichlet_draws(rng, conc)
            out[name] = np.maximum(np.exp(lt).astype(dtype), np.finfo(dtype).tiny)
            if c is not None:
                logs[name] = lt
        ratio = _log_ratio(network, tables, comps, self.counts, logs, self.log_share, n, n_g)
        if n >= d and n % d:   # some components have one draw more: each draw weighs 1 / (D share_c)
            per_comp = np.bincount(comps[:, 0], minlength=d)
            ratio = ratio + np.log(n / (d * per_comp[comps[:, 0]]))[:, None]
        return (out, comps, ratio) if with_components else (out, ratio)


def fit(tables: DirichletTables, evidence: Mapping[str, object], query: Sequence[str], mask=None) -> Mixture:
    """The mixture fitted to each grasp (see the module's docstring).

    Args:
        tables: the table distribution the draws stand for (its components and concentrations).
        evidence: ``{name: codes}``, sample-level ``(grasps, time)``, trial-level ``(grasps,)``.
        query: the trial-level variables the answers are about (with the unobserved trial-level
            variables, the hypotheses).
        mask: optional boolean ``(grasps, time)``: the valid samples.

    Raises:
        ValueError: evidence not of one batch axis of grasps, or no sample-level evidence.
    """
    network = tables.network
    query = infer._check_names(network, evidence, query)
    ev = {k: np.asarray(infer._check_codes(network, k, e)) for k, e in evidence.items()}
    full = _grasps_time(network, ev, mask)
    p = plan(network, ev, query)
    if not any(network.plate(k) == "sample" for k in p.evidence):
        raise ValueError("fitted table draws need sample-level evidence that can inform the query (the time axis)")
    valid = np.ones(full, bool) if mask is None else np.broadcast_to(np.asarray(mask, bool), full)
    flat = {}
    for k in p.evidence:
        e = ev[k]
        if network.plate(k) == "trial" and e.ndim == 1:
            e = e[:, None]
        flat[k] = np.broadcast_to(e, full)
    return Mixture(tables, *_prune(*_components(network, p, tables, flat, valid)))


def draws(tables: DirichletTables, evidence: Mapping[str, object], query: Sequence[str], *, key: jax.Array,
          n_draws: int, mask=None, dtype=np.float32) -> tuple[dict, np.ndarray]:
    """``n_draws`` table draws for each grasp from the mixture fitted to it (:func:`fit`), and
    their log weights against ``tables``: ``({name: (n_draws, grasps, *shape)}, (n_draws,
    grasps) float64)`` -- :func:`hbm.infer.predictive`'s ``per_trial`` draws and ``log_weights``.

    Raises:
        ValueError: as :func:`fit`, or ``n_draws`` < 1.
    """
    if int(n_draws) < 1:
        raise ValueError(f"n_draws must be >= 1, got {n_draws}")
    return fit(tables, evidence, query, mask).sample(key, n_draws, dtype)


def _grasps_time(network, evidence: Mapping, mask) -> tuple:
    """``(grasps, time)`` of evidence and mask together (:func:`hbm.infer._batch_time`).

    Raises:
        ValueError: no sample-level evidence, shapes that do not broadcast, or not one batch axis.
    """
    if not any(k in network and network.plate(k) == "sample" for k in evidence):
        raise ValueError("fitted table draws need sample-level evidence (the time axis)")
    full = infer._batch_time(network, evidence, mask)
    if not full:
        raise ValueError("evidence and mask shapes do not broadcast to (grasps, time): "
                         + ", ".join(f"{k}{tuple(np.shape(e))}" for k, e in evidence.items())
                         + ("" if mask is None else f", mask{tuple(np.shape(mask))}"))
    if len(full) != 2:
        raise ValueError(f"fitted table draws take evidence of shape (grasps, time); evidence and mask "
                         f"broadcast to {full}")
    return full


def predictive(tables: DirichletTables, evidence: Mapping[str, object], query: Sequence[str], *,
               key: jax.Array, n_draws: int, mask=None, block: int | None = None) -> infer.Predictive:
    """The paper semantics' posterior predictive of every grasp from ``n_draws`` draws fitted to
    it (:func:`draws`, :func:`hbm.infer.predictive` with ``log_weights`` and ``per_trial``),
    ``block`` grasps at a time (default :data:`GRASP_BLOCK`), so that memory does not grow with
    the number of grasps. The first block's draws are those of ``key``, block ``b``'s of
    ``fold_in(key, b)``.

    Raises:
        ValueError: as :func:`fit`, or ``n_draws`` < 1.
    """
    network = tables.network
    if int(n_draws) < 1:
        raise ValueError(f"n_draws must be >= 1, got {n_draws}")
    if block is not None and int(block) < 1:
        raise ValueError(f"block must be >= 1 grasp, got {block}")
    query = infer._check_names(network, evidence, query)
    full = _grasps_time(network, evidence, mask)
    n_g = full[0]
    if n_g == 0:
        raise ValueError("no grasps to answer: the evidence's batch axis has length 0")
    ev = {k: np.broadcast_to(np.asarray(e), full if np.ndim(e) == 2 or network.plate(k) == "sample" else (n_g,))
          for k, e in evidence.items()}
    valid = None if mask is None else np.broadcast_to(np.asarray(mask), full)
    step = int(block or GRASP_BLOCK)
    parts = []
    for b, s in enumerate(range(0, n_g, step)):
        rows = slice(s, min(n_g, s + step))
        ev_b = {k: e[rows] for k, e in ev.items()}
        m_b = None if valid is None else valid[rows]
        d, log_w = draws(tables, ev_b, query, key=key if b == 0 else jax.random.fold_in(key, b), n_draws=n_draws,
                         mask=m_b)
        parts.append(infer.predictive(network, d, ev_b, query, semantics="paper", mask=m_b, log_weights=log_w,
                                      per_trial=True))
    if len(parts) == 1:
        return parts[0]
    return infer.Predictive(*(np.concatenate([np.asarray(getattr(x, f)) for x in parts]) for f in ("mean", "ess")),
                            se=np.concatenate([np.asarray(x.se) for x in parts]))


def _components(network, p, tables: DirichletTables, ev: Mapping, valid: np.ndarray) -> tuple[dict, np.ndarray]:
    """The mixture's counts ``{table: (grasps, K, *shape)}`` for the tables some component counts
    (component 0 the prior: none; :func:`_prune` reorders them) and the components' log shares
    ``(grasps, K)``."""
    n_g, t = valid.shape
    hyp = p.hyp
    _, hcfg = _hypotheses(network, hyp)
    n_h = len(hcfg)
    mean = {k: np.asarray(m.mean(0), np.float32) for k, m in tables.mean().items()}
    nv = valid.sum(1)
    # the checkpoints: the index of the ceil(f * valid)-th valid sample of each grasp
    order = np.cumsum(valid, axis=1)                                                # valid samples so far
    at = np.zeros((len(FRACTIONS), n_g), np.int64)
    for j, f in enumerate(FRACTIONS):
        want = np.maximum(1, np.ceil(f * nv)).astype(np.int64)
        at[j] = np.argmax(order >= want[:, None], axis=1)
    if hyp:
        post = infer.filter(network, mean, {k: ev[k] for k in p.evidence}, hyp, semantics="trial", mask=valid,
                            on_impossible="nan")
        post = np.asarray(post, np.float64).reshape(n_g, t, n_h)
        post = np.where(np.isfinite(post), post, 1.0 / n_h)
    else:
        post = np.ones((n_g, t, 1))
    pi = post[np.arange(n_g)[None], at]                                            # (J, grasps, H)
    pi = pi / pi.sum(-1, keepdims=True)
    n_j, n_s = len(FRACTIONS), len(OPEN_COUNTS)
    per_scale = pi.transpose(1, 0, 2)[:, :, None]                                   # (grasps, J, 1, H)
    share = np.concatenate([np.full((n_g, 1), DEFENSIVE), (1 - DEFENSIVE) / (n_j * n_s) * np.broadcast_to(
        per_scale, (n_g, n_j, n_s, n_h)).reshape(n_g, -1)], axis=1)
    counts = {}
    none = nv == 0
    for name in p.trial:
        c = np.zeros((n_g, n_h) + network.table_shape(name))
        idx = []
        for v in network.parents(name) + (name,):
            if v in hyp:
                idx.append(np.broadcast_to(hcfg[:, hyp.index(v)][None], (n_g, n_h)))
            else:
                idx.append(np.broadcast_to(ev[v][:, :1], (n_g, n_h)))
        c[(np.arange(n_g)[:, None], np.arange(n_h)[None]) + tuple(idx)] = 1.0
        counts[name] = np.broadcast_to(c[:, None], (n_g, n_j) + c.shape[1:])
    rows = {k: e.reshape(-1) for k, e in ev.items()}
    g_idx = np.broadcast_to(np.arange(n_g)[:, None], (n_g, t))
    given = {}   # latent variables -> P(latent | h, sample): the force tables of Eq. 1 share P's
    for name in p.closed + p.open:
        fam = network.parents(name) + (name,)
        latent = tuple(v for v in fam if v not in ev and network.plate(v) == "sample")
        if latent not in given:
            joint = np.asarray(infer.posterior(network, mean, rows, hyp + latent), np.float64)
            joint = joint.reshape((n_g, t, n_h) + joint.shape[1 + len(hyp):])
            lat_axes = tuple(range(3, joint.ndim))
            cond = joint / np.maximum(joint.sum(axis=lat_axes, keepdims=True), 1e-300)
            given[latent] = cond * valid.reshape((n_g, t) + (1,) * (cond.ndim - 2))
        cond = given[latent]
        # straight into the checkpoints' counts (grasps, J, H, *shape): a sample counts at every
        # checkpoint at or after it (memory independent of the grasps' length)
        c = np.zeros((n_g, n_j, n_h) + network.table_shape(name))
        upto = np.arange(t)[None, None] <= at.T[:, :, None]                        # (grasps, J, time)
        for h in range(n_h):
            val = dict(zip(hyp, hcfg[h]))
            for cfg in itertools.product(*(range(network[v].card) for v in latent)):
                val.update(zip(latent, cfg))
                w = cond[(slice(None), slice(None), h) + cfg]                           # (grasps, time)
                idx = tuple(np.full((n_g, t), val[v]) if v in val else ev[v] for v in fam)
                for j in range(n_j):
                    np.add.at(c, (g_idx, np.full((n_g, t), j), np.full((n_g, t), h)) + idx, w * upto[:, j])
        c[none] = 0.0
        counts[name] = c
    k_tot = 1 + n_j * n_s * n_h
    out = {}
    for name, c in counts.items():
        scale = np.asarray(OPEN_COUNTS if name in p.open else (1.0,) * n_s).reshape(1, 1, n_s, 1, *(1,) * (c.ndim - 3))
        full = np.zeros((n_g, k_tot) + network.table_shape(name))
        full[:, 1:] = (c[:, :, None] * scale).reshape((n_g, n_j * n_s * n_h) + network.table_shape(name))
        out[name] = full
    with np.errstate(divide="ignore"):   # a hypothesis the mean tables rule out: no share
        return out, np.log(share)


def _prune(counts: dict, log_share: np.ndarray) -> tuple[dict, np.ndarray]:
    """The components of each grasp's mixture whose share is at least :data:`PRUNE` (the prior's
    always is), first in order of share; the mixture is then of those alone (its shares
    renormalised), padded to one number of components with share zero."""
    share = np.exp(log_share)
    share = np.where(share >= PRUNE * share.max(1, keepdims=True), share, 0.0)
    order = np.argsort(-share, axis=1, kind="stable")
    k = int((share > 0).sum(1).max())
    order = order[:, :k]
    share = np.take_along_axis(share, order, axis=1)
    g = np.arange(share.shape[0])[:, None]
    with np.errstate(divide="ignore"):
        return {n: c[g, order] for n, c in counts.items()}, np.log(share / share.sum(1, keepdims=True))


def _log_ratio(network, tables: DirichletTables, comps: np.ndarray, counts: Mapping, logs: Mapping,
               log_share: np.ndarray, n: int, n_g: int) -> np.ndarray:
    """``log p(tables | c) - log q_g(tables | c)`` of every draw ``(n, grasps)``: minus the
    log-sum over the components of their share times ``Dir(a_c + n_k) / Dir(a_c)`` at the draw,
    evaluated on the entries and rows some component counts (every other one cancels)."""
    names = [k for k in network.names if k in counts]
    if not names:
        return np.zeros((n, n_g))
    k_tot = log_share.shape[1]
    # flat entries and rows of the counted tables
    cnt = np.concatenate([counts[k].reshape(n_g, k_tot, -1) for k in names], axis=2)           # (G, K, E)
    lt = np.concatenate([logs[k].reshape(n, n_g, -1) for k in names], axis=2)                # (n, G, E)
    al = np.concatenate([tables.concentration[k][comps].reshape(n, n_g, -1) for k in names], axis=2)  # (n, G, E)
    row_of, off = [], 0
    for k in names:
        shape = network.table_shape(k)
        r = int(np.prod(shape[:-1], dtype=int))
        row_of.append(off + np.repeat(np.arange(r), shape[-1]))
        off += r
    row_of = np.concatenate(row_of)
    n_row = np.zeros((n_g, k_tot, off))
    np.add.at(n_row, (slice(None), slice(None), row_of), cnt)
    a_row = np.zeros((n, n_g, off))
    np.add.at(a_row, (slice(None), slice(None), row_of), al)
    ent, n_ent = _sparse(cnt)
    row, n_rw = _sparse(n_row)
    per = max(1, RATIO_BUDGET // max(1, n_g * k_tot * max(ent.shape[-1], row.shape[-1])))
    out = np.empty((n, n_g))
    fixed = tuple(jnp.asarray(x, jnp.float32 if x.dtype.kind == "f" else jnp.int32)
                  for x in (ent, n_ent, row, n_rw, log_share))
    for s in range(0, n, per):
        e = min(n, s + per)
        out[s:e] = np.asarray(_ratio_kernel(jnp.asarray(lt[s:e], jnp.float32), jnp.asarray(al[s:e], jnp.float32),
                                            jnp.asarray(a_row[s:e], jnp.float32), *fixed))
    return out


def _sparse(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The positive entries of ``x`` ``(G, K, E)`` along its last axis: their indices and values
    ``(G, K, M)``, padded with index 0 and value 0 (whose terms are exactly zero)."""
    pos = x > 0
    m = max(1, int(pos.sum(-1).max()))
    order = np.argsort(~pos, axis=-1, kind="stable")[..., :m]
    vals = np.take_along_axis(x, order, axis=-1)
    keep = np.take_along_axis(pos, order, axis=-1)
    return np.where(keep, order, 0), np.where(keep, vals, 0.0)


@jax.jit
def _ratio_kernel(lt, alpha, a_row, ent, n_ent, row, n_row, log_share):
    """Float32 (an entry's term, ``lgamma(a + n) - lgamma(a)`` for up to ~100 counts, is a few
    hundred, so it is rounded by ~3e-5; a log weight by ~1e-4, which changes a weight by that
    fraction -- far below the Monte Carlo error it serves). float64 was 3.5 times slower."""
    from jax.scipy.special import gammaln, logsumexp

    g = jnp.arange(lt.shape[1])[:, None, None]
    lg_a, lg_r = gammaln(alpha), gammaln(a_row)        # once per draw, not per component
    a = alpha[:, g, ent]
    d = jnp.where(n_ent > 0, n_ent * lt[:, g, ent] - gammaln(a + n_ent) + lg_a[:, g, ent], 0.0).sum(-1)
    d = d + jnp.where(n_row > 0, gammaln(a_row[:, g, row] + n_row) - lg_r[:, g, row], 0.0).sum(-1)
    return -logsumexp(log_share[None] + d, axis=-1)
