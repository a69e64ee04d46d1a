"""The one embreex wrapper: float32 cast, origin shift and scale, scaled ray offsets, optional threads.

Embree works in float32 and has no near limit on rays. So the scene is shifted to its centre and
scaled to unit size before it reaches Embree (a 1 km scene is as precise as a 1 m one), every
origin is offset off its surface by ``offset`` (relative to the scene's size) by the caller, and
every batch is split across threads (embreex releases the GIL).

Cut-outs and thin glass (opt-in per triangle, ``transparency=``): Embree here has no alpha
callback, so the triangles a ray may pass live in a second Embree scene of their own. An
occlusion query first asks the opaque scene (one OCCLUDED call, as before); only the rays it
leaves free are traced through the see-through scene, nearest hit after nearest hit, at most
``max_layers`` times, each hit multiplying the ray's throughput by what the material lets through
there (``core.textures.SurfaceTextures.transmittance``: 1 - alpha of the texture at the hit's
UV, alpha-clip 0 / 1, glass colour x (1 - Fresnel) at the hit's angle). A ray still meeting
see-through triangles after ``max_layers`` counts as blocked. Boolean queries (``occluded``,
``occluded_segments``, ``occluded_unit``: form-factor visibility) draw a ray as blocked with
probability 1 - throughput (mean over RGB), so their averages over rays carry the attenuation;
``transmittance`` returns the (R, 3) throughput itself (shadow rays to lights, no noise). A
scene without see-through triangles builds nothing extra and runs exactly the old code.
"""

from __future__ import annotations

import contextlib
import functools
import io
import os
import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from .sampling import norm3

# Rays per thread chunk: large enough to amortise the call, small enough to balance two cores.
_CHUNK = 1 << 17

_POOLS: dict = {}
_POOL_PREFIX = "radiosity-pool"


class _Inline:
    """``map`` in the calling thread, in order (what ``thread_pool`` gives its own workers)."""

    @staticmethod
    def map(fn, *iterables):
        return map(fn, *iterables)


_INLINE = _Inline()


def thread_pool(threads: int) -> ThreadPoolExecutor:
    """The process's one pool of ``threads`` workers, made on first use and kept: starting
    threads per call cost PREVIEW on the Cornell box 0.18 s of about 1.3 s (90 thread starts).

    Called from one of its own workers it maps in that worker instead: a worker that waits on
    work queued behind the pool's other busy workers would wait for ever. Results are the same
    (every caller gives each chunk its own random stream, and takes the results in order)."""
    if threading.current_thread().name.startswith(_POOL_PREFIX):
        return _INLINE
    pool = _POOLS.get(int(threads))
    if pool is None:
        pool = _POOLS[int(threads)] = ThreadPoolExecutor(int(threads), thread_name_prefix=_POOL_PREFIX)
    return pool


def map_chunks(fn, R, threads, chunk=_CHUNK):
    """[fn(lo, hi) for each chunk of ``chunk`` of R rays], in order: on the thread pool when
    ``threads`` > 1 and there are several chunks, else in the calling thread."""
    bounds = [(lo, min(R, lo + chunk)) for lo in range(0, R, chunk)]
    if threads == 1 or len(bounds) == 1:
        return [fn(lo, hi) for lo, hi in bounds]
    return list(thread_pool(threads).map(lambda b: fn(*b), bounds))


# (get, set) of the BLAS numpy runs on, its symbol names as OpenBLAS builds spell them.
_BLAS_SYMBOLS = (("openblas_get_num_threads64_", "openblas_set_num_threads64_"),
                 ("scipy_openblas_get_num_threads64_", "scipy_openblas_set_num_threads64_"),
                 ("openblas_get_num_threads", "openblas_set_num_threads"))


@functools.lru_cache(maxsize=None)
def _blas_threads():
    """(get, set) ctypes functions of the OpenBLAS loaded into this process, or None (another
    BLAS, or no /proc to find it in: then nothing is changed). Looked up once."""
    try:
        import ctypes
        with open("/proc/self/maps") as maps:
            paths = sorted({line.split()[-1] for line in maps if "openblas" in line.lower() and "/" in line})
        for path in paths:
            lib = ctypes.CDLL(path)
            for get, put in _BLAS_SYMBOLS:
                if hasattr(lib, get) and hasattr(lib, put):
                    calls = getattr(lib, get), getattr(lib, put)
                    calls[0].restype, calls[1].argtypes = ctypes.c_int, [ctypes.c_int]
                    return calls
    except (OSError, ValueError):
        pass
    return None


@contextlib.contextmanager
def single_threaded_blas():
    """Run numpy's BLAS (OpenBLAS) on one thread inside the block, and restore its count after.

    Usable as a decorator. The core's matrix products are small and many, and run on its own ray
    threads: OpenBLAS's workers spin on sched_yield between such calls and take a core from them
    (4 x 4 office, PREVIEW: 8 s of the bake's 12 s system time; 45.1 -> 39.8 s wall, medians of 3).
    """
    calls = _blas_threads()
    if calls is None:
        yield
        return
    before = int(calls[0]())
    calls[1](1)
    try:
        yield
    finally:
        calls[1](max(before, 1))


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
    transparency : None, or an object with ``transparent_triangles() -> (T',) bool`` and
        ``transmittance(tri, bary, cos) -> (n, 3)`` indexed by ``ids`` (a
        ``core.textures.SurfaceTextures``): the triangles it marks let rays through (see above).
    max_layers : see-through hits followed per ray, at most (typical 16: a plant's leaf cards).
    seed : of the stream that draws boolean visibility through partly transparent hits.
    """

    def __init__(self, corners, ids=None, centre=None, scale=None, threads=1, transparency=None,
                 max_layers=16, seed=0):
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
        self._count_lock = threading.Lock()
        self.empty = len(corners) == 0
        self.transparency = None
        self.layer_hits = 0                 # see-through hits traced (for the cost figures)
        if self.empty:
            return
        rtcore_scene, TriangleMesh = _import_embree()
        with contextlib.redirect_stdout(io.StringIO()):  # the device prints "Embree version"
            self._scene = rtcore_scene.EmbreeScene()
        soup = ((corners - self.centre) / self.scale).astype(np.float32)
        TriangleMesh(self._scene, soup)
        # Freeze the scene now (Embree commits at the first query) from one thread.
        self._scene.run(np.zeros((1, 3), np.float32), np.array([[0, 0, 1]], np.float32), query="OCCLUDED")
        self.max_layers = int(max(1, max_layers))
        see = None if transparency is None else np.asarray(transparency.transparent_triangles(), bool)
        if see is not None and see[self.ids].any():
            # Opaque triangles in one scene, see-through ones in another (the re-cast runs there).
            see = see[self.ids]
            self.transparency = transparency
            self._rng = np.random.default_rng(seed)
            self._opaque = self._build(soup[~see]) if (~see).any() else None
            self._see = self._build(soup[see])
            self._see_ids = self.ids[see]
            c = corners[see]
            self._see_normal = np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0])
            self._see_normal /= np.maximum(np.linalg.norm(self._see_normal, axis=1, keepdims=True), 1e-300)

    def _count(self, R):
        """Add R rays to ``rays_cast`` (queries may come from several threads at once)."""
        with self._count_lock:
            self.rays_cast += R

    def _build(self, soup):
        rtcore_scene, TriangleMesh = _import_embree()
        with contextlib.redirect_stdout(io.StringIO()):
            sc = rtcore_scene.EmbreeScene()
        TriangleMesh(sc, np.ascontiguousarray(soup, np.float32))
        sc.run(np.zeros((1, 3), np.float32), np.array([[0, 0, 1]], np.float32), query="OCCLUDED")
        return sc

    def _through(self, o, d, far):
        """(R, 3) throughput of unit-space rays o + t d, t < far (float32 arrays), past the
        see-through triangles only: nearest hit after nearest hit, at most ``max_layers``."""
        R = len(o)
        thr = np.ones((R, 3))
        todo = np.arange(R)
        o, d, far = o.astype(np.float64), d.astype(np.float64), far.astype(np.float64).copy()
        dlen = np.maximum(np.linalg.norm(d, axis=1), 1e-30)
        for _ in range(self.max_layers):
            if todo.size == 0:
                return thr
            res = self._see.run(np.ascontiguousarray(o[todo], np.float32), np.ascontiguousarray(d[todo], np.float32),
                                dists=np.ascontiguousarray(far[todo], np.float32), output=1)
            prim = np.asarray(res["primID"], np.int64)
            hit = prim >= 0
            todo, prim = todo[hit], prim[hit]
            if todo.size == 0:
                return thr
            self.layer_hits += todo.size
            t = np.asarray(res["tfar"], np.float64)[hit]
            u, v = np.asarray(res["u"], np.float64)[hit], np.asarray(res["v"], np.float64)[hit]
            cos = np.abs(np.einsum("ij,ij->i", self._see_normal[prim], d[todo])) / dlen[todo]
            thr[todo] *= self.transparency.transmittance(self._see_ids[prim], np.c_[1.0 - u - v, u, v], cos)
            # Step just past the hit and go on with the rays that still carry light.
            step = t + 1e-6 / dlen[todo]
            o[todo] += step[:, None] * d[todo]
            far[todo] -= step
            go = (thr[todo].max(axis=1) > 0) & (far[todo] > 0)
            todo = todo[go]
        thr[todo] = 0.0                     # more see-through layers than allowed: blocked
        return thr

    def _unit_transmittance(self, o, d, far, threads=None):
        """(R, 3) throughput of unit-space rays (opaque scene first, see-through ones after)."""
        R = len(o)
        thr = np.zeros((R, 3))
        if self._opaque is not None:
            def run(lo, hi):
                return self._opaque.run(o[lo:hi], d[lo:hi], dists=far[lo:hi].copy(), query="OCCLUDED") != 0
            free = np.concatenate(self._map(run, R, threads))
        else:
            free = np.ones(R, bool)
        idx = np.flatnonzero(free)
        if idx.size:
            thr[idx] = self._through(o[idx], d[idx], far[idx])
        return thr

    def _unit_occluded(self, o, d, far, threads=None):
        """(R,) bool for the boolean queries when see-through triangles exist: blocked with
        probability 1 - throughput (exactly for opaque hits and alpha-clip cut-outs)."""
        thr = self._unit_transmittance(o, d, far, threads).mean(axis=1)
        return self._rng.random(len(o)) >= thr

    def transmittance(self, origins, dirs, dist, threads=None):
        """(R, 3) float in [0, 1]: the fraction of light that arrives along each ray before
        ``dist`` (R,) metres (0 where an opaque surface blocks it, 1 where nothing is in the way).

        As ``occluded`` otherwise; without see-through triangles it is 1 - occluded.
        """
        if self.transparency is None:
            return np.repeat((~self.occluded(origins, dirs, dist, threads))[:, None].astype(np.float64), 3, axis=1)
        R = len(origins)
        self._count(R)
        if R == 0:
            return np.zeros((0, 3))
        o, d = self._to_unit(origins, dirs)
        far = np.ascontiguousarray(np.maximum(np.asarray(dist, np.float64) / self.scale, 0.0).astype(np.float32))
        return self._unit_transmittance(o, d, far, threads)

    def _to_unit(self, origins, dirs):
        o = ((np.asarray(origins, np.float64) - self.centre) / self.scale).astype(np.float32)
        d = np.asarray(dirs, np.float64)
        d = (d / np.maximum(norm3(d), 1e-300)[:, None]).astype(np.float32)
        return np.ascontiguousarray(o), np.ascontiguousarray(d)

    def _map(self, fn, R, threads=None):
        """Run ``fn(lo, hi)`` over chunks of R rays on the thread pool; results in order."""
        return map_chunks(fn, R, self.threads if (threads or self.threads) > 1 else 1)

    def occluded(self, origins, dirs, dist, threads=None):
        """(R,) bool: does anything lie along each ray before ``dist`` (R,) metres?

        origins, dirs : (R, 3) float; dirs need not be normalised. Origins must already be offset
        off their surface; the far limit should stop short of the target surface.
        """
        R = len(origins)
        self._count(R)
        if R == 0 or self.empty:
            return np.zeros(R, bool)
        o, d = self._to_unit(origins, dirs)
        far = np.ascontiguousarray(np.maximum(np.asarray(dist, np.float64) / self.scale, 0.0).astype(np.float32))
        if self.transparency is not None:
            return self._unit_occluded(o, d, far, threads)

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
        self._count(R)
        if R == 0 or self.empty:
            return np.zeros(R, bool)
        o = np.ascontiguousarray(((np.asarray(origins) - self.centre) / self.scale).astype(np.float32))
        d = np.ascontiguousarray((np.asarray(vectors) / self.scale).astype(np.float32))
        far = np.ascontiguousarray(np.asarray(stop, np.float32))
        if self.transparency is not None:
            return self._unit_occluded(o, d, far, threads)

        def run(lo, hi):
            return self._scene.run(o[lo:hi], d[lo:hi], dists=far[lo:hi].copy(), query="OCCLUDED") == 0

        return np.concatenate(self._map(run, R, threads))

    def occluded_unit(self, o, d, stop):
        """Like ``occluded_segments`` for arrays already in the unit space (float32, one thread):
        o = (origin - centre) / scale, d = vector / scale, stop a fraction of d."""
        R = len(o)
        self._count(R)
        if R == 0 or self.empty:
            return np.zeros(R, bool)
        if self.transparency is not None:
            return self._unit_occluded(np.ascontiguousarray(o, np.float32), np.ascontiguousarray(d, np.float32),
                                       np.ascontiguousarray(stop, np.float32), threads=1)
        return self._scene.run(np.ascontiguousarray(o, np.float32), np.ascontiguousarray(d, np.float32),
                               dists=np.ascontiguousarray(stop, np.float32), query="OCCLUDED") == 0

    def intersect(self, origins, dirs, barycentrics=False):
        """Nearest hit of each ray.

        Returns ``hit`` (R,) int (``ids`` of the triangle hit, -1 for a miss) and ``t`` (R,) float
        metres (inf for a miss); with ``barycentrics`` also ``u``, ``v`` (R,) (hit = (1-u-v) c0 +
        u c1 + v c2) and ``backface`` (R,) bool (the ray met the triangle's back side).
        """
        R = len(origins)
        self._count(R)
        if R == 0 or self.empty:
            miss = np.full(R, -1, np.int64), np.full(R, np.inf)
            return miss + ((np.zeros(R), np.zeros(R), np.zeros(R, bool)) if barycentrics else ())
        o, d = self._to_unit(origins, dirs)

        def run(lo, hi):
            res = self._scene.run(o[lo:hi], d[lo:hi], output=1)
            prim = np.asarray(res["primID"], np.int64)
            t = np.asarray(res["tfar"], np.float64)
            if not barycentrics:
                return prim, t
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
