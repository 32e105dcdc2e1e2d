import jax
import numpy as np
import pytest

from hbm import learn, networks, sample, tables as tbl

EQ1 = networks.eq1()


def test_ancestral_shapes_and_reproducible(key):
    t = tbl.random(EQ1, key)
    a = sample.ancestral(EQ1, t, key, 7, 5)
    b = sample.ancestral(EQ1, t, key, 7, 5)
    assert a["B"].shape == (7,) and a["F1"].shape == (7, 5)
    assert all(np.array_equal(a[n], b[n]) for n in EQ1.names)


def test_ancestral_frequencies_match_tables(key):
    # 20,000 trials x 20 samples; counts -> conjugate mean with a vanishing prior is the empirical
    # frequency; 5 binomial standard errors per entry (false alarm < 1e-4 over all entries).
    t = tbl.random(EQ1, jax.random.key(3), concentration=2.0)
    data = sample.ancestral(EQ1, t, key, 20_000, 20)
    c = learn.counts(EQ1, data)
    for n in EQ1.names:
        rows = c[n].sum(-1, keepdims=True)
        ok = rows[..., 0] > 0
        freq = np.where(rows > 0, c[n] / np.maximum(rows, 1), 0)
        p = np.asarray(t[n])
        se = np.sqrt(p * (1 - p) / np.maximum(rows, 1))
        assert np.all((np.abs(freq - p) <= 5 * se + 1e-9)[ok]), n


def test_fixed_design(key):
    t = tbl.random(EQ1, key)
    design = np.repeat(np.arange(4), 3)
    d = sample.ancestral(EQ1, t, key, 12, 4, fixed={"B": design})
    assert np.array_equal(d["B"], design)
    with pytest.raises(ValueError, match="'P' is not a trial-level"):
        sample.ancestral(EQ1, t, key, 12, 4, fixed={"P": design})
