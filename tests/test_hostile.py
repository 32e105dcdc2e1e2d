"""Hostile inputs and faults (issue 13): every case of the audit, asserting the message and that
no data were lost. Concurrency and kill cases run real ``grasp-hbm`` processes, bounded by
timeouts."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
import xarray as xr

from hbm import cli, infer, networks
from hbm.outputs import OutputExists, StagedDir, safe_name, write_file

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--subjects", "3", "--reps", "1", "--samples", "20"]


def main(argv):
    return cli.main([str(a) for a in argv])


def one_line_error(capsys, argv, *needles):
    """``grasp-hbm argv`` fails with exit status 2 and one line naming every needle."""
    capsys.readouterr()
    assert main([str(a) for a in argv]) == 2, argv
    lines = capsys.readouterr().err.strip().splitlines()  # progress lines may come before the error
    assert lines and lines[-1].startswith(f"grasp-hbm {argv[0]}: error: "), lines
    assert sum(line.startswith("grasp-hbm") for line in lines) == 1 and "Traceback" not in "".join(lines), lines
    err = lines[-1]
    for n in needles:
        assert str(n) in err, (n, err)
    return err


def tree(path: Path) -> dict:
    """Every file under ``path`` with its bytes (what 'no data lost' compares)."""
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    d = tmp_path_factory.mktemp("hostile")
    assert main(["simulate", "--out", str(d / "data"), *TINY]) == 0
    assert main(["features", "--data", str(d / "data"), "--out", str(d / "f.nc")]) == 0
    assert main(["fit", "--features", str(d / "f.nc"), "--prior", "bdeu", "--out", str(d / "bdeu.nc")]) == 0
    assert main(["classify", "--posterior", str(d / "bdeu.nc"), "--features", str(d / "f.nc"),
                     "--subjects", "s3", "--out", str(d / "run"), "--draws", "20"]) == 0
    assert main(["evaluate", "--run", str(d / "run"), "--bootstrap", "20"]) == 0
    return d


def grasp_hbm(*argv, **kw):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen([sys.executable, "-m", "hbm.cli", *map(str, argv)], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def signalled(sig, where: Path, argv, settle: float = 0.0):
    """Run ``grasp-hbm argv``, send ``sig`` once its staging (``where/.NAME.partial-*``) exists
    (and ``settle`` seconds later); its exit status and stderr."""
    name = Path(str(argv[argv.index("--out") + 1])).name
    p = grasp_hbm(*argv)
    try:
        assert wait_for(where, f".{name}.partial-*", p), p.communicate()
        time.sleep(settle)
        p.send_signal(sig)
        rc = p.wait(timeout=60)
        return rc, p.communicate()[1]
    finally:
        p.kill()


def wait_for(pattern_dir: Path, glob: str, proc, timeout=120.0):
    t0 = time.time()
    while time.time() - t0 < timeout:
        if list(pattern_dir.glob(glob)):
            return True
        if proc.poll() is not None:
            return False
        time.sleep(0.05)
    return False


# ------------------------------------------------------------------------------------------------
# data at risk


def test_two_fits_to_the_same_output_never_both_succeed(made, tmp_path):
    out = tmp_path / "same.nc"
    procs = [grasp_hbm("fit", "--features", made / "f.nc", "--prior", p, "--out", out) for p in ("bdeu", "k2")]
    results = [(p.wait(timeout=300), p.communicate()[1]) for p in procs]
    codes = sorted(rc for rc, _ in results)
    assert codes == [0, 2], results
    err = next(e for rc, e in results if rc == 2).strip().splitlines()
    assert len(err) == 1 and str(out) in err[0] and ("exists" in err[0] or "meanwhile" in err[0]), err
    from hbm.fit import load_posterior

    winner = next(i for i, (rc, _) in enumerate(results) if rc == 0)
    assert load_posterior(out).prior == ("bdeu", "k2")[winner]  # the reported success is the file kept
    assert not list(tmp_path.glob(".same.nc.partial-*"))


def test_an_output_that_appears_while_writing_is_kept(tmp_path):
    out = tmp_path / "x.nc"

    def write(tmp):
        tmp.write_text("mine")
        out.write_text("someone else's")  # another process finished first

    with pytest.raises(OutputExists, match="meanwhile"):
        write_file(out, write)
    assert out.read_text() == "someone else's" and len(list(tmp_path.iterdir())) == 1
    folder = tmp_path / "run"
    with pytest.raises(OutputExists, match="meanwhile"):
        with StagedDir(folder) as stage:
            (stage / "a.txt").write_text("mine")
            (folder / "theirs.txt").write_text("someone else's")
    assert tree(folder) == {"theirs.txt": b"someone else's"}
    assert not list(tmp_path.glob(".run.partial-*"))


def test_features_and_their_discretiser_are_one_file(made, tmp_path, capsys, monkeypatch):
    from features.spec import Discretiser

    disc = Discretiser.load(made / "f.nc")
    assert main(["features", "--data", made / "data", "--out", tmp_path / "g.nc", "--discretiser", made / "f.nc"]) == 0
    assert Discretiser.load(tmp_path / "g.nc") == disc
    a, b = xr.open_dataset(made / "f.nc", engine="h5netcdf"), xr.open_dataset(tmp_path / "g.nc", engine="h5netcdf")
    np.testing.assert_array_equal(a["F1"].values, b["F1"].values)
    a.close(), b.close()
    assert not list(tmp_path.glob("*.json"))  # no sidecar that could go stale
    # a failure while writing leaves the old file as it was and no temporary behind
    before = (tmp_path / "g.nc").read_bytes()

    def broken(self, *a, **k):
        Path(a[0]).write_bytes(b"half")
        raise OSError(28, "No space left on device", str(a[0]))

    monkeypatch.setattr(xr.Dataset, "to_netcdf", broken)
    one_line_error(capsys, ["features", "--data", made / "data", "--out", tmp_path / "g.nc", "--force"],
                   "No space left on device")
    assert (tmp_path / "g.nc").read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["g.nc"]


def test_a_killed_run_leaves_no_partial_output_and_its_staging_is_cleaned(tmp_path):
    out = tmp_path / "data"
    signalled(signal.SIGKILL, tmp_path, ["simulate", "--out", out, "--subjects", "6", "--reps", "3"])
    assert not out.exists() or not any(out.iterdir())  # never a dataset without truth.json
    stale = list(tmp_path.glob(".data.partial-*"))
    assert stale  # SIGKILL runs no code: the next run must recognise it
    said = []
    with StagedDir(out, say=said.append) as stage:
        (stage / "x").write_text("1")
    assert not list(tmp_path.glob(".data.partial-*")) and (out / "x").exists()
    assert len(said) == 1 and "did not finish" in said[0] and str(stale[0]) in said[0]


def test_a_terminated_run_removes_its_staging(tmp_path):
    rc, _ = signalled(signal.SIGTERM, tmp_path, ["simulate", "--out", tmp_path / "data", "--subjects", "6", "--reps", "3"])
    assert rc == 128 + signal.SIGTERM
    assert not list(tmp_path.iterdir()), list(tmp_path.iterdir())  # staging removed, claimed name released


def test_a_live_runs_staging_is_left_alone(tmp_path):
    live = tmp_path / f".data.partial-{os.getpid()}-abc"
    live.mkdir()
    with StagedDir(tmp_path / "data", say=pytest.fail) as stage:
        (stage / "x").write_text("1")
    assert live.exists()


def test_force_replaces_a_run_folder_as_a_whole(made, tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["classify", "--posterior", made / "bdeu.nc", "--features", made / "f.nc", "--out", run,
                 "--subjects", "s2", "--draws", "10"]) == 0
    assert main(["evaluate", "--run", run, "--bootstrap", "10"]) == 0
    (run / "notes.txt").write_text("from another run")
    one_line_error(capsys, ["classify", "--posterior", made / "bdeu.nc", "--features", made / "f.nc", "--out", run],
                   "not empty", "--force")
    assert main(["classify", "--posterior", made / "bdeu.nc", "--features", made / "f.nc", "--out", run,
                     "--subjects", "s1", "--draws", "10", "--force"]) == 0
    # no old metrics beside new answers
    assert sorted(tree(run)) == ["posteriors/bdeu.nc", "predictions.nc", "study.json"]
    assert main(["report", "--run", run, "--bootstrap", "10"]) == 0
    assert (run / "report" / "report.html").exists()


def test_no_path_from_data(made, tmp_path, capsys):
    bad = tmp_path / "escape.nc"
    bad.write_bytes((made / "bdeu.nc").read_bytes())
    with h5py.File(bad, "a") as h:
        h.attrs["hbm_prior"] = "../../ESCAPED"
    one_line_error(capsys, ["classify", "--posterior", bad, "--features", made / "f.nc", "--out", tmp_path / "r"],
                   "'../../ESCAPED'", "cannot name a file")
    assert not list(tmp_path.parent.rglob("ESCAPED*")) and not (tmp_path / "r").exists()
    for name in ("../x", "a/b", ".hidden", "x" * 65, ""):
        with pytest.raises(ValueError, match="cannot name a file"):
            safe_name(name, "prior")
    # a version-1 dataset index naming a file outside its folder
    from features.data import load, load_directory, save_directory

    ds = load(made / "data")
    save_directory(ds.select(subjects=["s1"]), tmp_path / "v1")
    meta = json.loads((tmp_path / "v1" / "dataset.json").read_text())
    meta["trials"][0]["file"] = "../../outside.nc"
    (tmp_path / "v1" / "dataset.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="outside the dataset directory"):
        load_directory(tmp_path / "v1")


# ------------------------------------------------------------------------------------------------
# silently wrong


def test_float_and_nan_codes_are_refused_not_truncated(made, tmp_path, capsys):
    with xr.open_dataset(made / "f.nc", engine="h5netcdf") as ds:
        fs = ds.load()
    f = fs.copy()
    f["F1"] = f["F1"].astype(np.float64) + 0.9
    f.to_netcdf(tmp_path / "float.nc", engine="h5netcdf")
    trial = str(fs["trial"].values[0])
    one_line_error(capsys, ["fit", "--features", tmp_path / "float.nc", "--prior", "bdeu", "--out", tmp_path / "p.nc"],
                   "float.nc", "'F1'", repr(trial), "not an integer code")
    f = fs.copy()
    f["F2"] = f["F2"].astype(np.float64)
    f["F2"].values[1, 3] = np.nan
    f.to_netcdf(tmp_path / "nan.nc", engine="h5netcdf")
    one_line_error(capsys, ["fit", "--features", tmp_path / "nan.nc", "--prior", "bdeu", "--out", tmp_path / "p.nc"],
                   "'F2'", repr(str(fs["trial"].values[1])), "sample 3", "NaN")
    f = fs.copy()
    f["X"].values[0, 0] = 7
    f.to_netcdf(tmp_path / "range.nc", engine="h5netcdf")
    one_line_error(capsys, ["fit", "--features", tmp_path / "range.nc", "--prior", "bdeu", "--out", tmp_path / "p.nc"],
                   "'X'", "code 7")
    assert not (tmp_path / "p.nc").exists()


@pytest.mark.parametrize("argv,needle", [
    (["--kappa", "-1"], "--kappa must be > 0"),
    (["--kappa", "nan"], "--kappa must be > 0"),
    (["--subjects", "0"], "--subjects must be >= 1"),
    (["--reps", "-2"], "--reps must be >= 1"),
    (["--samples", "0"], "--samples must be >= 1"),
    (["--persistence", "1"], "--persistence must be in [0, 1)"),
    (["--seed", "-1"], "--seed must be"),
])
def test_numeric_options_are_validated(tmp_path, capsys, argv, needle):
    one_line_error(capsys, ["simulate", "--out", tmp_path / "d", *argv], needle)
    assert not (tmp_path / "d").exists()


@pytest.mark.parametrize("argv,needle", [
    (["--target-se", "0"], "--target-se: expected a number in (0, 1) or 'none', got '0'"),
    (["--oracle-target-se", "tiny"], "--oracle-target-se: expected a number in (0, 1) or 'none', got 'tiny'"),
    (["--oracle-draws", "0"], "--oracle-draws must be >= 1"),
    (["--devices", "0"], "--devices must be >= 1"),
    (["--devices", "64"], "--devices 64: this process has"),
])
def test_demo_budget_options_are_validated(tmp_path, capsys, argv, needle):
    one_line_error(capsys, ["demo", "--out", tmp_path / "d", *argv], needle)
    assert not (tmp_path / "d").exists()


def test_bad_truth_tables_are_refused(made, tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["classify", "--posterior", made / "bdeu.nc", "--features", made / "f.nc", "--out", run,
                 "--subjects", "s2", "--draws", "10"]) == 0
    truth = json.loads((made / "data" / "truth.json").read_text())
    truth["population"]["B"] = [0.3, 0.3, 0.3, 0.2]  # sums to 1.1
    (run / "truth.json").write_text(json.dumps(truth))
    one_line_error(capsys, ["report", "--run", run, "--bootstrap", "10"], "truth.json", "'B'", "sums to 1.1")
    truth["population"]["B"] = [0.5, -0.1, 0.3, 0.3]
    (run / "truth.json").write_text(json.dumps(truth))
    one_line_error(capsys, ["report", "--run", run, "--bootstrap", "10"], "'B'", "not a probability")
    assert not (run / "report").exists()


def test_zero_samples_is_a_clear_error():
    from tests.helpers import random_tables

    net = networks.eq1()
    t = random_tables(net, np.random.default_rng(0))
    d = {n: np.stack([x] * 3) for n, x in t.items()}
    empty = {"F1": np.zeros((2, 0), np.int32)}
    with pytest.raises(ValueError, match="no samples"):
        infer.filter(net, t, empty, ("B",))
    with pytest.raises(ValueError, match="no samples"):
        infer.predictive(net, d, empty, ("B",))


# ------------------------------------------------------------------------------------------------
# one promise: one line, exit status 2, for every failure


def test_wrong_kind_files_name_the_kind_found(made, tmp_path, capsys):
    run = made / "run"
    one_line_error(capsys, ["classify", "--posterior", made / "f.nc", "--features", made / "f.nc", "--out", tmp_path / "r"],
                   "--posterior", "f.nc", "is a features file", "should be a posterior")
    one_line_error(capsys, ["fit", "--features", made / "bdeu.nc", "--prior", "k2", "--out", tmp_path / "p.nc"],
                   "--features", "is a posterior", "should be a features file")
    one_line_error(capsys, ["features", "--data", made / "f.nc", "--out", tmp_path / "g.nc"],
                   "--data", "is a features file", "should be a dataset")
    one_line_error(capsys, ["features", "--data", made / "data", "--out", tmp_path / "g.nc",
                            "--discretiser", made / "bdeu.nc"], "--discretiser", "is a posterior")
    one_line_error(capsys, ["features", "--data", made / "data", "--out", tmp_path / "g.nc",
                            "--discretiser", run / "metrics.json"], "--discretiser", "metrics")
    one_line_error(capsys, ["evaluate", "--run", made / "data"], "predictions.nc", "does not exist")
    # metrics.json of another kind, or without what the report reads
    bad = tmp_path / "run"
    bad.mkdir()
    (bad / "predictions.nc").write_bytes((run / "predictions.nc").read_bytes())
    m = json.loads((run / "metrics.json").read_text())
    del m["comparison"]
    (bad / "metrics.json").write_text(json.dumps(m))
    one_line_error(capsys, ["report", "--run", bad], "metrics.json", "'comparison'", "evaluate")
    (bad / "metrics.json").write_text(json.dumps({"kind": "grasp-hbm-truth", "population": {}, "subjects": {}}))
    one_line_error(capsys, ["report", "--run", bad], "metrics.json", "true tables")
    assert not (bad / "report").exists()


def test_output_paths_that_cannot_be_written(made, tmp_path, capsys, monkeypatch):
    (tmp_path / "dir.nc").mkdir()
    one_line_error(capsys, ["features", "--data", made / "data", "--out", tmp_path / "dir.nc", "--force"],
                   "dir.nc", "is a directory")
    one_line_error(capsys, ["fit", "--features", made / "f.nc", "--prior", "k2", "--out", tmp_path / "no" / "p.nc"],
                   "does not exist")
    (tmp_path / "file").write_text("x")
    one_line_error(capsys, ["simulate", "--out", tmp_path / "file", *TINY], "not a directory")
    one_line_error(capsys, ["simulate", "--out", tmp_path / "file" / "sub", *TINY], "file")
    # a read-only folder: by permission bits (ineffective for root), and by a refused write
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        if os.geteuid() != 0:
            one_line_error(capsys, ["simulate", "--out", ro / "d", *TINY], "Permission denied")
            one_line_error(capsys, ["fit", "--features", made / "f.nc", "--prior", "k2", "--out", ro / "p.nc"],
                           "Permission denied")
    finally:
        ro.chmod(0o755)
    import tempfile

    def refuse(*a, **k):
        raise PermissionError(13, "Permission denied", str(k.get("dir", a[0] if a else "")))

    monkeypatch.setattr(tempfile, "mkstemp", refuse)
    one_line_error(capsys, ["fit", "--features", made / "f.nc", "--prior", "k2", "--out", tmp_path / "p.nc"],
                   "Permission denied", str(tmp_path))
    monkeypatch.setattr(tempfile, "mkdtemp", refuse)
    one_line_error(capsys, ["simulate", "--out", tmp_path / "d", *TINY], "Permission denied")
    assert not (tmp_path / "p.nc").exists() and not (tmp_path / "d").exists()


def test_the_simulate_message_offers_no_force(tmp_path, capsys):
    (tmp_path / "d").mkdir()
    (tmp_path / "d" / "mine.txt").write_text("x")
    err = one_line_error(capsys, ["simulate", "--out", tmp_path / "d", *TINY], "not empty", "another --out")
    assert "--force" not in err
    assert (tmp_path / "d" / "mine.txt").read_text() == "x"


def test_an_unexpected_failure_is_still_one_line(capsys, monkeypatch, tmp_path):
    def boom(a):
        raise KeyError("tactile_layout")

    monkeypatch.setattr(cli, "cmd_simulate", boom)
    parser = cli.parser

    def patched():
        ap = parser()
        for action in ap._subparsers._group_actions:
            action.choices["simulate"].set_defaults(fn=boom)
        return ap

    monkeypatch.setattr(cli, "parser", patched)
    one_line_error(capsys, ["simulate", "--out", tmp_path / "d"], "KeyError", "tactile_layout", "GRASP_HBM_DEBUG")
    monkeypatch.setenv("GRASP_HBM_DEBUG", "1")
    with pytest.raises(KeyError):
        cli.main(["simulate", "--out", str(tmp_path / "d")])


def test_broken_dataset_files_name_the_field(made, tmp_path, capsys):
    from features.data import load, save_directory

    ds = load(made / "data")
    save_directory(ds.select(subjects=["s1"]), tmp_path / "v1")
    meta = json.loads((tmp_path / "v1" / "dataset.json").read_text())
    meta.pop("rig", None)
    meta.pop("tactile_layout", None)
    (tmp_path / "v1" / "dataset.json").write_text(json.dumps(meta))
    one_line_error(capsys, ["features", "--data", tmp_path / "v1", "--out", tmp_path / "g.nc"], "dataset.json",
                   "tactile_layout")
    save_directory(ds.select(subjects=["s1"]), tmp_path / "v1b")
    meta = json.loads((tmp_path / "v1b" / "dataset.json").read_text())
    del meta["trials"][0]["subject"]
    (tmp_path / "v1b" / "dataset.json").write_text(json.dumps(meta))
    one_line_error(capsys, ["features", "--data", tmp_path / "v1b", "--out", tmp_path / "g.nc"], "subject")
    with xr.open_dataset(made / "data" / "dataset.nc", engine="h5netcdf") as raw:
        raw = raw.load()
    raw.drop_vars("subject").to_netcdf(tmp_path / "nosubject.nc", engine="h5netcdf")
    one_line_error(capsys, ["features", "--data", tmp_path / "nosubject.nc", "--out", tmp_path / "g.nc"],
                   "nosubject.nc", "'subject'")
    assert not (tmp_path / "g.nc").exists()


# ------------------------------------------------------------------------------------------------
# found by the second audit (an outside run of 140 cases)


def test_an_output_that_is_an_input_is_refused_even_with_force(made, tmp_path, capsys):
    before = tree(made / "data")
    one_line_error(capsys, ["features", "--data", made / "data" / "dataset.nc", "--out", made / "data" / "dataset.nc",
                            "--force"], "is, or holds, the input --data")
    one_line_error(capsys, ["fit", "--features", made / "f.nc", "--prior", "bdeu", "--out", made / "f.nc", "--force"],
                   "the input --features")
    one_line_error(capsys, ["run", "flex_glove", "--data", made / "data", "--out", made / "data", "--force"],
                   "the input --data")
    one_line_error(capsys, ["simulate", "--out", made / "data"], "not empty")
    one_line_error(capsys, ["report", "--run", made / "run", "--out", made / "run", "--force"], "the input --run")
    one_line_error(capsys, ["report", "--run", made / "run", "--out", made, "--force"], "holds, the input --run")
    assert tree(made / "data") == before and (made / "run" / "predictions.nc").exists()


def test_two_forced_writers_never_both_succeed(made, tmp_path):
    out = tmp_path / "conc.nc"
    out.write_bytes((made / "f.nc").read_bytes())
    procs = [grasp_hbm("features", "--data", made / "data", "--out", out, "--force", "--method", m)
             for m in ("range", "quantile")]
    results = [(p.wait(timeout=300), p.communicate()[1]) for p in procs]
    assert sorted(rc for rc, _ in results) in ([0, 2], [0, 0]), results
    if sorted(rc for rc, _ in results) == [0, 0]:
        # both may succeed only one after the other: the second saw the first's output at its start
        pytest.skip("the two runs did not overlap on this machine")
    err = next(e for rc, e in results if rc == 2)
    assert "replaced by another process" in err or "exists" in err, err


def test_sigterm_during_classify_exits_cleanly(made, tmp_path):
    rc, err = signalled(signal.SIGTERM, tmp_path, ["classify", "--posterior", made / "bdeu.nc", "--features",
                                                   made / "f.nc", "--out", tmp_path / "term", "--draws", "400"],
                        settle=1.0)  # inside the work (imports, compilation)
    assert rc == 143, (rc, err)  # not a crash of the interpreter's teardown (was SIGSEGV)
    assert "terminated (SIGTERM)" in err and not list(tmp_path.iterdir())


def test_tampered_posteriors_are_refused(made, tmp_path, capsys):
    def tampered(name, edit):
        f = tmp_path / name
        f.write_bytes((made / "bdeu.nc").read_bytes())
        with h5py.File(f, "a") as h:
            edit(h)
        return f

    def reverse_b(h):
        spec = json.loads(h.attrs["hbm_network"])
        spec["B"]["states"] = list(reversed(spec["B"]["states"]))
        h.attrs["hbm_network"] = json.dumps(spec)

    out = tmp_path / "r"
    cls = ["--features", made / "f.nc", "--out", out, "--draws", "5"]
    one_line_error(capsys, ["classify", "--posterior", tampered("rev.nc", reverse_b), *cls], "states of 'B'", "inconsistent")
    one_line_error(capsys, ["classify", "--posterior", tampered("hier.nc", lambda h: h.attrs.__setitem__("hbm_prior", "hierarchical")),
                            *cls], "cannot be of the hierarchical prior")

    def negative(h):
        h["concentration_B"][0] = -5.0

    one_line_error(capsys, ["classify", "--posterior", tampered("neg.nc", negative), *cls], "concentration of 'B'", "-5")
    assert not out.exists()


def test_broken_discretisers_name_the_field(made, tmp_path, capsys):
    from features.spec import Discretiser

    d = Discretiser.load(made / "f.nc").to_dict()
    for name, edit, needle in [("nan", lambda d: d["edges"].__setitem__("F1", [float("nan"), 1.0]), "increasing order"),
                               ("desc", lambda d: d["edges"].__setitem__("F1", [100.0, 1.0]), "increasing order"),
                               ("str", lambda d: d.__setitem__("edges", "oops"), "'edges'"),
                               ("nof2", lambda d: d["edges"].pop("F2"), "['F2']")]:
        x = json.loads(json.dumps(d))
        edit(x)
        f = tmp_path / f"{name}.json"
        f.write_text(json.dumps(x).replace("NaN", "NaN"))
        one_line_error(capsys, ["features", "--data", made / "data", "--out", tmp_path / "g.nc", "--discretiser", f],
                       f"{name}.json", needle)
    assert not (tmp_path / "g.nc").exists()


def test_tampered_runs_are_refused(made, tmp_path, capsys):
    import shutil

    for name, var, value, needle in [("probs", "probs", 5.0, "outside [0, 1]"), ("truth", "truth_B", 9, "truth_B holds code 9")]:
        run = tmp_path / name
        shutil.copytree(made / "run", run)
        (run / "metrics.json").unlink()
        with h5py.File(run / "predictions.nc", "a") as h:
            h[var][...] = value
        one_line_error(capsys, ["evaluate", "--run", run, "--bootstrap", "10"], "predictions.nc", needle)
        assert not (run / "metrics.json").exists()


def test_odd_output_paths(made, tmp_path, capsys, monkeypatch):
    (tmp_path / "empty").mkdir()
    (tmp_path / "link").symlink_to(tmp_path / "empty")
    cls = ["classify", "--posterior", made / "bdeu.nc", "--features", made / "f.nc", "--draws", "5"]
    one_line_error(capsys, [*cls, "--out", tmp_path / "link"], "symbolic link")
    (tmp_path / "dangling.nc").symlink_to(tmp_path / "nowhere.nc")
    one_line_error(capsys, ["features", "--data", made / "data", "--out", tmp_path / "dangling.nc"], "symbolic link to nothing")
    one_line_error(capsys, [*cls, "--out", made / "f.nc" / "x"], "is a file, not a folder")
    monkeypatch.chdir(tmp_path / "empty")
    one_line_error(capsys, ["report", "--run", made / "run", "--out", ".", "--force"], "current directory")
    assert not list((tmp_path / "empty").iterdir()) and not list(tmp_path.glob("*.old-*"))


def test_more_inputs_named(made, tmp_path, capsys):
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        main(["simulate", "--out", tmp_path / "x", "--subjects", "2.5"])
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(err) == 1 and "invalid int value" in err[0] and "--help" in err[0], err
    one_line_error(capsys, ["features", "--data", made / "data" / "dataset.json", "--out", tmp_path / "g.nc"],
                   "give the dataset folder") if (made / "data" / "dataset.json").exists() else None
    with xr.open_dataset(made / "f.nc", engine="h5netcdf") as ds:
        fs = ds.load()
    del fs["F1"].attrs["states"]
    fs.to_netcdf(tmp_path / "nostates.nc", engine="h5netcdf")
    one_line_error(capsys, ["fit", "--features", tmp_path / "nostates.nc", "--prior", "k2", "--out", tmp_path / "p.nc"],
                   "nostates.nc", "'F1'", "'states'")
    run = tmp_path / "run"
    assert main(["classify", "--posterior", made / "bdeu.nc", "--features", made / "f.nc", "--out", run,
                 "--subjects", "s2", "--draws", "5"]) == 0
    truth = json.loads((made / "data" / "truth.json").read_text())
    truth["population"]["B"] = "uniform"
    (run / "truth.json").write_text(json.dumps(truth))
    one_line_error(capsys, ["report", "--run", run, "--bootstrap", "5"], "truth.json", "'B'", "not a nested list")
