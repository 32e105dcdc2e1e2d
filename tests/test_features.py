import json

import numpy as np
import pytest

from features import data as fd
from features import extract as fx
from features import layouts
from features.resample import repair_timestamps, resample

TL, GL = layouts.tekscan_grip(), layouts.cyberglove_22()


def streams(duration=2.0, tactile_hz=100.0, glove_hz=90.0, cam_hz=30.0, pressure=None, flex=None, pos=None):
    tt = np.arange(0, duration, 1 / tactile_hz)
    tg = np.arange(0, duration, 1 / glove_hz) + 0.003
    tc = np.arange(0, duration, 1 / cam_hz) + 0.001
    p = np.full((len(tt), 360), 5.0) if pressure is None else pressure(tt)
    g = np.full((len(tg), 22), 10.0) if flex is None else flex(tg)
    x = np.stack([0.1 * tc, 0 * tc, 0 * tc], 1) if pos is None else pos(tc)
    return {"tactile": (tt, p), "glove": (tg, g), "position": (tc, x)}


def trial(tid="t0", **kw):
    return fd.make_trial(tid, "s1", "mug", "pickup_place", streams(**kw), "strong_sudden", True)


def test_layouts_are_the_papers():
    assert TL.n_cells == 360 and len(TL.regions) == 15
    assert TL.region_of("F1") == "index_distal" and TL.region_of("F3") == "index_proximal"
    assert GL.n_joints == 22
    fingers = dict(GL.finger_joints)
    assert len(fingers["thumb"]) == 2 and all(len(fingers[f]) == 3 for f in layouts.FINGERS[1:])
    assert layouts.TactileLayout.from_dict(TL.to_dict()) == TL
    assert layouts.GloveLayout.from_dict(GL.to_dict()) == GL
    with pytest.raises(ValueError, match="region 'b' has no cells"):
        layouts.TactileLayout(("a", "b"), (0, 0), ())
    with pytest.raises(ValueError, match="unknown joint 'j9'"):
        layouts.GloveLayout(("j0",), (("index", ("j9",)),), ())


def test_resampling_is_exact_on_linear_signals():
    tr = trial(pressure=lambda t: np.repeat((3 + 2 * t)[:, None], 360, 1),
               flex=lambda t: np.repeat((20 + 10 * t)[:, None], 22, 1),
               pos=lambda t: np.stack([0.5 * t, 0.2 * t, 0.1 + 0 * t], 1))
    r = resample(tr, rate=30.0)
    g = r.time
    assert np.allclose(np.diff(g), 1 / 30)
    assert g[0] == pytest.approx(0.003) and g[-1] <= 2.0
    np.testing.assert_allclose(r.values["tactile"][:, 7], 3 + 2 * g, atol=1e-12)
    np.testing.assert_allclose(r.values["glove"][:, 0], 20 + 10 * g, atol=1e-12)
    np.testing.assert_allclose(r.values["position"][:, 0], 0.5 * g, atol=1e-12)
    assert r.mask.all()


def test_tracking_dropouts_become_mask_not_zeros():
    def pos(t):
        x = np.stack([0.3 * t, 0 * t, 0 * t], 1)
        x[(t > 0.5) & (t < 0.8)] = np.nan
        return x

    r = resample(trial(pos=pos), rate=30.0)
    lost = (r.time > 0.45) & (r.time < 0.85)
    assert not r.valid["position"][(r.time > 0.5) & (r.time < 0.8)].any()
    assert r.valid["position"][~lost].all()
    assert np.isnan(r.values["position"][~r.valid["position"]]).all()
    assert r.valid["tactile"].all()


def test_extractors_on_hand_made_streams():
    def pressure(t):
        p = np.zeros((len(t), 360))
        p[:, TL.cells("index_distal")] = 40.0
        p[:, TL.cells("index_middle")[:10]] = 30.0  # half the region's 20 cells
        return p

    def flex(t):
        g = np.zeros((len(t), 22))
        g[:, GL.columns("index")] = [30.0, 60.0, 90.0]
        return g

    speed = 0.25
    tr = trial(pressure=pressure, flex=flex, pos=lambda t: np.stack([0.6 * speed * t, 0.8 * speed * t, 0 * t], 1))
    c = fx.continuous(resample(tr), TL, GL)
    np.testing.assert_allclose(c.values["F1"], 40.0)
    np.testing.assert_allclose(c.values["F2"], 15.0)
    np.testing.assert_allclose(c.values["F3"], 0.0)
    np.testing.assert_allclose(c.values["X"], 60.0)
    np.testing.assert_allclose(c.values["V"][c.valid["V"]], speed, rtol=1e-9)


def test_hand_speed_bridges_short_losses_of_the_track_inside_it():
    """A camera that loses the hand for up to half the speed window (4 frames at 30 Hz) costs no
    speed sample; a longer loss, losses adding up to more within a window, or one at either end
    invalidate every window reaching them."""
    from features.spec import hand_speed

    rate, speed = 30.0, 0.25
    t = np.arange(90) / rate
    pos = np.stack([0.6 * speed * t, 0.8 * speed * t, 0 * t], 1)

    def valid_with(*runs):
        ok = np.ones(90, bool)
        for a, b in runs:
            ok[a:b] = False
        return ok

    v, ok = hand_speed(pos, valid_with((20, 24), (50, 52)), rate)  # gaps of 4 and 2 samples
    assert ok.all()
    np.testing.assert_allclose(v, speed, rtol=1e-9)  # a straight track: interpolation is exact
    _, ok = hand_speed(pos, valid_with((20, 25)), rate)  # 5 samples: longer than window // 2
    assert not ok[16:29].any() and ok[:16].all() and ok[29:].all()
    _, ok = hand_speed(pos, valid_with((0, 2)), rate)  # at the start: nothing to interpolate from
    assert not ok[:6].any() and ok[6:].all()
    # short losses that add up: every other frame lost, or two 4-frame losses a frame apart,
    # leave windows with more interpolated positions than measured ones
    every_other = np.ones(90, bool)
    every_other[20:70:2] = False
    _, ok = hand_speed(pos, every_other, rate)
    assert not ok[24:65:2].any() and ok[25:66:2].all()  # 5 of 9 lost at even centres, 4 at odd ones
    _, ok = hand_speed(pos, valid_with((30, 34), (35, 39)), rate)
    assert not ok[32:37].any() and ok[:26].all() and ok[43:].all()
    _, ok = hand_speed(pos, valid_with((50, 52)), rate, max_gap=0)  # every window wholly measured
    assert not ok[46:56].any() and ok[:46].all() and ok[56:].all()
    with pytest.raises(ValueError, match="max_gap"):
        hand_speed(pos, valid_with(), rate, max_gap=-1)


def test_discretiser_levels_split_the_range_and_round_trip(tmp_path):
    tr = trial(flex=lambda t: np.repeat(np.interp(t, [0, 2], [0, 90])[:, None], 22, 1))
    fs, disc = fx.extract(fd.Dataset((tr,)), speed_threshold=0.05)
    lo, hi = disc.edges["X"]
    c = fx.continuous(resample(tr), TL, GL)
    xmin, xmax = c.values["X"].min(), c.values["X"].max()
    assert lo == pytest.approx(xmin + (xmax - xmin) / 3) and hi == pytest.approx(xmin + 2 * (xmax - xmin) / 3)
    codes = fs["X"].values[0]
    assert codes[0] == 0 and codes[len(codes) // 2] == 1 and codes[len(codes) - 1] == 2
    assert disc.codes("X", np.array([lo - 1, lo + 1, hi - 1, hi + 1, lo, hi])).tolist() == [0, 1, 1, 2, 1, 2]
    f = disc.save(tmp_path / "disc.json")
    assert fx.Discretiser.load(f) == disc
    with pytest.raises(FileExistsError):
        disc.save(f)
    # applied unchanged to other trials: the held-out trial's range does not move the edges
    other = trial("t1", flex=lambda t: np.full((len(t), 22), 500.0))
    fs2, disc2 = fx.extract(fd.Dataset((other,)), discretiser=disc)
    assert disc2 is disc and (fs2["X"].values[0][fs2["mask"].values[0]] == 2).all()


def test_featureset_layout():
    ds = fd.Dataset((trial("a"), trial("b", duration=1.0)))
    fs, _ = fx.extract(ds, speed_threshold=0.05)
    assert fs["F1"].dims == ("trial", "time")
    assert list(fs["trial"].values) == ["a", "b"]
    assert fs["subject"].values.tolist() == ["s1", "s1"]
    assert not fs["mask"].values[1, 40:].any()  # shorter trial padded with mask False
    from hbm import pipeline
    from hbm import study as hs

    st = hs.paper()
    ev, mask = pipeline.query_evidence(st, fs, np.arange(2), pipeline.feature_codes(st, fs, required=["O", "T"]))
    assert ev["O"].tolist() == [0, 0] and ev["F1"].shape == fs["F1"].shape and mask.shape == fs["F1"].shape


def test_dataset_round_trip_exact(tmp_path):
    def pos(t):
        x = np.stack([np.sin(t), np.cos(t), t], 1)
        x[3] = np.nan
        return x

    rng = np.random.default_rng(0)
    ds = fd.Dataset((trial("a", pressure=lambda t: rng.gamma(2.0, 3.0, (len(t), 360)), pos=pos), trial("b/2")))
    p = fd.save(ds, tmp_path / "ds")
    again = fd.load(p)
    assert len(again) == 2
    for x, y in zip(ds, again):
        assert x.metadata() == y.metadata()
        for name in x.streams:
            assert x.streams[name] == y.streams[name], name
    with pytest.raises(FileExistsError):
        fd.save(ds, p)
    assert len(fd.load(p)) == 2  # the refused save left the data intact


def test_csv_import(tmp_path):
    tr = trial("t7")
    cols = fd.csv_columns()
    (tmp_path / "t7").mkdir()
    for name in ("tactile", "glove", "position"):
        s = tr.streams[name]
        rows = np.column_stack([s.time, s.values])
        np.savetxt(tmp_path / "t7" / f"{name}.csv", rows, delimiter=",", header=",".join(cols[name]), comments="")
    (tmp_path / "metadata.csv").write_text("trial,subject,object,task,behaviour,success\n"
                                           "t7,s1,mug,pickup_place,strong_sudden,success\n")
    ds = fd.from_csv(tmp_path)
    assert ds[0].metadata() == tr.metadata()
    np.testing.assert_allclose(ds[0].streams["tactile"].values, tr.streams["tactile"].values)
    bad = (tmp_path / "t7" / "glove.csv").read_text().splitlines()
    bad[5] = bad[5] + ",1.0"
    (tmp_path / "t7" / "glove.csv").write_text("\n".join(bad))
    with pytest.raises(fd.DataError, match="glove.csv: line 6: 24 fields, expected 23 .header: time, "):
        fd.from_csv(tmp_path)


def _with(stream, fn, **kw):
    s = streams(**kw)
    t, v = s[stream]
    s[stream] = fn(t, v.copy())
    return s


def _set(v, i, c, x):
    v[i, c] = x
    return v


@pytest.mark.parametrize("s, match", [
    (_with("tactile", lambda t, v: (t, _set(v, 3, 7, np.nan))), "stream 'tactile', field 'values': non-finite value nan at sample 3, channel 7"),
    (_with("tactile", lambda t, v: (t, _set(v, 3, 7, np.inf))), "stream 'tactile'.*non-finite value inf"),
    (_with("tactile", lambda t, v: (t, _set(v, 2, 1, -0.5))), "stream 'tactile'.*value -0.5 kPa at sample 2, channel 1 .*below the minimum 0.0"),
    (_with("tactile", lambda t, v: (t, v[:, :359])), "stream 'tactile'.*359 channels, the layout expects 360"),
    (_with("glove", lambda t, v: (t, v[:, :20])), "stream 'glove'.*20 channels, the layout expects 22"),
    (_with("glove", lambda t, v: (t[:0], v[:0])), "stream 'glove', field 'time': stream is empty"),
    (_with("glove", lambda t, v: (np.r_[t[:5], t[4], t[6:]], v)), "stream 'glove', field 'time': duplicate timestamp at sample 5"),
    (_with("glove", lambda t, v: (np.r_[t[:5], t[3], t[6:]], v)), "stream 'glove', field 'time': non-monotonic"),
    (_with("position", lambda t, v: (t, _set(v, 2, 0, np.nan))), "stream 'position'.*whole NaN row"),
])
def test_bad_streams_name_trial_stream_field(s, match):
    with pytest.raises(fd.DataError, match="trial 'bad'.*" + match):
        fd.make_trial("bad", "s1", "mug", "pickup_place", s)


def test_bad_metadata_and_short_trials():
    with pytest.raises(fd.DataError, match="trial 'x', field 'subject': missing metadata"):
        fd.make_trial("x", "", "mug", "pickup_place", streams())
    with pytest.raises(fd.DataError, match="field 'object': unknown label 'bottle'"):
        fd.make_trial("x", "s", "bottle", "pickup_place", streams(), objects=("mug", "rubik_cube"))
    s = streams()
    del s["glove"]
    with pytest.raises(fd.DataError, match="stream 'glove': stream is missing"):
        fd.make_trial("x", "s", "mug", "pickup_place", s)
    short = fd.make_trial("short", "s", "mug", "pickup_place", streams(duration=0.2))
    with pytest.raises(fd.DataError, match="trial 'short', stream 'position'.*shorter than the smoothing window of 9"):
        fx.extract(fd.Dataset((short,)))


def test_corrupt_and_truncated_files(tmp_path):
    p = fd.save(fd.Dataset((trial("a"),)), tmp_path / "ds.nc")
    p.write_bytes(p.read_bytes()[:200])
    with pytest.raises(fd.DataError, match="ds.nc: not a readable dataset file"):
        fd.load(p)
    (tmp_path / "empty").mkdir()
    with pytest.raises(fd.DataError, match="not a dataset .no dataset.nc or dataset.json"):
        fd.load(tmp_path / "empty")


def test_first_version_directories_still_load(tmp_path):
    ds = fd.Dataset((trial("a"), trial("b")))
    d = fd.save_directory(ds, tmp_path / "old")
    again = fd.load(d)
    assert [t.metadata() for t in again] == [t.metadata() for t in ds]
    assert again[1].streams["tactile"] == ds[1].streams["tactile"]
    meta = json.loads((d / "dataset.json").read_text())
    meta["trials"][0]["file"] = "../../outside.nc"
    (d / "dataset.json").write_text(json.dumps(meta))
    with pytest.raises(fd.DataError, match="trial entry 0 .'a'. names the file '../../outside.nc' outside"):
        fd.load(d)
    meta["trials"][0]["file"] = "trials/00000.nc"
    (d / "dataset.json").write_text(json.dumps(meta))
    f = d / "trials" / "00000.nc"
    f.write_bytes(f.read_bytes()[:200])
    with pytest.raises(fd.DataError, match="corrupt or truncated trial file \\(trial 'a'\\)"):
        fd.load(d)
    (d / "dataset.json").write_text("{not json")
    with pytest.raises(fd.DataError, match="dataset.json: corrupt JSON"):
        fd.load(d)
    (d / "dataset.json").write_text(json.dumps({"format": "other"}))
    with pytest.raises(fd.DataError, match="not a grasp-hbm-dataset index"):
        fd.load(d)


def test_repair_timestamps_is_opt_in():
    s = fd.Stream(np.array([0.0, 0.2, 0.1, 0.2, 0.3]), np.arange(5.0)[:, None])
    r = repair_timestamps(s)
    assert r.time.tolist() == [0.0, 0.1, 0.2, 0.3] and r.values[:, 0].tolist() == [0, 2, 1, 4]
