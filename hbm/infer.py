"""Exact queries: jitted, batched variable elimination in log space.

All functions take a :class:`~hbm.networks.Network`, tables (``{name: array}``, axes = parents
then the variable; optionally a leading draw axis) and evidence (``{name: int array}``).

* :func:`posterior` -- ``P(query | evidence)`` for a batch of independent evidence rows.
* :func:`log_likelihood` -- ``log P(evidence)`` per row.
* :func:`filter` -- the answer after each sample of a grasp, under the paper's recursive update
  (``semantics="paper"``) or the exact plate model (``semantics="trial"``).
* :func:`informative` -- which evidence variables can change which query variable (d-separation).

A dynamic network (lagged parents ``X[t-1]``) is filtered exactly by the forward algorithm over
its latent chains, per hypothesis of the trial-level variables (:func:`filter`, trial
semantics); ``temper`` raises each sample's likelihood to a power for any network.

How it is computed
------------------
Each conditional table is indexed at the observed states (a gather), leaving one log-factor per
table over its unobserved variables. Variables that are neither queried nor ancestors of the
evidence or query are barren and dropped (their tables sum to one). The remaining unobserved,
non-query variables are eliminated one at a time (greedy smallest-factor order) by broadcasting
sums and ``logsumexp``: exact, and never ``0/0`` unless the evidence itself has probability zero,
which raises :class:`ValueError` naming the row. Filtering is a ``cumsum`` of per-sample log terms
over the time axis -- no Python loop over samples. When the per-sample evidence takes few
distinct combinations (as the paper's discrete features do), the per-sample log terms are
computed once per combination and gathered, so cost per sample is a table lookup.

Every public function validates its input on the host before any work (names, integer dtype,
ranges, shapes) and is compiled once per (network, query, evidence names, shapes): a second
call with the same shapes does not retrace (see :func:`trace_count`).
"""

from __future__ import annotations

import functools
import itertools
from typing import Callable, Iterable, Mapping, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from hbm import shard as _shard
from hbm.networks import Network, lag_source
from hbm.tables import validate as _validate_tables

SEMANTICS = ("paper", "trial")
#: Largest (distinct evidence combinations x answer entries) for which per-sample log terms are
#: tabulated once and gathered instead of computed per sample.
LOOKUP_MAX_ENTRIES = 1 << 18

_TRACES = {"count": 0}


def trace_count() -> int:
    """How many times an exact-query function has been traced (compiled) in this process."""
    return _TRACES["count"]


# ------------------------------------------------------------------------------------------------
# Factors: (variables, log-array of shape (*batch, *cards of variables)); batch dims broadcast.


def _align(vars_, arr, target, cards, nb):
    """Reorder/expand a factor's variable axes to ``target`` (missing ones become size 1)."""
    present = [v for v in target if v in vars_]
    perm = list(range(nb)) + [nb + vars_.index(v) for v in present]
    arr = jnp.transpose(arr, perm)
    shape = arr.shape[:nb] + tuple(cards[v] if v in vars_ else 1 for v in target)
    return arr.reshape(shape)


def _combine(factors, target, cards, nb):
    """Sum of log-factors, broadcast over ``target`` variables and batch dims."""
    total = None
    for vars_, arr in factors:
        a = _align(vars_, arr, target, cards, nb)
        total = a if total is None else total + a
    return total


def _eliminate(factors, keep: Sequence[str], cards, nb):
    """log sum over every variable not in ``keep`` of exp(sum of factors).

    Returns an array of shape (*batch, *[cards[v] for v in keep]); ``keep`` variables that no
    factor mentions get a full axis of zeros (a constant factor).
    """
    factors = list(factors)
    keep = tuple(keep)
    to_go = set(itertools.chain.from_iterable(v for v, _ in factors)) - set(keep)
    while to_go:
        # greedy: eliminate the variable whose merged factor is smallest
        def merged_size(x):
            scope = set(itertools.chain.from_iterable(v for v, _ in factors if x in v))
            return int(np.prod([cards[u] for u in scope]))

        x = min(sorted(to_go), key=merged_size)
        involved = [f for f in factors if x in f[0]]
        rest = [f for f in factors if x not in f[0]]
        scope = tuple(sorted(set(itertools.chain.from_iterable(v for v, _ in involved))))
        total = _combine(involved, scope, cards, nb)
        ax = nb + scope.index(x)
        new_vars = tuple(v for v in scope if v != x)
        factors = rest + [(new_vars, jax.nn.logsumexp(total, axis=ax))]
        to_go.discard(x)
    if not factors:
        return jnp.zeros((1,) * nb + tuple(cards[v] for v in keep))
    out = _combine(factors, keep, cards, nb)
    return jnp.broadcast_to(out, out.shape[:nb] + tuple(cards[v] for v in keep))


def _gather(network: Network, name: str, log_table, observed: Mapping[str, jax.Array], nb: int):
    """Index a log-table at the observed states; a factor over its unobserved variables."""
    names = network[name].parents + (name,)
    obs = [i for i, n in enumerate(names) if n in observed]
    free = [i for i, n in enumerate(names) if n not in observed]
    t = jnp.transpose(log_table, obs + free)
    if obs:
        t = t[tuple(observed[names[i]] for i in obs)]
    else:
        t = t.reshape((1,) * nb + t.shape)
    return tuple(names[i] for i in free), t


def _normalise_log(logp, n_axes):
    axes = tuple(range(logp.ndim - n_axes, logp.ndim))
    return logp - jax.nn.logsumexp(logp, axis=axes, keepdims=True)


def _safe_max(x, axes):
    m = jnp.max(x, axis=axes, keepdims=True)
    return jnp.where(jnp.isfinite(m), m, 0.0)


# ------------------------------------------------------------------------------------------------
# Host-side validation.


def _is_tracer(x) -> bool:
    return isinstance(x, jax.core.Tracer)


def _check_evidence_names(network: Network, evidence: Mapping):
    for n in evidence:
        if n not in network:
            raise ValueError(f"evidence: unknown variable {n!r}; network has {network.names}")


def _check_names(network: Network, evidence: Mapping, query: Sequence[str]):
    if isinstance(query, str):
        query = (query,)
    query = tuple(query)
    if not query:
        raise ValueError("query must name at least one variable")
    for n in query:
        if n not in network:
            raise ValueError(f"query: unknown variable {n!r}; network has {network.names}")
    if len(set(query)) != len(query):
        raise ValueError(f"query names a variable twice: {query}")
    _check_evidence_names(network, evidence)
    both = [n for n in query if n in evidence]
    if both:
        raise ValueError(f"variable {both[0]!r} is both queried and observed")
    return query


def _check_codes(network: Network, name: str, value) -> jax.Array:
    """Integer codes in range, as int32; tracers are checked for dtype only."""
    if _is_tracer(value):
        if not jnp.issubdtype(value.dtype, jnp.integer):
            raise TypeError(f"evidence {name!r}: state codes must be integers, got dtype {value.dtype}")
        return value.astype(jnp.int32)
    a = np.asarray(value)
    if a.dtype == bool or not np.issubdtype(a.dtype, np.integer):
        raise TypeError(f"evidence {name!r}: state codes must be integers, got dtype {a.dtype}")
    card = network[name].card
    if a.size:
        lo, hi = a.min(), a.max()
        if lo < 0 or hi >= card:
            bad = np.argwhere((a < 0) | (a >= card))[0]
            raise ValueError(
                f"evidence {name!r}: code {int(a[tuple(bad)])} at index {tuple(int(i) for i in bad)} "
                f"is out of range 0..{card - 1} (states {network[name].states})"
            )
    return jnp.asarray(a, dtype=jnp.int32)


def _check_tables(network: Network, tables):
    n_draws = _validate_tables(network, tables)
    dtype = jnp.result_type(*(jnp.asarray(tables[n]).dtype for n in network.names))
    return {n: jnp.asarray(tables[n], dtype=dtype) for n in network.names}, n_draws


def _raise_if_impossible(out, batch_axes_desc: str, lead: int, time_axis: int | None = None):
    """Raise if the normalised answer has NaN: the evidence had probability zero.

    Along a filter's time axis NaN persists once it appears (the running state carries it), so
    only the last step is scanned unless it has one.
    """
    if _is_tracer(out):
        return
    probe = out if time_axis is None else jax.lax.index_in_dim(out, -1, time_axis, keepdims=True)
    if not bool(jnp.isnan(probe).any()):
        return
    a = np.asarray(out)
    bad = np.isnan(a)
    idx = tuple(int(i) for i in np.argwhere(bad)[0][:lead])
    raise ValueError(
        f"evidence has probability zero under the tables at {batch_axes_desc} index {idx}; "
        f"the posterior is undefined there"
    )


# ------------------------------------------------------------------------------------------------
# posterior / log_likelihood


def _relevant(network: Network, names: Iterable[str]) -> tuple[str, ...]:
    keep = network.ancestors(names)
    return tuple(n for n in network.order if n in keep)


@functools.lru_cache(maxsize=256)
def _posterior_fn(network: Network, query: tuple, ev_names: tuple, with_draws: bool, normalise: bool):
    relevant = _relevant(network, query + ev_names)
    cards = network.cards

    def single(tables, evidence):
        _TRACES["count"] += 1
        batch = jnp.broadcast_shapes(*(e.shape for e in evidence.values())) if evidence else ()
        nb = len(batch)
        observed = {n: jnp.broadcast_to(e, batch) for n, e in evidence.items()}
        factors = [_gather(network, n, jnp.log(tables[n]), observed, nb) for n in relevant]
        logp = _eliminate(factors, query, cards, nb)
        logp = jnp.broadcast_to(logp, batch + tuple(cards[q] for q in query))
        if not normalise:
            return logp
        return jnp.exp(_normalise_log(logp, len(query)))

    fn = jax.vmap(single, in_axes=(0, None)) if with_draws else single
    return jax.jit(fn)


def _prepare_evidence(network, evidence):
    ev = {n: _check_codes(network, n, e) for n, e in evidence.items()}
    try:
        batch = np.broadcast_shapes(*(e.shape for e in ev.values())) if ev else ()
    except ValueError:
        raise ValueError(
            "evidence shapes do not broadcast: " + ", ".join(f"{n}{tuple(e.shape)}" for n, e in ev.items())
        ) from None
    return ev, tuple(batch)


def posterior(network: Network, tables, evidence: Mapping[str, object], query) -> jax.Array:
    """``P(query | evidence)``, exact, for every row of a batch.

    Args:
        network: the network.
        tables: ``{name: table}``; a leading draw axis ``(n_draws, ...)`` on every table gives a
            leading draw axis on the answer.
        evidence: ``{name: int array}``, all of one broadcastable batch shape; unobserved
            variables that are not queried are summed out.
        query: a variable name or a sequence of them.

    Returns:
        ``([n_draws,] *batch, |q1|, |q2|, ...)``: the normalised joint over the query variables.
    """
    network.require_static("hbm.infer.posterior (one sample at a time)")
    query = _check_names(network, evidence, query)
    tables, n_draws = _check_tables(network, tables)
    ev, batch = _prepare_evidence(network, evidence)
    names = tuple(sorted(ev))
    fn = _posterior_fn(network, query, names, n_draws is not None, True)
    out = fn(tables, {n: ev[n] for n in names})
    _raise_if_impossible(out, "(draw, *batch)" if n_draws is not None else "batch",
                         len(batch) + (n_draws is not None))
    return out


def log_likelihood(network: Network, tables, evidence: Mapping[str, object]) -> jax.Array:
    """``log P(evidence)`` per row, all other variables summed out: ``([n_draws,] *batch)``.
    (A dynamic network's sequences: ``filter(..., log_evidence=True)``.)"""
    network.require_static("hbm.infer.log_likelihood (one sample at a time)")
    _check_evidence_names(network, evidence)
    if not evidence:
        raise ValueError("log_likelihood needs at least one evidence variable")
    tables, n_draws = _check_tables(network, tables)
    ev, _ = _prepare_evidence(network, evidence)
    names = tuple(sorted(ev))
    fn = _posterior_fn(network, (), names, n_draws is not None, False)
    return fn(tables, {n: ev[n] for n in names})


# ------------------------------------------------------------------------------------------------
# filter: answers along a grasp


def _lookup_plan(network: Network, factor_names, observed_names, free_size: int, n_samples: int,
                 always: bool = False):
    """Evidence variables the per-sample factors read, if tabulating them pays; else None."""
    read = set()
    for n in factor_names:
        read.update(x for x in network[n].parents + (n,) if x in observed_names)
    read = tuple(sorted(read))
    if not read:
        return None
    n_combos = int(np.prod([network[n].card for n in read]))
    if n_combos * free_size > LOOKUP_MAX_ENTRIES or (n_combos >= n_samples and not always):
        return None
    return read


class _Terms:
    """Per-sample log terms over some variables, either as an array ``(N, T, *cards)`` or as a
    lookup table ``(n_combos, *cards)`` plus per-sample combination indices ``(N, T)``."""

    def __init__(self, values=None, table=None, index=None):
        self.values, self.table, self.index = values, table, index

    def source(self):
        return self.index if self.table is not None else self.values

    def at(self, x):
        """The terms of one time step, from that step's slice of :meth:`source`."""
        return self.table[x] if self.table is not None else x

    def scaled(self, tau):
        """The terms times ``tau`` (a tempered likelihood)."""
        if self.table is not None:
            return _Terms(table=self.table * tau, index=self.index)
        return _Terms(values=self.values * tau)


def _sample_terms(network, lt, factor_names, observed, keep, full, lookup, transforms):
    """log sum over the unobserved variables of ``factor_names``' tables, per sample, over the
    ``keep`` variables; each of ``transforms`` (acting on the trailing variable axes) gives one
    :class:`_Terms` with the batch flattened to ``N``. With a lookup table, the transforms run
    once per evidence combination instead of once per sample."""
    cards = network.cards
    nb = len(full)
    n, n_t = int(np.prod(full[:-1])), full[-1]
    plan = _lookup_plan(network, factor_names, set(observed), int(np.prod([cards[k] for k in keep])),
                        int(np.prod(full)), always=lookup is True) if lookup is not False else None
    if plan is None:
        factors = [_gather(network, n_, lt[n_], observed, nb) for n_ in factor_names]
        out = _eliminate(factors, keep, cards, nb)
        out = jnp.broadcast_to(out, tuple(full) + out.shape[nb:])
        values = [f(out) for f in transforms]
        return [_Terms(values=v.reshape((n, n_t) + v.shape[nb:])) for v in values]
    plan_cards = [cards[n_] for n_ in plan]
    grid = np.unravel_index(np.arange(int(np.prod(plan_cards))), plan_cards)
    combo_obs = {n_: jnp.asarray(g, dtype=jnp.int32) for n_, g in zip(plan, grid)}
    factors = [_gather(network, n_, lt[n_], combo_obs, 1) for n_ in factor_names]
    table = _eliminate(factors, keep, cards, 1)
    table = jnp.broadcast_to(table, (len(grid[0]),) + table.shape[1:])
    strides = np.cumprod([1] + plan_cards[:0:-1])[::-1]
    idx = sum(observed[n_] * int(st) for n_, st in zip(plan, strides))
    idx = jnp.broadcast_to(idx, full).reshape(n, n_t)
    return [_Terms(table=f(table), index=idx) for f in transforms]


def _two_sum(hi, lo, m):
    """``hi + lo + m`` as a new unevaluated pair ``(hi, lo)`` (error-free TwoSum, Fast2Sum).

    A filter's running log-evidence offset grows like the grasp's log evidence (~1e6 nats at 10^6
    samples), far past float32's resolution for the few-nat steps added to it; as a pair of floats
    it carries ~48 bits, and the caller adds the parts in float64."""
    s = hi + m
    b = s - hi
    lo = lo + ((hi - (s - b)) + (m - b))
    hi = s + lo
    return hi, lo - (hi - s)


#: Trials per chunk of the time recursion: small enough that a chunk's running state and
#: answers stay in cache, large enough to amortise the loop.
CHUNK = 100


def _scan_chunks(step, init, xs, n: int, chunk: int = CHUNK):
    """Run ``step`` along time for ``n`` independent rows, ``chunk`` rows at a time.

    ``init``: pytree of ``(n, ...)`` initial states; ``xs``: pytree of ``(n, T, ...)`` inputs.
    ``step(state, x_t) -> (state, answer_t)`` on ``(chunk, ...)`` slices. Returns the answers,
    ``(n, T, ...)``. Rows are padded to a multiple of ``chunk`` (by repeating row 0) and the
    padding dropped.
    """
    chunk = max(1, min(chunk, n))
    n_chunks = -(-n // chunk)
    pad = n_chunks * chunk - n

    def split(a):
        if pad:
            a = jnp.concatenate([a, jnp.broadcast_to(a[:1], (pad,) + a.shape[1:])], axis=0)
        return a.reshape((n_chunks, chunk) + a.shape[1:])

    def one_chunk(args):
        state, x = args
        x = jax.tree_util.tree_map(lambda a: jnp.swapaxes(a, 0, 1), x)  # time-major
        _, out = jax.lax.scan(step, state, x)
        return jax.tree_util.tree_map(lambda a: jnp.swapaxes(a, 0, 1), out)

    out = jax.lax.map(one_chunk, (jax.tree_util.tree_map(split, init), jax.tree_util.tree_map(split, xs)))

    def merge(o):
        o = o.reshape((n_chunks * chunk,) + o.shape[2:])
        return o[:n] if pad else o

    return jax.tree_util.tree_map(merge, out)


@functools.lru_cache(maxsize=256)
def _filter_fn(network: Network, query: tuple, sample_ev: tuple, trial_ev: tuple, semantics: str,
               carry: tuple, with_mask: bool, with_draws: bool, lookup, with_evidence: bool = False,
               tempered: bool = False):
    cards = network.cards
    ev_names = sample_ev + trial_ev
    relevant = _relevant(network, query + ev_names)
    nq = len(query)
    q_cards = tuple(cards[q] for q in query)

    def finish(logp, keep, shifted=False):
        return _finish(logp, keep, query, shifted)

    def trial_semantics(lt, sev, tev, mask, full, tau):
        nb = len(full)
        n = int(np.prod(full[:-1]))
        free = tuple(n_ for n_ in relevant if network.plate(n_) == "trial" and n_ not in tev)
        sample_vars = tuple(n_ for n_ in relevant if network.plate(n_) == "sample")
        observed = dict(sev)
        observed.update({n_: e[..., None] for n_, e in tev.items()})
        var_axes = tuple(range(-len(free), 0))
        # shifting a sample's log terms by a constant changes no posterior; it keeps sums small
        # shifting a sample's log terms by a constant changes no posterior; it keeps sums small.
        # With the evidence wanted, the shifts are kept in a running offset instead.
        (ell,) = _sample_terms(network, lt, sample_vars, observed, free, full, lookup,
                               [(lambda a: a) if with_evidence else (lambda a: a - _safe_max(a, var_axes))])
        if tempered:
            ell = ell.scaled(tau)
        prior_factors = [_gather(network, n_, lt[n_], tev, nb - 1)
                         for n_ in relevant if network.plate(n_) == "trial"]
        prior = _eliminate(prior_factors, free, cards, nb - 1)
        prior = jnp.broadcast_to(prior, tuple(full[:-1]) + prior.shape[nb - 1:]).reshape(
            (n,) + prior.shape[nb - 1:])
        offset = _safe_max(prior, var_axes)
        prior = prior - offset
        if with_evidence:
            def add(state, term):
                acc, hi, lo = state
                acc = acc + term
                m = _safe_max(acc, var_axes).reshape(hi.shape)
                acc = acc - m.reshape(m.shape + (1,) * len(free))
                hi, lo = _two_sum(hi, lo, m)
                tail = lo + jnp.log(jnp.sum(jnp.exp(acc), axis=var_axes))
                return (acc, hi, lo), (finish(acc, free, shifted=True), hi, tail)

            def step_ev(state, x):
                if mask is None:
                    return add(state, ell.at(x))
                src, valid = x
                return add(state, jnp.where(valid.reshape(valid.shape + (1,) * len(free)), ell.at(src), 0.0))

            xs = ell.source() if mask is None else (ell.source(), mask.reshape(n, full[-1]))
            off = offset.reshape(n)
            return _scan_chunks(step_ev, (prior, off, jnp.zeros_like(off)), xs, n)

        def step(acc, x):
            if mask is None:
                acc = acc + ell.at(x)
            else:
                src, valid = x
                acc = acc + jnp.where(valid.reshape(valid.shape + (1,) * len(free)), ell.at(src), 0.0)
            acc = acc - jnp.max(acc, axis=var_axes, keepdims=True)
            return acc, finish(acc, free, shifted=True)

        xs = ell.source() if mask is None else (ell.source(), mask.reshape(n, full[-1]))
        return _scan_chunks(step, prior, xs, n)

    def paper_semantics(lt, sev, tev, mask, full, tau):
        n = int(np.prod(full[:-1]))
        observed = dict(sev)
        observed.update(tev)
        carried = tuple(c for c in carry if c in relevant and c not in observed)
        keep = carried + tuple(q for q in query if q not in carried)
        per_sample = tuple(n_ for n_ in relevant if n_ not in carried)
        n_q = len(keep) - len(carried)
        q_axes = tuple(range(-n_q, 0))
        c_axes = tuple(range(-len(carried), 0))
        expand_q = (1,) * n_q

        def carried_update(a):
            """log P(this sample's evidence | carried), up to a constant per sample."""
            u = jax.nn.logsumexp(a, axis=q_axes) if n_q else a
            return u - _safe_max(u, c_axes) if carried else u

        def raw_update(a):
            """log P(this sample's evidence | carried)."""
            return jax.nn.logsumexp(a, axis=q_axes) if n_q else a

        L, U = _sample_terms(network, lt, per_sample, observed, keep, full, lookup,
                             [lambda a: a, raw_update if with_evidence else carried_update])
        prior0 = _eliminate([_gather(network, c, lt[c], {}, 0) for c in carried], carried, cards, 0)
        prior0 = jnp.broadcast_to(prior0, (n,) + prior0.shape)
        if with_evidence:
            l0 = None
            if mask is not None:
                (l0,) = _sample_terms(network, lt, per_sample, dict(tev), keep, full, False, [lambda a: a])
            return paper_evidence(L, U, l0, prior0, mask, full, n, keep, carried, c_axes, expand_q)
        if mask is None:
            def step(log_prior, x):
                src, usrc = x
                answer = finish(log_prior.reshape(log_prior.shape + expand_q) + L.at(src), keep)
                log_prior = log_prior + U.at(usrc)
                return log_prior - jnp.max(log_prior, axis=c_axes, keepdims=True), answer

            return _scan_chunks(step, prior0, (L.source(), U.source()), n)

        # a masked sample is skipped: its answer is the one after the last valid sample; before
        # any valid sample, the answer given the trial-level evidence alone
        (L0,) = _sample_terms(network, lt, per_sample, dict(tev), keep, full, False, [lambda a: a])
        start = (prior0, jnp.zeros((n,) + q_cards, L0.values.dtype), jnp.zeros((n,), bool))

        def step_masked(state, x):
            log_prior, last, seen = state
            src, usrc, l0, valid = x
            lp = log_prior.reshape(log_prior.shape + expand_q)
            answer = finish(lp + L.at(src), keep)
            held = jnp.where(seen.reshape((-1,) + (1,) * nq), last, finish(lp + l0, keep))
            answer = jnp.where(valid.reshape((-1,) + (1,) * nq), answer, held)
            upd = jnp.where(valid.reshape((-1,) + (1,) * len(carried)), U.at(usrc), 0.0)
            log_prior = log_prior + upd
            log_prior = log_prior - jnp.max(log_prior, axis=c_axes, keepdims=True)
            return (log_prior, answer, seen | valid), answer

        xs = (L.source(), U.source(), L0.values, mask.reshape(n, full[-1]))
        return _scan_chunks(step_masked, start, xs, n)

    def paper_evidence(L, U, L0, prior0, mask, full, n, keep, carried, c_axes, expand_q):
        """The paper's answers and its model's log evidence: every sample a full instance of the
        network sharing only the carried variables, so ``log P(e_1..t) = sum_s log sum_c
        prior_s(c) P(e_s | c)`` with ``prior_s`` the normalised carried posterior -- the same
        recursion, its per-sample normaliser kept (a compensated sum, as in the trial semantics).
        ``U`` here is each sample's raw ``log P(e_s | c)``; a masked sample adds nothing and its
        answer is the last valid one (before any, given the trial-level evidence alone: ``L0``)."""
        lp0 = prior0 - jax.nn.logsumexp(prior0, axis=c_axes, keepdims=True) if carried else prior0
        zero = jnp.zeros((n,), L.source().dtype if L.table is None else L.table.dtype)

        def step(state, x):
            log_prior, hi, lo, last, seen = state
            src, usrc, l0, valid = x
            lp = log_prior.reshape(log_prior.shape + expand_q)
            answer = finish(lp + L.at(src), keep)
            before = answer if L0 is None else finish(lp + l0, keep)
            joint = log_prior + U.at(usrc)
            inc = jax.nn.logsumexp(joint, axis=c_axes) if carried else joint
            inc = jnp.where(valid, inc, 0.0)
            new = joint - (inc.reshape(inc.shape + (1,) * len(carried)) if carried else inc)
            log_prior = jnp.where(valid.reshape((-1,) + (1,) * len(carried)), new, log_prior)
            hi, lo = _two_sum(hi, lo, inc)
            held = jnp.where(seen.reshape((-1,) + (1,) * nq), last, before)
            answer = jnp.where(valid.reshape((-1,) + (1,) * nq), answer, held)
            return (log_prior, hi, lo, answer, seen | valid), (answer, hi, lo)

        valid = jnp.ones((n, full[-1]), bool) if mask is None else mask.reshape(n, full[-1])
        start = (lp0, zero, zero, jnp.zeros((n,) + q_cards, zero.dtype), jnp.zeros((n,), bool))
        l0s = jnp.zeros((n, full[-1]), zero.dtype) if L0 is None else L0.values
        return _scan_chunks(step, start, (L.source(), U.source(), l0s, valid), n)

    body = trial_semantics if semantics == "trial" else paper_semantics

    def single(tables, sev, tev, mask, tau):
        _TRACES["count"] += 1
        lt = {n_: jnp.log(tables[n_]) for n_ in relevant}
        shapes = [e.shape for e in sev.values()]
        shapes += [e.shape + ((1,) if semantics == "trial" else ()) for e in tev.values()]
        if mask is not None:
            shapes.append(mask.shape)
        full = tuple(jnp.broadcast_shapes(*shapes))
        if mask is not None:
            mask = jnp.broadcast_to(mask, full)
        out = body(lt, sev, tev, mask, full, tau)
        if with_evidence:
            return out[0].reshape(full + q_cards), out[1].reshape(full), out[2].reshape(full)
        return out.reshape(full + q_cards)

    fn = jax.vmap(single, in_axes=(0, None, None, None, None)) if with_draws else single
    return jax.jit(fn)


@functools.lru_cache(maxsize=256)
def _dynamic_filter_fn(network: Network, query: tuple, sample_ev: tuple, trial_ev: tuple, with_mask: bool,
                       with_draws: bool, lookup, with_evidence: bool, tempered: bool = False):
    """The trial semantics of a dynamic network: the forward algorithm, per hypothesis ``z`` of
    the unobserved trial-level variables, over the *interface* -- the sample-level variables whose
    previous value some table reads (``P`` and ``V`` in ``eq1_dynamic``).

    State after sample t, per trial: ``s[z]`` = log P(z, evidence 1..t) (up to a per-trial
    constant) and ``a[z, i]`` = P(interface at t = i | z, evidence 1..t), normalised per z. A
    step multiplies ``a`` by the sample's matrix ``M[z, i, j]`` = P(interface j, this sample's
    evidence | z, previous interface i) -- every other latent sample variable summed out -- and
    moves the row sums into ``s``: the scaled forward algorithm, one scale per hypothesis, so no
    hypothesis can underflow against another. An observed interface variable enters ``M`` as an
    indicator of its observed state, which is what lets a masked sample leave it latent (summed
    out) and the chain continue through it exactly. The first sample reads the ``<start>`` rows.
    """
    cards = network.cards
    relevant = _relevant(network, query + sample_ev + trial_ev)
    q_cards = tuple(cards[q] for q in query)
    free = tuple(n for n in relevant if network.plate(n) == "trial" and n not in trial_ev)
    sample_vars = tuple(n for n in relevant if network.plate(n) == "sample")
    lag_refs = tuple(sorted({p for n in sample_vars for p in network.lags(n)}))
    # Without a mask an observed variable's previous value is evidence too (its lag is read from
    # the shifted codes), so only latent variables are carried; with a mask an observed one may
    # be missing at a sample, so it is carried as well and enters as an indicator where seen.
    read_lags = () if with_mask else tuple(r for r in lag_refs if lag_source(r) in sample_ev)
    lag_refs = tuple(r for r in lag_refs if r not in read_lags)
    iface = tuple(lag_source(r) for r in lag_refs)
    seen = tuple(n for n in iface if n in sample_ev)          # observed but carried: indicators
    gathered = tuple(n for n in sample_ev if n not in iface) + read_lags  # the rest: gathers
    z_size = int(np.prod([cards[n] for n in free]))
    i_size = int(np.prod([cards[n] for n in iface]))
    keep = free + lag_refs + iface
    n_free, n_lag = len(free), len(lag_refs)

    def log_m(lt, observed, nb):
        """log M over ``keep`` for ``nb`` batch dims of evidence codes ``observed``: (*batch,
        Z, I+, I) with the lag axes still holding ``<start>``."""
        ev = {n: e for n, e in observed.items() if n not in seen}
        factors = [_gather(network, n, lt[n], ev, nb) for n in sample_vars]
        for n in seen:
            if n in observed:
                hit = jnp.arange(cards[n]) == observed[n][..., None]
                factors.append(((n,), jnp.where(hit, 0.0, -jnp.inf)))
        out = _eliminate(factors, keep, cards, nb)
        return out

    def split(logm, nb):
        """(*batch, *keep) -> init (*batch, Z, I) at <start> and transitions (*batch, Z, I, I)."""
        lag_ax = tuple(range(nb + n_free, nb + n_free + n_lag))
        init = logm
        for ax in reversed(lag_ax):
            init = jnp.take(init, init.shape[ax] - 1, axis=ax)
        trans = logm
        for ax in lag_ax:
            trans = jax.lax.slice_in_dim(trans, 0, trans.shape[ax] - 1, axis=ax)
        lead = logm.shape[:nb]
        return init.reshape(lead + (z_size, i_size)), trans.reshape(lead + (z_size, i_size, i_size))

    def scaled(logm, axes):
        m = _safe_max(logm, axes)
        return jnp.exp(logm - m), jnp.squeeze(m, axes)

    def single(tables, sev, tev, mask, tau):
        _TRACES["count"] += 1
        lt = {n: jnp.log(tables[n]) for n in relevant}
        shapes = [e.shape for e in sev.values()] + [e.shape + (1,) for e in tev.values()]
        if mask is not None:
            shapes.append(mask.shape)
        full = tuple(jnp.broadcast_shapes(*shapes))
        nb = len(full)
        n, n_t = int(np.prod(full[:-1])), full[-1]
        flat_s = {k: jnp.broadcast_to(e, full).reshape(n, n_t) for k, e in sev.items()}
        for r in read_lags:  # the previous sample's code, <start> at the first
            prev = flat_s[lag_source(r)]
            flat_s[r] = jnp.concatenate([jnp.full((n, 1), cards[r] - 1, prev.dtype), prev[:, :-1]], axis=1)
        flat_t = {k: jnp.broadcast_to(e, full[:-1]).reshape(n) for k, e in tev.items()}
        valid = None if mask is None else jnp.broadcast_to(mask, full).reshape(n, n_t)

        prior = _eliminate([_gather(network, k, lt[k], tev, nb - 1) for k in relevant
                            if network.plate(k) == "trial"], free, cards, nb - 1)
        prior = jnp.broadcast_to(prior, full[:-1] + prior.shape[nb - 1:]).reshape(n, z_size)

        read = tuple(sorted(set(trial_ev) | set(gathered) | set(seen)))
        n_combos = int(np.prod([cards[k] for k in read]))
        n_tcombos = int(np.prod([cards[k] for k in trial_ev]))
        entries = (n_combos + (n_tcombos if with_mask else 0)) * z_size * (i_size + 1) * i_size
        use_table = lookup is not False and entries <= LOOKUP_MAX_ENTRIES and (
            lookup is True or n_combos < n * n_t)
        if use_table:
            def grid(names):
                if not names:
                    return {}
                g = np.unravel_index(np.arange(int(np.prod([cards[k] for k in names]))), [cards[k] for k in names])
                return {k: jnp.asarray(x, jnp.int32) for k, x in zip(names, g)}

            def index(names, values):
                out = jnp.zeros((), jnp.int32)
                for k in names:
                    out = out * cards[k] + values[k]
                return out

            logm = log_m(lt, grid(read), 1)
            if with_mask:  # masked samples: the trial-level evidence only, after the observed combinations
                logm = jnp.concatenate([logm, log_m(lt, grid(trial_ev), 1)], axis=0)
            init_t, trans_t = split(logm, 1)
            tabs = (scaled(init_t, (-1,)), scaled(trans_t, (-2, -1)))
            both = {**flat_s, **{k: e[:, None] for k, e in flat_t.items()}}
            idx = jnp.broadcast_to(index(read, both), (n, n_t))
            if with_mask:
                alone = jnp.broadcast_to(index(trial_ev, flat_t), (n,))[:, None]
                idx = jnp.where(valid, idx, n_combos + alone)
            xs, first, const = idx, idx[:, 0], {}

            def terms(x, const, which):
                pm, m = tabs[which]
                return pm[x], m[x]
        else:
            xs = (flat_s, valid) if with_mask else (flat_s,)
            first = jax.tree_util.tree_map(lambda a: a[:, 0], xs)
            const = flat_t

            def terms(x, const, which):
                obs = {**x[0], **const}
                logm = split(log_m(lt, obs, 1), 1)[which]
                if with_mask:
                    alone = split(log_m(lt, const, 1), 1)[which]
                    v = x[1].reshape((-1,) + (1,) * (logm.ndim - 1))
                    logm = jnp.where(v, logm, alone)
                return scaled(logm, (-1,) if which == 0 else (-2, -1))

        def advance(s, a_new, m, hi, lo):
            c = jnp.sum(a_new, axis=-1)
            ok = c > 0
            a = jnp.where(ok[..., None], a_new / jnp.where(ok, c, 1.0)[..., None], 0.0)
            s = s + (tau * (m + jnp.log(c)) if tempered else m + jnp.log(c))
            shift = _safe_max(s, (-1,))
            s = s - shift
            answer = _finish(s.reshape((-1,) + tuple(cards[k] for k in free)), free, query, shifted=True)
            if not with_evidence:
                return (s, a), answer
            hi, lo = _two_sum(hi, lo, shift[:, 0])
            tail = lo + jnp.log(jnp.sum(jnp.exp(s), axis=-1))
            return (s, a, hi, lo), (answer, hi, tail)

        # the first sample, all trials at once: a[z, j] from the <start> rows
        pm0, m0 = terms(first, const, 0)
        offset = _safe_max(prior, (-1,))
        zeros = jnp.zeros((n,), prior.dtype)
        state, out0 = advance(prior - offset, pm0, m0, offset[:, 0], zeros)
        if not with_evidence:
            out0 = (out0,)
        if n_t > 1:
            def step(carry, x):
                st, cst = carry[:-1], carry[-1]
                pm, m = terms(x, cst, 1)
                a_new = jnp.einsum("rzi,rzij->rzj", st[1], pm)
                new, ans = advance(st[0], a_new, m, *(st[2:] if with_evidence else (None, None)))
                return new + (cst,), ans if with_evidence else (ans,)

            rest = jax.tree_util.tree_map(lambda a: a[:, 1:], xs)
            outs = _scan_chunks(step, state + (const,), rest, n)
            out = tuple(jnp.concatenate([o0[:, None], o], axis=1) for o0, o in zip(out0, outs))
        else:
            out = tuple(o0[:, None] for o0 in out0)
        if with_evidence:
            return out[0].reshape(full + q_cards), out[1].reshape(full), out[2].reshape(full)
        return out[0].reshape(full + q_cards)

    fn = jax.vmap(single, in_axes=(0, None, None, None, None)) if with_draws else single
    return jax.jit(fn)


def _finish(logp, keep, query, shifted=False):
    """(rows, *keep cards) unnormalised log-joint -> (rows, *query cards) posterior.

    Exponentiates once after shifting the maximum to 0 (``shifted``: it already is), then sums
    out non-query variables and normalises in probability space; all -inf gives NaN, which the
    caller reports as impossible evidence.
    """
    axes = tuple(range(1, logp.ndim))
    if not shifted:
        logp = logp - jnp.max(logp, axis=axes, keepdims=True)
    e = jnp.exp(logp)
    drop = tuple(1 + i for i, k in enumerate(keep) if k not in query)
    if drop:
        e = jnp.sum(e, axis=drop)
    rest = [k for k in keep if k in query]
    perm = (0,) + tuple(1 + rest.index(q) for q in query)
    if perm != tuple(range(len(perm))):
        e = jnp.transpose(e, perm)
    return e / jnp.sum(e, axis=tuple(range(1, e.ndim)), keepdims=True)


def filter(network: Network, tables, evidence: Mapping[str, object], query=("B", "S"),  # noqa: A001
           semantics: str | None = None, mask=None, carry: Sequence[str] | None = None,
           lookup: bool | None = None, log_evidence: bool = False, on_impossible: str = "raise",
           temper: float | None = None, devices=None, split: str = "grasp"):
    """The answer to ``query`` after each sample of each trial.

    Args:
        network: the network; ``query`` must name trial-level variables.
        tables: ``{name: table}``, optionally with a leading draw axis.
        evidence: ``{name: int array}``. Sample-level variables: shape ``(*batch, time)``
            (broadcastable). Trial-level variables: ``(*batch,)`` (one value per trial) or
            ``(*batch, time)``.
        query: trial-level variable names (default ``("B", "S")``).
        semantics: ``None`` (default): ``"paper"`` for a network without lags, ``"trial"`` for a
            dynamic one (the only semantics it has).

            ``"trial"`` -- the exact plate model: trial-level variables take one value per trial,
            samples are independent given them; the answer after sample ``t`` is
            ``P(query | trial-level evidence, samples 1..t)``. Trial-level evidence given per
            sample must be constant along time.

            ``"paper"`` -- section 5 of the paper: every sample is a full instance of the network
            with all the evidence, and the posterior over the ``carry`` variables (default: the
            trial-level roots, B for Eq. 1) after sample ``t`` is their prior at sample ``t+1``;
            other query variables (S) are read off each sample's joint. Trial-level evidence is
            counted again at every sample, as in the paper.

            A dynamic network (lagged parents, :attr:`~hbm.networks.Network.dynamic`): the
            samples form a Markov chain given the trial-level variables, and the answer after
            sample ``t`` is ``P(query | trial-level evidence, samples 1..t)`` by the forward
            algorithm over the latent sample-level variables that the next sample reads; a masked
            sample is unobserved (its variables summed out, the chain going on through it).
        mask: optional boolean ``(*batch, time)``; a False sample is skipped -- it changes no
            belief, and the answer after it is the answer after the last valid sample (before any,
            the answer given the trial-level evidence alone).
        carry: paper semantics only: trial-level root variables whose posterior is carried.
        lookup: tabulate the per-sample log terms once per distinct combination of evidence
            states and gather them: ``None`` (default) when there are fewer combinations than
            samples, ``True`` whenever the table fits, ``False`` never. Same result either way.

        log_evidence: also return the log marginal likelihood of the evidence so far after
            each sample, ``([n_draws,] *batch, time)`` -- what weighs table draws in
            :func:`predictive`. Trial semantics: ``log P(trial-level evidence, samples 1..t)``.
            Paper semantics: the likelihood of the paper's own model, in which every sample is
            a full instance of the network (trial-level evidence included) and only the
            ``carry`` variables are shared, ``sum_s log sum_c P(c | e_1..s-1) P(e_s | c)`` -- the
            model whose exact filter the paper's recursion is.
        on_impossible: ``"raise"`` (default): evidence of probability zero is a ``ValueError``
            naming the index; ``"nan"``: its answers are NaN (for callers that weigh table
            draws, where such a draw simply gets weight zero).
        temper: trial semantics only: a likelihood exponent ``tau`` in (0, inf) per sample,
            ``P_tau(z | e_1..t) ~ P(z) prod_k P(e_k | e_1..k-1, z)^tau`` -- ``tau`` is the number of
            independent samples one correlated sample is worth (an "effective samples per
            sample"; ``tau = 1`` is the model itself). ``log_evidence`` is then the tempered
            normaliser. For a model that counts correlated samples as independent, a ``tau``
            chosen on held-out data corrects its overconfidence.
        devices: run on several devices (:mod:`hbm.shard`): a sequence of JAX devices or their
            number (the first ``n`` of ``jax.devices()``); ``None`` (default) or one device: as
            JAX places it. The answers are the same however many devices.
        split: the axis split over ``devices``: ``"grasp"`` (default; the first batch axis) or
            ``"draw"`` (the tables' draw axis, where draws outnumber grasps).

    Returns:
        ``([n_draws,] *batch, time, |q1|, |q2|, ...)``: the normalised joint of the query after
        each sample (with ``log_evidence``: the pair ``(answers, log evidence)``).
    """
    call = _prepare(network, tables, evidence, query, semantics, mask, carry, lookup, log_evidence,
                    on_impossible, temper)
    if _shard.sharded(devices):
        placed = _shard.place(devices, split, call.tables, call.sample, call.trial, call.mask, call.out_full,
                              call.n_draws, trial_has_time=call.semantics == "paper")
        out = _shard.cut(call.fn(placed.tables, placed.sample, placed.trial, placed.mask, call.tau), placed)
    else:
        if split not in _shard.AXES:
            raise ValueError(f"split must be one of {_shard.AXES}, got {split!r}")
        out = call.fn(call.tables, call.sample, call.trial, call.mask, call.tau)
    if log_evidence:  # the two parts of the compensated sum, added in float64
        out = (out[0], np.asarray(out[1], np.float64) + np.asarray(out[2], np.float64))
    if on_impossible == "nan":
        return out
    _raise_if_impossible(out[0] if log_evidence else out,
                         "(draw, *batch, time)" if call.n_draws is not None else "(*batch, time)",
                         len(call.out_full) + (call.n_draws is not None),
                         time_axis=len(call.out_full) - 1 + (call.n_draws is not None))
    return out


class _Call(NamedTuple):
    """A checked filter call: the compiled function and its arguments (:func:`_prepare`)."""

    fn: Callable
    tables: dict
    sample: dict
    trial: dict
    mask: object
    tau: object
    n_draws: int | None
    out_full: tuple
    semantics: str


def _prepare(network: Network, tables, evidence, query, semantics, mask, carry, lookup, log_evidence,
             on_impossible, temper) -> _Call:
    """Everything :func:`filter` checks and builds before it runs: the arguments are its own."""
    if semantics is None:
        semantics = "trial" if network.dynamic else "paper"
    if semantics not in SEMANTICS:
        raise ValueError(f"semantics must be one of {SEMANTICS}, got {semantics!r}")
    if network.dynamic and semantics != "trial":
        raise ValueError(f"filter: network {network.name!r} is dynamic (lagged parents {network.lagged}); its "
                         f"samples are not independent instances, so the paper's recursion does not apply: "
                         f"use semantics='trial'")
    if temper is not None:
        if semantics != "trial":
            raise ValueError("temper applies to semantics='trial' (the paper's recursion has no likelihood "
                             "to temper)")
        tau = float(temper)
        if not (np.isfinite(tau) and tau > 0):
            raise ValueError(f"temper must be a finite number > 0, got {temper!r}")
    query = _check_names(network, evidence, query)
    for q in query:
        if network.plate(q) != "trial":
            raise ValueError(
                f"filter: query variable {q!r} is sample-level; filter answers trial-level "
                f"questions (use hbm.infer.posterior for per-sample ones)"
            )
    if carry is None:
        carry = tuple(n for n in network.roots() if network.plate(n) == "trial")
    else:
        carry = (carry,) if isinstance(carry, str) else tuple(carry)
        if semantics != "paper":
            raise ValueError("carry applies to semantics='paper' only")
        for c in carry:
            if c not in network:
                raise ValueError(f"carry: unknown variable {c!r}")
            if network.parents(c) or network.plate(c) != "trial":
                raise ValueError(f"carry: {c!r} must be a trial-level root variable")
    tables, n_draws = _check_tables(network, tables)
    ev = {n: _check_codes(network, n, e) for n, e in evidence.items()}
    sample_names = tuple(sorted(n for n in ev if network.plate(n) == "sample"))
    trial_names = tuple(sorted(n for n in ev if network.plate(n) == "trial"))
    if not sample_names:
        raise ValueError("filter needs sample-level evidence (the time axis); got only "
                         f"{trial_names or 'none'}")
    try:
        full = tuple(np.broadcast_shapes(*(ev[n].shape for n in sample_names)))
    except ValueError:
        raise ValueError("sample-level evidence shapes do not broadcast: "
                         + ", ".join(f"{n}{tuple(ev[n].shape)}" for n in sample_names)) from None
    if len(full) < 1:
        raise ValueError("sample-level evidence needs a time axis: shape (*batch, time)")
    if full[-1] == 0:
        raise ValueError("sample-level evidence has no samples (its time axis has length 0): there is "
                         "no answer after a sample to give; a grasp needs at least one")
    batch = full[:-1]
    tev = {}
    for n in trial_names:
        e = ev[n]
        if e.ndim == len(full):
            if semantics == "trial":
                if not _is_tracer(e):
                    a = np.asarray(e)
                    varies = np.any(a != a[..., :1], axis=-1)
                    if varies.any():
                        where = tuple(int(i) for i in np.argwhere(varies)[0])
                        raise ValueError(
                            f"evidence {n!r}: trial-level value changes along time in trial "
                            f"{where}; under semantics='trial' it must be constant")
                e = e[..., 0]
        elif e.ndim == len(full) - 1:
            if semantics == "paper":
                e = e[..., None]
        else:
            raise ValueError(f"evidence {n!r}: trial-level shape {tuple(e.shape)} fits neither "
                             f"(*batch,) = {batch} nor (*batch, time) = {full}")
        tev[n] = e
    if mask is not None:
        if not _is_tracer(mask):
            m = np.asarray(mask)
            if m.dtype != bool:
                raise TypeError(f"mask must be boolean, got dtype {m.dtype}")
        mask = jnp.asarray(mask)
    try:
        shapes = [ev[n].shape for n in sample_names]
        shapes += [tev[n].shape + ((1,) if semantics == "trial" else ()) for n in trial_names]
        if mask is not None:
            shapes.append(mask.shape)
        out_full = np.broadcast_shapes(*shapes)
    except ValueError:
        raise ValueError("evidence and mask shapes do not broadcast to (*batch, time): "
                         + ", ".join(f"{n}{tuple(ev[n].shape)}" for n in ev)
                         + (f", mask{tuple(mask.shape)}" if mask is not None else "")) from None
    if network.dynamic:
        fn = _dynamic_filter_fn(network, query, sample_names, trial_names, mask is not None,
                                n_draws is not None, lookup, bool(log_evidence), temper is not None)
    else:
        fn = _filter_fn(network, query, sample_names, trial_names, semantics, carry,
                        mask is not None, n_draws is not None, lookup, bool(log_evidence), temper is not None)
    if on_impossible not in ("raise", "nan"):
        raise ValueError(f"on_impossible must be 'raise' or 'nan', got {on_impossible!r}")
    tau = jnp.asarray(1.0 if temper is None else temper, next(iter(tables.values())).dtype)
    sev = {n: ev[n] for n in sample_names}
    return _Call(fn, tables, sev, tev, mask, tau, n_draws, tuple(out_full), semantics)


class Predictive(NamedTuple):
    """Answers along a grasp averaged over table draws (see :func:`predictive`).

    Attributes:
        mean: ``(*batch, time, |q1|, ...)`` the posterior predictive answer.
        ess: ``(*batch, time)`` effective number of draws, ``(sum w)**2 / sum(w**2)``.
        draws: ``(n_draws, *batch, time, |q1|, ...)`` each draw's answer (``keep_draws``).
        weights: ``(n_draws, *batch, time)`` each draw's weight, summing to 1 (``keep_draws``).
        se: ``(*batch, time, |q1|, ...)`` the Monte Carlo standard error of ``mean`` (the
            delta-method estimate for a self-normalised importance sampler,
            ``sqrt(sum w^2 (a - mean)^2) / sum w``; plain averaging: the standard error of a mean).
        marginal_se: per query variable, ``(*batch, time, |q|)`` the Monte Carlo standard error
            of its marginal where the estimator gives it (:mod:`hbm.particles`; NaN for grasps
            answered another way; a marginal's error is not a function of its cells' errors).
        budget: ``(*batch,)`` the Monte Carlo budget (draws or particles per hypothesis) that
            gave each grasp's answer, where an adaptive budget chose it
            (:func:`hbm.collapsed.predictive`, ``target_se``).
    """

    mean: np.ndarray
    ess: np.ndarray
    draws: np.ndarray | None = None
    weights: np.ndarray | None = None
    se: np.ndarray | None = None
    marginal_se: tuple | None = None
    budget: np.ndarray | None = None

    def interval(self, prob: float = 0.9) -> tuple[np.ndarray, np.ndarray]:
        """Central ``prob`` interval of the draws' answers under their weights, per entry."""
        if self.draws is None:
            raise ValueError("interval needs the draws: call predictive(..., keep_draws=True)")
        return weighted_interval(self.draws, self.weights, prob)


def _weighting_evidence(network: Network, evidence: Mapping, query) -> dict:
    """Evidence without the sample-level variables that are uninformative leaves: no children,
    every parent observed at the trial level, not queried (X in Eq. 1, given O and T).

    Such a variable changes no answer, and its likelihood is a factor of its own table rows
    only; with table draws independent across tables -- true of every posterior here (Dirichlet
    rows, and the hierarchical posterior, which factorises over tables) -- that factor cancels
    from the exact predictive, so leaving it in would only add Monte Carlo noise to the weights.
    """
    query = (query,) if isinstance(query, str) else tuple(query)
    trial_ev = {n for n in evidence if network.plate(n) == "trial"}
    keep = {}
    for n, e in evidence.items():
        v = network[n]
        leaf = (v.plate == "sample" and not network.children(n) and n not in query
                and all(p in trial_ev for p in v.parents))
        if not leaf:
            keep[n] = e
    if not any(network.plate(n) == "sample" for n in keep):
        return dict(evidence)
    return keep


#: The key of the draws' log weights among the draws that :func:`_chunks` slices (not a name).
_LOG_WEIGHTS = ("log_weights",)


def _batch_time(network: Network, evidence: Mapping, mask) -> tuple:
    """``(*batch, time)`` of evidence and mask together, as :func:`filter` lays them out (a
    trial-level array one axis short of the sample-level ones is ``(*batch,)``); ``()`` where
    they do not broadcast (the filter names that)."""
    sample = [np.shape(e) for n, e in evidence.items() if n in network and network.plate(n) == "sample"]
    try:
        full = np.broadcast_shapes(*sample) if sample else ()
        shapes = [full]
        for n, e in evidence.items():
            if n in network and network.plate(n) == "trial":
                sh = np.shape(e)
                shapes.append(sh + (1,) if len(sh) == len(full) - 1 else sh)
        if mask is not None:
            shapes.append(np.shape(mask))
        return tuple(np.broadcast_shapes(*shapes))
    except ValueError:
        return ()


def _per_trial_shapes(network: Network, draws: Mapping, full: tuple, keep_draws: bool) -> None:
    """Raise unless per-trial draws ``(n_draws, trials, *shape)`` fit evidence and mask of
    ``full = (trials, time)`` (:func:`_batch_time`)."""
    if keep_draws:
        raise ValueError("per_trial draws cannot be kept (keep_draws): each trial has its own")
    if len(full) != 2:
        raise ValueError(f"per_trial draws take evidence of one batch axis, (trials, time); evidence and mask "
                         f"broadcast to {tuple(full)}")
    for n in network.names:
        if n not in draws:
            continue
        shape = np.shape(draws[n])
        if len(shape) < 2 or shape[1] != full[0] or shape[2:] != network.table_shape(n):
            raise ValueError(f"per_trial draws of table {n!r} have shape {shape}; the evidence's {full[0]} trials "
                             f"need (n_draws, {full[0]}, *{network.table_shape(n)})")


def _split64(x: np.ndarray, dtype) -> tuple[np.ndarray, np.ndarray]:
    """A float64 array as the pair ``(hi, lo)`` of ``dtype`` whose sum it is (``lo`` NaN where
    ``x`` is infinite: such a draw weighs zero)."""
    hi = x.astype(dtype)
    with np.errstate(invalid="ignore"):
        return hi, (x - hi).astype(dtype)


def _with_offset(hi, lo, off):
    """The log weights' pair ``(hi, lo)`` ``(n, *batch, time)`` plus a draw's log density ratio,
    the pair ``off`` ``(n, *batch')`` (``batch'`` empty or ``batch``), without rounding it into
    ``hi`` (:func:`_two_sum`)."""
    o_hi, o_lo = (x.reshape(x.shape + (1,) * (hi.ndim - x.ndim)) for x in off)
    h, l_ = _two_sum(hi, lo, o_hi)
    return h, l_ + o_lo


def _draw_sum(w, a):
    """``sum_d w[d, ...] * a[d, ..., *q]``: one batched contraction over the draw axis. XLA's CPU
    reduction over a leading axis is slower than this ``dot_general``: 98 ms against 28 ms for a
    plain sum of 512 x 48 x 90 x 8 float32 on 2 cores, 422 ms against 66 ms for the three
    weighted sums; ``HIGHEST`` keeps float32 accumulation on accelerators whose default matmul
    precision is lower."""
    batch = tuple(range(1, w.ndim))
    return jax.lax.dot_general(w, a, (((0,), (0,)), (batch, batch)), precision=jax.lax.Precision.HIGHEST)


def _chunks(draws: dict, chunk: int):
    """``(n_valid, tables)`` per chunk of ``chunk`` draws: the last chunk padded with copies of
    its first draw (the mix gives padding weight zero), so every chunk has one shape."""
    n_draws = len(next(iter(draws.values())))
    for start in range(0, n_draws, chunk):
        stop = min(start + chunk, n_draws)
        idx = np.concatenate([np.arange(start, stop), np.full(chunk - (stop - start), start)])
        yield stop - start, {n: t[idx] for n, t in draws.items()}


def _predictive_by_host(network, draws, evidence, query, wanted, mask, chunk, keep_draws, temper, paper_weights,
                        split) -> dict:
    """:func:`predictive`'s sums chunk by chunk through :func:`filter` (the path that keeps every
    draw's answers and log weights, or splits draws over devices), mixed by the same
    :func:`_mix_device` as :func:`_predictive_fused`: the float64 log evidence is split into the
    float32 pair it came from. ``{semantics: (sum w, sum w^2, sum w a, m2, s2, kept answers, kept
    log weights)}``."""
    state = {sem: None for sem in wanted}
    kept_a = {sem: [] for sem in wanted}
    kept_w = {sem: [] for sem in wanted}
    for n_valid, sub in _chunks(draws, chunk):
        off = sub.pop(_LOG_WEIGHTS, None)
        trial_ev = None
        for sem in sorted(wanted, reverse=True):  # "trial" first: its weights may serve "paper"
            # a draw under which the evidence is impossible gets weight zero (its answers are NaN)
            if sem == "paper" and paper_weights == "trial":
                if trial_ev is None:
                    _, trial_ev = filter(network, sub, evidence, query, semantics="trial", mask=mask,
                                         log_evidence=True, on_impossible="nan", **split)
                a, log_ev = filter(network, sub, evidence, query, semantics="paper", mask=mask,
                                   on_impossible="nan", **split), trial_ev
            else:
                a, log_ev = filter(network, sub, evidence, query, semantics=sem, mask=mask, log_evidence=True,
                                   on_impossible="nan", temper=temper if sem == "trial" else None, **split)
                if sem == "trial" and temper is None:
                    trial_ev = log_ev
            if off is not None:
                log_ev = log_ev + off.reshape(off.shape + (1,) * (log_ev.ndim - off.ndim))
            if state[sem] is None:
                state[sem] = _weighed_start(log_ev.shape[1:], a.shape[log_ev.ndim:], a.dtype)
            hi = log_ev.astype(a.dtype)
            with np.errstate(invalid="ignore"):
                lo = (log_ev - hi).astype(a.dtype)
            state[sem] = _mix_jit(state[sem], a, hi, lo, jnp.asarray(n_valid, jnp.int32))
            if keep_draws:
                kept_a[sem].append(np.asarray(jnp.where(jnp.isnan(a), 0.0, a)[:n_valid]))
                kept_w[sem].append(np.where(np.isnan(log_ev), -np.inf, log_ev)[:n_valid])
    return {sem: tuple(np.asarray(x) for x in state[sem][1:]) + (kept_a[sem], kept_w[sem]) for sem in wanted}


def _predictive_fused(network, draws, evidence, query, wanted, mask, chunk, temper, paper_weights,
                      per_trial: bool = False) -> dict:
    """:func:`predictive`'s sums with each chunk's filters, weights and sums in one compiled
    call (:func:`_weighed_fn`): nothing per draw leaves the device. The log weights are the
    filters' compensated pairs ``(hi, lo)`` against a float32 reference ``r`` (a draw's ``hi``):
    ``w = exp((hi - r) + lo)``: ``hi - r`` is exact where ``hi`` is within a factor 2 of ``r``
    (Sterbenz), else rounded, so a weight's relative error is about 6e-8 times its log gap to the
    reference (a review measured no loss against float64 down to log evidence of -3e7). Same
    output as :func:`_predictive_by_host`, without kept draws. ``per_trial``: the draws have a
    trial axis after the draw axis, and each trial's filters read its own."""
    # the filter calls one chunk needs, and per semantics (answers' call, it has evidence, weights' call)
    calls, plan = [], []   # calls: (semantics, with log evidence, temper)

    def need(*call):
        if call not in calls:
            calls.append(call)
        return calls.index(call)

    for sem in wanted:
        if sem == "paper" and paper_weights == "trial":
            plan.append((need("paper", False, None), False, need("trial", True, None)))
        else:
            i = need(sem, True, temper if sem == "trial" else None)
            plan.append((i, True, i))
    states = None
    with_offset = _LOG_WEIGHTS in draws
    for n_valid, sub in _chunks(draws, chunk):
        off = sub.pop(_LOG_WEIGHTS, None)
        if states is None:  # the evidence is checked and laid out once (predictive checked the draws)
            first = {n: t[:, 0] for n, t in sub.items()} if per_trial else sub
            prepared = [_prepare(network, first, evidence, query, sem, mask, None, None, ev_, "nan", tau)
                        for sem, ev_, tau in calls]
            fn = _weighed_fn(tuple(c.fn for c in prepared), tuple(plan), with_offset, per_trial)
            args = tuple((c.sample, c.trial, c.mask, c.tau) for c in prepared)
            if per_trial:   # every trial-indexed argument with its trials on the leading axis
                args = tuple(_trial_major(c) for c in prepared)
            dt = next(iter(prepared[0].tables.values())).dtype
            full = prepared[plan[0][2]].out_full
            states = tuple(_weighed_start(full, tuple(network[q].card for q in query), dt) for _ in plan)
        tables = {n: jnp.asarray(sub[n], dt) for n in network.names}
        extra = (tuple(jnp.asarray(x) for x in _split64(off, dt)),) if with_offset else ()
        states = fn(states, tables, args, jnp.asarray(n_valid, jnp.int32), *extra)
    return {sem: tuple(np.asarray(x) for x in st[1:]) + ([], []) for sem, st in zip(wanted, states)}


def _trial_major(c: _Call) -> tuple:
    """A prepared call's evidence, mask and exponent with every array broadcast to its trials
    on the leading axis (sample-level ``(trials, time)``, trial-level ``(trials, ...)``), for
    :func:`_weighed_fn`'s map over trials."""
    n, t = c.out_full
    sev = {k: jnp.broadcast_to(v, (n, t)) for k, v in c.sample.items()}
    tev = {k: jnp.broadcast_to(v, (n,) + v.shape[1:]) if v.ndim else jnp.broadcast_to(v, (n,))
           for k, v in c.trial.items()}
    mask = None if c.mask is None else jnp.broadcast_to(c.mask, (n, t))
    return sev, tev, mask, c.tau


def _weighed_start(full: tuple, q_cards: tuple, dtype) -> tuple:
    """Empty running sums of :func:`_mix_device`."""
    z = jnp.zeros(full, dtype)
    za = jnp.zeros(full + q_cards, dtype)
    return jnp.full(full, -jnp.inf, dtype), z, z, za, za, za


@functools.lru_cache(maxsize=64)
def _weighed_fn(fns: tuple, plan: tuple, with_offset: bool = False, per_trial: bool = False):
    """One chunk of draws into every semantics's running sums (:func:`_mix_device`): ``fns[i]``
    the filters, ``plan`` per semantics (the call of its answers, whether that call also returns
    log evidence, the call of its weights). ``with_offset``: the chunk's log density ratios (a
    float32 pair) are added to every draw's log weights. ``per_trial``: the tables have a trial
    axis after the draw axis, mapped with the evidence's trials."""
    if per_trial:
        def trial_mapped(fn):
            def one(tables, sev, tev, mask, tau):
                return jax.vmap(fn, in_axes=(1, 0, 0, None if mask is None else 0, None), out_axes=1)(
                    tables, sev, tev, mask, tau)
            return one
        fns = tuple(trial_mapped(fn) for fn in fns)

    def step(states, tables, args, n_valid, off=None):
        outs = [fn(tables, *a) for fn, a in zip(fns, args)]
        new = []
        for (ai, with_ev, wi), st in zip(plan, states):
            a = outs[ai][0] if with_ev else outs[ai]
            hi, lo = outs[wi][1], outs[wi][2]
            if off is not None:
                hi, lo = _with_offset(hi, lo, off)
            new.append(_mix_device(st, a, hi, lo, n_valid))
        return tuple(new)

    return jax.jit(step)


def _mix_device(state, a, hi, lo, n_valid):
    """One chunk of draws into the running sums ``(reference, sum w, sum w^2, sum w a, m2, s2)``:
    the reference is the largest log weight so far (the old sums are rescaled to a new one), the
    log weights are the pairs ``(hi, lo)`` (see :func:`_predictive_fused`); draws from ``n_valid``
    on are padding, a draw with impossible evidence (NaN) weighs zero. ``m2`` and ``s2`` are the
    w^2-weighted mean of the answers and the sum of w^2 (a - m2)^2, merged over chunks by Chan's
    update: the standard error then has no cancellation (``sum w^2 a^2 - ...`` in float32 lost
    ~3e-4 of it where the weights sit on one draw, the square root of float32's rounding). In
    float32 the se is accurate to ~1e-7 absolute (the rounding of ``m2 - mean``), not relative:
    where the weights sit on one draw a true se of 1e-12 reads ~1e-7."""
    top, z, z2, acc, m2, s2 = state
    live = (jnp.arange(hi.shape[0]) < n_valid).reshape((-1,) + (1,) * (hi.ndim - 1))
    ok = live & jnp.isfinite(hi) & jnp.isfinite(lo)
    new_top = jnp.maximum(top, jnp.where(ok, hi, -jnp.inf).max(0))
    ref = jnp.where(jnp.isneginf(new_top), 0.0, new_top)
    scale = jnp.where(jnp.isneginf(top), 0.0, jnp.exp(top - ref))
    w = jnp.where(ok, jnp.exp((jnp.where(ok, hi, ref) - ref) + jnp.where(ok, lo, 0.0)), 0.0)
    a = jnp.where(jnp.isnan(a), 0.0, a)
    extra = (1,) * (a.ndim - w.ndim)

    def up(x):  # a (*batch, time) array against the answers' (*batch, time, *query)
        return x.reshape(x.shape + extra)

    w2 = w * w
    chunk_z2 = w2.sum(0)
    old_z2 = z2 * scale**2
    new_z2 = old_z2 + chunk_z2
    chunk_m2 = _draw_sum(w2, a) / up(jnp.where(chunk_z2 > 0, chunk_z2, 1.0))
    chunk_s2 = _draw_sum(w2, (a - chunk_m2[None]) ** 2)
    frac = up(jnp.where(new_z2 > 0, chunk_z2 / jnp.where(new_z2 > 0, new_z2, 1.0), 0.0))
    delta = chunk_m2 - m2
    return (new_top, z * scale + w.sum(0), new_z2, acc * up(scale) + _draw_sum(w, a), m2 + delta * frac,
            s2 * up(scale**2) + chunk_s2 + delta**2 * up(old_z2) * frac)


_mix_jit = jax.jit(_mix_device)


def predictive(network: Network, draws, evidence: Mapping[str, object], query=("B", "S"),
               semantics: str | Sequence[str] = "trial", mask=None, chunk: int = 512,
               keep_draws: bool = False, temper: float | None = None, paper_weights: str = "trial",
               devices=None, log_weights=None, per_trial: bool = False):
    """Answers along a grasp with the uncertainty of the tables integrated out.

    ``draws`` are table draws ``{name: (n_draws, ...)}`` -- from a posterior, or a new subject's
    tables from the hierarchical model. A grasp's own samples say which draws fit *this* grasp,
    so after sample ``t`` every draw ``d`` is weighted by its exact marginal likelihood
    ``w_d(t) = P(trial-level evidence, samples 1..t | tables_d)`` (trial semantics), and

        ``P(query | evidence so far) = sum_d w_d(t) P_d(query | evidence so far) / sum_d w_d(t)``,

    the self-normalised Monte Carlo estimate of the posterior predictive. Plain averaging of
    the draws' answers would ignore that the grasp informs its own tables. Evidence that can
    change no answer and whose likelihood involves only its own table (X in Eq. 1) is left out
    of the weights, where it would cancel exactly but add noise. ``ess`` says how
    many draws effectively carry each answer -- for a new subject's tables, drawn from their
    prior, it falls as the grasp goes on. ``semantics`` picks the recursion of each draw's
    answer (:func:`filter`). The weights of the trial answers are the plate model's likelihood.
    Those of the paper answers are set by ``paper_weights``:

    * ``"trial"`` (default): the plate model's too, so the paper answer is the posterior mean of
      the paper's recursion -- a function of the tables -- under the tables' posterior given the
      grasp in the model that generated it (trial-level variables drawn once per grasp);
    * ``"paper"``: the likelihood of the paper's own model, every sample a full instance sharing
      only the carried variables, of which the recursion is the exact filter
      (``filter(..., log_evidence=True)``). That model counts the trial-level evidence and
      redraws S at every sample, so its table posterior is far sharper than the data warrant:
      on the demo (seed 0) the weights collapse onto a few draws (Monte Carlo se of P(true B)
      up to 0.24 at the 95% quantile) and the answers are overconfident (log loss of B 4.3
      against 0.72 with ``"trial"``; docs/architecture.md).

    Draws are processed ``chunk`` at a time (padding the last chunk with zero weight), so
    memory does not grow with the number of draws unless ``keep_draws``. Each chunk's filters,
    weights and running sums are one compiled call (nothing per draw leaves the device unless
    ``keep_draws`` or ``devices`` asks for it), and the standard error is accumulated without
    cancellation (:func:`_mix_device`).

    ``temper`` (trial semantics): every draw's likelihood raised to ``tau`` per sample, in its
    answers and its weights alike (:func:`filter`).

    ``devices``: split each chunk's draws over several devices (:func:`filter`'s
    ``split="draw"``; :mod:`hbm.shard`); the answers are the same.

    ``log_weights``: the draws are from a proposal, not from the tables' distribution itself:
    ``(n_draws,)`` or ``(n_draws, *batch)`` each draw's ``log p(tables) - log q(tables)``, added
    to its log weight at every sample (importance sampling; :mod:`hbm.proposal` fits one to
    each grasp). ``per_trial``: each trial its own draws, ``{name: (n_draws, trials, *shape)}``
    against evidence of one batch axis ``(trials, time)``; they run on one device and cannot be
    kept (``keep_draws``).

    Returns:
        a :class:`Predictive`; with a sequence of semantics, ``{semantics: Predictive}`` (each
        weighted as above; the plate model's weights computed once for both by default).
    """
    batch_time = _batch_time(network, evidence, mask)
    if per_trial:
        _per_trial_shapes(network, draws, batch_time, keep_draws)
    _, n_draws = _check_tables(network, {n: np.asarray(t)[:, 0] for n, t in draws.items()} if per_trial else draws)
    if n_draws is None:
        raise ValueError("predictive needs table draws with a leading draw axis (n_draws, ...)")
    if log_weights is not None:
        log_weights = np.asarray(log_weights, np.float64)
        lead = (n_draws,) + ((next(iter(draws.values())).shape[1],) if per_trial else ())
        batch = batch_time[:-1]
        try:
            fits = log_weights.ndim == 1 or np.broadcast_shapes(log_weights.shape[1:], batch) == tuple(batch)
        except ValueError:
            fits = False
        if log_weights.shape[:1] != (n_draws,) or not fits or (per_trial and log_weights.shape != lead):
            raise ValueError(f"log_weights has shape {log_weights.shape}; it needs one per draw, {lead}"
                             f"{'' if per_trial else ' or (n_draws, *batch)'}")
        if np.isnan(log_weights).any() or np.isposinf(log_weights).any():
            bad = tuple(int(i) for i in np.argwhere(np.isnan(log_weights) | np.isposinf(log_weights))[0])
            raise ValueError(f"log_weights is {log_weights[bad]} at {bad}: a log density ratio must be finite "
                             f"(or -inf for a draw of weight zero)")
    evidence = _weighting_evidence(network, evidence, query)
    several = not isinstance(semantics, str)
    wanted = tuple(semantics) if several else (semantics,)
    for sem in wanted:
        if sem not in SEMANTICS:
            raise ValueError(f"semantics must be one of {SEMANTICS}, got {sem!r}")
    if paper_weights not in ("trial", "paper"):
        raise ValueError(f"paper_weights must be 'trial' or 'paper', got {paper_weights!r}")
    if temper is not None and "paper" in wanted:
        raise ValueError("temper applies to semantics='trial' (the paper's recursion has no likelihood to temper)")
    chunk = max(1, min(int(chunk), n_draws))
    split = {"devices": devices, "split": "draw"} if _shard.sharded(devices) and not per_trial else {}
    # sliced on the host: indexing a device array by a host index is one dispatched, per-shape
    # compiled gather per table and chunk (79 s of a demo's 760 s when it was done so)
    draws = {n: np.asarray(t) for n, t in draws.items()}
    if log_weights is not None:
        draws[_LOG_WEIGHTS] = log_weights   # chunked with the draws (_chunks)
    if keep_draws or split:  # split: draws over several devices, through filter's sharded path
        state = _predictive_by_host(network, draws, evidence, query, wanted, mask, chunk, keep_draws, temper,
                                    paper_weights, split)
    else:
        state = _predictive_fused(network, draws, evidence, query, wanted, mask, chunk, temper, paper_weights,
                                  per_trial)
    kept_a = {sem: state[sem][-2] for sem in wanted}
    kept_w = {sem: state[sem][-1] for sem in wanted}
    state = {sem: state[sem][:-2] for sem in wanted}
    for sem in wanted:
        z_any = np.asarray(state[sem][0])
        if np.any(z_any == 0):
            idx = tuple(int(i) for i in np.argwhere(z_any == 0)[0])
            raise ValueError(f"evidence has probability zero under every table draw at (*batch, time) index {idx}"
                             f"{'' if len(wanted) == 1 else f' ({sem} semantics)'}; the posterior is undefined there")
    out = {}
    for sem in wanted:
        if keep_draws:
            lw = np.concatenate(kept_w[sem])
            w = np.exp(lw - lw.max(0, keepdims=True))
            w /= w.sum(0, keepdims=True)
        acc_dtype = state[sem][2].dtype
        z, z2, acc, m2, s2 = (np.asarray(x, np.float64) for x in state[sem])
        extra = (1,) * (acc.ndim - z.ndim)
        zz = z.reshape(z.shape + extra)
        mean = acc / zz
        ess = z**2 / z2
        # delta-method variance of the self-normalised estimate: sum w^2 (a - mean)^2 / (sum w)^2
        var = (s2 + z2.reshape(zz.shape) * (m2 - mean) ** 2) / zz**2
        dt = np.dtype(acc_dtype)
        se, mean, ess = np.sqrt(var).astype(dt), mean.astype(dt), ess.astype(dt)
        out[sem] = (Predictive(mean, ess, np.concatenate(kept_a[sem]), w, se) if keep_draws
                    else Predictive(mean, ess, se=se))
    return out if several else out[wanted[0]]


def weighted_interval(values, weights, prob: float = 0.9) -> tuple[np.ndarray, np.ndarray]:
    """Central ``prob`` interval over a leading draw axis with per-draw ``weights``, which
    broadcast against ``values`` from the left (``(n, *lead)`` against ``(n, *lead, *rest)``)."""
    if not 0 < prob < 1:
        raise ValueError(f"prob must be in (0, 1), got {prob}")
    v = np.asarray(values, np.float64)
    w = np.asarray(weights, np.float64)
    w = np.broadcast_to(w.reshape(w.shape + (1,) * (v.ndim - w.ndim)), v.shape)
    order = np.argsort(v, axis=0)
    vs = np.take_along_axis(v, order, axis=0)
    cw = np.cumsum(np.take_along_axis(w, order, axis=0), axis=0)
    cw /= cw[-1:]
    lo_q, hi_q = (1 - prob) / 2, 1 - (1 - prob) / 2
    lo = np.take_along_axis(vs, np.argmax(cw >= lo_q, axis=0)[None], axis=0)[0]
    hi = np.take_along_axis(vs, np.argmax(cw >= hi_q, axis=0)[None], axis=0)[0]
    return lo, hi


def informative(network: Network, query, evidence_names: Iterable[str]) -> dict[str, tuple[str, ...]]:
    """Which evidence variables can change each query variable's posterior.

    Evidence ``e`` is informative about ``q`` unless ``q`` and ``e`` are d-separated given the
    other evidence variables (in the one-sample network; for Eq. 1 with O and T observed, X is
    d-separated from B and S, so flexure cannot inform behaviour or success). A dynamic network
    is unrolled over time first, so trails through the previous samples count.

    Returns:
        ``{q: (informative evidence names, in the order given)}``.
    """
    query = (query,) if isinstance(query, str) else tuple(query)
    evidence_names = tuple(evidence_names)
    _check_names(network, {n: None for n in evidence_names}, query)
    if network.dynamic:
        return _informative_unrolled(network, query, evidence_names)
    out = {}
    for q in query:
        out[q] = tuple(
            e for e in evidence_names
            if not network.d_separated(q, e, [x for x in evidence_names if x != e])
        )
    return out


def _informative_unrolled(network: Network, query, evidence_names):
    """:func:`informative` for a dynamic network: d-separation in the network unrolled over
    ``k`` samples (k = sample-level variables + 2, long enough for any trail through the chains
    to show), every sample-level evidence variable observed at every sample; a sample-level
    query is asked at the last sample. Evidence is informative if any of its copies is not
    d-separated from the query given the other variables' copies."""
    k = len(network.in_plate("sample")) + 2
    u = network.unroll(k)

    def copies(n):
        return [n] if network.plate(n) == "trial" else [f"{n}_{j}" for j in range(k)]

    out = {}
    for q in query:
        uq = q if network.plate(q) == "trial" else f"{q}_{k - 1}"
        found = []
        for e in evidence_names:
            given = [c for x in evidence_names if x != e for c in copies(x)]
            if any(not u.d_separated(uq, c, given) for c in copies(e)):
                found.append(e)
        out[q] = tuple(found)
    return out


class Summary(NamedTuple):
    """Posterior mean and highest-density interval of an answer over table draws."""

    mean: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    prob: float


def summarize(answers, prob: float = 0.9) -> Summary:
    """Mean and ``prob`` HDI over the leading draw axis of an answer from :func:`posterior` or
    :func:`filter` called with table draws -- per entry, e.g. per trial, sample and state.

    The HDI of each entry is the narrowest interval holding ``ceil(prob * n_draws)`` draws.
    """
    a = np.asarray(answers)
    if a.ndim < 1 or a.shape[0] < 2:
        raise ValueError(f"summarize needs a leading draw axis of at least 2 draws, got shape {a.shape}")
    if not 0 < prob < 1:
        raise ValueError(f"prob must be in (0, 1), got {prob}")
    n = a.shape[0]
    k = int(np.ceil(prob * n))
    s = np.sort(a, axis=0)
    if k >= n:
        return Summary(a.mean(0), s[0], s[-1], prob)
    widths = s[k - 1:] - s[:n - k + 1]
    start = np.argmin(widths, axis=0)[None]
    lower = np.take_along_axis(s, start, axis=0)[0]
    upper = np.take_along_axis(s, start + k - 1, axis=0)[0]
    return Summary(a.mean(0), lower, upper, prob)


__all__ = ["posterior", "log_likelihood", "filter", "predictive", "Predictive", "weighted_interval", "informative", "trace_count", "summarize", "Summary", "SEMANTICS"]
