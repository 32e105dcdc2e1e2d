"""The collapsed particle filter: a grasp's posterior predictive by sequential Monte Carlo on
Dirichlet counts, for the rows that :mod:`hbm.collapsed` cannot integrate exactly.

Under a hypothesis h (a joint state of the unobserved trial-level variables) the open rows --
the tables of a latent sample-level variable and of its children -- are coupled only through
the latent sequence. Given that sequence every row is a Dirichlet-multinomial, so a particle
need not carry table values at all: it carries a component ``d`` of the table distribution (a
posterior draw of a hierarchical prior) and, at the cells and rows its hypothesis can reach, that
component's concentrations plus the counts of the latent values it has drawn. At sample t each
particle

* weighs the sample by its exact predictive probability given its counts, the latent values
  summed out: ``sum_l prod_n (a_d[cell] + n[cell]) / (A_d[row] + n[row])`` over the open tables
  ``n`` (times the closed rows' exact Dirichlet-multinomial term and, at the start, the trial
  rows' mean -- both as in :mod:`hbm.collapsed`);
* draws its latent values from their posterior given its counts and the sample, and adds them.

This is sequential importance sampling with the locally optimal proposal; the particles'
mean weight is an unbiased estimate of ``P(h, data_1..t)`` at every t, so one pass answers every
sample of the grasp. Each hypothesis has its own particle system, so unlikely hypotheses keep
their own particles. Resampling (systematic, when a system's effective number falls below
:data:`RESAMPLE_BELOW` of its particles) is off by default: a particle's component never
changes, so resampling only culls components, and measured on the demo's held-out grasps it
made the answers no better at three times the cost (docs/architecture.md).

Compared with importance sampling of the open rows from a proposal fitted to the whole grasp
(:func:`hbm.collapsed._open`), nothing here has to guess the rows' posterior in the joint space
of all the open rows (13 dimensions for Eq. 1), where an importance sampler's efficiency decays
geometrically with every dimension it gets slightly wrong; each step's proposal is exact in one
latent variable. Measured in docs/architecture.md ("The collapsed predictive").

Monte Carlo error: the particles run as :data:`REPLICATES` independent filters (more, in passes of
that many, above :data:`PER_REPLICATE` particles a filter); the answer uses
all of them (the mean of their evidence estimates), and its standard error is the
delta-method error of the ratio over the replicates.

Limitation (found by review, 2026-12-18): the estimate is unbiased but can be heavy-tailed when
the open rows' concentrations are tiny (rows with less than one pseudo-count in all: rows
without data under a sparse prior). A latent sequence that holds much of the evidence can then
be one the step-by-step proposal almost never picks (1e-7 in the review's example at
concentrations of 0.01; 1e-60 at 1e-30), and neither the replicates' spread nor the effective
number shows it: the answer is off by many reported standard errors, at 0.01 until the particles
number in the tens of thousands, at 1e-30 at any feasible number. Rows learnt from data, or a
hierarchical new subject's ``kappa mu``, are far from that regime; importance sampling fails
there too. :func:`predictive` warns when a row a grasp reads is in it (:data:`TINY_ROW`).
"""

from __future__ import annotations

import functools
import itertools
import warnings
from typing import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from hbm import infer
from hbm.networks import Network

#: Independent particle filters per hypothesis, whose spread gives the Monte Carlo error.
REPLICATES = 8
#: Particles in one filter at most: a run with more runs several passes of :data:`REPLICATES`
#: filters of at most this many particles each, every pass the same compiled program, their
#: filters pooled as replicates (the particles are independent without resampling, so the answer
#: is the same estimator; its error has more replicates behind it; with resampling each pass
#: resamples within its own filters). An adaptive budget's reruns (4x, 16x, 64x the demo's
#: 8,000) then compile nothing new.
PER_REPLICATE = 1000
#: Resample a hypothesis's particles when their effective number falls below this share of them
#: (systematic resampling); ``0``, the default: never. A particle's component is fixed at its
#: start, so resampling cannot move particles to other components -- it only culls them, and
#: with a hierarchical prior's thousands of components it made the answers no better and the
#: filter ~3x slower (docs/architecture.md, "Resampling off"). A grasp whose weights
#: degenerate shows it in its replicates' spread, its ``se``, and an adaptive budget reruns it.
RESAMPLE_BELOW = 0.0
#: A row whose concentrations sum below this is "tiny": :func:`predictive` warns that its answers
#: can be off by more than their reported error (the module docstring's limitation).
TINY_ROW = 1.0


class TinyRowWarning(UserWarning):
    """Rows a grasp reads have concentrations below :data:`TINY_ROW` in all: the answers there
    can be off by more than their reported error (the module docstring's limitation)."""


#: Particles x hypotheses x grasps in one call of the compiled filter: bounds its memory (per
#: particle, the concentrations plus counts of the cells and rows its hypothesis can reach, and
#: the per-step arrays of its latent configurations' terms and count updates). Every step reads
#: and writes all of a chunk's particles, so a chunk small enough to stay in the processor's
#: cache runs faster: 2^15 (the demo's 64,000 particles a grasp then run one grasp a call) took
#: ~20% less time and CPU than 2^18 (four grasps a call) on the development machine's 32 MiB L3
#: (``benchmarks/particle_chunks.py``, docs/benchmarks.md). The answers do not depend on it.
PARTICLE_BUDGET = 1 << 15
#: The particle filter's floating point: ``"float32"`` or ``"float64"``. float32 rounds relative
#: to the numbers it adds, so the filter keeps them small (each system's log weights relative to
#: its largest, each grasp's log evidence relative to its best system): the answers' rounding is
#: then far below their Monte Carlo error (~1e-3 and up); docs/architecture.md ("The particle
#: filter in float32").
#: Concentrations outside :data:`FLOAT32_RANGE` run in float64 whatever this says.
DTYPE = "float32"
#: Where every concentration of the open and closed rows must lie for the filter to run in float32
#: (far inside float32's normal numbers, so none rounds to 0 or inf; the trial rows enter as logs).
FLOAT32_RANGE = (1e-30, 1e30)
#: A particle carries each entry as concentration plus count and adds 1 per latent value drawn;
#: float32 adds 1 exactly below 2^24 and not at all above it, so an open row whose total plus the
#: grasp's samples reaches this runs in float64.
FLOAT32_COUNTS = float(1 << 24)


def predictive(network: Network, p, tables, ev: Mapping, valid: np.ndarray, query, key,
               comps: np.ndarray, n_particles: int, batch=None, dtype: str | None = None,
               devices=None) -> infer.Predictive:
    """Answers along each grasp by the collapsed particle filter (see the module docstring).

    ``p``: the plan (:func:`hbm.collapsed.plan`), with open rows; ``ev``: ``{name: (grasps, T)}``
    codes; ``valid``: ``(grasps, T)``; ``comps``: the components of ``tables`` the particles
    spread over; ``n_particles``: particles per hypothesis over all replicates
    (:data:`REPLICATES` of them, fewer below 16 particles but at least two; rounded up to a
    multiple of their number; above :data:`PER_REPLICATE` particles a replicate, several passes
    of :data:`REPLICATES` replicates, pass ``i > 0`` of grasp ``g`` on ``fold_in(key_g, i)``);
    ``batch``: the grasps' batch shape, for error messages. Grasp
    ``i``'s filter runs on ``split(key, grasps)[i]`` whatever the chunking. ``dtype``: the
    filter's floating point (default :data:`DTYPE`). ``devices``: a tuple of several devices
    (as :func:`hbm.collapsed.predictive` checks them) to split the grasps over: each device runs the same kernel on its share of every chunk of
    grasps (a chunk holds :data:`PARTICLE_BUDGET` particles per device); grasp ``i`` still runs on
    ``split(key, grasps)[i]``, so the answers are one device's up to float32 rounding."""
    from hbm import collapsed

    below = float(RESAMPLE_BELOW)
    if not 0.0 <= below <= 1.0:
        raise ValueError(f"hbm.particles.RESAMPLE_BELOW must be a share in [0, 1], got {RESAMPLE_BELOW!r}")
    flat, t = valid.shape
    hyp = p.hyp
    cards, hcfg = collapsed._hypotheses(network, hyp)
    n_h = len(hcfg)
    n_rep = int(np.clip(int(n_particles) // 2, 2, REPLICATES))    # at least two, for the error
    n_per = max(1, -(-int(n_particles) // n_rep))
    # more than PER_REPLICATE particles a filter: that many more passes of REPLICATES filters each,
    # the same compiled program (a rerun at 4x the particles compiles nothing new); a grasp's
    # passes run as copies of it side by side, so a few grasps' many passes still fill a call
    passes = -(-n_per // PER_REPLICATE)
    n_per = -(-n_per // passes)
    conc, mean = tables.concentration, tables.mean()
    n_c = len(comps)
    latent = tuple(v for v in network.order if network.plate(v) == "sample" and v not in ev
                   and any(v in network.parents(n) + (n,) for n in p.open))
    lcards = tuple(network[v].card for v in latent)
    lcfg = np.array(list(itertools.product(*(range(c) for c in lcards))), np.int64).reshape(-1, len(latent))
    n_l = len(lcfg)
    tp = collapsed._bucket(t)
    per_grasp = n_rep * n_per * n_h
    n_dev = 1 if devices is None else len(devices)
    # grasps a device runs at once: at most the budget's power of two, spread evenly over the calls
    # and rounded up to a collapsed._bucket size (48 grasps in one call of 48, not of 64: padded
    # grasps cost as much as real ones; the sizes repeat, so the programs compiled are few)
    most = 1 << max(0, int(PARTICLE_BUDGET // per_grasp).bit_length() - 1)
    fe = flat * passes                       # grasp-passes: grasp g's pass i is row g * passes + i
    share = -(-fe // n_dev)
    gb = min(most, collapsed._bucket(-(-share // -(-share // most)))) * n_dev
    gp = -(-fe // gb) * gb

    def grasps(x):  # (grasps, ...) -> (gp, ...): each grasp once a pass; padded rows copy row 0
        x = np.repeat(x, passes, axis=0) if passes > 1 else x
        return np.concatenate([x, np.repeat(x[:1], gp - fe, axis=0)]) if gp > fe else x

    def pad(x, fill=0):  # (grasps, T, ...) -> (gp, tp, ...)
        return np.pad(grasps(x), [(0, 0), (0, tp - t)] + [(0, 0)] * (x.ndim - 2), constant_values=fill)

    ok = pad(valid, False).astype(bool)
    # Every open table's cell and row under each hypothesis and latent configuration, (G, T, H, L):
    # global (into the components' concentrations) and local (into a particle's state: only the
    # cells and rows a hypothesis's particles can reach are kept, numbered per grasp and
    # hypothesis; ``where`` / ``row_where`` give each local entry's global index).
    cells, locs, row_locs, n_loc, n_row_loc, where, row_where = [], [], [], [], [], [], []
    for n in p.open:
        fam = network.parents(n) + (n,)
        k = network[n].card
        shape = network.table_shape(n)
        idx = []
        for v in fam:
            if v in hyp:
                x = hcfg[:, hyp.index(v)][None, None, :, None]
            elif v in latent:
                x = lcfg[:, latent.index(v)][None, None, None, :]
            else:
                x = np.asarray(ev[v]).reshape(flat, t)[:, :, None, None]
            idx.append(np.broadcast_to(x, (flat, t, n_h, n_l)))
        cell = np.ravel_multi_index(idx, shape).astype(np.int64)
        cell = np.where(valid[:, :, None, None], cell, cell[:, :1])      # padded samples reuse a real cell
        loc = np.zeros_like(cell)
        rloc = np.zeros_like(cell)
        cell_of, row_of = [], []   # per grasp and hypothesis: the global cell / row of each local entry
        for g in range(flat):
            for h in range(n_h):  # a hypothesis's particles keep only the cells it can reach
                u_cell, inv = np.unique(cell[g, :, h], return_inverse=True)
                loc[g, :, h] = inv.reshape(t, n_l)
                u_row, rinv = np.unique(cell[g, :, h] // k, return_inverse=True)
                rloc[g, :, h] = rinv.reshape(t, n_l)
                cell_of.append(u_cell)
                row_of.append(u_row)
        u, ur = collapsed._bucket(max(map(len, cell_of))), collapsed._bucket(max(map(len, row_of)))
        cells.append(cell)
        locs.append(pad(loc).astype(np.int32))
        row_locs.append(pad(rloc).astype(np.int32))
        where.append(grasps(_entries(cell_of, flat, n_h, u)))        # (gp, H, u)
        row_where.append(grasps(_entries(row_of, flat, n_h, ur)))
        n_loc.append(u)
        n_row_loc.append(ur)
    tiny = []
    for n, c in zip(p.open, cells):  # rows the grasps' particles can reach, smallest total over components
        k = network[n].card
        rows = np.unique(c[np.broadcast_to(valid[:, :, None, None], c.shape)] // k)
        low = conc[n][comps].reshape(n_c, -1, k).sum(-1)[:, rows].min() if rows.size else np.inf
        if low < TINY_ROW:
            tiny.append(f"{n!r} (a row total of {low:.3g})")
    if tiny:
        warnings.warn(f"open rows with concentrations below {TINY_ROW:g} in all: {', '.join(tiny)}; the particle "
                      f"filter's answers can be off by more than their reported error there (hbm.particles)",
                      TinyRowWarning, stacklevel=4)
    # the closed rows (exact, per component) and the trial rows at their mean, as in hbm.collapsed
    closed_in, closed_maps, ks = [], [], []
    for n in p.closed:
        c = collapsed._Closed(network, n, hyp, ev, (flat,), t, valid)
        hmap = collapsed._hypothesis_map(network, hyp, hcfg, c.hp)
        closed_in.append(tuple(np.moveaxis(pad(np.moveaxis(x, 0, -1)), -1, 1).astype(dt) for x, dt in
                               ((c.cell, np.int32), (c.rows, np.int32), (c.n_cell, np.float64),
                                (c.n_row, np.float64))))   # (gp, cfg, tp)
        closed_maps.append(tuple(hmap.tolist()))
        ks.append(c.k)
    prior = collapsed._trial_prior(network, p, {n: m[comps] for n, m in mean.items()}, ev, hcfg, (flat,))
    prior = grasps(np.moveaxis(prior, 2, 0))                                      # (gp, C, H)
    keys = jax.random.split(key, flat)
    if passes > 1:  # pass i > 0 of grasp g on fold_in(its key, i)
        keys = jnp.stack([keys] + [jax.vmap(lambda k, i=i: jax.random.fold_in(k, i))(keys) for i in range(1, passes)],
                         axis=1).reshape(fe)
    keys = jnp.concatenate([keys, jnp.repeat(keys[:1], gp - fe, axis=0)]) if gp > fe else keys

    dtype, logs = _precision(network, p, conc, comps, t, DTYPE if dtype is None else dtype)
    run = _kernel(tuple(network[n].card for n in p.open), tuple(n_loc), tuple(n_row_loc),
                  n_rep, n_per, n_h, n_l, tuple(ks), tuple(closed_maps), logs, dtype, devices=devices, below=below)
    outs = []
    with jax.enable_x64(dtype == "float64"):
        def put(x):
            return jnp.asarray(x, dtype) if np.issubdtype(np.asarray(x).dtype, np.floating) else jnp.asarray(x)

        a_open = tuple(put(conc[n][comps].reshape(n_c, -1)) for n in p.open)
        a_closed = tuple(put(conc[n][comps].reshape(n_c, -1)) for n in p.closed)
        for s0 in range(0, gp, gb):
            sl = slice(s0, s0 + gb)
            outs.append([np.asarray(x, np.float64) for x in run(
                a_open, a_closed, put(prior[sl]), tuple(jnp.asarray(c[sl]) for c in where),
                tuple(jnp.asarray(c[sl]) for c in row_where), tuple(jnp.asarray(c[sl]) for c in locs),
                tuple(jnp.asarray(c[sl]) for c in row_locs),
                tuple(tuple(put(x[sl]) for x in c) for c in closed_in), jnp.asarray(ok[sl]), keys[sl])])
    log_z, ess, shift = (np.concatenate([o[j] for o in outs])[:fe, :t] for j in range(3))
    if passes > 1:  # each pass's estimates relative to its own running shift: back to one scale, in float64
        log_z = log_z + np.cumsum(shift, axis=1)[..., None, None]

    def pooled(x):  # (G * passes, T, R, H) -> (G, T, passes * R, H), pass-major within R
        return np.moveaxis(x.reshape((flat, passes) + x.shape[1:]), 1, 2).reshape(flat, t, -1, n_h)
    return _answers(pooled(log_z), pooled(ess), cards, hyp, query, batch)


def _precision(network: Network, p, conc: Mapping, comps: np.ndarray, t: int, dtype: str) -> tuple[str, bool]:
    """The floating point the filter runs in and whether it works in logs: ``dtype`` unless a
    concentration of the open or closed rows lies outside :data:`FLOAT32_RANGE`, or an open row's
    total plus the grasp's samples reaches :data:`FLOAT32_COUNTS` (then float64); logs where a
    sample's product of factors could underflow it -- each factor is at least
    ``min(a) / (max row total + T)``, a bound over every component and row, so it is cautious."""
    if dtype not in ("float32", "float64"):
        raise ValueError(f"dtype must be 'float32' or 'float64', got {dtype!r}")
    lo, hi = FLOAT32_RANGE
    n_c = len(comps)
    used = [conc[n][comps] for n in p.open + p.closed]
    if dtype == "float32" and any(x.min() < lo or x.max() > hi for x in used if x.size):
        dtype = "float64"    # concentrations float32 would round to 0 or inf
    top = {n: conc[n][comps].reshape(n_c, -1, network[n].card).sum(-1).max() for n in p.open}   # largest row total
    if dtype == "float32" and max(top.values(), default=0.0) + t >= FLOAT32_COUNTS:
        dtype = "float64"    # a particle's entry (concentration + count) where float32 would drop a count
    low = sum(np.log(conc[n][comps].min()) - np.log(top[n] + t) for n in p.open)
    return dtype, bool(low < np.log(1e-250 if dtype == "float64" else 1e-30))


def _entries(found: list, flat: int, n_h: int, size: int) -> np.ndarray:
    """The global index of every local entry, ``(grasps, H, size)`` int32, from each grasp's and
    hypothesis's sorted unique indices (``found[g * n_h + h]``); entries past a list's end repeat
    its first (a particle never reads them)."""
    out = np.empty((flat * n_h, size), np.int32)
    for i, f in enumerate(found):
        out[i] = f[0]
        out[i, :len(f)] = f
    return out.reshape(flat, n_h, size)


def _answers(log_z: np.ndarray, ess: np.ndarray, cards, hyp, query, batch=None) -> infer.Predictive:
    """The replicates' evidence estimates ``(G, T, R, H)`` as answers over ``query``: the ratio
    of their means, its delta-method error over the replicates, and the particles' effective
    number (each hypothesis's, summed over replicates, averaged with the answer's weights)."""
    from hbm import collapsed

    g, t, r, _ = log_z.shape
    top = np.max(np.where(np.isfinite(log_z), log_z, -np.inf), axis=(2, 3), keepdims=True)
    w = np.where(np.isfinite(log_z), np.exp(log_z - np.where(np.isfinite(top), top, 0.0)), 0.0)   # (G, T, R, H)
    share = w.reshape((g, t, r) + tuple(cards))
    other = tuple(3 + j for j, h in enumerate(hyp) if h not in query)
    if other:
        share = share.sum(axis=other)
    kept = [h for h in hyp if h in query]
    share = np.moveaxis(share, [3 + kept.index(q) for q in query], list(range(3, 3 + len(query))))
    a = share                                                        # (G, T, R, *q): w * answer
    b = w.sum(-1)                                                    # (G, T, R)
    bx = b.reshape(b.shape + (1,) * len(query))
    acc = [a.sum(2), b.sum(2), (a * a).sum(2), (a * bx).sum(2), (b * b).sum(2)]
    acc += [np.zeros_like(acc[0]), np.zeros_like(acc[0]), np.zeros_like(acc[1])]
    out = collapsed._finish(acc, r, batch)
    marginal = []
    for j in range(len(query)):  # each query variable's marginal: its own delta-method error
        a_j = a.sum(axis=tuple(3 + i for i in range(len(query)) if i != j)) if len(query) > 1 else a
        bj = b[..., None]
        acc_j = [a_j.sum(2), b.sum(2), (a_j * a_j).sum(2), (a_j * bj).sum(2), (b * b).sum(2),
                 np.zeros_like(a_j[:, :, 0]), np.zeros_like(a_j[:, :, 0]), np.zeros_like(b[:, :, 0])]
        marginal.append(collapsed._finish(acc_j, r, batch).se)
    post = w / np.maximum(b.sum(2, keepdims=True)[..., None], 1e-300)            # (G, T, R, H) weights of h
    eff = (post * ess).sum(axis=(2, 3)) / np.maximum(post.sum(axis=(2, 3)), 1e-300) * r
    return infer.Predictive(out.mean, eff.astype(np.float32), se=out.se, marginal_se=tuple(marginal))


def _systematic(w: jax.Array, u: jax.Array) -> jax.Array:
    """Systematic resampling along the last axis: ancestor indices of ``N`` offspring for the
    normalised weights ``w`` and uniforms ``u`` (one per row, trailing axis 1). Particle j's
    offspring take the positions ``[N c_{j-1} - u, N c_j - u)`` (c the cumulative weights), so
    each position's ancestor is the last particle starting at or before it: a scatter of each
    particle's first position and a running maximum -- O(N), no search."""
    n = w.shape[-1]
    lead = w.shape[:-1]
    before = jnp.cumsum(w, -1) - w                                               # c_{j-1}
    first = jnp.ceil(n * before - u).astype(jnp.int32)
    first = jnp.where(first < 0, 0, first)
    rows = jnp.arange(int(np.prod(lead, dtype=int))).reshape(lead + (1,)) * n
    j = jnp.broadcast_to(jnp.arange(n, dtype=jnp.int32), w.shape)
    size = int(np.prod(lead, dtype=int)) * n
    flat = jnp.zeros(size, jnp.int32).at[
        jnp.where(first < n, rows + first, size).reshape(-1)].max(j.reshape(-1), mode="drop")
    return jax.lax.cummax(flat.reshape(w.shape), axis=w.ndim - 1)


@functools.lru_cache(maxsize=32)
def _kernel(ks_open: tuple, sizes: tuple, row_sizes: tuple, n_rep: int, n_per: int, n_h: int, n_l: int,
            ks_closed: tuple, closed_maps: tuple, logs: bool = False, dtype: str = "float64",
            devices: tuple | None = None, below: float = 0.0):
    """The compiled filter of a chunk of grasps: per grasp and sample, each replicate's and
    hypothesis's log evidence estimate (less the grasp's running shift: the sum of its largest
    estimates so far, the sample's ``(T,)`` output, so that only differences are kept in float32)
    and its particles' effective number before resampling, ``(T, R, H)`` each. A particle
    carries, for every open table, its component's concentrations plus its counts at the cells
    (``sizes[i]`` local entries) and rows (``row_sizes[i]``) its hypothesis can reach -- read at
    every sample without going back to the components' tables. The samples
    run in one ``scan`` over the chunk, each step ``vmap``-ped over its grasps. With ``devices``,
    the chunk's grasps are split over them and each runs this same program on its share
    (``shard_map``: no device reads another's)."""

    from hbm.collapsed import _closed_terms

    h_idx = jnp.arange(n_h)[None, :, None]
    n_open = len(ks_open)

    def start(a_open, a_closed, prior, where, row_where, closed, ok, key):
        """One grasp's particles before its first sample, and its closed rows' terms (T, C, H)."""
        n_c, t = prior.shape[0], ok.shape[0]
        inc_closed = _closed_terms(closed, a_closed, ok, t, n_c, n_h, ks_closed, closed_maps, dtype)   # (C, T, H)
        a_rows = tuple(a.reshape(n_c, -1, k).sum(-1) for a, k in zip(a_open, ks_open))
        k0, key = jax.random.split(key)
        # components spread evenly over each filter (systematic: unbiased for the equal mixture):
        # particle j takes (j n_c + k) // n_per with k uniform in 0..n_c-1 -- j n_c + k runs over
        # 0..n_per n_c - 1 once, so every component gets n_per / n_c particles on average; in
        # integers (split so nothing overflows int32), so no rounding moves a particle
        k = jax.random.randint(k0, (n_rep, 1, 1), 0, n_c)   # the same components for every hypothesis
        j = jnp.arange(n_per)
        d = j * (n_c // n_per) + (j * (n_c % n_per) + k) // n_per
        d = jnp.broadcast_to(d.astype(jnp.int32), (n_rep, n_h, n_per))               # (R, H, N)

        def entries(a, at):  # each particle's component's concentrations at its entries: (R, H, N, u)
            if n_c == 1:     # one component (a conjugate posterior, the oracle): the same for all
                return jnp.broadcast_to(a[0][at][None, :, None, :], (n_rep, n_h, n_per, at.shape[-1]))
            return a[d[..., None], at[None, :, None, :]]

        state = tuple(entries(a, e) for a, e in zip(a_open, where)) + \
            tuple(entries(a, e) for a, e in zip(a_rows, row_where))
        carry = (d, prior[d, h_idx], jnp.zeros((n_rep, n_h), dtype), state)
        return carry, jnp.moveaxis(inc_closed, 1, 0), key

    def weigh(carry, i, ok_t, loc_t, inc_t, key):
        """One grasp's sample: each particle weighed by its predictive and its latent values drawn
        and counted; the estimate after it, the particles' effective number and which systems
        need resampling."""
        d, lw, log_z, state = carry
        kl, kr = jax.random.split(jax.random.fold_in(key, i))
        # each entry read at this sample's (H, L) local indices: concentration plus count
        seen = [jnp.take_along_axis(c, jnp.broadcast_to(lo[None, :, None, :], (n_rep, n_h, n_per, n_l)), axis=-1)
                for c, lo in zip(state, loc_t)]
        term = jnp.zeros if logs else jnp.ones
        term = term((n_rep, n_h, n_per, n_l), dtype)
        for num, den in zip(seen[:n_open], seen[n_open:]):
            # each particle's predictive of this sample's cell under each latent configuration
            term = term + (jnp.log(num) - jnp.log(den)) if logs else term * (num / den)
        scale = 0.0
        if logs:  # relative to the largest latent configuration's, so nothing underflows
            scale = jnp.max(term, -1)
            term = jnp.exp(term - jnp.where(jnp.isfinite(scale), scale, 0.0)[..., None])
        tot = term.sum(-1)                                                   # (R, H, N)
        one_c = inc_t.shape[0] == 1
        lw_new = lw + jnp.log(tot) + scale + (inc_t[0][None, :, None] if one_c else inc_t[d, h_idx])
        lw = jnp.where(ok_t, lw_new, lw)
        # each particle's latent values given its counts and the sample
        u = jax.random.uniform(kl, (n_rep, n_h, n_per, 1), dtype) * tot[..., None]
        lat = jnp.minimum(jnp.sum(jnp.cumsum(term, -1)[..., :-1] < u, -1), n_l - 1)   # (R, H, N)
        new = []
        for c, lo in zip(state, loc_t):
            which = lo[h_idx, lat]                                           # (R, H, N)
            new.append(c + (ok_t & (which[..., None] == jnp.arange(c.shape[-1]))).astype(c.dtype))
        # the estimate after this sample. The answers read only differences between a grasp's
        # systems at one sample, so the sums are kept small (float32 rounds relative to them):
        # each system's largest log weight moves into its log_z, and the grasp's largest estimate
        # is taken off every log_z (at valid samples only: a masked sample leaves every number as
        # it was, bit for bit)
        top = jnp.max(lw, -1, keepdims=True)
        safe = jnp.where(ok_t & jnp.isfinite(top), top, 0.0)
        lw = lw - safe
        log_z = log_z + safe[..., 0]
        w = jnp.exp(lw)
        sw = w.sum(-1, keepdims=True)
        level = jnp.log(sw / n_per)[..., 0]                                    # log mean weight
        alive = jnp.isfinite(top[..., 0])
        best = jnp.max(jnp.where(alive, log_z + level, -jnp.inf))
        shift = jnp.where(ok_t & jnp.isfinite(best), best, 0.0)
        log_z = log_z - shift
        est = jnp.where(alive, log_z + level, -jnp.inf)
        wn = w / jnp.where(sw > 0, sw, 1.0)
        ess = jnp.where(sw[..., 0] > 0, 1.0 / jnp.sum(wn * wn, -1), 0.0)
        flag = ok_t & (ess < n_per * below) & alive                           # (R, H)
        return (d, lw, log_z, tuple(new)), est, ess, shift, flag, wn, kr

    def resample(carry, est, flag, wn, kr):
        """One grasp's systems that degenerated, resampled (systematic, on the sample's key ``kr``)."""
        d, lw, log_z, state = carry
        idx = _systematic(wn, jax.random.uniform(kr, (n_rep, n_h, 1), dtype))
        idx = jnp.where(flag[..., None], idx, jnp.arange(n_per))
        d = jnp.take_along_axis(d, idx, -1)
        state = tuple(jnp.take_along_axis(c, idx[..., None], 2) for c in state)
        log_z = jnp.where(flag, est, log_z)
        lw = jnp.where(flag[..., None], 0.0, jnp.take_along_axis(lw, idx, -1))
        return d, lw, log_z, state

    def run(a_open, a_closed, prior, where, row_where, locs, row_locs, closed, ok, keys):
        # the samples run in one loop over the chunk's grasps, so a sample at which no system of
        # any grasp needs resampling skips its work (a branch per grasp would run both sides)
        carry, inc, keys = jax.vmap(start, in_axes=(None, None, 0, 0, 0, 0, 0, 0))(
            a_open, a_closed, prior, where, row_where, closed, ok, keys)
        t = ok.shape[1]

        def step(carry, x):
            i, ok_t, loc_t, inc_t = x
            carry, est, ess, shift, flag, wn, kr = jax.vmap(weigh, in_axes=(0, None, 0, 0, 0, 0))(
                carry, i, ok_t, loc_t, inc_t, keys)
            if below > 0:
                carry = jax.lax.cond(flag.any(), lambda c: jax.vmap(resample)(c, est, flag, wn, kr), lambda c: c, carry)
            return carry, (est, ess, shift)

        time_major = (jnp.arange(t), ok.T, tuple(jnp.moveaxis(x, 1, 0) for x in tuple(locs) + tuple(row_locs)),
                      jnp.moveaxis(inc, 1, 0))
        _, (est, ess, shift) = jax.lax.scan(step, carry, time_major)
        return jnp.moveaxis(est, 0, 1), jnp.moveaxis(ess, 0, 1), jnp.moveaxis(shift, 0, 1)

    if devices is None:
        return jax.jit(run)
    from jax.sharding import PartitionSpec

    from hbm import shard

    whole, split = PartitionSpec(), PartitionSpec("grasp")
    return jax.jit(shard.shard_map(run, devices, "grasp", (whole, whole) + (split,) * 8, split))
