"""Figures and the held-out report of a run (``report.md``, self-contained ``report.html``).

The report is built once as a list of blocks (headings, paragraphs, tables, figures) and
rendered to Markdown (figures linked as PNG files) and to HTML (figures embedded as base64, so
the file can be mailed or archived alone). Every number in the text comes from the scores of
:func:`hbm.pipeline.scores` (``metrics.json``); nothing here names a variable of any network:
targets, states and priors come from the scores and the run.

Figures (:func:`make_figures`), for any study:

* ``priors.png`` -- accuracy, log loss and ECE of the first target per prior and semantics, with
  90% intervals over subjects, against the references of a simulation;
* ``along_<target>.png`` -- accuracy and log loss after each fraction of the grasp;
* ``confusion_<target>.png``, ``reliability_<target>.png`` -- every prior;
* ``per_subject.png`` -- accuracy of the first target per held-out subject;
* ``belief.png`` -- belief in every target along the study's example grasps
  (``[report.examples]``; the paper's Fig. 5), with 90% bands over the table draws;
* ``tables.png`` -- the tables learnt on all trials, each entry's posterior mean and 90%
  interval, against the true tables where a simulation knows them (the paper's Fig. 3).
"""

from __future__ import annotations

import base64
import html
from pathlib import Path

import numpy as np

SEM_STYLE = {"trial": "-", "paper": "--"}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    fig.savefig(path, dpi=110, bbox_inches="tight")
    _plt().close(fig)
    return path


#: The references of a simulation, as drawn and named in figures and tables.
REFERENCE_STYLES = (("oracle_new_subject", "--"), ("population_plugin", "-."), ("own_tables", ":"))
REFERENCE_LABELS = {"oracle_new_subject": "oracle (new subject, true mu and kappa)",
                    "population_plugin": "population tables plugged in",
                    "own_tables": "own tables (bound)"}


def _sems(metrics: dict, prior: str) -> list:
    return [s for s, x in metrics["priors"][prior].items() if isinstance(x, dict) and metrics["targets"][0] in x]


def fig_priors(metrics: dict, path: Path) -> Path:
    """Accuracy, log loss and ECE of the first target per prior and semantics, with 90%
    bootstrap intervals, and the references as lines."""
    plt = _plt()
    t = metrics["comparison"]["target"]
    priors = list(metrics["priors"])
    refs = metrics.get("references", {})
    sems = list(dict.fromkeys(s for p in priors for s in _sems(metrics, p)))
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6))
    for ax, key, label in zip(axes, ("accuracy", "log_loss", "ece"),
                              (f"accuracy of {t}", f"log loss of {t} (nats)", f"ECE of {t} ({metrics['bins']} bins)")):
        for j, sem in enumerate(sems):
            x = np.arange(len(priors)) + (j - (len(sems) - 1) / 2) * 0.3
            v = np.array([metrics["priors"][p][sem][t][key] for p in priors])
            ci = np.array([metrics["priors"][p][sem][t]["intervals"][key] for p in priors])
            err = np.clip([v - ci[:, 0], ci[:, 1] - v], 0, None)  # a percentile interval may miss the estimate
            ax.errorbar(x, v, yerr=err, fmt="o", capsize=3, label=f"{sem} semantics")
        for name, style in REFERENCE_STYLES:
            if name in refs:
                ax.axhline(refs[name][t][key], ls=style, color="k", lw=1, label=REFERENCE_LABELS[name])
        ax.set_xticks(np.arange(len(priors)))
        ax.set_xticklabels(priors, rotation=30, ha="right")
        ax.set_title(label)
    axes[0].legend(fontsize=7)
    fig.suptitle(f"{metrics['study']}: every prior and query semantics on held-out data (90% intervals, subjects "
                 f"resampled)")
    fig.tight_layout()
    return _save(fig, path)


def fig_along(metrics: dict, target: str, path: Path) -> Path:
    """Accuracy and log loss of ``target`` after each fraction of the grasp, every prior."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.4))
    for p in metrics["priors"]:
        for sem in _sems(metrics, p):
            c = metrics["priors"][p][sem][target]["curve"]
            for ax, key in zip(axes, ("accuracy", "log_loss")):
                ax.plot(c["fraction"], c[key], SEM_STYLE.get(sem, "-"), label=f"{p} ({sem})")
    for name, style in REFERENCE_STYLES:
        if name in metrics.get("references", {}):
            c = metrics["references"][name][target]["curve"]
            for ax, key in zip(axes, ("accuracy", "log_loss")):
                ax.plot(c["fraction"], c[key], color="k", ls=style, lw=1, label=REFERENCE_LABELS[name])
    for ax, key in zip(axes, ("accuracy", "log loss (nats)")):
        ax.set_xlabel("fraction of the grasp seen")
        ax.set_ylabel(f"{key} of {target}")
    axes[1].legend(fontsize=6)
    fig.suptitle(f"{metrics['study']}: held-out answers about {target} along the grasp")
    fig.tight_layout()
    return _save(fig, path)


def fig_confusion(metrics: dict, target: str, path: Path) -> Path:
    """Confusion of ``target`` after the last sample, one panel per prior (comparison semantics)."""
    plt = _plt()
    sem = metrics["comparison"]["semantics"]
    priors = list(metrics["priors"])
    states = metrics["states"][target]
    k = len(states)
    size = 1.0 + 0.45 * k
    fig, axes = plt.subplots(1, len(priors), figsize=(size * len(priors), size + 0.6), squeeze=False)
    short = [s_.replace("_", "/\n") for s_ in states]
    for ax, p in zip(axes[0], priors):
        x = metrics["priors"][p][sem][target]
        c = np.asarray(x["confusion"], float)
        rows = c / np.maximum(c.sum(1, keepdims=True), 1)
        ax.imshow(rows, vmin=0, vmax=1, cmap="Blues")
        for i in range(k):
            for j in range(k):
                ax.text(j, i, int(c[i, j]), ha="center", va="center", fontsize=7,
                        color="white" if rows[i, j] > 0.5 else "black")
        ax.set_xticks(range(k))
        ax.set_xticklabels(short, fontsize=6)
        ax.set_yticks(range(k))
        ax.set_yticklabels(short if ax is axes[0][0] else [], fontsize=6)
        ax.set_title(f"{p}\nacc {x['accuracy']:.3f}", fontsize=8)
        ax.set_xlabel("answer", fontsize=7)
    axes[0][0].set_ylabel(f"true {target}", fontsize=7)
    fig.suptitle(f"confusion of {target} after the last sample ({sem} semantics, held out)", fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


def fig_reliability(metrics: dict, target: str, path: Path) -> Path:
    """Reliability diagram of ``target``, one panel per prior, every semantics."""
    plt = _plt()
    priors = list(metrics["priors"])
    fig, axes = plt.subplots(1, len(priors), figsize=(2.6 * len(priors), 2.9), squeeze=False, sharey=True)
    for ax, p in zip(axes[0], priors):
        ax.plot([0, 1], [0, 1], color="0.7", lw=1)
        for sem in _sems(metrics, p):
            x = metrics["priors"][p][sem][target]
            r = x["reliability"]
            ok = np.asarray(r["count"]) > 0
            ax.plot(np.asarray(r["confidence"])[ok], np.asarray(r["accuracy"])[ok], SEM_STYLE.get(sem, "-"),
                    marker="o", ms=3, label=f"{sem}: ECE {x['ece']:.3f}")
        ax.set(xlim=(0, 1), ylim=(0, 1), xlabel=f"confidence in top {target}")
        ax.set_title(p, fontsize=9)
        ax.legend(fontsize=6, loc="upper left")
    axes[0][0].set_ylabel("accuracy")
    fig.suptitle(f"reliability of {target} (held out; equal-width bins)", fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def fig_per_subject(metrics: dict, path: Path) -> Path:
    """Accuracy of the first target per held-out subject, every prior and the reference."""
    plt = _plt()
    t, sem = metrics["comparison"]["target"], metrics["comparison"]["semantics"]
    priors = list(metrics["priors"])
    subjects = list(metrics["subjects"])
    fig, ax = plt.subplots(figsize=(max(6, 1.3 * len(subjects)), 3.4))
    ref = metrics.get("reference")
    w = 0.8 / (len(priors) + (ref is not None))
    for i, p in enumerate(priors):
        v = [metrics["priors"][p][sem][t]["per_subject"][s]["accuracy"] for s in subjects]
        ax.bar(np.arange(len(subjects)) + i * w, v, w, label=p)
    if ref is not None:
        v = [metrics["references"][ref][t]["per_subject"][s]["accuracy"] for s in subjects]
        ax.bar(np.arange(len(subjects)) + len(priors) * w, v, w, color="k", alpha=0.6,
               label=REFERENCE_LABELS.get(ref, ref))
    ax.set_xticks(np.arange(len(subjects)) + 0.4 - w / 2)
    ax.set_xticklabels(subjects)
    ax.set(ylabel=f"accuracy of {t}", ylim=(0, 1), title=f"per held-out subject ({sem} semantics)")
    ax.legend(fontsize=7, ncol=4, loc="lower right")
    fig.tight_layout()
    return _save(fig, path)


def fig_belief(result, prior: str, path: Path) -> Path | None:
    """Belief in every target along the study's example grasps (the paper's Fig. 5), with 90%
    bands over the weighted table draws (trial semantics solid, paper semantics dashed)."""
    from hbm.pipeline import marginal

    if not result.examples:
        return None
    plt = _plt()
    net, targets = result.study.network, list(result.study.targets)
    names = list(result.examples)
    fig, axes = plt.subplots(len(names), len(targets), figsize=(5.5 * len(targets), 3.2 * len(names)), squeeze=False)
    sems = sorted((s for s in result.study.semantics if (prior, s) in result.probs), key=lambda s: s != "trial")
    for row, name in enumerate(names):
        j = result.examples[name]
        t = result.times[j]
        ok = np.isfinite(t) & result.mask[j]
        for col, var in enumerate(targets):
            ax = axes[row][col]
            states, truth = net[var].states, int(result.truth[var][j])
            for sem in sems:
                marg = marginal(result.probs[(prior, sem)][j:j + 1], targets, var)[0]
                band = result.bands.get(name, {}).get((prior, sem))
                for k, label in enumerate(states):
                    color = f"C{k}"
                    ax.plot(t[ok], marg[ok, k], SEM_STYLE.get(sem, "-"), color=color, lw=2 if k == truth else 1,
                            label=label if sem == sems[0] else None)
                    if band is not None and sem == sems[0]:
                        lo, hi = band[var]
                        ax.fill_between(t[ok], np.asarray(lo)[ok, k], np.asarray(hi)[ok, k], color=color, alpha=0.15)
            ax.set(ylim=(-0.02, 1.02), xlabel="time (s)", ylabel=f"P({var} | samples so far)")
            ax.set_title(f"{name.replace('_', ' ')}: {var} (true: {states[truth] if truth >= 0 else '?'})",
                         fontsize=9)
            ax.legend(fontsize=7, loc="center right")
    fig.suptitle(f"belief along held-out grasps, prior '{prior}' ({sems[0]} semantics solid, with a 90% band over "
                 f"table draws" + (f"; {', '.join(sems[1:])} dashed)" if len(sems) > 1 else ")"), fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def _table_draws(post, n_draws: int, seed: int) -> dict:
    """Table draws of a fitted posterior: the population tables of a hierarchical one."""
    import jax

    from hbm import learn

    if isinstance(post, learn.DirichletPosterior):
        return {n: np.asarray(a) for n, a in post.sample(jax.random.key(seed), n_draws).items()}
    if not hasattr(post, "hierarchical"):  # a point estimate (EM): its interval has width zero
        return {n: np.repeat(np.asarray(a)[None], 2, axis=0) for n, a in post.tables.items()}
    if post.hierarchical:
        return {n: np.asarray(a) for n, a in post.population().items()}
    return {n: np.asarray(a) for n, a in post.tables().items()}


def fig_tables(result, prior: str, path: Path, truth: dict | None = None, n_draws: int = 400, seed: int = 0) -> Path | None:
    """The tables learnt on all trials (the paper's Fig. 3), one panel per variable: every
    entry's posterior mean with its 90% interval (population tables for the hierarchical prior),
    against the true entry where ``truth`` is given, else in row order."""
    from hbm.infer import summarize

    post = result.fits.get(prior)
    if post is None:
        return None
    plt = _plt()
    net = result.study.network
    draws = _table_draws(post, n_draws, seed)
    names = [n for n in net.names if n in draws]
    ncol = min(4, len(names))
    nrow = -(-len(names) // ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(3.2 * ncol, 3.0 * nrow), squeeze=False)
    for ax in axes.ravel()[len(names):]:
        ax.axis("off")
    for ax, name in zip(axes.ravel(), names):
        d = draws[name]
        flat = d.reshape(d.shape[0], -1, d.shape[-1])
        sm = summarize(flat)
        m, lo, hi = (np.asarray(a).ravel() for a in (sm.mean, sm.lower, sm.upper))
        err = np.clip([m - lo, hi - m], 0, None)
        state = np.tile(np.arange(d.shape[-1]), flat.shape[1])
        if truth is not None and name in truth:
            x = np.asarray(truth[name], np.float64).ravel()
            ax.plot([0, 1], [0, 1], color="0.6", lw=1)
            ax.set_xlabel("true probability", fontsize=7)
            ax.set_xlim(-0.02, 1.02)
        else:
            x = np.arange(m.size)
            ax.set_xlabel("table entry (row order)", fontsize=7)
        for k, label in enumerate(net[name].states):
            sel = state == k
            ax.errorbar(x[sel], m[sel], yerr=err[:, sel], fmt="o", ms=2.5, lw=0.8, color=f"C{k % 10}", label=label)
        parents = net.parents(name)
        ax.set_ylim(-0.02, 1.02)
        ax.set_ylabel("learnt", fontsize=7)
        ax.set_title(f"P({name} | {', '.join(parents)})" if parents else f"P({name})", fontsize=8)
        ax.legend(fontsize=5, loc="upper left")
    fig.suptitle(f"tables learnt on all trials, prior '{prior}' (posterior mean and 90% interval of every entry"
                 + ("; against the true population tables)" if truth is not None else ")"), fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def _belief_prior(result, metrics: dict) -> str:
    """The prior whose belief and tables are drawn: the study's ECE-goal prior (the paper's:
    hierarchical) where present, else the best."""
    want = result.study.goals.get("ece_prior")
    return want if want in metrics["priors"] else metrics["comparison"]["best_prior"]


def make_figures(result, metrics: dict, out: Path, truth: dict | None = None) -> dict:
    """All figures of a run as PNG files in ``out``; returns ``{name: path}``. ``result`` is the
    :class:`hbm.pipeline.StudyResult` (None: only the figures drawn from ``metrics``),
    ``truth`` the true population tables of a simulation."""
    out = Path(out)
    figs = {"priors": fig_priors(metrics, out / "priors.png")}
    for t in metrics["targets"]:
        figs[f"along_{t}"] = fig_along(metrics, t, out / f"along_{t}.png")
        figs[f"confusion_{t}"] = fig_confusion(metrics, t, out / f"confusion_{t}.png")
        figs[f"reliability_{t}"] = fig_reliability(metrics, t, out / f"reliability_{t}.png")
    figs["per_subject"] = fig_per_subject(metrics, out / "per_subject.png")
    if result is not None:
        prior = _belief_prior(result, metrics)
        b = fig_belief(result, prior, out / "belief.png")
        if b is not None:
            figs["belief"] = b
        fit_prior = prior if prior in result.fits else metrics["comparison"]["best_prior"]
        tb = fig_tables(result, fit_prior, out / "tables.png", truth)
        if tb is not None:
            figs["tables"] = tb
    return figs


# ------------------------------------------------------------------------------------------------
# the text


def _f(x, nd=3):
    if x is None:
        return "n/a"
    return f"{(0.0 if abs(x) < 0.5 * 10.0 ** -nd else x):.{nd}f}"  # no "-0.000"


def _pm(scores: dict, key: str, nd=3) -> str:
    """`` ± x``: the Monte Carlo standard error of a score, where the scores carry one."""
    se = scores.get("mc_se", {}).get(key)
    return "" if se is None or se == 0 else f" ± {se:.{nd}f}"


def _ci(c, nd=3):
    return f"[{_f(c[0], nd)}, {_f(c[1], nd)}]"


_FOLDS = {"loso": "every subject was held out in turn (leave-one-subject-out)",
          "leave_label_out": "every value of the label {label!r} was held out in turn",
          "kfold": "{k}-fold cross-validation over trials",
          "given": "the answers are for subject(s) {subjects}, held out of the fit"}


def _lasting_text(lasting: dict) -> str:
    """``{variable: rho}`` as the report says it: which levels last, for how long on average."""
    parts = [f"{v} lasting (rho {r:g}: {1 / (1 - r):.3g} samples or more on average)" for v, r in lasting.items()]
    return ", ".join(parts) + ", drawn from the study's network with their own lags"


def blocks(metrics: dict, figures: dict) -> list:
    """The report as blocks: ``("h", level, text)``, ``("p", text)``, ``("table", header, rows)``,
    ``("fig", name, path, caption)``."""
    m = metrics
    cmp_ = m["comparison"]
    best, sem0, first = cmp_["best_prior"], cmp_["semantics"], cmp_["target"]
    refs = m.get("references", {})
    fo = m["folds"]
    fold_text = _FOLDS[fo["kind"]].format(label=fo.get("label"), k=fo.get("k"),
                                          subjects=", ".join(fo.get("test_subjects") or []))
    sim = m.get("settings", {}).get("simulation", {})
    one = bool(m.get("settings", {}).get("one_posterior"))  # grasp-hbm classify: one fitted posterior
    held = "" if one else "held-out "
    how = (f"the answers of one fitted posterior for subject(s) {', '.join(m['subjects'])} (grasp-hbm classify): "
           "they are held out only if the posterior and the discretiser were fitted without these subjects "
           "(fit --exclude, features --exclude), which this run cannot check; answers integrate the table "
           "uncertainty" if one else
           f"{fold_text}. The discretiser and every prior's tables were learnt from the training trials of each "
           "fold only; answers integrate the table uncertainty")
    out = [("h", 1, f"grasp-hbm: study {m['study']}")]
    out.append(("p", f"{m['trials']} trials from {len(m['subjects'])} subjects"
                + (f" (simulated: {sim.get('repetitions')} repetition(s) of every condition, {sim.get('n_samples')} "
                   f"samples per grasp, subject concentration kappa = {sim.get('kappa')}, "
                   + (_lasting_text(sim['lasting']) if sim.get("lasting") else f"persistence {sim.get('persistence')}")
                   + ")" if sim else "")
                + f"; {how}. Targets: {', '.join(m['targets'])}. "
                  "Intervals are 90% bootstrap intervals that resample subjects (each with all its trials); ± x is "
                  "the Monte Carlo standard error of a score (what more evaluations would remove)."))
    out.append(("h", 2, "Which prior won"))
    x = m["priors"][best][sem0][first]
    text = (f"By {held}log loss of {first} ({sem0} semantics; a proper score), the best prior is **{best}**: "
            f"log loss {_f(x['log_loss'])}{_pm(x, 'log_loss')} {_ci(x['intervals']['log_loss'])}, accuracy "
            f"{_f(x['accuracy'])}{_pm(x, 'accuracy')} {_ci(x['intervals']['accuracy'])}, ECE {_f(x['ece'])}"
            f"{_pm(x, 'ece')} {_ci(x['intervals']['ece'])}.")
    vb = cmp_.get("versus_best", {})
    if len(cmp_["ranking"]) > 1 and vb:
        runner, worst = cmp_["ranking"][1], cmp_["ranking"][-1]
        d = vb[runner]
        text += (f" The runner-up, {runner}, has {_f(d['log_loss_excess'])} nats more log loss (paired 90% "
                 f"interval {_ci(d['log_loss_excess_interval'])}) and {_f(d['accuracy_deficit'])} lower accuracy "
                 f"({_ci(d['accuracy_deficit_interval'])}).")
        if worst != runner:
            dw = vb[worst]
            text += (f" The last, {worst}, is {_f(dw['log_loss_excess'])} nats behind "
                     f"({_ci(dw['log_loss_excess_interval'])}).")
        tied = [p for p, dd in vb.items() if dd["log_loss_excess_interval"][0] <= 0]
        if tied:
            text += (" The intervals of " + ", ".join(tied) + " include zero: on this data they cannot be told "
                     "apart from the best.")
    out.append(("p", text))
    o, pl, u = (refs.get(n, {}).get(first) for n in ("oracle_new_subject", "population_plugin", "own_tables"))
    if o or pl:
        t2 = ""
        if o:
            t2 += (f"Oracle for a new subject (the exact posterior predictive under the simulator's true population "
                   f"tables and concentration -- the best any learner can do for an unseen subject): accuracy of "
                   f"{first} {_f(o['accuracy'])}{_pm(o, 'accuracy')}, log loss {_f(o['log_loss'])}"
                   f"{_pm(o, 'log_loss')}, ECE {_f(o['ece'])}{_pm(o, 'ece')}. ")
        if pl:
            t2 += (f"The population tables plugged in (ignoring how subjects differ): accuracy {_f(pl['accuracy'])}, "
                   f"log loss {_f(pl['log_loss'])}, ECE {_f(pl['ece'])}. ")
        if u:
            t2 += (f"With each subject's own true tables (the best possible in expectation, not reachable from "
                   f"other subjects; on a small sample it can come out behind): accuracy {_f(u['accuracy'])}, "
                   f"log loss {_f(u['log_loss'])}.")
        out.append(("p", t2.strip()))
    if m.get("baselines"):
        out.append(("h", 2, "Baselines"))
        out.append(("p", f"Learners without the network's structure, on the same folds, discretisers and evidence "
                         f"(hbm.baselines; plug-in point estimates), against the best prior ({best}); {first} after "
                         f"the last sample, 90% intervals over subjects."))
        rows = []
        for name, d in [(f"{best} (best prior)", m["priors"][best][sem0])] + list(m["baselines"].items()):
            x = d[first]
            rows.append([name, f"{_f(x['accuracy'])} {_ci(x['intervals']['accuracy'])}",
                         f"{_f(x['log_loss'])} {_ci(x['intervals']['log_loss'])}",
                         f"{_f(x['ece'])} {_ci(x['intervals']['ece'])}",
                         _f(x["along_grasp"]["50%"]["accuracy"])])
        out.append(("table", ["learner", "accuracy", "log loss", "ECE", "accuracy at 50%"], rows))
        notes = m.get("settings", {}).get("baseline_notes", {})
        for name, folds in notes.items():
            conv = [c for f in folds.values() for c in f.get("em_converged", {}).values()]
            if conv:
                out.append(("p", f"{name}: EM converged in {sum(conv)} of {len(conv)} fits."))
    goals = m.get("goals", {})
    if goals:
        rows = []
        for key, what in (("accuracy", "accuracy"), ("log_loss", "log loss")):
            g = goals.get(key)
            if g:
                scale, unit = (100, " pp") if key == "accuracy" else (1, " nats")
                rows.append([f"{what} of {g['target']} of the best prior ({g['prior']}) within {g['at_most'] * scale:g}"
                             f"{unit} of {g['reference']}",
                             f"{_f(g['value'])} vs {_f(g['reference_value'])} (gap {g['gap'] * scale:+.{1 if scale > 1 else 3}f}"
                             f" ± {g['gap_mc_se'] * scale:.{1 if scale > 1 else 3}f}{unit})",
                             "met" if g["met"] else "not met"])
        g = goals.get("ece")
        if g:
            rows.append([f"ECE of {g['target']} <= {g['at_most']:g} for the {g['prior']} prior",
                         f"{_f(g['value'])}{' ± %.3f' % g['mc_se'] if g.get('mc_se') else ''} {_ci(g['interval'])}; "
                         f"debiased (L2) {_f(g['ece_debiased'])} {_ci(g['ece_debiased_interval'])}",
                         "met" if g["met"] else "not met"])
        out.append(("table", ["goal", "measured (± Monte Carlo error) [90% interval over subjects]", ""], rows))
        out.append(("p", "A goal's gap carries the Monte Carlo error of both answers; the bootstrap interval over "
                         "subjects is the sampling error. Goals are reported, not tuned for: the seed and settings "
                         "are fixed."))
    for t in m["targets"]:
        out.append(("h", 2, f"Scores of {t}"))
        head = ["prior", "semantics", "accuracy", "log loss", "ECE", "Brier", "acc. 25%", "acc. 50%", "acc. 75%",
                "time to decide (s)", "decided", "draws (ESS)"]
        rows = []
        for p, d in m["priors"].items():
            for sem in _sems(m, p):
                z = d[sem][t]
                ag = z["along_grasp"]

                def cell(k, z=z):
                    return f"{_f(z[k])}{_pm(z, k)}" + (f" {_ci(z['intervals'][k], 2)}" if k in z.get("intervals", {})
                                                      else "")

                ess = d[sem].get("effective_draws_median")
                rows.append([p, sem, cell("accuracy"), cell("log_loss"), cell("ece"), _f(z["brier"]),
                             _f(ag["25%"]["accuracy"]), _f(ag["50%"]["accuracy"]), _f(ag["75%"]["accuracy"]),
                             _f(z["time_to_decision_s"], 2), _f(z["decided_fraction"], 2),
                             "exact" if ess is None else _f(ess, 0)])
        for name, _ in REFERENCE_STYLES:
            if name in refs:
                z = refs[name][t]
                ag = z["along_grasp"]
                rows.append([f"*{REFERENCE_LABELS[name]}*", "trial", f"{_f(z['accuracy'])}{_pm(z, 'accuracy')}",
                             f"{_f(z['log_loss'])}{_pm(z, 'log_loss')}", f"{_f(z['ece'])}{_pm(z, 'ece')}",
                             _f(z["brier"]), _f(ag["25%"]["accuracy"]), _f(ag["50%"]["accuracy"]),
                             _f(ag["75%"]["accuracy"]), _f(z["time_to_decision_s"], 2), _f(z["decided_fraction"], 2),
                             ""])
        out.append(("table", head, rows))
    out.append(("p", f"Time to decide: median over the trials whose top answer passes {m['decision_threshold']} and "
                     "stays above it to the end; 'decided' is the fraction of such trials. ESS: median effective "
                     "number of evaluations carrying the final answer ('exact': no Monte Carlo error)."))
    eff = m.get("semantics_effect")
    if eff and eff["by_prior"]:
        lines = [f"{p}: accuracy {e['accuracy'] * 100:+.1f} pp, log loss {e['log_loss']:+.3f}, ECE {e['ece']:+.3f}"
                 for p, e in eff["by_prior"].items()]
        better = [p for p, e in eff["by_prior"].items() if e["log_loss"] < 0]
        out.append(("h", 2, f"{eff['semantics'].capitalize()} vs {eff['versus']} semantics"))
        out.append(("p", "The paper's recursion (its section 5) treats every sample as a full instance of the network "
                         "and carries only the posterior of the first target: it counts the trial-level evidence "
                         "again at every sample and lets the other targets be re-decided per sample. The exact plate "
                         "model (trial semantics) keeps one value of every trial-level variable per grasp. "
                         f"{eff['semantics'].capitalize()} minus {eff['versus']}, on {eff['target']}, per prior: "
                    + "; ".join(lines) + f". The {eff['semantics']} semantics has the lower log loss for "
                                         f"{len(better)} of {len(lines)} priors."))
    st = m.get("settings", {})
    if st.get("tempering"):
        out.append(("h", 2, "Tempering"))
        per = "; ".join(f"{p}: " + ", ".join(f"{fold} {v['tau']:g}" for fold, v in folds.items())
                        for p, folds in st["tempering"].items())
        out.append(("p", "Every trial-semantics answer raises each sample's likelihood to an exponent tau (fewer "
                         "effective samples than recorded, for samples that are not independent), chosen in each fold "
                         "by the least held-out log loss on its training subjects (leave one out, plugged-in tables) "
                         f"from {st.get('temper_grid', 'the study grid')}. Chosen per prior and fold: {per}."))
    elif st.get("temper") not in (None, 1.0, 1):
        out.append(("p", f"Trial-semantics answers are tempered: each sample's likelihood raised to {st['temper']:g}."))
    dg = m.get("mcmc_diagnostics", {})
    if dg:
        r_hats = [v["r_hat_max"] for v in dg.values() if v.get("r_hat_max") is not None and np.isfinite(v["r_hat_max"])]
        worst = max(r_hats) if r_hats else float("nan")  # R-hat is undefined with one chain
        ess = min(v["ess_bulk_min"] for v in dg.values())
        div = sum(v["divergences"] for v in dg.values())
        st = m.get("settings", {})
        out.append(("h", 2, "MCMC of the hierarchical prior"))
        out.append(("p", f"{len(dg)} fits (one per fold{' and one on all trials' if 'all' in dg else ''}) in one "
                         f"NUTS run, {st.get('num_chains')} chain(s) x {st.get('num_warmup')} warmup + "
                         f"{st.get('num_samples')} draws: worst R-hat "
                         f"{'undefined (one chain)' if np.isnan(worst) else f'{worst:.3f}'}, lowest bulk ESS {ess:.0f}, "
                         f"{div} divergences"
                    + (" (the package's thresholds are R-hat <= 1.01 and ESS >= 400; these chains miss them, so "
                       "treat the hierarchical figures' third digit with care)."
                       if not worst <= 1.01 or ess < 400 else ".")))
    captions = {"belief": "Belief in each target along the study's example grasps (the paper's Fig. 5), 90% band "
                          "over table draws.",
                "tables": "Learnt tables (the paper's Fig. 3): every entry's posterior mean and 90% interval, against "
                          "the true one where known.",
                "priors": f"Prior comparison on held-out data ({first}), 90% intervals; lines: the references.",
                "per_subject": f"Accuracy of {first} per held-out subject."}
    for t in m["targets"]:
        captions[f"along_{t}"] = f"Accuracy and log loss of {t} after each fraction of the grasp, every prior."
        captions[f"reliability_{t}"] = f"Reliability diagrams of {t}; the diagonal is perfect calibration."
        captions[f"confusion_{t}"] = f"Confusion of {t} after the last sample ({sem0} semantics)."
    out.append(("h", 2, "Figures"))
    order = ["belief", "tables", "priors"] + [f"{k}_{t}" for t in m["targets"]
                                              for k in ("along", "reliability", "confusion")] + ["per_subject"]
    for name in order:
        if name in figures:
            out.append(("fig", name, figures[name], captions[name]))
    if m.get("warnings"):
        out.append(("h", 2, "Warnings"))
        out += [("p", w) for w in m["warnings"]]
    if m.get("timings_s"):
        out.append(("p", "Wall time (s): " + ", ".join(f"{k} {v:.1f}" for k, v in m["timings_s"].items()) + "."))
    return out


def to_markdown(bl: list) -> str:
    lines = []
    for b in bl:
        if b[0] == "h":
            lines += ["#" * b[1] + " " + b[2], ""]
        elif b[0] == "p":
            lines += [b[1], ""]
        elif b[0] == "table":
            lines.append("| " + " | ".join(b[1]) + " |")
            lines.append("|" + "---|" * len(b[1]))
            lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in b[2]]
            lines.append("")
        elif b[0] == "fig":
            lines += [f"![{b[3]}]({Path(b[2]).name})", "", f"*{b[3]}*", ""]
    return "\n".join(lines)


def to_html(bl: list) -> str:
    def inline(t):
        t = html.escape(t)
        parts = t.split("**")
        return "".join(f"<b>{p}</b>" if i % 2 else p for i, p in enumerate(parts))

    body = []
    for b in bl:
        if b[0] == "h":
            body.append(f"<h{b[1]}>{inline(b[2])}</h{b[1]}>")
        elif b[0] == "p":
            body.append(f"<p>{inline(b[1])}</p>")
        elif b[0] == "table":
            head = "".join(f"<th>{inline(h)}</th>" for h in b[1])
            rows = "".join("<tr>" + "".join(f"<td>{inline(str(c))}</td>" for c in r) + "</tr>" for r in b[2])
            body.append(f"<table><thead><tr>{head}</tr></thead><tbody>{rows}</tbody></table>")
        elif b[0] == "fig":
            data = base64.b64encode(Path(b[2]).read_bytes()).decode("ascii")
            body.append(f'<figure><img alt="{html.escape(b[3])}" src="data:image/png;base64,{data}">'
                        f"<figcaption>{inline(b[3])}</figcaption></figure>")
    style = ("body{font-family:system-ui,sans-serif;max-width:1200px;margin:2em auto;padding:0 1em;line-height:1.45}"
             "table{border-collapse:collapse;font-size:0.85em;margin:1em 0}td,th{border:1px solid #ccc;"
             "padding:3px 6px;text-align:left}th{background:#f3f3f3}img{max-width:100%}"
             "figcaption{font-style:italic;font-size:0.9em}")
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>grasp-hbm report</title>"
            f"<style>{style}</style></head><body>\n" + "\n".join(body) + "\n</body></html>\n")


def write(out: Path, metrics: dict, figures: dict) -> tuple[Path, Path]:
    """``report.md`` and ``report.html`` in ``out``."""
    return _write_blocks(Path(out), blocks(metrics, figures))


def _write_blocks(out: Path, bl: list) -> tuple[Path, Path]:
    md, ht = out / "report.md", out / "report.html"
    md.write_text(to_markdown(bl))
    ht.write_text(to_html(bl))
    return md, ht


__all__ = ["make_figures", "write", "blocks", "to_markdown", "to_html", "fig_priors", "fig_along", "fig_confusion",
           "fig_reliability", "fig_per_subject", "fig_belief", "fig_tables", "REFERENCE_LABELS"]
