"""Unwrap: where every triangle lies in which lightmap image.

``unwrap`` makes charts with xatlas at the settings' texel density (one image per object, per
atlas group, or shared) and keeps Blender's polygons whole in one chart (``_keep_polygons_whole``);
``unwrap_from_uvs`` lays out UVs the user made. Both return an ``Unwrap``: per-triangle UVs
(T, 3, 2) in [0, 1], the image and chart of each triangle, the images' sizes. xatlas is imported
when ``unwrap`` runs, so a bake on the user's own UVs does not load it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..scene import Scene
from .settings import LightmapSettings, _name, baked_objects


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
