"""Datasets larger than memory (issue 12, item 6): the one-file store written and read chunk by
chunk, and a discretiser and conjugate posterior streamed through it that equal the in-memory
ones -- on the flex-glove study (no Eq. 1 variable) and on the paper's."""

import dataclasses
import warnings

import jax
import numpy as np
import pytest

from features import data as fd
from features import simulate, stream
from features import spec as fspec
from hbm import pipeline
from hbm import study as hs


@pytest.fixture(scope="module")
def flex():
    st = hs.load("flex_glove")
    sim = simulate.simulate_study(st, jax.random.key(11), subjects=3, repetitions=3, n_samples=40)
    return st, sim.dataset


@pytest.fixture(scope="module")
def paper():
    st = hs.paper()
    sim = simulate.simulate_study(st, jax.random.key(12), subjects=2, repetitions=1, n_samples=25)
    return st, sim.dataset


def _written_in_chunks(ds, path, size):
    with fd.StoreWriter(path, ds.rig, ds.labels) as w:
        for i in range(0, len(ds), size):
            w.append(ds.trials[i:i + size])
    return path


def test_a_store_written_in_chunks_is_the_saved_dataset_and_reads_back_in_chunks(flex, tmp_path):
    _, ds = flex
    p = _written_in_chunks(ds, tmp_path / "chunked.nc", 7)
    assert fd.load(p) == ds
    with fd.open_store(p) as store:
        assert len(store) == len(ds) and store.rig == ds.rig
        assert store.subjects == [t.subject for t in ds]
        got = [t for part in store.chunks(5) for t in part]
        assert fd.Dataset(tuple(got), ds.rig) == ds
        # a subject selection reads each consecutive run of its trials
        mine = [t for part in store.chunks(4, exclude=["s2"]) for t in part]
        assert fd.Dataset(tuple(mine), ds.rig) == ds.select(exclude=["s2"])
        with pytest.raises(fd.DataError, match=r"no subject\(s\) \['s9'\]"):
            list(store.chunks(4, subjects=["s9"]))


def test_the_writer_never_leaves_a_partial_file_or_overwrites(flex, tmp_path):
    _, ds = flex
    p = tmp_path / "d.nc"
    with pytest.raises(fd.DataError, match="label.*not declared"):
        with fd.StoreWriter(p, ds.rig, labels=("grasp",)) as w:
            w.append(ds.trials[:3])
    assert not p.exists() and list(tmp_path.iterdir()) == []
    fd.save(ds, p)
    before = p.read_bytes()
    with pytest.raises(FileExistsError):
        fd.StoreWriter(p, ds.rig, ds.labels)
    assert p.read_bytes() == before


def _variants(spec):
    """The study's features, and the same with every other method (quantile, 3-level Otsu)."""
    out = [spec]
    for method, levels in (("quantile", 3), ("otsu", 3), ("robust", 4)):
        feats = []
        for f in spec.features:
            if f.label or f.discretise.method in ("given", "codes") or f.reduction == "speed":
                feats.append(f)
            else:
                feats.append(dataclasses.replace(f, discretise=fspec.Discretise(method, levels)))
        out.append(dataclasses.replace(spec, features=tuple(feats)))
    return out


@pytest.mark.parametrize("fine_bins", [stream.FINE_BINS, 8])
def test_the_streamed_discretiser_is_the_in_memory_one_for_every_method(fine_bins, flex, tmp_path, monkeypatch):
    # 8 bins: many samples share the bin of an order statistic, which is then found inside it
    monkeypatch.setattr(stream, "FINE_BINS", fine_bins)
    st, ds = flex
    p = _written_in_chunks(ds, tmp_path / "d.nc", 8)
    train = ds.select(exclude=["s1"])
    with fd.open_store(p) as store, warnings.catch_warnings():
        warnings.simplefilter("ignore", fspec.FeatureWarning)
        for sp in _variants(st.features):
            want = fspec.fit(fspec.continuous(train, sp), sp, ds.rig)
            got = stream.fit(store, sp, exclude=["s1"], chunk=6)
            methods = {f.discretise.method for f in sp.features}
            for name in want.edges:
                # robust percentiles interpolate exact order statistics by numpy's rule, written out
                np.testing.assert_allclose(got.edges[name], want.edges[name], rtol=1e-13, atol=0,
                                           err_msg=f"{name} ({methods})")
            assert got.states == want.states and got.feature_spec() == want.feature_spec()


@pytest.mark.parametrize("which", ["flex", "paper"])
def test_a_streamed_posterior_is_the_in_memory_posterior(which, flex, paper, tmp_path):
    st, ds = {"flex": flex, "paper": paper}[which]
    p = _written_in_chunks(ds, tmp_path / "d.nc", 5)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", fspec.FeatureWarning)
        fs, disc = fspec.extract(ds, st.features)
        want = pipeline.fit_features(st, fs, "bdeu", jax.random.key(0), progress=False)
        with fd.open_store(p) as store:
            got, got_disc = pipeline.fit_stream(st, store, "bdeu", chunk=4, progress=False)
    for name, e in disc.edges.items():
        np.testing.assert_allclose(got_disc.edges[name], e, rtol=1e-13, atol=0)
    for n in st.network.names:
        np.testing.assert_array_equal(got.concentration[n], want.concentration[n], err_msg=n)


def test_streaming_errors_are_named_before_any_sample_is_read(flex, tmp_path):
    st, ds = flex
    p = _written_in_chunks(ds, tmp_path / "d.nc", 50)
    with fd.open_store(p) as store:
        with pytest.raises(fd.DataError, match="prior 'hierarchical'.*NUTS"):
            pipeline.fit_stream(st, store, "hierarchical", progress=False)
    # a trial whose label is not a state of its variable
    bad = list(ds.trials)
    bad[3] = fd.build_trial(bad[3].trial_id, bad[3].subject, bad[3].streams, {**bad[3].labels, "grasp": "fist"},
                            ds.rig)
    q = _written_in_chunks(fd.Dataset(tuple(bad), ds.rig), tmp_path / "bad.nc", 50)
    with fd.open_store(q) as store:
        with pytest.raises(fd.DataError, match=f"trial {bad[3].trial_id!r}: label 'grasp' = 'fist'"):
            pipeline.fit_stream(st, store, "uniform", progress=False)
    with pytest.raises(fd.DataError, match="not found"):
        fd.open_store(tmp_path / "nothing.nc")


def test_the_writer_names_a_stream_of_the_wrong_width(flex, tmp_path):
    _, ds = flex
    t = ds.trials[0]
    bad = fd.Trial(t.trial_id, t.subject, {"flex": fd.Stream(t.streams["flex"].time, t.streams["flex"].values[:, :3])},
                   dict(t.labels))
    with pytest.raises(fd.DataError, match=f"trial {t.trial_id!r}, stream 'flex': values of shape .*8 channels"):
        with fd.StoreWriter(tmp_path / "d.nc", ds.rig, ds.labels) as w:
            w.append([bad])
    assert list(tmp_path.iterdir()) == []


def test_duplicate_ids_and_a_spent_writer_are_errors_not_files(flex, tmp_path):
    _, ds = flex
    p = tmp_path / "dup.nc"
    w = fd.StoreWriter(p, ds.rig, ds.labels)
    w.append(ds.trials[:2])
    with pytest.raises(fd.DataError, match="duplicate trial ids"):
        w.append(ds.trials[1:3])
    # the failed append abandoned the file: no later call may pretend it was written
    for call in (lambda: w.append(ds.trials[5:6]), w.close):
        with pytest.raises(fd.DataError, match="aborted"):
            call()
    assert list(tmp_path.iterdir()) == []
    # a file with duplicate ids (written by other means) is refused by the lazy reader too
    x = fd.to_xarray(fd.Dataset(ds.trials[:2], ds.rig))
    x = x.assign_coords(trial=["same", "same"])
    x.to_netcdf(tmp_path / "other.nc", engine="h5netcdf")
    with pytest.raises(fd.DataError, match="duplicate trial ids"):
        fd.open_store(tmp_path / "other.nc")


def test_a_constant_otsu_feature_streams_to_the_in_memory_edges(flex, tmp_path):
    st, ds = flex
    flat = tuple(fd.build_trial(t.trial_id, t.subject,
                                {"flex": fd.Stream(t.streams["flex"].time, np.full_like(t.streams["flex"].values, 0.3))},
                                dict(t.labels), ds.rig) for t in ds.trials)
    flat = fd.Dataset(flat, ds.rig)
    p = _written_in_chunks(flat, tmp_path / "flat.nc", 7)
    with fd.open_store(p) as store, warnings.catch_warnings():
        warnings.simplefilter("ignore", fspec.FeatureWarning)
        for sp in _variants(st.features):
            want = fspec.fit(fspec.continuous(flat, sp), sp, ds.rig)
            got = stream.fit(store, sp, chunk=6)
            assert got.edges == want.edges


def test_a_damaged_file_is_an_error_naming_it(flex, tmp_path):
    """The samples carry Fletcher-32 checksums: garbage written over the file is found when read,
    and named, never read as data."""
    _, ds = flex
    p = _written_in_chunks(ds, tmp_path / "d.nc", 50)
    raw = bytearray(p.read_bytes())
    refused = 0
    for frac in (0.3, 0.5, 0.7, 0.9):
        bad = tmp_path / f"bad{frac}.nc"
        b = bytearray(raw)
        at = int(len(b) * frac)
        b[at:at + 4096] = bytes(range(256)) * 16
        bad.write_bytes(bytes(b))
        for read in (lambda: [0 for _ in fd.open_store(bad).chunks(16)], lambda: fd.load(bad)):
            try:
                read()
            except fd.DataError as e:
                assert str(bad) in str(e)
                refused += 1
    assert refused == 8
