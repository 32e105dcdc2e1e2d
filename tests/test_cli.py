"""The command-line tool and the experiment scripts, end to end on tiny settings."""

import json
import re

import numpy as np
import pytest

from experiments import compare_priors, coverage, loso, paper_figures, semantics
from hbm import cli

TINY_SIM = ["--subjects", "3", "--reps", "1", "--samples", "20"]
TINY_MCMC = ["--warmup", "40", "--draws", "30", "--chains", "2"]
# the tiny budgets' adaptive targets: looser than the demo's, so that few grasps rerun
TINY_TARGETS = ["--target-se", "0.05", "--oracle-target-se", "0.02"]


@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo") / "run"
    rc = cli.main(["demo", "--out", str(out), *TINY_SIM, *TINY_MCMC, "--priors", "uniform", "hierarchical",
                   "--table-draws", "40", "--new-subject-draws", "80", "--oracle-draws", "200", "--bootstrap", "30",
                   *TINY_TARGETS, "--no-progress"])
    assert rc == 0
    return out


def test_demo_writes_every_output(demo_dir):
    for name in ("metrics.json", "report.html", "report.md", "predictions.nc", "truth.json", "study.json",
                 "priors.png", "belief.png", "tables.png", "confusion_B.png", "reliability_B.png", "along_S.png",
                 "per_subject.png", "posteriors/uniform.nc", "posteriors/hierarchical.nc"):
        assert (demo_dir / name).stat().st_size > 0, name
    settings = json.loads((demo_dir / "metrics.json").read_text())["settings"]
    assert (settings["target_se"], settings["oracle_target_se"]) == (0.05, 0.02)   # the adaptive budgets, recorded
    from hbm.pipeline import load_run

    r = load_run(demo_dir)   # each target's own marginal error, kept where the particle filter gave it
    for where in (("hierarchical", "trial"), "oracle_new_subject"):
        se_b = r.marginal_se[where]["B"]
        assert se_b.shape == r.probs[("hierarchical", "trial")].shape[:2] + (4,) and np.isfinite(se_b).any(), where
    m = json.loads((demo_dir / "metrics.json").read_text())
    assert m["kind"] == "grasp-hbm-metrics" and m["study"] == "paper" and m["targets"] == ["B", "S"]
    for prior in ("uniform", "hierarchical"):
        for sem in ("paper", "trial"):
            for t in ("B", "S"):
                x = m["priors"][prior][sem][t]
                for k in ("accuracy", "log_loss", "brier", "ece", "ece_debiased", "time_to_decision_s",
                          "per_subject", "intervals", "mc_se", "along_grasp", "confusion"):
                    assert k in x, (prior, sem, t, k)
                assert 0 <= x["accuracy"] <= 1 and np.isfinite(x["log_loss"])
                assert sorted(x["per_subject"]) == ["s1", "s2", "s3"]
    assert set(m["references"]) == {"oracle_new_subject", "population_plugin", "own_tables"}
    assert m["reference"] == "oracle_new_subject"
    assert m["comparison"]["best_prior"] in ("uniform", "hierarchical") and m["comparison"]["target"] == "B"
    assert set(m["goals"]) == {"accuracy", "log_loss", "ece"} and m["goals"]["ece"]["prior"] == "hierarchical"
    g = m["goals"]["accuracy"]
    ref = m["references"]["oracle_new_subject"]["B"]["accuracy"]
    assert g["gap"] == pytest.approx(ref - m["priors"][g["prior"]]["trial"]["B"]["accuracy"])
    assert set(m["semantics_effect"]["by_prior"]) == {"uniform", "hierarchical"}
    assert set(m["mcmc_diagnostics"]) == {"s1", "s2", "s3", "all"}
    html = (demo_dir / "report.html").read_text()
    assert html.count("data:image/png;base64,") >= 8
    assert not re.search(r'src="(?!data:)', html)  # self-contained: no external images
    md = (demo_dir / "report.md").read_text()
    assert "Which prior won" in md and "oracle" in md and "| goal |" in md and "Scores of S" in md


def test_demo_run_folder_is_a_study_run(demo_dir):
    """The demo writes the same run folder as 'grasp-hbm run': the study, the answers with their
    Monte Carlo errors, the belief bands of the study's example grasps and the fits on all
    subjects read back as they were."""
    from hbm import pipeline

    res = pipeline.load_run(demo_dir)
    assert res.study.name == "paper" and res.priors == ("uniform", "hierarchical")
    assert set(res.fits) == {"uniform", "hierarchical"} and res.fits["hierarchical"].hierarchical
    assert set(res.references) == {"oracle_new_subject", "population_plugin", "own_tables"}
    for name, j in res.examples.items():
        want = dict(dict(res.study.examples)[name])
        assert res.trial_ids[j].startswith(res.subjects[j]) and want["behaviour"] == res.study.network["B"].states[
            res.truth["B"][j]]
        lo, hi = res.bands[name][("hierarchical", "trial")]["B"]
        p = res.probs[("hierarchical", "trial")][j].sum(-1)
        ok = res.mask[j]
        assert lo.shape == p.shape and np.all(lo[ok] <= hi[ok] + 1e-6)
    assert np.isfinite(res.mc_se[("hierarchical", "trial")][res.mask]).all()


def test_demo_refuses_non_empty_output_and_bad_priors(tmp_path, capsys):
    keep = tmp_path / "keep.txt"
    keep.write_text("user data")
    assert cli.main(["demo", "--out", str(tmp_path)]) == 2
    assert "not empty" in capsys.readouterr().err
    assert keep.read_text() == "user data"
    assert cli.main(["demo", "--out", str(tmp_path / "new"), "--priors", "flat"]) == 2
    err = capsys.readouterr().err
    assert "unknown prior 'flat'" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "new").exists()


def test_demo_lasting_option_is_checked_before_anything_is_written(tmp_path, capsys):
    for args, needle in ((["--lasting", "V=1.5"], "RHO in [0, 1)"), (["--lasting", "V"], "expected VAR=RHO"),
                         (["--lasting", "B=0.5"], "not sample-level variables"),
                         (["--lasting", "V=0.5", "V=0.6"], "given twice"),
                         (["--lasting", "V=0.5", "--persistence", "0.3"], "two models")):
        assert cli.main(["demo", "--out", str(tmp_path / "new"), *args]) == 2, args
        err = capsys.readouterr().err.strip()
        assert needle in err and len(err.splitlines()) == 1, (args, err)
        assert not (tmp_path / "new").exists()


def test_every_subcommand_has_help(capsys):
    for sub in ("simulate", "features", "fit", "classify", "evaluate", "report", "demo"):
        with pytest.raises(SystemExit) as e:
            cli.main([sub, "--help"])
        assert e.value.code == 0
        assert "usage: grasp-hbm " + sub in capsys.readouterr().out


def test_help_and_option_errors_import_nothing_heavy():
    """``--help`` and a bad option answer before numpy, JAX, NumPyro or xarray are imported (issue 12)."""
    import subprocess
    import sys

    probe = (
        "import sys\n"
        "from hbm import cli\n"
        "for argv in (['--help'], ['demo', '--help'], ['run', '--help'], ['demo', '--bogus'],\n"
        "             ['demo', '--out', 'x', '--priors', 'flat'], ['fit', '--features', 'f.nc']):\n"
        "    try:\n"
        "        cli.main(argv)\n"
        "    except SystemExit:\n"
        "        pass\n"
        "heavy = sorted(m for m in ('numpy', 'jax', 'numpyro', 'xarray', 'matplotlib', 'arviz') if m in sys.modules)\n"
        "print('HEAVY', heavy)\n"
    )
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True).stdout
    assert "HEAVY []" in out, out


def test_pipeline_of_subcommands_and_bad_input(tmp_path, capsys):
    data, feat, post, run = tmp_path / "data", tmp_path / "f.nc", tmp_path / "bdeu.nc", tmp_path / "run"
    assert cli.main(["simulate", "--out", str(data), *TINY_SIM]) == 0
    assert (data / "dataset.nc").exists() and (data / "truth.json").exists()
    assert cli.main(["features", "--data", str(data), "--out", str(feat), "--exclude", "s3"]) == 0
    from features.spec import Discretiser

    assert Discretiser.load(feat).method == "range"  # the discretiser travels inside the features file
    assert cli.main(["fit", "--features", str(feat), "--prior", "bdeu", "--exclude", "s3", "--out", str(post)]) == 0
    assert cli.main(["classify", "--posterior", str(post), "--features", str(feat), "--subjects", "s3",
                     "--out", str(run), "--draws", "20"]) == 0
    assert cli.main(["evaluate", "--run", str(run), "--bootstrap", "20"]) == 0
    m = json.loads((run / "metrics.json").read_text())
    assert m["subjects"] == ["s3"] and "bdeu" in m["priors"]
    assert cli.main(["report", "--run", str(run), "--bootstrap", "20"]) == 0
    assert (run / "report" / "report.html").exists()
    # one posterior's answers: the report does not claim they are held out (the run cannot know)
    text = (run / "report" / "report.md").read_text()
    assert "answers of one fitted posterior" in text and "held-out log loss" not in text
    capsys.readouterr()

    before = post.read_bytes()
    cases = [
        (["fit", "--features", str(feat), "--prior", "bogus", "--out", str(tmp_path / "x.nc")], "unknown prior 'bogus'"),
        (["fit", "--features", str(feat), "--prior", "bdeu", "--out", str(post)], "exists"),
        (["classify", "--posterior", str(post), "--features", str(feat), "--subjects", "s9",
          "--out", str(tmp_path / "r2")], "'s9'"),
        (["features", "--data", str(tmp_path / "nowhere"), "--out", str(tmp_path / "g.nc")], "nowhere"),
        (["classify", "--posterior", str(tmp_path / "missing.nc"), "--features", str(feat),
          "--out", str(tmp_path / "r3")], "missing.nc"),
        (["evaluate", "--run", str(run)], "exists"),
        (["report", "--run", str(tmp_path / "norun")], "norun"),
    ]
    (tmp_path / "garbage.nc").write_text("not netcdf")
    cases.append((["classify", "--posterior", str(tmp_path / "garbage.nc"), "--features", str(feat),
                   "--out", str(tmp_path / "r4")], "garbage.nc"))
    cases.append((["classify", "--posterior", str(post), "--features", str(tmp_path / "garbage.nc"),
                   "--out", str(tmp_path / "r5")], "garbage.nc"))
    for argv, needle in cases:
        assert cli.main(argv) == 2, argv
        err = capsys.readouterr().err.strip()
        assert needle in err and len(err.splitlines()) == 1, (argv, err)
    assert post.read_bytes() == before
    for r in ("r2", "r3", "r4", "r5"):
        assert not (tmp_path / r).exists()


def test_demo_seeds_reproduces_the_demo_of_its_seed(tmp_path, demo_dir):
    """experiments/demo_seeds.py runs the very demo of each seed: seed 0 with the fixture's
    settings gives the fixture's goals, to the last digit (randomness only from the seed)."""
    from experiments import demo_seeds

    args = [*TINY_SIM, *TINY_MCMC, "--priors", "uniform", "hierarchical", "--table-draws", "40",
            "--new-subject-draws", "80", "--oracle-draws", "200", "--bootstrap", "30", *TINY_TARGETS]
    r = demo_seeds.main(["--seeds", "0", "--out", str(tmp_path / "s"), "--demo-args", *args])
    want = json.loads((demo_dir / "metrics.json").read_text())["goals"]
    assert r["per_seed"][0]["goals"] == want
    se = r["per_seed"][0]["mc_se_true_B_last"]
    assert set(se) == {"hierarchical", "oracle_new_subject"} and 0 <= se["hierarchical"]["share_at_most_0.01"] <= 1
    assert r["summary"]["accuracy"]["of"] == 1
    for f in ("seeds.json", "seeds.md", "seeds.png", "seed0/metrics.json"):
        assert (tmp_path / "s" / f).stat().st_size > 0, f


def test_experiment_scripts_tiny(tmp_path, demo_dir, capsys):
    common = [*TINY_SIM, "--table-draws", "20", "--oracle-draws", "200", "--bootstrap", "20", *TINY_TARGETS]
    m = loso.main([*common, "--priors", "uniform", "k2", "--out", str(tmp_path / "loso")])
    assert set(m["priors"]) == {"uniform", "k2"} and (tmp_path / "loso" / "report.html").exists()
    c = compare_priors.main([*common, "--seeds", "0", "1", "--priors", "uniform", "bdeu", "--out", str(tmp_path / "cp")])
    assert sum(c["wins"].values()) == 2 and (tmp_path / "cp" / "compare_priors.png").exists()
    s = semantics.main([*common, "--persistence-values", "0", "0.9", "--out", str(tmp_path / "sem")])
    assert set(s["settings"]) == {"persistence=0", "persistence=0.9"}
    assert (tmp_path / "sem" / "semantics.png").exists()
    f = paper_figures.main(["--run", str(demo_dir), "--out", str(tmp_path / "figs")])
    from hbm.pipeline import load_run

    assert "fig3" in f and (("fig5" in f) == bool(load_run(demo_dir).examples))
    with pytest.raises(SystemExit) as e:
        loso.main([*common, "--priors", "flat"])
    assert e.value.code == 2
    # coverage of the true tables against a calibrated posterior's: the tables the study's network has
    cov = coverage.main([str(demo_dir), "--pseudo", "50", "--out", str(tmp_path / "cov.json")])
    (run,) = cov["runs"]
    assert set(run["tables"]) == set(load_run(demo_dir).study.network.in_plate("sample"))
    assert 0.8 < run["overall"]["calibrated_mean"] < 0.97 and run["pseudo"] == 50   # 90% HDIs, by construction
    assert 0 <= run["chances"]["p_every_table_at_least_floor"] <= 1 and (tmp_path / "cov.json").exists()


def test_coverage_reads_a_truth_against_its_hdi():
    """experiments/coverage's core: truths drawn from the posterior itself fall in their 90% HDIs
    about 90% of the time, a truth far from every draw never does."""
    rng = np.random.default_rng(3)
    draws = rng.dirichlet([4.0, 2.0, 1.0], size=(4000, 5))             # (D, rows, states)
    fresh = rng.dirichlet([4.0, 2.0, 1.0], size=(2000, 5))
    inside = coverage._inside(draws, fresh, 0.9)
    assert abs(inside.mean() - 0.9) < 0.01 and inside.shape == (2000, 5, 3)
    far = np.broadcast_to(np.array([0.0, 0.0, 1.0]), (1, 5, 3))
    assert not coverage._inside(draws, far, 0.9).any()
