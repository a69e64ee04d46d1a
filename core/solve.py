"""``solve(scene) -> Solution``: mesh, form factors, solver, adaptive refinement, reconstruction.

The system is solved at the patch level and received at the element level (two-level radiosity,
Cohen et al. 1986): element j's incoming light is H_j = H_lights_j + sum_p F_jp B_p, with F_jp
the form factor from element j's centre to patch p (``formfactors.form_factor_block``) and B_p the
patch's outgoing radiance, B_p = E_p + (area-weighted mean over p's elements of rho_j H_j).
All four methods work on the same F: shooting (Southwell; Cohen, Chen, Wallace & Greenberg 1988)
computes its columns on demand, Jacobi / Gauss-Seidel (gathering) and the direct solve use them
all. Radiance is in Blender's emission units throughout; H = irradiance / pi.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, fields, replace

import numpy as np

from . import formfactors as ffm
from . import mesh as meshm
from .lights import SunLight, direct_from_lights
from .merge import merge_coplanar
from .raycast import RayCaster
from .reconstruct import corner_values, weld_corners
from .scene import InputError, Scene

LUMA = np.array([0.2126, 0.7152, 0.0722])
METHODS = ("auto", "shooting", "gauss_seidel", "jacobi", "direct", "hierarchical")
# method='auto' takes the hierarchical solver where the two-level mesh would hold more element x
# patch pairs than this (or not fit the memory budget), else shooting. Measured on the bench
# (docs/benchmarks.md, docs/scale_hierarchical.md): the computer room (21-53 M pairs) is more
# accurate and as fast two-level; the 2 x 2 office (305 M at PREVIEW) bakes twice as fast
# hierarchically at about the same error against Cycles, and from 4 x 4 the two-level mesh is refused.
AUTO_PAIRS = 150e6
# Coplanar merging traces outlines in Python; beyond this many triangles it is skipped.
_MERGE_MAX_TRIANGLES = 200_000


class Cancelled(Exception):
    """The caller's cancel callback asked the solve to stop; nothing was returned."""


@dataclass
class Settings:
    """Everything a solve can be asked to do. Lengths in metres; None means "derive from the scene".

    method : 'shooting' (default) | 'gauss_seidel' | 'jacobi' | 'direct' | 'hierarchical'
    (hierarchical radiosity with clustering, ``core.hierarchy``: links instead of a matrix) |
    'auto' (hierarchical where the two-level mesh would be large, ``AUTO_PAIRS``, else shooting;
    ``validated`` resolves it and ``Stats.method`` says which ran).
    element_size : target element edge, m (None: scene diagonal / 25).
    patch_size : target shooting-patch edge, m (None: 4 x element_size).
    tolerance : stop when unshot (or residual) power <= tolerance x emitted power (1e-3 typical).
    max_iterations : bound on shots (shooting) or sweeps (gathering).
    rays_per_ff : visibility rays per (element, patch) pair (4 typical).
    emitter_rays : visibility rays per pair for emitting patches (64 typical; penumbrae).
    form_factors : 'raycast' (receiver to stratified source samples) | 'hemicube' (rays per cell).
    hemicube_resolution : cells along the hemicube's top face (32 typical).
    seed : random seed; the same seed gives the same result.
    adaptive : split elements where radiance changes faster than ``contrast_threshold`` (off by
    default: on the Cornell box it sharpens contact shadows at the elements but biases the
    indirect light 2-4 % high against a path-traced reference, while uniform elements of the same
    count converge to it; see docs/architecture.md).
    contrast_threshold : relative change between an element and its corners' averages (0.15).
    max_levels : bound on adaptive split levels (2 typical).
    ambient : add the ambient term of the unshot power to partial results (Cohen et al. 1988).
    overshoot : relaxation factor of a shot in [1, 1.9] (1 = plain Southwell).
    conserve_energy : scale the form-factor columns of enclosed patches (every probe ray lands
    on an element) so that all their power lands: furnace-exact closed rooms.
    fallback : when shooting reaches max_iterations unconverged, finish with a direct solve
    (P <= 4000) or Gauss-Seidel, with a warning in the stats.
    element_fraction : element size as a fraction of the scene diagonal when element_size is None.
    direct_points : points per element over which direct light (emitting patches, lights, sky)
    is integrated, so an element straddling a shadow edge or a light's footprint gets its mean,
    not its centre's value (1 = centre only); the rays above are shared among the points.
    far_ratio, far_rays : (element, patch) pairs farther apart than far_ratio x the patch's radius
    take the far-field kernel (disk formula at the patch centre, far_rays visibility rays; emitting
    patches always take the exact one); far_ratio 0 = exact Lambert for every pair.
    gap_cuts : cut the surface behind a gap (an emitter 1 cm under a ceiling) along the outline of
    what lies in front, so no patch straddles it (False: fine patches on the gap's tiles instead).
    light_samples : shadow rays per receiver for soft point/spot/sun lights; sky_samples : rays for
    the sky. threads : ray-casting threads for large form-factor blocks (smaller ones run on one:
    with embreex and numpy handing the GIL back and forth, splitting every block made PREVIEW on
    the Cornell box slower, 1.3-1.6 s against 1.0 s; PRODUCTION's solve takes 37 s with 2
    threads, 46 s with 1). memory_budget : bytes the solve may allocate.
    gap_rim : where a side is cut along a gap's outline, cut it again this many gap heights inside
    the outline (0 = not): the light that escapes a gap comes from its rim, darker than its inside.
    contact_levels : split levels for elements along a contact line, where another surface stands
    on theirs (a box's foot on a floor, the floor round it), before the solve (0 = not): there the
    light changes within millimetres. Each level splits the leaves within their own size of such a
    surface (``_refine_contacts``).
    gap_elements : in a gap with light in it (a light 1 cm under a ceiling), split the elements
    until their longest edge is at most this many gap heights (at most two levels; 0 = not;
    ``_refine_gaps``): the ceiling over the light and the light's back light each other many
    times over and the radiance falls towards the rim. On at HIGH and PRODUCTION: at MEDIUM on
    the Cornell box (16 texels/m) it takes the ceiling over the light from 2.0 % to 0.9 % per
    texel, a surface the light hides from below, for 20 % more time there and 65 % more in the
    computer room (six such lights).
    near_detail : rounds of the near-field correction (``_NearDetail``): a receiver close to a
    patch takes that patch's elements' radiance weighted by how much of its light each element
    gives, not the patch's mean (0 = off; 2 typical).
    link_tolerance : (hierarchical) a link is refined while the power it would carry exceeds this
    fraction of the scene's emitted plus directly lit power (1e-3 typical; smaller is finer).
    link_relative : (hierarchical) also refine a link at its source while it carries more than
    this fraction of what its receiver gathers (0 = off; 0.05-0.2 resolves small objects, a
    plant's leaves, as well as walls, for 6-8x the links on the furnished office).
    min_element_ratio : (hierarchical) surfaces are not split below element_size x this (0.5).
    near_ratio : (hierarchical) links whose nodes' bounding spheres come within this many times
    the sum of their radii are refined (or, between unsplittable surfaces, take the exact kernel).
    relink_rounds : (hierarchical) times the links are re-examined with the solved radiance and
    the solve repeated (3 typical: the first linking knows only the first bounce).
    merge_coplanar : mesh flat regions of many triangles (a wall triangulated as a grid) as a few
    large triangles (``core.merge``), so the element size, not the triangulation, sets the element
    and patch counts; the solution still answers on the input triangles.
    """

    method: str = "shooting"
    element_size: float | None = None
    patch_size: float | None = None
    tolerance: float = 1e-3
    max_iterations: int = 100_000
    rays_per_ff: int = 4
    emitter_rays: int = 64
    form_factors: str = "raycast"
    hemicube_resolution: int = 32
    seed: int = 0
    adaptive: bool = False
    contrast_threshold: float = 0.15
    max_levels: int = 2
    ambient: bool = True
    overshoot: float = 1.0
    light_samples: int = 16
    sky_samples: int = 64
    threads: int = 2
    memory_budget: int = 4 << 30
    element_fraction: float = 1 / 25
    fallback: bool = True
    conserve_energy: bool = True
    direct_points: int = 16
    far_ratio: float = 3.0
    gap_cuts: bool = True
    far_rays: int = 1
    merge_coplanar: bool = True
    near_detail: int = 2
    gap_rim: float = 2.0
    contact_levels: int = 0
    gap_elements: float = 0.0
    link_tolerance: float = 1e-3
    link_relative: float = 0.0
    min_element_ratio: float = 0.5
    near_ratio: float = 1.5
    relink_rounds: int = 3

    QUALITY = {  # noqa: RUF012 - class-level table of presets, not a field
        "PREVIEW": dict(element_fraction=1 / 8, rays_per_ff=4, emitter_rays=32, far_rays=1, adaptive=False,
                        max_levels=0),
        "MEDIUM": dict(element_fraction=1 / 16, rays_per_ff=4, emitter_rays=32, far_rays=2, adaptive=False,
                       contact_levels=5),
        "HIGH": dict(element_fraction=1 / 28, rays_per_ff=6, emitter_rays=64, far_rays=4, adaptive=False,
                     contact_levels=5, gap_elements=5.0),
        "PRODUCTION": dict(element_fraction=1 / 40, rays_per_ff=8, emitter_rays=128, far_rays=8, adaptive=False,
                           contact_levels=5, gap_elements=5.0),
    }

    @classmethod
    def from_quality(cls, quality: str, diagonal: float | None = None, **overrides) -> "Settings":
        """Settings of a named preset ('PREVIEW' | 'MEDIUM' | 'HIGH' | 'PRODUCTION').

        ``diagonal`` (m) fixes the element size from the preset's fraction of it; without it the
        element size is derived from the scene at solve time (``element_fraction``).
        """
        key = str(quality).upper()
        if key not in cls.QUALITY:
            raise InputError(f"quality: expected one of {sorted(cls.QUALITY)}, got {quality!r}")
        s = cls(**cls.QUALITY[key])
        if diagonal is not None:
            s.element_size = s.element_fraction * float(diagonal)
        return replace(s, **overrides) if overrides else s

    def validated(self, scene: Scene) -> "Settings":
        """A copy with sizes resolved against ``scene``; raises InputError on bad values."""
        if self.method not in METHODS:
            raise InputError(f"method: expected one of {METHODS}, got {self.method!r}")
        if self.form_factors not in ("raycast", "hemicube"):
            raise InputError(f"form_factors: expected 'raycast' or 'hemicube', got {self.form_factors!r}")
        es = self.element_size if self.element_size is not None else self.element_fraction * scene.diagonal
        if not np.isfinite(es) or es <= 0:
            raise InputError(f"element_size: expected a positive length in metres, got {es!r}")
        ps = self.patch_size if self.patch_size is not None else 4.0 * es
        if not np.isfinite(ps) or ps < es:
            raise InputError(f"patch_size: expected a length >= element_size ({es:g} m), got {ps!r}")
        if not (0 < self.tolerance < 1):
            raise InputError(f"tolerance: expected a fraction in (0, 1), got {self.tolerance!r}")
        if not (1.0 <= self.overshoot < 2.0):
            raise InputError(f"overshoot: expected a factor in [1, 2), got {self.overshoot!r}")
        for name in ("rays_per_ff", "emitter_rays", "max_iterations", "hemicube_resolution"):
            if int(getattr(self, name)) < 1:
                raise InputError(f"{name}: expected an integer >= 1, got {getattr(self, name)!r}")
        out = replace(self, element_size=float(es), patch_size=float(ps))
        if out.method == "auto":
            two = estimate(scene, replace(out, method="shooting"))
            large = two["elements"] * two["patches"] > AUTO_PAIRS or two["bytes"] > out.memory_budget
            out = replace(out, method="hierarchical" if large else "shooting")
        return out


@dataclass
class Stats:
    """What a solve did: counts, convergence, seconds per stage, rays, energy bookkeeping."""

    method: str = ""
    iterations: int = 0
    converged: bool = False
    residual: float = 0.0
    unshot_history: list = field(default_factory=list)
    time_history: list = field(default_factory=list)
    seconds: dict = field(default_factory=dict)
    rays_cast: int = 0
    energy_balance: float = 0.0
    emitted_power: float = 0.0
    n_elements: int = 0
    n_patches: int = 0
    n_sides: int = 0
    n_back_sides_skipped: int = 0
    n_degenerate: int = 0
    refinement_levels: int = 0
    form_factor_rays: int = 0
    n_buried: int = 0
    n_contact_split: int = 0
    n_gap_split: int = 0
    closure: float = 0.0
    visibility_pairs_skipped: float = 0.0
    n_merged_triangles: int = 0
    near_pairs: int = 0
    n_links: int = 0
    n_nodes: int = 0
    n_clusters: int = 0
    n_enclosed: int = 0
    links_per_level: dict = field(default_factory=dict)
    warnings: list = field(default_factory=list)

    def summary(self) -> str:
        """One paragraph a user can read."""
        s = (f"{self.method + ': ' if self.method else ''}"
             f"{self.n_elements} elements, {self.n_patches} patches, {self.iterations} iterations, "
             f"{'converged' if self.converged else 'NOT converged'} (residual {self.residual:.2e}), "
             f"{self.rays_cast / 1e6:.2f} M rays, "
             + ", ".join(f"{k} {v:.2f} s" for k, v in self.seconds.items()))
        return s + ("".join(f"\nwarning: {w}" for w in self.warnings))


def estimate(scene: Scene, settings: Settings | None = None) -> dict:
    """Element, patch and memory estimate of a solve, before anything large is allocated.

    Returns dict(elements=int, patches=int, bytes=int) (hierarchical: also nodes, links) assuming both sides of two-sided triangles
    and no adaptive splits beyond the first level (an upper bound for typical scenes).
    """
    s = (settings or Settings()).validated(scene)
    tris = np.flatnonzero(scene.valid & (scene.receives_light | (scene.emission.max(axis=1) > 0)))
    sides = 1.0 + scene.two_sided[tris]
    if s.method == "hierarchical":
        from .hierarchy import estimate as hier_estimate
        return hier_estimate(scene, s, int(np.sum(sides)))
    n = meshm.subdivision_levels(scene, tris, s.element_size)
    m = meshm.subdivision_levels(scene, tris, s.patch_size)
    k = np.maximum(1, np.ceil(n / m))
    E = float(np.sum(sides * (m * k) ** 2))
    P = float(np.sum(sides * m ** 2))
    if s.adaptive and s.max_levels > 0:
        E *= 1.5
    if s.contact_levels > 0:
        E += 3 * max(_CONTACT_FRACTION * E, _CONTACT_MIN)     # _refine_contacts' bound, 3 new leaves a split
    if s.gap_elements > 0:
        E += 3 * max(_CONTACT_FRACTION * E, _CONTACT_MIN)     # _refine_gaps' bound (the same)
    # F (E x P float32) dominates; per-element and per-patch arrays are small beside it.
    nbytes = E * P * 4 + E * 400 + P * 200 + (3 * P * P * 8 if s.method in ("gauss_seidel", "direct") else 0)
    return dict(elements=int(E), patches=int(P), bytes=int(nbytes))


class _Progress:
    """One progress callback and one cancel flag for every stage."""

    def __init__(self, progress, cancel):
        self._progress, self._cancel = progress, cancel
        self.stages = {}
        self._t = time.perf_counter()
        self.ff_clock = None
        self._ff = 0.0

    def check(self):
        if self._cancel is not None and self._cancel():
            raise Cancelled("the solve was cancelled")

    def report(self, fraction, message):
        self.check()
        if self._progress is not None:
            self._progress(float(np.clip(fraction, 0, 1)), message)

    def stage(self, name):
        """Book the time since the last call to ``name``, except form-factor time spent inside it
        (``self.ff_clock()`` seconds, measured where columns are computed), booked apart."""
        now = time.perf_counter()
        ff = self.ff_clock() if self.ff_clock else 0.0
        inner = ff - self._ff
        self.stages[name] = self.stages.get(name, 0.0) + now - self._t - inner
        if inner > 0:
            self.stages["form factors"] = self.stages.get("form factors", 0.0) + inner
        self._t, self._ff = now, ff


def _emits(scene):
    return scene.emission.max(axis=1) > 0


def _directly_lit(scene, caster, x, nx, rng, offset, n_samples=4):
    """(N,) bool: does any of a few shadow rays from points ``x`` (already offset) reach light?

    Rays go to random points of emitting triangles (chosen by area x emission), to every point
    or spot light's position, along every sun, and (with a sky) in a random direction.
    """
    N = len(x)
    lit = np.zeros(N, bool)
    if N == 0:
        return lit
    em = np.flatnonzero(_emits(scene))
    if em.size:
        w = scene.areas[em] * scene.emission[em].sum(axis=1)
        pick = em[rng.choice(em.size, size=(N, n_samples), p=w / w.sum())].reshape(-1)
        uv = ffm.stratified_uv(1, len(pick), rng)
        y = meshm.bary_to_points(scene.corners[pick], uv)[:, 0]
        xr = np.repeat(x, n_samples, axis=0)
        d = y - xr
        facing_src = -np.einsum("ij,ij->i", d, scene.normals[pick])
        faces = (facing_src > 0) | scene.two_sided[pick]
        faces &= np.einsum("ij,ij->i", d, np.repeat(nx, n_samples, axis=0)) > 0
        dist = np.linalg.norm(d, axis=1)
        free = ~caster.occluded(xr, d, dist - 2 * offset)
        lit |= (faces & free).reshape(N, n_samples).any(axis=1)
    far = 4.0 * scene.diagonal
    for light in scene.lights:
        if isinstance(light, SunLight):
            d = np.broadcast_to(-light.direction, (N, 3))
            dist = np.full(N, far)
        else:
            d = light.position - x
            dist = np.linalg.norm(d, axis=1) - offset
        faces = np.einsum("ij,ij->i", d, nx) > 0
        lit |= faces & ~caster.occluded(x, d, dist)
    if scene.sky is not None and scene.sky.radiance.max() > 0:
        from .lights import _cosine_dirs
        lit |= ~caster.occluded(x, _cosine_dirs(nx, rng), np.full(N, far))
    return lit


def _active_sides(scene, caster_all, caster_occ, rng, n_probe=16):
    """Triangle sides that can receive or emit light: (tri (S,), sign (S,)), back sides pruned.

    Front sides of receivers and emitters are always kept. Each back side of a two-sided
    triangle casts ``n_probe`` cosine-distributed probe rays from stratified points on it.
    """
    cand = np.flatnonzero(scene.valid & (scene.receives_light | _emits(scene)))
    T = scene.T
    # Probe rays from the back of every two-sided candidate: cosine-weighted, stratified points.
    side_ids = 2 * cand[scene.two_sided[cand]] + 1
    tri = side_ids // 2
    sign = np.where(side_ids % 2 == 0, 1.0, -1.0)
    reps = np.repeat(np.arange(len(side_ids)), n_probe)
    uv = ffm.stratified_uv(n_probe, len(side_ids), rng).reshape(-1, 2)
    pts = meshm.bary_to_points(scene.corners[tri[reps]], uv[:, None, :])[:, 0]
    nrm = scene.normals[tri[reps]] * sign[reps, None]
    from .lights import _cosine_dirs
    dirs = _cosine_dirs(nrm, rng)
    off = 1e-5 * scene.diagonal
    hit, _, u_hit, v_hit, back = caster_all.intersect(pts + off * nrm, dirs, barycentrics=True)
    # A back side is kept if it emits, if light reaches its probe points directly, or if its
    # probe rays hit an emitting side or a directly lit point (one bounce); deeper darkness
    # (light only after two or more bounces) is left without back elements.
    em = _emits(scene)
    reach = np.zeros(2 * T, bool)
    reach[2 * np.flatnonzero(em & scene.two_sided) + 1] = True
    caster = caster_occ
    lit_origin = _directly_lit(scene, caster, pts + off * nrm, nrm, rng, off)
    reach[np.unique(side_ids[reps[lit_origin]])] = True
    ok = hit >= 0
    hit_emitter = ok & em[np.maximum(hit, 0)] & (~back | scene.two_sided[np.maximum(hit, 0)])
    reach[np.unique(side_ids[reps[hit_emitter]])] = True
    if scene.sky is not None and scene.sky.radiance.max() > 0:
        reach[np.unique(side_ids[reps[~ok]])] = True
    sel = np.flatnonzero(ok & ~hit_emitter)
    if sel.size:
        ht = hit[sel]
        q = meshm.bary_to_points(scene.corners[ht], np.stack([u_hit[sel], v_hit[sel]], 1)[:, None, :])[:, 0]
        qn = scene.normals[ht] * np.where(back[sel], -1.0, 1.0)[:, None]
        lit_hit = _directly_lit(scene, caster, q + off * qn, qn, rng, off)
        reach[np.unique(side_ids[reps[sel[lit_hit]]])] = True
    front = cand
    back = cand[scene.two_sided[cand] & reach[2 * cand + 1]]
    skipped = int(np.count_nonzero(scene.two_sided[cand])) - len(back)
    tris = np.concatenate([front, back])
    signs = np.concatenate([np.ones(len(front), np.int8), -np.ones(len(back), np.int8)])
    return tris, signs, skipped, caster_all.rays_cast


def _gap_points(scene, caster_all, s, pts, nrm, rng, rays=16):
    """Which points (N,) lie in a gap: all ``rays`` cosine rays from each meet a surface closer
    than a quarter of the patch size (in a 1 cm gap nearly every ray does; at a room's 3-way
    corner at most 3 in 4 can, so all 16 at once happen about 1 % of the time).
    Returns (in_gap (N,), hit, close, back): the triangle each of the N x rays probe rays met,
    whether it was that close, and whether it met that triangle's back side."""
    from .lights import _cosine_dirs
    p = np.repeat(pts, rays, axis=0)
    n = np.repeat(nrm, rays, axis=0)
    off = 1e-5 * scene.diagonal
    hit, dist, _, _, back = caster_all.intersect(p + off * n, _cosine_dirs(n, rng), barycentrics=True)
    close = (hit >= 0) & (dist < 0.25 * s.patch_size)
    return close.reshape(-1, rays).all(axis=1), hit, close, back


def _probe_gaps(scene, caster_all, s, tris, signs, tile_side, tile_uv, rng, n_probe=16, rays=16):
    """Gaps in front of the regular tiles: (gap (n,) bool per tile, pairs (m, 2) of (side index,
    triangle) where a gap point's close rays met that triangle, and where a gap point's close
    rays came from that triangle to the side they met).

    Probe points on every tile cast ``rays`` cosine rays each (``_gap_points``). A gap is mutual:
    the side a close ray met faces the ray's triangle across the same gap, so it gets that pair
    too. Without that, a side whose own probes all missed the gap kept no pair: on a ceiling whose
    diagonal runs under a light 5 cm below it, the triangle holding the smaller part of the light's
    footprint went uncut in 1 bake in 20-40 (16 probe points per 1.7 m tile, each needing all 16
    rays close), and its straddling patches shot the gap's trapped light into the room: +2 to
    +12 % on every wall and the floor of a furnished office. The light's back, whose points all
    lie in the gap, finds both ceiling triangles every time.
    """
    n = len(tile_side)
    if s.patch_size <= s.element_size * 1.0001 or n == 0:
        return np.zeros(n, bool), np.zeros((0, 2), np.int64)
    local = ffm.stratified_uv(n_probe, n, rng)                                    # (n, probes, 2)
    c = tile_uv[:, None]                                                           # (n, 1, 3, 2)
    uv = (c[..., 0, :] + local[..., 0:1] * (c[..., 1, :] - c[..., 0, :])
          + local[..., 1:2] * (c[..., 2, :] - c[..., 0, :])).reshape(-1, 2)
    reps = np.repeat(np.arange(n), n_probe)
    tri = tris[tile_side[reps]]
    pts = meshm.bary_to_points(scene.corners[tri], uv[:, None, :])[:, 0]
    nrm = scene.normals[tri] * signs[tile_side[reps], None]
    gap_point, hit, close, back = _gap_points(scene, caster_all, s, pts, nrm, rng, rays)
    close &= np.repeat(gap_point, rays)
    origin_side = np.repeat(tile_side[reps], rays)[close]
    # Each close ray pairs its own side with the triangle it met, and the side it met (when that
    # side is active) with the triangle it came from.
    side_of = np.full(2 * scene.T, -1, np.int64)
    side_of[2 * tris + (signs < 0)] = np.arange(len(tris))
    met = side_of[2 * hit[close] + back[close]]
    mutual = met >= 0
    pairs = np.concatenate([np.stack([origin_side, hit[close]], 1),
                            np.stack([met[mutual], tris[origin_side[mutual]]], 1)])
    pairs = np.unique(pairs.reshape(-1, 2), axis=0)
    return gap_point.reshape(n, n_probe).any(axis=1), pairs


def _gap_patches(scene, caster_all, s, mesh, sides, rng, n_probe=4):
    """(P,) bool: patches of ``sides`` (indices into the active sides) with a probe point in a gap."""
    pa = mesh.patches
    out = np.zeros(len(pa), bool)
    sidx = mesh.side_lookup[2 * pa.tri + (pa.side < 0)]
    cand = np.flatnonzero(np.isin(sidx, sides))
    if cand.size == 0:
        return out
    uv = ffm.stratified_uv(n_probe, len(cand), rng)
    pts = meshm.bary_to_points(pa.vertices[cand], uv).reshape(-1, 3)
    g = _gap_points(scene, caster_all, s, pts, np.repeat(pa.normal[cand], n_probe, axis=0), rng)[0]
    out[cand[g.reshape(-1, n_probe).any(axis=1)]] = True
    return out


def _gap_cuts(scene, s, tris, signs, pairs, max_lines=24):
    """({side index: (n, 3, 2) cut pieces in its (u, v)}, {side index: (n,) bool, piece inside the
    outline}, {side index: gap height, m} of the sides with light in their gap): the sides cut
    along the outlines, projected on each gap side, of the
    objects its gap points face (edges of their triangles not perpendicular to the side, used by
    one such triangle only, and within the gap's depth of the side's plane). Sides whose outline
    would take more than ``max_lines`` lines are left out (their tiles get fine patches instead).
    """
    cuts, inside, heights = {}, {}, {}
    depth = 0.25 * s.patch_size
    q = max(scene.diagonal, 1e-30) * 1e-7
    for side in np.unique(pairs[:, 0]):
        t, sign = tris[side], float(signs[side])
        nA = scene.normals[t] * sign
        objs = np.unique(scene.object_id[pairs[pairs[:, 0] == side, 1]])
        cand = np.flatnonzero(np.isin(scene.object_id, objs) & scene.valid & (scene.object_id != scene.object_id[t]))
        cand = cand[np.abs(scene.normals[cand] @ nA) > 0.1]
        if cand.size == 0:
            continue
        A0 = scene.corners[t, 0]
        e1, e2 = scene.corners[t, 1] - A0, scene.corners[t, 2] - A0
        G = np.array([[e1 @ e1, e1 @ e2], [e1 @ e2, e2 @ e2]])

        def to_uv(pts):
            """Barycentrics (..., 2) on side triangle t of points (..., 3) in its plane."""
            rhs = np.stack([(pts - A0) @ e1, (pts - A0) @ e2], -1)
            return np.linalg.solve(G, rhs.reshape(-1, 2).T).T.reshape(pts.shape[:-1] + (2,))

        edges = _outline_edges(scene, cand, q)
        height = (edges - A0) @ nA                                                   # (e, 2)
        within = (np.abs(height) <= depth).all(axis=1)
        edges, height = edges[within], height[within]
        if len(edges) == 0 or len(edges) > max_lines:
            continue
        # Project on the side's plane and express in its barycentrics.
        flat = edges - height[..., None] * nA
        uv = to_uv(flat)
        gap_h = np.abs(height).mean(axis=1)                                          # (e,) gap heights
        # Only a gap with light in it needs rims and gap patches: what lies in front emits (a
        # light 1 cm under a ceiling), not a keyboard resting on a desk.
        bright = bool(np.any(_emits(scene)[cand]))
        rim = _rim_lines(s, nA, flat, gap_h, uv, to_uv) if bright else None
        pieces = meshm.cut_triangle(uv, rim=rim)
        if len(pieces) > 1:
            cuts[int(side)] = pieces
            if bright:
                inside[int(side)] = np.array([meshm.inside_outline(p.mean(axis=0), uv) for p in pieces])
                heights[int(side)] = float(np.median(gap_h))
            continue
        # Not cut: the whole side lies in the gap (the back of a light 1 cm under a ceiling).
        # Its own outline is the gap's rim: cut bands along it too.
        own = np.flatnonzero((scene.object_id == scene.object_id[t]) & scene.valid
                             & (np.abs(scene.normals @ nA) > 1 - 1e-6))
        own_edges = _outline_edges(scene, own, q)
        own_h = (own_edges - A0) @ nA
        own_edges = own_edges[(np.abs(own_h) <= 1e-6 * scene.diagonal).all(axis=1)]
        if s.gap_rim <= 0 or len(own_edges) == 0 or len(own_edges) > max_lines or not _emits(scene)[t]:
            continue
        own_uv = to_uv(own_edges)
        h = float(np.median(np.abs((scene.corners[cand].mean(axis=1) - A0) @ nA)))
        rim = _rim_lines(s, nA, own_edges, np.full(len(own_edges), h), own_uv, to_uv)
        pieces = meshm.cut_triangle(np.zeros((0, 2, 2)), rim=rim)
        if len(pieces) > 1:
            cuts[int(side)] = pieces
            inside[int(side)] = np.ones(len(pieces), bool)
            heights[int(side)] = h
    return cuts, inside, heights


def _outline_edges(scene, rows, q):
    """(e, 2, 3) edges of triangles ``rows`` used by one of them only (vertices welded on a grid
    of ``q`` metres): the outline of what they cover."""
    C = scene.corners[rows]                                                          # (c, 3, 3)
    ends = np.stack([C, np.roll(C, -1, axis=1)], 2).reshape(-1, 2, 3)                 # (3c, 2, 3)
    key = np.round(ends / q).astype(np.int64).reshape(-1, 6)
    # Both directions of an edge get one key: its endpoints in lexicographic order.
    d = key[:, :3] - key[:, 3:]
    first = d[np.arange(len(d)), np.argmax(d != 0, axis=1)]
    key = np.where((first > 0)[:, None], np.concatenate([key[:, 3:], key[:, :3]], 1), key)
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    return ends[cnt[inv.reshape(-1)] == 1]


def _rim_lines(s, nA, flat, gap_h, uv, to_uv):
    """Rim cuts for ``meshm.cut_triangle``: lines parallel to the outline segments ``flat``
    (e, 2, 3) (in the side's plane, normal nA; ``uv`` their barycentrics), ``s.gap_rim`` gap heights
    ``gap_h`` (e,) inside it, with the inside test of that outline; None when gap_rim is 0.
    The light escaping a gap comes from its first few heights, darker than the gap's inside."""
    if s.gap_rim <= 0:
        return None
    along = flat[:, 1] - flat[:, 0]
    m = np.cross(nA, along)
    m /= np.maximum(np.linalg.norm(m, axis=1, keepdims=True), 1e-300)
    mid_uv = to_uv(0.5 * (flat[:, 0] + flat[:, 1]) + 1e-3 * gap_h[:, None] * m)
    inward = np.array([1.0 if meshm.inside_outline(p, uv) else -1.0 for p in mid_uv])
    shift = (s.gap_rim * gap_h * inward)[:, None, None] * m[:, None, :]
    return to_uv(flat + shift), lambda p, uv=uv: meshm.inside_outline(p, uv)


# Contact refinement splits at most this fraction of the leaves, or this many (``_refine_contacts``);
# gap refinement as many again (``_refine_gaps``).
_CONTACT_FRACTION = 0.1
_CONTACT_MIN = 1000
# Gap refinement splits an element while it is larger than this fraction of a square of the target
# edge.
_GAP_AREA = 0.25


def _refine_gaps(scene, mesh, lit_gap, gap_heights, gap_elements, levels=2, warnings=None):
    """Split the elements of lit gap patches (``lit_gap`` (P,) bool) until their longest edge is at
    most ``gap_elements`` gap heights; returns how many were split.

    gap_heights : {side index: gap height, m} from ``_gap_cuts``. In a gap with light in it (a
    light 1 cm under a ceiling) the ceiling and the light's back light each other many times
    over (H there is 20 x the room's mean) and the light escapes at the rim, so the radiance
    falls from the middle to the rim over a few gap heights, faster than MEDIUM's elements (0.2 m
    in the Cornell box) follow. Measured there (texel RMSE of the ceiling over the light against
    Cycles, 16 texels/m): 2.0 % without, 0.9 % with (762 more elements). An element long but
    thin (a sliver along the rim) is not split further: 4-way splits keep its shape, and without
    that test the rim slivers made 3700 more elements of 1 cm^2 for 0.8 %. Graded elements (fine
    at the rim only) measured 0.9-2.1 % for as many or more. At most a tenth of the leaves (or
    1000) are split, as contact refinement (``estimate`` counts both); the level that would pass
    that is not made (a warning says so).
    """
    if gap_elements <= 0 or not gap_heights or not lit_gap.any():
        return 0
    total, budget = 0, max(int(_CONTACT_FRACTION * len(mesh.leaves)), _CONTACT_MIN)
    for _ in range(int(levels)):
        leaves = mesh.leaves
        el = mesh.elements
        leaves = leaves[lit_gap[mesh.element_patch[leaves]] & mesh.element_live[leaves]]
        side = mesh.side_lookup[2 * el.tri[leaves] + (el.side[leaves] < 0)]
        target = np.full(len(leaves), np.inf)
        for sd, h in gap_heights.items():
            target[side == sd] = gap_elements * h
        # Long and large: a sliver along the rim is not split into ever thinner slivers.
        split = leaves[(meshm.longest_edge(el.vertices[leaves]) > target) & (el.area[leaves] > _GAP_AREA * target ** 2)]
        if split.size == 0:
            break
        if total + split.size > budget:
            if warnings is not None:
                warnings.append(f"gap refinement stopped at its bound ({total} of {len(mesh.leaves)} elements "
                                f"split: a large emitter very close to a surface; raise gap_elements)")
            break
        meshm.split_elements(scene, mesh, split)
        total += int(split.size)
    return total


def _refine_contacts(scene, mesh, caster_all, levels, offset, rng, element_size, directions=8,
                     warnings=None):
    """Split leaf elements along contact lines, ``levels`` times; returns how many were split.

    A leaf is split when one of ``directions`` rays from its centre along its surface, lifted 4
    offsets off it, meets a surface within its size (longest edge) and one of the two objects is
    smaller than 3 element sizes (a 5 cm cube on a floor: its faces and the floor round it; not a
    room's own corners). Its children are tested again at their own size on the next level, so
    the refinement narrows towards the line. A buried leaf is split only if it is larger than the
    object over its centre: most of it lies outside (at HIGH on the proximity case a 19 cm floor
    element west of a 5 cm cube had its centre under it and was buried whole, and the cube's
    foot read 5x Cycles); the caller buries the children again. At most a tenth of the leaves
    (or 1000) are split in all (``estimate`` counts that); the level that would pass it is not
    made (a warning says so).
    """
    total = 0
    if int(levels) <= 0:
        return 0
    # Each object's size (its bounding box diagonal), and what counts as small: 3 element sizes.
    oid = scene.object_id[scene.valid]
    pts = scene.corners[scene.valid]
    n_obj = int(scene.object_id.max()) + 1
    lo = np.full((n_obj, 3), np.inf)
    hi = np.full((n_obj, 3), -np.inf)
    np.minimum.at(lo, oid, pts.min(axis=1))
    np.maximum.at(hi, oid, pts.max(axis=1))
    obj_size = np.where(np.isfinite(lo[:, 0]), np.linalg.norm(hi - lo, axis=1), np.inf)
    small_object = 3.0 * element_size
    budget = max(int(_CONTACT_FRACTION * len(mesh.leaves)), _CONTACT_MIN)
    for _ in range(int(levels)):
        leaves = mesh.leaves
        if leaves.size == 0:
            break
        el = mesh.elements
        size = meshm.longest_edge(el.vertices[leaves])
        own = obj_size[scene.object_id[el.tri[leaves]]]
        live = mesh.element_live[leaves]

        def accept(rows, tri, dist):
            # Within the leaf's size, and one of the two objects small against the elements (a
            # room's own corners are resolved by its elements and the lightmap's corner gather);
            # a buried leaf only if it is larger than the object over its centre: then most of
            # it lies outside (a 19 cm floor element under a 5 cm cube).
            other = obj_size[scene.object_id[tri]]
            small = np.minimum(own[rows], other) < small_object
            return (dist < size[rows]) & small & (live[rows] | (size[rows] > other))

        # A random turn per leaf, so the rays spread evenly round the centre.
        turn = rng.random(len(leaves)) * 2 * np.pi / directions
        hit = ffm.along_surface(caster_all, el.centroid[leaves], el.normal[leaves], offset, accept, directions,
                                turn)
        if not hit.any():
            break
        if total + int(hit.sum()) > budget:
            if warnings is not None:
                warnings.append(f"contact refinement stopped at its bound ({total} of {len(mesh.leaves)} elements "
                                f"split; a scene of many small objects: lower contact_levels or the element size)")
            break
        meshm.split_elements(scene, mesh, leaves[hit])
        total += int(hit.sum())
    return total


def _occlusion_possible(scene, max_triangles=200):
    """(2T, 2T) bool over side ids (2 t + back), or None meaning "always cast visibility rays".

    A pair of sides (a, b) needs visibility rays only if some shadow-casting triangle has a point
    strictly in front of both a's and b's planes (on their lit sides) inside the pair's bounds.
    Checked exactly per edge for scenes up to ``max_triangles`` valid triangles.
    """
    tri = np.flatnonzero(scene.valid)
    if len(tri) > max_triangles:
        return None
    C = scene.corners[tri]                                   # (n, 3, 3)
    nrm = scene.normals[tri]
    n = len(tri)
    eps = 1e-6 * scene.diagonal
    occ = np.flatnonzero(scene.casts_shadows[tri])
    lo, hi = C.min(axis=1), C.max(axis=1)
    out = np.ones((2 * scene.T, 2 * scene.T), bool)
    # Signed heights of every occluder corner over every side's plane: (2n, m, 3).
    planes_n = np.concatenate([nrm, -nrm])
    planes_p = np.concatenate([C[:, 0], C[:, 0]])
    hgt = np.einsum("sd,mkd->smk", planes_n, C[occ]) - np.einsum("sd,sd->s", planes_n, planes_p)[:, None, None]
    sid = np.concatenate([2 * tri, 2 * tri + 1])
    src_tri = np.concatenate([np.arange(n), np.arange(n)])
    for a in range(2 * n):
        ha = hgt[a]                                          # (m, 3)
        hb = hgt                                             # (2n, m, 3)
        # Edge intervals where height > eps, for a and for every b, on each occluder edge.
        P_a, Q_a = ha, np.roll(ha, -1, axis=1)
        P_b, Q_b = hb, np.roll(hb, -1, axis=2)

        def interval(P, Q):
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (eps - P) / (Q - P)
            lo_ = np.where(P > eps, 0.0, np.where(Q > eps, t, 2.0))
            hi_ = np.where(Q > eps, 1.0, np.where(P > eps, t, -1.0))
            return lo_, hi_

        la, ua = interval(P_a, Q_a)
        lb, ub = interval(P_b, Q_b)
        overlap = (np.maximum(la[None], lb) < np.minimum(ua[None], ub)).any(axis=2)   # (2n, m)
        # Bounds of the pair: the occluder must overlap them, and be neither triangle itself.
        box_lo = np.minimum(lo[src_tri[a]], lo[src_tri])
        box_hi = np.maximum(hi[src_tri[a]], hi[src_tri])
        inbox = np.all((lo[occ][None] < box_hi[:, None] - eps) & (hi[occ][None] > box_lo[:, None] + eps), axis=2)
        self_ = (occ[None, :] == src_tri[a]) | (occ[None, :] == src_tri[:, None])
        out[sid[a], sid] = (overlap & inbox & ~self_).any(axis=1)
    return out


class _FormFactors:
    """F (E_total, P) float32, columns computed on demand, rows added when elements split."""

    def __init__(self, scene, mesh, settings, caster, caster_all, rng, occl, progress, in_gap=None, lit_gap=None):
        self.scene, self.mesh, self.s = scene, mesh, settings
        self.caster, self.caster_all, self.rng, self.occl, self.progress = caster, caster_all, rng, occl, progress
        self.F = np.zeros((len(mesh.elements), len(mesh.patches)), np.float32)
        self.done = np.zeros(len(mesh.patches), bool)
        self.offset = 2e-5 * scene.diagonal
        self.rays = 0
        self.pairs_total = 0
        self.pairs_skipped = 0
        self.gain = None
        self.closed = np.zeros(len(mesh.patches), bool)
        self.seconds = 0.0
        self.closure = np.zeros(len(mesh.patches))
        self._gain_leaves = -1
        self._gained = np.zeros(len(mesh.patches), bool)
        em = _emits(scene)[mesh.patches.tri]
        self._emitting = em
        # Emitters, and patches inside a gap (seen from the room only through a slit, and as bright
        # as a light), take emitter_rays and the exact kernel: one far ray through a 1 cm slit
        # would make the light they pass on all or nothing.
        self._gap = np.zeros(len(em), bool) if in_gap is None else np.asarray(in_gap, bool)
        self._exact = em | self._gap
        # Receivers close to these take k-point integrals: emitters, and the pieces inside the
        # outline of an emitter in front (the ceiling over a light, the light's back).
        self._integrate = em | (np.zeros(len(em), bool) if lit_gap is None else np.asarray(lit_gap, bool))
        self.samples = np.where(self._exact, settings.emitter_rays, settings.rays_per_ff)

    def _side_id(self, cells):
        return 2 * cells.tri + (cells.side < 0)

    def _block(self, rows, cols):
        """Fill F[rows][:, cols] by the receiver-sampled kernel, in blocks of bounded size."""
        t0 = time.perf_counter()
        self._fill(rows, cols)
        self.seconds += time.perf_counter() - t0

    def _fill(self, rows, cols):
        for emitting in (True, False):
            cs_all = cols[self._emitting[cols] == emitting]
            # Every column at the element centres; emitters' columns then integrated over the
            # elements close to them (within 3 sums of radii), where direct light varies fastest.
            for S in np.unique(self.samples[cs_all]):
                cs = cs_all[self.samples[cs_all] == S]
                per = max(1, 2_000_000 // max(len(rows), 1))
                for lo in range(0, len(cs), per):
                    self._fill_block(rows, cs[lo:lo + per], int(S), 1)
            # Emitters and patches inside a lit gap: their near receivers are large against the
            # distance (a light 1 cm under a ceiling), so the centre alone is a poor quadrature.
            # A gap patch's receivers outside the gap see it through the slit only: centres do.
            k = max(1, int(self.s.direct_points))
            ex = cs_all[self._integrate[cs_all]]
            if k > 1 and ex.size:
                in_gap_rows = rows[self._gap[self.mesh.element_patch[rows]]]
                self._integrate_near(rows if emitting else in_gap_rows, ex, k)

    def _integrate_near(self, rows, cols, k):
        """Replace F[rows][:, cols] by k-point element integrals where element and patch are close."""
        el, pa = self.mesh.elements, self.mesh.patches
        r_e = np.linalg.norm(el.vertices[rows] - el.centroid[rows][:, None], axis=2).max(axis=1)
        r_p = np.linalg.norm(pa.vertices[cols] - pa.centroid[cols][:, None], axis=2).max(axis=1)
        d2 = np.sum((el.centroid[rows][:, None, :] - pa.centroid[cols][None, :, :]) ** 2, axis=2)
        near = d2 < (3.0 * (r_e[:, None] + r_p[None, :])) ** 2
        sub = np.flatnonzero(near.any(axis=1))
        for S in np.unique(self.samples[cols]):
            cs = np.flatnonzero(self.samples[cols] == S)
            rs = sub[near[np.ix_(sub, cs)].any(axis=1)]
            per = max(1, 2_000_000 // max(len(cs) * k, 1))
            for lo in range(0, len(rs), per):
                r = rs[lo:lo + per]
                old = self.F[np.ix_(rows[r], cols[cs])].copy()
                self._fill_block(rows[r], cols[cs], int(S), k)
                keep = ~near[np.ix_(r, cs)]
                block = self.F[np.ix_(rows[r], cols[cs])]
                block[keep] = old[keep]
                self.F[np.ix_(rows[r], cols[cs])] = block

    def _fill_block(self, rows, c, S, k):
        """F[rows][:, c]: the mean over k stratified points per element (the centre when k = 1)
        of the point-to-patch form factors, S visibility rays per pair in all (at least one per point)."""
        el, pa = self.mesh.elements, self.mesh.patches
        self.progress.check()
        check = None if self.occl is None else self.occl[self._side_id(el)[rows]][:, self._side_id(pa)[c]]
        self.pairs_total += len(rows) * len(c)
        if check is not None:
            self.pairs_skipped += int(check.size - np.count_nonzero(check))
        if k == 1:
            x, nx, ids = el.centroid[rows], el.normal[rows], rows
        else:
            uv = ffm.stratified_uv(k, len(rows), None, keys=rows.astype(np.uint64) + np.uint64(self.s.seed << 32))
            x = meshm.bary_to_points(el.vertices[rows], uv).reshape(-1, 3)
            nx = np.repeat(el.normal[rows], k, axis=0)
            ids = (rows[:, None] * k + np.arange(k)[None, :]).ravel() + (1 << 40)
            check = None if check is None else np.repeat(check, k, axis=0)
            S = max(1, -(-S // k))
        far = dict(far_ratio=self.s.far_ratio, far_rays=self.s.far_rays) if not self._exact[c].any() else {}
        F, rays = ffm.form_factor_block(x, nx, pa.vertices[c], pa.normal[c], S, check, self.caster, self.offset,
                                        self.rng, self.s.threads, row_ids=ids, col_ids=c, seed=self.s.seed, **far)
        if k > 1:
            F = F.reshape(len(rows), k, len(c)).mean(axis=1)
        self.rays += rays
        self.F[rows[:, None], c[None, :]] = F.astype(np.float32)

    def columns(self, cols):
        """Make sure columns ``cols`` are computed for every leaf element (and their gains)."""
        cols = np.asarray(cols)[~self.done[cols]]
        if cols.size:
            self._block(self.mesh.leaves, cols)
            self.done[cols] = True
            self._probe_closed(cols)
            self._normalise(cols)
            self._gain_columns(cols)

    def _probe_closed(self, cols, n_probe=128):
        """Mark enclosed patches (no probe ray escapes or meets a surface without elements)."""
        if not self.s.conserve_energy:
            return
        pa, mesh = self.mesh.patches, self.mesh
        # Probe points on the live part of each patch: random points in randomly chosen live leaves.
        leaves = mesh.leaves
        leaves = leaves[mesh.element_live[leaves]]
        order = np.argsort(mesh.element_patch[leaves], kind="stable")
        leaves = leaves[order]
        owner = mesh.element_patch[leaves]
        start = np.searchsorted(owner, cols)
        count = np.searchsorted(owner, cols, side="right") - start
        has = count > 0
        cols, start, count = cols[has], start[has], count[has]
        if cols.size == 0:
            return
        # Random numbers keyed by (seed, patch, probe), so a patch's verdict does not depend on
        # which batch computed it.
        reps = np.repeat(cols, n_probe)
        key = ((np.uint64(self.s.seed) * np.uint64(7_368_787) + reps.astype(np.uint64)) * np.uint64(1024)
               + np.tile(np.arange(n_probe, dtype=np.uint64), len(cols))) * np.uint64(8)
        r = [ffm.hash_uniform(key + np.uint64(k)) for k in range(5)]
        pick = leaves[np.repeat(start, n_probe) + np.minimum((r[0] * np.repeat(count, n_probe)).astype(np.int64),
                                                           np.repeat(count, n_probe) - 1)]
        uv = ffm.square_to_triangle(np.stack([r[1], r[2]], 1))[:, None, :]
        pts = meshm.bary_to_points(mesh.elements.vertices[pick], uv)[:, 0]
        frame = ffm.fixed_frames(pa.normal[reps])
        local = np.stack([np.sqrt(r[3]) * np.cos(2 * np.pi * r[4]), np.sqrt(r[3]) * np.sin(2 * np.pi * r[4]),
                          np.sqrt(1 - r[3])], 1)
        dirs = np.einsum("rk,rkd->rd", local, frame)
        hit, _, _, _, back = self.caster_all.intersect(pts + self.offset * pa.normal[reps], dirs, barycentrics=True)
        # Rays that meet the inside of a closed volume started from a buried spot: they do not
        # count. Any ray that escapes, or meets a side without elements from outside, opens it.
        side = mesh.side_lookup[2 * np.maximum(hit, 0) + back]
        lost = (hit < 0) | ((side < 0) & ~back)
        self.closed[cols] = ~lost.reshape(len(cols), n_probe).any(axis=1)

    def _normalise(self, cols):
        """Scale the columns of enclosed patches so all their power lands (sum_e A_e F_ep = A_p).

        The exact per-pair formula leaves quadrature error where receivers are large against
        their distance; in a closed room that error would be amplified by 1 / (1 - rho). Only the
        near-field entries are rescaled; open patches keep their computed columns, and so do
        patches inside a gap (a light 1 cm under a ceiling): their near receivers are integrated
        over points instead, and scaling them up put the missing power back into the gap, whose
        light then escaped into the room 3-5 % too bright (Cornell box walls against Cycles).
        """
        cols = cols[self.closed[cols]]
        if cols.size == 0:
            return
        leaves = self.mesh.leaves
        Fl = self.F[np.ix_(leaves, cols)].astype(np.float64)
        w = self.mesh.weight(leaves)
        area = self.mesh.patches.area[cols]
        # The missing (or extra) power is a near-field quadrature error: put it on the receivers
        # that see the patch at close range (F_ep > 0.05), not on the far walls.
        near = Fl > 0.05
        near_part = (w @ (Fl * near)) / area
        far_part = (w @ (Fl * ~near)) / area
        s_near = np.where(near_part > 0, (1.0 - far_part) / np.maximum(near_part, 1e-300), 1.0)
        ok = (near_part > 0) & (s_near > 0)
        Fl = np.where(near & ok[None, :], Fl * s_near[None, :], Fl)
        # No receiver close by (all far, or too coarse to see it close): scale the whole column.
        closure = (w @ Fl) / area
        whole = ~ok & (closure > 0)
        Fl[:, whole] /= closure[whole]
        self.F[leaves[:, None], cols[None, :]] = Fl.astype(np.float32)

    def refresh_gain(self, leaves):
        """Recompute the patch-level gains of every computed column for the current leaves."""
        P = len(self.mesh.patches)
        if self.gain is None or self.gain.shape[1] != P or self._gain_leaves != len(leaves):
            self.gain = np.zeros((P, P, 3), np.float32)
            self.closure = np.zeros(P)
            self._gained = np.zeros(P, bool)
        self._gain_leaves = len(leaves)
        # Same leaves: only the columns computed since the last refresh need their gains.
        self._gain_columns(np.flatnonzero(self.done & ~self._gained))

    def _gain_columns(self, cols):
        """gain[p, q, c] = sum over q's elements e of (A_e / A_q) rho_e,c F_ep (stored by shooter p,
        so a shot reads one contiguous (P, 3) block); closure[p] =
        sum_e A_e F_ep / A_p, the fraction of p's power that lands on elements."""
        if cols.size == 0:
            return
        mesh, leaves = self.mesh, self.mesh.leaves
        P = len(mesh.patches)
        patch_of = mesh.element_patch[leaves]
        Fl = self.F[np.ix_(leaves, cols)].astype(np.float64)
        area = mesh.weight(leaves)
        rho = self.scene.reflectance[mesh.elements.tri[leaves]]
        w = area / mesh.patches.area[patch_of]
        # Per-patch sums of element rows: rows sorted by patch, then one reduceat per channel.
        order = np.argsort(patch_of, kind="stable")
        sorted_patch = patch_of[order]
        starts = np.flatnonzero(np.r_[True, sorted_patch[1:] != sorted_patch[:-1]])
        Fs = Fl[order]
        for c in range(3):
            g = np.zeros((P, len(cols)))
            g[sorted_patch[starts]] = np.add.reduceat((w * rho[:, c])[order, None] * Fs, starts, axis=0)
            self.gain[cols, :, c] = g.T
        self.closure[cols] = (area @ Fl) / mesh.patches.area[cols]
        self._gained[cols] = True

    def all_columns(self, report=None):
        todo = np.flatnonzero(~self.done)
        step = max(1, len(todo) // 20)
        for i in range(0, len(todo), step):
            self.columns(todo[i:i + step])
            if report:
                report(min(1.0, (i + step) / max(len(todo), 1)))

    def add_rows(self, new):
        """Grow F for new elements ``new`` and fill them for the columns already computed."""
        grow = len(self.mesh.elements) - self.F.shape[0]
        if grow > 0:
            self.F = np.concatenate([self.F, np.zeros((grow, self.F.shape[1]), np.float32)])
        cols = np.flatnonzero(self.done)
        if cols.size:
            self._block(np.asarray(new), cols)
            self._normalise(cols)

    def hemicube(self, report=None):
        """Fill all of F by hemicube rays from every leaf element (Cohen & Greenberg 1985)."""
        t0 = time.perf_counter()
        self._hemicube(report)
        self.seconds += time.perf_counter() - t0

    def _hemicube(self, report):
        mesh, el = self.mesh, self.mesh.elements
        dirs, w = ffm.hemicube_directions(self.s.hemicube_resolution)
        leaves = mesh.leaves
        per = max(1, 2_000_000 // len(dirs))
        P = len(mesh.patches)
        for lo in range(0, len(leaves), per):
            self.progress.check()
            rows = leaves[lo:lo + per]
            frames = ffm.random_frames(el.normal[rows], self.rng)
            world = np.einsum("ck,rkd->rcd", dirs, frames).reshape(-1, 3)
            org = np.repeat(el.centroid[rows] + self.offset * el.normal[rows], len(dirs), axis=0)
            hit, _, u, v, back = self.caster_all.intersect(org, world, barycentrics=True)
            self.rays += len(hit)
            wr = np.tile(w, len(rows))
            rr = np.repeat(np.arange(len(rows)), len(dirs))
            ok = hit >= 0
            key = np.full(len(hit), -1)
            side_idx = mesh.side_lookup[2 * hit[ok] + back[ok]]
            good = side_idx >= 0
            sel = np.flatnonzero(ok)[good]
            if sel.size:
                _, patch, _ = meshm.locate(mesh, side_idx[good], u[sel], v[sel])
                key[sel] = patch
            m = key >= 0
            block = np.zeros((len(rows), P))
            np.add.at(block, (rr[m], key[m]), wr[m])
            self.F[rows] = block.astype(np.float32)
            if report:
                report(min(1.0, (lo + per) / len(leaves)))
        self.done[:] = True


def solve(scene: Scene, settings: Settings | None = None, progress=None, cancel=None, observer=None) -> "Solution":
    """Solve the radiosity of ``scene``; see the module docstring and ``Settings``.

    progress : callable(fraction in [0, 1], message) or None. cancel : callable() -> bool or None;
    when it returns True the solve raises ``Cancelled`` at the next check. observer :
    callable(seconds since the solve began, element_triangle (E,), element_area (E,), H (E, 3)
    as it would be displayed now) or None, called as the solution improves (for benchmarks of
    progressive refinement). Raises ``InputError`` when the scene has no light or the estimate
    exceeds ``settings.memory_budget``.
    """
    if not isinstance(scene, Scene):
        raise InputError(f"scene: expected core.Scene, got {type(scene).__name__}")
    s = (settings or Settings()).validated(scene)
    pg = _Progress(progress, cancel)
    t_start = time.perf_counter()
    stats = Stats(method=s.method, n_degenerate=scene.n_degenerate)
    if scene.n_degenerate:
        stats.warnings.append(f"{scene.n_degenerate} degenerate (zero-area) triangles were skipped")
    if not scene.has_light:
        raise InputError("no light in the scene: no emissive triangle, light or sky with non-zero strength")
    est = estimate(scene, s)
    if est["bytes"] > s.memory_budget and s.method == "hierarchical":
        raise InputError(
            f"the hierarchical solve would need about {est['bytes'] / 2**30:.1f} GiB (about {est['nodes']:,} "
            f"nodes and {est['links']:,} links) but the budget is {s.memory_budget / 2**30:.1f} GiB: raise "
            f"memory_budget or link_tolerance (now {s.link_tolerance:g})")
    if est["bytes"] > s.memory_budget:
        raise InputError(
            f"the solve would need about {est['bytes'] / 2**30:.1f} GiB ({est['elements']} elements x "
            f"{est['patches']} patches) but the budget is {s.memory_budget / 2**30:.1f} GiB: raise the "
            f"element size (now {s.element_size:.3g} m) or the patch size (now {s.patch_size:.3g} m)")
    rng = np.random.default_rng(s.seed)
    input_scene, cmap = scene, None
    if s.merge_coplanar and scene.T <= _MERGE_MAX_TRIANGLES:
        pg.report(0.0, "merging coplanar triangles")
        merged, cmap = merge_coplanar(scene)
        if merged.T < scene.T:
            scene = merged
        else:
            cmap = None
    pg.report(0.0, "building ray-tracing scenes")

    # Ray scenes: occluders (shadow casters) and everything that can be seen (for probes, hemicube).
    seen_mask = scene.valid & (scene.casts_shadows | scene.receives_light | _emits(scene))
    seen_tris = np.flatnonzero(seen_mask)
    lo, hi = scene.bounds
    centre, scale = 0.5 * (lo + hi), max(scene.diagonal, 1e-30)
    occ_tris = np.flatnonzero(scene.valid & scene.casts_shadows)
    caster = RayCaster(scene.corners[occ_tris], occ_tris, centre, scale, s.threads,
                       transparency=scene.textures, seed=s.seed)   # cut-outs and glass pass rays
    caster_all = RayCaster(scene.corners[seen_tris], seen_tris, centre, scale, s.threads)

    # Mesh: active sides (back sides only where light can reach them), patches and elements.
    # The mesh's probes draw from their own fixed stream: the same scene gets the same mesh
    # whatever the seed, so solutions with different seeds compare element by element.
    mesh_rng = np.random.default_rng(0x5EED)
    tris, signs, skipped, probe_rays = _active_sides(scene, caster_all, caster, mesh_rng)
    stats.n_back_sides_skipped = skipped
    if s.method == "hierarchical":
        return _solve_hierarchical(input_scene, scene, cmap, s, tris, signs, caster, caster_all, rng, pg, stats)
    # Gaps (a light 1 cm under a ceiling): cut the sides behind them along the outline of what
    # lies in front, or, where that outline is too intricate, give their tiles fine patches.
    _, tile_side, tile_uv = meshm.tile_grid(scene, tris, s.patch_size)
    gap, pairs = _probe_gaps(scene, caster_all, s, tris, signs, tile_side, tile_uv, mesh_rng)
    cuts, inside, gap_heights = _gap_cuts(scene, s, tris, signs, pairs) if s.gap_cuts else ({}, {}, {})
    fine = (gap | np.isin(tile_side, pairs[:, 0])) if not s.gap_cuts else gap
    mesh = meshm.build_two_level(scene, tris, signs, s.element_size, s.patch_size, fine=fine, cuts=cuts)
    in_gap = _gap_patches(scene, caster_all, s, mesh, np.union1d(tile_side[gap], pairs[:, 0]), mesh_rng)
    # Every piece inside a cut outline is in the gap, its rim bands too (their probes near the
    # slit see out of it, so the probe test alone would miss them).
    lit_gap = np.zeros(len(in_gap), bool)
    for side, flags in inside.items():
        for t in mesh.tile_start[side] + np.flatnonzero(flags):
            p0 = mesh.tile_patch_start[t]
            lit_gap[p0:p0 + int(mesh.tile_q[t]) ** 2] = True
    in_gap |= lit_gap
    mesh.patch_gap = in_gap
    stats.n_buried = meshm.bury(mesh, caster_all, mesh_rng, 2e-5 * scene.diagonal, scene=scene)
    stats.n_gap_split = _refine_gaps(scene, mesh, lit_gap, gap_heights, s.gap_elements, warnings=stats.warnings)
    n_before = len(mesh.elements)
    stats.n_contact_split = _refine_contacts(scene, mesh, caster_all, s.contact_levels, 2e-5 * scene.diagonal,
                                             mesh_rng, s.element_size, warnings=stats.warnings)
    # The children of split elements are buried or not on their own (a buried parent's may
    # reach out from under the box).
    new_leaves = mesh.leaves[mesh.leaves >= n_before]
    if new_leaves.size:
        meshm.bury(mesh, caster_all, mesh_rng, 2e-5 * scene.diagonal, leaves=new_leaves, scene=scene)
        stats.n_buried = int(np.count_nonzero(~mesh.element_live[mesh.leaves]))

    pg.stage("meshing")
    pg.report(0.05, f"{len(mesh.elements)} elements, {len(mesh.patches)} patches")

    occl = _occlusion_possible(scene)
    ffs = _FormFactors(scene, mesh, s, caster, caster_all, rng, occl, pg, in_gap, lit_gap)
    pg.ff_clock = lambda: ffs.seconds
    patches = mesh.patches
    el = mesh.elements
    P = len(patches)
    E_p = scene.side_emission(patches.tri, patches.side)
    emitted = float(np.pi * np.sum(E_p.sum(axis=1) * patches.area))

    def lights_at(idx):
        """H (len(idx), 3) of the singular lights and the sky, averaged over each element."""
        k = max(1, int(s.direct_points))
        if k == 1 or not scene.lights:
            return direct_from_lights(scene, caster, el.centroid[idx], el.normal[idx], ffs.offset, rng,
                                      s.light_samples, s.sky_samples)
        uv = ffm.stratified_uv(k, len(idx), rng)
        pts = meshm.bary_to_points(mesh.elements.vertices[idx], uv).reshape(-1, 3)
        Hk = direct_from_lights(scene, caster, pts, np.repeat(mesh.elements.normal[idx], k, axis=0), ffs.offset,
                                rng, max(1, -(-s.light_samples // k)), max(1, -(-s.sky_samples // k)))
        return Hk.reshape(len(idx), k, 3).mean(axis=1)

    # First bounce of the singular lights and the sky at every element centre.
    H_lights = np.zeros((len(el), 3))
    leaves = mesh.leaves
    H_lights[leaves] = lights_at(leaves)
    pg.stage("direct lights")

    def aggregate(values, idx):
        """Area-weighted patch means (P, 3) of per-element ``values`` (len(idx), 3) over ``idx``."""
        out = np.zeros((P, 3))
        w = mesh.weight(idx) / patches.area[mesh.element_patch[idx]]
        for c in range(3):
            out[:, c] = np.bincount(mesh.element_patch[idx], w * values[:, c], minlength=P)
        return out

    refl_e = lambda idx: scene.reflectance[mesh.elements.tri[idx]]  # noqa: E731
    light_power = float(np.pi * np.sum(aggregate(refl_e(leaves) * H_lights[leaves], leaves).sum(axis=1)
                                       * patches.area)) if scene.lights or scene.sky else 0.0
    total_power = emitted + light_power
    stats.emitted_power = total_power
    shot = np.zeros((P, 3))                 # radiance shot so far from each patch
    H = H_lights.copy()                     # incoming at elements
    t0 = time.perf_counter()
    levels_done = 0
    while True:
        leaves = mesh.leaves
        pg.report(0.1, f"solving ({s.method})")
        if s.form_factors == "hemicube" and not ffs.done.all():
            ffs.hemicube(lambda f: pg.report(0.1 + 0.5 * f, "hemicube form factors"))
        pg.stage("refinement" if levels_done else "meshing")
        watch = None
        if observer is not None:
            def watch(shot_now, H_now):
                lv = mesh.leaves
                Hd = _display_H(s, mesh, ffs, H_now, shot_now, E_p, aggregate, refl_e, lv)
                tri_lv = mesh.elements.tri[lv] if cmap is None else cmap.rep[mesh.elements.tri[lv]]
                observer(time.perf_counter() - t_start, tri_lv, mesh.elements.area[lv], Hd)
        _run_method(s, mesh, ffs, E_p, shot, H, H_lights, leaves, aggregate, refl_e, total_power, stats, pg, t0,
                    watch)
        pg.stage("solve")
        if s.near_detail > 0 and not s.adaptive:
            # Near pairs see the patch's elements, not its mean: add the difference as a source
            # term and let the solver carry its consequences on (twice: the source depends on B).
            detail = _NearDetail(s, mesh, ffs, leaves)
            delta = np.zeros_like(H)
            for _ in range(int(s.near_detail)):
                # Reflected radiance only: an emitter's emission is uniform over its patch and
                # cancels in B~ - B_p; leaving it out makes that exact.
                B_e = refl_e(leaves) * H[leaves]
                new = np.zeros_like(H)
                new[leaves] = detail.correction(B_e, aggregate(B_e, leaves))
                base = H - delta
                new = np.maximum(new, -base)          # the correction never makes light negative
                H[:] = base + new
                delta = new
                # Each round gets the full shot budget again (it starts from a converged state).
                s_round = replace(s, max_iterations=stats.iterations + s.max_iterations)
                stats.converged = False
                _run_method(s_round, mesh, ffs, E_p, shot, H, H_lights + delta, leaves, aggregate, refl_e,
                            total_power, stats, pg, t0, watch)
                # Negative unshot light (the correction took some away) can be shot below zero.
                np.maximum(H, 0.0, out=H)
            stats.near_pairs = detail.pairs
            pg.stage("near detail")
        # Adaptive refinement: split leaves whose corners disagree with them, within the level bound.
        if not s.adaptive or levels_done >= s.max_levels:
            break
        leaves = mesh.leaves
        value = _display_H(s, mesh, ffs, H, shot, E_p, aggregate, refl_e, leaves)
        weld = weld_corners(scene, mesh.elements, leaves)
        corners = corner_values(weld, value)
        lum_e = value @ LUMA
        lum_c = corners @ LUMA
        floor = 1e-3 * max(float(np.average(lum_e, weights=mesh.elements.area[leaves])), 1e-30)
        contrast = np.abs(lum_c - lum_e[:, None]).max(axis=1) / np.maximum(lum_e, floor)
        split = leaves[(contrast > s.contrast_threshold) & (mesh.element_level[leaves] < s.max_levels)]
        if split.size == 0:
            break
        if len(mesh.elements) + 4 * split.size > 4 * est["elements"] + 1000:
            stats.warnings.append("adaptive refinement stopped at its element bound")
            break
        new = meshm.split_elements(scene, mesh, split)
        el = mesh.elements
        H = np.concatenate([H, np.zeros((len(new), 3))])
        H_lights = np.concatenate([H_lights, np.zeros((len(new), 3))])
        H_lights[new] = lights_at(new)
        ffs.add_rows(new)
        # New elements gather what has been shot so far; computed columns only (the rest follow).
        H[new] = H_lights[new] + ffs.F[new].astype(np.float64) @ shot
        levels_done += 1
        stats.refinement_levels = levels_done
        pg.stage("refinement")
    pg.stage("solve")
    leaves = mesh.leaves
    H_final = _display_H(s, mesh, ffs, H, shot, E_p, aggregate, refl_e, leaves, reached_only=True)
    stats.n_elements = int(len(leaves))
    stats.n_patches = int(P)
    stats.n_sides = int(len(tris))
    stats.rays_cast = int(caster.rays_cast + caster_all.rays_cast)
    stats.visibility_pairs_skipped = ffs.pairs_skipped / max(ffs.pairs_total, 1)
    stats.seconds = dict(pg.stages)
    # Energy bookkeeping: what came in (emission, first hits of lights) must equal what was
    # absorbed, what escaped the scene and what is still unshot. ``closure`` is the power-weighted
    # fraction of shot power that landed on elements: 1 in a closed room up to form-factor error.
    Hl = H[leaves]
    rho_l = refl_e(leaves)
    A_l = mesh.weight(leaves)
    absorbed = np.pi * float(np.sum(A_l[:, None] * (1 - rho_l) * Hl))
    shot_pw = np.pi * patches.area * shot.sum(axis=1)
    escaped = float(np.sum(shot_pw * (1 - np.where(ffs.done, ffs.closure, 1.0))))
    B_now = E_p + aggregate(rho_l * Hl, leaves)
    unshot_pw = np.pi * float(np.sum(patches.area[:, None] * np.maximum(B_now - shot, 0)))
    # What came in: the emission, and all the lights and sky brought (``total_power`` holds only
    # the part of it reflected, what the solver shoots; the absorbed part is in ``absorbed``).
    came_in = total_power + np.pi * float(np.sum(A_l[:, None] * (1 - rho_l) * H_lights[leaves]))
    stats.energy_balance = (absorbed + escaped + unshot_pw) / max(came_in, 1e-300) - 1.0
    stats.closure = float(np.sum(shot_pw * np.where(ffs.done, ffs.closure, 0.0)) / max(shot_pw.sum(), 1e-300))
    stats.form_factor_rays = int(ffs.rays)
    if not stats.converged:
        stats.warnings.append(f"not converged: residual {stats.residual:.3g} of emitted power after "
                              f"{stats.iterations} iterations (bound {s.max_iterations})")
    pg.report(1.0, "done")
    from .solution import Solution
    stats.n_merged_triangles = 0 if cmap is None else int(np.count_nonzero(cmap.merged))
    return Solution(input_scene, s, mesh, ffs, H_final, H_lights, E_p, shot, stats, mesh_scene=scene, cmap=cmap)


def _solve_hierarchical(input_scene, scene, cmap, s, tris, signs, caster, caster_all, rng, pg, stats):
    """``solve`` by hierarchical radiosity (``core.hierarchy``) on the mesh scene ``scene``."""
    from . import hierarchy
    from .hierarchy.solution import HierarchicalSolution
    pg.stage("meshing")
    offset = 2e-5 * scene.diagonal
    h, links, H_leaf, H_direct, B, leaf_scale = hierarchy.solve(scene, s, tris, signs, caster, caster_all, offset, rng,
                                                                pg, stats)
    stats.n_elements = int(len(H_leaf))
    stats.n_patches = 0
    stats.n_sides = int(len(tris))
    stats.rays_cast = int(caster.rays_cast + caster_all.rays_cast)
    stats.seconds = dict(pg.stages)
    lv = h.leaves()
    stats.emitted_power = np.pi * float(np.sum(h.area[lv][:, None] * scene.side_emission(h.tri[lv], h.side[lv])))
    if not stats.converged:
        stats.warnings.append(f"not converged: residual {stats.residual:.3g} after {stats.iterations} sweeps "
                              f"(bound {s.max_iterations})")
    stats.n_merged_triangles = 0 if cmap is None else int(np.count_nonzero(cmap.merged))
    pg.report(1.0, "done")
    return HierarchicalSolution(input_scene, s, h, links, H_leaf, H_direct, B, stats, caster, caster_all, offset,
                                mesh_scene=scene, cmap=cmap, leaf_scale=leaf_scale)


class _NearDetail:
    """The near-field correction of two-level radiosity: a receiver j close to patch p (within
    ``far_ratio`` of its radius, or with p crossing j's horizon) gets F_jp B~_jp instead of
    F_jp B_p, B~_jp the mean of p's element radiances weighted by w_je = A_e cos_j cos_e /
    (pi r^2 + A_e) r^-2 (each element's unoccluded share of p's light at j, the disk formula;
    F_jp keeps the patch's visibility). Far away the weights are uniform and B~ = B_p; close by
    the near elements dominate: the foot of a wall sees the dark edge of the floor beside it,
    not the floor patch's bright mean. The weights depend on geometry only and are kept.

    Emitters take part too, with what they reflect (the caller passes reflected radiance: the
    emission is uniform and would only cancel): the back of a light 1 cm under a ceiling reflects
    more than it emits, brightest in the middle of the gap; leaving emitters out put the ceiling
    there 3 % low.
    """

    def __init__(self, s, mesh, ffs, leaves):
        el, pa = mesh.elements, mesh.patches
        order, starts = mesh.members(leaves)
        x, nx = el.centroid[leaves], el.normal[leaves]
        A = mesh.weight(leaves)
        F = ffs.F if len(leaves) == ffs.F.shape[0] else ffs.F[leaves]
        use = np.flatnonzero(ffs.done)
        near = ffm.near_pairs(x, nx, pa.vertices[use], pa.centroid[use], s.far_ratio) & (F[:, use] > 0)
        self.blocks = []
        self.pairs = 0
        for j, p in enumerate(use):
            mem = order[starts[p]:starts[p + 1]]                 # leaf positions of p's elements
            if mem.size < 2:
                continue
            rows = np.flatnonzero(near[:, j])
            if rows.size == 0:
                continue
            w = ffm.element_weights(x[rows], nx[rows], x[mem], nx[mem], A[mem])
            ok = w.sum(axis=1) > 0
            if not ok.any():
                continue
            rows, w = rows[ok], w[ok].astype(np.float32)
            f = F[rows, p].astype(np.float64)
            self.blocks.append((p, rows, mem, w, f, A[rows] * f / max(float(np.sum(A[rows] * f)), 1e-300)))
            self.pairs += rows.size

    def correction(self, B_e, B_p):
        """(E_leaf, 3): sum over near pairs of F_jp (B~_jp - B_p), from element radiances B_e
        (E_leaf, 3) and patch means B_p (P, 3); per patch the power it moves sums to zero over its
        near receivers (the patch still sends A_p B_p in all, so a closed room stays a furnace)."""
        out = np.zeros_like(B_e)
        for p, rows, mem, w, f, share in self.blocks:
            dev = w @ B_e[mem] - B_p[p][None, :]
            out[rows] += f[:, None] * (dev - share @ dev)
        return out


def _display_H(s, mesh, ffs, H, shot, E_p, aggregate, refl_e, leaves, reached_only=False):
    """H at leaves (E_leaf, 3) as displayed: with the ambient term of what is still unshot.

    Cohen et al.'s (1988) ambient term, scaled by the fraction of shot power that landed on
    elements (``closure``), so an open scene does not get the closed-room estimate. Progressive
    displays add it everywhere (light has not reached most elements yet: that is what it
    estimates); the final result (``reached_only``) only where light has arrived, so a sealed
    room beside lit ground stays black.
    """
    out = H[leaves].copy()
    if s.ambient and s.method == "shooting":
        B = E_p + aggregate(refl_e(leaves) * H[leaves], leaves)
        unshot = B - shot          # signed: overshooting leaves negative unshot radiance
        A = mesh.patches.area
        rho = np.average(refl_e(leaves), axis=0, weights=mesh.weight(leaves) + 1e-300)
        done = ffs.done
        closure = float(np.average(ffs.closure[done], weights=A[done])) if done.any() else 1.0
        ambient = closure * (unshot * A[:, None]).sum(axis=0) / A.sum() / np.maximum(1.0 - closure * rho, 1e-3)
        # Only where light has already arrived: a sealed room beside lit surfaces stays black.
        reached = H[leaves].max(axis=1) > 0 if reached_only else np.ones(len(leaves), bool)
        out[reached] += ambient
        np.maximum(out, 0.0, out=out)     # negative unshot light (overshooting) never shows as negative
    return out


def _run_method(s, mesh, ffs, E_p, shot, H, H_lights, leaves, aggregate, refl_e, total_power, stats, pg, t0,
                watch=None):
    """Run the chosen solver from the current state; updates ``shot`` and ``H`` in place.

    State: ``shot`` (P, 3) radiance shot so far from each patch (for the gathering methods, the
    patch solution itself); H at leaves = H_lights + F shot. B = E_p + Agg(rho H) is each patch's
    current radiance and B - shot its unshot radiance.
    """
    P = len(mesh.patches)
    A = mesh.patches.area
    norm = max(total_power, 1e-300)
    tol_power = s.tolerance * norm
    ffs.refresh_gain(leaves)

    def power(x):
        return np.pi * np.abs(x).sum(axis=1) * A

    def update_H():
        Fv = ffs.F if len(leaves) == ffs.F.shape[0] else ffs.F[leaves]    # no copy when unsplit
        H[leaves] = H_lights[leaves] + (Fv @ shot.astype(np.float32)).astype(np.float64)

    if s.method == "shooting":
        # Southwell: shoot the patch with the most unshot power; columns come in batches on demand.
        update_H()
        unshot = E_p + aggregate(refl_e(leaves) * H[leaves], leaves) - shot
        for it in range(s.max_iterations - stats.iterations):
            pw = power(unshot)
            total = float(pw.sum())
            if it % 16 == 0:
                stats.unshot_history.append(total / norm)
                stats.time_history.append(time.perf_counter() - t0)
                pg.report(0.1 + 0.85 * min(1.0, np.log(max(total, tol_power) / norm) / np.log(s.tolerance)),
                          f"shooting: unshot {total / norm:.2e}")
            if total <= tol_power:
                stats.converged = True
                break
            if watch is not None and it % max(1, P // 20) == 0:
                update_H()
                watch(shot, H)
            p = int(np.argmax(pw))
            if not ffs.done[p]:
                # Compute p's column with the 15 next most powerful undone ones (amortised numpy).
                todo = np.flatnonzero(~ffs.done & (np.arange(P) != p))
                ffs.columns(np.r_[p, todo[np.argsort(-pw[todo], kind="stable")[:15]]])
            amount = s.overshoot * unshot[p]
            shot[p] += amount
            unshot[p] -= amount
            unshot += ffs.gain[p] * amount[None, :]
            stats.iterations += 1
        stats.residual = float(power(unshot).sum()) / norm
        update_H()
        if stats.converged or not s.fallback:
            return
        # Shooting stalls in closed rooms of very high albedo: finish with a direct solve (small
        # systems) or Gauss-Seidel from the current state, and say so.
        method = "direct" if P <= 4000 else "gauss_seidel"
        stats.warnings.append(f"shooting reached its bound of {s.max_iterations} shots at residual "
                              f"{stats.residual:.2e}; finished with {method}")
        s = replace(s, method=method, max_iterations=s.max_iterations + max(1000, s.max_iterations))

    # Gathering and direct solves need every column: K = Agg rho F at the patch level.
    ffs.all_columns(lambda f: pg.report(0.1 + 0.5 * f, "form factors"))
    K = np.ascontiguousarray(ffs.gain.transpose(2, 1, 0), dtype=np.float64)   # (3, P, P): K[c, q, p]
    Bp = E_p + aggregate(refl_e(leaves) * H_lights[leaves], leaves)  # emission + first bounce of lights
    X = shot.copy() if shot.any() else Bp.copy()

    def residual(X):
        R = Bp.T + np.einsum("cpq,qc->cp", K, X) - X.T
        return float(power(R.T).sum()) / norm

    if s.method == "direct":
        for c in range(3):
            X[:, c] = np.linalg.solve(np.eye(P) - K[c], Bp[:, c])
        stats.iterations += 1
    else:
        for it in range(s.max_iterations - stats.iterations):
            res = residual(X)
            stats.unshot_history.append(res)
            stats.time_history.append(time.perf_counter() - t0)
            pg.report(0.6 + 0.35 * min(1.0, np.log(max(res, s.tolerance)) / np.log(s.tolerance)),
                      f"{s.method}: residual {res:.2e}")
            if watch is not None:
                shot[:] = X
                update_H()
                watch(shot, H)
            if res <= s.tolerance:
                break
            if s.method == "jacobi":
                X = Bp + np.einsum("cpq,qc->pc", K, X)
            else:
                Kt = np.ascontiguousarray(K.transpose(1, 0, 2))    # (P, 3, P): row q of each channel
                for q in range(P):
                    X[q] = Bp[q] + np.einsum("cq,qc->c", Kt[q], X)
            stats.iterations += 1
    stats.residual = residual(X)
    stats.converged = stats.residual <= s.tolerance
    shot[:] = X
    update_H()
