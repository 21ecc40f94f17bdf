import numpy as np
import pytest

from skills.quantiles import median, percentile


@pytest.mark.parametrize("dtype", [np.uint8, np.int16])
def test_percentile_and_median_are_numpys_to_the_bit(dtype):
    rng = np.random.default_rng(7)
    lo, hi = (0, 256) if dtype is np.uint8 else (-300, 300)
    for n in range(1, 200):
        for spread in (2, 17, hi - lo):  # many ties, some, few
            v = rng.integers(lo, lo + spread, n).astype(dtype)
            before = v.copy()
            for q in (90, 10, 50, 99, 0, 100, 33.3):
                assert percentile(v, q).hex() == float(np.percentile(v, q)).hex(), (n, spread, q)
            assert median(v).hex() == float(np.median(v)).hex(), (n, spread)
            assert np.array_equal(v, before)  # not partitioned in place


def test_other_input_goes_to_numpy():
    f = np.array([0.5, 2.25, 1.0])
    assert percentile(f, 90) == float(np.percentile(f, 90))
    assert median(f) == float(np.median(f))
    with pytest.warns(RuntimeWarning):
        assert np.isnan(median(np.array([], np.uint8)))
