"""Studies as data: rigs, generic trials, the one-file store, CSV import, feature specs and
discretisers, study files, and the pipeline on a study unlike the paper's (tests/test_study_e2e.py
runs it through the CLI)."""

import dataclasses
import json
import warnings

import jax
import numpy as np
import pytest

from features import data as fd
from features import simulate, spec
from features.rig import Rig, Sensor, paper_rig
from hbm import pipeline, study as hs

FLEX = Rig((Sensor("flex", ("a", "b", "c", "d"), "deg", {"ab": ("a", "b")}, min_value=0.0, max_value=100.0),
            Sensor("force", ("f",), "N", required=False)), "flex4")


def flex_trial(tid="t1", n=40, rate=40.0, values=None, **labels):
    t = np.arange(n) / rate
    v = np.tile(np.linspace(10, 90, 4), (n, 1)) if values is None else values
    return fd.build_trial(tid, "s1", {"flex": (t, v)}, {"grasp": "tip", **labels}, FLEX)


# ------------------------------------------------------------------------------------------------
# rigs and trials


def test_rig_declarations_validate_and_round_trip():
    s = FLEX["flex"]
    assert s.select("ab").tolist() == [0, 1] and s.select(["d", "a"]).tolist() == [3, 0]
    assert s.select(None).tolist() == [0, 1, 2, 3]
    with pytest.raises(ValueError, match="sensor 'flex': no channel or group 'x'; groups: \\['ab'\\]"):
        s.select("x")
    assert Rig.from_dict(FLEX.to_dict()) == FLEX
    assert Rig.from_dict(paper_rig().to_dict()) == paper_rig()
    assert paper_rig()["tactile"].n_channels == 360 and len(paper_rig()["tactile"].groups) == 15
    with pytest.raises(ValueError, match="sensor 's': duplicate channel names \\['a'\\]"):
        Sensor("s", ("a", "a"))
    with pytest.raises(ValueError, match="group 'g' names unknown channel"):
        Sensor("s", ("a",), groups={"g": ("z",)})
    with pytest.raises(ValueError, match="sensor 'flex': unknown setting\\(s\\) \\['chanels'\\]"):
        Sensor.from_dict("flex", {"chanels": 3})
    assert Sensor.from_dict("x", {"channels": 3}).channels == ("c0", "c1", "c2")


def test_generic_trials_keep_every_label_and_name_what_is_wrong():
    tr = flex_trial(repetition="2", object="cup")
    assert tr.metadata() == {"trial": "t1", "subject": "s1", "grasp": "tip", "repetition": "2", "object": "cup"}
    assert "force" not in tr.streams  # optional stream
    t = np.arange(5) / 40
    with pytest.raises(fd.DataError, match="stream 'glove'.*unknown stream; the rig 'flex4' declares \\('flex', 'force'\\)"):
        fd.build_trial("x", "s", {"flex": (t, np.ones((5, 4))), "glove": (t, np.ones((5, 1)))}, {}, FLEX)
    with pytest.raises(fd.DataError, match="trial 'x', stream 'flex': stream is missing"):
        fd.build_trial("x", "s", {}, {}, FLEX)
    with pytest.raises(fd.DataError, match="has 3 channels, the layout expects 4 .sensor 'flex'"):
        fd.build_trial("x", "s", {"flex": (t, np.ones((5, 3)))}, {}, FLEX)
    with pytest.raises(fd.DataError, match="value 101.0 deg at sample 2, channel 1 \\('b'\\) is above the maximum"):
        v = np.ones((5, 4))
        v[2, 1] = 101
        fd.build_trial("x", "s", {"flex": (t, v)}, {}, FLEX)
    with pytest.raises(fd.DataError, match="a trial without an id"):
        fd.build_trial("", "s", {"flex": (t, np.ones((5, 4)))}, {}, FLEX)


def test_one_file_store_round_trips_exactly_and_claims_its_name(tmp_path):
    rng = np.random.default_rng(1)
    trials = [flex_trial(f"t{i}", n=20 + i, values=rng.uniform(0, 100, (20 + i, 4)), repetition=str(i)) for i in range(3)]
    t = np.arange(7) / 10
    trials.append(fd.build_trial("t9", "s2", {"flex": (t, rng.uniform(0, 100, (7, 4))), "force": (t, rng.normal(size=(7, 1)))},
                                 {"grasp": "hook"}, FLEX))
    ds = fd.Dataset(tuple(trials), FLEX)
    p = fd.save(ds, tmp_path / "d.nc")
    again = fd.load(p)
    assert again.rig == FLEX and len(again) == 4
    for x, y in zip(ds, again):
        assert x.metadata() == y.metadata() and set(x.streams) == set(y.streams)
        for name in x.streams:
            assert x.streams[name] == y.streams[name]
    import xarray as xr

    with xr.open_dataset(p, engine="h5netcdf") as lazy:  # readable lazily, CF ragged layout
        assert lazy["flex_count"].attrs["sample_dimension"] == "flex_obs"
        assert int(lazy["flex_count"].sum()) == lazy.sizes["flex_obs"]
    with pytest.raises(FileExistsError):
        fd.save(ds, p)
    # a name that appears while the work runs is not replaced
    from hbm.outputs import OutputExists, claim_file, temp_sibling

    target = tmp_path / "late.nc"
    tmp = temp_sibling(target)
    tmp.write_text("mine")
    target.write_text("someone else's")
    with pytest.raises(OutputExists):
        claim_file(tmp, target)
    assert target.read_text() == "someone else's" and not tmp.exists()


@pytest.mark.parametrize("layout", ["per_trial", "long"])
def test_csv_export_and_import_in_both_layouts(tmp_path, layout):
    rng = np.random.default_rng(2)
    ds = fd.Dataset(tuple(flex_trial(f"t{i}", values=rng.uniform(0, 100, (40, 4)), repetition=str(i))
                          for i in range(3)), FLEX)
    fd.to_csv(ds, tmp_path / "csv", layout)
    again = fd.from_csv(tmp_path / "csv", FLEX)
    for x, y in zip(ds, again):
        assert x.metadata() == y.metadata()
        np.testing.assert_allclose(y.streams["flex"].values, x.streams["flex"].values, rtol=1e-9)


def test_csv_errors_name_file_line_and_column(tmp_path):
    d = tmp_path / "csv"
    fd.to_csv(fd.Dataset((flex_trial("t1"), flex_trial("t2")), FLEX), d, "long")
    meta = (d / "metadata.csv").read_text()
    (d / "metadata.csv").write_text("\ufeff" + meta)  # Excel's byte-order mark is fine
    assert len(fd.from_csv(d, FLEX)) == 2
    lines = (d / "flex.csv").read_text().splitlines()
    lines[3] = lines[3].replace(lines[3].split(",")[2], "abc", 1)
    (d / "flex.csv").write_text("\n".join(lines))
    with pytest.raises(fd.DataError, match="flex.csv: line 4, column 'a': 'abc' is not a number"):
        fd.from_csv(d, FLEX)
    lines[0] = lines[0].replace(",b,", ",B,")
    (d / "flex.csv").write_text("\n".join(lines))
    with pytest.raises(fd.DataError, match="flex.csv: line 1: the columns do not match sensor 'flex' of the rig; "
                                           "missing \\['b'\\]; not declared \\['B'\\]"):
        fd.from_csv(d, FLEX)
    lines[0] = lines[0].replace(",B,", ",b,")
    lines[3] = lines[3].replace("abc", "101")
    (d / "flex.csv").write_text("\n".join(lines))
    with pytest.raises(fd.DataError, match="flex.csv: line 4: trial 't1', stream 'flex', field 'values': value 101.0 deg "
                                           "at sample 2, channel 0 .'a'. is above the maximum 100.0 of the sensor "
                                           "\\(fix the data, or declare"):
        fd.from_csv(d, FLEX)
    lines[3] = lines[3].replace("101", "50")
    (d / "flex.csv").write_text("\n".join(ln for ln in lines if not ln.startswith("t2,")))
    with pytest.raises(fd.DataError, match="flex.csv: no rows for trial 't2' .*every trial needs its 'flex' stream"):
        fd.from_csv(d, FLEX)
    (d / "flex.csv").unlink()
    with pytest.raises(fd.DataError, match="t1/flex.csv: not found .stream 'flex' of trial 't1'"):
        fd.from_csv(d, FLEX)
    (d / "metadata.csv").write_text("trial,subject\n../x,s1\n")
    with pytest.raises(fd.DataError, match="line 2, column 'trial': trial id '../x' cannot name a folder"):
        fd.from_csv(d, FLEX)


# ------------------------------------------------------------------------------------------------
# discretisers and feature warnings


def test_discretisers():
    x = np.r_[np.linspace(0, 9, 100), 1000.0]  # one outlier
    assert spec.fit_edges(x, spec.Discretise("range", 3), "f") == pytest.approx((1000 / 3, 2000 / 3))
    robust = spec.fit_edges(x, spec.Discretise("robust", 3, percentiles=(0, 99)), "f")
    assert robust[1] < 10  # the outlier does not stretch the levels
    tied = np.r_[np.zeros(70), np.linspace(1, 2, 30)]
    with pytest.warns(spec.FeatureWarning, match="feature 'f': quantile edges tie"):
        e = spec.fit_edges(tied, spec.Discretise("quantile", 3), "f")
    assert 0 < e[0] < 1  # zeros stay together in the lowest level
    assert len(set(np.searchsorted(e, tied, side="right"))) == len(e) + 1
    c1, c2, c3 = (np.random.default_rng(i).normal(m, 0.1, n) for i, (m, n) in enumerate(((1, 200), (5, 100), (9, 100))))
    (t,) = spec.fit_edges(np.r_[c1, c2], spec.Discretise("otsu", 2), "f")
    assert c1.max() <= t < c2.min()  # the threshold falls in the gap
    a, b = spec.fit_edges(np.r_[c1, c2, c3], spec.Discretise("otsu", 3), "f")
    assert c1.max() <= a < c2.min() and c2.max() <= b < c3.min()
    assert spec.fit_edges(x, spec.Discretise("given", 2, edges=(3.0,)), "f") == (3.0,)
    assert spec.default_states(2) == ("low", "high") and spec.default_states(7)[-1] == "level6"
    with pytest.raises(ValueError, match="feature 'f': method 'given' needs 2 edges"):
        spec.Discretise("given", 3, edges=(1.0,)).check("feature 'f'")
    with pytest.raises(ValueError, match="2 state labels .* for 3 levels"):
        spec.Discretise("range", 3, ("a", "b")).check("feature 'f'")


def test_feature_warnings_name_the_feature_and_the_reason():
    n = 60
    rng = np.random.default_rng(3)
    base = rng.uniform(10, 90, n)
    v = np.column_stack([base, 100 - base + rng.normal(0, 1, n), np.full(n, 5.0), base])
    v[:20, 3] = 100.0  # pinned at the sensor's maximum
    tr = fd.build_trial("t", "s", {"flex": (np.arange(n) / 40, v)}, {}, FLEX)
    fsp = spec.FeatureSpec((spec.Feature("all", "flex", None, "mean"),), 40.0)
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        spec.extract(fd.Dataset((tr,), FLEX), fsp)
    msgs = " | ".join(str(x.message) for x in w)
    assert "feature 'all': channel(s) ['c'] of stream 'flex' are constant" in msgs
    assert "channel(s) ['d'] of stream 'flex' sit at their maximum" in msgs
    assert "channel(s) ['b'] of stream 'flex' move against the other channels" in msgs


def test_only_declared_features_are_computed_and_labels_follow_levels():
    tr = flex_trial(values=np.tile([10.0, 50.0, 50.0, 30.0], (40, 1)) + np.arange(40)[:, None])
    fsp = spec.FeatureSpec((spec.Feature("d", "flex", ("d",), "channel", discretise=spec.Discretise("range", 4)),), 40.0)
    fs, disc = spec.extract(fd.Dataset((tr,), FLEX), fsp)
    assert [v for v in fs.data_vars if not v.startswith("mask") and v != "t"] == ["d"]
    assert fs["d"].attrs["states"] == ["low", "medium_low", "medium_high", "high"]
    assert sorted(set(fs["d"].values[0].tolist())) == [0, 1, 2, 3]
    assert fs["grasp"].values.tolist() == ["tip"]
    assert spec.Discretiser.from_dict(json.loads(json.dumps(disc.to_dict()))) == disc


def test_a_smoothing_declared_in_seconds_spans_the_same_time_at_every_rate():
    """``smoothing_s`` becomes an odd window of samples at the spec's rate (0.3 s: 13 samples at
    40 Hz, 3 at 10 Hz; a speed's window at least polyorder + 1); the declaration round-trips in
    seconds, and the features are those of the same window given in samples."""
    d = {"source": "flex", "channels": ["d"], "reduction": "channel", "smoothing_s": 0.3, "levels": 4}
    assert spec.FeatureSpec((spec.Feature.from_dict("d", d),), 40.0)["d"].smoothing == 13
    assert spec.FeatureSpec((spec.Feature.from_dict("d", d),), 10.0)["d"].smoothing == 3
    assert spec.FeatureSpec((spec.Feature.from_dict("d", dict(d, smoothing_s=0.01)),), 40.0)["d"].smoothing == 1
    fast = spec.FeatureSpec((spec.Feature("v", "position", reduction="speed", smoothing_s=0.05),), 30.0)
    assert fast["v"].smoothing == 3
    fsp = spec.FeatureSpec((spec.Feature.from_dict("d", d),), 40.0)
    back = spec.FeatureSpec.from_dict(json.loads(json.dumps(fsp.to_dict())))
    assert back.to_dict() == fsp.to_dict() and back["d"].smoothing == 13
    assert fsp.to_dict()["features"]["d"]["smoothing_s"] == 0.3
    assert "smoothing" not in fsp.to_dict()["features"]["d"]
    rng = np.random.default_rng(3)
    tr = flex_trial(n=80, values=rng.uniform(0, 100, (80, 4)))
    samples = spec.FeatureSpec((spec.Feature("d", "flex", ("d",), "channel", smoothing=13,
                                             discretise=spec.Discretise("range", 4)),), 40.0)
    a, _ = spec.extract(fd.Dataset((tr,), FLEX), fsp)
    b, _ = spec.extract(fd.Dataset((tr,), FLEX), samples)
    np.testing.assert_array_equal(a["d"].values, b["d"].values)
    assert len(set(a["d"].values[0].tolist())) > 1
    # found by review: both given in Python, numpy seconds, a window longer than any recording,
    # and a speed feature checked before a spec resolved its seconds
    with pytest.raises(ValueError, match="'d': give smoothing \\(samples\\) or smoothing_s"):
        spec.Feature("d", "flex", smoothing=5, smoothing_s=0.3)
    assert spec.FeatureSpec((spec.Feature("d", "flex", smoothing_s=np.float32(0.3)),), 40.0)["d"].smoothing == 13
    with pytest.raises(ValueError, match="feature 'd': smoothing_s = 1e\\+308 s at 40 Hz: .*longer than any"):
        spec.FeatureSpec((spec.Feature("d", "flex", smoothing_s=1e308),), 40.0)
    spec.Feature("v", "position", reduction="speed", smoothing_s=0.3).check()


# ------------------------------------------------------------------------------------------------
# study files


def test_shipped_studies_load_and_the_paper_study_is_eq1():
    assert set(hs.shipped()) >= {"paper", "flex_glove"}
    p = hs.paper()
    from hbm.networks import eq1

    assert p.network == eq1() and p.targets == ("B", "S") and p.evidence == ("O", "T", "F1", "F2", "F3", "X", "V")
    assert p.sample_labels == ("P",)
    f = hs.load("flex_glove")
    assert f.evidence == ("thumb", "index", "middle", "ring", "little") and f.latent == ()
    assert hs.Study.from_dict(json.loads(json.dumps(f.to_dict()))).to_dict() == f.to_dict()


def _flex_dict():
    return json.loads(json.dumps(hs.load("flex_glove").to_dict()))


@pytest.mark.parametrize("change, match", [
    (lambda d: d["network"]["variables"].pop("little") and d["features"].pop("little") and
     d["network"]["variables"].update(extra={"states": ["a", "b"], "plate": "sample", "parents": ["grasp"]}),
     "\\[network\\] variable 'extra' is neither a feature, a label nor latent"),
    (lambda d: d["features"]["thumb"].update(levels=2, states=["lo", "hi"]),
     "\\[features\\] feature 'thumb' has states \\('lo', 'hi'\\), the network's variable \\('low', 'medium', 'high'\\)"),
    (lambda d: d.update(targets=["thumb"]), "\\[targets\\] 'thumb' is per sample"),
    (lambda d: d["network"]["variables"]["thumb"]["parents"].insert(0, "thumb[t-1]") or d["features"].pop("little")
     and d.update(latent=["little"]),
     "\\[priors\\] \\['hierarchical'\\] on network 'flex_chain' with latent \\['little'\\]: the hierarchical "
     "model of a dynamic network \\(thumb\\[t-1\\] of thumb\\) with a latent chain is not built yet"),
    (lambda d: d["network"]["variables"]["thumb"]["parents"].insert(0, "thumb[t-1]") or
     d.update(priors=["uniform"], semantics=["paper"]),
     "\\[semantics\\] network 'flex_chain' is dynamic \\(thumb\\[t-1\\] of thumb\\): the paper's recursion"),
    (lambda d: d["features"]["thumb"].update(smoothing_s=0.3),
     "\\[features\\] feature 'thumb': give 'smoothing' \\(samples\\) or 'smoothing_s' \\(seconds\\), not both"),
    (lambda d: d["features"]["thumb"].pop("smoothing") and d["features"]["thumb"].update(smoothing_s=0),
     "\\[features\\] feature 'thumb': smoothing_s must be a number of seconds > 0, got 0"),
    (lambda d: d.update(priors=["flat"]), "\\[priors\\] unknown prior 'flat'"),
    (lambda d: d.update(priors=["informative"]), "\\[priors\\] 'informative' does not apply to network 'flex_chain'"),
    (lambda d: d["features"]["thumb"].update(source="glove"), "\\[features\\] feature 'thumb': source stream 'glove' is not in the rig"),
    (lambda d: d.update(folds={"kind": "leave_label_out"}), "\\[folds\\] kind 'leave_label_out' needs label"),
    (lambda d: d.update(inference={"n_draws": 0}), "\\[inference\\] n_draws must be an integer >= 1"),
    (lambda d: d.update(inference={"new_subject_paper_draws": 2.5}),
     "\\[inference\\] new_subject_paper_draws must be an integer >= 1"),
    (lambda d: d.update(inference={"temper": 0}), "\\[inference\\] temper must be a number in \\(0, 1\\]"),
    (lambda d: d.update(inference={"target_se": 0}), "\\[inference\\] target_se must be a number in \\(0, 1\\)"),
    (lambda d: d.update(inference={"oracle_target_se": "small"}),
     "\\[inference\\] oracle_target_se must be a number in \\(0, 1\\)"),
    (lambda d: d.update(inference={"temper": "yes"}), "\\[inference\\] temper must be a number in \\(0, 1\\]"),
    (lambda d: d.update(inference={"temper": "auto", "temper_grid": [1.5]}),
     "\\[inference\\] temper_grid must be a non-empty list of numbers in \\(0, 1\\]"),
    (lambda d: d.update(inference={"temper": 0.5}, semantics=["paper"]),
     "\\[inference\\] temper applies to the trial semantics"),
    (lambda d: d.update(inference={"temper_grid": [0.5, 0.1]}),
     "\\[inference\\] temper_grid is the exponents temper = \"auto\" chooses from"),
    (lambda d: d.update(goals={"accuracy": 0.02}), "\\[goals\\] unknown goal\\(s\\) \\['accuracy'\\]"),
    (lambda d: d.update(goals={"ece": -1}), "\\[goals\\] ece must be a finite number >= 0"),
    (lambda d: d.update(goals={"accuracy_gap": float("inf")}), "\\[goals\\] accuracy_gap must be a finite number"),
    (lambda d: d.update(report={"examples": {"tip": {"grasp": ["tip"]}}}),
     "\\[report\\] example 'tip': grasp = \\['tip'\\]; a metadata value is a string or a number"),
    (lambda d: d.update(goals={"ece_prior": "flat"}), "\\[goals\\] ece_prior 'flat' is not a prior"),
    (lambda d: d.update(report={"examples": {"tip": {}}}), "\\[report\\] example 'tip': give at least one"),
    (lambda d: d.update(report={"figures": 1}), "\\[report\\] expected a table with 'examples'"),
])
def test_study_errors_name_the_part_and_the_variable(change, match):
    d = _flex_dict()
    change(d)
    with pytest.raises(hs.StudyError, match="my.toml: " + match):
        hs.Study.from_dict(d, "my.toml")


def test_study_file_syntax_errors_name_the_file(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text("name = 'x'\n[rig\n")
    with pytest.raises(hs.StudyError, match="s.toml: not valid TOML"):
        hs.load(f)
    with pytest.raises(hs.StudyError, match="nope: no such study file .shipped studies: "):
        hs.load("nope")


# ------------------------------------------------------------------------------------------------
# the pipeline


def _paper_codes(net, fs, labels=False):
    """Eq. 1's codes of a paper FeatureSet, read by hand: the features, O and T from the metadata,
    and for training also P (per sample), B and S; with the sample mask."""
    ev = {n: np.asarray(fs[n].values, np.int32) for n in ("F1", "F2", "F3", "X", "V")}
    for var, col in (("O", "object"), ("T", "task")) + ((("B", "behaviour"), ("S", "success")) if labels else ()):
        ev[var] = np.array([net[var].states.index(str(x)) for x in fs[col].values], np.int32)
    mask = np.asarray(fs["mask"].values)
    if labels:
        ev["P"] = np.asarray(fs["P"].values, np.int32)
        mask = mask & np.asarray(fs["mask_P"].values)
    return ev, mask


def test_paper_study_equals_the_held_out_loop_written_out_by_hand(key):
    """The paper's study through hbm.pipeline equals the leave-one-subject-out loop written out
    with the paper's own functions: discretiser fitted without the held-out subject, conjugate
    posterior of the others, the fold's and prior's key, predictive on the held-out grasps. (Before ``hbm.evaluation.loso`` became a wrapper of the pipeline, its answers were
    checked to be bit-identical to the first implementation's, hierarchical and bands included.)"""
    from features import extract
    from hbm import collapsed, evaluation, infer, learn

    sim = evaluation.simulate(jax.random.key(3), subjects=3, repetitions=1, n_samples=20)
    priors = ("uniform", "bdeu")
    st = dataclasses.replace(hs.paper(), inference={"n_draws": 30})
    res = pipeline.run(st, sim.dataset, key, priors=priors, say=lambda m: None)
    net = st.network
    subj = np.array([t.subject for t in sim.dataset])
    _, k_rest = jax.random.split(key)
    for s, kf in zip(sorted(set(subj.tolist())), jax.random.split(k_rest, 3)):
        _, disc = extract.extract(sim.dataset.select(exclude=[s]))
        fs, _ = extract.extract(sim.dataset, discretiser=disc)
        test = np.flatnonzero(subj == s)
        data, mask = _paper_codes(net, fs.isel(trial=np.flatnonzero(subj != s)), labels=True)
        ev, qmask = _paper_codes(net, fs.isel(trial=test))
        for p, kp in zip(priors, jax.random.split(kf, len(priors))):
            _, k_answer = jax.random.split(kp)
            k_collapsed, k_draws = jax.random.split(k_answer)
            tabs = collapsed.from_posterior(learn.conjugate(net, data, p, mask=mask))
            # trial semantics: the collapsed predictive; the paper's recursion: Dirichlet draws
            want = {"trial": collapsed.predictive(tabs, ev, ("B", "S"), key=k_collapsed, n_draws=30, mask=qmask),
                    "paper": infer.predictive(net, tabs.sample(k_draws, 30), ev, ("B", "S"), semantics="paper",
                                              mask=qmask)}
            for sem in ("paper", "trial"):
                np.testing.assert_array_equal(res.probs[(p, sem)][test], want[sem].mean)
    assert res.truth["B"].tolist() == [net["B"].states.index(t.behaviour) for t in sim.dataset]


def test_a_latent_sample_variable_is_learnt_with_it_summed_out(key):
    """A network of the user's own with a per-sample variable no sensor gives ('effort'): the
    pipeline learns it latent (EM per prior) and still classifies held-out subjects."""
    d = _flex_dict()
    v = d["network"]["variables"]
    v["effort"] = {"states": ["low", "high"], "plate": "sample", "parents": ["grasp"]}
    for f in ("thumb", "index", "middle", "ring", "little"):
        v[f]["parents"] = ["effort"] if f == "thumb" else ["grasp", "effort"]
    d["latent"] = ["effort"]
    st = hs.Study.from_dict(d, "latent.toml")
    sim = simulate.simulate_study(st, jax.random.key(5), subjects=3, repetitions=2, n_samples=30, concentration=1.0)
    assert "effort" in sim.levels and all("effort" not in n for n in st.evidence)
    res = pipeline.run(st, sim.dataset, key, priors=("uniform",), say=lambda m: None,
                       truth={"population": sim.population, "subjects": sim.subject_tables})
    m = pipeline.scores(res, np.random.default_rng(0), n_boot=50)
    acc = m["priors"]["uniform"]["trial"]["grasp"]["accuracy"]
    ref = m["references"]["population_plugin"]["grasp"]["accuracy"]
    # 30 held-out trials of 5 classes: chance is 0.2; the plug-in of the true tables bounds it
    assert acc >= 0.6 and ref >= acc - 0.15, (acc, ref)


def test_references_are_the_answers_of_the_network_that_generated_the_data(key):
    """A second study (the flex glove: no pressure, no position, five grasp types): its data
    generated with the thumb's level lasting (``thumb | thumb[t-1], grasp``, subjects' rows at
    hbm.tables.lasting_concentrations), learnt with the study's own static network. The
    references are the generator's answers to the same evidence: the plug-in is its exact
    filter, the oracle its new-subject predictive (exact: every lag observed). A truth network
    that lacks a variable the study reads is refused before any work, naming it."""
    from hbm import collapsed, infer, tables

    st = dataclasses.replace(hs.load("flex_glove"), priors=("uniform",), inference={"n_draws": 20})
    gen = st.network.lasting(("thumb",))
    conc = tables.lasting_concentrations(gen, 30.0, {"thumb": 0.8})
    sim = simulate.simulate_study(dataclasses.replace(st, network=gen), jax.random.key(7), subjects=3, repetitions=1,
                                  n_samples=30, kappa=conc, persistence=0.8)
    truth = {"network": gen, "population": sim.population, "subjects": sim.subject_tables, "kappa": conc}
    res = pipeline.run(st, sim.dataset, key, truth=truth, say=lambda m: None)
    assert set(res.references) == {"population_plugin", "own_tables", "oracle_new_subject"}
    trials = list(sim.dataset)
    subj = np.array([t.subject for t in trials])
    test, train = np.flatnonzero(subj == "s2"), np.flatnonzero(subj != "s2")
    items = spec.continuous(sim.dataset, st.features)
    disc = spec.fit([items[j] for j in train], st.features, sim.dataset.rig)
    ev, qmask = pipeline.query_evidence(st, spec.feature_set(items, disc, st.features), test,
                                        pipeline.trial_codes(st, trials))
    want = infer.filter(gen, sim.population, ev, st.targets, semantics="trial", mask=qmask)
    np.testing.assert_allclose(res.references["population_plugin"][test], want, atol=2e-6)
    own = infer.filter(gen, sim.subject_tables["s2"], ev, st.targets, semantics="trial", mask=qmask)
    np.testing.assert_allclose(res.references["own_tables"][test], own, atol=2e-6)
    orc = collapsed.predictive(collapsed.known(gen, sim.population, conc), ev, st.targets, key=key, n_draws=4,
                               mask=qmask)
    np.testing.assert_array_equal(orc.se, 0.0)  # the thumb's lag is observed: exact
    np.testing.assert_allclose(res.references["oracle_new_subject"][test], orc.mean, atol=2e-6)
    bad = {**truth, "network": type(gen)(tuple(v for v in gen.variables if v.name != "little"), name="no_little")}
    with pytest.raises(ValueError, match="no variable 'little'"):
        pipeline.run(st, sim.dataset, key, truth=bad, say=lambda m: None)
    # the generator's tables without the generator: their shapes are not the study network's
    with pytest.raises(ValueError, match="population table 'thumb' has shape"):
        pipeline.run(st, sim.dataset, key, truth={k: v for k, v in truth.items() if k != "network"},
                     say=lambda m: None)


def test_the_study_file_says_which_simulated_levels_last():
    """The paper's study declares the demo's lasting velocity ([simulation] lasting), so nothing
    above the network names it; a bad declaration names the section and the variable."""
    from hbm import evaluation

    assert evaluation.paper_lasting() == {"V": 0.9}
    assert hs.Study.from_dict(hs.paper().to_dict()).simulation == {"lasting": {"V": 0.9}}
    for bad, match in (({"lasting": {"B": 0.5}}, "'B' is not a sample-level variable"),
                       ({"lasting": {"V": 1.0}}, r"rho must be a number in \[0, 1\)"),
                       ({"speed": 1}, "unknown setting")):
        d = hs.paper().to_dict()
        d["simulation"] = bad
        with pytest.raises(hs.StudyError, match=r"\[simulation\] .*" + match):
            hs.Study.from_dict(d)


def test_folds_of_every_kind():
    trials = [flex_trial(f"t{i}", repetition=str(i % 3)) for i in range(9)]
    trials = [dataclasses.replace(t, subject=f"s{i % 2}") for i, t in enumerate(trials)]
    st = hs.load("flex_glove")
    kinds = {"loso": {"kind": "loso"}, "leave_label_out": {"kind": "leave_label_out", "label": "repetition"},
             "kfold": {"kind": "kfold", "k": 4, "seed": 1}, "given": {"kind": "given", "test_subjects": ["s1"]}}
    for kind, f in kinds.items():
        d = _flex_dict()
        d["folds"] = f
        fl = pipeline.folds(hs.Study.from_dict(d), trials)
        test = np.concatenate([t for _, t in fl])
        assert len(set(test.tolist())) == len(test), kind  # each trial tested at most once
        if kind != "given":
            assert sorted(test.tolist()) == list(range(9)), kind
    assert [n for n, _ in pipeline.folds(st, trials)] == ["s0", "s1"]


def test_grasps_with_few_effective_draws_are_named(key):
    """Answers resting on fewer than ESS_WARN effective table draws are named in a warning and
    in the scores -- on the paper's study, where P is labelled for training but latent at query
    time, so its rows are sampled and 2 draws make every grasp such. (The flex study observes
    every variable: its answers are exact and warn of nothing, tests/test_study_e2e.py.)"""
    from hbm import evaluation

    st = dataclasses.replace(hs.paper(), inference={"n_draws": 2})
    sim = evaluation.simulate(jax.random.key(2), subjects=2, repetitions=1, n_samples=15)
    said = []
    res = pipeline.run(st, sim.dataset, key, priors=("uniform",), say=said.append)
    assert np.all(res.ess["uniform"] <= 2 + 1e-6)
    (w,) = [x for x in res.warnings if "effective table draws" in x]
    assert f"{len(res.trial_ids)} of {len(res.trial_ids)} grasps" in w and repr(res.trial_ids[0]) in w
    assert "inference.n_draws" in w and any(w in x for x in said)
    m = pipeline.scores(res, np.random.default_rng(0), n_boot=20)
    assert m["priors"]["uniform"]["trial"]["low_effective_draws_trials"] == res.trial_ids
    assert m["priors"]["uniform"]["trial"]["effective_draws_min"] <= 2 + 1e-6


def test_every_score_of_a_run_carries_its_monte_carlo_error(key, tmp_path):
    """Scores carry a Monte Carlo standard error beside the bootstrap interval; it shrinks with
    more table draws, and it survives save and load (the paper's study: P latent at query time)."""
    from hbm import evaluation

    st = hs.paper()
    sim = evaluation.simulate(jax.random.key(4), subjects=2, repetitions=1, n_samples=10)
    se = {}
    for n in (10, 160):
        res = pipeline.run(dataclasses.replace(st, inference={"n_draws": n}), sim.dataset, key, priors=("uniform",),
                           say=lambda m: None)
        m = pipeline.scores(res, np.random.default_rng(0), n_boot=20)
        se[n] = m["priors"]["uniform"]["trial"]["B"]["mc_se"]
        assert set(se[n]) >= {"accuracy", "log_loss", "brier", "ece"}
    assert 0 < se[160]["log_loss"] < se[10]["log_loss"] and 0 < se[160]["brier"] < se[10]["brier"], se
    pipeline.save(res, tmp_path)
    again = pipeline.load_run(tmp_path)
    np.testing.assert_array_equal(again.mc_se[("uniform", "trial")], res.mc_se[("uniform", "trial")])
    # each target's own marginal error (the particle filter's) survives too, and the scores read it
    for t in st.targets:
        np.testing.assert_array_equal(again.marginal_se[("uniform", "trial")][t], res.marginal_se[("uniform", "trial")][t])
    assert ("uniform", "paper") not in res.marginal_se             # weighted draws: no marginal error
    bound = dataclasses.replace(res, marginal_se={})
    m_bound = pipeline.scores(bound, np.random.default_rng(0), n_boot=20)["priors"]["uniform"]["trial"]["B"]["mc_se"]
    assert m_bound != se[160]     # the sum-of-entries bound is another (larger) error than the marginal's own


def test_a_demo_run_folder_of_before_the_study_pipeline_still_reads(tmp_path, rng):
    """Run folders the demo wrote before it ran the paper's study file (kind
    grasp-hbm-paper-predictions: B and S as dimensions, references by their own names) read as
    a study run of the paper's study, and score."""
    import json

    import xarray as xr

    from hbm.networks import eq1, to_spec

    net = eq1()
    n, m = 6, 5
    probs = rng.dirichlet(np.ones(8), size=(1, 2, n, m)).reshape(1, 2, n, m, 4, 2)
    plug = rng.dirichlet(np.ones(8), size=(n, m)).reshape(n, m, 4, 2)
    ds = xr.Dataset({"probs": (("prior", "semantics", "trial", "time", "B", "S"), probs),
                     "times": (("trial", "time"), np.tile(np.arange(m) / 30.0, (n, 1))),
                     "truth_B": ("trial", rng.integers(0, 4, n).astype(np.int8)),
                     "truth_S": ("trial", rng.integers(0, 2, n).astype(np.int8)),
                     "ess": (("prior", "trial"), np.full((1, n), 50.0)),
                     "population_plugin": (("trial", "time", "B", "S"), plug)},
                    coords={"prior": ["uniform"], "semantics": ["paper", "trial"], "trial": [f"t{i}" for i in range(n)],
                            "B": list(net["B"].states), "S": list(net["S"].states),
                            "subject": ("trial", ["s1", "s1", "s2", "s2", "s3", "s3"])})
    ds.attrs.update({"kind": "grasp-hbm-paper-predictions", "hbm_network": json.dumps(to_spec(net)),
                     "hbm_network_name": net.name, "settings": "{}", "timings": "{}", "diagnostics": "{}"})
    ds.to_netcdf(tmp_path / "predictions.nc", engine="h5netcdf")
    res = pipeline.load_run(tmp_path)
    assert res.study.name == "paper" and res.priors == ("uniform",) and res.study.semantics == ("paper", "trial")
    np.testing.assert_array_equal(res.probs[("uniform", "trial")], probs[0, 1])
    np.testing.assert_array_equal(res.references["population_plugin"], plug)
    assert res.truth["B"].tolist() == ds["truth_B"].values.tolist() and res.mask.all()
    sc = pipeline.scores(res, np.random.default_rng(0), n_boot=20)
    assert sc["reference"] == "population_plugin" and set(sc["priors"]["uniform"]["trial"]) >= {"B", "S"}
    # the paper study's goals: the gaps against the reference; the ECE goal is of a prior this
    # run lacks, which is said, not silently dropped
    assert set(sc["goals"]) == {"accuracy", "log_loss"}
    assert any("ECE goal is of prior 'hierarchical'" in w for w in sc["warnings"])
    res.references.clear()
    sc = pipeline.scores(res, np.random.default_rng(0), n_boot=20)
    assert sc["goals"] == {} and any("need a reference" in w for w in sc["warnings"])
    assert sc["priors"]["uniform"]["trial"]["B"]["accuracy"] == pytest.approx(
        np.mean(probs[0, 1, :, -1].sum(-1).argmax(-1) == res.truth["B"]))


def test_a_particle_filter_warning_names_its_prior_and_fold():
    """BDeu leaves P rows that no training trial of a fold reached at 1/32 of a pseudo-count; the
    particle filter's warning about them reaches the run's warnings with the prior and the fold
    it concerns (it used to go to stderr bare, naming neither)."""
    from hbm import evaluation

    sim = evaluation.simulate(jax.random.key(0), subjects=3, repetitions=1, n_samples=12)
    items = evaluation.continuous_features(sim.dataset)
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        r = evaluation.loso(sim.network, items, jax.random.key(1), priors=("bdeu",), n_draws=16, progress=False,
                            say=lambda msg: None)
    named = [m for m in r.warnings if "(hbm.particles)" in m]
    assert named and all(m.startswith("prior bdeu, fold '") for m in named)
    assert "open rows with concentrations below 1 in all: 'P' (a row total of 0.0312)" in named[0]
    assert not [x for x in w if "(hbm.particles)" in str(x.message)]     # said once, in the run's warnings
