"""Time and comparison through the study layer, on the second study's rig: the flex glove with each
finger's level depending on its previous level (``hbm/studies/flex_glove_dynamic.toml``),
simulated with lasting levels, written to CSV and run through the command line -- next to the
static flex-glove study on the same files."""

import json

import numpy as np
import pytest

from hbm import cli

SIM = ["--subjects", "3", "--reps", "2", "--samples", "40", "--persistence", "0.9", "--seed", "0"]
FAST = ["--priors", "uniform", "--bootstrap", "30", "--no-progress"]


def _variant(tmp_path, study: str, name: str, old: str, new: str):
    """A user's own study file: a shipped one with one piece of its text replaced."""
    from hbm.study import STUDY_DIR

    text = (STUDY_DIR / f"{study}.toml").read_text()
    assert old in text
    path = tmp_path / f"{name}.toml"
    path.write_text(text.replace(old, new))
    return path


def _little_latent(tmp_path, study: str):
    """``study`` with the little finger not measured: its variable declared latent."""
    from hbm.study import STUDY_DIR

    lines = [x for x in (STUDY_DIR / f"{study}.toml").read_text().splitlines() if not x.startswith("little = {")]
    path = tmp_path / f"{study}_latent.toml"
    path.write_text("\n".join(lines).replace('targets = ["grasp"]', 'targets = ["grasp"]\nlatent = ["little"]'))
    return path


def _run(path, data, out, *options) -> dict:
    """``grasp-hbm run`` without references (FAST unless options are given); its metrics."""
    assert cli.main(["run", str(path), "--data", str(data), "--out", str(out), *(options or FAST), "--truth",
                     "none"]) == 0
    return json.loads((out / "metrics.json").read_text())


@pytest.fixture(scope="module")
def persistent_csv(tmp_path_factory):
    data = tmp_path_factory.mktemp("dyn") / "data"
    assert cli.main(["simulate", "--study", "flex_glove_dynamic", "--csv", *SIM, "--out", str(data)]) == 0
    return data


@pytest.fixture(scope="module")
def runs(persistent_csv, tmp_path_factory):
    """Both studies on the same CSV files (the static study without the truth file, whose
    tables have lag axes that its network does not have)."""
    out = {}
    for study, truth in (("flex_glove_dynamic", []), ("flex_glove", ["--truth", "none"])):
        out[study] = tmp_path_factory.mktemp(study) / "run"
        assert cli.main(["run", study, "--data", str(persistent_csv), "--out", str(out[study]), *FAST, *truth]) == 0
    return {k: json.loads((v / "metrics.json").read_text()) | {"_dir": v} for k, v in out.items()}


def test_the_truth_of_a_dynamic_study_has_lag_axes(persistent_csv):
    truth = json.loads((persistent_csv / "truth.json").read_text())
    thumb = np.asarray(truth["population"]["thumb"])
    assert thumb.shape == (5, 4, 3)  # grasp x thumb[t-1] (3 levels + <start>) x thumb
    # persistence 0.9: a level stays with probability >= 0.9 (the <start> rows do not persist)
    stay = thumb[:, np.arange(3), np.arange(3)]
    assert np.all(stay >= 0.9 - 1e-6) and np.all(thumb[:, 3].max(-1) < 0.99)


def test_a_dynamic_study_runs_from_csv_with_exact_answers(runs):
    m = runs["flex_glove_dynamic"]
    for name in ("report.html", "report.md", "predictions.nc", "posteriors/uniform.nc", "belief.png", "tables.png"):
        assert (m["_dir"] / name).stat().st_size > 0, name
    g = m["priors"]["uniform"]["trial"]["grasp"]
    assert np.isfinite(g["log_loss"]) and 0 <= g["accuracy"] <= 1
    # every lagged parent is observed (the finger one sample back): exact, like the static study
    assert g["mc_se"]["accuracy"] < 1e-9 and g["mc_se"]["log_loss"] < 1e-9
    assert set(m["references"]) == {"population_plugin", "own_tables", "oracle_new_subject"}
    assert m["references"]["oracle_new_subject"]["grasp"]["mc_se"]["log_loss"] < 1e-9
    assert not any("effective table draws" in w for w in m.get("warnings", []))


def test_on_lasting_levels_the_static_network_is_overconfident(runs):
    """The same CSV files, the same features and folds: counting 40 correlated samples as
    independent, the static chain's held-out log loss is far worse than the dynamic network's
    (measured on three simulation seeds: 8.9 / 10.4 / 3.5 nats against 3.2 / 2.5 / 1.4). With 20
    training grasps and a uniform prior on four times as many rows, the dynamic network is not
    more accurate (0.27 / 0.57 / 0.67 against 0.53 / 0.50 / 0.67; the oracle 0.80 / 0.80 / 1.00),
    so only the log loss is asserted."""
    dyn = runs["flex_glove_dynamic"]["priors"]["uniform"]["trial"]["grasp"]
    static = runs["flex_glove"]["priors"]["uniform"]["trial"]["grasp"]
    assert not runs["flex_glove"].get("references")  # --truth none
    assert dyn["log_loss"] < static["log_loss"] - 1.0


def test_what_a_dynamic_study_cannot_do_is_one_line(persistent_csv, tmp_path, capsys):
    assert cli.main(["run", "flex_glove", "--data", str(persistent_csv), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert "table 'thumb' has shape (5, 4, 3)" in err and len(err.strip().splitlines()) == 1
    latent = _little_latent(tmp_path, "flex_glove_dynamic")
    assert cli.main(["run", str(latent), "--data", str(persistent_csv), "--out", str(tmp_path / "r"),
                     "--priors", "hierarchical"]) == 2
    err = capsys.readouterr().err
    assert "with a latent chain is not built yet" in err and len(err.strip().splitlines()) == 1
    bad = _variant(tmp_path, "flex_glove_dynamic", "paper_semantics", 'semantics = ["trial"]',
                   'semantics = ["paper", "trial"]')
    assert cli.main(["run", str(bad), "--data", str(persistent_csv), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert "[semantics]" in err and "dynamic" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "r").exists()


def test_tempering_chosen_in_each_fold_corrects_the_static_network(persistent_csv, runs, tmp_path):
    """``temper = "auto"``: in each fold the exponent is chosen on the training subjects alone
    (leave one out), reported per fold, and the tempered static network is far less
    overconfident than the untempered one on the same files."""
    mine = _variant(tmp_path, "flex_glove", "tempered", "[inference]\n", "[inference]\ntemper = \"auto\"\n")
    out = tmp_path / "run"
    m = _run(mine, persistent_csv, out)
    chosen = m["settings"]["tempering"]["uniform"]
    assert sorted(chosen) == ["s1", "s2", "s3"]
    for fold in chosen.values():
        grid = fold["inner_log_loss"]
        assert set(grid) == {f"{t:g}" for t in m["settings"]["temper_grid"]}
        assert fold["tau"] < 1 and grid[f"{fold['tau']:g}"] == min(grid.values())
    tempered = m["priors"]["uniform"]["trial"]["grasp"]["log_loss"]
    assert tempered < runs["flex_glove"]["priors"]["uniform"]["trial"]["grasp"]["log_loss"] - 1.0
    assert "Tempering" in (out / "report.md").read_text()


def test_baselines_stand_next_to_the_network_and_survive_rescoring(persistent_csv, tmp_path, capsys):
    mine = _variant(tmp_path, "flex_glove", "baselines", 'semantics = ["trial"]',
                    'semantics = ["trial"]\nbaselines = ["naive_bayes", "class_hmm", "logistic"]')
    out = tmp_path / "run"
    m = _run(mine, persistent_csv, out)
    assert sorted(m["baselines"]) == ["class_hmm", "logistic", "naive_bayes"]
    for b in m["baselines"].values():
        g = b["grasp"]
        assert 0 <= g["accuracy"] <= 1 and np.isfinite(g["log_loss"]) and g["intervals"]["log_loss"][0] <= g["log_loss"]
        assert set(g["along_grasp"]) == {"25%", "50%", "75%", "100%"}
    conv = m["settings"]["baseline_notes"]["class_hmm"]
    assert sorted(conv) == ["s1", "s2", "s3"] and all(isinstance(f["em_converged"]["grasp"], bool) for f in conv.values())
    assert "## Baselines" in (out / "report.md").read_text()
    import xarray as xr

    with xr.open_dataset(out / "predictions.nc", engine="h5netcdf") as ds:
        p = ds["baseline_logistic"].values
    valid = np.isfinite(p).all(axis=-1)
    np.testing.assert_allclose(p[valid].sum(-1), 1.0, atol=1e-5)
    (out / "metrics.json").unlink()
    assert cli.main(["evaluate", "--run", str(out), "--bootstrap", "20"]) == 0
    again = json.loads((out / "metrics.json").read_text())
    for b in m["baselines"]:
        assert again["baselines"][b]["grasp"]["accuracy"] == m["baselines"][b]["grasp"]["accuracy"]
    capsys.readouterr()
    mine = _variant(tmp_path, "flex_glove", "svm", 'semantics = ["trial"]', 'semantics = ["trial"]\nbaselines = ["svm"]')
    assert cli.main(["run", str(mine), "--data", str(persistent_csv), "--out", str(tmp_path / "r2")]) == 2
    assert "[baselines] unknown baseline(s) ['svm']" in capsys.readouterr().err


def test_baseline_answers_of_several_targets_are_the_product_of_their_own(rng, key):
    """With two targets a baseline's joint answer is the product of its per-target answers:
    each target's marginal is that baseline's answer about it alone."""
    import dataclasses

    from hbm import baselines, study as hs

    st = hs.paper()
    st = dataclasses.replace(st, priors=("uniform",), semantics=("trial",), examples=(), goals={})
    net = st.network
    n, t = 12, 6
    data = {v: rng.integers(0, net[v].card, (n, t) if net.plate(v) == "sample" else n) for v in net.names}
    mask = np.ones((n, t), bool)
    ev = {v: data[v][:4] for v in st.evidence}
    joint, _ = baselines.answers("naive_bayes", st, data, mask, ev, mask[:4], key)
    assert joint.shape == (4, t, 4, 2)
    np.testing.assert_allclose(joint.sum((-1, -2)), 1.0, atol=1e-5)
    for target, axis in (("B", -1), ("S", -2)):
        alone = dataclasses.replace(st, targets=(target,), goals={})
        one, _ = baselines.answers("naive_bayes", alone, data, mask, ev, mask[:4], key)
        np.testing.assert_allclose(joint.sum(axis), one, atol=1e-5)


def test_the_hierarchical_prior_on_a_labelled_dynamic_network(persistent_csv, tmp_path):
    """Nothing latent: the subjects' transition counts are sufficient statistics, so the
    hierarchical model (all folds in one NUTS run) and its new-subject answers are the static
    code's -- exact given each posterior draw (every lag observed)."""
    out = tmp_path / "run"
    assert cli.main(["run", "flex_glove_dynamic", "--data", str(persistent_csv), "--out", str(out), "--priors",
                     "hierarchical", "--warmup", "20", "--draws", "20", "--chains", "1", "--new-subject-draws", "60",
                     "--bootstrap", "20", "--no-progress"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    g = m["priors"]["hierarchical"]["trial"]["grasp"]
    assert np.isfinite(g["log_loss"]) and 0 <= g["accuracy"] <= 1
    assert sorted(m["mcmc_diagnostics"]) == ["all", "s1", "s2", "s3"]
    assert m["mcmc_diagnostics"]["s1"]["r_hat_max"] is None  # one chain: undefined, not NaN (and no warning)
    assert (out / "posteriors" / "hierarchical.nc").stat().st_size > 0


def test_given_folds_and_latent_pooled_priors_write_a_run(persistent_csv, tmp_path):
    """Two paths an outside review found broken: folds "given" (the untested trials' answers were
    left NaN and failed the finiteness check) and a latent variable with pooled priors (the EM
    point estimate had no file to save; at alpha = 1 its zeros made held-out grasps impossible)."""
    given = _variant(tmp_path, "flex_glove", "given", '[folds]\nkind = "loso"',
                     '[folds]\nkind = "given"\ntest_subjects = ["s3"]')
    m = _run(given, persistent_csv, tmp_path / "given")
    assert m["subjects"] == ["s3"] and m["trials"] == 10
    out = tmp_path / "latent"
    m = _run(_little_latent(tmp_path, "flex_glove"), persistent_csv, out, "--priors", "uniform", "bdeu", "--bootstrap",
             "20", "--no-progress")
    for p in ("uniform", "bdeu"):
        assert np.isfinite(m["priors"][p]["trial"]["grasp"]["log_loss"])
    assert not (out / "posteriors" / "bdeu.nc").exists()  # EM point estimates are not posteriors


def test_leaving_out_the_targets_own_label_is_named(persistent_csv, tmp_path):
    mine = _variant(tmp_path, "flex_glove", "by_grasp", '[folds]\nkind = "loso"',
                    '[folds]\nkind = "leave_label_out"\nlabel = "grasp"')
    warned = [w for w in _run(mine, persistent_csv, tmp_path / "run")["warnings"] if "which is target 'grasp'" in w]
    assert len(warned) == 1 and "absent from its training trials" in warned[0]
