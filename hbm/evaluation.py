"""Leave-one-subject-out evaluation: learn from all subjects but one, classify the one.

The package's main job (``grasp-hbm demo``) is :func:`simulate` followed by :func:`loso` and
:func:`metrics`:

1. raw sensor streams are simulated from known population and subject tables;
2. continuous features are computed once per trial; then, for every held-out subject, the
   discretiser is fitted on the *other* subjects only and applied to everyone;
3. every named prior learns the tables from the training subjects (conjugate posteriors, and
   hierarchical NUTS for all folds in one run, :func:`hbm.fit.mcmc_folds`);
4. every held-out grasp is classified sample by sample under both query semantics, with the
   table uncertainty integrated out (:func:`hbm.infer.predictive`);
5. the answers are scored against the truth and read against two references: the exact
   posterior under the simulator's true *population* tables (``oracle``: the best a learner can
   know about a subject it has never seen) and under each subject's *own* true tables
   (``own_tables``: an upper bound no learner can reach from other subjects).

Randomness comes from one ``jax.random`` key; equal keys give equal results.
"""

from __future__ import annotations

import sys
import dataclasses
from dataclasses import dataclass, field
from typing import Callable, Mapping, Sequence

import jax
import numpy as np

from hbm import infer, metrics as _metrics
from hbm.fit import PRIORS, table_draws
from hbm.networks import Network, eq1
from hbm.outputs import safe_name

SEMANTICS = ("paper", "trial")
#: The two grasps of the paper's Fig. 5: (name, behaviour, object, task, success).
EXAMPLES = (("strong_sustained_mug_pour_success", "strong_sustained", "mug", "pickup_pour", 1),
            ("light_sudden_cube_place_failure", "light_sudden", "rubik_cube", "pickup_place", 0))
FEATURES = ("F1", "F2", "F3", "X", "V")


def _say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


@dataclass
class Simulation:
    """Simulated demonstrations and the truth behind them."""

    network: Network
    levels: object          # xarray.Dataset of level codes (features.simulate.simulate_levels)
    dataset: object         # features.data.Dataset of raw streams
    population: dict        # true population tables
    subject_tables: dict    # subject -> true tables
    settings: dict


def simulate(key: jax.Array, subjects: int = 6, repetitions: int = 3, n_samples: int = 90, kappa: float = 50.0,
             persistence: float = 0.0, network: Network | None = None, population: Mapping | None = None) -> Simulation:
    """Raw demonstrations of a balanced design (every subject x object x task x behaviour x
    ``repetitions``) from :func:`features.simulate.default_population` or given tables."""
    from features import simulate as sim

    net = network or eq1()
    pop = {n: np.asarray(t, np.float32) for n, t in (population or sim.default_population(net)).items()}
    names = tuple(f"s{i + 1}" for i in range(subjects))
    k_levels, k_render = jax.random.split(key)
    levels, own = sim.paper_levels(net, pop, k_levels, subjects=names, repetitions=repetitions,
                                   n_samples=n_samples, kappa=kappa, persistence=persistence)
    dataset = sim.render(levels, k_render)
    settings = {"subjects": subjects, "repetitions": repetitions, "n_samples": n_samples, "kappa": kappa,
                "persistence": persistence, "trials": int(levels.sizes["trial"])}
    return Simulation(net, levels, dataset, pop, own, settings)


def continuous_features(dataset, rate: float = 30.0) -> list:
    """:class:`features.extract.Continuous` of every trial (computed once, discretised per fold)."""
    from features import spec

    return spec.continuous(dataset, spec.paper_features(rate))


def success_codes(fs, states=("failure", "success")) -> np.ndarray:
    """Codes of the ``success`` label of a FeatureSet (-1 where unknown): labels are the state
    names of S (or true/false/1/0); files of the first version stored integers."""
    vals = np.asarray(fs["success"].values)
    if vals.dtype.kind in "iub":
        return vals.astype(int)
    alias = {"true": "success", "1": "success", "false": "failure", "0": "failure"}
    out = []
    for v in vals:
        v = alias.get(str(v).lower(), str(v))
        out.append(states.index(v) if v in states else -1)
    return np.array(out, int)


def labelled_data(network: Network, fs) -> tuple[dict, np.ndarray]:
    """Training codes and sample mask from a FeatureSet with labels (behaviour, success, P).

    Raises:
        ValueError: a trial without a behaviour or success label, or a FeatureSet without the
            power level ``P`` (naming the trial).
    """
    from features.extract import evidence

    ids = [str(x) for x in fs["trial"].values]
    beh = [str(x) for x in fs["behaviour"].values]
    suc = success_codes(fs, network["S"].states)
    for i, (b, s) in enumerate(zip(beh, suc)):
        if b not in network["B"].states:
            raise ValueError(f"trial {ids[i]!r}: behaviour {b!r} is not one of {network['B'].states}")
        if s < 0:
            raise ValueError(f"trial {ids[i]!r}: success is unknown; training trials need it")
    if "P" not in fs or not np.asarray(fs["mask_P"].values).any():
        raise ValueError("the features have no power level P (no 'power' stream in the raw data); "
                         "training needs it labelled")
    data = evidence(fs, FEATURES, network["O"].states, network["T"].states)
    data["P"] = np.asarray(fs["P"].values, np.int32)
    data["B"] = np.array([network["B"].states.index(b) for b in beh], np.int32)
    data["S"] = suc.astype(np.int32)
    mask = np.asarray(fs["mask"].values) & np.asarray(fs["mask_P"].values)
    return data, mask


def held_out_evidence(network: Network, fs) -> tuple[dict, np.ndarray]:
    from features.extract import evidence

    return evidence(fs, FEATURES, network["O"].states, network["T"].states), np.asarray(fs["mask"].values)


@dataclass
class LosoResult:
    """Held-out answers of every prior under both semantics, and the references.

    ``probs[(prior, semantics)]``, ``oracle`` and ``own_tables`` are ``(trials, time, |B|, |S|)``
    joint answers after each sample; ``times`` is ``(trials, time)`` seconds; ``bands`` holds,
    for the two example grasps of Fig. 5, the 90% interval of each draw's answer over the
    weighted table draws: ``bands[example][(prior, semantics)] = {"B": (lo, hi), "S": (lo, hi)}``
    with ``lo, hi`` of shape ``(time, states)``.
    """

    network: Network
    priors: tuple
    trial_ids: list
    subjects: np.ndarray
    truth_b: np.ndarray
    truth_s: np.ndarray
    times: np.ndarray
    probs: dict
    oracle: np.ndarray | None
    own_tables: np.ndarray | None
    ess: dict
    bands: dict
    examples: dict
    diagnostics: dict
    full_fits: dict
    timings: dict
    settings: dict = field(default_factory=dict)
    oracle_new_subject: np.ndarray | None = None     # the exact new-subject predictive (true mu, kappa)
    mc_se: dict = field(default_factory=dict)         # Monte Carlo se of probs and of the references

    @property
    def population_plugin(self) -> np.ndarray | None:
        """The answers with the true population tables plugged in (``oracle`` before 2026-12)."""
        return self.oracle


def paper_study(network: Network | None = None, priors: Sequence[str] = PRIORS, n_draws: int = 400,
                new_subject_draws: int = 4000, method: str = "range", mcmc: Mapping | None = None):
    """The paper's study file (``hbm/studies/paper.toml``) with these settings: its network
    replaced by ``network`` (Eq. 1 or a variant over the same variables), the force and flexure
    discretiser ``method``, and the inference settings."""
    from features.spec import with_method
    from hbm import study as hs

    mc = {"num_warmup": 300, "num_samples": 250, "num_chains": 4, **dict(mcmc or {})}
    base = hs.paper()
    return dataclasses.replace(base, network=network or base.network, priors=tuple(priors),
                               features=with_method(base.features, method),
                               inference={**dict(base.inference), "n_draws": n_draws,
                                          "new_subject_draws": new_subject_draws, **mc})


def loso(network: Network, items: Sequence, key: jax.Array, priors: Sequence[str] = PRIORS,
         population: Mapping | None = None, subject_tables: Mapping | None = None, n_draws: int = 400,
         new_subject_draws: int = 4000,
         method: str = "range", mcmc: Mapping | None = None, progress: bool = True,
         say: Callable[[str], None] = _say, kappa: float | None = None, oracle_draws: int = 4000) -> LosoResult:
    """Leave-one-subject-out classification of every trial, for each prior: the paper's study
    (:func:`paper_study`) through :func:`hbm.pipeline.run`, with the fits on all subjects, the
    Fig. 5 bands of the example grasps and the references, as a :class:`LosoResult`.

    Args:
        items: :class:`features.extract.Continuous` per trial (:func:`continuous_features`).
        key: PRNG key of everything random here (MCMC, table draws).
        priors: names from :data:`hbm.fit.PRIORS`.
        population, subject_tables: the true tables, when known (simulation): they give the
            ``oracle`` and ``own_tables`` references.
        n_draws: posterior table draws per answer for the pooled priors
            (:func:`hbm.infer.predictive`).
        new_subject_draws: a new subject's table draws per answer for the hierarchical prior:
            more, because they come from the subject-level prior and a grasp's own samples
            narrow them down (the importance weights are reported as ``ess``).
        method: discretiser method (``"range"`` or ``"quantile"``), fitted per fold on the
            training subjects only.
        mcmc: NUTS settings of the hierarchical prior (``num_warmup``, ``num_samples``,
            ``num_chains``).
    """
    from features.data import Dataset
    from features.rig import paper_rig
    from hbm import pipeline
    from hbm import priors as _priors

    priors = tuple(priors)
    for p in priors:
        if p != "hierarchical":
            _priors.get(p)  # unknown names fail here, before any work
    if not items:
        raise ValueError("loso needs trials")
    subjects = sorted({c.resampled.trial.subject for c in items})
    if len(subjects) < 2:
        raise ValueError(f"leave-one-subject-out needs at least 2 subjects, got {subjects}")
    study = paper_study(network, priors, n_draws, new_subject_draws, method, mcmc)
    study = dataclasses.replace(study, inference={**dict(study.inference), "oracle_draws": int(oracle_draws)})
    dataset = Dataset(tuple(c.resampled.trial for c in items), paper_rig())
    # Fig. 5: the bands of the example grasps, from the same draws as the answers
    fs_trials = [c.resampled.trial for c in items]
    examples = _examples_of(fs_trials)
    bands = {name: {} for name in examples}

    def on_fold(fold, prior, draws, ev, mask, test):
        rows = {name: int(np.flatnonzero(test == j)[0]) for name, j in examples.items() if j in test}
        for name, b in _example_bands(network, draws, ev, mask, rows).items():
            bands[name].update({(prior, sem): v for sem, v in b.items()})

    truth = None if population is None else {"population": population, "subjects": subject_tables, "kappa": kappa}
    r = pipeline.run(study, dataset, key, priors=priors, truth=truth, items=items, full_fit=True, on_fold=on_fold,
                     progress=progress, say=say)
    settings = {"n_draws": n_draws, "new_subject_draws": new_subject_draws, "method": method,
                "mcmc": {k: study.setting(k) for k in ("num_warmup", "num_samples", "num_chains")}}
    mc_se = dict(r.mc_se)
    mc_se.update({(name, "reference"): a for name, a in r.reference_se.items()})
    return LosoResult(network, priors, r.trial_ids, r.subjects, r.truth["B"], r.truth["S"], r.times, r.probs,
                      r.references.get("population_plugin"), r.references.get("own_tables"), r.ess, bands, examples,
                      r.diagnostics, r.fits, r.timings, settings, r.references.get("oracle_new_subject"), mc_se)


def _examples_of(trials) -> dict:
    """Indices of the first trial matching each of :data:`EXAMPLES`."""
    out = {}
    for name, b, o, t, s in EXAMPLES:
        for j, tr in enumerate(trials):
            if (tr.behaviour, tr.object, tr.task, tr.success) == (b, o, t, bool(s)):
                out[name] = j
                break
    return out


def _find_examples(fs, truth_s) -> dict:
    beh = np.array([str(x) for x in fs["behaviour"].values])
    obj = np.array([str(x) for x in fs["object"].values])
    task = np.array([str(x) for x in fs["task"].values])
    out = {}
    for name, b, o, t, s in EXAMPLES:
        hit = np.flatnonzero((beh == b) & (obj == o) & (task == t) & (truth_s == s))
        if hit.size:
            out[name] = int(hit[0])
    return out


def _example_bands(network, draws, ev, mask, rows: Mapping[str, int]) -> dict:
    """``{example: {semantics: {"B": (lo, hi), "S": (lo, hi)}}}`` for the given rows of ``ev``."""
    out = {}
    for name, r in rows.items():
        ones = infer.predictive(network, draws, {k: v[r:r + 1] for k, v in ev.items()}, ("B", "S"),
                                semantics=SEMANTICS, mask=mask[r:r + 1], keep_draws=True)
        out[name] = {sem: {"B": infer.weighted_interval(one.draws[:, 0].sum(-1), one.weights[:, 0]),
                           "S": infer.weighted_interval(one.draws[:, 0].sum(-2), one.weights[:, 0])}
                     for sem, one in ones.items()}
    return out


def classify(network: Network, posterior, fs, key: jax.Array, n_draws: int = 400, prior: str | None = None,
             subjects: Sequence[str] | None = None) -> LosoResult:
    """Answers of one fitted posterior for the trials of a FeatureSet (optionally only some
    subjects'), as a one-prior :class:`LosoResult`; a hierarchical posterior answers with a
    new subject's tables. Scores need the labels (behaviour, success) of the trials."""
    from hbm.learn import DirichletPosterior

    if subjects is not None:
        known = sorted(set(str(x) for x in fs["subject"].values))
        missing = [s for s in subjects if s not in known]
        if missing:
            raise ValueError(f"subject(s) {missing} not in the features; they have {known}")
        fs = fs.isel(trial=np.flatnonzero(np.isin(fs["subject"].values.astype(str), list(subjects))))
    name = prior or (posterior.prior if isinstance(posterior, DirichletPosterior) else
                     ("hierarchical" if posterior.hierarchical else posterior.prior)) or "posterior"
    from hbm import collapsed
    from hbm.pipeline import answers

    ev, mask = held_out_evidence(network, fs)
    dist = collapsed.from_posterior(posterior)
    if dist is None:
        dist = table_draws(posterior, key, n_draws)
    preds, draws = answers(network, dist, ev, ("B", "S"), SEMANTICS, mask, key, n_draws, want_draws=True)
    beh = [str(x) for x in fs["behaviour"].values]
    truth_b = np.array([network["B"].states.index(b) if b in network["B"].states else -1 for b in beh])
    truth_s = success_codes(fs, network["S"].states)
    examples = _find_examples(fs, truth_s)
    bands = {e: {(name, sem): v for sem, v in b.items()}
             for e, b in _example_bands(network, draws, ev, mask, examples).items()}
    return LosoResult(network, (name,), [str(t) for t in fs["trial"].values],
                      np.asarray(fs["subject"].values).astype(str), truth_b, truth_s, np.asarray(fs["t"].values),
                      {(name, sem): p.mean for sem, p in preds.items()}, None, None,
                      {name: preds["trial"].ess[:, -1]}, bands, examples, {}, {name: posterior}, {},
                      {"n_draws": n_draws})


def save_truth(population: Mapping, subject_tables: Mapping, path, settings: Mapping | None = None) -> None:
    """The simulator's true tables as JSON (nested lists)."""
    import json
    from pathlib import Path

    Path(path).write_text(json.dumps({
        "kind": "grasp-hbm-truth",
        "population": {n: np.asarray(t).tolist() for n, t in population.items()},
        "subjects": {s: {n: np.asarray(t).tolist() for n, t in tabs.items()} for s, tabs in subject_tables.items()},
        "settings": dict(settings or {})}))


def load_truth(path) -> dict:
    """``{"population": {name: array}, "subjects": {subject: {name: array}}, "settings": ...}``."""
    import json
    from pathlib import Path

    try:
        d = json.loads(Path(path).read_text(encoding="utf-8-sig"))
        out = {"population": {n: _table(path, "population", n, t) for n, t in d["population"].items()},
               "subjects": {s: {n: _table(path, f"subject {s!r}", n, t) for n, t in tabs.items()}
                            for s, tabs in d["subjects"].items()},
               "settings": d.get("settings", {})}
        kappa = out["settings"].get("kappa") if isinstance(out["settings"], dict) else None
        out["kappa"] = None if kappa is None else float(kappa)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError, AttributeError, ValueError) as e:
        if isinstance(e, ValueError) and str(e).startswith(str(path)):
            raise
        raise ValueError(f"{path}: not a truth file ({type(e).__name__}: {e})") from None
    if out["kappa"] is not None and not (np.isfinite(out["kappa"]) and out["kappa"] > 0):
        out["kappa"] = None  # subjects identical to the population (kappa = inf): no new-subject oracle
    if d.get("kind", "grasp-hbm-truth") != "grasp-hbm-truth":
        raise ValueError(f"{path}: not a truth file (kind {d.get('kind')!r})")
    return out


def _table(path, part: str, name: str, rows) -> np.ndarray:
    """A conditional table read from a file: finite, non-negative, every row summing to 1."""
    try:
        t = np.asarray(rows, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{path}: {part} table {name!r} is not a nested list of numbers") from None
    if t.ndim < 1 or t.shape[-1] < 1:
        raise ValueError(f"{path}: {part} table {name!r} has shape {t.shape}, not (parents..., states)")
    bad = ~np.isfinite(t) | (t < 0)
    if bad.any():
        raise ValueError(f"{path}: {part} table {name!r}, entry {tuple(int(i) for i in np.argwhere(bad)[0])}: "
                         f"{t[tuple(np.argwhere(bad)[0])]!r} is not a probability")
    sums = t.sum(-1)
    off = np.abs(sums - 1) > 1e-4
    if off.any():
        row = tuple(int(i) for i in np.argwhere(off)[0])
        raise ValueError(f"{path}: {part} table {name!r}, row {row} sums to {float(sums[row]):.6g}, not 1")
    return t


def save_result(result: LosoResult, directory) -> list:
    """Write ``predictions.nc`` (answers, references, truth, Fig. 5 bands), ``posteriors/<prior>.nc``
    (the fits on all subjects) and ``truth.json`` (true tables, when known) into ``directory``
    (which must exist). Returns the paths written."""
    import json
    from pathlib import Path

    import xarray as xr

    from hbm.networks import to_spec

    d = Path(directory)
    r = result
    net = r.network
    bs = ("trial", "time", "B", "S")
    coords = {"prior": list(r.priors), "semantics": list(SEMANTICS), "trial": r.trial_ids,
              "B": list(net["B"].states), "S": list(net["S"].states), "subject": ("trial", r.subjects.astype(str))}
    probs = np.stack([np.stack([r.probs[(p, sem)] for sem in SEMANTICS]) for p in r.priors])
    ds = xr.Dataset({"probs": (("prior", "semantics") + bs, probs),
                     "times": (("trial", "time"), r.times), "truth_B": ("trial", r.truth_b.astype(np.int8)),
                     "truth_S": ("trial", r.truth_s.astype(np.int8)),
                     "ess": (("prior", "trial"), np.stack([r.ess[p] for p in r.priors]))}, coords=coords)
    for name, arr in (("population_plugin", r.oracle), ("oracle_new_subject", r.oracle_new_subject),
                      ("own_tables", r.own_tables)):
        if arr is not None:
            ds[name] = (bs, arr)
    for (name, sem), se in r.mc_se.items():
        if sem == "reference":
            ds[f"mc_se_{name}"] = (bs, se)
    if all((p, sem) in r.mc_se for p in r.priors for sem in SEMANTICS):
        ds["probs_mc_se"] = (("prior", "semantics") + bs,
                             np.stack([np.stack([r.mc_se[(p, sem)] for sem in SEMANTICS]) for p in r.priors]))
    examples = [e for e in r.examples if r.bands.get(e)]
    if examples:
        ds = ds.assign_coords(example=examples)
        ds["example_trial"] = ("example", np.array([r.examples[e] for e in examples], np.int32))
        for var, k in (("B", net["B"].card), ("S", net["S"].card)):
            for side, j in (("lower", 0), ("upper", 1)):
                a = np.full((len(examples), len(r.priors), len(SEMANTICS), len(r.times[0]), k), np.nan)
                for ie, e in enumerate(examples):
                    for ip, p in enumerate(r.priors):
                        for isem, sem in enumerate(SEMANTICS):
                            if (p, sem) in r.bands[e]:
                                a[ie, ip, isem] = r.bands[e][(p, sem)][var][j]
                ds[f"band_{side}_{var}"] = (("example", "prior", "semantics", "time", var), a)
    for p in r.full_fits:
        safe_name(p, "prior")
    ds.attrs.update({"kind": "grasp-hbm-paper-predictions",
                     "hbm_network": json.dumps(to_spec(net)), "hbm_network_name": net.name,
                     "settings": json.dumps(r.settings), "timings": json.dumps(r.timings),
                     "diagnostics": json.dumps(r.diagnostics)})
    paths = [d / "predictions.nc"]
    ds.to_netcdf(paths[0], engine="h5netcdf")
    (d / "posteriors").mkdir(exist_ok=True)
    for p, post in r.full_fits.items():
        path = d / "posteriors" / f"{p}.nc"
        post.save(path)
        paths.append(path)
    return paths


def check_answers(probs, what: str, time_axis: int = -2, n_event: int = 1, tol: float = 1e-3) -> None:
    """Stored answers are probabilities: in [0, 1] and each distribution (the last ``n_event``
    axes) summing to 1; NaN only where a whole distribution is padding."""
    p = np.asarray(probs, np.float64)
    axes = tuple(range(p.ndim - n_event, p.ndim))
    known = ~np.all(np.isnan(p), axis=axes)
    q = p[known]
    if np.isnan(q).any() or (q < -tol).any() or (q > 1 + tol).any():
        raise ValueError(f"{what}: values outside [0, 1] or NaN inside an answer; the file is not a run's")
    sums = q.reshape(q.shape[0], -1).sum(-1) if q.size else q
    if q.size and (np.abs(sums - 1) > tol).any():
        raise ValueError(f"{what}: an answer sums to {float(sums[np.abs(sums - 1) > tol][0]):.6g}, not 1; "
                         f"the file is not a run's")


def load_result(directory) -> LosoResult:
    """Read what :func:`save_result` wrote (posteriors included, truth where present)."""
    import json
    from pathlib import Path

    import xarray as xr

    from hbm.fit import load_posterior
    from hbm.networks import from_spec

    d = Path(directory)
    f = d / "predictions.nc"
    if not f.exists():
        raise FileNotFoundError(f"{f}: no predictions file (run 'grasp-hbm demo' or 'classify' first)")
    with xr.open_dataset(f, engine="h5netcdf") as ds:
        ds = ds.load()
    net = from_spec(json.loads(ds.attrs["hbm_network"]), name=ds.attrs.get("hbm_network_name", "network"))
    check_answers(ds["probs"].values, f"{f}: probs", time_axis=-3, n_event=2)
    for v, card in (("truth_B", net["B"].card), ("truth_S", net["S"].card)):
        t = np.asarray(ds[v].values)
        if ((t < -1) | (t >= card)).any():
            raise ValueError(f"{f}: {v} holds code {int(t[(t < -1) | (t >= card)][0])}, not in -1 (unknown) .. {card - 1}")
    priors = tuple(safe_name(str(p), f"{f}: prior") for p in ds["prior"].values)
    sems = [str(x) for x in ds["semantics"].values]
    probs = {(p, sem): ds["probs"].values[i, j] for i, p in enumerate(priors) for j, sem in enumerate(sems)}
    ess = {p: ds["ess"].values[i] for i, p in enumerate(priors)}
    mc_se = {}
    if "probs_mc_se" in ds:
        mc_se = {(p, sem): ds["probs_mc_se"].values[i, j] for i, p in enumerate(priors) for j, sem in enumerate(sems)}
    mc_se.update({(v[len("mc_se_"):], "reference"): ds[v].values for v in ds.data_vars if v.startswith("mc_se_")})
    examples, bands = {}, {}
    if "example" in ds.coords:
        for ie, e in enumerate(str(x) for x in ds["example"].values):
            examples[e] = int(ds["example_trial"].values[ie])
            bands[e] = {(p, sem): {var: (ds[f"band_lower_{var}"].values[ie, ip, isem],
                                         ds[f"band_upper_{var}"].values[ie, ip, isem]) for var in ("B", "S")}
                        for ip, p in enumerate(priors) for isem, sem in enumerate(sems)}
    fits = {}
    for p in priors:
        path = d / "posteriors" / f"{p}.nc"
        if path.exists():
            try:
                fits[p] = load_posterior(path)
            except Exception as e:  # h5py / ArviZ errors on a truncated or foreign file
                raise ValueError(f"{path}: not a readable posterior ({type(e).__name__}: {str(e)[:120]})") from None
    return LosoResult(net, priors, [str(t) for t in ds["trial"].values], np.asarray(ds["subject"].values).astype(str),
                      ds["truth_B"].values.astype(int), ds["truth_S"].values.astype(int), ds["times"].values, probs,
                      next((ds[v].values for v in ("population_plugin", "oracle") if v in ds), None),
                      ds["own_tables"].values if "own_tables" in ds else None, ess, bands, examples,
                      json.loads(ds.attrs.get("diagnostics", "{}")), fits, json.loads(ds.attrs.get("timings", "{}")),
                      json.loads(ds.attrs.get("settings", "{}")),
                      ds["oracle_new_subject"].values if "oracle_new_subject" in ds else None, mc_se)


def metrics(result: LosoResult, rng: np.random.Generator, n_boot: int = 1000, bins: int = 10,
            threshold: float = 0.9) -> dict:
    """The scores of ``docs/metrics.md`` for every prior and semantics, with 90% cluster
    bootstrap intervals, per-subject breakdowns, reliability bins, the references and a
    comparison of the priors."""
    r = result
    sub = r.subjects
    out = {"kind": "grasp-hbm-paper-metrics", "trials": len(r.trial_ids), "subjects": sorted(set(sub.tolist())), "bins": bins,
           "decision_threshold": threshold, "priors": {}}

    def pb(a):
        return np.asarray(a, np.float64).sum(-1)

    boot_idx = list(_metrics.cluster_bootstrap(sub, rng, n_boot))

    truth_b = r.truth_b
    from hbm.pipeline import _finite_or_none, _mc_error

    mc_rng = np.random.default_rng(rng.integers(2**63))  # after the bootstrap: its draws are unchanged

    def mc(arr, se):
        """Monte Carlo se of the final-answer scores of B (the se of P(B) bounded by the sum of
        its joint entries' se)."""
        if se is None:
            return None
        e = _mc_error(pb(arr)[:, -1], pb(se)[:, -1], truth_b, bins, mc_rng)
        return {f"{k}_B" if k != "replicates" else k: v for k, v in e.items()}

    refs = {}
    for name, arr in (("population_plugin", r.oracle), ("oracle_new_subject", r.oracle_new_subject),
                      ("own_tables", r.own_tables)):
        if arr is not None:
            sc = _metrics.scores(arr, truth_b, r.truth_s, r.times, bins, threshold)
            sc["per_subject"] = _metrics.per_subject(arr, truth_b, r.truth_s, r.times, sub, bins, threshold)
            sc["reliability"] = _metrics.reliability(pb(arr), truth_b, bins)
            m = mc(arr, r.mc_se.get((name, "reference")))
            if m is not None:
                sc["mc_se"] = m
            refs[name] = sc
    out["references"] = refs
    ref_name = "oracle_new_subject" if "oracle_new_subject" in refs else "population_plugin"
    ref = refs.get(ref_name)
    up = refs.get("own_tables")
    for p in r.priors:
        out["priors"][p] = {}
        for sem in SEMANTICS:
            a = r.probs[(p, sem)]
            fb = pb(a)[:, -1]
            sc = _metrics.scores(a, truth_b, r.truth_s, r.times, bins, threshold)
            sc["intervals"] = {
                "accuracy_B": [float(x) for x in _interval_of(lambda i: np.mean(fb[i].argmax(-1) == truth_b[i]), boot_idx)],
                "log_loss_B": _interval_of(lambda i: _metrics.log_loss(fb[i], truth_b[i]), boot_idx),
                "ece_B": _interval_of(lambda i: _metrics.ece(fb[i], truth_b[i], bins), boot_idx),
                "ece_debiased_B": _interval_of(lambda i: _metrics.ece_debiased(fb[i], truth_b[i], bins), boot_idx),
            }
            m = mc(a, r.mc_se.get((p, sem)))
            if m is not None:
                sc["mc_se"] = m
            sc["per_subject"] = _metrics.per_subject(a, truth_b, r.truth_s, r.times, sub, bins, threshold)
            sc["reliability"] = _metrics.reliability(fb, truth_b, bins)
            sc["confusion_B"] = _confusion(fb, truth_b, r.network["B"].card)
            if ref is not None:
                sc["reference"] = ref_name
                sc["oracle_accuracy_B"] = ref["accuracy_B"]
                sc["oracle_log_loss_B"] = ref["log_loss_B"]
                sc["gap_to_oracle_accuracy_B"] = ref["accuracy_B"] - sc["accuracy_B"]
                sc["gap_to_oracle_log_loss_B"] = sc["log_loss_B"] - ref["log_loss_B"]
            if up is not None:
                sc["own_tables_accuracy_B"] = up["accuracy_B"]
                sc["own_tables_log_loss_B"] = up["log_loss_B"]
            if sem == "trial":
                sc["effective_draws_median"] = _finite_or_none(np.median(r.ess[p]))
            out["priors"][p][sem] = sc
        if p == "hierarchical":
            out["priors"][p]["mcmc_diagnostics"] = {k: v for k, v in r.diagnostics.items()}
    out["comparison"] = _compare(r, boot_idx, truth_b)
    out["semantics_effect"] = {
        p: {k: out["priors"][p]["trial"][k] - out["priors"][p]["paper"][k]
            for k in ("accuracy_B", "log_loss_B", "ece_B", "brier_B")} for p in r.priors}
    if ref is not None:
        out["goals"] = _goals(out, ref_name, ref, r.priors)
    out["timings_s"] = dict(r.timings)
    out["settings"] = dict(r.settings)
    return out


def _mc_of(sc: Mapping, key: str) -> float:
    return float(sc.get("mc_se", {}).get(key, 0.0))


def _goals(out: dict, ref_name: str, ref: Mapping, priors) -> dict:
    """The goals of issue 10, each with the Monte Carlo error of the compared quantity (the two
    answers' errors are independent, so they add in quadrature)."""
    best = out["comparison"]["best_prior"]
    bt = out["priors"][best]["trial"]
    goals = {}
    gap = ref["accuracy_B"] - bt["accuracy_B"]
    goals["best_prior_accuracy_B_within_2pp_of_oracle"] = {
        "best_prior": best, "reference": ref_name, "accuracy_B": bt["accuracy_B"], "oracle_accuracy_B": ref["accuracy_B"],
        "gap": gap, "gap_mc_se": float(np.hypot(_mc_of(bt, "accuracy_B"), _mc_of(ref, "accuracy_B"))),
        "met": bool(gap <= 0.02)}
    gap = bt["log_loss_B"] - ref["log_loss_B"]
    goals["best_prior_log_loss_B_within_0.03_of_oracle"] = {
        "best_prior": best, "reference": ref_name, "log_loss_B": bt["log_loss_B"], "oracle_log_loss_B": ref["log_loss_B"],
        "gap": gap, "gap_mc_se": float(np.hypot(_mc_of(bt, "log_loss_B"), _mc_of(ref, "log_loss_B"))),
        "met": bool(gap <= 0.03)}
    if "hierarchical" in priors:
        h = out["priors"]["hierarchical"]["trial"]
        goals["hierarchical_ece_B_at_most_0.05"] = {"ece_B": h["ece_B"], "ece_B_mc_se": _mc_of(h, "ece_B"),
                                                    "met": bool(h["ece_B"] <= 0.05)}
    return goals


def _interval_of(stat, boot_idx):
    vals = [stat(i) for i in boot_idx]
    lo, hi = np.quantile(vals, [0.05, 0.95])
    return [float(lo), float(hi)]


def _confusion(final_b, truth_b, k):
    c = np.zeros((k, k), int)
    np.add.at(c, (truth_b, final_b.argmax(-1)), 1)
    return c.tolist()


def _compare(r: LosoResult, boot_idx, truth_b) -> dict:
    """Rank the priors by held-out log loss of B (trial semantics, a proper score), and give the
    paired bootstrap interval of every prior's difference to the best."""
    finals = {p: np.asarray(r.probs[(p, "trial")], np.float64).sum(-1)[:, -1] for p in r.priors}
    ll = {p: _metrics.log_loss(f, truth_b) for p, f in finals.items()}
    ranking = sorted(r.priors, key=lambda p: ll[p])
    best = ranking[0]
    diff = {}
    for p in ranking[1:]:
        def d_ll(i, p=p):
            return _metrics.log_loss(finals[p][i], truth_b[i]) - _metrics.log_loss(finals[best][i], truth_b[i])

        def d_acc(i, p=p):
            return float(np.mean(finals[best][i].argmax(-1) == truth_b[i]) - np.mean(finals[p][i].argmax(-1) == truth_b[i]))

        diff[p] = {"log_loss_B_excess": ll[p] - ll[best], "log_loss_B_excess_interval": _interval_of(d_ll, boot_idx),
                   "accuracy_B_deficit": d_acc(np.arange(len(truth_b))),
                   "accuracy_B_deficit_interval": _interval_of(d_acc, boot_idx)}
    return {"criterion": "log_loss_B, trial semantics, held-out subjects", "best_prior": best,
            "ranking": ranking, "log_loss_B": ll, "versus_best": diff}


__all__ = ["simulate", "Simulation", "continuous_features", "labelled_data", "loso", "LosoResult", "metrics",
           "classify", "save_result", "load_result", "save_truth", "load_truth",
           "SEMANTICS", "EXAMPLES"]
