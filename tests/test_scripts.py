"""Every experiment script runs with tiny arguments, so none silently rots (the benchmark
scripts: tests/test_benchmarks.py; two files, so that the test processes can share them out)."""

import json

import pytest

from experiments import quickstart


def test_quickstart_tiny(tmp_path):
    out = tmp_path / "qs"
    r = quickstart.main(["--train-trials", "40", "--test-trials", "20", "--samples", "5",
                         "--draws", "4", "--out", str(out)])
    assert (out / "belief.png").stat().st_size > 0
    saved = json.loads((out / "results.json").read_text())
    assert saved["trial"]["accuracy_B"] == r["trial"]["accuracy_B"]
    assert 0 <= r["oracle_trial"]["accuracy_B"] <= 1


def test_quickstart_refuses_non_empty_out_and_unknown_prior(tmp_path, capsys):
    (tmp_path / "keep.txt").write_text("user data")
    with pytest.raises(SystemExit) as e:
        quickstart.main(["--out", str(tmp_path)])
    assert e.value.code == 2 and "not empty" in capsys.readouterr().err
    assert (tmp_path / "keep.txt").read_text() == "user data"
    with pytest.raises(SystemExit) as e:
        quickstart.main(["--prior", "flat", "--train-trials", "4", "--test-trials", "4"])
    assert e.value.code == 2 and "unknown prior 'flat'" in capsys.readouterr().err


def test_pooling_checks_tiny(tmp_path):
    import warnings

    from experiments import pooling_checks

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = pooling_checks.main(["--subjects", "3", "--reps", "1", "--samples", "5", "--chains", "2",
                                 "--warmup", "20", "--draws", "20", "--held-out", "1",
                                 "--json", str(tmp_path / "checks.json")])
    assert 0 <= r["recovery"]["coverage90_theta"] <= 1
    assert r["new_subject"]["trials"] == 16
    assert json.loads((tmp_path / "checks.json").read_text())["latent"]["em_max_abs_error"] >= 0


def test_latent_power_experiment_tiny():
    from experiments import latent_power

    r = latent_power.main(["--seeds", "0", "--subjects", "2", "--reps", "1", "--samples", "15", "--priors",
                           "uniform", "--bootstrap", "20"])
    assert set(r["results"]) == {"P labelled / uniform", "P latent / uniform"}


def test_rhat_noise_experiment_tiny():
    """Perfectly mixed chains: the worst R-hat of many entries falls as draws grow."""
    from experiments import rhat_noise

    r = rhat_noise.main(["--draws", "40", "400", "--phi", "0", "--entries", "300", "--repeats", "3"])
    few, many = r["rows"]
    assert few["draws"] == 40 and many["draws"] == 400
    assert 1.0 < many["max_rhat_mean"] < few["max_rhat_mean"]


def test_structure_experiment_generator_wins_tiny(tmp_path):
    """BDeu evidence picks the structure that generated the data, dynamic ones included."""
    from experiments import structure

    r = structure.main(["--trials", "16", "--samples", "30", "--seeds", "2", "--out", str(tmp_path / "s")])
    assert set(r["generators"]) == set(structure.candidates())
    for gen, row in r["generators"].items():
        assert row["wins"] == 2, gen
    saved = json.loads((tmp_path / "s" / "structure.json").read_text())
    assert saved["all_won"] is True


def test_temporal_experiment_tiny(tmp_path):
    """Eq. 1 against the dynamic network on persistent levels: runs, writes, and shows Eq. 1's
    overconfidence where levels last (its log loss far above the oracle's at rho = 0.9)."""
    from experiments import temporal

    out = tmp_path / "t"
    r = temporal.main(["--persistence-values", "0", "0.9", "--seeds", "0", "--subjects", "3", "--reps", "1",
                       "--samples", "40", "--bootstrap", "20", "--draws", "20", "--out", str(out)])
    assert (out / "temporal.png").stat().st_size > 0
    saved = json.loads((out / "temporal.json").read_text())
    assert set(saved["persistence"]) == {"0", "0.9"}
    high = r["persistence"]["0.9"]
    assert set(high) == set(temporal.LEARNERS)
    assert all(t in r["settings"]["taus"] for t in high["eq1_tempered"]["taus"])
    assert 0 <= high["eq1_dynamic_predictive"]["mc_se_true_b"]["median"] < 0.5
    assert high["eq1_trial"]["mean"]["log_loss"] > high["oracle"]["mean"]["log_loss"] + 0.5
    lo, hi = high["eq1_trial"]["interval_first_seed"]["accuracy"]
    assert lo <= hi


def test_motion_experiment_tiny(tmp_path):
    """Velocity levels that last are recovered from the raw streams (each feature >= 0.97), and
    both learners' coverage of the true population entries is reported per table."""
    from experiments import motion

    r = motion.main(["--seeds", "0", "--velocity-persistence", "0.9", "--subjects", "2", "--reps", "1",
                     "--warmup", "20", "--draws", "20", "--out", str(tmp_path / "m")])
    (run,) = r["runs"]
    assert all(run["recovery"][n] >= 0.97 for n in ("F1", "F2", "F3", "X", "V")), run["recovery"]
    assert set(run["coverage"]) == {"eq1 (independent samples)", "eq1 + V lag (the generator)"}
    # the entries counted: Eq. 1's sample-level tables, and the lag axis (<start>, slow, fast) on V's
    static, lagged = (run["coverage"][k]["entries"] for k in ("eq1 (independent samples)", "eq1 + V lag (the generator)"))
    assert static == 110 and lagged == 110 + 2 * 16
    assert json.loads((tmp_path / "m" / "motion.json").read_text())["summary"]["rho=0.9"]
    tiny = ["--seeds", "0", "--subjects", "2", "--reps", "1", "--warmup", "5", "--draws", "5"]
    for bad in (["--out", str(tmp_path / "m")],                    # not empty: never overwritten
                ["--out", str(tmp_path / "m" / "motion.json")],    # a file
                ["--velocity-persistence", "0.9", "0.9"],          # a run counted twice
                ["--velocity-persistence", "1.0"]):
        with pytest.raises(SystemExit):
            motion.main(tiny + bad)


def test_predictive_error_experiment_tiny(tmp_path, capsys):
    """experiments/predictive_error.py end to end on 3 held-out grasps: every estimator asked for,
    the particle filter under each resampling share asked for (docs/results.md), the JSON it
    writes, the package's resampling left as it was; a share outside [0, 1] refused."""
    import math
    import warnings

    from experiments import predictive_error
    from hbm import particles

    out = tmp_path / "pe.json"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")    # a tiny budget: grasps above their targets (BudgetWarning)
        predictive_error.main(["--seeds", "0", "--subjects", "3", "--reps", "1", "--samples", "20",
                               "--draws", "16", "--mcmc-warmup", "40", "--mcmc-draws", "10",
                               "--estimators", "particles", "adaptive", "--resample-below", "0.5", "0",
                               "--target-se", "0.05", "--oracle-target-se", "0.02", "--replicates", "2",
                               "--reference-factor", "2", "--grasps", "3", "--out", str(out)])
    assert particles.RESAMPLE_BELOW == 0.0
    seed = json.loads(out.read_text())["seeds"][0]
    assert seed["grasps"] == 3
    printed = capsys.readouterr().out
    for name in ("hierarchical", "oracle_new_subject"):
        for est in ("particles", "adaptive"):
            for share in (0.5, 0.0):
                x = seed[name][f"{est}@{share:g}"]
                assert x["resample_below"] == share
                assert all(math.isfinite(v) for v in x["abs_error_vs_reference"].values())
                assert math.isfinite(x["rms_z_with_reference_error"]) and x["seconds_per_run"] > 0
                assert f"{name:18s} {est}@{share:g}" in printed
    settings = json.loads(out.read_text())["settings"]
    assert (settings["subjects"], settings["samples"], settings["mcmc_warmup"]) == (3, 20, 40)
    with pytest.raises(SystemExit) as e:
        predictive_error.main(["--resample-below", "1.5"])
    assert e.value.code == 2 and "a share in [0, 1]" in capsys.readouterr().err
    for bad, said in ((["--subjects", "1"], "--subjects must be at least 2, got 1"),   # nothing left to train on
                      (["--grasps", "-1"], "--grasps must be at least 0, got -1"),
                      (["--replicates", "0"], "--replicates must be at least 1, got 0")):
        with pytest.raises(SystemExit) as e:
            predictive_error.main(bad)
        assert e.value.code == 2 and said in capsys.readouterr().err
