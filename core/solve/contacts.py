"""Contact refinement: elements split along the lines where objects meet (the foot of a box on
a floor)."""

from __future__ import annotations

import numpy as np

from .. import formfactors as ffm
from .. import mesh as meshm
from .settings import _CONTACT_FRACTION, _CONTACT_MIN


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
