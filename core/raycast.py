"""The one embreex wrapper: float32 cast, origin shift and scale, scaled ray offsets, optional threads.

Embree works in float32 and has no near limit on rays. So the scene is shifted to its centre and
scaled to unit size before it reaches Embree (a 1 km scene is as precise as a 1 m one), every
origin is offset off its surface by ``offset`` (relative to the scene's size) by the caller, and
every batch is split across threads (embreex releases the GIL).
"""

from __future__ import annotations

import contextlib
import io
import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np

# Rays per thread chunk: large enough to amortise the call, small enough to balance two cores.
_CHUNK = 1 << 17

_POOLS: dict = {}


def thread_pool(threads: int) -> ThreadPoolExecutor:
    """The process's one pool of ``threads`` workers, made on first use and kept: starting
    threads per call cost PREVIEW on the Cornell box 0.18 s of about 1.3 s (90 thread starts)."""
    pool = _POOLS.get(int(threads))
    if pool is None:
        pool = _POOLS[int(threads)] = ThreadPoolExecutor(int(threads), thread_name_prefix="radiosity")
    return pool


def _import_embree():
    try:
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise ImportError(
            "embreex is not installed: the radiosity core needs it for ray casting "
            "(pip install embreex==4.4.0.post1)") from exc
    return rtcore_scene, TriangleMesh


class RayCaster:
    """Ray queries against a fixed set of triangles.

    Parameters
    ----------
    corners : (T, 3, 3) float, metres; the triangles that rays can hit.
    ids : (T,) int, what ``intersect`` reports for a hit on each triangle (default arange).
    centre, scale : the similarity that maps metres to Embree's unit box (default: from corners).
    threads : worker threads per query (core.Settings.threads).
    """

    def __init__(self, corners, ids=None, centre=None, scale=None, threads=1):
        corners = np.asarray(corners, dtype=np.float64)
        if centre is None:
            lo, hi = corners.reshape(-1, 3).min(0), corners.reshape(-1, 3).max(0)
            centre = 0.5 * (lo + hi)
            scale = max(float(np.linalg.norm(hi - lo)), 1e-30)
        self.centre = np.asarray(centre, np.float64)
        self.scale = float(scale)
        self.ids = np.arange(len(corners)) if ids is None else np.asarray(ids)
        self.threads = max(1, int(threads or os.cpu_count() or 1))
        self.rays_cast = 0
        self.empty = len(corners) == 0
        if self.empty:
            return
        rtcore_scene, TriangleMesh = _import_embree()
        with contextlib.redirect_stdout(io.StringIO()):  # the device prints "Embree version"
            self._scene = rtcore_scene.EmbreeScene()
        soup = ((corners - self.centre) / self.scale).astype(np.float32)
        TriangleMesh(self._scene, soup)
        # Freeze the scene now (Embree commits at the first query) from one thread.
        self._scene.run(np.zeros((1, 3), np.float32), np.array([[0, 0, 1]], np.float32), query="OCCLUDED")

    def _to_unit(self, origins, dirs):
        o = ((np.asarray(origins, np.float64) - self.centre) / self.scale).astype(np.float32)
        d = np.asarray(dirs, np.float64)
        d = (d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-300)).astype(np.float32)
        return np.ascontiguousarray(o), np.ascontiguousarray(d)

    def _map(self, fn, R, threads=None):
        """Run ``fn(lo, hi)`` over chunks of R rays on the thread pool; results in order."""
        bounds = [(lo, min(R, lo + _CHUNK)) for lo in range(0, R, _CHUNK)]
        if (threads or self.threads) == 1 or len(bounds) == 1:
            return [fn(lo, hi) for lo, hi in bounds]
        return list(thread_pool(self.threads).map(lambda b: fn(*b), bounds))

    def occluded(self, origins, dirs, dist, threads=None):
        """(R,) bool: does anything lie along each ray before ``dist`` (R,) metres?

        origins, dirs : (R, 3) float; dirs need not be normalised. Origins must already be offset
        off their surface; the far limit should stop short of the target surface.
        """
        R = len(origins)
        self.rays_cast += R
        if R == 0 or self.empty:
            return np.zeros(R, bool)
        o, d = self._to_unit(origins, dirs)
        far = np.ascontiguousarray(np.maximum(np.asarray(dist, np.float64) / self.scale, 0.0).astype(np.float32))

        def run(lo, hi):
            return self._scene.run(o[lo:hi], d[lo:hi], dists=far[lo:hi].copy(), query="OCCLUDED") == 0

        return np.concatenate(self._map(run, R, threads))

    def occluded_segments(self, origins, vectors, stop, threads=1):
        """(R,) bool: is anything on the segments origin + t vector, t in [0, stop]?

        origins, vectors : (R, 3) float metres (vectors unnormalised: origin to target);
        stop : (R,) fraction < 1 where each segment ends. Cheaper than ``occluded`` (no
        normalisation). Defaults to one thread: callers that want two split the work themselves.
        """
        R = len(origins)
        self.rays_cast += R
        if R == 0 or self.empty:
            return np.zeros(R, bool)
        o = np.ascontiguousarray(((np.asarray(origins) - self.centre) / self.scale).astype(np.float32))
        d = np.ascontiguousarray((np.asarray(vectors) / self.scale).astype(np.float32))
        far = np.ascontiguousarray(np.asarray(stop, np.float32))

        def run(lo, hi):
            return self._scene.run(o[lo:hi], d[lo:hi], dists=far[lo:hi].copy(), query="OCCLUDED") == 0

        return np.concatenate(self._map(run, R, threads))

    def occluded_unit(self, o, d, stop):
        """Like ``occluded_segments`` for arrays already in the unit space (float32, one thread):
        o = (origin - centre) / scale, d = vector / scale, stop a fraction of d."""
        R = len(o)
        self.rays_cast += R
        if R == 0 or self.empty:
            return np.zeros(R, bool)
        return self._scene.run(np.ascontiguousarray(o, np.float32), np.ascontiguousarray(d, np.float32),
                               dists=np.ascontiguousarray(stop, np.float32), query="OCCLUDED") == 0

    def intersect(self, origins, dirs, barycentrics=False):
        """Nearest hit of each ray.

        Returns ``hit`` (R,) int (``ids`` of the triangle hit, -1 for a miss) and ``t`` (R,) float
        metres (inf for a miss); with ``barycentrics`` also ``u``, ``v`` (R,) (hit = (1-u-v) c0 +
        u c1 + v c2) and ``backface`` (R,) bool (the ray met the triangle's back side).
        """
        R = len(origins)
        self.rays_cast += R
        if R == 0 or self.empty:
            miss = np.full(R, -1, np.int64), np.full(R, np.inf)
            return miss + ((np.zeros(R), np.zeros(R), np.zeros(R, bool)) if barycentrics else ())
        o, d = self._to_unit(origins, dirs)

        def run(lo, hi):
            res = self._scene.run(o[lo:hi], d[lo:hi], output=1)
            prim = np.asarray(res["primID"], np.int64)
            t = np.asarray(res["tfar"], np.float64)
            ng = np.asarray(res["Ng"], np.float64).reshape(-1, 3)
            return prim, t, np.asarray(res["u"], np.float64), np.asarray(res["v"], np.float64), \
                np.einsum("ij,ij->i", ng, d[lo:hi]) > 0

        parts = self._map(run, R)
        prim = np.concatenate([p[0] for p in parts])
        miss = prim < 0
        hit = np.where(miss, -1, self.ids[np.maximum(prim, 0)])
        t = np.where(miss, np.inf, np.concatenate([p[1] for p in parts]) * self.scale)
        if not barycentrics:
            return hit, t
        u = np.concatenate([p[2] for p in parts])
        v = np.concatenate([p[3] for p in parts])
        back = np.concatenate([p[4] for p in parts])
        return hit, t, u, v, back
