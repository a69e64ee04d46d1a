"""Contact refinement: elements split along the lines where objects meet (the foot of a box on
a floor)."""

from __future__ import annotations

import numpy as np

from .. import formfactors as ffm
from .. import mesh as meshm
from .settings import _CONTACT_FRACTION, _CONTACT_MIN, SMALL_OBJECT_ELEMENTS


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
    (or 1000) are split in all (``estimate`` counts that). A level that would pass that bound
    splits its share of what is left (the rest over the levels to come), its leaves coarsest
    against the smaller of the two objects first (size over that object's size: the tray under
    a row of 8 cm boxes before the feet of a chair), and a warning says so: the lines where the
    light changes most within an element are the ones resolved.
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
            # a buried leaf only if it is larger than the object over its centre: then most of
            # it lies outside (a 19 cm floor element under a 5 cm cube).
            other = obj_size[scene.object_id[tri]]
            smaller = np.minimum(own[rows], other)
            ok = (dist < size[rows]) & (smaller < small_object) & (live[rows] | (size[rows] > other))
            need[rows[ok]] = size[rows[ok]] / smaller[ok]
            return ok

        # A random turn per leaf, so the rays spread evenly round the centre.
        turn = rng.random(len(leaves)) * 2 * np.pi / directions
        hit = ffm.along_surface(caster_all, el.centroid[leaves], el.normal[leaves], offset, accept, directions,
                                turn)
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
