"""Simulated demonstrations whose truth is known at every level.

1. :func:`draw_levels` (any network, any balanced design; :func:`paper_levels` for the paper's)
   -- ancestral sampling from an ``hbm`` network with population tables and subject tables drawn
   around them (``theta_subject ~ Dirichlet(kappa * theta_population)``), straight to level
   codes that also record latent variables such as the power level P; the subject tables drawn
   come back with them.
2. :func:`render` -- raw sensor streams on top of those levels: tactile pressure whose index
   regions follow F1..F3 (and whose other regions follow the object and P), joint angles whose
   index joints follow X, a smooth hand path whose speed follows V, each stream at its own rate
   with noise, small clock offsets and camera dropouts; subjects differ in gain, tempo and noise.

For any study, :func:`simulate_study` draws levels from the study's own network and
:func:`render_study` renders raw streams of its rig that its feature spec reads back.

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
from typing import Mapping, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from features.data import Dataset, make_trial
from features.layouts import GloveLayout, TactileLayout, cyberglove_22, tekscan_grip
from features.rig import rig_from_layouts

RATE = 30.0


#: Smallest concentration of a subject's row, ``max(kappa * row, floor)``: a population entry of
#: zero still leaves the subject's row a proper Dirichlet.
CONCENTRATION_FLOOR = 1e-3


def default_population(network=None, persistence=0.0) -> dict:
    """The demo's population tables for Eq. 1: plausible, fixed (no randomness), documented.

    A dynamic network with Eq. 1's variables (``eq1_dynamic()``) gets the same rows lifted along
    its lag axes (:func:`hbm.tables.lift`) with ``persistence`` (a float or ``{variable: rho}``):
    the same marginal levels, lasting ``1 / (1 - rho)`` samples or more.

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
    if net.dynamic:
        from hbm.tables import lift

        return {n: np.asarray(t, np.float64) for n, t in
                lift(net, default_population(net.without_lags()), persistence).items()}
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


def subject_tables(network, population, key: jax.Array, subjects, kappa) -> dict:
    """Subject-level tables around ``population``: every row ~ Dirichlet(kappa * row).

    ``kappa``: one number, or per table and row (:func:`hbm.tables.row_concentrations`; a
    dynamic network's lasting rows: :func:`hbm.tables.lasting_concentrations`). A row at
    ``kappa = inf`` is the population's in every subject.
    """
    from hbm.tables import dirichlet_rows, row_concentrations

    conc = row_concentrations(network, kappa)
    out = {}
    keys = jax.random.split(key, len(subjects))
    for s, k in zip(subjects, keys):
        if all(np.isinf(c).all() for c in conc.values()):
            out[s] = {n: np.asarray(population[n]) for n in network.names}
            continue
        ks = jax.random.split(k, len(network))
        tab = {}
        for kk, n in zip(ks, network.names):
            pop = np.asarray(population[n], dtype=np.float64)
            same = np.isinf(conc[n])[..., None]
            a = np.maximum(np.where(same, 1.0, conc[n][..., None]) * pop, CONCENTRATION_FLOOR)
            tab[n] = np.where(same, pop, np.asarray(dirichlet_rows(kk, a), dtype=np.float64)).astype(np.float32)
        out[s] = tab
    return out


class SimulatedLevels(NamedTuple):
    """Level codes of simulated trials and the subject tables they were drawn from."""

    levels: object            # xarray.Dataset (see draw_levels)
    subject_tables: dict      # subject -> {name: table}


def draw_levels(network, population, key: jax.Array, subjects=("s1", "s2", "s3"), repetitions: int = 3,
                n_samples: int = 90, kappa=50.0, persistence: float = 0.0,
                design: Sequence[str] = (), labels: Mapping[str, str] | None = None,
                rate: float = RATE) -> SimulatedLevels:
    """Level codes of any network: per subject, every combination of the ``design`` variables
    (trial-level, clamped in a balanced grid) ``repetitions`` times, the rest drawn ancestrally
    from the subject's tables (each row ~ Dirichlet(kappa * population row); ``kappa`` one
    number or per table and row, as :func:`subject_tables`).

    Returns the codes as an ``xarray.Dataset`` (dims trial, time): every variable (trial-level
    ones along ``trial``), ``mask`` (all True), coords ``subject``, ``repetition`` and, for each
    ``labels`` entry ``variable -> column``, a string coord ``column`` with the state labels;
    attrs ``kappa`` (NaN where it is per row), ``persistence``, ``rate_hz`` -- and the subject
    tables drawn.
    """
    import xarray as xr

    from hbm.sample import ancestral

    if not 0.0 <= persistence < 1.0:
        raise ValueError(f"persistence must be in [0, 1), got {persistence}")
    from hbm.tables import row_concentrations

    if not isinstance(kappa, Mapping) and not kappa > 0:
        raise ValueError(f"kappa must be > 0 (or inf), got {kappa}")
    row_concentrations(network, kappa)  # every table's, before any work
    if repetitions < 1 or n_samples < 1 or len(subjects) < 1:
        raise ValueError(f"need >= 1 subject, repetition and sample, got {len(subjects)}, {repetitions}, {n_samples}")
    for v in design:
        if v not in network or network.plate(v) != "trial":
            raise ValueError(f"design: {v!r} is not a trial-level variable of network {network.name!r}")
    k_sub, k_draw = jax.random.split(key)
    tables = subject_tables(network, population, k_sub, subjects, kappa)
    cards = [network[v].card for v in design] + [repetitions]
    grid = np.array(np.meshgrid(*[np.arange(k) for k in cards], indexing="ij")).reshape(len(cards), -1)
    parts = []
    for s, k in zip(subjects, jax.random.split(k_draw, len(subjects))):
        k1, k2 = jax.random.split(k)
        d = ancestral(network, tables[s], k1, grid.shape[1], n_samples,
                      fixed={v: grid[j] for j, v in enumerate(design)})
        if persistence > 0:
            fresh = np.asarray(jax.random.uniform(k2, (grid.shape[1], n_samples), jnp.float32)) >= persistence
            fresh[:, 0] = True
            src = np.maximum.accumulate(np.where(fresh, np.arange(n_samples), 0), axis=1)
            for n in network.in_plate("sample"):
                d[n] = np.take_along_axis(d[n], src, axis=1)
        d["subject"] = np.array([s] * grid.shape[1])
        d["repetition"] = grid[-1] + 1
        parts.append(d)
    cat = {n: np.concatenate([p[n] for p in parts]) for n in parts[0]}
    n_trials = len(cat["subject"])
    coords = {"trial": [f"{s}-{i:04d}" for i, s in enumerate(cat["subject"])], "subject": ("trial", cat["subject"]),
              "label_repetition": ("trial", cat["repetition"].astype(str))}
    for v, col in (labels or {}).items():
        coords[f"label_{col}"] = ("trial", np.array([network[v].states[c] for c in cat[v]]))
    ds = xr.Dataset(
        {**{n: (("trial", "time"), cat[n].astype(np.int8)) for n in network.in_plate("sample")},
         **{n: ("trial", cat[n].astype(np.int8)) for n in network.in_plate("trial")},
         "mask": (("trial", "time"), np.ones((n_trials, n_samples), bool))},
        coords=coords, attrs={"kappa": float(kappa) if not isinstance(kappa, Mapping) else float("nan"),
                              "persistence": float(persistence), "rate_hz": float(rate)})
    return SimulatedLevels(ds, tables)


def paper_levels(network, population, key: jax.Array, subjects=("s1", "s2", "s3", "s4", "s5", "s6"),
                 repetitions: int = 3, n_samples: int = 90, kappa: float = 50.0,
                 persistence: float = 0.0) -> SimulatedLevels:
    """The paper's design with :func:`draw_levels`: every subject x object x task x behaviour,
    repeated, with coords ``object, task, behaviour, success`` (success as int codes, as
    :func:`render` reads them) -- and the subject tables drawn."""
    paper_labels = {"B": "behaviour", "O": "object", "T": "task"}
    design = [v for v in paper_labels if v in network and network.plate(v) == "trial"]
    sim = draw_levels(network, population, key, subjects, repetitions, n_samples, kappa, persistence, design,
                      {v: c for v, c in paper_labels.items() if v in design})
    ds = sim.levels.drop_vars("label_repetition").rename({f"label_{c}": c for v, c in paper_labels.items()
                                                          if v in design})
    if "S" in ds:
        ds = ds.assign_coords(success=("trial", ds["S"].values.astype(int)))
    return SimulatedLevels(ds, sim.subject_tables)


def simulate_levels(network, population, key: jax.Array, subjects=("s1", "s2", "s3", "s4", "s5", "s6"),
                    repetitions: int = 3, n_samples: int = 90, kappa: float = 50.0,
                    persistence: float = 0.0):
    """The level codes of :func:`paper_levels` (which also returns the subject tables)."""
    return paper_levels(network, population, key, subjects, repetitions, n_samples, kappa, persistence).levels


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
    return Dataset(tuple(trials), rig_from_layouts(tl, gl))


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


# ------------------------------------------------------------------------------------------------
# Any study: raw streams of its rig that its own feature spec turns back into the levels


@dataclass(frozen=True)
class StudyRender:
    """Settings of :func:`render_study`.

    Attributes:
        noise: sensor noise, as a fraction of one level's width.
        subject_gain: +- relative spread of each subject's gain.
        offset_s: largest clock offset of a stream (s); 0 keeps the streams on the grid.
        rates: stream -> native rate (Hz); default the study's grid rate.
    """

    noise: float = 0.04
    subject_gain: float = 0.03
    offset_s: float = 0.0
    rates: Mapping[str, float] = None


def _level_values(sensor, levels: int) -> np.ndarray:
    lo = sensor.min_value if sensor.min_value is not None else 0.0
    hi = sensor.max_value if sensor.max_value is not None else lo + 1.0
    return lo + (np.arange(levels) + 0.5) * (hi - lo) / levels, (hi - lo) / levels


def render_study(levels, study, rng: np.random.Generator, settings: StudyRender = StudyRender()):
    """Raw streams of ``study.rig`` for every trial of ``levels`` (:func:`draw_levels`) such
    that the study's features read the simulated levels back: every channel a feature reduces
    (mean, max, min, channel, norm) sits at its level's centre of the sensor's range (or of
    [0, 1]) plus noise; a ``speed`` feature gets a straight 3-D path at its level's speed; a
    label feature's channel carries the codes; channels no feature reads are noise around the
    middle of the range. Trial labels are the ``levels`` coords ``label_<column>``.

    Raises:
        ValueError: two features write the same channel.
    """
    from features.data import build_trial

    rig, spec = study.rig, study.features
    rate = spec.rate
    n = levels.sizes["time"]
    subjects = sorted(set(levels["subject"].values.tolist()))
    gain = {s: 1 + rng.uniform(-settings.subject_gain, settings.subject_gain) for s in subjects}
    owner = {}
    for f in spec.features:
        for c in rig[f.source].select(f.channels):
            if (f.source, c) in owner:
                raise ValueError(f"render_study: channel {rig[f.source].channels[c]!r} of {f.source!r} is read by "
                                 f"features {owner[(f.source, c)]!r} and {f.name!r}; the renderer cannot serve both")
            owner[(f.source, c)] = f.name
    label_cols = [c for c in levels.coords if c.startswith("label_")]
    rates = dict(settings.rates or {})
    trials = []
    for i in range(levels.sizes["trial"]):
        subj = str(levels["subject"].values[i])
        streams = {}
        for sensor in rig.sensors:
            feats = [f for f in spec.features if f.source == sensor.name]
            if not feats and not sensor.required:
                continue
            r = float(rates.get(sensor.name, rate))
            t = rng.uniform(0, settings.offset_s) + np.arange(int(np.floor((n - 1) * r / rate)) + 1) / r
            k = np.clip(np.floor(t * rate + 1e-9).astype(int), 0, n - 1)
            centre, width = _level_values(sensor, 2)
            v = np.full((len(t), sensor.n_channels), (centre[0] + centre[1]) / 2)
            v += rng.normal(0, settings.noise * width, v.shape)
            for f in feats:
                cols = sensor.select(f.channels)
                codes = levels[f.name].values[i][k].astype(int)
                if f.label:
                    v[:, cols] = codes[:, None]
                    continue
                centre, width = _level_values(sensor, f.discretise.levels)
                if f.reduction == "speed":
                    speed = gain[subj] * centre[codes]
                    x = np.concatenate([[0.0], np.cumsum(speed[:-1] / r)])
                    v[:, cols] = np.stack([x, 0 * x, 0 * x], 1) + rng.normal(0, 1e-4 * width, (len(t), 3))
                    continue
                level = gain[subj] * centre[codes]
                if f.reduction == "norm":
                    level = level / np.sqrt(len(cols))
                v[:, cols] = level[:, None] + rng.normal(0, settings.noise * width, (len(t), len(cols)))
            if sensor.min_value is not None:
                v = np.maximum(v, sensor.min_value)
            if sensor.max_value is not None:
                v = np.minimum(v, sensor.max_value)
            streams[sensor.name] = (t, v)
        labels = {c[len("label_"):]: str(levels[c].values[i]) for c in label_cols}
        trials.append(build_trial(str(levels["trial"].values[i]), subj, streams, labels, rig))
    from features.data import Dataset

    return Dataset(tuple(trials), rig)


class StudySimulation(NamedTuple):
    levels: object
    dataset: object
    population: dict
    subject_tables: dict


def simulate_study(study, key: jax.Array, subjects: int = 3, repetitions: int = 3, n_samples: int = 120,
                   kappa: float = 50.0, concentration: float = 2.0, population: Mapping | None = None,
                   persistence: float = 0.0, render: StudyRender = StudyRender()) -> StudySimulation:
    """Simulated recordings of any study: population tables (given, or drawn with
    :func:`hbm.tables.random` at ``concentration``), subject tables around them, level codes of
    a balanced design over the study's labelled trial-level root variables (whose tables are
    then uniform, as the design makes them), and raw streams of its rig (:func:`render_study`).
    The truth (population and subject tables) comes back with them.

    ``persistence`` (rho in [0, 1)): of a static network, each sample repeats the previous one's
    levels with probability rho (:func:`draw_levels`); of a dynamic network, the variables with
    their own lag keep their level with probability rho more (:func:`hbm.tables.lift`), so the
    network's own tables are the truth."""
    from hbm import tables as _tables

    net = study.network
    k_pop, k_lev, k_render = jax.random.split(key, 3)
    if population is None and net.dynamic:  # the static rows drawn, then made to last (tables.lift)
        static = net.without_lags()
        population = _tables.lift(net, _tables.random(static, k_pop, concentration=concentration), persistence)
    pop = population or {n: np.asarray(t, np.float64) for n, t in
                         _tables.random(net, k_pop, concentration=concentration).items()}
    labelled = {lab.variable: lab.column for lab in study.labels}
    design = [v for v in net.in_plate("trial") if v in labelled and not net.parents(v)]
    # the balanced design fixes these: their tables are uniform (as the data are)
    pop = {n: (np.full(net.table_shape(n), 1.0 / net[n].card) if n in design else np.asarray(pop[n], np.float64))
           for n in net.names}
    names = tuple(f"s{i + 1}" for i in range(subjects))
    # a dynamic network's persistence is in its tables; a static one's levels are copied forward
    sim = draw_levels(net, pop, k_lev, names, repetitions, n_samples, kappa, 0.0 if net.dynamic else persistence,
                      design, labelled, study.features.rate)
    rng = np.random.default_rng(np.asarray(jax.random.key_data(k_render)).ravel().tolist())
    return StudySimulation(sim.levels, render_study(sim.levels, study, rng, render), pop, sim.subject_tables)
