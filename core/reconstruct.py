"""Element values to element-corner values: averaging only across the same smooth surface.

Corners of different elements are the same vertex when they coincide (to 1e-7 of the scene's
size) on triangles of the same smooth group; a corner's value is the area-weighted mean of the
elements meeting there whose normals lie within ``SMOOTH_ANGLE`` of its own element's normal, so
light never blends around a box's edge or between a wall's front and back.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .sampling import row_ids

SMOOTH_COS = np.cos(np.radians(45.0))


@dataclass
class Weld:
    """Corner welding of L leaf elements: vid (L*3,) vertex ids, normal (L, 3), area (L,)."""

    vid: np.ndarray
    normal: np.ndarray
    area: np.ndarray


def weld_corners(scene, elements, leaves, region=None) -> Weld:
    """Weld the corners of ``leaves`` (L,) of ``elements`` (mesh.Cells) into shared vertices.

    region : None or (L,) int: corners weld only within the same region (the inside of a gap's
    footprint and the rest, so light does not smear across the light's outline).
    """
    q = max(scene.diagonal, 1e-30) * 1e-7
    pts = elements.vertices[leaves].reshape(-1, 3)
    key = np.empty((len(pts), 5), np.int64)
    key[:, :3] = np.round(pts / q).astype(np.int64)
    key[:, 3] = np.repeat(scene.smooth_group[elements.tri[leaves]], 3)
    key[:, 4] = 0 if region is None else np.repeat(np.asarray(region, np.int64), 3)
    vid = row_ids(key)
    return Weld(vid=vid, normal=elements.normal[leaves], area=elements.area[leaves])


def corner_values(weld: Weld, values: np.ndarray) -> np.ndarray:
    """(L, 3 corners, C) reconstructed values from per-element ``values`` (L, C)."""
    L = len(weld.area)
    C = values.shape[1]
    corner_elem = np.repeat(np.arange(L), 3)
    order = np.argsort(weld.vid, kind="stable")
    vid_sorted = weld.vid[order]
    starts = np.flatnonzero(np.r_[True, vid_sorted[1:] != vid_sorted[:-1]])
    degree = np.diff(np.r_[starts, len(order)])
    out = np.empty((3 * L, C))
    # Vertices are processed in buckets of similar degree, padded to the bucket's largest.
    bounds = [0, 8, 32, 128, 512, np.inf]
    for lo, hi in zip(bounds[:-1], bounds[1:]):
        sel = np.flatnonzero((degree > lo) & (degree <= hi))
        if sel.size == 0:
            continue
        D = int(degree[sel].max())
        slot = starts[sel][:, None] + np.arange(D)[None, :]
        mask = np.arange(D)[None, :] < degree[sel][:, None]
        corners = np.where(mask, order[np.minimum(slot, len(order) - 1)], 0)   # (nv, D) corner ids
        elem = corner_elem[corners]
        n = weld.normal[elem]                                   # (nv, D, 3)
        a = np.where(mask, weld.area[elem], 0.0)
        val = values[elem]                                      # (nv, D, C)
        compatible = np.einsum("vid,vjd->vij", n, n) > SMOOTH_COS
        wts = compatible * a[:, None, :]                        # (nv, D, D)
        num = np.einsum("vij,vjc->vic", wts, val)
        den = wts.sum(axis=2)
        res = num / np.maximum(den, 1e-300)[..., None]
        out[corners[mask]] = res[mask]
    return out.reshape(L, 3, C)
