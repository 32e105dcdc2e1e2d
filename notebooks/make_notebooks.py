"""Writes the example notebooks (stored without outputs; the test suite executes them).

    python notebooks/make_notebooks.py      # regenerate after editing the cells below
"""

from pathlib import Path

import nbformat as nbf

HERE = Path(__file__).resolve().parent


def md(s):
    return nbf.v4.new_markdown_cell(s.strip())


def code(s):
    return nbf.v4.new_code_cell(s.strip())


SETUP = code("""
import sys, pathlib
# run from a checkout without installing: make the package importable
root = pathlib.Path.cwd() if (pathlib.Path.cwd() / "hbm").exists() else pathlib.Path.cwd().parent
sys.path.insert(0, str(root))
import hbm.cache
hbm.cache.enable()  # compiled programs kept for the next run (GRASP_HBM_CACHE=off: not)
import jax, numpy as np
""")
PLOTS = "import matplotlib.pyplot as plt\n"

NOTEBOOKS = {
    "01-quickstart": [
        md("""
# 01 - Quick start: the network of Eq. 1, learning, and belief along a grasp

The paper's hierarchical Bayesian network ties the index finger's force levels F1..F3, its flexure X
and the hand velocity V to the object O, task T, power level P, success S and behaviour B. Here we
draw "true" tables, simulate labelled demonstrations, learn the tables (exact conjugate posterior)
and ask P(B, S | evidence) after every sample of a new grasp. Small settings: runs in seconds.
"""),
        SETUP,
        code(PLOTS + """
from hbm import networks, sample, learn, infer
from features.simulate import default_population

net = networks.eq1()
print(net)
print("P's table has shape", net.table_shape("P"), "= (|B|, |S|, |O|, |T|, |P|)")
truth = {n: np.asarray(t, np.float32) for n, t in default_population(net).items()}
"""),
        md("Simulate 200 labelled training grasps (every behaviour equally often) and 50 test grasps of 30 samples (1 s at 30 Hz)."),
        code("""
k_train, k_test, k_draws = jax.random.split(jax.random.key(0), 3)
train = sample.ancestral(net, truth, k_train, 200, 30, fixed={"B": np.arange(200) % 4})
test = sample.ancestral(net, truth, k_test, 50, 30)
post = learn.conjugate(net, train, "bdeu")        # exact: Dirichlet(prior + counts) on every row
print({n: np.round(np.asarray(post.mean()[n]), 2).tolist() for n in ("F1",)})
"""),
        md("""
Belief after each sample under both query semantics: **trial** is the exact plate model (one B and S
per grasp); **paper** is section 5's recursion, where each posterior becomes the next prior.
"""),
        code("""
evidence = {n: test[n] for n in ("F1", "F2", "F3", "X", "V", "O", "T")}
for semantics in ("paper", "trial"):
    p = np.asarray(infer.filter(net, post.mean(), evidence, ("B", "S"), semantics=semantics))
    acc = np.mean(p[:, -1].sum(-1).argmax(-1) == test["B"])
    print(f"{semantics:5s} semantics: accuracy of B after the last sample {acc:.2f}")
print("X cannot inform B or S given O and T:", infer.informative(net, ("B", "S"), ("F1", "X", "V", "O", "T")))
"""),
        md("Honest uncertainty: posterior table draws, each weighted by how well it explains this grasp (`infer.predictive`), give a band around the belief."),
        code("""
draws = post.sample(k_draws, 200)
one = {n: v[:1] for n, v in evidence.items()}
pred = infer.predictive(net, draws, one, ("B",), keep_draws=True)
lo, hi = pred.interval(0.9)
t = np.arange(30) / 30
fig, ax = plt.subplots(figsize=(6, 3))
for b, label in enumerate(net["B"].states):
    ax.plot(t, pred.mean[0, :, b], label=label)
    ax.fill_between(t, lo[0, :, b], hi[0, :, b], alpha=0.2)
ax.set(xlabel="time (s)", ylabel="P(B | samples so far)", title=f"true: {net['B'].states[test['B'][0]]}")
ax.legend(fontsize=7);
"""),
        md("Next: `02-features` (raw sensor streams to these discrete features), `03-priors-and-pooling`, `04-uncertainty-on-held-out-subjects`. From a shell, `grasp-hbm demo --out DIR` runs the whole study."),
    ],
    "02-features": [
        md("""
# 02 - Features: from raw Tekscan, CyberGlove and camera streams to F1..F3, X, V

Simulated raw demonstrations (tactile pressure of 360 cells at 100 Hz, 22 glove joints at 90 Hz,
3-D hand position at 30 Hz with dropouts), resampled onto a 30 Hz grid, turned into the paper's
features and discretised with edges fitted on training trials only.
"""),
        SETUP,
        code(PLOTS + """
import tempfile
from hbm import networks
from features import simulate, data, extract

net = networks.eq1()
pop = simulate.default_population(net)
levels = simulate.simulate_levels(net, pop, jax.random.key(1), subjects=("s1", "s2"), repetitions=1,
                                  n_samples=60, kappa=50.0)
raw = simulate.render(levels, jax.random.key(2))
trial = raw[0]
print(len(raw), "trials;", trial.trial_id, trial.subject, trial.object, trial.task, trial.behaviour, trial.success)
print({name: (s.values.shape, round(s.rate, 1)) for name, s in trial.streams.items()})
"""),
        code("""
fig, axes = plt.subplots(1, 3, figsize=(12, 3))
tl = raw.tactile_layout
axes[0].plot(trial.streams["tactile"].time, trial.streams["tactile"].values[:, tl.cells("index_distal")].mean(1))
axes[0].set(title="index distal region (F1): mean pressure", xlabel="s", ylabel="kPa")
axes[1].plot(trial.streams["glove"].time, trial.streams["glove"].values[:, raw.glove_layout.columns("index")])
axes[1].set(title="index finger joints (X)", xlabel="s", ylabel="degrees")
axes[2].plot(trial.streams["position"].time, trial.streams["position"].values)
axes[2].set(title="hand position (gaps: lost tracking)", xlabel="s", ylabel="m");
"""),
        md("Resample, extract and discretise. The discretiser is fitted on subject s1 only and applied unchanged to s2, as for a held-out subject."),
        code("""
fs_train, disc = extract.extract(raw.select(subjects=["s1"]))
fs, _ = extract.extract(raw, discretiser=disc)
print("edges:", {k: np.round(v, 3).tolist() for k, v in disc.edges.items()})
print(fs)
print("recovery of the simulated levels:", {k: round(v, 4) for k, v in simulate.recovery(levels, fs).items()})
"""),
        md("Datasets and discretisers round-trip through documented files (NetCDF + JSON, never pickle); saving never overwrites."),
        code("""
with tempfile.TemporaryDirectory() as d:
    data.save(raw, f"{d}/dataset")
    again = data.load(f"{d}/dataset")
    disc.save(f"{d}/discretiser.json")
    same = extract.Discretiser.load(f"{d}/discretiser.json")
    print(len(again), "trials reloaded; discretiser equal:", same.edges == disc.edges)
    try:
        data.save(raw, f"{d}/dataset")
    except Exception as e:
        print("refused:", e)
"""),
    ],
    "03-priors-and-pooling": [
        md("""
# 03 - Priors and pooling

Every conditional table has a Dirichlet prior. The pooled priors (uniform, Jeffreys, BDeu, K2,
informative) give exact conjugate posteriors; the hierarchical prior lets each subject have its own
tables around population tables, `theta_s ~ Dirichlet(kappa * mu)`, fitted with NUTS in NumPyro. A
new subject's tables are then drawn from `Dirichlet(kappa * mu)`. Tiny settings (a few MCMC draws):
expect a convergence warning, which names its figures.
"""),
        SETUP,
        code(PLOTS + """
import warnings
from hbm import networks, learn, fit, priors
from features import simulate

net = networks.eq1()
pop = simulate.default_population(net)
subjects = ("s1", "s2", "s3")
lv = simulate.simulate_levels(net, pop, jax.random.key(0), subjects=subjects, repetitions=2, n_samples=30, kappa=20.0)
data = {v: lv[v].values.astype(np.int32) for v in net.names}
print(lv.sizes, "; pseudo-counts of P's first row under each prior:")
for name in ("uniform", "jeffreys", "bdeu", "k2", "informative"):
    print(f"  {name:12s}", priors.get(name).concentration(net)["P"][0, 0, 0, 0])
"""),
        code("""
pooled = {name: learn.conjugate(net, data, name) for name in ("uniform", "jeffreys", "bdeu", "k2")}
for name, post in pooled.items():
    print(f"{name:9s} log marginal likelihood {post.log_marginal_likelihood():10.1f}")
"""),
        code("""
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    hier = fit.fit(net, data, "hierarchical", key=jax.random.key(1), subjects=lv["subject"].values,
                   num_warmup=100, num_samples=100, num_chains=2, progress=False)
print([str(w.message)[:120] for w in caught if issubclass(w.category, fit.ConvergenceWarning)])
print(hier.diagnostics())
"""),
        md("Pooling in one picture: F1 given strong power -- each subject's posterior, the population, and a new subject's predictive, against the truth."),
        code("""
k = net["P"].states.index("strong")
fig, ax = plt.subplots(figsize=(7, 3))
rows = {s: np.asarray(hier.tables(s)["F1"])[:, k] for s in subjects}
rows["population mu"] = np.asarray(hier.population()["F1"])[:, k]
rows["new subject"] = np.asarray(hier.tables(key=jax.random.key(2))["F1"])[:, k]
for i, (label, d) in enumerate(rows.items()):
    ax.errorbar(np.arange(3) + i * 0.12, d.mean(0), yerr=d.std(0), fmt="o", capsize=2, label=label)
ax.plot(np.arange(3) + 0.3, pop["F1"][k], "k_", ms=20, mew=2, label="true population")
ax.set_xticks(np.arange(3) + 0.3); ax.set_xticklabels(net["F1"].states)
ax.set(ylabel="P(F1 | P=strong)"); ax.legend(fontsize=7, ncol=2);
"""),
        md("Posteriors save to NetCDF (ArviZ InferenceData, labelled dims) and load back; any of them gives table draws through `fit.table_draws`."),
        code("""
import tempfile, pathlib
with tempfile.TemporaryDirectory() as d:
    hier.save(pathlib.Path(d) / "hier.nc"); pooled["bdeu"].save(pathlib.Path(d) / "bdeu.nc")
    for f in ("hier.nc", "bdeu.nc"):
        p = fit.load_posterior(pathlib.Path(d) / f)
        print(f, type(p).__name__, {n: a.shape for n, a in fit.table_draws(p, jax.random.key(3), 50).items() if n == "F1"})
"""),
    ],
    "04-uncertainty-on-held-out-subjects": [
        md("""
# 04 - Uncertainty on held-out subjects

Leave-one-subject-out: every subject is classified while held out, with the discretiser and the
tables learnt from the others -- the paper's study file (`hbm/studies/paper.toml`) run by
`hbm.pipeline.run`. The answers integrate the table uncertainty; three references put the scores
in context: the exact new-subject predictive under the true population tables and concentration
(`oracle_new_subject`), those tables plugged in, and each subject's own tables (a bound). This is
what `grasp-hbm demo` does at full size; here with tiny settings.
"""),
        SETUP,
        code("""
from hbm import evaluation, pipeline, report
sim = evaluation.simulate(jax.random.key(0), subjects=3, repetitions=1, n_samples=30, kappa=50.0)
items = evaluation.continuous_features(sim.dataset)
res = evaluation.loso(sim.network, items, jax.random.key(1), priors=("uniform", "hierarchical"),
                      population=sim.population, subject_tables=sim.subject_tables, kappa=50.0, n_draws=100,
                      new_subject_draws=400, oracle_draws=400,
                      mcmc={"num_warmup": 60, "num_samples": 60, "num_chains": 2}, progress=False)
m = pipeline.scores(res, np.random.default_rng(0), n_boot=100)
for prior in res.priors:
    for sem in ("trial", "paper"):
        x = m["priors"][prior][sem]["B"]
        print(f"{prior:12s} {sem:5s} accuracy of B {x['accuracy']:.3f} ± {x['mc_se']['accuracy']:.3f} "
              f"{np.round(x['intervals']['accuracy'], 3)}  log loss {x['log_loss']:.3f}  ECE {x['ece']:.3f}")
for name in ("oracle_new_subject", "population_plugin", "own_tables"):
    print(f"{name:18s} accuracy of B {m['references'][name]['B']['accuracy']:.3f}")
"""),
        md("The scores carry two errors: `± x` is the Monte Carlo standard error (what more evaluations would remove), the interval is over subjects resampled. The study's goals (`[goals]` in `hbm/studies/paper.toml`) are read against the new-subject oracle:"),
        code("""
for name, g in m["goals"].items():
    print(name, {k: (round(v, 3) if isinstance(v, float) else v) for k, v in g.items() if k not in ("interval", "ece_debiased_interval")})
"""),
        md("Reliability and per-subject accuracy, and the belief along the study's example grasps with bands over the weighted table draws (Fig. 5 of the paper, where such grasps exist in this small sample)."),
        code("""
import tempfile, pathlib
from IPython.display import Image, display
d = pathlib.Path(tempfile.mkdtemp())
figs = report.make_figures(res, m, d, sim.population)
for name in ("reliability_B", "per_subject", "belief", "tables"):
    if name in figs:
        display(Image(filename=str(figs[name])))
"""),
        md("The same report that `grasp-hbm demo` writes: Markdown and a self-contained HTML file."),
        code("""
md_path, html_path = report.write(d, m, figs)
print(md_path.read_text()[:1200])
"""),
    ],
    "05-your-own-recordings": [
        md("""
# 05 -- Your own recordings: from CSV files to a held-out report

A study is declared, not coded: the rig (sensors and channels), the features (source, channels,
reduction, discretiser), the network, where each variable comes from, the targets, the folds and
the priors -- one TOML file (`docs/studies.md`). Here: a glove of 8 flex sensors at 40 Hz, no
pressure, no position, no task; the class is the grasp type (5 classes); the network is our own.
We write the study file, make CSV files as a recording system would export them (simulated from
the study's own declaration, since we ship no recordings), and run it end to end.
"""),
        SETUP,
        md("The study file. Everything below reads only this declaration."),
        code('''
import tempfile, pathlib
from hbm import study as hs
work = pathlib.Path(tempfile.mkdtemp())
text = (hs.STUDY_DIR / "flex_glove.toml").read_text()
(work / "my_study.toml").write_text(text)
st = hs.load(work / "my_study.toml")
print(text[:1500])
print(st.network.describe())
print("evidence at query time:", st.evidence, "| targets:", st.targets)
'''),
        md("Recordings as CSV: `metadata.csv` (trial, subject and any label columns) and one file per trial and stream (`time` and the channel columns). Here they are simulated from the study (3 subjects, every grasp type twice, short grasps of 0.4 s so that the answers are not all certain) and written with `features.data.to_csv`."),
        code('''
from features import simulate, data as fd
sim = simulate.simulate_study(st, jax.random.key(0), subjects=3, repetitions=2, n_samples=16)
csv_dir = fd.to_csv(sim.dataset, work / "csv")
print((csv_dir / "metadata.csv").read_text()[:200])
first = sorted(p for p in csv_dir.iterdir() if p.is_dir())[0]
print((first / "flex.csv").read_text()[:300])
'''),
        md("Import them with the study's rig: columns are matched by name, labels kept as they are, and every error names the file, line and column."),
        code('''
recordings = fd.from_csv(csv_dir, st.rig)
print(len(recordings), "trials; subjects", recordings.subjects, "; labels", recordings.labels)
'''),
        md("The whole held-out evaluation: features per trial, for each left-out subject a discretiser fitted on the others, every prior learnt from them, the grasp type answered after every sample with the table uncertainty integrated out. The true tables of the simulation give two references."),
        code('''
from hbm import pipeline
res = pipeline.run(st, recordings, jax.random.key(1), priors=("uniform", "bdeu"),
                   truth={"population": sim.population, "subjects": sim.subject_tables}, full_fit=True)
m = pipeline.scores(res, np.random.default_rng(0), n_boot=200)
for prior, d in m["priors"].items():
    g = d["trial"]["grasp"]
    print(f"{prior:8s} accuracy {g['accuracy']:.3f} {np.round(g['intervals']['accuracy'], 3)}  "
          f"log loss {g['log_loss']:.3f}  at 25% of the grasp {g['along_grasp']['25%']['accuracy']:.3f}")
for name, d in m["references"].items():
    print(f"{name:18s} accuracy {d['grasp']['accuracy']:.3f}")
'''),
        md("The report: accuracy and log loss along the grasp, the confusion matrices, the belief along the study's example grasps (`[report.examples]`), the learnt tables against the true ones, and `report.md` / a self-contained `report.html` -- what `grasp-hbm run` writes."),
        code('''
from IPython.display import Image, display
from hbm import report
figs = report.make_figures(res, m, work, sim.population)
for name in ("along_grasp", "confusion_grasp", "belief", "tables"):
    if name in figs:
        display(Image(filename=str(figs[name])))
md_path, html_path = report.write(work, m, figs)
print(md_path.read_text()[:800])
'''),
        md("From the command line the same is two commands: `grasp-hbm simulate --study flex_glove --csv --out DATA` (or your own CSV folder) and `grasp-hbm run my_study.toml --data DATA --out RUN`."),
    ],
    "06-time-and-calibration": [
        md("""
# 06 - Time and calibration: a dynamic network for correlated samples

Eq. 1 treats the ~30 samples a second of a grasp as independent given B, S, O and T. Real levels
last: a velocity or force level holds for hundreds of milliseconds. Counted as fresh evidence,
each correlated sample makes the answer more certain than the data warrant. Here: the dynamic
network `eq1_dynamic()` (P and V persistent), data simulated from it, and the same held-out
question answered by Eq. 1, by Eq. 1 tempered, and by the dynamic network. Small settings.
"""),
        SETUP,
        code(PLOTS + """
from hbm import networks, tables, sample, learn, infer, metrics
from features.simulate import default_population

dyn = networks.eq1_dynamic()
print(dyn.describe())
print("P's table:", dyn.table_shape("P"), "-- its first axis is P at the previous sample, with <start> last")
"""),
        md("True tables: the demo's rows lifted along time with persistence 0.9 (every sample's marginal is unchanged; a level now lasts ~10 samples or more)."),
        code("""
truth = {n: np.asarray(t, np.float32) for n, t in default_population(dyn, persistence=0.9).items()}
k_train, k_test = jax.random.split(jax.random.key(0))
train = sample.ancestral(dyn, truth, k_train, 320, 60, fixed={"B": np.arange(320) % 4})
test = sample.ancestral(dyn, truth, k_test, 200, 60)
print("V changes level in", round(float((test["V"][:, 1:] != test["V"][:, :-1]).mean()), 3), "of consecutive samples")
"""),
        md("Learn both structures from the same labelled data (conjugate, exact), and compare their evidence: the BDeu marginal likelihood prefers the structure that generated the data."),
        code("""
eq1 = networks.eq1()
post_dyn = learn.conjugate(dyn, train, "bdeu")
post_eq1 = learn.conjugate(eq1, train, "bdeu")
print("log evidence: eq1_dynamic", round(post_dyn.log_marginal_likelihood()), " eq1", round(post_eq1.log_marginal_likelihood()))
"""),
        md("Answers for the test grasps with P hidden. Eq. 1 tempered: each sample's likelihood raised to tau -- chosen here on the training data's own log loss over a grid (the experiment script `experiments/temporal.py` chooses it on held-out training subjects instead)."),
        code("""
evidence = {n: test[n] for n in ("F1", "F2", "F3", "X", "V", "O", "T")}
train_ev = {n: train[n] for n in evidence}
taus = [1.0, 0.3, 0.1, 0.05, 0.02]
loss = [metrics.log_loss(np.asarray(infer.filter(eq1, post_eq1.mean(), train_ev, "B", semantics="trial", temper=t))[:, -1],
                         train["B"]) for t in taus]
tau = taus[int(np.argmin(loss))]
answers = {
    "eq1 (trial)": infer.filter(eq1, post_eq1.mean(), evidence, "B", semantics="trial"),
    f"eq1 tempered (tau={tau:g})": infer.filter(eq1, post_eq1.mean(), evidence, "B", semantics="trial", temper=tau),
    "eq1_dynamic": infer.filter(dyn, post_dyn.mean(), evidence, "B"),
    "true tables": infer.filter(dyn, truth, evidence, "B"),
}
for name, p in answers.items():
    last = np.asarray(p)[:, -1]
    print(f"{name:24s} accuracy {metrics.accuracy(last, test['B']):.3f}  log loss {metrics.log_loss(last, test['B']):.3f}"
          f"  ECE {metrics.ece(last, test['B']):.3f}")
"""),
        md("Reliability of the answer after the last sample: Eq. 1's confidence runs far ahead of its accuracy; the dynamic network's does not."),
        code("""
fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
for name, p in answers.items():
    r = metrics.reliability(np.asarray(p)[:, -1], test["B"])
    ok = np.asarray(r["count"]) > 0
    axes[0].plot(np.asarray(r["confidence"])[ok], np.asarray(r["accuracy"])[ok], "o-", label=name)
axes[0].plot([0.25, 1], [0.25, 1], "k--", lw=0.8)
axes[0].set(xlabel="confidence", ylabel="accuracy", title="reliability, B after the last sample")
axes[0].legend(fontsize=7)
t = np.arange(60) / 30
for name, p in answers.items():
    axes[1].plot(t, np.asarray(p)[0, :, test["B"][0]], label=name)
axes[1].set(xlabel="time (s)", ylabel="P(true B | samples so far)", title="one test grasp")
fig.tight_layout();
"""),
        md("""
## The same question as a study: your network, tempering and baselines, held out

A study file carries all of it without code: `hbm/studies/flex_glove_dynamic.toml` is the flex-glove
study (8 flex channels, 5 grasp types, no Eq. 1 variable) with each finger's level depending on its
previous level. Below: data simulated from it with lasting levels, then three studies on the same
trials, leave one subject out -- the static network, the static network tempered (`temper = "auto"`:
the exponent chosen in each fold on its training subjects), with the baselines beside it, and the
dynamic network. From a shell: `grasp-hbm run flex_glove_dynamic --data DIR --out RUN`.
"""),
        code("""
import dataclasses
from hbm import study as hstudy, pipeline
from features.simulate import simulate_study

dynamic = hstudy.load("flex_glove_dynamic")
static = hstudy.load("flex_glove")
small = {"bootstrap": 50}
sim = simulate_study(dynamic, jax.random.key(1), subjects=3, repetitions=1, n_samples=40, persistence=0.9)
runs = {
    "static": dataclasses.replace(static, priors=("uniform",), inference=small),
    "static, temper auto": dataclasses.replace(static, priors=("uniform",), inference={**small, "temper": "auto"},
                                               baselines=("naive_bayes", "logistic")),
    "dynamic": dataclasses.replace(dynamic, priors=("uniform",), inference=small),
}
scored = {}
for name, st in runs.items():
    res = pipeline.run(st, sim.dataset, jax.random.key(2), progress=False, say=lambda msg: None)
    scored[name] = (res, pipeline.scores(res, np.random.default_rng(0)))
for name, (res, m) in scored.items():
    rows = [(name, m["priors"]["uniform"]["trial"]["grasp"])] + [(f"  baseline {b}", v["grasp"]) for b, v in m.get("baselines", {}).items()]
    for label, g in rows:
        print(f"{label:28s} accuracy {g['accuracy']:.2f} {np.round(g['intervals']['accuracy'], 2)}  log loss {g['log_loss']:.2f}  ECE {g['ece']:.2f}")
print("tempering chosen per fold:", {f: v["tau"] for f, v in scored["static, temper auto"][0].settings["tempering"]["uniform"].items()})
"""),
        md("Small data (3 subjects, 15 grasps): the intervals are wide, so read the log loss and ECE, where counting correlated samples as independent shows most. The measured comparison over seeds is in `docs/studies.md`; the full level-code comparison (persistence 0 to 0.95, seeds, baselines) is `python experiments/temporal.py --out DIR`, with results in `docs/results.md`."),
    ],
}


def main():
    for name, cells in NOTEBOOKS.items():
        nb = nbf.v4.new_notebook()
        nb["cells"] = cells
        nb["metadata"]["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
        nbf.write(nb, HERE / f"{name}.ipynb")
        print("wrote", HERE / f"{name}.ipynb")


if __name__ == "__main__":
    main()
