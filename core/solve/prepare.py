"""The solve's first stage, which the estimate shares: the mesh scene (coplanar triangles
merged), its two ray scenes, its active triangle sides and, for a hierarchical solve, the tree
over them. The estimate's probe runs on exactly what the solve will use, and the solve takes
it over instead of making it again."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..hierarchy.tree import Hierarchy
from ..merge import merge_coplanar
from .settings import _MERGE_MAX_TRIANGLES
from .sides import _active_sides, ray_casters

# The streams of the mesh probes and of the tree's cluster samples: fixed, so that one scene gets
# the same sides, mesh and tree whatever the seed (solutions with different seeds compare element
# by element), and whether or not an estimate made them first.
MESH_SEED = 0x5EED
TREE_SEED = 0x7EE


@dataclass
class Prepared:
    """What ``prepare`` made. scene: the mesh scene (the input with coplanar triangles merged,
    or the input itself); cmap: the merge's map back to the input (None: not merged); caster,
    caster_all: ``sides.ray_casters`` of the mesh scene; tris (S,), signs (S,): its active sides;
    skipped: back sides left out; mesh_rng: the mesh probes' stream as the sides left it (the
    two-level mesh draws on from there); _tree: the ``Hierarchy`` over the sides once ``tree()``
    has built it, else None."""

    scene: object
    cmap: object
    caster: object
    caster_all: object
    tris: np.ndarray
    signs: np.ndarray
    skipped: int
    mesh_rng: np.random.Generator
    _tree: Hierarchy | None = None

    def tree(self) -> Hierarchy:
        """The hierarchy over the sides, built on first use (its nodes beyond it are the splits
        of whoever used it since: ``Hierarchy.truncate`` takes them back)."""
        if self._tree is None:
            self._tree = Hierarchy.build(self.scene, self.tris, self.signs, np.random.default_rng(TREE_SEED))
        return self._tree


def kept(scene, make: bool = True) -> dict:
    """{repr(settings): Prepared} that estimates of ``scene`` keep for its solves. Held by the
    scene object itself, so it goes with the scene (a bake refused or cancelled after its
    estimate keeps nothing alive: a module-level cache would hold the scene, which an unmerged
    mesh scene is, and its ray scenes and tree, for good). make False: an empty dict, not
    stored, where the scene keeps none."""
    if make:
        return scene.__dict__.setdefault("_prepared", {})
    return scene.__dict__.get("_prepared", {})


def prepare(scene, s, pg=None, keep=False) -> Prepared:
    """The first stage of a solve of ``scene`` with validated settings ``s``: merge (where
    ``s.merge_coplanar`` and the scene has at most settings._MERGE_MAX_TRIANGLES), ray scenes, active
    sides. keep : True (the estimate) keeps it for the next call with the same scene and
    settings (``kept``); a call with keep False (the solve) takes a kept one over (once) or
    makes its own. pg : the solve's progress, or None."""
    key = repr(s)
    store = kept(scene, make=False)
    if key in store:
        return store[key] if keep else store.pop(key)
    cmap = None
    mesh_scene = scene
    if s.merge_coplanar and scene.T <= _MERGE_MAX_TRIANGLES:
        if pg is not None:
            pg.report(0.0, "merging coplanar triangles")
        merged, cmap = merge_coplanar(scene)
        if merged.T < scene.T:
            mesh_scene = merged
        else:
            cmap = None
    if pg is not None:
        pg.report(0.0, "building ray-tracing scenes")
    # Ray scenes: occluders (shadow casters) and everything that can be seen (probes, hemicube).
    caster, caster_all = ray_casters(mesh_scene, s)
    # Active sides: back sides only where light can reach them.
    mesh_rng = np.random.default_rng(MESH_SEED)
    tris, signs, skipped = _active_sides(mesh_scene, caster_all, caster, mesh_rng)
    out = Prepared(mesh_scene, cmap, caster, caster_all, tris, signs, skipped, mesh_rng)
    if keep:
        kept(scene)[key] = out
    return out
