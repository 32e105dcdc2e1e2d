"""Time matters: Eq. 1 against the dynamic network on data whose levels persist.

For each ``--persistence-values`` rho: level sequences simulated from ``eq1_dynamic()`` with the
demo's population rows lifted along time (``features.simulate.default_population``; rho = 0
gives samples independent given the trial, where Eq. 1 is exact; a power or velocity level
lasts ~1/(1 - rho) samples otherwise), every subject x object x task x behaviour ``--reps``
times. Leave one subject out; every learner is trained on the other subjects' labelled trials
(P labelled, as in the demo; conjugate posterior mean under a uniform prior) and answers the
held-out subject's grasps from F1-F3, X, V, O and T (P hidden):

* ``eq1_trial``, ``eq1_paper`` -- Eq. 1, the plate model and the paper's recursion;
* ``eq1_tempered`` -- Eq. 1 (trial) with a likelihood exponent tau per sample, chosen inside
  the training subjects (leave one training subject out, held-out log loss of B at the grasp's
  end, over ``--taus``);
* ``eq1_dynamic`` -- the dynamic network (forward algorithm over P), posterior mean tables;
* ``eq1_dynamic_predictive`` -- the same with the table uncertainty integrated out:
  ``--draws`` conjugate posterior draws weighted by each grasp's own likelihood
  (``hbm.infer.predictive``); its Monte Carlo standard error of P(true B) is reported;
* ``oracle`` -- the dynamic network with the true tables: the Bayes answer when subjects do not
  differ (``--kappa inf``, the default; with a finite kappa it is only the population plug-in).

Baselines on the same folds and features (what the structure buys):

* ``naive_bayes`` -- every feature and label a child of B alone, no P (``hbm.networks.naive_bayes``);
* ``class_hmm`` -- one hidden Markov model per behaviour, ``--hmm-states`` hidden states, learnt by
  EM (``hbm.networks.class_hmm``; the E-step is the dynamic network's forward-backward);
* ``logistic`` -- multinomial logistic regression (scikit-learn, the optional extra
  ``grasp-hbm[baselines]``) on each grasp's level histograms so far plus O and T.

Scores of B after the last sample (accuracy, log loss, ECE) and the accuracy at 25/50/75% of the
grasp; each is the mean over ``--seeds`` simulations with its standard error over seeds, beside
the first seed's 90% cluster-bootstrap interval over subjects. The answers are exact given the
tables (plug-in), so they carry no Monte Carlo error of their own.

    python experiments/temporal.py --out out/temporal                 # ~3 min on 2 cores (193 s)
    python experiments/temporal.py --persistence-values 0 0.9 --seeds 0 --subjects 4 --reps 1
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from experiments._common import staged, write_json  # noqa: E402

LEARNERS = ("eq1_trial", "eq1_paper", "eq1_tempered", "eq1_dynamic", "eq1_dynamic_predictive", "oracle",
            "naive_bayes", "class_hmm", "logistic")
EVIDENCE = ("F1", "F2", "F3", "X", "V", "O", "T")
FRACTIONS = (0.25, 0.5, 0.75)


def _scores(probs, truth, subjects, rng, n_boot):
    from hbm import metrics

    last = probs[:, -1]
    out = {"accuracy": metrics.accuracy(last, truth), "log_loss": metrics.log_loss(last, truth),
           "ece": metrics.ece(last, truth)}
    n_t = probs.shape[1]
    for f in FRACTIONS:
        out[f"accuracy_at_{int(f * 100)}"] = metrics.accuracy(probs[:, max(int(round(f * n_t)) - 1, 0)], truth)
    if n_boot:
        out["interval"] = {k: metrics.interval(lambda i, k=k: fn(last[i], truth[i]), subjects, rng, n_boot)
                           for k, fn in (("accuracy", metrics.accuracy), ("log_loss", metrics.log_loss),
                                         ("ece", metrics.ece))}
    return out


def _answers(net, tables, ev, **options):
    import numpy as np

    from hbm import infer

    return np.asarray(infer.filter(net, tables, ev, "B", **options), np.float64)


def _choose_tau(static, data, subjects, taus):
    """The exponent with the least held-out log loss of B, leaving one training subject out."""
    import numpy as np

    from hbm import learn, metrics

    losses = np.zeros(len(taus))
    for s in sorted(set(subjects.tolist())):
        train, test = subjects != s, subjects == s
        tab = learn.conjugate(static, {k: v[train] for k, v in data.items()}).mean()
        ev = {k: data[k][test] for k in EVIDENCE}
        for i, tau in enumerate(taus):
            p = _answers(static, tab, ev, semantics="trial", temper=tau)
            losses[i] += metrics.log_loss(p[:, -1], data["B"][test]) * test.sum()
    return float(taus[int(np.argmin(losses))]), (losses / len(subjects)).tolist()


def _histograms(data, idx, names=("F1", "F2", "F3", "X", "V"), cards=(3, 3, 3, 3, 2)):
    """Each grasp's level proportions over its first t samples, for every t, plus one-hot O and
    T: ``(trials, time, features)``."""
    import numpy as np

    parts = []
    for n, k in zip(names, cards):
        onehot = np.eye(k)[data[n][idx]]                       # (trials, time, k)
        parts.append(np.cumsum(onehot, axis=1) / np.arange(1, onehot.shape[1] + 1)[None, :, None])
    n_t = data[names[0]].shape[1]
    for n in ("O", "T"):
        parts.append(np.repeat(np.eye(2)[data[n][idx]][:, None], n_t, axis=1))
    return np.concatenate(parts, axis=-1)


def _logistic(data, train, test):
    """Multinomial logistic regression on the histograms: P(B) after every sample of the test
    grasps; None without scikit-learn."""
    import numpy as np

    try:
        from sklearn.linear_model import LogisticRegression
    except ImportError:
        return None
    h_train, h_test = _histograms(data, train), _histograms(data, test)
    model = LogisticRegression(max_iter=2000).fit(h_train[:, -1], data["B"][train])
    n, n_t, f = h_test.shape
    out = model.predict_proba(h_test.reshape(n * n_t, f)).reshape(n, n_t, -1)
    full = np.zeros((n, n_t, 4))
    full[..., model.classes_] = out
    return full


def run_one(rho, seed, args):
    """One simulation at persistence ``rho``: every learner's held-out answers and scores."""
    import jax
    import numpy as np

    from features import simulate
    from hbm import fit, infer, learn, networks

    dyn = networks.eq1_dynamic()
    static = networks.eq1()
    nb = networks.naive_bayes(static, "B", drop=("P",))
    hmm = networks.class_hmm(static, "B", drop=("P", "S"), hidden_states=args.hmm_states)
    pop = simulate.default_population(dyn, persistence=rho)
    names = tuple(f"s{i + 1}" for i in range(args.subjects))
    sim = simulate.draw_levels(dyn, pop, jax.random.fold_in(jax.random.key(seed), int(round(rho * 1000))), names,
                               args.reps, args.samples, args.kappa, design=("B", "O", "T"))
    ds = sim.levels
    data = {n: np.asarray(ds[n].values, np.int32) for n in dyn.names}
    subjects = np.asarray(ds["subject"].values).astype(str)
    probs = {k: np.zeros((len(subjects), args.samples, 4)) for k in LEARNERS}
    taus, hmm_converged, mc_se = [], [], []
    for s in names:
        train, test = subjects != s, subjects == s
        d_train = {k: v[train] for k, v in data.items()}
        ev = {k: data[k][test] for k in EVIDENCE}
        t_static = learn.conjugate(static, d_train).mean()
        t_dyn = learn.conjugate(dyn, d_train).mean()
        tau, _ = _choose_tau(static, d_train, subjects[train], args.taus)
        taus.append(tau)
        probs["eq1_trial"][test] = _answers(static, t_static, ev, semantics="trial")
        probs["eq1_paper"][test] = _answers(static, t_static, ev, semantics="paper")
        probs["eq1_tempered"][test] = _answers(static, t_static, ev, semantics="trial", temper=tau)
        probs["eq1_dynamic"][test] = _answers(dyn, t_dyn, ev)
        if args.draws:
            draws = learn.conjugate(dyn, d_train).sample(jax.random.fold_in(jax.random.key(seed), 11), args.draws)
            pred = infer.predictive(dyn, draws, ev, "B")
            probs["eq1_dynamic_predictive"][test] = np.asarray(pred.mean, np.float64)
            truth_b = data["B"][test]
            mc_se.extend(np.asarray(pred.se)[np.arange(len(truth_b)), -1, truth_b].tolist())
        else:
            probs.pop("eq1_dynamic_predictive", None)
        probs["oracle"][test] = _answers(dyn, {k: np.asarray(v, np.float32) for k, v in pop.items()}, ev)
        probs["naive_bayes"][test] = _answers(nb, learn.conjugate(nb, {k: d_train[k] for k in nb.names}).mean(), ev,
                                              semantics="trial")
        em = fit.em(hmm, {k: d_train[k] for k in hmm.names if k != "H"}, jax.random.fold_in(jax.random.key(seed), 7),
                    "uniform", latent=("H",), n_iter=args.hmm_iterations)
        probs["class_hmm"][test] = _answers(hmm, em.tables, ev)
        hmm_converged.append(bool(em.converged))
        lr = _logistic(data, train, test)
        if lr is None:
            probs.pop("logistic", None)
        else:
            probs["logistic"][test] = lr
    rng = np.random.default_rng(seed)
    scores = {k: _scores(p, data["B"], subjects, rng, args.bootstrap if seed == args.seeds[0] else 0)
              for k, p in probs.items()}
    return scores, {"taus": taus, "hmm_converged": hmm_converged, "mc_se_true_b": mc_se}


def main(argv=None) -> dict:
    import numpy as np

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--persistence-values", type=float, nargs="+", default=[0.0, 0.5, 0.8, 0.9, 0.95])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--subjects", type=int, default=6)
    ap.add_argument("--reps", type=int, default=2, help="repetitions of every object x task x behaviour")
    ap.add_argument("--samples", type=int, default=90, help="samples per grasp (30 Hz)")
    ap.add_argument("--kappa", type=float, default=float("inf"), help="subject concentration (inf: no subject "
                                                                        "differences, the oracle is Bayes)")
    ap.add_argument("--taus", type=float, nargs="+", default=[1.0, 0.5, 0.3, 0.2, 0.1, 0.05, 0.03, 0.02, 0.01])
    ap.add_argument("--bootstrap", type=int, default=500, help="cluster-bootstrap resamples (first seed)")
    ap.add_argument("--hmm-states", type=int, default=3, help="hidden states of each class's HMM")
    ap.add_argument("--draws", type=int, default=400, help="posterior table draws of eq1_dynamic_predictive "
                                                           "(0: leave it out)")
    ap.add_argument("--hmm-iterations", type=int, default=50, help="EM iterations of the class HMMs")
    ap.add_argument("--out", type=Path, help="directory for temporal.json and temporal.png")
    ap.add_argument("--force", action="store_true")
    args = ap.parse_args(argv)
    if args.subjects < 3:
        ap.error("--subjects must be >= 3 (tempering is chosen by leaving one training subject out)")
    folder = staged(args.out, args.force) if args.out is not None else None

    result = {"settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
              "learners": list(LEARNERS), "persistence": {}}
    keys = ["accuracy", "log_loss", "ece"] + [f"accuracy_at_{int(f * 100)}" for f in FRACTIONS]
    print(f"{'rho':>5s} {'learner':22s} " + " ".join(f"{k:>17s}" for k in keys) + "   tau chosen")
    for rho in args.persistence_values:
        runs = [run_one(rho, seed, args) for seed in args.seeds]
        row = {}
        learners = [k for k in LEARNERS if k in runs[0][0]]
        result["learners"] = learners
        for learner in learners:
            vals = {k: np.array([r[0][learner][k] for r in runs]) for k in keys}
            se = {k: float(v.std(ddof=1) / np.sqrt(len(v))) if len(v) > 1 else float("nan") for k, v in vals.items()}
            row[learner] = {"mean": {k: float(v.mean()) for k, v in vals.items()}, "se_over_seeds": se,
                            "per_seed": {k: v.tolist() for k, v in vals.items()},
                            "interval_first_seed": runs[0][0][learner].get("interval")}
        taus = [t for r in runs for t in r[1]["taus"]]
        row["eq1_tempered"]["taus"] = taus
        conv = [c for r in runs for c in r[1]["hmm_converged"]]
        row["class_hmm"]["em_converged"] = f"{sum(conv)}/{len(conv)}"
        se = np.array([x for r in runs for x in r[1]["mc_se_true_b"]])
        if "eq1_dynamic_predictive" in row and se.size:
            row["eq1_dynamic_predictive"]["mc_se_true_b"] = {"median": float(np.median(se)),
                                                             "q95": float(np.quantile(se, 0.95)),
                                                             "max": float(se.max())}
        result["persistence"][f"{rho:g}"] = row
        for learner in learners:
            m, e = row[learner]["mean"], row[learner]["se_over_seeds"]
            extra = f"   {np.median(taus):g} (median)" if learner == "eq1_tempered" else ""
            if learner == "class_hmm":
                extra = f"   EM converged {row[learner]['em_converged']}"
            if "mc_se_true_b" in row[learner]:
                extra = f"   MC se of P(true B): median {row[learner]['mc_se_true_b']['median']:.4f}, " \
                        f"95% {row[learner]['mc_se_true_b']['q95']:.4f}"
            print(f"{rho:5.2f} {learner:22s} " + " ".join(f"{m[k]:8.3f} +-{e[k]:6.3f}" for k in keys) + extra,
                  flush=True)
    dyn, ora = "eq1_dynamic", "oracle"
    goals = {}
    for rho, row in result["persistence"].items():
        goals[rho] = {"ece_dynamic": row[dyn]["mean"]["ece"],
                      "log_loss_gap_to_oracle": row[dyn]["mean"]["log_loss"] - row[ora]["mean"]["log_loss"]}
    result["goals"] = {"per_persistence": goals,
                       "ece_dynamic_le_0.05_everywhere": all(g["ece_dynamic"] <= 0.05 for g in goals.values()),
                       "log_loss_within_0.05_of_oracle_everywhere":
                           all(g["log_loss_gap_to_oracle"] <= 0.05 for g in goals.values())}
    print("goal: eq1_dynamic ECE of B <= 0.05 at every persistence:",
          "met" if result["goals"]["ece_dynamic_le_0.05_everywhere"] else "NOT met",
          "| log loss within 0.05 nats of the oracle:",
          "met" if result["goals"]["log_loss_within_0.05_of_oracle_everywhere"] else "NOT met")
    if folder is not None:
        with folder as d:
            write_json(d / "temporal.json", result)
            _figure(result, d / "temporal.png")
        print(f"wrote {args.out / 'temporal.json'} and temporal.png")
    return result


def _figure(result, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    rhos = [float(r) for r in result["persistence"]]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for ax, key, label in zip(axes, ("accuracy", "log_loss", "ece"), ("accuracy of B", "log loss of B (nats)",
                                                                     "ECE of B")):
        for learner in result["learners"]:
            m = [result["persistence"][r][learner]["mean"][key] for r in result["persistence"]]
            e = [result["persistence"][r][learner]["se_over_seeds"][key] for r in result["persistence"]]
            ax.errorbar(rhos, m, yerr=np.nan_to_num(e), marker="o", capsize=3, label=learner)
        ax.set_xlabel("persistence rho")
        ax.set_title(label)
        if key == "log_loss":
            ax.set_yscale("log")
    axes[0].legend(fontsize=8)
    fig.suptitle("held-out subjects, B after the last sample; mean +- se over seeds")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    import hbm.cache

    hbm.cache.enable()
    main()
