"""Everything a solve can be asked (``Settings``), what it did (``Stats``), and ``estimate``:
its size before anything large is allocated."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from .. import mesh as meshm
from ..hierarchy import estimate as hier_estimate
from ..scene import InputError, Scene


LUMA = np.array([0.2126, 0.7152, 0.0722])
METHODS = ("auto", "shooting", "gauss_seidel", "jacobi", "direct", "hierarchical")
# method='auto' takes the hierarchical solver where the two-level mesh would hold more element x
# patch pairs than this (or not fit the memory budget), else shooting. Measured on the bench
# (docs/benchmarks.md, docs/scale.md): the computer room (21-53 M pairs) is more
# accurate and as fast two-level; the 2 x 2 office (305 M at PREVIEW) bakes twice as fast
# hierarchically at about the same error against Cycles, and from 4 x 4 the two-level mesh is refused.
AUTO_PAIRS = 150e6
# Coplanar merging traces outlines in Python; beyond this many triangles it is skipped.
_MERGE_MAX_TRIANGLES = 200_000

# Contact refinement splits at most this fraction of the leaves, or this many (``_refine_contacts``);
# gap refinement as many again (``_refine_gaps``). ``estimate`` counts both.
_CONTACT_FRACTION = 0.1
_CONTACT_MIN = 1000
# An object is small against the elements under this many element sizes (its bounding-box
# diagonal): contact refinement splits along its foot, the lightmap gathers its texels' light.
SMALL_OBJECT_ELEMENTS = 3.0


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
    tolerance : stop when unshot (or residual) power, or in the hierarchical solver the light
        still to come, <= tolerance x the emitted-plus-lit power of the surfaces whose light
        lands somewhere (1e-3 typical).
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
                       contact_levels=5, link_tolerance=3e-4),
        "HIGH": dict(element_fraction=1 / 28, rays_per_ff=6, emitter_rays=64, far_rays=4, adaptive=False,
                     contact_levels=5, gap_elements=5.0, link_tolerance=1e-4),
        "PRODUCTION": dict(element_fraction=1 / 40, rays_per_ff=8, emitter_rays=128, far_rays=8, adaptive=False,
                           contact_levels=5, gap_elements=5.0, link_tolerance=1e-4),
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


def estimate(scene: Scene, settings: Settings | None = None, probe: bool = True) -> dict:
    """Element, patch and memory estimate of a solve, before anything large is allocated.

    Returns dict(elements=int, patches=int, bytes=int). Two-level solvers: assuming both sides
    of two-sided triangles and no adaptive splits beyond the first level (an upper bound for
    typical scenes). Hierarchical: also nodes, links and bound (``core.hierarchy.estimate``: a
    sampled run of the solve's first refinement, done once per scene and settings, on the solve's
    own first stage (``core.solve.prepare``: merge, ray scenes, sides, tree), which it keeps for
    the solve of the same scene and settings to take over: a few seconds on large scenes that the
    solve then does not spend; or, bound True, the tree's lower bound where even that is over
    ``memory_budget`` or where ``probe`` is False, without the first stage: instant).
    """
    s = (settings or Settings()).validated(scene)
    tris = np.flatnonzero(scene.valid & (scene.receives_light | (scene.emission.max(axis=1) > 0)))
    sides = 1.0 + scene.two_sided[tris]
    if s.method == "hierarchical":
        return hier_estimate(scene, s, int(np.sum(sides)), probe=probe)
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
