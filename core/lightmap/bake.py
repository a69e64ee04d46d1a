"""The bake: light per texel from a radiosity solution, one image per atlas.

``bake_lightmaps`` runs the stages per image: unwrap (``atlas``), rasterise (``raster``), leak
tests and the samples to gather (``leaks``), light per sample by ``core.incoming_at``, the mean per
texel, fill and dilation, seam stitching (``filters``). It returns a ``LightmapResult`` with one
``Lightmap`` per image: (H, W, 3) float32 values in Blender's emission units and, per texel, how
it got its value (``KIND_*``). COMBINED bakes average the textures over each sample's share of
the texel's footprint (``_texture_footprint``).
"""

from __future__ import annotations

import inspect
import threading
import time
from concurrent.futures import wait
from dataclasses import dataclass

import numpy as np

from ..gather import incoming_at
from ..mesh import inset_bary
from ..raycast import single_threaded_blas, thread_pool
from ..scene import Scene
from ..solve import Cancelled
from ..solve.settings import SMALL_OBJECT_ELEMENTS
from .atlas import Unwrap, unwrap
from .filters import _lookup_support, dilate, seam_edges, stitch_seams
from .leaks import _Rays, fix_leaks, near_corner, near_gap, pierced
from .raster import TexelSamples, rasterize
from .settings import LightmapSettings, check_budget


@dataclass
class Lightmap:
    """One baked image.

    image : (H, W, 3) float32, row 0 at v = 0. objects : object ids in it.
    kind : (H, W) uint8, how each texel got its value: 0 empty, 1 evaluated (covered), 2 evaluated
        at the chart's nearest point (touched, not covered), 3 carried from visible neighbours into a
        texel whose samples all lay inside geometry, 4 inside geometry and left black, 5 dilated
        padding. centre_inside : (H, W) bool (see TexelSamples). chart : (H, W) int.
    valid : (H, W) float32, the share of each texel's subsamples that passed the leak tests (1
        where none lay inside or behind geometry, 0 where all did or none were taken): a texel at
        a box's foot, partly under it, shows the light of its visible part (Cycles' bake averages
        the covered part in as black).
    """

    image: np.ndarray
    objects: list
    kind: np.ndarray
    centre_inside: np.ndarray
    chart: np.ndarray
    valid: np.ndarray | None = None


@dataclass
class LightmapResult:
    """Everything ``bake_lightmaps`` made: the layout, one Lightmap per image, stats and warnings.

    stats: samples, texels and per-image counts; seconds: {stage: seconds summed over the threads
    that ran it}; wall_seconds: the whole bake's; estimate: ``estimate_lightmaps``'."""

    unwrap: Unwrap
    lightmaps: list
    stats: dict
    warnings: list


KIND_EMPTY, KIND_COVERED, KIND_TOUCHED, KIND_CARRIED, KIND_INSIDE, KIND_PADDING = range(6)


def _texture_footprint(scene: Scene, layout: Unwrap, atlas_index: int, smp: TexelSamples, idx, settings):
    """(albedo (n, 3), emission (n, 3)) of samples ``idx``: each the mean of the textures over a
    ``texture_samples`` x ``texture_samples`` grid covering that sample's cell of the texel's
    footprint (footprint / supersample texels wide), in its triangle (points past the
    triangle's edges are clamped onto it).

    The light varies slowly inside a texel, the texture may not (a checker's edge, a leaf's
    outline): so the texture is averaged finely while the light keeps its supersample^2 points
    (COMBINED = mean(albedo) x H per cell). With one texture sample this is the point itself.
    """
    tri = smp.triangle[idx]
    k = int(settings.texture_samples)
    if k <= 1:
        return scene.textures.surface(tri, smp.bary[idx], scene.reflectance, scene.emission)
    atlas = layout.atlases[atlas_index]
    uv = layout.triangle_uv[tri] * [atlas.width, atlas.height]           # (n, 3, 2) texel units
    # d(bary 1, 2) / d(xy): the inverse of the triangle's edge matrix in texel units.
    E = np.stack([uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]], axis=2)    # (n, 2, 2): columns b - a, c - a
    det = E[:, 0, 0] * E[:, 1, 1] - E[:, 0, 1] * E[:, 1, 0]
    ok = np.abs(det) > 1e-12
    inv = np.zeros_like(E)
    inv[ok, 0, 0], inv[ok, 1, 1] = E[ok, 1, 1] / det[ok], E[ok, 0, 0] / det[ok]
    inv[ok, 0, 1], inv[ok, 1, 0] = -E[ok, 0, 1] / det[ok], -E[ok, 1, 0] / det[ok]
    cell = settings.footprint / settings.supersample
    g = ((np.arange(k) + 0.5) / k - 0.5) * cell
    offs = np.stack(np.meshgrid(g, g), axis=-1).reshape(-1, 2)                 # (k^2, 2)
    n = len(idx)
    albedo = np.zeros((n, 3))
    emit = np.zeros((n, 3))
    base = smp.bary[idx]
    for off in offs:
        d12 = np.einsum("nij,j->ni", inv, off)
        b = base + np.c_[-d12.sum(axis=1), d12]
        b = np.where(smp.clamped[idx, None] | ~ok[:, None], base, b)
        b = np.clip(b, 0.0, None)
        b /= np.maximum(b.sum(axis=1, keepdims=True), 1e-300)
        a_k, e_k = scene.textures.surface(tri, b, scene.reflectance, scene.emission)
        albedo += a_k
        emit += e_k
    return albedo / len(offs), emit / len(offs)


@dataclass
class _Job:
    """What every image of one ``bake_lightmaps`` call shares (read only while images bake)."""

    solution: object
    scene: Scene
    settings: LightmapSettings
    layout: Unwrap
    rays: object            # leaks._Rays, or None without leak tests
    incoming: object        # the evaluator (core.incoming_at's signature)
    takes_triangles: bool
    takes_detail: bool


def _bake_image(job: _Job, a: int, step):
    """Bake image ``a`` of ``job.layout``: (Lightmap, counts (dict), seconds per stage (dict)).

    step(fraction of this image, message) reports progress and raises to stop."""
    solution, scene, settings, layout, rays = job.solution, job.scene, job.settings, job.layout, job.rays
    atlas = layout.atlases[a]
    W, H = atlas.width, atlas.height
    tm = {}
    st = dict(seam_rms_before=[], seam_rms_after=[])

    # Rasterise the image's triangles into texel subsamples.
    step(0.0, f"rasterising {W}x{H}")
    t0 = time.perf_counter()
    smp = rasterize(scene, layout, a, settings.supersample, settings.footprint, settings.centre_triangle)
    tm["raster"] = time.perf_counter() - t0

    # Drop samples inside geometry and samples cut off from their texel's anchor.
    step(0.1, "leak tests")
    t0 = time.perf_counter()
    keep = fix_leaks(scene, smp, settings, rays)
    tm["leaks"] = time.perf_counter() - t0
    st["dropped_inside"] = int(np.count_nonzero(~keep))
    st["samples"] = int(keep.size)
    # Samples near an intersection line gather their indirect light instead of interpolating it
    # (where the solution gathers per point: the hierarchy's gather is its leaf's value, and
    # the tests made no difference on the sun room and the 2 x 2 office but their cost).
    t0 = time.perf_counter()
    gather = np.zeros(keep.size, bool)
    element_size = getattr(getattr(solution, "settings", None), "element_size", None)
    tests = getattr(solution, "gathers_per_point", True) and not settings.final_gather
    if settings.leak_fix and settings.pierce_gather and tests and element_size:
        gather = pierced(scene, smp, keep, 2.0 * float(element_size), rays, seed=settings.seed)
    st["pierced"] = int(np.count_nonzero(gather))
    if settings.gap_gather and tests and element_size:
        near = keep.copy()
        # Two elements beyond the gap patch, at most four texels (coarse elements would take
        # half a room).
        reach = np.minimum(2.0 * float(element_size), 4.0 * smp.texel_size.reshape(-1)[smp.texel[keep]])
        near[keep] = near_gap(solution, smp.position[keep], smp.normal[keep], reach)
        st["near_gap"] = int(np.count_nonzero(near & ~gather))
        gather |= near
    if settings.corner_gather and tests and settings.leak_fix:
        reach = settings.corner_reach * smp.texel_size.reshape(-1)[smp.texel]
        if element_size:
            reach = np.minimum(reach, float(element_size))
        todo = np.flatnonzero(keep & ~gather)
        corner = np.zeros(keep.size, bool)
        corner[todo] = near_corner(scene, smp.position[todo], smp.normal[todo], reach[todo], rays,
                                   seed=settings.seed)
        st["near_corner"] = int(np.count_nonzero(corner))
        gather |= corner
    if settings.small_gather and tests and element_size:
        # Objects smaller than a few elements (a box on a tray, a pebble) have a face or two of
        # elements each: their light varies within an element, so their samples gather it; not
        # those on buried elements (a box's bottom reaching over the tray's edge shows no light).
        small = scene.object_sizes < SMALL_OBJECT_ELEMENTS * float(element_size)
        todo = np.flatnonzero(keep & ~gather & small[scene.object_id[smp.triangle]])
        if todo.size and hasattr(solution, "buried_at"):
            tri = smp.triangle[todo]
            side = np.where(np.einsum("nd,nd->n", smp.normal[todo], scene.normals[tri]) >= 0, 1, -1)
            todo = todo[~solution.buried_at(tri, smp.bary[todo, 1], smp.bary[todo, 2], side)]
        st["small_object"] = int(todo.size)
        gather[todo] = True
    tm["gather tests"] = time.perf_counter() - t0

    # Evaluate the kept samples: H per sample, in chunks so progress and cancel stay live.
    t0 = time.perf_counter()
    idx = np.flatnonzero(keep)
    values = np.zeros((idx.size, 3))
    chunk = 65536
    for s in range(0, idx.size, chunk):
        step(0.2 + 0.7 * s / max(idx.size, 1), f"light at {idx.size:,} samples")
        sl = idx[s:s + chunk]
        out = np.zeros((sl.size, 3))
        fg = gather[sl]
        for part_mask, final in ((~fg, settings.final_gather), (fg, True)):
            if not part_mask.any():
                continue
            sub = sl[part_mask]
            kwargs = dict(part="all", final_gather=final, direct_samples=settings.direct_samples)
            if final and settings.corner_detail > 0 and job.takes_detail:
                kwargs["corner_detail"] = int(settings.corner_detail)
            pos, bary = smp.position[sub], smp.bary[sub]
            if final:
                # Gathered samples step a few ray offsets into their triangle: on the foot line
                # of a wall, rays towards the ground beyond it would graze the crack between them.
                corners = scene.corners[smp.triangle[sub]]
                bary = inset_bary(corners, bary, 8.0 * getattr(solution, "_offset", 0.0))
                pos = np.einsum("nk,nkd->nd", bary, corners)
            if job.takes_triangles:
                # Tell the evaluator which triangle each sample lies on (no probe ray needed).
                kwargs.update(triangles=smp.triangle[sub], uv=bary[:, 1:])
            normals = smp.normal[sub]
            if settings.normal_maps and scene.textures is not None and scene.textures.has_normal_maps:
                # Normal maps: the light per sample falls on the mapped normal (as Cycles' bake).
                normals = scene.textures.shading_normals(smp.triangle[sub], smp.bary[sub], normals)
            out[part_mask] = job.incoming(solution, pos, normals, **kwargs)
        values[s:s + chunk] = out
    if settings.bake_type == "COMBINED":
        tri = smp.triangle[idx]
        if scene.textures is not None and settings.textures:
            # Albedo and emission per sample from the materials' textures (the solve used
            # each triangle's mean of the same evaluation for the indirect light), averaged
            # over the sample's own share of the texel's footprint.
            albedo, emit = _texture_footprint(scene, layout, a, smp, idx, settings)
            values = emit + albedo * values
        else:
            values = scene.emission[tri] + scene.reflectance[tri] * values
    tm["evaluate"] = time.perf_counter() - t0

    # Average per texel.
    t0 = time.perf_counter()
    acc = np.zeros((H * W, 3))
    cnt = np.zeros(H * W)
    np.add.at(acc, smp.texel[idx], values)
    np.add.at(cnt, smp.texel[idx], 1.0)
    evaluated = cnt > 0
    taken = np.bincount(smp.texel, minlength=H * W)
    valid = (cnt / np.maximum(taken, 1)).astype(np.float32).reshape(H, W)
    img = np.zeros((H * W, 3))
    img[evaluated] = acc[evaluated] / cnt[evaluated, None]
    img = img.reshape(H, W, 3)
    evaluated = evaluated.reshape(H, W)
    kind = np.zeros((H, W), np.uint8)
    clamped_texels = np.zeros(H * W, bool)
    clamped_texels[smp.texel[smp.clamped]] = True
    kind[evaluated] = KIND_COVERED
    kind[evaluated & clamped_texels.reshape(H, W)] = KIND_TOUCHED

    # Texels whose samples all lay inside geometry: where a bilinear lookup at a visible point
    # reads them, carry the visible neighbours' values in (same chart); the others stay black.
    inside = smp.touched & ~evaluated
    needed = _lookup_support(smp.xy[idx], W, H, margin=0.5 * (1 - settings.footprint)
                             + 0.5 * settings.footprint / settings.supersample)
    img, filled = dilate(img, evaluated, settings.fill_rings, region=inside & needed, chart=smp.texel_chart)
    kind[filled & ~evaluated] = KIND_CARRIED
    kind[inside & ~filled] = KIND_INSIDE
    filled |= inside

    # Dilate every chart into the padding so no lookup or mip level sees an empty texel.
    img, padded = dilate(img, filled, settings.padding + 1)
    kind[padded & ~filled] = KIND_PADDING
    tm["fill"] = time.perf_counter() - t0

    # Make both sides of each cut over a smooth surface agree.
    if settings.seam_fix:
        t0 = time.perf_counter()
        ua, ub = seam_edges(scene, layout, a, settings.seam_angle)
        if len(ua):
            conf = np.where(kind == KIND_COVERED, 1.0, 0.05)
            img, before, after = stitch_seams(img, conf, ua, ub)
            st["seam_rms_before"].append(before)
            st["seam_rms_after"].append(after)
        tm["seams"] = time.perf_counter() - t0

    st["texels"] = int(np.count_nonzero(kind))
    return (Lightmap(img.astype(np.float32), list(atlas.objects), kind, smp.centre_inside, smp.texel_chart, valid),
            st, tm)


class _Stopped(Exception):
    """Another image's bake failed or was cancelled: this one stops too."""


def _bake_images(job: _Job, step, timings):
    """Every image of ``job.layout`` by ``_bake_image``: (Lightmaps in atlas order, stats). Adds
    each stage's seconds to ``timings`` (summed over the threads that ran it).

    On several threads the images are the unit of work: each is baked whole on one worker
    (largest first), its rays and its numpy steps alike, so both cores stay busy through the
    stages between ray batches too. Every image's random streams are its own, so the images
    come out the same in any order. Where see-through triangles draw from the caster's one
    random stream, images are baked one after the other (their rays still use every thread).
    step(fraction, message) gets the share of all pixels done, never decreasing.
    """
    atlases = job.layout.atlases
    n = len(atlases)
    weight = np.array([max(at.width * at.height, 1) for at in atlases], np.float64)
    weight /= max(weight.sum(), 1e-300)
    threads = int(getattr(getattr(job.solution, "settings", None), "threads", 1) or 1)
    casters = [getattr(job.solution, "_caster", None), getattr(job.solution, "_caster_all", None)]
    pool = thread_pool(threads) if threads > 1 and n > 1 else None
    parallel = (pool is not None and hasattr(pool, "submit")
                and all(getattr(c, "transparency", None) is None for c in casters))
    lock = threading.Lock()
    part = np.zeros(n)
    shown = [0.0]
    stop = threading.Event()

    def image(a):
        def image_step(fraction, message):
            if stop.is_set():
                raise _Stopped()
            with lock:
                part[a] = fraction
                shown[0] = max(shown[0], float(part @ weight))
                step(shown[0], f"lightmap {a + 1}/{n}: {message}")
        try:
            out = _bake_image(job, a, image_step)
        except BaseException:
            stop.set()
            raise
        with lock:
            part[a] = 1.0
        return out

    if parallel:
        futures = {int(a): pool.submit(image, int(a)) for a in np.argsort(-weight, kind="stable")}
        wait(list(futures.values()))
        errors = [e for e in (f.exception() for f in futures.values()) if e is not None]
        if errors:
            raise next((e for e in errors if not isinstance(e, _Stopped)), errors[0])
        results = [futures[a].result() for a in range(n)]
    else:
        results = [image(a) for a in range(n)]

    stats = dict(samples=0, dropped_inside=0, texels=0, seam_rms_before=[], seam_rms_after=[])
    timings.update(raster=0.0, leaks=0.0, **{"gather tests": 0.0}, evaluate=0.0, fill=0.0, seams=0.0)
    for _, st, tm in results:
        for key, value in st.items():
            stats[key] = stats.get(key, [] if isinstance(value, list) else 0) + value
        for key, value in tm.items():
            timings[key] = timings.get(key, 0.0) + value
    return [r[0] for r in results], stats


@single_threaded_blas()
def bake_lightmaps(solution, scene: Scene, settings: LightmapSettings | None = None, names=None,
                   layout: Unwrap | None = None, progress=None, cancel=None, incoming=None) -> LightmapResult:
    """Bake one lightmap per atlas from a radiosity ``solution`` of ``scene``.

    solution : core.Solution of ``scene``. names : object names by id (for messages).
    layout : an Unwrap to reuse (None: ``unwrap`` now). progress(fraction, message) and cancel()
    as in core.solve (raises core.Cancelled). incoming : the evaluator, default core.incoming_at,
    called as incoming(solution, points, normals, part='all', final_gather=..., direct_samples=...).
    Raises InputError if the estimate exceeds ``settings.memory_budget``.
    """
    settings = settings or LightmapSettings()
    timings = {}
    warnings = []
    t_start = time.perf_counter()

    def step(fraction, message):
        if cancel is not None and cancel():
            raise Cancelled(f"lightmap bake cancelled during: {message}")
        if progress is not None:
            progress(float(fraction), message)

    if incoming is None:
        incoming = incoming_at
    try:
        params = inspect.signature(incoming).parameters
        takes_triangles = "triangles" in params and "uv" in params
        takes_detail = "corner_detail" in params
    except (TypeError, ValueError):
        takes_triangles = takes_detail = False

    # Refuse before allocating anything if the texels would not fit the budget.
    est = check_budget(scene, settings, names)
    step(0.0, f"unwrapping ({est['texels']:,} texels estimated)")
    t0 = time.perf_counter()
    layout = layout or unwrap(scene, settings, names)
    warnings += layout.warnings
    timings["unwrap"] = time.perf_counter() - t0
    # The texel tests' rays (leaks, corners, intersection lines) pass cut-outs and glass: those
    # triangles let light through, so they neither hide a sample nor close a space off.
    rays = _Rays(scene, np.flatnonzero(scene.valid & scene.casts_shadows & ~scene.see_through),
                 threads=getattr(getattr(solution, "settings", None), "threads", 1)) if settings.leak_fix else None
    job = _Job(solution, scene, settings, layout, rays, incoming, takes_triangles, takes_detail)
    images, stats = _bake_images(job, step, timings)
    step(1.0, "lightmaps done")
    stats["seconds"] = timings
    stats["wall_seconds"] = time.perf_counter() - t_start
    stats["estimate"] = est
    return LightmapResult(layout, images, stats, warnings)
