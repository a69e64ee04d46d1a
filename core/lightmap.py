"""Lightmaps: xatlas unwrap at a texel density, UV rasterisation, leak-free texel evaluation,
dilation, seam stitching and EXR output. Pure NumPy; never imports bpy.

Pipeline (every arrow takes arrays and returns arrays)::

    Scene ──unwrap──▶ Unwrap (per-triangle UVs (T,3,2), atlas sizes)
          ──rasterize──▶ TexelSamples (per atlas: subsample position/normal/triangle per texel)
          ──fix_leaks──▶ samples inside or behind geometry dropped (back faces all round, or
                         inside a closed object by ray parity), the rest kept per texel only
                         where they see the texel's anchor sample (no light through walls)
          ──pierced──▶ samples near a surface that passes through theirs (an intersection line)
          ──core.incoming_at──▶ H per sample (final gather at pierced samples)
          ──average per texel──▶ image (H, W, 3)
          ──fill/dilate──▶ every texel a bilinear lookup inside a chart can touch has a value
          ──stitch_seams──▶ both sides of a UV cut over a smooth surface agree
          ──write_exr──▶ half-float EXR (temporary name, then os.replace)

Conventions
-----------
* Image arrays are (H, W, C) float32 with **row 0 at v = 0** (Blender's ``image.pixels`` order:
  bottom row first). ``write_exr`` flips to the file's top-first order and ``read_exr`` flips back.
* Texel (col i, row j) covers [i, i+1] x [j, j+1] in texel coordinates ``x = u W``, ``y = v H``;
  its centre is (i + 0.5, j + 0.5). A bilinear lookup at (x, y) reads the four texels whose centres
  are within one texel of (x, y) on both axes.
* Values are in Blender emission units: ``LIGHT`` stores H = irradiance / pi (what Cycles' Diffuse
  bake with Direct + Indirect stores), ``COMBINED`` stores emission + reflectance x H.
* Letters: T triangles, S samples, W/H image width/height, C channels (3, linear RGB).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field

import numpy as np

from .mesh import flush_contact, inset_bary
from .scene import InputError, Scene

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


# ---------------------------------------------------------------------------------------------
# Unwrap
# ---------------------------------------------------------------------------------------------

@dataclass
class AtlasLayout:
    """One image: ``width`` x ``height`` pixels holding the charts of ``objects`` (object ids)."""

    width: int
    height: int
    objects: list


@dataclass
class Unwrap:
    """Where every triangle lies in which image.

    atlases : list of AtlasLayout.
    triangle_atlas : (T,) int, the image of each triangle; -1 for triangles not baked.
    triangle_uv : (T, 3, 2) float64, UV of each corner in [0, 1] (v up, as Blender); 0 if not baked.
    triangle_chart : (T,) int, a chart id unique over all images; -1 if not baked.
    object_atlas : {object id: atlas index}; with a shared atlas several objects map to one image
        and an object may span several images (then the first is given).
    texels_per_meter : {object id: density actually used} (lower than asked if max_resolution capped it).
    warnings : list of str.
    """

    atlases: list
    triangle_atlas: np.ndarray
    triangle_uv: np.ndarray
    triangle_chart: np.ndarray
    object_atlas: dict
    texels_per_meter: dict
    warnings: list = field(default_factory=list)


def unwrap(scene: Scene, settings: LightmapSettings, names=None, polygons=None) -> Unwrap:
    """Unwrap the baked objects with xatlas at ``settings`` density, padding and maximum size.

    One xatlas atlas per object, or one shared atlas for all (densities relative to the global one
    are kept by scaling each object's positions before packing). A border of ``padding`` texels is
    added around every image so the dilation has room at the image edge too.

    polygons : (T,) int, optional; the source polygon of each triangle (ids need only differ
        within an object). Blender stores UVs per polygon corner, shared by the polygon's
        triangles, so a chart border must not cut a polygon: triangles xatlas put in another
        chart than the rest of their polygon are unfolded into the polygon's main chart and the
        charts are packed again.
    """
    import xatlas

    T = scene.T
    tri_atlas = np.full(T, -1, np.int64)
    tri_uv = np.zeros((T, 3, 2), np.float64)
    tri_chart = np.full(T, -1, np.int64)
    atlases, object_atlas, used_tpm, warnings = [], {}, {}, []
    mask = scene.valid & scene.receives_light
    objects = baked_objects(scene, settings)
    pad = settings.padding
    max_inner = settings.max_resolution - 2 * pad

    # Per object: its valid receiving triangles as an indexed mesh with local vertex indices.
    meshes = {}
    for oid in objects:
        rows = np.flatnonzero(mask & (scene.object_id == oid))
        verts, local = np.unique(scene.triangles[rows], return_inverse=True)
        meshes[oid] = (rows, scene.positions[verts], local.reshape(-1, 3))

    def run_xatlas(group, scales, tpu, resolution):
        atlas = xatlas.Atlas()
        for oid in group:
            rows, pos, faces = meshes[oid]
            atlas.add_mesh(np.ascontiguousarray(pos * scales[oid], np.float32),
                           np.ascontiguousarray(faces, np.uint32))
        pack = xatlas.PackOptions()
        pack.texels_per_unit = float(tpu)
        pack.padding = pad
        pack.bilinear = True
        pack.resolution = int(resolution)
        atlas.generate(xatlas.ChartOptions(), pack)
        return atlas

    def collect(atlas, group, atlas_base, chart_base):
        # Copy each mesh's UVs out, in texel units of its own image, adding the border.
        n_images = max(int(atlas.atlas_count), 1)
        w, h = int(atlas.width), int(atlas.height)
        for m, oid in enumerate(group):
            rows = meshes[oid][0]
            _, idx, uv = atlas.get_mesh(m)
            vertex_atlas, vertex_chart = atlas.get_mesh_vertex_assignment(m)
            corners = uv.astype(np.float64)[idx] * [w, h] + pad
            tri_uv[rows] = corners / [w + 2 * pad, h + 2 * pad]
            tri_atlas[rows] = atlas_base + vertex_atlas.astype(np.int64)[idx[:, 0]]
            # Chart ids unique over images and meshes: (image, mesh, chart) numbered from chart_base.
            key = (vertex_atlas.astype(np.int64)[idx[:, 0]] * (len(group) + 1) + m) * (1 << 32) \
                + vertex_chart.astype(np.int64)[idx[:, 0]]
            _, local = np.unique(key, return_inverse=True)
            tri_chart[rows] = chart_base + local
            chart_base = int(tri_chart[rows].max()) + 1
        for k in range(n_images):
            atlases.append(AtlasLayout(w + 2 * pad, h + 2 * pad, []))
        for oid in group:
            rows = meshes[oid][0]
            object_atlas[oid] = int(tri_atlas[rows].min())
            for a in np.unique(tri_atlas[rows]):
                atlases[int(a)].objects.append(oid)

    # Which objects share an image: all (shared_atlas), the given groups, else one image each.
    if settings.shared_atlas:
        groups = [objects] if objects else []
    else:
        groups, seen = [], set()
        for group in settings.atlas_groups or ():
            g = [int(o) for o in group if int(o) in meshes and int(o) not in seen]
            seen.update(g)
            if g:
                groups.append(g)
        groups += [[oid] for oid in objects if oid not in seen]

    chart_base = 0
    for group in groups:
        if len(group) > 1:
            # Shared: one pack; if it outgrows max_resolution, let xatlas spill into more images.
            tpu = max(settings.density(oid) for oid in group)
            scales = {oid: settings.density(oid) / tpu for oid in group}
            atlas = run_xatlas(group, scales, tpu, 0)
            if max(atlas.width, atlas.height) > max_inner:
                atlas = run_xatlas(group, scales, tpu, max_inner)
                warnings.append(f"shared atlas of {len(group)} objects larger than {settings.max_resolution} "
                                f"px: split into {atlas.atlas_count} images")
            used_tpm.update({oid: settings.density(oid) for oid in group})
        else:
            # One object: lower the density until its charts fit in one image.
            oid = group[0]
            tpm = settings.density(oid)
            for _attempt in range(8):
                atlas = run_xatlas([oid], {oid: 1.0}, tpm, 0)
                size = max(atlas.width, atlas.height)
                if size <= max_inner:
                    break
                tpm *= 0.97 * max_inner / size
            else:
                atlas = run_xatlas([oid], {oid: 1.0}, tpm, max_inner)
            if tpm < settings.density(oid):
                warnings.append(f"{_name(names, oid)}: {settings.density(oid):g} texels/m would exceed "
                                f"{settings.max_resolution} px; baked at {tpm:.3g} texels/m")
            used_tpm[oid] = tpm
        first_image = len(atlases)
        collect(atlas, group, first_image, chart_base)
        chart_base = int(tri_chart.max()) + 1
        if polygons is not None and len(atlases) == first_image + 1:
            rows = np.concatenate([meshes[oid][0] for oid in group])
            _keep_polygons_whole(scene, rows, np.asarray(polygons), tri_uv, tri_chart, atlases[first_image],
                                 pad, warnings, names, group)
    return Unwrap(atlases, tri_atlas, tri_uv, tri_chart, object_atlas, used_tpm, warnings)


def _keep_polygons_whole(scene, rows, polygons, tri_uv, tri_chart, layout, pad, warnings, names, group):
    """Move triangles that xatlas cut off their polygon into the polygon's main chart, repack.

    Works in place on ``tri_uv`` / ``tri_chart`` rows and the image size in ``layout``. Each moved
    triangle is unfolded across an edge it shares with a triangle already in the main chart, keeping
    its 3-D shape at the chart's scale, so the polygon's corners get one UV each.
    """
    import xatlas

    W, H = layout.width, layout.height
    key = scene.object_id[rows].astype(np.int64) * (1 << 32) + polygons[rows].astype(np.int64)
    order = np.argsort(key, kind="stable")
    ks = key[order]
    starts = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]])
    ends = np.r_[starts[1:], len(ks)]
    uv = tri_uv[rows] * [W, H]                                      # texel units, with border
    chart = tri_chart[rows].copy()
    corners = scene.corners[rows]
    vid = scene.triangles[rows]
    moved = 0
    for a, b in zip(starts, ends):
        members = order[a:b]
        if b - a < 2 or np.unique(chart[members]).size == 1:
            continue
        # The main chart: the one holding most of the polygon's area.
        area = scene.areas[rows[members]]
        cs, inv = np.unique(chart[members], return_inverse=True)
        main = cs[np.argmax(np.bincount(inv, area))]
        todo = [int(m) for m in members if chart[m] != main]
        for _sweep in range(len(todo) + 1):
            if not todo:
                break
            placed = [int(m) for m in members if chart[m] == main]
            still = []
            for t in todo:
                # An edge shared with a placed triangle of the polygon.
                hit = None
                for q in placed:
                    common = [v for v in vid[t] if v in vid[q]]
                    if len(common) == 2:
                        hit = (q, common)
                        break
                if hit is None:
                    still.append(t)
                    continue
                q, (va, vb) = hit
                ia, ib = list(vid[t]).index(va), list(vid[t]).index(vb)
                ic = 3 - ia - ib
                qa, qb = list(vid[q]).index(va), list(vid[q]).index(vb)
                qc = 3 - qa - qb
                ua, ub = uv[q, qa], uv[q, qb]
                pa, pb, pc = corners[t, ia], corners[t, ib], corners[t, ic]
                e3 = pb - pa
                L3 = np.linalg.norm(e3)
                e2 = ub - ua
                L2 = np.linalg.norm(e2)
                if L3 <= 0 or L2 <= 0:
                    still.append(t)
                    continue
                x = np.dot(pc - pa, e3) / L3
                y = np.linalg.norm((pc - pa) - x * e3 / L3)
                perp = np.array([-e2[1], e2[0]]) / L2
                # Put the new corner on the side of the edge away from the neighbour's third corner.
                if np.dot(uv[q, qc] - ua, perp) > 0:
                    perp = -perp
                scale = L2 / L3
                new = np.empty((3, 2))
                new[ia], new[ib] = ua, ub
                new[ic] = ua + (x * scale) * e2 / L2 + (y * scale) * perp
                uv[t] = new
                chart[t] = main
                moved += 1
            todo = still
    if moved == 0:
        return
    # Repack the charts (UV islands, welded by chart and position) at their current scale.
    flat = uv.reshape(-1, 2) - pad
    q = np.round(flat * 4096).astype(np.int64)
    weld = np.c_[np.repeat(chart, 3), q]
    uniq, inverse = np.unique(weld, axis=0, return_inverse=True)
    verts = np.zeros((len(uniq), 2), np.float32)
    verts[inverse] = flat
    atlas = xatlas.Atlas()
    atlas.add_uv_mesh(verts, np.ascontiguousarray(inverse.reshape(-1, 3), np.uint32))
    pack = xatlas.PackOptions()
    pack.texels_per_unit = 1.0
    pack.padding = pad
    pack.bilinear = True
    atlas.generate(xatlas.ChartOptions(), pack)
    _, idx, out = atlas.get_mesh(0)
    w, h = int(atlas.width), int(atlas.height)
    tri_uv[rows] = (out.astype(np.float64)[idx] * [w, h] + pad) / [w + 2 * pad, h + 2 * pad]
    tri_chart[rows] = chart
    layout.width, layout.height = w + 2 * pad, h + 2 * pad
    who = ", ".join(_name(names, o) for o in group[:3]) + (" ..." if len(group) > 3 else "")
    warnings.append(f"{who}: {moved} triangles moved into their polygon's chart (Blender keeps one UV "
                    f"per polygon corner)")


def unwrap_from_uvs(scene: Scene, settings: LightmapSettings, uvs: dict, names=None) -> Unwrap:
    """A layout from UVs the user made: one square image per object, sized for its density.

    uvs : {object id: (n, 3, 2) float UVs of that object's triangles in scene row order}, in
    [0, 1]. The image side is the density times sqrt(surface area / UV area), capped to
    ``max_resolution``. Each connected piece of UV space is one chart.
    """
    T = scene.T
    tri_atlas = np.full(T, -1, np.int64)
    tri_uv = np.zeros((T, 3, 2), np.float64)
    tri_chart = np.full(T, -1, np.int64)
    atlases, object_atlas, used_tpm, warnings = [], {}, {}, []
    chart_base = 0
    for oid, uv in uvs.items():
        oid = int(oid)
        rows = np.flatnonzero(scene.object_id == oid)
        uv = np.asarray(uv, np.float64).reshape(len(rows), 3, 2)
        ok = scene.valid[rows] & scene.receives_light[rows]
        rows, uv = rows[ok], uv[ok]
        if rows.size == 0:
            continue
        uv_area = float(np.sum(0.5 * np.abs(np.cross(uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]))))
        if uv_area <= 0 or uv.min() < -1e-6 or uv.max() > 1 + 1e-6:
            warnings.append(f"{_name(names, oid)}: its UV map leaves [0, 1] or has no area; not baked")
            continue
        tpm = settings.density(oid)
        side = int(np.ceil(tpm * np.sqrt(scene.areas[rows].sum() / uv_area)))
        if side > settings.max_resolution:
            warnings.append(f"{_name(names, oid)}: {tpm:g} texels/m would need {side} px; capped to "
                            f"{settings.max_resolution} px")
            tpm *= settings.max_resolution / side
            side = settings.max_resolution
        side = max(side, 16)
        # Charts: triangles joined through shared UV corners (union-find on rounded UVs).
        q = np.round(uv.reshape(-1, 2) * side * 64).astype(np.int64)
        _, corner_id = np.unique(q, axis=0, return_inverse=True)
        parent = np.arange(corner_id.max() + 1)
        cid = corner_id.reshape(-1, 3)
        for _ in range(64):
            lo = np.minimum(np.minimum(parent[cid[:, 0]], parent[cid[:, 1]]), parent[cid[:, 2]])
            changed = False
            for k in range(3):
                cur = parent[cid[:, k]]
                if np.any(lo < cur):
                    np.minimum.at(parent, cid[:, k], lo)
                    changed = True
            parent = parent[parent]
            if not changed:
                break
        _, chart = np.unique(parent[cid[:, 0]], return_inverse=True)
        tri_uv[rows] = uv
        tri_atlas[rows] = len(atlases)
        tri_chart[rows] = chart_base + chart
        chart_base += int(chart.max()) + 1
        object_atlas[oid] = len(atlases)
        used_tpm[oid] = tpm
        atlases.append(AtlasLayout(side, side, [oid]))
    return Unwrap(atlases, tri_atlas, tri_uv, tri_chart, object_atlas, used_tpm, warnings)


# ---------------------------------------------------------------------------------------------
# Rasterisation in UV space
# ---------------------------------------------------------------------------------------------

@dataclass
class TexelSamples:
    """Subsamples of the texels of one image, and per-texel masks.

    texel : (S,) int, flat texel index row * W + col. triangle : (S,) int, scene triangle.
    bary : (S, 3) float, barycentrics in that triangle. position : (S, 3) m. normal : (S, 3) unit,
    the triangle's face normal (the side the texel stores). clamped : (S,) bool, True for a sample
    at the nearest point of a triangle to the centre of a texel that no triangle covers but a
    bilinear lookup inside a chart touches.
    texel_chart : (H, W) int, the chart each texel belongs to (-1: none touches it).
    centre_inside : (H, W) bool, the texel's centre as Blender's bake rasteriser places it, the
        point (0.501, 0.502) into the texel, lies on a triangle: the texels a Cycles bake of the
        same layout writes itself rather than by its margin.
    touched : (H, W) bool, texels some bilinear lookup inside a triangle reads.
    texel_size : (H, W) float, metres per texel of the chart there (0 where untouched).
    xy : (S, 2) float, each sample's position in texel coordinates.
    """

    width: int
    height: int
    texel: np.ndarray
    triangle: np.ndarray
    bary: np.ndarray
    position: np.ndarray
    normal: np.ndarray
    clamped: np.ndarray
    texel_chart: np.ndarray
    centre_inside: np.ndarray
    touched: np.ndarray
    texel_size: np.ndarray
    xy: np.ndarray


def _pairs_in_boxes(lo, hi, chunk=2_000_000):
    """Yield (tri_rows, ix, iy) for every integer cell of each box [lo, hi) (inclusive lo, exclusive hi).

    lo, hi : (n, 2) int. Chunks keep each yield under about ``chunk`` cells.
    """
    size = np.maximum(hi - lo, 0)
    count = size[:, 0] * size[:, 1]
    start = 0
    n = len(count)
    while start < n:
        csum = np.cumsum(count[start:])
        stop = start + max(1, int(np.searchsorted(csum, chunk, side="right")))
        rows = np.arange(start, stop)
        cnt = count[rows]
        rep = np.repeat(rows, cnt)
        if rep.size:
            first = np.repeat(np.cumsum(cnt) - cnt, cnt)
            k = np.arange(rep.size) - first
            w = size[rep, 0]
            yield rep, lo[rep, 0] + k % w, lo[rep, 1] + k // w
        start = stop


def _barycentric(p, a, b, c):
    """Barycentrics (n, 3) of 2-D points p (n, 2) in triangles (a, b, c) (n, 2) each."""
    v0, v1, v2 = b - a, c - a, p - a
    den = v0[:, 0] * v1[:, 1] - v1[:, 0] * v0[:, 1]
    den = np.where(np.abs(den) < 1e-300, 1e-300, den)
    l1 = (v2[:, 0] * v1[:, 1] - v1[:, 0] * v2[:, 1]) / den
    l2 = (v0[:, 0] * v2[:, 1] - v2[:, 0] * v0[:, 1]) / den
    return np.stack([1.0 - l1 - l2, l1, l2], axis=1)


def _closest_on_triangle(p, a, b, c):
    """Closest points (n, 2) and their barycentrics (n, 3) on 2-D triangles to points p (n, 2)."""
    best = np.full(len(p), np.inf)
    out_b = np.zeros((len(p), 3))
    # Inside: the point itself.
    bary = _barycentric(p, a, b, c)
    inside = (bary >= 0).all(axis=1)
    best[inside] = 0.0
    out_b[inside] = bary[inside]
    # Otherwise the nearest point on one of the three edges.
    corners = (a, b, c)
    for e in range(3):
        i, j = e, (e + 1) % 3
        pa, pb = corners[i], corners[j]
        d = pb - pa
        t = np.clip(((p - pa) * d).sum(1) / np.maximum((d * d).sum(1), 1e-300), 0.0, 1.0)
        q = pa + t[:, None] * d
        dist = ((p - q) ** 2).sum(1)
        better = (dist < best) & ~inside
        best = np.where(better, dist, best)
        eb = np.zeros((len(p), 3))
        eb[:, i] = 1.0 - t
        eb[:, j] = t
        out_b[better] = eb[better]
    return out_b, np.sqrt(best)


def _box_overlaps_triangle(cx, cy, half, a, b, c):
    """(n,) bool: axis-aligned squares (centre cx, cy, half-size ``half``) overlap 2-D triangles."""
    # Separating axes: the two box axes and the three edge normals.
    xs = np.stack([a[:, 0], b[:, 0], c[:, 0]], 1)
    ys = np.stack([a[:, 1], b[:, 1], c[:, 1]], 1)
    ok = (xs.min(1) <= cx + half) & (xs.max(1) >= cx - half) & (ys.min(1) <= cy + half) & (ys.max(1) >= cy - half)
    pts = (a, b, c)
    for e in range(3):
        p0, p1, p2 = pts[e], pts[(e + 1) % 3], pts[(e + 2) % 3]
        nx, ny = -(p1[:, 1] - p0[:, 1]), p1[:, 0] - p0[:, 0]
        tri_side = nx * (p2[:, 0] - p0[:, 0]) + ny * (p2[:, 1] - p0[:, 1])
        sign = np.where(tri_side >= 0, 1.0, -1.0)
        # Support of the box in the direction pointing away from the triangle.
        centre = nx * (cx - p0[:, 0]) + ny * (cy - p0[:, 1])
        reach = half * (np.abs(nx) + np.abs(ny))
        ok &= sign * centre >= -reach - 1e-12
    return ok


def _sample_partial_texels(texels, tris, W, uv, S, footprint):
    """Subsamples of the part of each texel's footprint that its centre's triangle covers.

    texels (n,) flat texel indices, tris (n,) their centres' triangles (rows of ``uv``), uv (T, 3, 2)
    texel coordinates, S the regular grid's side, footprint as in ``rasterize``. The part is found
    on a 4S x 4S grid over the footprint; then a G x G grid is laid over its bounding box, G the
    smallest of S..4S that puts at least S^2 points inside (4S: all that land). A strip half a
    texel wide so gets S^2 points spread over it, not two of the regular grid's.
    Returns (texel (m,), triangle (m,), bary (m, 3)).
    """
    a, b, c = uv[tris, 0], uv[tris, 1], uv[tris, 2]
    iy, ix = np.divmod(texels, W)
    lo_f, hi_f = 0.5 - 0.5 * footprint, 0.5 + 0.5 * footprint

    def grid(x0, x1, y0, y1, G, which):
        t = (np.arange(G) + 0.5) / G
        gx = x0[:, None, None] + (x1 - x0)[:, None, None] * t[None, None, :]
        gy = y0[:, None, None] + (y1 - y0)[:, None, None] * t[None, :, None]
        pts = np.stack(np.broadcast_arrays(gx, gy), -1).reshape(len(x0), G * G, 2)
        rep = np.repeat(which, G * G)
        bary = _barycentric(pts.reshape(-1, 2), a[rep], b[rep], c[rep])
        return bary.reshape(len(x0), G * G, 3), (bary >= -1e-9).all(axis=1).reshape(len(x0), G * G), pts

    # The covered part's bounding box, from a fine grid over the footprint.
    F = 4 * S
    _, inside, pts = grid(ix + lo_f, ix + hi_f, iy + lo_f, iy + hi_f, F, np.arange(len(texels)))
    h = 0.5 * footprint / F
    big = np.where(inside[..., None], pts, np.nan)
    with np.errstate(invalid="ignore"):
        x0 = np.clip(np.nanmin(big[..., 0], axis=1) - h, ix + lo_f, ix + hi_f)
        x1 = np.clip(np.nanmax(big[..., 0], axis=1) + h, ix + lo_f, ix + hi_f)
        y0 = np.clip(np.nanmin(big[..., 1], axis=1) - h, iy + lo_f, iy + hi_f)
        y1 = np.clip(np.nanmax(big[..., 1], axis=1) + h, iy + lo_f, iy + hi_f)
    found = inside.any(axis=1)
    out_t, out_tri, out_b = [], [], []
    todo = np.flatnonzero(found)
    for G in range(S, 4 * S + 1):
        if todo.size == 0:
            break
        bary, ins, _ = grid(x0[todo], x1[todo], y0[todo], y1[todo], G, todo)
        done = (ins.sum(axis=1) >= S * S) | (G == 4 * S)
        r, k = np.nonzero(ins & done[:, None])
        out_t.append(texels[todo][r])
        out_tri.append(tris[todo][r])
        out_b.append(bary[r, k])
        todo = todo[~done]
    if not out_t:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3))
    return np.concatenate(out_t), np.concatenate(out_tri), np.concatenate(out_b)


def rasterize(scene: Scene, layout: Unwrap, atlas_index: int, supersample: int = 2,
              footprint: float = 1.0, centre_triangle: bool = False) -> TexelSamples:
    """Subsample every texel of image ``atlas_index`` that its triangles cover or bilinear lookups touch.

    Covered texels get supersample^2 regular subsamples over the central ``footprint`` fraction of
    the texel (1: the whole texel; 0.5: the middle half, +-1/4 texel, as Cycles' bake jitters)
    and keep those inside a triangle (``centre_triangle``: only those inside the triangle under
    the texel's centre, as Cycles' bake; a texel left with at most one of them samples that
    triangle's part of the footprint on its own grid, ``_sample_partial_texels``); texels that
    no subsample lands in but a bilinear lookup inside a triangle touches get one sample at the
    point of the chart nearest to their centre.
    """
    W, H = layout.atlases[atlas_index].width, layout.atlases[atlas_index].height
    rows = np.flatnonzero(layout.triangle_atlas == atlas_index)
    uv = layout.triangle_uv[rows] * [W, H]                  # (n, 3, 2) texel coordinates
    a, b, c = uv[:, 0], uv[:, 1], uv[:, 2]
    corners3 = scene.corners[rows]
    S = int(supersample)
    offsets = 0.5 + footprint * ((np.arange(S) + 0.5) / S - 0.5)
    ox, oy = [o.reshape(-1) for o in np.meshgrid(offsets, offsets)]

    # Metres per texel of each triangle (area ratio), for the leak rays' offsets.
    uv_area = 0.5 * np.abs((b - a)[:, 0] * (c - a)[:, 1] - (c - a)[:, 0] * (b - a)[:, 1])
    tri_texel_size = np.sqrt(scene.areas[rows] / np.maximum(uv_area, 1e-30))

    # Covered texels: subsamples strictly inside a triangle (edges shared, so ties both count).
    lo = np.floor(uv.min(axis=1)).astype(np.int64)
    hi = np.ceil(uv.max(axis=1)).astype(np.int64)
    lo = np.clip(lo, 0, [W, H])
    hi = np.clip(hi, 0, [W, H])
    s_tri, s_texel, s_bary = [], [], []
    centre_inside = np.zeros(H * W, bool)
    # The triangle under each texel's centre (-1: none) and how deep inside it the centre lies.
    centre_tri = np.full(H * W, -1, np.int64)
    centre_depth = np.full(H * W, -np.inf)
    centre_bary = np.zeros((H * W, 3))
    for rep, ix, iy in _pairs_in_boxes(lo, hi, chunk=max(1, 2_000_000 // (S * S))):
        for k in range(S * S):
            p = np.stack([ix + ox[k], iy + oy[k]], 1)
            bary = _barycentric(p, a[rep], b[rep], c[rep])
            inside = (bary >= -1e-9).all(axis=1)
            s_tri.append(rep[inside])
            s_texel.append((iy * W + ix)[inside])
            s_bary.append(bary[inside])
        # Blender's bake rasteriser takes the point (0.501, 0.502) into the texel as its centre
        # (bake.cc: "a small offset to the UVs" so that a centre is never on two triangles).
        centre = np.stack([ix + 0.501, iy + 0.502], 1)
        bc = _barycentric(centre, a[rep], b[rep], c[rep])
        depth = bc.min(axis=1)
        inside_c = depth >= -1e-9
        flat_c = (iy * W + ix)[inside_c]
        centre_inside[flat_c] = True
        # Deepest first so that the last write per texel is its deepest triangle.
        order = np.argsort(depth[inside_c])
        flat_o, rep_o, d_o = flat_c[order], rep[inside_c][order], depth[inside_c][order]
        deeper = d_o > centre_depth[flat_o]
        centre_tri[flat_o[deeper]] = rep_o[deeper]
        centre_bary[flat_o[deeper]] = bc[inside_c][order][deeper]
        centre_depth[flat_o[deeper]] = d_o[deeper]
    s_tri = np.concatenate(s_tri) if s_tri else np.zeros(0, np.int64)
    s_texel = np.concatenate(s_texel) if s_texel else np.zeros(0, np.int64)
    s_bary = np.concatenate(s_bary) if s_bary else np.zeros((0, 3))
    if centre_triangle:
        # As Cycles' bake: a texel whose centre lies on a triangle samples that triangle only
        # (its jitter retries until it lands there), and its centre if no subsample does.
        own = centre_tri[s_texel]
        keep = (own < 0) | (own == s_tri)
        s_tri, s_texel, s_bary = s_tri[keep], s_texel[keep], s_bary[keep]
        # Texels left with at most one subsample (the centre's triangle covers a sliver of the
        # footprint: a thin strip, a chart's corner) sample that sliver alone, so their value is
        # a mean over it, not one point (sun room, a table leg's 4 cm faces: 31 % -> 10 %). Not
        # for texels with two or more: their extra points would land on the contact lines along
        # chart borders, where the gathered light is least accurate (computer room desks under
        # their keyboards: 7.1 % -> 10.5 % when every partial texel was resampled).
        counts = np.bincount(s_texel, minlength=H * W)
        sparse = np.flatnonzero((centre_tri >= 0) & (counts <= min(1, S * S - 1)))
        if sparse.size:
            texel_f, tri_f, bary_f = _sample_partial_texels(sparse, centre_tri[sparse], W, uv, S, footprint)
            n_new = np.bincount(texel_f, minlength=H * W)
            redo = sparse[n_new[sparse] > counts[sparse]]
            drop = np.isin(s_texel, redo)
            take = np.isin(texel_f, redo)
            s_tri = np.concatenate([s_tri[~drop], tri_f[take]])
            s_texel = np.concatenate([s_texel[~drop], texel_f[take]])
            s_bary = np.concatenate([s_bary[~drop], bary_f[take]])
        lonely = np.flatnonzero(centre_tri >= 0)
        lonely = lonely[np.bincount(s_texel, minlength=H * W)[lonely] == 0]
        s_tri = np.concatenate([s_tri, centre_tri[lonely]])
        s_texel = np.concatenate([s_texel, lonely])
        s_bary = np.concatenate([s_bary, centre_bary[lonely]])
    covered = np.zeros(H * W, bool)
    covered[s_texel] = True

    # Touched texels: the 2x2-texel square around the centre overlaps a triangle.
    lo_t = np.clip(np.floor(uv.min(axis=1) - 1.0).astype(np.int64), 0, [W, H])
    hi_t = np.clip(np.ceil(uv.max(axis=1) + 1.0).astype(np.int64), 0, [W, H])
    touched = np.zeros(H * W, bool)
    best_dist = np.full(H * W, np.inf)
    best_tri = np.full(H * W, -1, np.int64)
    best_bary = np.zeros((H * W, 3))
    for rep, ix, iy in _pairs_in_boxes(lo_t, hi_t):
        cx, cy = ix + 0.5, iy + 0.5
        hit = _box_overlaps_triangle(cx, cy, 1.0, a[rep], b[rep], c[rep])
        rep, ix, iy, cx, cy = rep[hit], ix[hit], iy[hit], cx[hit], cy[hit]
        flat = iy * W + ix
        touched[flat] = True
        # Nearest triangle of all touching ones to the centre of each texel.
        bary, dist = _closest_on_triangle(np.stack([cx, cy], 1), a[rep], b[rep], c[rep])
        order = np.lexsort((dist, flat))
        flat_o, first = np.unique(flat[order], return_index=True)
        pick = order[first]
        better = dist[pick] < best_dist[flat_o]
        tgt = flat_o[better]
        best_dist[tgt] = dist[pick][better]
        best_tri[tgt] = rep[pick][better]
        best_bary[tgt] = bary[pick][better]

    # Texels touched but not covered: one sample at the chart's nearest point to the centre.
    extra = np.flatnonzero(touched & ~covered & (best_tri >= 0))
    all_tri = np.concatenate([s_tri, best_tri[extra]])
    all_texel = np.concatenate([s_texel, extra])
    all_bary = np.concatenate([s_bary, best_bary[extra]])
    clamped = np.concatenate([np.zeros(len(s_tri), bool), np.ones(len(extra), bool)])
    all_bary = np.clip(all_bary, 0.0, 1.0)
    all_bary /= all_bary.sum(axis=1, keepdims=True)
    # Inset every sample a hair towards its triangle's centroid: a sample exactly on an edge where
    # another surface meets this one (a wall on a floor) is otherwise on both at once.
    all_bary = inset_bary(corners3[all_tri], all_bary, 2e-4 * max(scene.diagonal, 1e-12))
    position = np.einsum("sk,skd->sd", all_bary, corners3[all_tri])
    normal = scene.normals[rows[all_tri]]
    xy = np.einsum("sk,skd->sd", all_bary, uv[all_tri])

    # Per-texel chart and size: from the nearest touching triangle.
    chart = np.full(H * W, -1, np.int64)
    size = np.zeros(H * W)
    has = best_tri >= 0
    chart[has] = layout.triangle_chart[rows[best_tri[has]]]
    size[has] = tri_texel_size[best_tri[has]]
    return TexelSamples(W, H, all_texel, rows[all_tri], all_bary, position, normal, clamped,
                        chart.reshape(H, W), centre_inside.reshape(H, W), touched.reshape(H, W),
                        size.reshape(H, W), xy)


# ---------------------------------------------------------------------------------------------
# Rays (private: the lightmap's own probes; light transport goes through core.incoming_at)
# ---------------------------------------------------------------------------------------------

class _Rays:
    """Embree scene of the shadow-casting triangles (or of ``rows``), shifted to its centre for
    float32 precision."""

    def __init__(self, scene: Scene, rows=None):
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        self.rows = np.flatnonzero(scene.valid & scene.casts_shadows) if rows is None else np.asarray(rows)
        lo, hi = scene.bounds
        self.centre = 0.5 * (lo + hi)
        self.eps = max(scene.diagonal, 1e-9) * 1e-5
        self.normals = scene.normals
        self._scene = None
        if len(self.rows):
            self._scene = rtcore_scene.EmbreeScene()
            soup = np.ascontiguousarray(scene.corners[self.rows] - self.centre, np.float32)
            TriangleMesh(self._scene, soup)

    def closed_objects(self, scene: Scene):
        """A _Rays of only the closed objects among these triangles (``_closed_rows``), or None;
        built once and kept (the bake shares one _Rays across its images)."""
        if not hasattr(self, "_closed"):
            rows = _closed_rows(scene, self.rows)
            self._closed = _Rays(scene, rows) if rows.size else None
        return self._closed

    def first_hit(self, origins, dirs):
        """(tri (R,) int scene row or -1, t (R,) float) of the first hits."""
        R = len(origins)
        if self._scene is None or R == 0:
            return np.full(R, -1, np.int64), np.full(R, np.inf)
        out = self._scene.run(np.ascontiguousarray(origins - self.centre, np.float32),
                              np.ascontiguousarray(dirs, np.float32), output=1)
        prim = out["primID"].astype(np.int64)
        tri = np.where(prim >= 0, self.rows[np.maximum(prim, 0)], -1)
        return tri, np.where(prim >= 0, out["tfar"].astype(np.float64), np.inf)

    def occluded(self, origins, dirs, dists):
        """(R,) bool: something blocks the ray before ``dists``."""
        R = len(origins)
        if self._scene is None or R == 0:
            return np.zeros(R, bool)
        res = self._scene.run(np.ascontiguousarray(origins - self.centre, np.float32),
                              np.ascontiguousarray(dirs, np.float32), query="OCCLUDED",
                              dists=np.ascontiguousarray(dists, np.float32))
        return res == 0


def _frame(n):
    """Orthonormal tangents (t, b) for unit normals n (S, 3) (Duff et al. 2017)."""
    sign = np.where(n[:, 2] >= 0, 1.0, -1.0)
    a = -1.0 / (sign + n[:, 2])
    bb = n[:, 0] * n[:, 1] * a
    t = np.stack([1.0 + sign * n[:, 0] ** 2 * a, sign * bb, -sign * n[:, 0]], 1)
    b = np.stack([bb, sign + n[:, 1] ** 2 * a, -n[:, 1]], 1)
    return t, b


def _closed_rows(scene: Scene, rows: np.ndarray) -> np.ndarray:
    """The subset of ``rows`` whose objects are closed, consistently oriented surfaces.

    Corners are welded by position (1e-7 of the scene's size); an object is closed when each of
    its directed edges occurs once and its reverse once (every edge between exactly two
    triangles that wind it oppositely): a box with its bottom, a merged room, not a lone plane.
    """
    rows = np.asarray(rows, np.int64)
    if rows.size == 0:
        return rows
    q = max(scene.diagonal, 1e-30) * 1e-7
    _, vid = np.unique(np.round(scene.corners[rows].reshape(-1, 3) / q).astype(np.int64), axis=0,
                       return_inverse=True)
    vid = vid.reshape(-1, 3)
    _, obj = np.unique(scene.object_id[rows], return_inverse=True)
    nv = int(vid.max()) + 1
    a, b = vid.reshape(-1), np.roll(vid, -1, axis=1).reshape(-1)
    o = np.repeat(obj, 3)
    proper = a != b
    fwd = np.stack([o * nv + a, b], 1)
    rev = np.stack([o * nv + b, a], 1)
    _, ids = np.unique(np.concatenate([fwd, rev]), axis=0, return_inverse=True)
    ids = ids.reshape(-1)
    fwd_id, rev_id = ids[:len(fwd)], ids[len(fwd):]
    counts = np.bincount(fwd_id, minlength=int(ids.max()) + 1)
    has_rev = counts[rev_id] == 1
    edge_ok = (counts[fwd_id] == 1) & has_rev
    bad = np.zeros(int(obj.max()) + 1, bool)
    np.logical_or.at(bad, o[proper], ~edge_ok[proper])
    return rows[~bad[obj]]


def _buried(scene: Scene, closed: _Rays, origin, dirs, max_hits=64):
    """(R,) bool: the ray from ``origin`` (R, 3) along unit ``dirs`` crosses the surface of some
    closed object of ``closed`` an odd number of times, the first time from its back: the
    origin lies in that object's solid (parity, so planes crossing the solid do not matter)."""
    R = len(origin)
    out = np.zeros(R, bool)
    if closed._scene is None or R == 0:
        return out
    rec_ray, rec_obj, rec_back = [], [], []
    live = np.arange(R)
    o = origin.copy()
    for _step in range(max_hits):
        tri, t = closed.first_hit(o[live], dirs[live])
        hit = tri >= 0
        if not hit.any():
            break
        live, tri, t = live[hit], tri[hit], t[hit]
        rec_ray.append(live)
        rec_obj.append(scene.object_id[tri])
        rec_back.append(np.einsum("rd,rd->r", dirs[live], scene.normals[tri]) > 0)
        o[live] = o[live] + (t + closed.eps)[:, None] * dirs[live]
    if not rec_ray:
        return out
    ray, obj, back = np.concatenate(rec_ray), np.concatenate(rec_obj), np.concatenate(rec_back)
    key = ray.astype(np.int64) * (int(scene.object_id.max()) + 1) + obj
    # np.unique's first index is the earliest crossing of that object (hits were recorded in order).
    _, first, count = np.unique(key, return_index=True, return_counts=True)
    inside = (count % 2 == 1) & back[first]
    out[ray[first[inside]]] = True
    return out


def fix_leaks(scene: Scene, samples: TexelSamples, settings: LightmapSettings, rays: _Rays | None = None):
    """(S,) bool keep-mask: False for samples inside or behind geometry, or cut off from their texel.

    Three tests, all with rays (after tests 1 and 2, a texel with fewer than ``valid_fraction`` of
    its samples left loses them all and goes to the fill):
    1. Inside: ``leak_rays`` stratified cosine rays over the sample's front hemisphere; if at least
       ``backface_fraction`` of them hit back faces of non-emissive triangles, the sample lies inside
       geometry (under a box standing on it, inside a wall crossing it) and is dropped. The rays
       of the grid's diagonal cells go first (4 of 16): a sample none of which meets a back face
       (nor leaves a closed solid, test 2) is outside and casts no more (most samples: the test's
       rays drop to about a quarter).
    2. Inside a closed object: the same rays, counted against the closed objects alone (see
       ``_closed_rows``); a sample is dropped when at least ``backface_fraction`` of them leave
       some closed object's solid (an odd number of crossings, the first from its back). This
       catches what test 1 misses when another surface passes through the solid: a box sunk into
       a floor and through a wall shows the floor sample under it the wall's front face inside.
    3. Coherence: each texel's anchor is its kept sample nearest the texel centre; another sample of
       the texel is kept only if the segment between the two, lifted half a texel off the surface,
       is free (a thin wall standing on a floor cuts its texels in two; only the anchor's side counts).
    Before 3, samples lying flat against another surface (``mesh.flush_contact``: a box's bottom
    on a floor, whose rays, lifted off it, start under the floor) are dropped too.
    """
    S = len(samples.texel)
    keep = np.ones(S, bool)
    if S == 0 or not settings.leak_fix:
        return keep
    rays = rays or _Rays(scene)
    rng = np.random.default_rng(settings.seed)
    K = settings.leak_rays

    # Inside test: stratified cosine directions (a g x g grid of radius and turn cells),
    # jittered per sample and direction.
    g = int(np.ceil(np.sqrt(K)))
    jj, ii = np.divmod(np.arange(K), g)
    jitter = rng.random((K, 2, S))
    n = samples.normal
    t, b = _frame(n)
    emissive = scene.emission.max(axis=1) > 0
    origin = samples.position + rays.eps * n
    closed = rays.closed_objects(scene)

    def probe(k, rows):
        """(back (r,) bool, buried (r,) bool) of direction k from the samples ``rows``."""
        u1 = (ii[k] + jitter[k, 0, rows]) / g
        u2 = (jj[k] + jitter[k, 1, rows]) / int(np.ceil(K / g))
        r, phi = np.sqrt(u1), 2 * np.pi * u2
        d = (r * np.cos(phi))[:, None] * t[rows] + (r * np.sin(phi))[:, None] * b[rows] \
            + np.sqrt(np.maximum(0.0, 1.0 - u1))[:, None] * n[rows]
        tri, _ = rays.first_hit(origin[rows], d)
        hit = tri >= 0
        is_back = np.zeros(len(rows), bool)
        is_back[hit] = (np.einsum("sd,sd->s", d[hit], rays.normals[tri[hit]]) > 0) & ~emissive[tri[hit]]
        buried = _buried(scene, closed, origin[rows], d) if closed is not None else np.zeros(len(rows), bool)
        return is_back, buried

    def count(rows, ks):
        """(back (r,), buried (r,)) int: how many of directions ``ks`` from ``rows`` meet a back
        face / leave a closed solid."""
        bk, bu = np.zeros(len(rows), np.int64), np.zeros(len(rows), np.int64)
        for k in ks:
            a, b_ = probe(k, rows)
            bk += a
            bu += b_
        return bk, bu

    # The diagonal cells first (one per ring of radius and per turn): a sample none of whose
    # rays there meets a back face or leaves a closed solid is outside and casts no more.
    back, buried = count(np.arange(S), np.flatnonzero(ii == jj))
    doubt = np.flatnonzero((back > 0) | (buried > 0))
    if doubt.size:
        more_back, more_buried = count(doubt, np.flatnonzero(ii != jj))
        back[doubt] += more_back
        buried[doubt] += more_buried
    keep = (back < settings.backface_fraction * K) & (buried < settings.backface_fraction * K)
    # Flat against another surface (a box's bottom on a floor): the rays start beyond it.
    idx = np.flatnonzero(keep)
    keep[idx] = ~flush_contact(scene, samples.triangle[idx], samples.position[idx], n[idx], rays.eps)
    if settings.valid_fraction > 0:
        # A texel whose samples lie mostly inside geometry is left to the fill, as one whose
        # samples all do: a sliver of visible floor at a cabinet's foot would set it alone.
        n_all = np.bincount(samples.texel, minlength=samples.width * samples.height)
        n_kept = np.bincount(samples.texel[keep], minlength=samples.width * samples.height)
        keep &= (n_kept >= settings.valid_fraction * np.maximum(n_all, 1))[samples.texel]

    # Coherence: each texel's anchor is its kept sample nearest the texel centre.
    W = samples.width
    idx = np.flatnonzero(keep)
    if idx.size == 0:
        return keep
    tex = samples.texel[idx]
    centre = np.stack([tex % W + 0.5, tex // W + 0.5], 1)
    dist = np.linalg.norm(samples.xy[idx] - centre, axis=1)
    order = np.lexsort((dist, tex))
    tex_o = tex[order]
    first = np.r_[True, tex_o[1:] != tex_o[:-1]]
    anchor_of_texel = np.full(samples.width * samples.height, -1, np.int64)
    anchor_of_texel[tex_o[first]] = idx[order[first]]
    others = idx[anchor_of_texel[tex] != idx]
    if others.size:
        anc = anchor_of_texel[samples.texel[others]]
        size = samples.texel_size.reshape(-1)[samples.texel[others]]
        lift = np.maximum(0.5 * size, 4 * rays.eps)
        p0 = samples.position[anc] + lift[:, None] * samples.normal[anc]
        p1 = samples.position[others] + lift[:, None] * samples.normal[others]
        seg = p1 - p0
        length = np.linalg.norm(seg, axis=1)
        ok = length > 1e-12
        dirs = np.where(ok[:, None], seg / np.maximum(length, 1e-300)[:, None], n[others])
        blocked = rays.occluded(p0, dirs, np.where(ok, length, 0.0))
        keep[others[blocked & ok]] = False
    return keep


def near_gap(solution, positions, normals, reach, chunk: int = 4096) -> np.ndarray:
    """(N,) bool: points within ``reach`` metres (scalar or (N,); plus the patch's radius) of a bright patch inside
    a gap, on a surface facing the same way (solution._mesh.patch_gap; none without it).

    Bright: reflecting more than twice the area-weighted mean of the patches that do not emit (the
    ceiling over a light 1 cm under it); a dark gap (the floor under a box resting on it) has no
    light to escape. positions (N, 3) m, normals (N, 3) unit: surface points, as given to
    core.incoming_at.
    """
    out = np.zeros(len(positions), bool)
    mesh = getattr(solution, "_mesh", None)
    gap = getattr(mesh, "patch_gap", None)
    if gap is None or not np.any(gap):
        return out
    pa = mesh.patches
    refl = np.maximum(solution.patch_radiance - solution.patch_emission, 0.0).sum(axis=1)
    dark = solution.patch_emission.max(axis=1) <= 0
    mean = np.average(refl[dark], weights=pa.area[dark]) if dark.any() else 0.0
    g = np.flatnonzero(gap & (refl > 2.0 * mean))
    if g.size == 0:
        return out
    c, n = pa.centroid[g], pa.normal[g]
    rad = np.linalg.norm(pa.vertices[g] - c[:, None], axis=2).max(axis=1)
    reach = np.broadcast_to(np.asarray(reach, np.float64), (len(positions),))
    for lo in range(0, len(positions), chunk):
        sl = slice(lo, lo + chunk)
        d2 = np.sum((positions[sl, None, :] - c[None]) ** 2, axis=2)
        facing = normals[sl] @ n.T > 0.9
        out[sl] = np.any((d2 < (rad[None] + reach[sl, None]) ** 2) & facing, axis=1)
    return out


def near_corner(scene: Scene, positions, normals, reach, rays: _Rays | None = None, directions: int = 8,
                seed: int = 0) -> np.ndarray:
    """(N,) bool: surface points within ``reach`` metres (scalar or (N,)) of a surface that stands
    on theirs: some segment along the point's surface, just above it (4 ray epsilons), meets a
    surface within ``reach`` (a concave corner between two walls, the foot of a box on a floor).

    positions, normals : (N, 3) m and unit normals (the lit side). ``directions`` segments per
    point, evenly spread and randomly turned per point.
    """
    N = len(positions)
    reach = np.broadcast_to(np.asarray(reach, np.float64), (N,))
    hit = np.zeros(N, bool)
    if N == 0:
        return hit
    rays = rays or _Rays(scene)
    rng = np.random.default_rng(seed)
    n = np.asarray(normals, np.float64)
    t, b = _frame(n)
    p = np.asarray(positions, np.float64) + 4.0 * rays.eps * n
    turn = rng.random(N) * 2 * np.pi / directions
    for k in range(directions):
        todo = np.flatnonzero(~hit & (reach > 0))
        if todo.size == 0:
            break
        ang = turn[todo] + 2 * np.pi * k / directions
        d = np.cos(ang)[:, None] * t[todo] + np.sin(ang)[:, None] * b[todo]
        hit[todo] = rays.occluded(p[todo], d, reach[todo])
    return hit


def pierced(scene: Scene, samples: TexelSamples, keep: np.ndarray, reach: float, rays: _Rays | None = None,
            directions: int = 8, seed: int = 0) -> np.ndarray:
    """(S,) bool: kept samples within ``reach`` metres of a line where another surface passes
    through theirs (a box sunk into the floor, a beam through a wall).

    From each sample, ``directions`` segments of length ``reach`` run along its surface (evenly
    spread, randomly turned per sample), once just above it and once just below it (4 ray
    epsilons off). A surface that passes through blocks the same direction on both sides, and
    the sample's own surface goes on beyond it (a short probe across the surface there finds the
    sample's own object). Not counted: a surface that stands on the sample's (a wall on a floor,
    a box resting on it: one side only) and a surface the sample's ends on (the side of a box
    resting on the floor: nothing of the box beyond the floor).
    """
    S = len(samples.texel)
    out = np.zeros(S, bool)
    idx = np.flatnonzero(keep)
    if idx.size == 0 or reach <= 0:
        return out
    rays = rays or _Rays(scene)
    rng = np.random.default_rng(seed)
    n = samples.normal[idx]
    t, b = _frame(n)
    lift = 4.0 * rays.eps
    p = samples.position[idx]
    own = scene.object_id[samples.triangle[idx]]
    turn = rng.random(idx.size) * 2 * np.pi / directions
    both = np.zeros(idx.size, bool)
    for k in range(directions):
        todo = np.flatnonzero(~both)
        if todo.size == 0:
            break
        ang = turn[todo] + 2 * np.pi * k / directions
        d = np.cos(ang)[:, None] * t[todo] + np.sin(ang)[:, None] * b[todo]
        tri, dist = rays.first_hit(p[todo] + lift * n[todo], d)
        up = (tri >= 0) & (dist < reach)
        sel, d, dist = todo[up], d[up], dist[up]
        if sel.size == 0:
            continue
        down = rays.occluded(p[sel] - lift * n[sel], d, np.full(sel.size, float(reach)))
        sel, d, dist = sel[down], d[down], dist[down]
        if sel.size == 0:
            continue
        # Does the sample's own surface go on beyond the blocker? Probe across it just past it.
        q = p[sel] + (dist + 4.0 * rays.eps)[:, None] * d + 2.0 * lift * n[sel]
        tri_q, dist_q = rays.first_hit(q, -n[sel])
        goes_on = (tri_q >= 0) & (dist_q < 4.0 * lift) & (scene.object_id[np.maximum(tri_q, 0)] == own[sel])
        both[sel[goes_on]] = True
    out[idx] = both
    return out


# ---------------------------------------------------------------------------------------------
# Filling and dilation
# ---------------------------------------------------------------------------------------------

_NEIGHBOURS = [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)]


def _shift(a, dy, dx, fill):
    """a shifted by (dy, dx) (out[y, x] = a[y - dy, x - dx]), ``fill`` where it moves in from outside."""
    out = np.full_like(a, fill)
    H, W = a.shape[:2]
    ys_d = slice(max(dy, 0), H + min(dy, 0))
    ys_s = slice(max(-dy, 0), H + min(-dy, 0))
    xs_d = slice(max(dx, 0), W + min(dx, 0))
    xs_s = slice(max(-dx, 0), W + min(-dx, 0))
    out[ys_d, xs_d] = a[ys_s, xs_s]
    return out


def dilate(image, filled, rings, region=None, chart=None):
    """Grow ``filled`` texels of ``image`` by ``rings`` 8-neighbour rings; returns (image, filled).

    image : (H, W, C) float. filled : (H, W) bool. region : (H, W) bool, only these texels may be
    filled (None: all). chart : (H, W) int, if given a texel takes only neighbours of its own chart.
    Each new texel is the mean of its filled neighbours.
    """
    image = image.copy()
    filled = filled.copy()
    for _ring in range(int(rings)):
        acc = np.zeros_like(image)
        cnt = np.zeros(filled.shape)
        for dy, dx in _NEIGHBOURS:
            f = _shift(filled, dy, dx, False)
            if chart is not None:
                f &= _shift(chart, dy, dx, -2) == chart
            acc += np.where(f[..., None], _shift(image, dy, dx, 0.0), 0.0)
            cnt += f
        new = ~filled & (cnt > 0)
        if region is not None:
            new &= region
        if not new.any():
            break
        image[new] = acc[new] / cnt[new, None]
        filled = filled | new
    return image, filled


def _lookup_support(xy, W, H, margin=0.0):
    """(H, W) bool: texels a bilinear lookup within ``margin`` texels of any point xy (N, 2) reads."""
    out = np.zeros(H * W, bool)
    for dy in (-2, -1, 0, 1):
        for dx in (-2, -1, 0, 1):
            i = np.floor(xy[:, 0]).astype(np.int64) + dx
            j = np.floor(xy[:, 1]).astype(np.int64) + dy
            ok = ((np.abs(xy[:, 0] - (i + 0.5)) < 1 + margin) & (np.abs(xy[:, 1] - (j + 0.5)) < 1 + margin)
                  & (i >= 0) & (i < W) & (j >= 0) & (j < H))
            out[j[ok] * W + i[ok]] = True
    return out.reshape(H, W)


def bilinear_support(layout: Unwrap, atlas_index: int, points_per_texel: int = 4, rng=None):
    """(H, W) bool: texels read by bilinear lookups at random points inside the image's triangles.

    A test helper and a check: ``points_per_texel`` random points per texel of triangle area.
    """
    rng = rng or np.random.default_rng(0)
    W, H = layout.atlases[atlas_index].width, layout.atlases[atlas_index].height
    rows = np.flatnonzero(layout.triangle_atlas == atlas_index)
    uv = layout.triangle_uv[rows] * [W, H]
    area = 0.5 * np.abs(np.cross(uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]))
    n = np.maximum(4, np.ceil(area * points_per_texel)).astype(np.int64)
    tri = np.repeat(np.arange(len(rows)), n)
    r1, r2 = rng.random(tri.size), rng.random(tri.size)
    s = np.sqrt(r1)
    bary = np.stack([1 - s, s * (1 - r2), s * r2], 1)
    p = np.einsum("sk,skd->sd", bary, uv[tri])
    x0 = np.floor(p[:, 0] - 0.5).astype(np.int64)
    y0 = np.floor(p[:, 1] - 0.5).astype(np.int64)
    support = np.zeros((H, W), bool)
    for dy in (0, 1):
        for dx in (0, 1):
            support[np.clip(y0 + dy, 0, H - 1), np.clip(x0 + dx, 0, W - 1)] = True
    return support


def bilinear_lookup(image, uv):
    """Bilinear samples (N, C) of ``image`` (H, W, C) at ``uv`` (N, 2) in [0, 1], edges clamped
    (Blender's Image Texture with extension 'EXTEND', interpolation 'Linear')."""
    H, W = image.shape[:2]
    x = uv[:, 0] * W - 0.5
    y = uv[:, 1] * H - 0.5
    x0 = np.floor(x).astype(np.int64)
    y0 = np.floor(y).astype(np.int64)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    xa, xb = np.clip(x0, 0, W - 1), np.clip(x0 + 1, 0, W - 1)
    ya, yb = np.clip(y0, 0, H - 1), np.clip(y0 + 1, 0, H - 1)
    return ((1 - fx) * (1 - fy) * image[ya, xa] + fx * (1 - fy) * image[ya, xb]
            + (1 - fx) * fy * image[yb, xa] + fx * fy * image[yb, xb])


# ---------------------------------------------------------------------------------------------
# Seams
# ---------------------------------------------------------------------------------------------

def seam_edges(scene: Scene, layout: Unwrap, atlas_index: int, max_angle_deg: float = 30.0):
    """Pairs of UV edges that are one 3-D edge over a smooth surface, cut apart in UV.

    Returns (uv_a (M, 2, 2), uv_b (M, 2, 2)) texel-coordinate end points of matching edges, where
    uv_a[m, k] and uv_b[m, k] are the same 3-D point. Edges match by vertex index (or by rounded
    position, so split vertices count too); only pairs whose face normals differ by less than
    ``max_angle_deg`` and whose UVs differ are seams.
    """
    W, H = layout.atlases[atlas_index].width, layout.atlases[atlas_index].height
    rows = np.flatnonzero(layout.triangle_atlas == atlas_index)
    if rows.size == 0:
        return np.zeros((0, 2, 2)), np.zeros((0, 2, 2))
    # Weld vertices by position so split vertices still match.
    corners = scene.corners[rows].reshape(-1, 3)
    q = np.round(corners / max(scene.diagonal, 1e-12) * 2 ** 20).astype(np.int64)
    _, vid = np.unique(q, axis=0, return_inverse=True)
    vid = vid.reshape(-1, 3)
    uv = layout.triangle_uv[rows] * [W, H]
    e_tri = np.repeat(np.arange(len(rows)), 3)
    e_k = np.tile(np.arange(3), len(rows))
    va, vb = vid[e_tri, e_k], vid[e_tri, (e_k + 1) % 3]
    lo, hi = np.minimum(va, vb), np.maximum(va, vb)
    flip = va > vb
    key = lo * (vid.max() + 1) + hi
    order = np.argsort(key, kind="stable")
    ks = key[order]
    same = np.flatnonzero(ks[1:] == ks[:-1])
    i, j = order[same], order[same + 1]
    # One seam candidate per pair of half-edges on the same 3-D edge.
    def ends(e):
        p0 = uv[e_tri[e], e_k[e]]
        p1 = uv[e_tri[e], (e_k[e] + 1) % 3]
        f = flip[e][:, None]
        return np.stack([np.where(f, p1, p0), np.where(f, p0, p1)], 1)
    ua, ub = ends(i), ends(j)
    na, nb = scene.normals[rows[e_tri[i]]], scene.normals[rows[e_tri[j]]]
    smooth = np.einsum("md,md->m", na, nb) >= np.cos(np.radians(max_angle_deg))
    cut = np.abs(ua - ub).max(axis=(1, 2)) > 1e-4
    sel = smooth & cut & (scene.object_id[rows[e_tri[i]]] == scene.object_id[rows[e_tri[j]]])
    return ua[sel], ub[sel]


def _bilinear_stencil(p, W, H):
    """Texel flat indices (N, 4) and weights (N, 4) of bilinear lookups at texel coordinates p (N, 2)."""
    x, y = p[:, 0] - 0.5, p[:, 1] - 0.5
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    fx, fy = x - x0, y - y0
    xs = [np.clip(x0, 0, W - 1), np.clip(x0 + 1, 0, W - 1)]
    ys = [np.clip(y0, 0, H - 1), np.clip(y0 + 1, 0, H - 1)]
    idx = np.stack([ys[0] * W + xs[0], ys[0] * W + xs[1], ys[1] * W + xs[0], ys[1] * W + xs[1]], 1)
    w = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], 1)
    return idx, w


def stitch_seams(image, confidence, uv_a, uv_b, strength=4.0, iterations=200):
    """Least-squares texel values that make both sides of each seam agree under bilinear lookup.

    Minimises sum_t c_t (x_t - x0_t)^2 + strength sum_s (bilinear_a(x) - bilinear_b(x))^2 over the
    texels the seams' lookups read, by conjugate gradients (the other texels stay fixed). Seam
    sample points are spaced at most half a texel apart.
    image : (H, W, C); confidence : (H, W) weights c_t (1 for evaluated texels, small for filled).
    Returns the new image and the RMS mismatch along the seams before and after.
    """
    H, W, C = image.shape
    if len(uv_a) == 0:
        return image, 0.0, 0.0
    # Sample each seam edge at points at most half a texel apart on either side.
    la = np.linalg.norm(uv_a[:, 1] - uv_a[:, 0], axis=1)
    lb = np.linalg.norm(uv_b[:, 1] - uv_b[:, 0], axis=1)
    n = np.maximum(2, np.ceil(2 * np.maximum(la, lb)).astype(np.int64) + 1)
    e = np.repeat(np.arange(len(uv_a)), n)
    t = (np.arange(e.size) - np.repeat(np.cumsum(n) - n, n)) / np.repeat(n - 1, n)
    pa = uv_a[e, 0] + t[:, None] * (uv_a[e, 1] - uv_a[e, 0])
    pb = uv_b[e, 0] + t[:, None] * (uv_b[e, 1] - uv_b[e, 0])
    ia, wa = _bilinear_stencil(pa, W, H)
    ib, wb = _bilinear_stencil(pb, W, H)
    cols = np.concatenate([ia, ib], 1)                       # (N, 8)
    vals = np.concatenate([wa, -wb], 1)
    var, local = np.unique(cols, return_inverse=True)        # the free texels
    local = local.reshape(cols.shape)
    flat = image.reshape(-1, C).astype(np.float64)
    x0 = flat[var]
    c = np.maximum(confidence.reshape(-1)[var].astype(np.float64), 1e-3)

    def residual(x):
        return np.einsum("nk,nkc->nc", vals, x[local])       # (N, C) mismatch per seam point

    def apply(x):
        # (diag(c) + strength D^T D) x
        r = residual(x)
        out = c[:, None] * x
        np.add.at(out, local.reshape(-1), (strength * vals[..., None] * r[:, None, :]).reshape(-1, C))
        return out

    before = float(np.sqrt(np.mean(residual(x0) ** 2)))
    rhs = c[:, None] * x0
    x = x0.copy()
    r = rhs - apply(x)
    p = r.copy()
    rs = (r * r).sum(0)
    for _ in range(int(iterations)):
        Ap = apply(p)
        alpha = rs / np.maximum((p * Ap).sum(0), 1e-300)
        x += alpha * p
        r -= alpha * Ap
        rs_new = (r * r).sum(0)
        if np.all(rs_new <= 1e-14 * np.maximum((rhs * rhs).sum(0), 1e-300)):
            break
        p = r + (rs_new / np.maximum(rs, 1e-300)) * p
        rs = rs_new
    after = float(np.sqrt(np.mean(residual(x) ** 2)))
    flat = flat.copy()
    flat[var] = np.maximum(x, 0.0)
    return flat.reshape(H, W, C).astype(image.dtype), before, after


# ---------------------------------------------------------------------------------------------
# The bake
# ---------------------------------------------------------------------------------------------

@dataclass
class Lightmap:
    """One baked image.

    image : (H, W, 3) float32, row 0 at v = 0. objects : object ids in it.
    kind : (H, W) uint8, how each texel got its value: 0 empty, 1 evaluated (covered), 2 evaluated
        at the chart's nearest point (touched, not covered), 3 carried from visible neighbours into a
        texel whose samples all lay inside geometry, 4 inside geometry and left black, 5 dilated
        padding. centre_inside : (H, W) bool (see TexelSamples). chart : (H, W) int.
    """

    image: np.ndarray
    objects: list
    kind: np.ndarray
    centre_inside: np.ndarray
    chart: np.ndarray


@dataclass
class LightmapResult:
    """Everything ``bake_lightmaps`` made: the layout, one Lightmap per image, stats and warnings."""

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

    def step(fraction, message):
        if cancel is not None and cancel():
            from .solve import Cancelled
            raise Cancelled(f"lightmap bake cancelled during: {message}")
        if progress is not None:
            progress(float(fraction), message)

    if incoming is None:
        from .gather import incoming_at as incoming
    try:
        import inspect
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
    rays = _Rays(scene, np.flatnonzero(scene.valid & scene.casts_shadows & ~scene.see_through)) \
        if settings.leak_fix else None
    timings.update(raster=0.0, leaks=0.0, evaluate=0.0, fill=0.0, seams=0.0)
    stats = dict(samples=0, dropped_inside=0, texels=0, seam_rms_before=[], seam_rms_after=[])
    lightmaps = []
    n_img = len(layout.atlases)
    for a, atlas in enumerate(layout.atlases):
        base = a / max(n_img, 1)
        W, H = atlas.width, atlas.height

        # Rasterise the image's triangles into texel subsamples.
        step(base, f"lightmap {a + 1}/{n_img}: rasterising {W}x{H}")
        t0 = time.perf_counter()
        smp = rasterize(scene, layout, a, settings.supersample, settings.footprint, settings.centre_triangle)
        timings["raster"] += time.perf_counter() - t0

        # Drop samples inside geometry and samples cut off from their texel's anchor.
        step(base + 0.1 / n_img, f"lightmap {a + 1}/{n_img}: leak tests")
        t0 = time.perf_counter()
        keep = fix_leaks(scene, smp, settings, rays)
        timings["leaks"] += time.perf_counter() - t0
        stats["dropped_inside"] += int(np.count_nonzero(~keep))
        stats["samples"] += int(keep.size)
        # Samples near an intersection line gather their indirect light instead of interpolating it.
        gather = np.zeros(keep.size, bool)
        element_size = getattr(getattr(solution, "settings", None), "element_size", None)
        if settings.leak_fix and settings.pierce_gather and not settings.final_gather and element_size:
            gather = pierced(scene, smp, keep, 2.0 * float(element_size), rays, seed=settings.seed)
        stats["pierced"] = stats.get("pierced", 0) + int(np.count_nonzero(gather))
        if settings.gap_gather and not settings.final_gather and element_size:
            near = keep.copy()
            # Two elements beyond the gap patch, at most four texels (coarse elements would take
            # half a room).
            reach = np.minimum(2.0 * float(element_size), 4.0 * smp.texel_size.reshape(-1)[smp.texel[keep]])
            near[keep] = near_gap(solution, smp.position[keep], smp.normal[keep], reach)
            stats["near_gap"] = stats.get("near_gap", 0) + int(np.count_nonzero(near & ~gather))
            gather |= near
        if settings.corner_gather and not settings.final_gather and settings.leak_fix:
            reach = settings.corner_reach * smp.texel_size.reshape(-1)[smp.texel]
            if element_size:
                reach = np.minimum(reach, float(element_size))
            todo = np.flatnonzero(keep & ~gather)
            corner = np.zeros(keep.size, bool)
            corner[todo] = near_corner(scene, smp.position[todo], smp.normal[todo], reach[todo], rays,
                                       seed=settings.seed)
            stats["near_corner"] = stats.get("near_corner", 0) + int(np.count_nonzero(corner))
            gather |= corner

        # Evaluate the kept samples: H per sample, in chunks so progress and cancel stay live.
        t0 = time.perf_counter()
        idx = np.flatnonzero(keep)
        values = np.zeros((idx.size, 3))
        chunk = 65536
        for s in range(0, idx.size, chunk):
            step(base + (0.2 + 0.7 * s / max(idx.size, 1)) / n_img,
                 f"lightmap {a + 1}/{n_img}: light at {idx.size:,} samples")
            sl = idx[s:s + chunk]
            out = np.zeros((sl.size, 3))
            fg = gather[sl]
            for part_mask, final in ((~fg, settings.final_gather), (fg, True)):
                if not part_mask.any():
                    continue
                sub = sl[part_mask]
                kwargs = dict(part="all", final_gather=final, direct_samples=settings.direct_samples)
                if final and settings.corner_detail > 0 and takes_detail:
                    kwargs["corner_detail"] = int(settings.corner_detail)
                pos, bary = smp.position[sub], smp.bary[sub]
                if final:
                    # Gathered samples step a few ray offsets into their triangle: on the foot line
                    # of a wall, rays towards the ground beyond it would graze the crack between them.
                    corners = scene.corners[smp.triangle[sub]]
                    bary = inset_bary(corners, bary, 8.0 * getattr(solution, "_offset", 0.0))
                    pos = np.einsum("nk,nkd->nd", bary, corners)
                if takes_triangles:
                    # Tell the evaluator which triangle each sample lies on (no probe ray needed).
                    kwargs.update(triangles=smp.triangle[sub], uv=bary[:, 1:])
                normals = smp.normal[sub]
                if settings.normal_maps and scene.textures is not None and scene.textures.has_normal_maps:
                    # Normal maps: the light per sample falls on the mapped normal (as Cycles' bake).
                    normals = scene.textures.shading_normals(smp.triangle[sub], smp.bary[sub], normals)
                out[part_mask] = incoming(solution, pos, normals, **kwargs)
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
        timings["evaluate"] += time.perf_counter() - t0

        # Average per texel.
        t0 = time.perf_counter()
        acc = np.zeros((H * W, 3))
        cnt = np.zeros(H * W)
        np.add.at(acc, smp.texel[idx], values)
        np.add.at(cnt, smp.texel[idx], 1.0)
        evaluated = cnt > 0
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
        timings["fill"] += time.perf_counter() - t0

        # Make both sides of each cut over a smooth surface agree.
        if settings.seam_fix:
            t0 = time.perf_counter()
            ua, ub = seam_edges(scene, layout, a, settings.seam_angle)
            if len(ua):
                conf = np.where(kind == KIND_COVERED, 1.0, 0.05)
                img, before, after = stitch_seams(img, conf, ua, ub)
                stats["seam_rms_before"].append(before)
                stats["seam_rms_after"].append(after)
            timings["seams"] += time.perf_counter() - t0

        stats["texels"] += int(np.count_nonzero(kind))
        lightmaps.append(Lightmap(img.astype(np.float32), list(atlas.objects), kind,
                                  smp.centre_inside, smp.texel_chart))
    step(1.0, "lightmaps done")
    stats["seconds"] = timings
    stats["estimate"] = est
    return LightmapResult(layout, lightmaps, stats, warnings)


# ---------------------------------------------------------------------------------------------
# Files
# ---------------------------------------------------------------------------------------------

def _oiio():
    import OpenImageIO as oiio
    return oiio


def write_exr(path, image, compression="zip", attributes=None):
    """Write ``image`` (H, W, C) float (row 0 at v = 0) as a half-float EXR, atomically.

    The file is written under a temporary name in the same folder and renamed over ``path`` only
    when complete, so a failed write leaves any previous file intact. Raises OSError on failure.
    attributes : {name: str} extra header attributes (e.g. who wrote the file), read back with
    ``read_exr_attributes``. No write time is recorded, so the same image gives the same bytes.
    """
    oiio = _oiio()
    image = np.ascontiguousarray(np.asarray(image, np.float32)[::-1])
    if image.ndim == 2:
        image = image[..., None]
    H, W, C = image.shape
    if not np.all(np.isfinite(image)):
        raise ValueError(f"write_exr: image has {int(np.count_nonzero(~np.isfinite(image)))} non-finite values")
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    tmp = os.path.join(folder, f".{os.path.basename(path)}.{os.getpid()}.tmp.exr")
    try:
        out = oiio.ImageOutput.create(tmp)
        if out is None:
            raise OSError(f"cannot create EXR writer for {tmp}: {oiio.geterror()}")
        spec = oiio.ImageSpec(W, H, C, "half")
        spec.attribute("compression", compression)
        spec.attribute("DateTime", "")      # no write time: the same image gives the same bytes
        for name, value in dict(attributes or {}).items():
            spec.attribute(str(name), str(value))
        if not out.open(tmp, spec):
            raise OSError(f"cannot open {tmp} for writing: {out.geterror()}")
        ok = out.write_image(image)
        out.close()
        if not ok:
            raise OSError(f"writing {tmp} failed: {out.geterror()}")
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    return path


def read_exr(path):
    """Read an image file as (H, W, C) float32 with row 0 at v = 0 (Blender's order)."""
    oiio = _oiio()
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise OSError(f"cannot read {path}: {oiio.geterror()}")
    try:
        data = inp.read_image("float")
    finally:
        inp.close()
    return np.ascontiguousarray(np.asarray(data, np.float32)[::-1])


def read_exr_attributes(path, names):
    """{name: str} of the header attributes ``names`` of an image file ('' for one not there).
    Raises OSError if the file cannot be read."""
    oiio = _oiio()
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise OSError(f"cannot read {path}: {oiio.geterror()}")
    try:
        spec = inp.spec()
        return {name: str(spec.get_string_attribute(name)) for name in names}
    finally:
        inp.close()


def tonemap(image, exposure=None):
    """8-bit sRGB preview (H, W, 3) uint8 of a linear image: scaled so the 99th percentile of the
    non-zero luminance maps to 0.8, Reinhard x / (1 + x) on the scaled value, then sRGB-encoded."""
    img = np.asarray(image, np.float64)[..., :3]
    if exposure is None:
        lum = img.mean(axis=2)
        nz = lum[lum > 0]
        p = float(np.percentile(nz, 99)) if nz.size else 1.0
        exposure = 0.8 * 4.0 / max(p, 1e-12)
    x = img * exposure
    x = x / (1.0 + x)
    srgb = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(np.maximum(x, 0), 1 / 2.4) - 0.055)
    return (np.clip(srgb, 0, 1) * 255 + 0.5).astype(np.uint8)


def write_png(path, image, exposure=None, scale=1):
    """Write a tone-mapped preview PNG of ``image`` (row 0 at v = 0; the PNG shows v up), atomically.

    scale : integer nearest-neighbour magnification so small lightmaps are visible.
    """
    oiio = _oiio()
    rgb = tonemap(image, exposure) if np.asarray(image).dtype != np.uint8 else np.asarray(image)
    if scale > 1:
        rgb = np.repeat(np.repeat(rgb, scale, axis=0), scale, axis=1)
    rgb = np.ascontiguousarray(rgb[::-1])
    H, W = rgb.shape[:2]
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    tmp = os.path.join(folder, f".{os.path.basename(path)}.{os.getpid()}.tmp.png")
    try:
        out = oiio.ImageOutput.create(tmp)
        if out is None:
            raise OSError(f"cannot create PNG writer for {tmp}: {oiio.geterror()}")
        if not out.open(tmp, oiio.ImageSpec(W, H, rgb.shape[2], "uint8")):
            raise OSError(f"cannot open {tmp}: {out.geterror()}")
        out.write_image(rgb)
        out.close()
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    return path


def write_lightmaps(result: LightmapResult, folder, basename="lightmap", png=False):
    """Write each image of ``result`` as ``<folder>/<basename>_<i>.exr`` (and a preview PNG if asked).

    Returns the list of EXR paths, one per atlas, in order.
    """
    paths = []
    for i, lm in enumerate(result.lightmaps):
        path = os.path.join(folder, f"{basename}_{i}.exr")
        write_exr(path, lm.image)
        if png:
            write_png(os.path.splitext(path)[0] + ".png", lm.image)
        paths.append(path)
    return paths
