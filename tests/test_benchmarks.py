"""Every benchmark script runs with tiny arguments, so none silently rots (the experiment
scripts: tests/test_scripts.py)."""

import json

import numpy as np

from benchmarks import query_throughput


def test_query_throughput_tiny():
    r = query_throughput.main(["--trials", "20", "--samples", "7", "--pgmpy-rows", "3", "--repeats", "1"])
    assert r["hbm_trial_samples_per_s"] > 0 and r["ratio_paper"] > 0


def test_feature_extraction_benchmark_tiny():
    from benchmarks import feature_extraction

    r = feature_extraction.main(["--trials", "8", "--seconds", "1.5"])
    assert r["trials"] == 8 and r["recovery"]["all"] > 0.9


def test_hierarchical_nuts_benchmark_tiny():
    import warnings

    from benchmarks import hierarchical_nuts

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = hierarchical_nuts.main(["--subjects", "2", "--reps", "1", "--samples", "4", "--chains", "2",
                                    "--warmup", "10", "--draws", "10"])
    assert r["ratio"] > 0


def test_study_benchmarks_tiny():
    from benchmarks import dataset_store, study_end_to_end

    r = dataset_store.main(["--trials", "12", "--seconds", "0.5", "--channels", "3"])
    assert r["speedup"] > 0
    r = study_end_to_end.main(["--trials", "15", "--min-seconds", "0.5", "--max-seconds", "1", "--priors", "uniform"])
    assert r["trials"] == 15 and r["total_s"] > 0


def test_the_benchmarks_that_share_a_module_run_as_scripts(tmp_path):
    """``python benchmarks/X.py``, as their docstrings say, from another folder: the scripts that
    import ``benchmarks._held_out`` put the repository on the path themselves."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    for name in ("particle_filter", "particle_chunks", "paper_new_subject"):
        r = subprocess.run([sys.executable, str(root / "benchmarks" / f"{name}.py"), "--help"], cwd=tmp_path,
                           capture_output=True, text=True, timeout=300,
                           env={k: v for k, v in os.environ.items() if k != "PYTHONPATH"})
        assert r.returncode == 0 and f"usage: {name}.py" in r.stdout, r.stderr[-500:]


def test_cli_startup_benchmark(tmp_path):
    from benchmarks import cli_startup

    assert cli_startup.main(["--repeats", "1", "--json", str(tmp_path / "s.json")]) == 0
    rows = json.loads((tmp_path / "s.json").read_text())["rows"]
    assert set(rows) == set(cli_startup.CASES)
    assert all(r["median_s"] > 0 for r in rows.values())


def test_dynamic_filter_benchmark_tiny():
    from benchmarks import dynamic_filter

    r = dynamic_filter.main(["--trials", "6", "--samples", "5", "--repeats", "1"])
    assert r["eq1_dynamic"]["samples_per_s"] > 0
    # the associative-scan alternative computes the same answers
    assert r["eq1_dynamic, associative scan"]["max_abs_difference"] < 1e-4


def test_predictive_throughput_benchmark_tiny():
    from benchmarks import predictive_throughput

    r = predictive_throughput.main(["--draws", "8", "--grasps", "3", "--samples", "5", "--repeats", "1"])
    assert set(r["rows"]) == {"filter, draw axis", "infer.predictive", "collapsed.predictive",
                                 "collapsed, P latent", "... importance"}
    assert all(x["draw_samples_per_s"] > 0 for x in r["rows"].values())


def test_particle_filter_benchmark_tiny():
    from benchmarks import particle_filter
    from hbm import particles

    before = particles._precision
    r = particle_filter.main(["--particles", "16", "--components", "4", "--repeats", "1", "--keys", "2",
                              "--subjects", "2", "--reps", "1", "--samples", "12"])
    assert particles._precision is before                      # its spy is taken off again
    assert set(r["rows"]) == {"oracle", "mixture"}
    for res in r["rows"].values():
        assert res["float64"]["ran"].startswith("float64") and res["float32"]["ran"].startswith("float32")
        assert all(x["warm_s"] > 0 and 0 < x["median_se"] < 1 for x in res.values())
        assert np.isfinite(res["float32"]["mean_z"])
        assert all(0 < x["replicate_sd"] < 1 for x in res.values())


def test_particle_chunks_benchmark_tiny():
    """benchmarks/particle_chunks.py: every budget's answers equal the first's (a grasp runs on its
    own key whatever the chunking), the package's settings left as they were."""
    from benchmarks import particle_chunks
    from hbm import particles

    before = particles.PARTICLE_BUDGET, particles.DTYPE, particles._kernel
    r = particle_chunks.main(["--particles", "16", "--components", "4", "--budgets", "18", "0", "--rounds", "1",
                              "--subjects", "2", "--reps", "1", "--samples", "12"])
    assert (particles.PARTICLE_BUDGET, particles.DTYPE, particles._kernel) == before
    assert set(r["rows"]) == {"oracle", "mixture"}
    for res in r["rows"].values():
        assert res["0"]["grasps_per_call"] == 1 < res["18"]["grasps_per_call"]
        assert all(x["max_diff"] == 0.0 and x["warm_best_s"] > 0 for x in res.values())


def test_scaling_benchmarks_tiny():
    from benchmarks import out_of_core, sharding

    r = sharding.main(["--grasps", "16", "--draws", "4", "--samples", "5", "--particle-grasps", "3", "--particles", "16",
                       "--repeats", "1", "--devices", "1", "2"])
    assert [x["devices"] for x in r["results"]] == [1, 2]
    assert {"filter, grasps split", "filter, draws split", "particles, grasps split"} == set(r["results"][1]["rows"])
    assert all(row["max_diff"] < 1e-5 for x in r["results"] for row in x["rows"].values())
    r = out_of_core.main(["--trials", "40", "--seconds", "1", "--chunk", "16"])
    assert r["write"]["trials"] == 40 and r["max_diff"] == 0.0


def test_paper_new_subject_benchmark_tiny():
    from benchmarks import paper_new_subject

    r = paper_new_subject.main(["--shared", "64", "--fitted", "16", "--components", "4", "--repeats", "1",
                                "--grasps", "4", "--subjects", "2", "--reps", "1", "--samples", "12"])
    assert r["grasps"] == 4 and set(r["rows"]) == {"oracle", "mixture"}
    for res in r["rows"].values():
        for way in ("shared", "fitted"):
            x = res[way]
            assert x["warm_s"] > 0 and 0 < x["se_last_median"] < 1 and x["ess_last_median"] >= 1
        assert np.isfinite(res["agreement"]["z_q99"])
