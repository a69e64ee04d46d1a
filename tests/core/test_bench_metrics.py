"""The bench's pure pieces (bench/metrics.py, bench/denoise.py's fill, bench_vs_cycles.Curve):
exact answers on small arrays. No bpy, no timings."""

import math

import numpy as np

from bench.bench_vs_cycles import Curve
from bench.denoise import fill_uncovered
from bench.metrics import relative_rmse, robust_errors, squared_error_maps, texel_relative_errors


def test_texel_relative_error_and_its_floor():
    ref = np.ones((2, 2, 3))
    ref[0, 0] = 0.0                                  # a black texel: denominator 1% of the mean
    test = ref * 1.1
    test[0, 0] = 0.01
    mask = np.ones((2, 2), bool)
    rel = texel_relative_errors(test, ref, mask)
    assert np.allclose(np.sort(rel), [0.1, 0.1, 0.1, 0.01 / (0.01 * 0.75)])


def test_robust_errors_pool_every_object():
    ref = {"a": np.ones((1, 4, 3)), "b": np.ones((1, 2, 3))}
    test = {"a": ref["a"] * [[[1.0], [1.0], [1.0], [1.2]]], "b": ref["b"] * 1.4}
    masks = {"a": np.ones((1, 4), bool), "b": np.ones((1, 2), bool)}
    r = robust_errors(test, ref, masks)
    assert r["texels"] == 6
    assert math.isclose(r["texel_median"], 0.1)      # errors 0, 0, 0, 0.2, 0.4, 0.4
    assert math.isclose(r["texel_p95"], 0.4)


def test_squared_error_map_sums_to_the_metric_squared():
    rng = np.random.default_rng(0)
    ref = {"a": rng.uniform(0.5, 1.5, (5, 6, 3))}
    test = {"a": ref["a"] + rng.normal(0, 0.1, (5, 6, 3))}
    mask = {"a": rng.uniform(size=(5, 6)) > 0.3}
    sq = squared_error_maps(test, ref, mask)["a"]
    assert math.isclose(sq.sum(), relative_rmse(test["a"], ref["a"], mask["a"]) ** 2, rel_tol=1e-12)
    assert np.all(sq[~mask["a"]] == 0)


def test_fill_carries_covered_texels_outward_and_keeps_them():
    img = np.zeros((5, 5, 3), np.float32)
    mask = np.zeros((5, 5), bool)
    img[2, 2] = 4.0
    mask[2, 2] = True
    out = fill_uncovered(img, mask)
    assert np.all(out == 4.0)                        # one covered texel: everything takes its value
    img[0, 0], mask[0, 0] = 2.0, True
    out = fill_uncovered(img, mask)
    assert out[2, 2, 0] == 4.0 and out[0, 0, 0] == 2.0 and out[0, 1, 0] == 2.0
    assert np.all(np.isfinite(out)) and np.all((out >= 2.0) & (out <= 4.0))


def test_curve_interpolates_measured_points_and_extrapolates_the_power_law():
    # error = 1 / sqrt(seconds) exactly: interpolation and the fits are exact.
    rows = [dict(seconds=s, error_median=s ** -0.5) for s in (1.0, 4.0, 16.0, 64.0)]
    c = Curve(rows, floor=0.0)
    assert math.isclose(c.seconds_for(0.25)[0], 16.0) and c.seconds_for(0.25)[1] is False
    # Points near the reference's own error are left out of the fit, which may then promise less
    # than the last measured point: that point is returned as a bound.
    near = Curve(rows + [dict(seconds=256.0, error_median=0.1)], floor=0.11)
    assert near.seconds_for(0.08) == (256.0, "bound")          # the fit says 156 s
    good = Curve(rows + [dict(seconds=256.0, error_median=0.04)], floor=0.11)
    assert good.error_at(300.0) == (0.04, "bound")             # the fit says 0.058
    assert math.isclose(c.seconds_for(1 / 3)[0], 9.0, rel_tol=1e-9)
    s, extrapolated = c.seconds_for(1 / 16)
    assert extrapolated is True and math.isclose(s, 256.0, rel_tol=1e-9)
    assert math.isclose(c.error_at(256.0)[0], 1 / 16, rel_tol=1e-9)
    # A curve that levels off (a denoiser's bias) does not extrapolate to lower error.
    flat = Curve([dict(seconds=s, error_median=0.1) for s in (1.0, 4.0, 16.0)], floor=0.0)
    assert flat.seconds_for(0.05)[0] == float("inf")
    # The envelope: a point worse than a cheaper one does not count.
    bumpy = Curve([dict(seconds=1.0, error_median=0.2), dict(seconds=2.0, error_median=0.3),
                   dict(seconds=4.0, error_median=0.1)], floor=0.0)
    assert math.isclose(bumpy.error_at(2.0)[0], 0.2)
