"""What a lightmap bake is asked for and what it may cost: ``LightmapSettings`` (every field with
its range and typical value), the objects it bakes (``baked_objects``), and the texels and bytes it
would use (``estimate_lightmaps``), refused above the memory budget before anything is allocated
(``check_budget``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..scene import InputError, Scene

BAKE_TYPES = ("LIGHT", "COMBINED")

# Bytes the bake holds per texel, for the estimate: the float image and its masks (~24 B), the
# subsamples (position, normal, barycentrics, ids: ~100 B each, supersample^2 of them) and the
# per-sample evaluation temporaries (~150 B each, in chunks but counted in full to be safe).
_BYTES_PER_TEXEL = 24
_BYTES_PER_SAMPLE = 250
# xatlas packs charts with gaps; measured area overhead on mixed scenes is 1.2-1.6x.
_PACKING_OVERHEAD = 1.5


@dataclass
class LightmapSettings:
    """Everything the lightmap bake needs besides the solution (one typed object, no dicts).

    texels_per_meter : texels per metre along a surface, (0, 10000]; typical 16 (preview) to 64.
    max_resolution : largest image side in pixels, 16..16384; typical 2048. A per-object atlas that
        would be larger gets a lower density (with a warning); a shared atlas spills into more images.
    padding : empty texels between charts and around the image border, 1..32; typical 2. The
        dilation fills them, so mip-mapping and bilinear filtering never see an empty texel.
    shared_atlas : pack all objects into as few images as possible (True) or one image per object.
    atlas_groups : sequence of sequences of object ids packed together into shared images (objects
        that share a material must share an image); objects in no group get an image each.
    object_texels_per_meter : {object id: texels per metre} per-object overrides of the density.
    supersample : subsamples per texel side (supersample^2 per texel), 1..8; typical 2.
    footprint : the central fraction of each texel the subsamples cover, (0, 1]; 0.5 (+-1/4 texel)
        is what Cycles' bake does and keeps shadow edges sharp, 1 averages over the whole texel.
    centre_triangle : a texel whose centre lies on a triangle takes its subsamples from that
        triangle only, as Cycles' bake does (its jitter retries until it lands on the centre's
        triangle). Where a light's outline or a wall's foot runs along a triangle edge through a
        texel, the texel then reads the side its centre is on, not a blend of both (the Cornell
        ceiling at 8 texels/m: 94 % -> 20 % error); a texel left with at most one subsample there
        samples that sliver on its own grid. False averages every covered subsample.
    bake_type : 'LIGHT' (H, incoming light only) or 'COMBINED' (emission + reflectance x H).
    final_gather : gather indirect light per sample from the element solution (slower, sharper)
        instead of interpolating it from the elements.
    direct_samples : shadow rays per sample and emitting patch that holds over a tenth of the
        sample's light; the other patches share a pool of 2-16 times as many rays per sample
        (None: core.incoming_at's default); typical 16: with supersample 2 that is 64 per texel,
        and on the Cornell box it gives the error of 64 per sample in half the time.
    leak_fix : drop samples inside or behind geometry and keep, per texel, only samples that see the
        texel's anchor sample.
    pierce_gather : where another surface passes through the baked one (a box sunk into a floor
        or through a wall), the elements straddle the intersection line and interpolating them
        carries light across it; samples within two element sizes of such a line take their
        indirect light by final gather instead (with visibility, so nothing crosses the line).
    gap_gather : samples on or next to a gap's footprint (the ceiling over a light 1 cm under it,
        within the gap patches' radius plus two element sizes) take their indirect light by final
        gather: the light escaping the gap falls off within the first element outside it, faster
        than interpolated elements can follow.
    corner_gather : samples within ``corner_reach`` of a surface standing on theirs (the corner
        where two walls or a wall and the ceiling meet, the foot of a box on a floor) take their
        indirect light by final gather: within a few centimetres of a concave corner the light
        falls off faster than interpolated elements can follow (Cornell box: the texel row along
        each corner read 1.3-1.5x Cycles' bake).
    small_gather : samples on objects smaller than ``SMALL_OBJECT_ELEMENTS`` (3) element sizes
        (their bounding-box diagonal) take their indirect light by final gather, except on buried
        elements: a box of 8 cm has a face or two of elements, and interpolated, issue 15's
        tray boxes were -6.9..+5.6 % of Cycles' bake, gathered -7.0..-0.6 % (seven of eight
        within 3.9 %), for a few hundred texels.
    corner_detail : levels of sub-triangles that stand in for the elements near a corner in those
        samples' gather, each with its own gathered light (``core.gather._corner_detail``; 0 = off).
        Where texels are much finer than the elements: at 16 texels/m on the Cornell box (MEDIUM,
        0.22 m elements) the ceiling's texel ring along the walls goes from 9-12 % above Cycles to
        within 1 % with 2 levels, for 4 s more; at 8 texels/m the texels average the fall-off
        away (median 2.98 -> 2.96 %) and the bake takes twice as long, so it is off by default.
    corner_reach : how far from such a surface, in texels (typical 0.75: the texels on the corner;
        1.5 cost the computer room 60 % more bake time for a worse median); in metres this times
        the texel's size, at most one element size.
    valid_fraction : a texel keeps its samples only if at least this fraction of them passed the
        inside tests of ``fix_leaks``, [0, 1]; typical 0.5. Below it the texel counts as inside
        geometry and takes its visible neighbours' value (0: any visible sample sets the texel).
    leak_rays : probe rays per sample for the inside test, 4..256; typical 16.
    backface_fraction : a sample is inside geometry when at least this fraction of its probe rays
        hit back faces of non-emissive triangles, (0, 1]; typical 0.75 (a single-sided wall covers about
        half of a nearby floor point's hemisphere; the inside of a box, all of it).
    fill_rings : how many texels deep the values of visible texels may be carried into texels whose
        samples all lay inside geometry, where bilinear lookups at visible points read them (so there
        is no dark halo); all other such texels stay black. 0..4; typical 2.
    seam_fix : make both sides of a UV cut agree where the surface is smooth across the cut.
    seam_angle : largest angle between the two faces' normals for a cut to count as a seam over a
        smooth surface, degrees, typical 30.
    memory_budget : bytes the bake may use; the estimate refuses above it (typical 2 GiB).
    textures : COMBINED bakes evaluate the scene's textures (``Scene.textures``) per sample:
        emission(sample) + albedo(sample) x H(sample); False uses each triangle's mean colour.
    texture_samples : per side, texture lookups averaged over each sample's cell of the
        footprint (1..8; typical 4): textures vary faster than light inside a texel.
    normal_maps : samples on a material with a (tangent-space) normal map take their light on
        the mapped normal (``Scene.textures.shading_normals``), both bake types, as Cycles' bake.
    objects : object ids to bake (None: every object with a valid light-receiving triangle).
    """

    texels_per_meter: float = 16.0
    max_resolution: int = 2048
    padding: int = 2
    shared_atlas: bool = False
    atlas_groups: tuple | None = None
    object_texels_per_meter: dict = field(default_factory=dict)
    supersample: int = 2
    footprint: float = 0.5
    centre_triangle: bool = True
    bake_type: str = "LIGHT"
    final_gather: bool = False
    direct_samples: int | None = 16
    leak_fix: bool = True
    pierce_gather: bool = True
    gap_gather: bool = True
    corner_gather: bool = True
    small_gather: bool = True
    corner_reach: float = 0.75
    corner_detail: int = 0
    valid_fraction: float = 0.5
    leak_rays: int = 16
    backface_fraction: float = 0.75
    fill_rings: int = 2
    seam_fix: bool = True
    seam_angle: float = 30.0
    memory_budget: int = 2 * 1024 ** 3
    textures: bool = True
    texture_samples: int = 4
    normal_maps: bool = True
    objects: tuple | None = None
    seed: int = 0

    def __post_init__(self):
        if not (0 < float(self.texels_per_meter) <= 1e4):
            raise InputError(f"texels_per_meter: expected a value in (0, 10000], got {self.texels_per_meter!r}")
        if not (16 <= int(self.max_resolution) <= 16384):
            raise InputError(f"max_resolution: expected 16..16384 pixels, got {self.max_resolution!r}")
        if not (1 <= int(self.padding) <= 32):
            raise InputError(f"padding: expected 1..32 texels, got {self.padding!r}")
        if not (1 <= int(self.supersample) <= 8):
            raise InputError(f"supersample: expected 1..8, got {self.supersample!r}")
        if self.bake_type not in BAKE_TYPES:
            raise InputError(f"bake_type: expected one of {BAKE_TYPES}, got {self.bake_type!r}")
        if not (0 < float(self.footprint) <= 1):
            raise InputError(f"footprint: expected (0, 1], got {self.footprint!r}")
        if not (0 <= float(self.valid_fraction) <= 1):
            raise InputError(f"valid_fraction: expected [0, 1], got {self.valid_fraction!r}")
        if not (0 < float(self.backface_fraction) <= 1):
            raise InputError(f"backface_fraction: expected (0, 1], got {self.backface_fraction!r}")
        if not (1 <= int(self.texture_samples) <= 8):
            raise InputError(f"texture_samples: expected 1..8 per side, got {self.texture_samples!r}")
        if not (0 <= int(self.corner_detail) <= 3):
            raise InputError(f"corner_detail: expected 0..3 levels, got {self.corner_detail!r}")
        for oid, tpm in dict(self.object_texels_per_meter).items():
            if not (0 < float(tpm) <= 1e4):
                raise InputError(f"object_texels_per_meter[{oid}]: expected (0, 10000], got {tpm!r}")
        self.texels_per_meter = float(self.texels_per_meter)
        self.max_resolution = int(self.max_resolution)
        self.padding = int(self.padding)
        self.supersample = int(self.supersample)
        self.corner_detail = int(self.corner_detail)
        self.leak_rays = int(np.clip(self.leak_rays, 4, 256))
        self.fill_rings = int(np.clip(self.fill_rings, 0, 4))
        self.object_texels_per_meter = {int(k): float(v) for k, v in dict(self.object_texels_per_meter).items()}

    def density(self, object_id: int) -> float:
        """Texels per metre for ``object_id`` (its override, else the global density)."""
        return self.object_texels_per_meter.get(int(object_id), self.texels_per_meter)


# ---------------------------------------------------------------------------------------------
# Which triangles get texels, and how many
# ---------------------------------------------------------------------------------------------

def baked_objects(scene: Scene, settings: LightmapSettings) -> list[int]:
    """Object ids to bake: ``settings.objects`` or every object with a valid receiving triangle."""
    receiving = scene.valid & scene.receives_light
    present = np.unique(scene.object_id[receiving]).tolist()
    if settings.objects is None:
        return [int(o) for o in present]
    wanted = [int(o) for o in settings.objects]
    return [o for o in wanted if o in present]


def estimate_lightmaps(scene: Scene, settings: LightmapSettings, names=None) -> dict:
    """Texels and bytes a bake would use, from surface areas, before anything is allocated.

    Returns dict(texels=int, bytes=int, per_object={object id: texels}, names={id: name}).
    Texels per object = area x density^2 x packing overhead, capped by ``max_resolution``^2 for a
    per-object atlas.
    """
    objects = baked_objects(scene, settings)
    mask = scene.valid & scene.receives_light
    area = np.bincount(scene.object_id[mask], weights=scene.areas[mask],
                       minlength=int(scene.object_id.max()) + 1)
    per_object = {}
    for oid in objects:
        texels = area[oid] * settings.density(oid) ** 2 * _PACKING_OVERHEAD
        if not settings.shared_atlas and not any(oid in g for g in settings.atlas_groups or ()):
            texels = min(texels, float(settings.max_resolution) ** 2)
        per_object[oid] = int(np.ceil(texels))
    texels = int(sum(per_object.values()))
    per_texel = _BYTES_PER_TEXEL + _BYTES_PER_SAMPLE * settings.supersample ** 2
    return dict(texels=texels, bytes=int(texels * per_texel), per_object=per_object,
                names={oid: _name(names, oid) for oid in objects})


def check_budget(scene: Scene, settings: LightmapSettings, names=None) -> dict:
    """``estimate_lightmaps``, raising ``InputError`` when it exceeds ``settings.memory_budget``.

    The message says by how much, which objects dominate and what density would fit.
    """
    est = estimate_lightmaps(scene, settings, names)
    budget = int(settings.memory_budget)
    if est["bytes"] <= budget:
        return est
    top = sorted(est["per_object"].items(), key=lambda kv: -kv[1])[:3]
    share = ", ".join(f"{est['names'][oid]} {100.0 * n / max(est['texels'], 1):.0f}%" for oid, n in top)
    fit = settings.texels_per_meter * np.sqrt(budget / est["bytes"])
    raise InputError(
        f"lightmaps need about {_mib(est['bytes'])} for {est['texels']:,} texels, "
        f"{est['bytes'] / budget:.1f}x the budget of {_mib(budget)} (over by {_mib(est['bytes'] - budget)}). "
        f"Largest: {share}. Lower the texel density to about {fit:.1f} texels/m, give those objects "
        f"a lower per-object density, or raise the memory budget.")


def _mib(nbytes):
    return f"{nbytes / 2 ** 20:,.0f} MiB" if nbytes < 2 ** 30 else f"{nbytes / 2 ** 30:,.2f} GiB"


def _name(names, oid):
    if names is None:
        return f"object {oid}"
    try:
        return str(names[oid])
    except (IndexError, KeyError, TypeError):
        return f"object {oid}"
