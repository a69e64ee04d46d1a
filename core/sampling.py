"""Sampling patterns shared by the solvers, the gather and the lights: stratified points in the
unit square and on triangles, tangent frames about normals, and cosine-weighted or disk-shaped
ray directions. Pure NumPy; imports nothing else of the core, so every stage can use it.

Points in the unit square are (..., 2) floats in [0, 1); barycentrics are (u, v) pairs, the
third weight 1 - u - v. Frames are (N, 3, 3): rows tangent, bitangent, unit normal. Directions
are unit (M, 3) vectors; with ``repeat`` each normal's directions come in a row.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np


# ---------------------------------------------------------------------------------------------
# Array helpers
# ---------------------------------------------------------------------------------------------

def norm3(v: np.ndarray) -> np.ndarray:
    """(...,) Euclidean lengths of vectors v (..., 3): bit for bit ``np.linalg.norm(v, axis=-1)``
    (the same sum (x^2 + y^2) + z^2), several times faster on short rows (no (..., 3) squares
    reduced along a length-3 axis)."""
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    return np.sqrt(x * x + y * y + z * z)


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(..., 3) cross products of vectors a, b (..., 3) (broadcast): bit for bit ``np.cross``
    (the same a1 b2 - a2 b1, ... per component), without its per-call set-up and moved axes."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = a1 * b2 - a2 * b1
    out[..., 1] = a2 * b0 - a0 * b2
    out[..., 2] = a0 * b1 - a1 * b0
    return out


def row_ids(keys: np.ndarray) -> np.ndarray:
    """(n,) int64 id of each row of integer ``keys`` (n, k): its rank among the distinct rows in
    lexicographic order, bit for bit ``np.unique(keys, axis=0, return_inverse=True)[1]``, about
    three times faster (one lexsort of the columns, not a sort of (n,) k-field records)."""
    keys = np.asarray(keys)
    n = len(keys)
    if n == 0:
        return np.zeros(0, np.int64)
    # Sort the rows, mark where a row differs from the one before, number the runs.
    order = np.lexsort(keys.T[::-1])
    k = keys[order]
    step = np.empty(n, bool)
    step[0] = True
    step[1:] = (k[1:] != k[:-1]).any(axis=1)
    ids = np.empty(n, np.int64)
    ids[order] = np.cumsum(step) - 1
    return ids


# ---------------------------------------------------------------------------------------------
# Points in the unit square and on triangles
# ---------------------------------------------------------------------------------------------

def hash_uniform(keys: np.ndarray) -> np.ndarray:
    """Uniform floats in [0, 1) from integer keys (any shape): splitmix64, order-independent.

    Form factors draw their jitter from (seed, receiver, source, sample) keys instead of a
    stream, so a column is the same whichever order, batch or thread computes it.
    """
    z = np.asarray(keys).astype(np.uint64) + np.uint64(0x9E3779B97F4A7C15)
    with np.errstate(over="ignore"):
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z = z ^ (z >> np.uint64(31))
    return (z >> np.uint64(11)).astype(np.float64) * (1.0 / (1 << 53))


@lru_cache(maxsize=32)
def stratified_pattern(S: int) -> np.ndarray:
    """(S, 2) points of a jittered-free stratified pattern in the unit square (cell centres)."""
    gx = int(np.ceil(np.sqrt(S)))
    gy = int(np.ceil(S / gx))
    cells = np.stack(np.meshgrid(np.arange(gx), np.arange(gy), indexing="ij"), -1).reshape(-1, 2)[:S]
    p = (cells + 0.5) / np.array([gx, gy])
    p.setflags(write=False)
    return p


def square_to_triangle(ab: np.ndarray) -> np.ndarray:
    """Area-preserving map of unit-square points (..., 2) to barycentrics (u, v) (..., 2)."""
    sa = np.sqrt(ab[..., 0])
    return np.stack([1.0 - sa, ab[..., 1] * sa], axis=-1)


def stratified_uv(S: int, N: int, rng, keys=None) -> np.ndarray:
    """(N, S, 2) barycentrics (u, v) of S stratified samples per triangle, jittered per row.

    The unit square is cut into a sqrt(S)-ish grid, jittered, and mapped to the triangle with the
    area-preserving u = 1 - sqrt(a), v = b sqrt(a). ``keys`` (N,) uint64, if given, make the
    jitter a pure function of each row's key (see ``hash_uniform``) instead of ``rng``.
    """
    gx = int(np.ceil(np.sqrt(S)))
    gy = int(np.ceil(S / gx))
    cells = stratified_pattern(S) * np.array([gx, gy]) - 0.5        # integer cell corners (S, 2)
    if keys is None:
        jitter = rng.random((N, S, 2))
    else:
        sub = np.arange(2 * S, dtype=np.uint64).reshape(1, S, 2)
        jitter = hash_uniform(np.asarray(keys, np.uint64).reshape(-1, 1, 1) * np.uint64(4096) + sub)
    ab = (cells[None] + jitter) / np.array([gx, gy])
    sa = np.sqrt(ab[..., 0])
    return np.stack([1.0 - sa, ab[..., 1] * sa], axis=-1)


# ---------------------------------------------------------------------------------------------
# Frames about normals
# ---------------------------------------------------------------------------------------------

def fixed_frames(normals):
    """(N, 3, 3) orthonormal frames with z = unit ``normals`` (N, 3), tangent from a fixed axis."""
    n = normals / norm3(normals)[:, None]
    helper = np.where(np.abs(n[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    t = cross3(n, helper)
    t /= norm3(t)[:, None]
    return np.stack([t, cross3(n, t), n], axis=1)


def random_frames(normals, rng, repeat=1):
    """(N x repeat, 3, 3) orthonormal frames with z = normal (each of ``normals`` (N, 3) repeated
    ``repeat`` times in a row), randomly rotated about it (anti-aliasing)."""
    frames = fixed_frames(normals)
    if repeat != 1:
        frames = np.repeat(frames, repeat, axis=0)
    t, b, n = np.moveaxis(frames, 1, 0)
    phi = rng.random(len(n)) * 2 * np.pi
    cs, sn = np.cos(phi)[:, None], np.sin(phi)[:, None]
    t, b = cs * t + sn * b, -sn * t + cs * b
    return np.stack([t, b, n], axis=1)


# ---------------------------------------------------------------------------------------------
# Directions: cosine-weighted about normals, offsets on disks
# ---------------------------------------------------------------------------------------------

# Rays per slice of the frame kernels below: their temporaries stay in cache.
_FRAME_BLOCK = 1 << 15


def _turned_frames(normals, phi, repeat):
    """Per block of rays: (rays slice, t, b, n) with t, b (k, repeat, 3) the tangents of each of
    ``normals`` (N, 3) turned about it by its rays' angles ``phi`` (N x repeat,) radians, and n
    (k, 1, 3) the normal; the frame before turning is ``fixed_frames``.

    The same arithmetic as ``random_frames`` (bit for bit), without repeating the
    (N x repeat, 3, 3) frames or stacking them.
    """
    f = fixed_frames(normals)
    for lo, hi in _blocks(len(f), repeat):
        yield _turned_block(f, phi, lo, hi, repeat)


def _blocks(N, repeat):
    """[(lo, hi)] ranges of points whose ``repeat`` rays each make about ``_FRAME_BLOCK`` rays."""
    per = max(1, _FRAME_BLOCK // max(int(repeat), 1))
    return [(lo, min(N, lo + per)) for lo in range(0, N, per)]


def _turned_block(f, phi, lo, hi, repeat):
    """``_turned_frames``' block of points lo:hi from their fixed frames f (N, 3, 3)."""
    p = phi[lo * repeat:hi * repeat].reshape(hi - lo, repeat, 1)
    cs, sn = np.cos(p), np.sin(p)
    t, b = f[lo:hi, None, 0], f[lo:hi, None, 1]
    return slice(lo * repeat, hi * repeat), cs * t + sn * b, -sn * t + cs * b, f[lo:hi, None, 2]


def _cosine_dirs(normals, rng, repeat=1):
    """(N x repeat, 3) cosine-weighted random directions about unit ``normals`` (N, 3), each
    normal's ``repeat`` directions in a row, in a frame randomly turned per direction.

    Draws the turn angles, then a and b of every direction from ``rng``; the directions are
    sqrt(a) (cos 2 pi b, sin 2 pi b) in the turned tangent plane plus sqrt(1 - a) along the normal.
    """
    M = len(normals) * repeat
    phi = rng.random(M) * 2 * np.pi
    a, b = rng.random(M), rng.random(M)
    out = np.empty((M, 3))
    f = fixed_frames(normals)
    for lo, hi in _blocks(len(f), repeat):
        out[lo * repeat:hi * repeat] = _cosine_turned_block(f, phi, a, b, lo, hi, repeat)
    return out


def _cosine_block(t, bt, n, a, b):
    """(k x repeat, 3) the directions of ``_cosine_dirs`` from one block of ``_turned_frames``
    (t, bt (k, repeat, 3), n (k, 1, 3)) and its random numbers a, b (k x repeat,)."""
    k, repeat = t.shape[:2]
    a, b = a.reshape(k, repeat), b.reshape(k, repeat)
    sa, ang = np.sqrt(a), 2 * np.pi * b
    wt, wb, wn = sa * np.cos(ang), sa * np.sin(ang), np.sqrt(np.maximum(1 - a, 0))
    # One coordinate at a time: (k, repeat) loops along the rays, not over three coordinates.
    d = np.empty((k, repeat, 3))
    for c in range(3):
        dc = wt * t[..., c]
        dc += wb * bt[..., c]
        dc += wn * n[..., c]
        d[..., c] = dc
    return d.reshape(-1, 3)


def _cosine_turned_block(f, phi, a, b, lo, hi, repeat):
    """(k x repeat, 3) ``_cosine_block`` of ``_turned_block(f, phi, lo, hi, repeat)`` with the
    block's random numbers a, b (N x repeat,) in one pass, one coordinate at a time, without
    the (k, repeat, 3) turned tangents: the same arithmetic, bit for bit."""
    k = hi - lo
    rays = slice(lo * repeat, hi * repeat)
    p = phi[rays].reshape(k, repeat)
    cs, sn = np.cos(p), np.sin(p)
    a, b = a[rays].reshape(k, repeat), b[rays].reshape(k, repeat)
    sa, ang = np.sqrt(a), 2 * np.pi * b
    wt, wb, wn = sa * np.cos(ang), sa * np.sin(ang), np.sqrt(np.maximum(1 - a, 0))
    d = np.empty((k, repeat, 3))
    for c in range(3):
        # The turned tangents' coordinate c, then the direction's.
        tc, bc = f[lo:hi, 0, c:c + 1], f[lo:hi, 1, c:c + 1]
        dc = wt * (cs * tc + sn * bc)
        dc += wb * (-sn * tc + cs * bc)
        dc += wn * f[lo:hi, 2, c:c + 1]
        d[..., c] = dc
    return d.reshape(-1, 3)


def _disk_jitter(axis, radius, n, rng, repeat=1):
    """(n, 3) offsets uniformly on a disk of ``radius`` perpendicular to unit ``axis`` (n / repeat,
    3), each axis's ``repeat`` offsets in a row, in a frame randomly turned per offset."""
    phi_frame = rng.random(n) * 2 * np.pi
    r = radius * np.sqrt(rng.random(n))
    phi = 2 * np.pi * rng.random(n)
    out = np.empty((n, 3))
    for s, t, b, _ in _turned_frames(axis, phi_frame, repeat):
        k = t.shape[0]
        p = phi[s].reshape(k, repeat, 1)
        out[s] = (r[s].reshape(k, repeat, 1) * (np.cos(p) * t + np.sin(p) * b)).reshape(-1, 3)
    return out


def _stratified_cosine_block(frames, xi, lo, hi, S):
    """(k x S, 3) cosine-weighted directions about the normals lo:hi (k of them) of ``frames``
    (N, 3, 3) (``fixed_frames``), S per normal in a row: the S cells of
    ``stratified_pattern`` shifted per normal by xi (N, 2) uniforms (a
    Cranley-Patterson rotation), (u1, u2) -> sqrt(u1) (cos, sin)(2 pi u2) on the disk, lifted by
    sqrt(1 - u1) along the normal. The turn 2 pi xi_2 is added to the pattern's angles by the
    sum formulas: one sine and cosine per normal, none per direction.
    """
    p = stratified_pattern(S)
    ang = 2 * np.pi * p[:, 1]
    ca, sa = np.cos(ang)[None, :], np.sin(ang)[None, :]                  # (1, S)
    turn = 2 * np.pi * xi[lo:hi, 1:2]
    ct, st = np.cos(turn), np.sin(turn)                                   # (k, 1)
    u1 = (p[None, :, 0] + xi[lo:hi, 0:1]) % 1.0                           # (k, S)
    r = np.sqrt(u1)
    f = frames[lo:hi]
    wt, wb, wn = r * (ca * ct - sa * st), r * (sa * ct + ca * st), np.sqrt(1.0 - u1)       # (k, S)
    # One coordinate at a time: (k, S) loops along the rays, not over three coordinates.
    d = np.empty((hi - lo, S, 3))
    for c in range(3):
        d[..., c] = wt * f[:, 0, c:c + 1] + wb * f[:, 1, c:c + 1] + wn * f[:, 2, c:c + 1]
    return d.reshape(-1, 3)
