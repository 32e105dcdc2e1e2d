"""The second study end to end through the command line, from CSV files: a glove of 8 flex
sensors at 40 Hz, no pressure, position or task, a 5-class grasp label, 3 subjects, a network of
the user's own (fingers chained), simulated from its own declaration and written to CSV."""

import json
import re
import shutil

import numpy as np
import pytest

from hbm import cli

TINY_MCMC = ["--warmup", "40", "--draws", "30", "--chains", "2", "--new-subject-draws", "200", "--bootstrap", "30"]


@pytest.fixture(scope="module")
def flex_csv(tmp_path_factory):
    data = tmp_path_factory.mktemp("flex") / "data"
    assert cli.main(["simulate", "--study", "flex_glove", "--csv", "--subjects", "3", "--reps", "2",
                     "--samples", "40", "--out", str(data)]) == 0
    return data


@pytest.fixture(scope="module")
def flex_run(flex_csv, tmp_path_factory):
    out = tmp_path_factory.mktemp("flexrun") / "run"
    # (the hierarchical prior runs through the same pipeline in the demo's test, tests/test_cli.py)
    assert cli.main(["run", "flex_glove", "--data", str(flex_csv), "--out", str(out), "--priors", "uniform",
                     "bdeu", "--no-progress", *TINY_MCMC]) == 0
    return out


def test_simulated_csv_files_are_the_declared_rig(flex_csv):
    header = (flex_csv / "metadata.csv").read_text().splitlines()[0]
    assert header == "trial,subject,grasp,repetition"
    trial = sorted(p for p in flex_csv.iterdir() if p.is_dir())[0]
    assert [p.name for p in trial.iterdir()] == ["flex.csv"]
    first = (trial / "flex.csv").read_text().splitlines()[0]
    assert first == "time,thumb_mcp,thumb_ip,index_mcp,index_pip,middle_mcp,middle_pip,ring_mcp,little_mcp"
    assert json.loads((flex_csv / "truth.json").read_text())["population"].keys() >= {"grasp", "little"}


def test_run_writes_a_report_for_the_studys_own_target(flex_run):
    for name in ("metrics.json", "report.html", "report.md", "predictions.nc", "study.json", "along_grasp.png",
                 "confusion_grasp.png", "reliability_grasp.png", "priors.png", "per_subject.png", "belief.png",
                 "tables.png", "truth.json", "posteriors/uniform.nc", "posteriors/bdeu.nc"):
        assert (flex_run / name).stat().st_size > 0, name
    m = json.loads((flex_run / "metrics.json").read_text())
    assert m["targets"] == ["grasp"] and m["subjects"] == ["s1", "s2", "s3"] and m["trials"] == 30
    for prior in ("uniform", "bdeu"):
        g = m["priors"][prior]["trial"]["grasp"]
        assert set(g["along_grasp"]) == {"25%", "50%", "75%", "100%"} and len(g["curve"]["accuracy"]) == 20
        assert 0.2 < g["accuracy"] <= 1 and np.isfinite(g["log_loss"])
        assert g["intervals"]["accuracy"][0] <= g["intervals"]["accuracy"][1]
    assert set(m["references"]) == {"population_plugin", "own_tables", "oracle_new_subject"}
    # every flex-study variable is observed: the new-subject oracle and the conjugate priors'
    # answers are exact -- no Monte Carlo error, no low-ESS warning
    assert m["references"]["oracle_new_subject"]["grasp"]["mc_se"]["accuracy"] == 0.0
    assert not any("effective table draws" in w for w in m.get("warnings", []))
    assert sorted(m["priors"]["uniform"]["trial"]["grasp"]["per_subject"]) == ["s1", "s2", "s3"]
    assert "B" not in json.dumps(m["targets"])
    html = (flex_run / "report.html").read_text()
    assert html.count("data:image/png;base64,") == 7 and not re.search(r'src="(?!data:)', html)
    assert "Scores of grasp" in (flex_run / "report.md").read_text()
    assert len(list((flex_run / "discretisers").iterdir())) == 3  # one per fold, fitted on its training trials


def test_run_refuses_to_overwrite_and_force_replaces_whole(flex_csv, flex_run, tmp_path, capsys):
    out = tmp_path / "run"
    shutil.copytree(flex_run, out)
    (out / "mine.txt").write_text("keep")
    assert cli.main(["run", "flex_glove", "--data", str(flex_csv), "--out", str(out), "--priors", "uniform"]) == 2
    err = capsys.readouterr().err
    assert "is not empty" in err and len(err.strip().splitlines()) == 1
    assert (out / "mine.txt").read_text() == "keep"
    capsys.readouterr()
    # a target outside (0, 1): refused by name, the user's folder untouched
    assert cli.main(["run", "flex_glove", "--data", str(flex_csv), "--out", str(out), "--priors", "uniform",
                     "--target-se", "2", "--force"]) == 2
    assert "--target-se: expected a number in (0, 1) or 'none', got '2'" in capsys.readouterr().err
    assert (out / "mine.txt").read_text() == "keep"
    # the options win over a study file that sets both targets ('none': a fixed budget)
    from hbm.study import STUDY_DIR

    targets = tmp_path / "targets.toml"
    targets.write_text((STUDY_DIR / "flex_glove.toml").read_text().replace(
        "[inference]\n", "[inference]\ntarget_se = 0.2\noracle_target_se = 0.01\n", 1))
    assert cli.main(["run", str(targets), "--data", str(flex_csv), "--out", str(out), "--priors", "uniform",
                     "--bootstrap", "20", "--target-se", "0.3", "--oracle-target-se", "none", "--force"]) == 0
    assert not (out / "mine.txt").exists()  # replaced as a whole: no mix of old and new files
    settings = json.loads((out / "metrics.json").read_text())["settings"]
    assert (settings["target_se"], settings["oracle_target_se"]) == (0.3, None)
    import os

    umask = os.umask(0)
    os.umask(umask)
    assert out.stat().st_mode & 0o777 == 0o777 & ~umask  # the user's normal permissions, not mkdtemp's 0700
    assert json.loads((out / "metrics.json").read_text())["settings"]["priors"] == ["uniform"]
    assert not list(tmp_path.glob(".run.partial-*"))


def test_a_users_own_study_file_and_its_errors(flex_csv, tmp_path, capsys):
    from hbm.study import STUDY_DIR

    text = (STUDY_DIR / "flex_glove.toml").read_text()
    mine = tmp_path / "mine.toml"
    mine.write_text(text.replace('[folds]\nkind = "loso"', '[folds]\nkind = "leave_label_out"\nlabel = "repetition"'))
    out = tmp_path / "run"
    assert cli.main(["run", str(mine), "--data", str(flex_csv), "--out", str(out), "--priors", "bdeu",
                     "--bootstrap", "20"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["folds"] == {"kind": "leave_label_out", "label": "repetition"}
    capsys.readouterr()
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace('grasp = "grasp"', 'grasp = "grip_type"'))
    assert cli.main(["run", str(bad), "--data", str(flex_csv), "--out", str(tmp_path / "r2")]) == 2
    err = capsys.readouterr().err
    assert "no label 'grip_type' (for variable 'grasp')" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "r2").exists()
    bad.write_text(text.replace('targets = ["grasp"]', 'targets = ["thumb"]'))
    assert cli.main(["run", str(bad), "--data", str(flex_csv), "--out", str(tmp_path / "r2")]) == 2
    assert "[targets] 'thumb' is per sample" in capsys.readouterr().err
    assert cli.main(["run", "flex_glove", "--data", str(tmp_path / "none"), "--out", str(tmp_path / "r2")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_evaluate_and_report_read_a_study_run(flex_run, tmp_path, capsys):
    run = tmp_path / "run"
    shutil.copytree(flex_run, run)
    before = json.loads((run / "metrics.json").read_text())
    assert cli.main(["evaluate", "--run", str(run), "--bootstrap", "20"]) == 2  # metrics.json exists
    assert "exists" in capsys.readouterr().err
    assert cli.main(["evaluate", "--run", str(run), "--bootstrap", "20", "--force"]) == 0
    out = capsys.readouterr().out
    assert "grasp: accuracy" in out
    again = json.loads((run / "metrics.json").read_text())
    for p in ("uniform", "bdeu"):  # the point scores do not depend on the bootstrap
        assert again["priors"][p]["trial"]["grasp"]["accuracy"] == before["priors"][p]["trial"]["grasp"]["accuracy"]
    assert cli.main(["report", "--run", str(run), "--out", str(tmp_path / "rep")]) == 0
    assert "Scores of grasp" in (tmp_path / "rep" / "report.md").read_text()


def test_features_fit_classify_evaluate_step_by_step_with_a_study(flex_csv, tmp_path, capsys):
    feat, post, run = tmp_path / "f.nc", tmp_path / "bdeu.nc", tmp_path / "run"
    assert cli.main(["features", "--study", "flex_glove", "--data", str(flex_csv), "--out", str(feat),
                     "--exclude", "s3"]) == 0
    assert cli.main(["fit", "--study", "flex_glove", "--features", str(feat), "--prior", "bdeu", "--exclude", "s3",
                     "--out", str(post)]) == 0
    assert cli.main(["classify", "--study", "flex_glove", "--posterior", str(post), "--features", str(feat),
                     "--subjects", "s3", "--out", str(run), "--draws", "50"]) == 0
    assert cli.main(["evaluate", "--run", str(run), "--bootstrap", "20"]) == 0
    m = json.loads((run / "metrics.json").read_text())
    assert m["folds"] == {"kind": "given", "test_subjects": ["s3"]} and m["settings"]["bootstrap"] == 20
    assert m["subjects"] == ["s3"] and m["targets"] == ["grasp"] and 0 <= m["priors"]["bdeu"]["trial"]["grasp"]["accuracy"] <= 1
    capsys.readouterr()
    # the paper's commands refuse the flex features with one line naming what is missing
    assert cli.main(["fit", "--features", str(feat), "--prior", "bdeu", "--out", str(tmp_path / "x.nc")]) == 2
    err = capsys.readouterr().err.strip()
    assert "not a features file of study 'paper' (missing ['F1'" in err and "pass that study with --study" in err
    assert len(err.splitlines()) == 1
    paper_post = tmp_path / "paper.nc"
    from hbm import learn, networks

    net = networks.eq1()
    data = {n: np.zeros((2, 3) if net.plate(n) == "sample" else 2, np.int32) for n in net.names}
    learn.conjugate(net, data, "uniform").save(paper_post)
    assert cli.main(["classify", "--study", "flex_glove", "--posterior", str(paper_post), "--features", str(feat),
                     "--out", str(tmp_path / "r2")]) == 2
    err = capsys.readouterr().err.strip()
    assert "the posterior is of network 'eq1', not the study's 'flex_chain'" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "r2").exists()


def test_fit_streams_a_dataset_file_to_the_posterior_of_the_in_memory_fit(tmp_path, capsys):
    from hbm import fit as hfit

    data = tmp_path / "data"
    assert cli.main(["simulate", "--study", "flex_glove", "--subjects", "3", "--reps", "1", "--samples", "30",
                     "--out", str(data)]) == 0
    streamed, post = tmp_path / "streamed.nc", tmp_path / "memory.nc"
    assert cli.main(["fit", "--study", "flex_glove", "--data", str(data), "--prior", "bdeu", "--exclude", "s3",
                     "--chunk", "4", "--out", str(streamed), "--no-progress"]) == 0
    disc = tmp_path / "streamed.discretiser.json"
    assert disc.is_file()
    feat = tmp_path / "f.nc"
    assert cli.main(["features", "--study", "flex_glove", "--data", str(data), "--exclude", "s3",
                     "--out", str(feat)]) == 0
    assert cli.main(["fit", "--study", "flex_glove", "--features", str(feat), "--prior", "bdeu", "--exclude", "s3",
                     "--out", str(post)]) == 0
    a, b = hfit.load_posterior(streamed), hfit.load_posterior(post)
    for n in a.network.names:
        np.testing.assert_array_equal(a.concentration[n], b.concentration[n], err_msg=n)
    # the held-out subject's features coded with the streamed discretiser, then classified
    held = tmp_path / "held.nc"
    assert cli.main(["features", "--study", "flex_glove", "--data", str(data), "--discretiser", str(disc),
                     "--out", str(held)]) == 0
    assert cli.main(["classify", "--study", "flex_glove", "--posterior", str(streamed), "--features", str(held),
                     "--subjects", "s3", "--out", str(tmp_path / "run"), "--draws", "20"]) == 0
    capsys.readouterr()
    # errors: one line, exit 2, nothing written
    for args, msg in ((["--features", str(feat)], "exactly one of --features"),
                      (["--prior", "hierarchical"], "prior 'hierarchical'.*NUTS"),
                      (["--exclude", "s9"], r"no subject\(s\) \['s9'\]")):
        base = ["fit", "--study", "flex_glove", "--data", str(data), "--prior", "bdeu", "--out", str(tmp_path / "x.nc")]
        if args[0] == "--prior":
            base[base.index("bdeu")] = args[1]
            args = []
        assert cli.main(base + args) == 2
        err = capsys.readouterr().err.strip()
        assert re.search(msg, err) and len(err.splitlines()) == 1, err
        assert not (tmp_path / "x.nc").exists() and not (tmp_path / "x.discretiser.json").exists()
    # --chunk is for --data only: with a features file it is refused, not silently ignored
    assert cli.main(["fit", "--study", "flex_glove", "--features", str(feat), "--prior", "bdeu", "--chunk", "8",
                     "--out", str(tmp_path / "x.nc")]) == 2
    err = capsys.readouterr().err.strip()
    assert "--chunk applies to --data" in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "x.nc").exists()


def test_files_that_belong_together_are_written_all_or_none(tmp_path):
    from hbm.outputs import OutputExists, write_files

    a, b = tmp_path / "post.nc", tmp_path / "post.discretiser.json"
    assert write_files([(a, lambda t: t.write_text("A")), (b, lambda t: t.write_text("B"))]) == [a, b]
    assert a.read_text() == "A" and b.read_text() == "B"
    a2, b2 = tmp_path / "p2.nc", tmp_path / "p2.json"

    def second_fails(t):
        raise OSError(28, "No space left on device")

    with pytest.raises(OSError, match="No space left") as e:
        write_files([(a2, lambda t: t.write_text("A")), (b2, second_fails)])
    assert str(b2) in str(e.value)  # the error names the output, not its temporary file
    assert sorted(p.name for p in tmp_path.iterdir()) == ["post.discretiser.json", "post.nc"]  # nothing left

    def appears_meanwhile(t):  # another process claims the second name while this one writes
        t.write_text("B")
        b2.write_text("theirs")

    with pytest.raises(OutputExists):
        write_files([(a2, lambda t: t.write_text("A")), (b2, appears_meanwhile)])
    assert not a2.exists() and b2.read_text() == "theirs"  # the first is taken back; theirs is kept
    with pytest.raises(OutputExists, match="exists"):
        write_files([(a, lambda t: t.write_text("new")), (tmp_path / "new.json", lambda t: t.write_text("x"))])
    assert a.read_text() == "A" and not (tmp_path / "new.json").exists()
    write_files([(a, lambda t: t.write_text("A2")), (b, lambda t: t.write_text("B2"))], force=True)
    assert a.read_text() == "A2" and b.read_text() == "B2"

    # under --force a failed claim restores what was replaced: never a new file beside an old partner
    import os

    def rewritten_meanwhile(t):
        t.write_text("B3")
        os.utime(b, ns=(1, 1))  # another process touches the old partner while this one writes

    with pytest.raises(OutputExists, match="replaced by another process"):
        write_files([(a, lambda t: t.write_text("A3")), (b, rewritten_meanwhile)], force=True)
    assert a.read_text() == "A2" and b.read_text() == "B2"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p2.json", "post.discretiser.json", "post.nc"]


def test_a_failed_second_claim_under_force_restores_the_first(tmp_path, monkeypatch):
    from hbm import outputs

    a, b = tmp_path / "c.nc", tmp_path / "c.discretiser.json"
    a.write_text("old A")
    b.write_text("old B")
    real, calls = outputs.claim_file, []

    def second_fails(tmp, path, force=False):
        calls.append(path)
        if len(calls) == 2:
            raise PermissionError(13, "Permission denied", str(tmp))
        return real(tmp, path, force)

    monkeypatch.setattr(outputs, "claim_file", second_fails)
    with pytest.raises(PermissionError):
        outputs.write_files([(a, lambda t: t.write_text("new A")), (b, lambda t: t.write_text("new B"))], force=True)
    assert (a.read_text(), b.read_text()) == ("old A", "old B")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.discretiser.json", "c.nc"]  # no temporary left


def test_write_files_never_replaces_a_file_that_appeared_and_signals_take_a_half_set_back(tmp_path, monkeypatch):
    from hbm import outputs

    a, b = tmp_path / "a.nc", tmp_path / "a.json"

    def write_a(t):  # another process creates the second name while the first is written
        t.write_text("A")
        b.write_text("theirs")

    with pytest.raises(outputs.OutputExists, match="created or replaced by another process"):
        outputs.write_files([(a, write_a), (b, lambda t: t.write_text("B"))])
    assert b.read_text() == "theirs" and not a.exists()
    with pytest.raises(ValueError, match="named twice"):
        outputs.write_files([(a, lambda t: t.write_text("1")), (a, lambda t: t.write_text("2"))])

    # SIGTERM between the two claims (grasp-hbm's handler calls abandon_all, then exits at once)
    a.write_text("old A")
    b.write_text("old B")
    real, calls = outputs.claim_file, []

    class Exited(BaseException):
        pass

    def terminated(tmp, path, force=False):
        calls.append(path)
        if len(calls) == 2:
            outputs.abandon_all()
            at_exit.append((a.read_text(), b.read_text(), sorted(p.name for p in tmp_path.iterdir())))
            raise Exited  # stands for os._exit: nothing after it runs
        return real(tmp, path, force)

    at_exit = []
    monkeypatch.setattr(outputs, "claim_file", terminated)
    with pytest.raises(Exited):
        outputs.write_files([(a, lambda t: t.write_text("new A")), (b, lambda t: t.write_text("new B"))], force=True)
    assert at_exit == [("old A", "old B", ["a.json", "a.nc"])]  # taken back before the exit, nothing left
