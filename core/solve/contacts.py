"""Contact refinement: elements split along the lines where objects meet (the foot of a box on
a floor)."""

from __future__ import annotations

import numpy as np

from .. import formfactors as ffm
from .. import mesh as meshm
from .settings import _CONTACT_FRACTION, _CONTACT_MIN, SMALL_OBJECT_ELEMENTS

# Partly covered leaves are split this many levels (each a quarter of the area): the leaf's
# visible strip then carries its own light; deeper levels only resolve a penumbra as wide as
# the cover's height (a millimetre), which no receiver of the strip tells apart.
_COVER_LEVELS = 2
# A surface within this share of a leaf's size over a point of it covers that point.
_COVER_HEIGHT = 0.25


def _refine_contacts(scene, mesh, caster_all, levels, offset, rng, element_size, directions=8,
                     warnings=None):
    """Split leaf elements along contact lines, ``levels`` times; returns how many were split.

    A leaf is split when one of ``directions`` rays from its centre along its surface, lifted 4
    offsets off it, meets a surface within its size (longest edge) and one of the two objects is
    smaller than 3 element sizes (a 5 cm cube on a floor: its faces and the floor round it; not a
    room's own corners). Its children are tested again at their own size on the next level, so
    the refinement narrows towards the line. A buried leaf is split where it straddles what buries
    it (``_straddling``: some of its four child centres are buried, some not): buried whole it
    shows no light, though the objects beside it see its outer part (at HIGH on the proximity
    case a 19 cm floor element west of a 5 cm cube had its centre under it, and the cube's foot
    read 5x Cycles; issue 15's crate on a mat's edge saw two such pieces of mat and read 4.3 %
    dark); the caller buries the children again. At most a tenth of the leaves
    (or 1000) are split in all (``estimate`` counts that). A level that would pass that bound
    splits its share of what is left (the rest over the levels to come), its leaves coarsest
    against the smaller of the two objects first (size over that object's size: the tray under
    a row of 8 cm boxes before the feet of a chair), and a warning says so: the lines where the
    light changes most within an element are the ones resolved.

    A live leaf part of which lies under a surface close over it (``_partly_covered``: a tray
    1 mm over a table, a rug on a floor; one of the two objects small) is split too, on the first
    ``_COVER_LEVELS`` levels and before the others within the bound: rays along the surface pass
    under such a cover, and the leaf's mean, dark where it is covered, is the light its visible
    strip shows the objects beside it (boxes standing on a tray gathered the table beyond the
    tray's edge at 0.66 of its light, and read 2-4 % dark).
    """
    total = 0
    if int(levels) <= 0:
        return 0
    # Each object's size (its bounding box diagonal), and what counts as small: 3 element sizes.
    obj_size = scene.object_sizes
    small_object = SMALL_OBJECT_ELEMENTS * element_size
    budget = max(int(_CONTACT_FRACTION * len(mesh.leaves)), _CONTACT_MIN)
    capped = False
    for level in range(int(levels)):
        leaves = mesh.leaves
        if leaves.size == 0:
            break
        el = mesh.elements
        size = meshm.longest_edge(el.vertices[leaves])
        own = obj_size[scene.object_id[el.tri[leaves]]]
        live = mesh.element_live[leaves]

        need = np.zeros(len(leaves))

        def accept(rows, tri, dist):
            # Within the leaf's size, and one of the two objects small against the elements (a
            # room's own corners are resolved by its elements and the lightmap's corner gather);
            # live leaves only (buried ones that reach out from under their cover: below).
            other = obj_size[scene.object_id[tri]]
            smaller = np.minimum(own[rows], other)
            ok = (dist < size[rows]) & (smaller < small_object) & live[rows]
            need[rows[ok]] = size[rows[ok]] / smaller[ok]
            return ok

        # A random turn per leaf, so the rays spread evenly round the centre.
        turn = rng.random(len(leaves)) * 2 * np.pi / directions
        hit = ffm.along_surface(caster_all, el.centroid[leaves], el.normal[leaves], offset, accept, directions,
                                turn)
        # Partly covered: a surface lies close over part of the leaf (a tray 1 mm over a table).
        # Rays along the surface pass under such a cover, and the leaf's mean light, dark where
        # it is covered, is what its visible part shows to the objects near it.
        if level < _COVER_LEVELS:
            covered, over = _partly_covered(scene, el.vertices[leaves], el.normal[leaves], size, caster_all, offset)
            new = covered & ~hit & live & (np.minimum(own, over) < small_object)
            need[new] = np.inf          # first within the bound: a few leaves, two levels
            hit |= new
        # Straddling: a buried leaf that reaches out from under what buries it (its centre under
        # a crate, a corner beside it). Buried whole it shows no light, though the crate's faces
        # see its outer part; split, its children are buried or not on their own.
        dead = np.flatnonzero(~live & ~hit)
        if dead.size:
            straddles, over = _straddling(scene, mesh, leaves[dead], caster_all, rng, offset)
            smaller = np.minimum(own[dead], over)
            pick = straddles & (smaller < small_object)
            new = dead[pick]
            need[new] = size[new] / smaller[pick]
            hit[new] = True
        if not hit.any():
            break
        split = np.flatnonzero(hit)
        if total + split.size > budget:
            # This level's share of what the bound leaves, the coarsest against their objects first.
            share = (budget - total) // (int(levels) - level)
            split = split[np.argsort(-need[split], kind="stable")[:share]]
            capped = True
        if split.size == 0:
            break
        meshm.split_elements(scene, mesh, leaves[split])
        total += int(split.size)
    if capped and warnings is not None:
        warnings.append(f"contact refinement reached its bound ({total} of {len(mesh.leaves)} elements split, "
                        f"the coarsest against the objects they meet first; a scene of many small objects: "
                        f"lower contact_levels or the element size)")
    return total


def _partly_covered(scene, V, n, size, caster_all, offset):
    """((W,) bool, (W,) m): leaves (corners V (W, 3, 3) m, unit normals n (W, 3), their lit side;
    size (W,) m, their longest edge) over some but not all of whose four child centres a surface
    lies within ``_COVER_HEIGHT`` of the leaf's size, along the normal (rays lifted 4 ``offset``
    off the leaf), that is not emissive (a light close under a ceiling has the gap cuts); and the
    size (bounding-box diagonal, m) of the covering object (inf where none)."""
    W = len(V)
    if W == 0:
        return np.zeros(0, bool), np.zeros(0)
    centres = meshm.children(V).mean(axis=1).reshape(W, 4, 3)
    nn = np.repeat(n, 4, axis=0)
    tri, dist = caster_all.intersect(centres.reshape(-1, 3) + 4.0 * offset * nn, nn)
    close = (tri >= 0) & (dist < _COVER_HEIGHT * np.repeat(size, 4))
    close[close] &= scene.emission[tri[close]].max(axis=1) <= 0
    close = close.reshape(W, 4)
    some = close.any(axis=1)
    over = np.full(W, np.inf)
    rows, k = np.nonzero(close)
    np.minimum.at(over, rows, scene.object_sizes[scene.object_id[tri.reshape(W, 4)[rows, k]]])
    return some & ~close.all(axis=1), over


def _straddling(scene, mesh, leaves, caster_all, rng, offset):
    """((B,) bool, (B,) m): buried ``leaves`` (B,) some but not all of whose four child centres are
    buried (``mesh.buried_points``), and the size (bounding-box diagonal) of the object over each
    leaf's centre (the first surface along its normal, lifted 4 ``offset`` m; inf where none)."""
    el = mesh.elements
    B = len(leaves)
    if B == 0:
        return np.zeros(0, bool), np.zeros(0)
    centres = meshm.children(el.vertices[leaves]).mean(axis=1)                # (4B, 3)
    nn = np.repeat(el.normal[leaves], 4, axis=0)
    buried = meshm.buried_points(mesh, caster_all, rng, offset, np.repeat(el.tri[leaves], 4), centres, nn,
                                 scene=scene).reshape(B, 4)
    tri, _ = caster_all.intersect(el.centroid[leaves] + 4.0 * offset * el.normal[leaves], el.normal[leaves])
    over = np.where(tri >= 0, scene.object_sizes[scene.object_id[np.maximum(tri, 0)]], np.inf)
    return buried.any(axis=1) & ~buried.all(axis=1), over
