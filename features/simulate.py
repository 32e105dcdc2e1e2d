"""Simulated demonstrations whose truth is known at every level.

1. :func:`simulate_levels` -- ancestral sampling from an ``hbm`` network with population tables
   and subject tables drawn around them (``theta_subject ~ Dirichlet(kappa * theta_population)``),
   straight to a level-code FeatureSet that also records the latent power level P.
2. :func:`render` -- raw sensor streams on top of those levels: tactile pressure whose index
   regions follow F1..F3 (and whose other regions follow the object and P), joint angles whose
   index joints follow X, a smooth hand path whose speed follows V, each stream at its own rate
   with noise, small clock offsets and camera dropouts; subjects differ in gain, tempo and noise.

Persistence: real signals are smooth, so with ``persistence=rho`` each sample's whole
sample-level configuration (P, F1..F3, X, V) is, with probability rho, a copy of the previous
sample's and otherwise a fresh draw given the trial's variables. Every sample's marginal is then
still exactly the table's; ``rho = 0`` gives independent samples, where the oracle is exact.

Simplification, stated: the hand path is one smooth closed 3-D loop per task (outbound reach,
lift, transport, lower for place or a slow arc for pour, return), traversed at the speed V
prescribes with minimum-jerk speed transitions -- the geometry is plausible, not a motion model.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import numpy as np

from features.data import Dataset, make_trial
from features.layouts import GloveLayout, TactileLayout, cyberglove_22, tekscan_grip

RATE = 30.0


def default_population(network=None) -> dict:
    """The demo's population tables for Eq. 1: plausible, fixed (no randomness), documented.

    * B, O | B and T | B, O uniform (the balanced design fixes them anyway);
    * S | B: success 0.55 strong/sudden, 0.35 light/sudden, 0.85 strong/sustained,
      0.70 light/sustained;
    * P | B, S, O, T: P(strong) 0.70, 0.30, 0.90, 0.10 by behaviour, pulled 30% towards 0.5
      on failure, +0.05 for the (heavier) mug and for pouring;
    * F1..F3 | P: light mostly low, strong mostly high (the distal region F1 most clearly);
    * X | O, T: the larger cube is held with more flexion, pouring flexes a little more;
    * V | S, O, T: P(fast) 0.35 on success and 0.65 on failure, 0.1 less when pouring.
    """
    from hbm.networks import eq1

    net = network or eq1()
    if set(net.names) != set(eq1().names):
        raise ValueError(f"default_population is defined for Eq. 1's variables, not {net.names}")
    b_states = net["B"].states
    out = {n: np.full(net.table_shape(n), 1.0 / net[n].card) for n in ("B", "O", "T")}
    succ = {"strong_sudden": 0.55, "light_sudden": 0.35, "strong_sustained": 0.85, "light_sustained": 0.70}
    strong = {"strong_sudden": 0.70, "light_sudden": 0.30, "strong_sustained": 0.90, "light_sustained": 0.10}
    s_tab = np.array([[1 - succ[b], succ[b]] for b in b_states])
    out["S"] = s_tab
    p = np.zeros(net.table_shape("P"))
    for i, b in enumerate(b_states):
        for s in range(2):
            for o, obj in enumerate(net["O"].states):
                for t, task in enumerate(net["T"].states):
                    q = strong[b] if s == 1 else 0.7 * strong[b] + 0.3 * 0.5
                    q += 0.05 * (obj == "mug") + 0.05 * ("pour" in task)
                    q = float(np.clip(q, 0.02, 0.98))
                    p[i, s, o, t] = (1 - q, q)
    out["P"] = p
    force = {"F1": ((0.70, 0.25, 0.05), (0.05, 0.25, 0.70)),
             "F2": ((0.60, 0.30, 0.10), (0.10, 0.35, 0.55)),
             "F3": ((0.55, 0.35, 0.10), (0.15, 0.35, 0.50))}
    for f, rows in force.items():
        out[f] = np.array(rows)
    x = np.zeros(net.table_shape("X"))
    for o, obj in enumerate(net["O"].states):
        for t, task in enumerate(net["T"].states):
            row = np.array((0.15, 0.45, 0.40)) if obj == "rubik_cube" else np.array((0.50, 0.35, 0.15))
            if "pour" in task:
                row = 0.8 * row + 0.2 * np.array((0.1, 0.4, 0.5))
            x[o, t] = row
    out["X"] = x
    v = np.zeros(net.table_shape("V"))
    for s in range(2):
        for o in range(net["O"].card):
            for t, task in enumerate(net["T"].states):
                fast = (0.35 if s == 1 else 0.65) - 0.1 * ("pour" in task)
                v[s, o, t] = (1 - fast, fast)
    out["V"] = v
    return {n: out[n] for n in net.names}


def subject_tables(network, population, key: jax.Array, subjects, kappa: float) -> dict:
    """Subject-level tables around ``population``: every row ~ Dirichlet(kappa * row).

    ``kappa = inf`` gives every subject the population tables.
    """
    out = {}
    keys = jax.random.split(key, len(subjects))
    for s, k in zip(subjects, keys):
        if np.isinf(kappa):
            out[s] = {n: np.asarray(population[n]) for n in network.names}
            continue
        ks = jax.random.split(k, len(network))
        tab = {}
        for kk, n in zip(ks, network.names):
            a = np.maximum(kappa * np.asarray(population[n], dtype=np.float64), 1e-3)
            g = jax.random.loggamma(kk, a)
            tab[n] = np.asarray(jax.nn.softmax(g, axis=-1), dtype=np.float32)
        out[s] = tab
    return out


def simulate_levels(network, population, key: jax.Array, subjects=("s1", "s2", "s3", "s4", "s5", "s6"),
                    repetitions: int = 3, n_samples: int = 90, kappa: float = 50.0,
                    persistence: float = 0.0):
    """Level codes of a balanced design: every subject x object x task x behaviour, repeated.

    Returns an ``xarray.Dataset`` (dims trial, time) with the sample-level codes (P included),
    ``mask`` (all True), per-trial codes ``B, S, O, T`` and coords ``subject, object, task,
    behaviour, success`` -- plus ``attrs`` naming kappa and persistence. The subject tables are
    in ``.attrs`` only by reference; get them with :func:`subject_tables` and the same key.
    """
    import xarray as xr

    from hbm.sample import ancestral

    if not 0.0 <= persistence < 1.0:
        raise ValueError(f"persistence must be in [0, 1), got {persistence}")
    k_sub, k_draw = jax.random.split(key)
    tables = subject_tables(network, population, k_sub, subjects, kappa)
    # balanced design over the trial-level variables of the grasp networks that exist here;
    # any other network gets ``repetitions`` plain ancestral trials per subject
    design = [v for v in ("B", "O", "T") if v in network and network.plate(v) == "trial"]
    cards = [network[v].card for v in design] + [repetitions]
    grid = np.array(np.meshgrid(*[np.arange(k) for k in cards], indexing="ij")).reshape(len(cards), -1)
    parts = []
    for s, k in zip(subjects, jax.random.split(k_draw, len(subjects))):
        k1, k2 = jax.random.split(k)
        d = ancestral(network, tables[s], k1, grid.shape[1], n_samples,
                      fixed={v: grid[j] for j, v in enumerate(design)})
        if persistence > 0:
            fresh = np.asarray(jax.random.uniform(k2, (grid.shape[1], n_samples))) >= persistence
            fresh[:, 0] = True
            src = np.maximum.accumulate(np.where(fresh, np.arange(n_samples), 0), axis=1)
            for n in network.in_plate("sample"):
                d[n] = np.take_along_axis(d[n], src, axis=1)
        d["subject"] = np.array([s] * grid.shape[1])
        parts.append(d)
    cat = {n: np.concatenate([p[n] for p in parts]) for n in parts[0]}
    n_trials = len(cat["subject"])
    label = lambda v, codes: np.array([network[v].states[c] for c in codes])  # noqa: E731
    ds = xr.Dataset(
        {**{n: (("trial", "time"), cat[n].astype(np.int8)) for n in network.in_plate("sample")},
         **{n: ("trial", cat[n].astype(np.int8)) for n in network.in_plate("trial")},
         "mask": (("trial", "time"), np.ones((n_trials, n_samples), bool))},
        coords={"trial": [f"{s}-{i:04d}" for i, s in enumerate(cat["subject"])],
                "subject": ("trial", cat["subject"]),
                **{coord: ("trial", label(v, cat[v])) for coord, v in
                   (("object", "O"), ("task", "T"), ("behaviour", "B")) if v in cat},
                **({"success": ("trial", cat["S"].astype(int))} if "S" in cat else {})},
        attrs={"kappa": float(kappa), "persistence": float(persistence), "rate_hz": RATE},
    )
    return ds


@dataclass(frozen=True)
class RenderConfig:
    """Physical constants of the rendering (defaults: plausible for a mug and a Rubik cube)."""

    pressure_kpa: tuple = (10.0, 50.0, 90.0)   # index-region mean pressure per force level
    flexion_deg: tuple = (15.0, 45.0, 75.0)    # index joint flexion per flexure level
    speed_ms: tuple = (0.08, 0.45)             # hand speed per velocity level
    tactile_hz: float = 100.0
    glove_hz: float = 90.0
    camera_hz: float = 30.0
    pressure_noise_kpa: float = 1.5
    flexion_noise_deg: float = 1.0
    position_noise_m: float = 0.0005
    max_clock_offset_s: float = 0.003
    dropout_rate: float = 0.02                 # per camera frame, starts a lost-tracking run
    subject_gain: float = 0.05                 # +- relative spread of pressure / flexion gain
    subject_tempo: float = 0.05                # +- relative spread of speed
    subject_noise: float = 0.3                 # +- relative spread of each subject's sensor noise


def _min_jerk(x):
    return 10 * x**3 - 15 * x**4 + 6 * x**5


def _smooth_steps(levels: np.ndarray, t: np.ndarray, values) -> np.ndarray:
    """Piecewise-constant signal ``values[levels[k]]`` on ``[k/30 - 1/60, k/30 + 1/60)``, sampled
    at times ``t``, with a minimum-jerk blend over the first 1/180 s after each boundary (from
    halfway to the new value). Known limitation: the blend is one-sided, so the signal still
    steps by half the level change at the boundary itself."""
    n = len(levels)
    v = np.asarray(values, dtype=np.float64)[levels]
    pos = t * RATE + 0.5
    k = np.clip(np.floor(pos).astype(int), 0, n - 1)
    frac = pos - np.floor(pos)
    prev = v[np.clip(k - 1, 0, n - 1)]
    cur = v[k]
    blend = 1.0 / 3.0  # of a sample period: 1/90 s
    w = np.where(frac < blend / 2, 0.5 + 0.5 * _min_jerk(np.clip(frac / (blend / 2), 0, 1)), 1.0)
    w = np.where(k == 0, 1.0, w)
    return prev * (1 - w) + cur * w


def render(levels, key_or_rng, config: RenderConfig = RenderConfig(), tactile_layout: TactileLayout | None = None,
           glove_layout: GloveLayout | None = None) -> Dataset:
    """Raw demonstrations for every trial of a :func:`simulate_levels` FeatureSet."""
    rng = key_or_rng if isinstance(key_or_rng, np.random.Generator) else np.random.default_rng(
        np.asarray(jax.random.key_data(key_or_rng)).ravel().tolist())
    tl = tactile_layout or tekscan_grip()
    gl = glove_layout or cyberglove_22()
    c = config
    subjects = sorted(set(levels["subject"].values.tolist()))
    gain = {s: 1 + rng.uniform(-c.subject_gain, c.subject_gain) for s in subjects}
    tempo = {s: 1 + rng.uniform(-c.subject_tempo, c.subject_tempo) for s in subjects}
    noise = {s: 1 + rng.uniform(-c.subject_noise, c.subject_noise) for s in subjects}
    cell_pattern = rng.uniform(0.8, 1.2, tl.n_cells)
    trials = []
    n = levels.sizes["time"]
    duration = (n - 0.5) / RATE
    force_regions = {var: tl.cells(region) for var, region in tl.force_variables}
    index_cols = gl.columns("index")
    for i in range(levels.sizes["trial"]):
        tr = levels.isel(trial=i)
        subj = str(tr["subject"].values)
        obj, task = str(tr["object"].values), str(tr["task"].values)
        g, tp, nz = gain[subj], tempo[subj], noise[subj]
        offs = rng.uniform(0, c.max_clock_offset_s, 3)
        # tactile
        tt = offs[0] + np.arange(0, duration, 1 / c.tactile_hz)
        p_codes = tr["P"].values.astype(int)
        tactile = np.zeros((len(tt), tl.n_cells))
        other = 5.0 + 20.0 * _smooth_steps(p_codes, tt, (0.0, 1.0))  # grip on other regions follows P
        heavy = 1.4 if obj == "mug" else 1.0
        tactile[:] = (other * heavy)[:, None]
        for var, cells in force_regions.items():
            sig = g * _smooth_steps(tr[var].values.astype(int), tt, c.pressure_kpa)
            tactile[:, cells] = sig[:, None]
        tactile = tactile * cell_pattern[None, :]
        for cells in force_regions.values():  # keep each region's mean on the level value
            tactile[:, cells] /= cell_pattern[cells].mean()
        tactile = np.maximum(tactile + rng.normal(0, nz * c.pressure_noise_kpa, tactile.shape), 0.0)
        # glove
        tg = offs[1] + np.arange(0, duration, 1 / c.glove_hz)
        size_flex = 35.0 if obj == "rubik_cube" else 25.0
        glove = np.full((len(tg), gl.n_joints), size_flex) + rng.normal(0, 3.0, gl.n_joints)[None, :]
        flex = g * _smooth_steps(tr["X"].values.astype(int), tg, c.flexion_deg)
        glove[:, index_cols] = flex[:, None] * np.array([0.9, 1.1, 1.0])[None, :]
        glove += rng.normal(0, nz * c.flexion_noise_deg, glove.shape)
        # hand path: arclength integrates the V-prescribed speed; a smooth loop per task
        tc = offs[2] + np.arange(0, duration, 1 / c.camera_hz)
        fine = np.arange(0, duration + 0.05, 1e-3)
        speed = tp * _smooth_steps(tr["V"].values.astype(int), fine, c.speed_ms)
        s = np.concatenate([[0.0], np.cumsum((speed[1:] + speed[:-1]) / 2 * 1e-3)])
        arc = np.interp(tc, fine, s)
        radius = 0.25 if task == "pickup_place" else 0.18
        phi = arc / radius
        tilt = 0.6 if task == "pickup_place" else 1.0
        pos = np.stack([0.4 + radius * np.cos(phi), radius * np.sin(phi) * np.cos(tilt),
                        0.1 + radius * np.sin(phi) * np.sin(tilt)], axis=1)
        pos = pos + rng.normal(0, nz * c.position_noise_m, pos.shape)
        lost = np.zeros(len(tc), bool)
        starts = np.flatnonzero(rng.random(len(tc)) < c.dropout_rate)
        for st in starts:
            lost[st:st + rng.integers(1, 4)] = True
        pos[lost] = np.nan
        trials.append(make_trial(
            str(tr["trial"].values), subj, obj, task,
            {"tactile": (tt, tactile), "glove": (tg, glove), "position": (tc, pos),
             "power": (tt, p_codes[np.clip(np.round(tt * RATE).astype(int), 0, n - 1)].astype(float))},
            str(tr["behaviour"].values), bool(tr["success"].values), tl, gl))
    return Dataset(tuple(trials), tl, gl)


def recovery(levels, features, names=("F1", "F2", "F3", "X", "V")) -> dict:
    """Fraction of valid feature samples whose extracted level equals the simulated one.

    Grid sample ``j`` of a rendered trial is compared with simulated sample
    ``round(t_j * 30)`` (the grid starts within the clock offset of time 0).
    """
    out = {}
    agree = {n: 0 for n in names}
    total = {n: 0 for n in names}
    for i in range(levels.sizes["trial"]):
        t = features["t"].values[i]
        ok_t = np.isfinite(t)
        k = np.round(t[ok_t] * RATE).astype(int)
        inside = k < levels.sizes["time"]
        for n in names:
            valid = features[f"mask_{n}"].values[i][ok_t] & inside
            truth = levels[n].values[i][np.clip(k, 0, levels.sizes["time"] - 1)]
            got = features[n].values[i][ok_t]
            agree[n] += int(np.sum((got == truth) & valid))
            total[n] += int(np.sum(valid))
    for n in names:
        out[n] = agree[n] / max(total[n], 1)
    out["all"] = sum(agree.values()) / max(sum(total.values()), 1)
    return out
