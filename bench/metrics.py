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
