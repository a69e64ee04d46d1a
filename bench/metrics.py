"""The one error metric of the project: per-object relative RMSE against a reference bake.

For each object, over the texels its UV layout covers (the mask), the root-mean-square difference
from the reference divided by the reference's mean over those same texels (all channels pooled):

    e_obj = sqrt(mean_texels,channels (test - ref)^2) / mean_texels,channels(ref)

Reported over objects as the median and the area-weighted mean (weights: each object's surface
area in m^2, so a large wall counts more than a small prop). Pure NumPy; images are (H, W, C)
float arrays in any consistent row order, masks (H, W) bool.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def relative_rmse(test, ref, mask=None) -> float:
    """RMSE of ``test`` against ``ref`` over ``mask``'s texels, divided by ref's mean there.

    test, ref : (H, W, C) or (N, C) float. mask : (H, W) / (N,) bool, None = every texel.
    Returns a float >= 0; NaN when the mask is empty or the reference's mean there is not > 0.
    """
    test = np.asarray(test, np.float64)
    ref = np.asarray(ref, np.float64)
    if test.shape != ref.shape:
        raise ValueError(f"relative_rmse: test {test.shape} and reference {ref.shape} differ in shape")
    if mask is not None:
        mask = np.asarray(mask, bool)
        if mask.shape != ref.shape[:mask.ndim]:
            raise ValueError(f"relative_rmse: mask {mask.shape} does not fit images {ref.shape}")
        test, ref = test[mask], ref[mask]
    if ref.size == 0:
        return float("nan")
    mean = float(ref.mean())
    if not mean > 0:
        return float("nan")
    return float(np.sqrt(np.mean((test - ref) ** 2)) / mean)


@dataclass
class ErrorReport:
    """Per-object errors and their summaries.

    per_object : dict name -> relative RMSE. median : float. area_weighted : float (the
    area-weighted mean; equals the plain mean when no areas are given). objects : int.
    mean_ratio : dict name -> mean(test) / mean(ref) over the compared texels: the bias part of
    the error (1 = unbiased), for diagnosis; not part of the metric.
    """

    per_object: dict = field(default_factory=dict)
    mean_ratio: dict = field(default_factory=dict)
    median: float = float("nan")
    area_weighted: float = float("nan")

    @property
    def objects(self) -> int:
        return len(self.per_object)

    def worst(self, k=3):
        """The k objects with the largest error, as (name, error) pairs."""
        return sorted(self.per_object.items(), key=lambda kv: -kv[1])[:k]


def object_errors(test: dict, ref: dict, masks: dict, areas: dict | None = None) -> ErrorReport:
    """The metric over objects: ``test`` and ``ref`` map object name -> (H, W, C) image.

    masks : name -> (H, W) bool, the texels to compare (typically the reference bake's coverage
    and the test's, intersected). areas : name -> surface area in m^2 (None: equal weights).
    Objects whose reference is black (error NaN) are left out of the summaries, not counted as 0.
    """
    missing = [n for n in ref if n not in test]
    if missing:
        raise ValueError(f"object_errors: no test image for {missing}")
    report = ErrorReport()
    for name in ref:
        mask = masks.get(name)
        report.per_object[name] = relative_rmse(test[name], ref[name], mask)
        t = np.asarray(test[name], np.float64)
        r = np.asarray(ref[name], np.float64)
        if mask is not None:
            t, r = t[mask], r[mask]
        report.mean_ratio[name] = float(t.mean() / r.mean()) if r.size and r.mean() > 0 else float("nan")
    names = [n for n, e in report.per_object.items() if np.isfinite(e)]
    if names:
        errs = np.array([report.per_object[n] for n in names])
        w = np.array([float(areas[n]) if areas is not None else 1.0 for n in names])
        report.median = float(np.median(errs))
        report.area_weighted = float(np.sum(w * errs) / np.sum(w))
    return report


def texel_relative_errors(test, ref, mask, floor=0.01) -> np.ndarray:
    """Per-texel relative error |t - r| / r of the RGB means, over ``mask``'s texels.

    test, ref : (H, W, C) float. mask : (H, W) bool. floor : the denominator is at least this
    fraction of the reference's mean over the mask, so a black reference texel (a surface hidden
    from every light) gives a large but finite error. Returns (N,) float64, N = mask.sum().
    """
    t = np.asarray(test, np.float64)[mask].mean(axis=-1)
    r = np.asarray(ref, np.float64)[mask].mean(axis=-1)
    if r.size == 0:
        return np.zeros(0)
    denom = np.maximum(r, floor * max(float(r.mean()), 1e-30))
    return np.abs(t - r) / denom


def robust_errors(test: dict, ref: dict, masks: dict, floor=0.01) -> dict:
    """The robust figure over a scene: median and 95th percentile of per-texel relative error.

    Pools every compared texel of every object (at one texel density a texel stands for the same
    area everywhere, so this is area-weighted). Returns dict(texel_median, texel_p95, texels).
    """
    rel = [texel_relative_errors(test[n], ref[n], masks[n], floor) for n in ref]
    rel = np.concatenate(rel) if rel else np.zeros(0)
    if rel.size == 0:
        return dict(texel_median=float("nan"), texel_p95=float("nan"), texels=0)
    return dict(texel_median=float(np.median(rel)), texel_p95=float(np.percentile(rel, 95)),
                texels=int(rel.size))


def squared_error_maps(test: dict, ref: dict, masks: dict) -> dict:
    """Per object, each texel's share of the metric: sum over channels of (t - r)^2 divided by
    (C x texels x the reference's mean^2), so the map sums to the object's relative RMSE squared.

    Returns name -> (H, W) float64, 0 outside the mask.
    """
    out = {}
    for n in ref:
        m = np.asarray(masks[n], bool)
        t = np.asarray(test[n], np.float64)
        r = np.asarray(ref[n], np.float64)
        sq = np.zeros(m.shape)
        if m.any():
            mean = r[m].mean()
            if mean > 0:
                sq[m] = ((t[m] - r[m]) ** 2).sum(axis=-1) / (r.shape[-1] * m.sum() * mean ** 2)
        out[n] = sq
    return out
