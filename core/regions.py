"""Lightmap regions for objects that share one mesh (linked duplicates): one UV layout of the mesh,
one region of the atlas per object. Pure NumPy; never imports bpy.

A mesh's lightmap UV map is one set of UVs for every object that uses the mesh, so objects that
share a mesh cannot each have their own charts in it. Instead the mesh is laid out once, in its own
unit square (the *unit layout*: what the mesh's UV map holds), and every object using it gets a
rectangle of the atlas of the same size in texels, its *region*: ``atlas uv = unit uv * scale +
offset``, with (scale, offset) per object (engines store the same "lightmap scale-offset" per
renderer; in Blender a custom property of the object, read by an Attribute node of type Object).
Each object's region is baked with its own triangles, so each gets the light where it stands.

Objects that do not share a mesh keep their xatlas packing (their atlas UV is their mesh UV, scale
1, offset 0); in an image that also holds regions, that packing is one more rectangle.

Instances of a collection (an *instance set*: several instancers, each placing the same member
objects) take two steps, since a shader sees one value per object and one per instancer: the
members are packed once into a *tile* (each member's region of the tile: its *member region*,
an Object attribute), and every instancer gets a tile of the atlas (its *tile region*, an Instancer
attribute): ``atlas uv = (unit uv * member scale + member offset) * tile scale + tile offset``.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .lightmap.atlas import AtlasLayout, Unwrap, unwrap
from .lightmap.settings import LightmapSettings, _name, baked_objects
from .scene import Scene


@dataclasses.dataclass
class SharedLayout:
    """What ``unwrap_shared`` returns (it also unpacks as ``unwrap, regions``).

    unwrap : the Unwrap (atlas UVs of every baked triangle).
    regions : {object id: (4,) (scale u, v, offset u, v)}: the region of the atlas of each object of
        a duplicate group or instance set; its triangles' unit UV is ``(uv - offset) / scale``.
    member_regions : {(instance set, member): (4,)}: each member's region of its set's tile.
    tile_regions : {(instance set, instancer): (4,)}: each instancer's tile in the atlas.
    """

    unwrap: Unwrap
    regions: dict
    member_regions: dict = dataclasses.field(default_factory=dict)
    tile_regions: dict = dataclasses.field(default_factory=dict)

    def __iter__(self):
        return iter((self.unwrap, self.regions))


def _shelf_pack(sizes, max_side):
    """Place rectangles (w, h) on shelves, tallest first. Returns (positions (n, 2) int, width, height).

    The shelf width is the widest rectangle or the side of a square of the total area (x 1.1),
    whichever is larger, capped to ``max_side`` when possible."""
    sizes = np.asarray(sizes, np.int64).reshape(-1, 2)
    area = float(np.sum(sizes[:, 0] * sizes[:, 1]))
    limit = int(max(sizes[:, 0].max(), np.ceil(np.sqrt(area) * 1.1)))
    limit = max(int(sizes[:, 0].max()), min(limit, int(max_side)))
    order = np.argsort(-sizes[:, 1], kind="stable")
    pos = np.zeros_like(sizes)
    x = y = shelf_h = width = 0
    for i in order:
        w, h = sizes[i]
        if x > 0 and x + w > limit:
            y += shelf_h
            x = shelf_h = 0
        pos[i] = (x, y)
        x += w
        shelf_h = max(shelf_h, h)
        width = max(width, x)
    return pos, int(width), int(y + shelf_h)


def _groups(objects, settings, duplicates):
    """Which objects share an image: union of the atlas groups (or everything with a shared atlas)
    and the duplicate groups (a mesh's one UV map shows one image per material)."""
    parent = {o: o for o in objects}

    def find(a):
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    linked = [list(objects)] if settings.shared_atlas else [list(g) for g in settings.atlas_groups or ()]
    for g in linked + [list(g) for g in duplicates]:
        g = [o for o in g if o in parent]
        for o in g[1:]:
            parent[find(o)] = find(g[0])
    out = {}
    for o in objects:
        out.setdefault(find(o), []).append(o)
    return list(out.values())


def unwrap_shared(scene: Scene, settings: LightmapSettings, duplicates, names=None, polygons=None,
                  mirrored=(), unwrapper=unwrap, instance_sets=()) -> SharedLayout:
    """``lightmap.unwrap`` with one region per object for objects that share a mesh.

    duplicates : sequence of sequences of object ids; each lists objects whose triangles are the
        same mesh (same count, same order: row k of each is the same mesh triangle) in different
        places. The first is the *leader*: the mesh is unwrapped on its triangles, at its density.
    mirrored : object ids whose triangles list the mesh's corners in reverse order (a mirrored
        transform flips the winding): their corner UVs are the leader's reversed (or the other way).
    instance_sets : sequence of instance sets; each a sequence (one per instancer) of sequences (one
        per member) of object ids (-1 where that instancer has no such member). Column j lists the
        objects that are member j's mesh: the same mesh triangles, as for ``duplicates``.
    Returns (Unwrap, regions): ``regions`` {object id: (4,) float (scale u, scale v, offset u,
        offset v)} for every object of a duplicate group (``Unwrap.triangle_uv`` of its rows is
        already the atlas UV; its unit UV is ``(uv - offset) / scale``). Objects in no group are
        laid out as ``unwrap`` does. Every image stays within ``settings.max_resolution``: the
        densities of its objects are lowered until it fits (a warning says so).
    """
    objects = baked_objects(scene, settings)
    present = set(objects)

    def same_mesh(g):
        return len({int(np.count_nonzero(scene.object_id == o)) for o in g}) == 1

    sets = []
    for tiles in instance_sets:
        tiles = [[int(o) if int(o) in present else -1 for o in row] for row in tiles]
        columns = [[row[j] for row in tiles if row[j] >= 0] for j in range(len(tiles[0]) if tiles else 0)]
        if tiles and all(columns) and all(same_mesh(c) for c in columns):
            sets.append(tiles)
    in_sets = {o for tiles in sets for row in tiles for o in row if o >= 0}
    dups = []
    for g in duplicates:
        g = [int(o) for o in g if int(o) in present and int(o) not in in_sets]
        if len(g) > 1 and same_mesh(g):
            dups.append(g)
    # Each member of an instance set is a duplicate group too (its column), laid out once.
    set_columns = [[[row[j] for row in tiles if row[j] >= 0] for j in range(len(tiles[0]))] for tiles in sets]
    dups_all = dups + [c for cols in set_columns for c in cols]
    if not dups_all:
        return SharedLayout(unwrapper(scene, settings, names, polygons), {})
    sets_info = [(tiles, [c[0] for c in cols]) for tiles, cols in zip(sets, set_columns)]
    dups = dups_all
    followers = {o for g in dups for o in g[1:]}
    leaders = {g[0]: g for g in dups}
    groups = _groups(objects, settings, dups + [[o for row in tiles for o in row if o >= 0] for tiles, _ in sets_info])
    densities = dict(settings.object_texels_per_meter)
    warnings = []
    for _attempt in range(6):
        # Unwrap everything but the followers: each leader alone (its unit layout), the rest in
        # the groups they share an image with.
        base_groups = [tuple(o for o in g if o not in followers and o not in leaders) for g in groups]
        st = dataclasses.replace(settings, shared_atlas=False, object_texels_per_meter=densities,
                                 atlas_groups=tuple(b for b in base_groups if len(b) > 1),
                                 objects=tuple(o for o in objects if o not in followers))
        base = unwrapper(scene, st, names, polygons)
        result, regions, too_big, extra = _compose(scene, base, groups, leaders, followers, settings,
                                                   {int(o) for o in mirrored}, sets_info)
        if not too_big:
            break
        # Lower the densities of the objects of the images that did not fit, and try again.
        for members, factor in too_big:
            for o in members:
                densities[o] = densities.get(o, settings.density(o)) * factor
        who = ", ".join(_name(names, m[0]) for m, _ in too_big)
        warnings = [f"{who}: the image of its linked duplicates would exceed {settings.max_resolution} px; "
                    f"their texel density was lowered to fit"]
    result.warnings = list(base.warnings) + warnings
    return SharedLayout(result, regions, *extra)


def _compose(scene, base, groups, leaders, followers, settings, mirrored, sets_info=()):
    """Build each group's image from the base unwrap: its objects' xatlas packing (one rectangle),
    one copy of each leader's unit layout per object of its duplicate group, and one tile per
    instancer of each instance set. Returns (Unwrap, regions, too_big [(group, factor)],
    (member_regions, tile_regions))."""
    member_regions, tile_regions = {}, {}
    T = scene.T
    tri_atlas = np.full(T, -1, np.int64)
    tri_uv = np.zeros((T, 3, 2), np.float64)
    tri_chart = np.full(T, -1, np.int64)
    atlases, object_atlas, regions, too_big = [], {}, {}, []
    used = dict(base.texels_per_meter)
    chart_base = 0
    handled = set()
    max_side = settings.max_resolution
    rows_of = {}

    def rows(o):
        if o not in rows_of:
            rows_of[o] = np.flatnonzero(scene.object_id == o)
        return rows_of[o]

    set_leads = {lead for _tiles, leads in sets_info for lead in leads}
    for g in groups:
        group_leaders = [o for o in g if o in leaders and o not in set_leads]
        group_sets = [k for k, (_tiles, leads) in enumerate(sets_info) if leads[0] in g]
        if not group_leaders and not group_sets:
            continue
        # Rectangles: the base images of the group's other objects, then one tile per duplicate.
        rects = []                     # (kind, payload, w, h)
        others = [o for o in g if o not in leaders and o not in followers]
        base_images = sorted({int(base.object_atlas[o]) for o in others if o in base.object_atlas}
                             | {int(a) for o in others for a in np.unique(base.triangle_atlas[rows(o)]) if a >= 0})
        for a in base_images:
            rects.append(("base", a, base.atlases[a].width, base.atlases[a].height))
        for lead in group_leaders:
            a = base.object_atlas.get(lead)
            if a is None:
                continue
            for member in leaders[lead]:
                rects.append(("tile", (lead, member), base.atlases[a].width, base.atlases[a].height))
        # Instance sets: the members packed into one tile, one tile per instancer.
        packed = {}
        for k in group_sets:
            tiles, leads = sets_info[k]
            sizes = [(base.atlases[base.object_atlas[lead]].width, base.atlases[base.object_atlas[lead]].height)
                     for lead in leads]
            ppos, TW, TH = _shelf_pack(sizes, max_side)
            packed[k] = (sizes, ppos, TW, TH)
            for j, (w, h) in enumerate(sizes):
                member_regions[(k, j)] = np.array([w / TW, h / TH, ppos[j][0] / TW, ppos[j][1] / TH])
            for i in range(len(tiles)):
                rects.append(("set", (k, i), TW, TH))
        pos, AW, AH = _shelf_pack([(r[2], r[3]) for r in rects], max_side)
        if max(AW, AH) > max_side:
            too_big.append((g, 0.97 * max_side / max(AW, AH)))
        index = len(atlases)
        atlases.append(AtlasLayout(AW, AH, []))
        for (kind, payload, w, h), (x, y) in zip(rects, pos):
            scale = np.array([w / AW, h / AH])
            offset = np.array([x / AW, y / AH])
            if kind == "base":
                src = np.flatnonzero(base.triangle_atlas == payload)
                tri_uv[src] = base.triangle_uv[src] * scale + offset
                tri_atlas[src] = index
                tri_chart[src] = base.triangle_chart[src] + chart_base
                chart_base = max(chart_base, int(tri_chart[src].max()) + 1) if src.size else chart_base
                for o in base.atlases[payload].objects:
                    object_atlas[o] = index
                    atlases[index].objects.append(o)
                    handled.add(o)
                continue
            if kind == "set":
                k, i = payload
                tiles, leads = sets_info[k]
                sizes, ppos, TW, TH = packed[k]
                tile_regions[(k, i)] = np.array([TW / AW, TH / AH, x / AW, y / AH])
                for j, member in enumerate(tiles[i]):
                    if member >= 0:
                        w, h = sizes[j]
                        px, py = ppos[j]
                        chart_base = _place(scene, base, rows, leads[j], member, np.array([w / AW, h / AH]),
                                            np.array([(x + px) / AW, (y + py) / AH]), index, mirrored, tri_uv,
                                            tri_atlas, tri_chart, chart_base, regions)
                        object_atlas[member] = index
                        atlases[index].objects.append(member)
                        used[member] = used.get(leads[j], settings.density(leads[j]))
                        handled.add(member)
                continue
            lead, member = payload
            chart_base = _place(scene, base, rows, lead, member, scale, offset, index, mirrored, tri_uv, tri_atlas,
                                tri_chart, chart_base, regions)
            object_atlas[member] = index
            atlases[index].objects.append(member)
            used[member] = used.get(lead, settings.density(lead))
            handled.add(member)
    # Images without duplicates: as the base unwrap made them.
    remap = {}
    for a, atlas in enumerate(base.atlases):
        if all(o in handled for o in atlas.objects):
            continue
        remap[a] = len(atlases)
        atlases.append(AtlasLayout(atlas.width, atlas.height, [o for o in atlas.objects if o not in handled]))
    for a, new in remap.items():
        src = np.flatnonzero(base.triangle_atlas == a)
        tri_uv[src] = base.triangle_uv[src]
        tri_atlas[src] = new
        tri_chart[src] = base.triangle_chart[src] + chart_base
    if remap:
        chart_base = int(tri_chart.max()) + 1
    for o, a in base.object_atlas.items():
        if o not in handled and a in remap:
            object_atlas[o] = remap[a]
    return (Unwrap(atlases, tri_atlas, tri_uv, tri_chart, object_atlas, used, []), regions, too_big,
            (member_regions, tile_regions))


def _place(scene, base, rows, lead, member, scale, offset, index, mirrored, tri_uv, tri_atlas, tri_chart,
           chart_base, regions):
    """Put ``member``'s triangles into image ``index`` at the leader's unit layout x scale + offset;
    returns the next free chart id."""
    lr, mr = rows(lead), rows(member)
    ok = base.triangle_atlas[lr] >= 0
    if member != lead:
        ok &= scene.valid[mr] & scene.receives_light[mr]
    src, dst = lr[ok], mr[ok]
    unit = base.triangle_uv[src]
    if (member in mirrored) != (lead in mirrored):
        unit = unit[:, ::-1]
    tri_uv[dst] = unit * scale + offset
    tri_atlas[dst] = index
    if src.size:
        charts = base.triangle_chart[src]
        tri_chart[dst] = charts - charts.min() + chart_base
        chart_base = int(tri_chart[dst].max()) + 1
    regions[member] = np.r_[scale, offset]
    return chart_base
