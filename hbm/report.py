"""Figures and the held-out-subject report (``report.md``, self-contained ``report.html``).

The report is built once as a list of blocks (headings, paragraphs, tables, figures) and
rendered to Markdown (figures linked as PNG files) and to HTML (figures embedded as base64, so
the file can be mailed or archived alone). Every number in the text comes from ``metrics.json``.

Figures:

* ``tables.png`` -- the paper's Fig. 3: learnt tables (posterior mean and 90% interval over
  table draws, fitted on all subjects) against the simulator's true population tables;
* ``belief.png`` -- the paper's Fig. 5: belief in B and S along two held-out grasps (a
  successful strong/sustained mug pour, an unsuccessful light/sudden cube place) with 90% bands
  over the weighted table draws;
* ``priors.png`` -- prior comparison: accuracy, log loss and ECE of B with 90% intervals,
  against the oracle and the own-tables bound;
* ``confusion.png``, ``reliability.png``, ``per_subject.png``.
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


def _reference(metrics: dict) -> str | None:
    """The reference the goals measure against: the new-subject oracle where there is one."""
    refs = metrics.get("references", {})
    return next((n for n in ("oracle_new_subject", "population_plugin", "oracle") if n in refs), None)


def fig_priors(metrics: dict, path: Path) -> Path:
    """Accuracy, log loss and ECE of B per prior and semantics, with 90% bootstrap intervals."""
    plt = _plt()
    priors = list(metrics["priors"])
    refs = metrics.get("references", {})
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6))
    for ax, key, label in zip(axes, ("accuracy_B", "log_loss_B", "ece_B"),
                              ("accuracy of B", "log loss of B (nats)", "ECE of B (10 bins)")):
        for j, sem in enumerate(("trial", "paper")):
            x = np.arange(len(priors)) + (j - 0.5) * 0.3
            v = np.array([metrics["priors"][p][sem][key] for p in priors])
            ci = np.array([metrics["priors"][p][sem]["intervals"][key] for p in priors])
            err = np.clip([v - ci[:, 0], ci[:, 1] - v], 0, None)  # a percentile interval may miss the estimate
            ax.errorbar(x, v, yerr=err, fmt="o", capsize=3, label=f"{sem} semantics")
        for name, style in REFERENCE_STYLES:
            if name in refs and key in refs[name]:
                ax.axhline(refs[name][key], ls=style, color="k", lw=1, label=REFERENCE_LABELS[name])
        ax.set_xticks(np.arange(len(priors)))
        ax.set_xticklabels(priors, rotation=30, ha="right")
        ax.set_title(label)
    axes[0].legend(fontsize=7)
    fig.suptitle("held-out subjects: every prior, both query semantics (90% intervals, subjects resampled)")
    fig.tight_layout()
    return _save(fig, path)


def fig_confusion(metrics: dict, states, path: Path, semantics: str = "trial") -> Path:
    plt = _plt()
    priors = list(metrics["priors"])
    fig, axes = plt.subplots(1, len(priors), figsize=(2.6 * len(priors), 2.9), squeeze=False)
    short = [s.replace("_", "/\n") for s in states]
    for ax, p in zip(axes[0], priors):
        c = np.asarray(metrics["priors"][p][semantics]["confusion_B"], float)
        rows = c / np.maximum(c.sum(1, keepdims=True), 1)
        ax.imshow(rows, vmin=0, vmax=1, cmap="Blues")
        for i in range(len(states)):
            for j in range(len(states)):
                ax.text(j, i, int(c[i, j]), ha="center", va="center", fontsize=8,
                        color="white" if rows[i, j] > 0.5 else "black")
        ax.set_xticks(range(len(states)))
        ax.set_xticklabels(short, fontsize=6)
        ax.set_yticks(range(len(states)))
        ax.set_yticklabels(short if ax is axes[0][0] else [], fontsize=6)
        ax.set_title(f"{p}\nacc {metrics['priors'][p][semantics]['accuracy_B']:.3f}", fontsize=9)
        ax.set_xlabel("answer", fontsize=7)
    axes[0][0].set_ylabel("true behaviour", fontsize=7)
    fig.suptitle(f"confusion of B after the last sample ({semantics} semantics, held-out subjects)", fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def fig_reliability(metrics: dict, path: Path) -> Path:
    plt = _plt()
    priors = list(metrics["priors"])
    fig, axes = plt.subplots(1, len(priors), figsize=(2.6 * len(priors), 2.9), squeeze=False, sharey=True)
    for ax, p in zip(axes[0], priors):
        ax.plot([0, 1], [0, 1], color="0.7", lw=1)
        for sem in ("trial", "paper"):
            r = metrics["priors"][p][sem]["reliability"]
            n = np.asarray(r["count"])
            ok = n > 0
            ax.plot(np.asarray(r["confidence"])[ok], np.asarray(r["accuracy"])[ok], SEM_STYLE[sem], marker="o",
                    ms=3, label=f"{sem}: ECE {metrics['priors'][p][sem]['ece_B']:.3f}")
        ax.set(xlim=(0, 1), ylim=(0, 1), xlabel="confidence in top B")
        ax.set_title(p, fontsize=9)
        ax.legend(fontsize=6, loc="upper left")
    axes[0][0].set_ylabel("accuracy")
    fig.suptitle("reliability of B (held-out subjects; equal-width bins)", fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def fig_per_subject(metrics: dict, path: Path, semantics: str = "trial") -> Path:
    plt = _plt()
    priors = list(metrics["priors"])
    subjects = list(metrics["subjects"])
    fig, ax = plt.subplots(figsize=(max(6, 1.3 * len(subjects)), 3.4))
    w = 0.8 / (len(priors) + 1)
    for i, p in enumerate(priors):
        v = [metrics["priors"][p][semantics]["per_subject"][s]["accuracy_B"] for s in subjects]
        ax.bar(np.arange(len(subjects)) + i * w, v, w, label=p)
    ref = _reference(metrics)
    if ref is not None:
        v = [metrics["references"][ref]["per_subject"][s]["accuracy_B"] for s in subjects]
        ax.bar(np.arange(len(subjects)) + len(priors) * w, v, w, color="k", alpha=0.6,
               label=REFERENCE_LABELS.get(ref, ref))
    ax.set_xticks(np.arange(len(subjects)) + 0.4 - w / 2)
    ax.set_xticklabels(subjects)
    ax.set(ylabel="accuracy of B", ylim=(0, 1), title=f"per held-out subject ({semantics} semantics)")
    ax.legend(fontsize=7, ncol=4, loc="lower right")
    fig.tight_layout()
    return _save(fig, path)


def fig_belief(result, prior: str, path: Path) -> Path | None:
    """Fig. 5: belief in B and in S along the two example grasps, with 90% bands over the
    weighted table draws (trial semantics solid, paper semantics dashed)."""
    plt = _plt()
    if not result.examples:
        return None
    net = result.network
    names = list(result.examples)
    fig, axes = plt.subplots(len(names), 2, figsize=(11, 3.2 * len(names)), squeeze=False)
    for row, name in enumerate(names):
        j = result.examples[name]
        t = result.times[j]
        ok = np.isfinite(t)
        true_b, true_s = int(result.truth_b[j]), int(result.truth_s[j])
        for col, (var, states, truth) in enumerate((("B", net["B"].states, true_b), ("S", net["S"].states, true_s))):
            ax = axes[row][col]
            for sem in ("trial", "paper"):
                p = np.asarray(result.probs[(prior, sem)][j])
                marg = p.sum(-1) if var == "B" else p.sum(-2)
                band = result.bands.get(name, {}).get((prior, sem))
                for k, label in enumerate(states):
                    color = f"C{k}"
                    ax.plot(t[ok], marg[ok, k], SEM_STYLE[sem], color=color, lw=2 if k == truth else 1,
                            label=f"{label}" if sem == "trial" else None)
                    if band is not None and sem == "trial":
                        lo, hi = band[var]
                        ax.fill_between(t[ok], np.asarray(lo)[ok, k], np.asarray(hi)[ok, k], color=color, alpha=0.15)
            ax.set(ylim=(-0.02, 1.02), xlabel="time (s)", ylabel=f"P({var} | samples so far)")
            ax.set_title(f"{name.replace('_', ' ')}: {var} (true: {states[truth]})", fontsize=9)
            ax.legend(fontsize=7, loc="center right")
    fig.suptitle(f"belief along held-out grasps, prior '{prior}' (solid: trial semantics with 90% band over "
                 f"table draws; dashed: paper semantics)", fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


_SHORT = {"strong_sudden": "str/sud", "light_sudden": "lig/sud", "strong_sustained": "str/sus",
          "light_sustained": "lig/sus", "rubik_cube": "cube", "pickup_place": "place", "pickup_pour": "pour",
          "failure": "fail", "success": "succ"}


def _short(state: str) -> str:
    return _SHORT.get(state, state[:6])


def fig_tables(result, prior: str, path: Path, truth: dict | None = None, n_draws: int = 400, seed: int = 0) -> Path | None:
    """Fig. 3: learnt tables of the fit on all subjects -- posterior mean bars with 90% intervals
    (population tables for the hierarchical prior) -- with the true tables as markers."""
    import jax

    from hbm import learn
    from hbm.infer import summarize

    plt = _plt()
    post = result.full_fits.get(prior)
    if post is None:
        return None
    net = result.network
    if isinstance(post, learn.DirichletPosterior):
        draws = {n: np.asarray(a) for n, a in post.sample(jax.random.key(seed), n_draws).items()}
    elif post.hierarchical:
        draws = {n: np.asarray(a) for n, a in post.population().items()}
    else:
        draws = {n: np.asarray(a) for n, a in post.tables().items()}
    panels = [("F1", "P"), ("F2", "P"), ("F3", "P"), ("X", "O,T"), ("V", "S,O,T"), ("P", "B,S,O,T"), ("S", "B")]
    panels = [p for p in panels if p[0] in net]
    ncol = 4
    nrow = -(-len(panels) // ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(3.4 * ncol, 3.3 * nrow), squeeze=False)
    for ax in axes.ravel()[len(panels):]:
        ax.axis("off")
    for ax, (name, _) in zip(axes.ravel(), panels):
        d = draws[name]
        rows = int(np.prod(d.shape[1:-1]))
        k = d.shape[-1]
        flat = d.reshape(d.shape[0], rows, k)
        s = summarize(flat)
        parents = net.parents(name)
        labels = [",".join(_short(net[p].states[i]) for p, i in zip(parents, idx))
                  for idx in np.ndindex(*net.table_shape(name)[:-1])] if parents else [""]
        show = list(range(rows))
        if name == "P":  # P(strong) per behaviour and success, for the mug pour
            show = [r for r, idx in enumerate(np.ndindex(*net.table_shape(name)[:-1]))
                    if idx[2] == 0 and idx[3] == net["T"].card - 1]
        w = 0.8 / k
        for j in range(k):
            x = np.arange(len(show)) + j * w
            m, lo, hi = s.mean[show, j], s.lower[show, j], s.upper[show, j]
            ax.bar(x, m, w, yerr=np.clip([m - lo, hi - m], 0, None), capsize=2, label=net[name].states[j], color=f"C{j}", alpha=0.8)
            if truth is not None and name in truth:
                tv = np.asarray(truth[name]).reshape(rows, k)[show, j]
                ax.plot(x, tv, "k_", ms=10, mew=2)
        ax.set_xticks(np.arange(len(show)) + 0.4 - w / 2)
        ax.set_xticklabels([labels[r] for r in show], rotation=60, ha="right", fontsize=6)
        ax.set_ylim(0, 1)
        ax.set_title(f"P({name} | {','.join(parents)})" if parents else f"P({name})", fontsize=9)
        ax.legend(fontsize=6)
    fig.suptitle(f"learnt tables, prior '{prior}', all subjects (bars: posterior mean, whiskers: 90% HDI; "
                 f"black ticks: true population table{'; P shown for the mug pour' if 'P' in net else ''})",
                 fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def make_figures(result, metrics: dict, out: Path, truth: dict | None = None) -> dict:
    """All figures as PNG files in ``out``; returns ``{name: path}``."""
    out = Path(out)
    best = metrics["comparison"]["best_prior"]
    figs = {"priors": fig_priors(metrics, out / "priors.png"),
            "confusion": fig_confusion(metrics, result.network["B"].states, out / "confusion.png"),
            "reliability": fig_reliability(metrics, out / "reliability.png"),
            "per_subject": fig_per_subject(metrics, out / "per_subject.png")}
    b = fig_belief(result, "hierarchical" if "hierarchical" in result.priors else best, out / "belief.png")
    if b is not None:
        figs["belief"] = b
    fit_prior = "hierarchical" if "hierarchical" in result.full_fits else best
    t = fig_tables(result, fit_prior, out / "tables.png", truth)
    if t is not None:
        figs["tables"] = t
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
    return "" if se is None else f" ± {se:.{nd}f}"


def _ci(c, nd=3):
    return f"[{c[0]:.{nd}f}, {c[1]:.{nd}f}]"


def blocks(metrics: dict, figures: dict) -> list:
    """The report as blocks: ``("h", level, text)``, ``("p", text)``, ``("table", header, rows)``,
    ``("fig", name, path, caption)``."""
    m = metrics
    out = [("h", 1, "grasp-hbm: held-out-subject report")]
    cmp_ = m["comparison"]
    best = cmp_["best_prior"]
    bt = m["priors"][best]["trial"]
    refs = m.get("references", {})
    s = m.get("settings", {})
    sim = s.get("simulation", {})
    setup = (f"{m['trials']} trials from {len(m['subjects'])} subjects"
             + (f" (simulated: {sim.get('repetitions')} repetitions of every object x task x behaviour, "
                f"{sim.get('n_samples')} samples at 30 Hz, subject concentration kappa = {sim.get('kappa')}, "
                f"persistence {sim.get('persistence')})" if sim else "")
             + ". Every subject was classified while held out (leave-one-subject-out): the discretiser and "
             "every prior's tables were learnt from the other subjects only. Answers integrate the table "
             "uncertainty (posterior draws weighted by the grasp's own likelihood). Intervals are 90% "
             "bootstrap intervals that resample subjects (each with all its trials).")
    out.append(("p", setup))
    out.append(("h", 2, "Which prior won"))
    runner = cmp_["ranking"][1] if len(cmp_["ranking"]) > 1 else None
    text = (f"By held-out log loss of B (trial semantics; a proper score), the best prior is **{best}**: "
            f"log loss {_f(bt['log_loss_B'])} {_ci(bt['intervals']['log_loss_B'])}, accuracy "
            f"{_f(bt['accuracy_B'])} {_ci(bt['intervals']['accuracy_B'])}, ECE {_f(bt['ece_B'])} "
            f"{_ci(bt['intervals']['ece_B'])}.")
    if runner:
        d = cmp_["versus_best"][runner]
        text += (f" The runner-up, {runner}, has {_f(d['log_loss_B_excess'])} nats more log loss (paired 90% "
                 f"interval {_ci(d['log_loss_B_excess_interval'])}) and {_f(d['accuracy_B_deficit'])} lower "
                 f"accuracy ({_ci(d['accuracy_B_deficit_interval'])}).")
        worst = cmp_["ranking"][-1]
        dw = cmp_["versus_best"][worst]
        text += (f" The last, {worst}, is {_f(dw['log_loss_B_excess'])} nats behind "
                 f"({_ci(dw['log_loss_B_excess_interval'])}).")
        overlap = [p for p, dd in cmp_["versus_best"].items() if dd["log_loss_B_excess_interval"][0] <= 0]
        if overlap:
            text += (" The intervals of " + ", ".join(overlap) + " include zero: on this data they cannot be "
                     "told apart from the best.")
    out.append(("p", text))
    o, u, pl = refs.get("oracle_new_subject"), refs.get("own_tables"), refs.get("population_plugin", refs.get("oracle"))
    if o or pl:
        t2 = ""
        if o:
            t2 += (f"Oracle for a new subject (the exact posterior predictive under the simulator's true population "
                   f"tables and concentration kappa -- the best any learner can do for an unseen subject): accuracy "
                   f"{_f(o['accuracy_B'])}{_pm(o, 'accuracy_B')}, log loss {_f(o['log_loss_B'])}"
                   f"{_pm(o, 'log_loss_B')}, ECE {_f(o['ece_B'])}{_pm(o, 'ece_B')} (± its Monte Carlo error). ")
        if pl:
            t2 += (f"The population tables plugged in (ignoring how subjects differ): accuracy {_f(pl['accuracy_B'])}, "
                   f"log loss {_f(pl['log_loss_B'])}, ECE {_f(pl['ece_B'])}. ")
        if u:
            t2 += (f"Upper bound with each subject's own true tables (not reachable from other subjects): accuracy "
                   f"{_f(u['accuracy_B'])}, log loss {_f(u['log_loss_B'])}.")
        out.append(("p", t2.strip()))
    goals = m.get("goals", {})
    if goals:
        rows = []
        g1 = goals.get("best_prior_accuracy_B_within_2pp_of_oracle")
        if g1:
            rows.append([f"accuracy of B of the best prior within 2 pp of {g1.get('reference', 'the oracle')}",
                         f"{_f(g1['accuracy_B'])} vs {_f(g1['oracle_accuracy_B'])} (gap {g1['gap'] * 100:+.1f} "
                         f"± {g1.get('gap_mc_se', 0) * 100:.1f} pp)", "met" if g1["met"] else "not met"])
        g3 = goals.get("best_prior_log_loss_B_within_0.03_of_oracle")
        if g3:
            rows.append([f"log loss of B of the best prior within 0.03 of {g3.get('reference', 'the oracle')}",
                         f"{_f(g3['log_loss_B'])} vs {_f(g3['oracle_log_loss_B'])} (gap {g3['gap']:+.3f} "
                         f"± {g3.get('gap_mc_se', 0):.3f})", "met" if g3["met"] else "not met"])
        g2 = goals.get("hierarchical_ece_B_at_most_0.05")
        if g2:
            ci = m["priors"]["hierarchical"]["trial"]["intervals"]["ece_B"]
            h = m["priors"]["hierarchical"]["trial"]
            deb = (f"; debiased (L2) {_f(h['ece_debiased_B'])} {_ci(h['intervals']['ece_debiased_B'])}"
                   if "ece_debiased_B" in h else "")
            rows.append(["ECE of B <= 0.05 for the hierarchical prior",
                         f"{_f(g2['ece_B'])} ± {g2.get('ece_B_mc_se', 0):.3f} {_ci(ci)}{deb}",
                         "met" if g2["met"] else "not met"])
        out.append(("table", ["goal", "measured (± Monte Carlo error) [90% interval over subjects]", ""], rows))
        out.append(("p", "A goal's gap carries the Monte Carlo error of both answers (their table draws); the "
                         "bootstrap interval over subjects is the sampling error. Goals are reported, not tuned for: "
                         "the demo's seed and settings are fixed."))
    out.append(("h", 2, "Scores"))
    header = ["prior", "semantics", "accuracy B", "accuracy S", "log loss B", "Brier B", "ECE B",
              "time to decide (s)", "decided", "draws (ESS)"]
    rows = []
    for p, d in m["priors"].items():
        for sem in ("trial", "paper"):
            x = d[sem]
            rows.append([p, sem, f"{_f(x['accuracy_B'])}{_pm(x, 'accuracy_B')} {_ci(x['intervals']['accuracy_B'], 2)}",
                         _f(x["accuracy_S"]),
                         f"{_f(x['log_loss_B'])}{_pm(x, 'log_loss_B')} {_ci(x['intervals']['log_loss_B'], 2)}",
                         _f(x["brier_B"]), f"{_f(x['ece_B'])}{_pm(x, 'ece_B')} {_ci(x['intervals']['ece_B'], 2)}", _f(x["time_to_decision_s"], 2),
                         _f(x["decided_fraction"], 2), _f(x.get("effective_draws_median"), 0) if sem == "trial" else ""])
    for name, label in ((n, REFERENCE_LABELS[n]) for n, _ in REFERENCE_STYLES):
        if name in refs:
            x = refs[name]
            rows.append([label, "trial", _f(x["accuracy_B"]), _f(x["accuracy_S"]), _f(x["log_loss_B"]),
                         _f(x["brier_B"]), _f(x["ece_B"]), _f(x["time_to_decision_s"], 2), _f(x["decided_fraction"], 2), ""])
    out.append(("table", header, rows))
    out.append(("p", "Time to decide: median over the trials whose top P(B) passes 0.9 and stays above it to the end; "
                     "'decided' is the fraction of such trials. ESS: median effective number of table draws "
                     "carrying the final answer."))
    out.append(("h", 2, "Paper vs trial semantics"))
    eff = m["semantics_effect"]
    lines = []
    for p, e in eff.items():
        lines.append(f"{p}: accuracy {e['accuracy_B'] * 100:+.1f} pp, log loss {e['log_loss_B']:+.3f}, "
                     f"ECE {e['ece_B']:+.3f}")
    worse = [p for p, e in eff.items() if e["log_loss_B"] < 0]
    out.append(("p", "The paper's recursion (section 5) treats every sample as a full instance of the network and "
                     "carries only the posterior of B; it counts the object and task again at every sample and "
                     "lets S be re-decided per sample. The exact plate model (trial semantics) keeps one B and one "
                     "S per grasp. Trial minus paper, per prior: " + "; ".join(lines) + ". "
                + (f"The trial semantics has the lower log loss for {len(worse)} of {len(eff)} priors." if eff else "")))
    if "hierarchical" in m["priors"] and "mcmc_diagnostics" in m["priors"]["hierarchical"]:
        dg = m["priors"]["hierarchical"]["mcmc_diagnostics"]
        worst = max(v["r_hat_max"] for v in dg.values())
        ess = min(v["ess_bulk_min"] for v in dg.values())
        div = sum(v["divergences"] for v in dg.values())
        mc = s.get("mcmc", {})
        out.append(("h", 2, "MCMC of the hierarchical prior"))
        out.append(("p", f"{len(dg)} fits (one per held-out subject and one on all subjects) in one NUTS run, "
                         f"{mc.get('num_chains')} chains x {mc.get('num_warmup')} warmup + {mc.get('num_samples')} "
                         f"draws: worst R-hat {worst:.3f}, lowest bulk ESS {ess:.0f}, {div} divergences"
                         + (" (the package's thresholds are R-hat <= 1.01 and ESS >= 400; these short demo chains "
                            "miss them, so treat the hierarchical figures' third digit with care)."
                            if worst > 1.01 or ess < 400 else ".")))
    captions = {"priors": "Prior comparison on held-out subjects, with 90% intervals; lines: oracle and own-tables bound.",
                "belief": "Fig. 5 of the paper: belief in B and S along two held-out grasps, 90% band over table draws.",
                "tables": "Fig. 3 of the paper: learnt tables with 90% intervals; black bars: the true population tables.",
                "confusion": "Confusion of B after the last sample (trial semantics).",
                "reliability": "Reliability diagrams of B; the diagonal is perfect calibration.",
                "per_subject": "Accuracy of B per held-out subject."}
    out.append(("h", 2, "Figures"))
    for name in ("belief", "tables", "priors", "reliability", "confusion", "per_subject"):
        if name in figures:
            out.append(("fig", name, figures[name], captions[name]))
    if "timings_s" in m:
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


# ------------------------------------------------------------------------------------------------
# The report of any study (hbm.pipeline): every target of the study, every prior and semantics.


def study_figures(metrics: dict, out: Path) -> dict:
    """Figures of a study run: for each target, accuracy and log loss along the grasp
    (``along_<target>.png``), the best prior's confusion matrix (``confusion_<target>.png``) and
    reliability diagram (``reliability_<target>.png``)."""
    plt = _plt()
    out = Path(out)
    figs = {}
    best = metrics["comparison"]["best_prior"]
    sem0 = metrics["comparison"]["semantics"]
    for t in metrics["targets"]:
        fig, axes = plt.subplots(1, 2, figsize=(10, 3.4))
        for p, d in metrics["priors"].items():
            for sem, x in d.items():
                if not isinstance(x, dict) or t not in x:
                    continue
                c = x[t]["curve"]
                for ax, key in zip(axes, ("accuracy", "log_loss")):
                    ax.plot(c["fraction"], c[key], SEM_STYLE.get(sem, "-"), label=f"{p} ({sem})")
        for name, d in metrics.get("references", {}).items():
            c = d[t]["curve"]
            for ax, key in zip(axes, ("accuracy", "log_loss")):
                ax.plot(c["fraction"], c[key], "k:" if name == "own_tables" else "k--", lw=1, label=name)
        for ax, key in zip(axes, ("accuracy", "log loss (nats)")):
            ax.set_xlabel("fraction of the grasp seen")
            ax.set_ylabel(f"{key} of {t}")
        axes[1].legend(fontsize=7)
        fig.suptitle(f"{metrics['study']}: held-out answers about {t} along the grasp")
        fig.tight_layout()
        figs[f"along_{t}"] = _save(fig, out / f"along_{t}.png")
        states = metrics["states"][t]
        x = metrics["priors"][best][sem0][t]
        conf = np.asarray(x["confusion"], float)
        fig, ax = plt.subplots(figsize=(1.2 + 0.6 * len(states), 1.0 + 0.55 * len(states)))
        rows = conf / np.maximum(conf.sum(1, keepdims=True), 1)
        ax.imshow(rows, vmin=0, vmax=1, cmap="Blues")
        for i in range(len(states)):
            for j in range(len(states)):
                ax.text(j, i, int(conf[i, j]), ha="center", va="center", fontsize=8,
                        color="white" if rows[i, j] > 0.6 else "black")
        ax.set_xticks(range(len(states)))
        ax.set_xticklabels(states, rotation=40, ha="right", fontsize=8)
        ax.set_yticks(range(len(states)))
        ax.set_yticklabels(states, fontsize=8)
        ax.set_xlabel("answer after the last sample")
        ax.set_ylabel("truth")
        ax.set_title(f"{t}: {best} ({sem0})", fontsize=9)
        figs[f"confusion_{t}"] = _save(fig, out / f"confusion_{t}.png")
        rel = x["reliability"]
        fig, ax = plt.subplots(figsize=(3.8, 3.4))
        cnt = np.asarray(rel["count"])
        nz = cnt > 0
        ax.plot([0, 1], [0, 1], "k:", lw=1)
        ax.plot(np.asarray(rel["confidence"])[nz], np.asarray(rel["accuracy"])[nz], "o-")
        ax.set_xlabel("confidence of the top state")
        ax.set_ylabel("accuracy")
        ax.set_title(f"reliability of {t}: {best} ({sem0})", fontsize=9)
        figs[f"reliability_{t}"] = _save(fig, out / f"reliability_{t}.png")
    return figs


def study_blocks(metrics: dict, figures: dict) -> list:
    """The report of a study run as blocks (see :func:`blocks`); numbers from ``metrics``."""
    m = metrics
    cmp_ = m["comparison"]
    best, sem0, first = cmp_["best_prior"], cmp_["semantics"], cmp_["target"]
    folds = m["folds"]
    fold_text = {"loso": "every subject was held out in turn (leave-one-subject-out)",
                 "leave_label_out": f"every value of the label {folds.get('label')!r} was held out in turn",
                 "kfold": f"{folds.get('k')}-fold cross-validation over trials",
                 "given": f"the answers are for subject(s) {', '.join(folds.get('test_subjects') or [])}, "
                          f"held out of the fit"}[folds["kind"]]
    out = [("h", 1, f"grasp-hbm: study {m['study']}")]
    out.append(("p", f"{m['trials']} trials from {len(m['subjects'])} subjects; {fold_text}. The discretiser and "
                     f"every prior's tables were learnt from the training trials of each fold only; answers "
                     f"integrate the table uncertainty. Targets: {', '.join(m['targets'])}. Intervals are 90% "
                     f"bootstrap intervals that resample subjects (each with all its trials); ±x is the Monte "
                     f"Carlo standard error of the score (what more table draws would remove)."))
    x = m["priors"][best][sem0][first]
    out.append(("p", f"By held-out log loss of {first} ({sem0} semantics), the best prior is **{best}**: log loss "
                     f"{_f(x['log_loss'])} {_ci(x['intervals']['log_loss'])}, accuracy {_f(x['accuracy'])} "
                     f"{_ci(x['intervals']['accuracy'])}, ECE {_f(x['ece'])} {_ci(x['intervals']['ece'])}."))
    for t in m["targets"]:
        out.append(("h", 2, f"Target {t}"))
        head = ["prior", "semantics", "accuracy", "log loss", "ECE", "Brier", "acc. 25%", "acc. 50%", "acc. 75%",
                "time to decision (s)"]
        rows = []
        for p, d in m["priors"].items():
            for sem, y in d.items():
                if not isinstance(y, dict) or t not in y:
                    continue
                z = y[t]
                ag = z["along_grasp"]
                mc = z.get("mc_se", {})

                def cell(k, mc=mc, z=z):
                    s_ = f"{_f(z[k])} {_ci(z['intervals'][k])}" if k in z.get("intervals", {}) else _f(z[k])
                    return s_ + (f" ±{mc[k]:.3f}" if k in mc else "")

                rows.append([p, sem, cell("accuracy"), cell("log_loss"), cell("ece"), cell("brier"),
                             _f(ag["25%"]["accuracy"]), _f(ag["50%"]["accuracy"]), _f(ag["75%"]["accuracy"]),
                             _f(z["time_to_decision_s"], 2)])
        for name, d in m.get("references", {}).items():
            z = d[t]
            ag = z["along_grasp"]
            rows.append([f"*{name}* (reference)", "trial", _f(z["accuracy"]), _f(z["log_loss"]), _f(z["ece"]),
                         _f(z["brier"]), _f(ag["25%"]["accuracy"]), _f(ag["50%"]["accuracy"]),
                         _f(ag["75%"]["accuracy"]), _f(z["time_to_decision_s"], 2)])
        out.append(("table", head, rows))
        for kind, cap in (("along", f"accuracy and log loss of {t} after each fraction of the grasp, every prior"),
                          ("confusion", f"confusion matrix of {t}, best prior"),
                          ("reliability", f"reliability of {t}, best prior")):
            if f"{kind}_{t}" in figures:
                out.append(("fig", f"{kind}_{t}", figures[f"{kind}_{t}"], cap))
    if m.get("warnings"):
        out.append(("h", 2, "Warnings"))
        out += [("p", w) for w in m["warnings"]]
    return out


def write_study(out: Path, metrics: dict, figures: dict) -> tuple[Path, Path]:
    """``report.md`` and ``report.html`` of a study run in ``out``."""
    return _write_blocks(Path(out), study_blocks(metrics, figures))


__all__ = ["make_figures", "write", "blocks", "to_markdown", "to_html", "fig_priors", "fig_confusion",
           "fig_reliability", "fig_per_subject", "fig_belief", "fig_tables", "study_figures", "study_blocks",
           "write_study"]
