"""Cycles' own Diffuse bake, per object, into float arrays: the reference we compare against.

Runs inside the bpy module (or a real Blender). ``bake_diffuse`` bakes every requested mesh
object with ``bpy.ops.object.bake(type='DIFFUSE')``, Direct + Indirect (+ Color if asked), into a
fresh float image per object on the given UV map, and returns the texels as (H, W, 3) float32
arrays (row 0 is the **bottom** of the image, as Blender stores it; texel (i, j) has its centre at
u = (j + 0.5) / W, v = (i + 0.5) / H), a coverage mask per object and the seconds spent inside
the bake calls only (scene setup and image read-back are not timed).

Units: without Color the value is H = irradiance / pi, the light a white diffuse surface
reflects, in Blender's emission units (Emission Color x Strength); with Color it is albedo x H.

Example (bpy module)::

    from bench.cycles_bake import bake_diffuse
    res = bake_diffuse(blend_path="sample_blends/cornell_box.blend", uv_map="Lightmap",
                       resolution=64, samples=1024)
    res.images["Floor"]   # (64, 64, 3) float32
    res.seconds           # wall time inside bpy.ops.object.bake
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

# Texels the bake never wrote keep this value; with margin 0 that is exactly the uncovered ones.
_SENTINEL = -12345.0


@dataclass
class BakeResult:
    """What ``bake_diffuse`` returns.

    images : dict object name -> (H, W, 3) float32, the baked value (row 0 = bottom).
    masks : dict object name -> (H, W) bool, texels covered by the object's UV triangles.
    seconds : float, wall time of the bake calls only.
    settings : dict, the Cycles settings used (for the record).
    """

    images: dict = field(default_factory=dict)
    masks: dict = field(default_factory=dict)
    seconds: float = 0.0
    settings: dict = field(default_factory=dict)


def _resolution_of(resolution, name):
    """(W, H) for an object from an int, a (W, H) pair, or a dict name -> either."""
    if isinstance(resolution, dict):
        resolution = resolution[name]
    if isinstance(resolution, (int, np.integer)):
        return int(resolution), int(resolution)
    w, h = resolution
    return int(w), int(h)


def configure_cycles(scene, *, samples, clamp_direct=0.0, clamp_indirect=0.0, adaptive=False,
                     adaptive_threshold=0.01, max_bounces=None, diffuse_bounces=None, threads=None,
                     seed=0, filter_width=None):
    """Set the Cycles render settings a bake uses; return them as a dict for the record.

    samples : int >= 1, samples per texel. clamp_* : 0 = off (Cycles' defaults 0 / 10 bias a
    reference). adaptive : Cycles adaptive sampling (off for references). max_bounces /
    diffuse_bounces : None keeps the scene's. threads : None = all cores, else that many.
    filter_width : pixel filter width in texels (Cycles jitters bake samples inside the texel by
    this filter, Blackman-Harris 1.5 by default); 0.01 makes every sample the texel centre.
    None keeps the scene's.
    """
    scene.render.engine = "CYCLES"
    cy = scene.cycles
    cy.device = "CPU"
    cy.samples = int(samples)
    cy.use_adaptive_sampling = bool(adaptive)
    cy.adaptive_threshold = float(adaptive_threshold)
    cy.sample_clamp_direct = float(clamp_direct)
    cy.sample_clamp_indirect = float(clamp_indirect)
    cy.seed = int(seed)
    if hasattr(cy, "use_denoising"):
        cy.use_denoising = False
    if filter_width is not None:
        cy.filter_width = max(0.01, float(filter_width))
    if max_bounces is not None:
        cy.max_bounces = int(max_bounces)
    if diffuse_bounces is not None:
        cy.diffuse_bounces = int(diffuse_bounces)
    if threads is None:
        scene.render.threads_mode = "AUTO"
    else:
        scene.render.threads_mode = "FIXED"
        scene.render.threads = int(threads)
    return dict(samples=cy.samples, adaptive=cy.use_adaptive_sampling,
                adaptive_threshold=cy.adaptive_threshold, clamp_direct=cy.sample_clamp_direct,
                clamp_indirect=cy.sample_clamp_indirect, max_bounces=cy.max_bounces,
                diffuse_bounces=cy.diffuse_bounces, threads=scene.render.threads, seed=cy.seed,
                filter_width=cy.filter_width, filter_type=cy.pixel_filter_type)


def _ensure_material(ob):
    """Give an object without materials a plain white diffuse one (Cycles bakes nothing without)."""
    import bpy

    if len(ob.material_slots) == 0 or all(s.material is None for s in ob.material_slots):
        mat = bpy.data.materials.new(f"{ob.name}_bake_white")
        if hasattr(mat, "use_nodes"):
            mat.use_nodes = True
        if len(ob.material_slots) == 0:
            ob.data.materials.append(mat)
        else:
            for slot in ob.material_slots:
                slot.material = mat


def _bake_materials(ob):
    """The distinct node materials of an object's slots."""
    mats = []
    for slot in ob.material_slots:
        m = slot.material
        if m is not None and m.node_tree is not None and m not in mats:
            mats.append(m)
    return mats


def bake_diffuse(objects=None, *, uv_map, resolution, samples, blend_path=None, scene=None,
                 with_color=False, clamp_direct=0.0, clamp_indirect=0.0, adaptive=False,
                 adaptive_threshold=0.01, max_bounces=None, diffuse_bounces=None, threads=None,
                 seed=0, filter_width=None, together=True, passes=("DIRECT", "INDIRECT"),
                 progress=None):
    """Bake Cycles DIFFUSE (Direct + Indirect [+ Color]) per object into float arrays.

    objects : iterable of object names or bpy objects; None = every visible mesh object.
    uv_map : str, the UV map to bake on (must exist on every object).
    resolution : int (square), (W, H), or dict object name -> either.
    samples : int, Cycles samples per texel.
    blend_path : optional .blend to open first (replaces the current file).
    scene : optional bpy scene (default: the context scene).
    with_color : also multiply by the diffuse colour (Cycles' COLOR pass filter).
    passes : the light passes, ("DIRECT", "INDIRECT") by default; one of them alone to split.
    together : bake all objects in one ``bpy.ops.object.bake`` call (one scene sync, as a user
    with every object selected does); a material that several of them share is replaced, for the
    bake only, by a copy per object (object-linked slot), so each object still writes its own
    image. False: one call per object (Cycles' scene set-up repeated per call).
    The other settings go to ``configure_cycles``. progress(i, n, names) is called per call.

    Returns ``BakeResult``. Materials get a temporary Image Texture node, removed afterwards; the
    objects' active UV map is restored.
    """
    import bpy

    # Open the file and resolve the objects to bake.
    if blend_path is not None:
        bpy.ops.wm.open_mainfile(filepath=str(blend_path))
    scene = scene or bpy.context.scene
    if objects is None:
        obs = [ob for ob in scene.objects if ob.type == "MESH" and ob.visible_get()]
    else:
        obs = [scene.objects[o] if isinstance(o, str) else o for o in objects]
    if not obs:
        raise ValueError("bake_diffuse: no mesh objects to bake")
    for ob in obs:
        if ob.type != "MESH":
            raise ValueError(f"bake_diffuse: {ob.name!r} is a {ob.type}, expected a MESH")
        if uv_map not in ob.data.uv_layers:
            raise ValueError(f"bake_diffuse: {ob.name!r} has no UV map {uv_map!r} "
                             f"(has {[uv.name for uv in ob.data.uv_layers]})")

    result = BakeResult()
    result.settings = configure_cycles(
        scene, samples=samples, clamp_direct=clamp_direct, clamp_indirect=clamp_indirect,
        adaptive=adaptive, adaptive_threshold=adaptive_threshold, max_bounces=max_bounces,
        diffuse_bounces=diffuse_bounces, threads=threads, seed=seed, filter_width=filter_width)
    result.settings.update(with_color=bool(with_color), uv_map=uv_map, passes=sorted(passes))
    bake = scene.render.bake
    bake.margin = 0
    bake.use_clear = False
    bake.target = "IMAGE_TEXTURES"
    pass_filter = set(passes) | ({"COLOR"} if with_color else set())

    # One bake call for all objects (one scene sync, as a user baking a selection would), or one
    # call per object if asked.
    view_layer = bpy.context.view_layer
    for ob in obs:
        _ensure_material(ob)
    groups = [obs] if together else [[ob] for ob in obs]
    result.settings.update(bake_calls=len(groups))
    # A material several baked objects share gets a copy per object for the bake, so that each
    # object's Image Texture node (the bake's target) is its own; undone in the finally below.
    split = _split_shared_materials(obs) if together else []

    try:
        for k, group in enumerate(groups):
            _bake_group(k, groups, group, result, resolution, uv_map, pass_filter, view_layer, progress)
    finally:
        _restore_materials(split)
    return result


def _split_shared_materials(obs):
    """Give every object a private copy of each material it shares with another object in ``obs``.

    The copy goes into an object-linked slot, so the mesh (possibly shared) is untouched. Returns
    [(slot owner, slot index, old link, copy)] for ``_restore_materials``.
    """
    owners = {}
    for ob in obs:
        for mat in _bake_materials(ob):
            owners.setdefault(mat.name, []).append(ob)
    changed = []
    for ob in obs:
        for i, slot in enumerate(ob.material_slots):
            mat = slot.material
            if mat is None or mat.node_tree is None or len(owners.get(mat.name, ())) < 2:
                continue
            copy = mat.copy()
            old_link = slot.link
            slot.link = "OBJECT"
            slot.material = copy
            changed.append((ob, i, old_link, copy))
    return changed


def _restore_materials(changed):
    """Undo ``_split_shared_materials``: slots back to their old link, copies removed."""
    import bpy

    for ob, i, old_link, copy in reversed(changed):
        slot = ob.material_slots[i]
        slot.material = None
        slot.link = old_link
        bpy.data.materials.remove(copy)


def _bake_group(k, groups, group, result, resolution, uv_map, pass_filter, view_layer, progress):
    """One ``bpy.ops.object.bake`` call over the objects of ``group``; texels into ``result``."""
    import bpy

    if progress is not None:
        progress(k, len(groups), ", ".join(ob.name for ob in group))
    images, added, old_active = {}, [], {}
    try:
        # A fresh float image per object, pre-filled with a sentinel to find uncovered texels.
        for ob in group:
            W, H = _resolution_of(resolution, ob.name)
            img = bpy.data.images.new(f"__bake_{ob.name}", W, H, alpha=True, float_buffer=True)
            img.pixels.foreach_set(np.full(W * H * 4, _SENTINEL, np.float32))
            images[ob.name] = img
            for mat in _bake_materials(ob):
                node = mat.node_tree.nodes.new("ShaderNodeTexImage")
                node.image = img
                mat.node_tree.nodes.active = node
                added.append((mat, node))
            uv_layers = ob.data.uv_layers
            old_active[ob.name] = uv_layers.active_index
            uv_layers.active = uv_layers[uv_map]

        for other in view_layer.objects:
            other.select_set(False)
        for ob in group:
            ob.select_set(True)
        view_layer.objects.active = group[0]
        t0 = time.perf_counter()
        bpy.ops.object.bake(type="DIFFUSE", pass_filter=pass_filter, margin=0,
                            use_clear=False, target="IMAGE_TEXTURES", uv_layer=uv_map)
        result.seconds += time.perf_counter() - t0

        # Read the texels back (row 0 = bottom), mask the ones the bake never wrote.
        for ob in group:
            img = images[ob.name]
            W, H = img.size
            px = np.empty(W * H * 4, np.float32)
            img.pixels.foreach_get(px)
            px = px.reshape(H, W, 4)[:, :, :3]
            mask = ~np.all(px == _SENTINEL, axis=2)
            result.images[ob.name] = np.where(mask[:, :, None], px, 0.0).astype(np.float32)
            result.masks[ob.name] = mask
    finally:
        for mat, node in added:
            mat.node_tree.nodes.remove(node)
        for ob in group:
            if ob.name in old_active:
                ob.data.uv_layers.active_index = old_active[ob.name]
        for img in images.values():
            bpy.data.images.remove(img)


def bake_two_seeds(objects, *, uv_map, resolution, samples, threads, progress=None, log=None):
    """A reference bake: two independent Cycles bakes (seeds 1 and 2) of ``samples`` / 2 each.

    Returns (arrays, record, results, seconds): arrays per object name: the mean image (float32),
    ``name + "__mask"`` (texels both bakes wrote) and ``name + "__half"`` (half their difference,
    which estimates the mean's own noise); record per name: dict(mean (3,), texels, size,
    texel_noise = RMS of the half difference / mean, texel_noise_rel_p95 = 95th percentile of its
    per-texel relative size); results: the two bakes; seconds: the bake calls' total.
    """
    half = max(1, int(samples) // 2)
    results, seconds = [], 0.0
    for seed in (1, 2):
        t0 = time.perf_counter()
        res = bake_diffuse(list(objects), uv_map=uv_map, resolution=resolution, samples=half, seed=seed,
                           threads=threads, max_bounces=64, diffuse_bounces=64, filter_width=1.0,
                           progress=progress)
        seconds += res.seconds
        if log is not None:
            log(f"seed {seed}: {res.seconds:.1f} s in the bake ({time.perf_counter() - t0:.1f} s total)")
        results.append(res)
    arrays, record = {}, {}
    for name in objects:
        a, b = results[0].images[name], results[1].images[name]
        mask = results[0].masks[name] & results[1].masks[name]
        mean = 0.5 * (a + b)
        diff = 0.5 * (a - b)
        arrays[name] = mean.astype(np.float32)
        arrays[name + "__mask"] = mask
        arrays[name + "__half"] = diff.astype(np.float32)
        m = mean[mask].mean(axis=0)
        rel = np.abs(diff)[mask][:, 0] / np.maximum(mean[mask][:, 0], 1e-12)
        record[name] = dict(mean=m.tolist(), texels=int(mask.sum()), size=list(_resolution_of(resolution, name)),
                            texel_noise=float(np.sqrt(np.mean(diff[mask] ** 2)) / max(m.mean(), 1e-12)),
                            texel_noise_rel_p95=float(np.percentile(rel, 95)) if rel.size else 0.0)
    return arrays, record, results, seconds


def diffuse_material(name, color=(1.0, 1.0, 1.0)):
    """A new material that is one pure Diffuse BSDF of ``color`` (linear RGB), roughness 0."""
    import bpy

    mat = bpy.data.materials.new(name)
    if bpy.app.version < (5, 0, 0):
        mat.use_nodes = True          # always on (and deprecated) from Blender 5.0
    nt = mat.node_tree
    nt.nodes.clear()
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    bsdf = nt.nodes.new("ShaderNodeBsdfDiffuse")
    bsdf.inputs["Color"].default_value = (*map(float, color), 1.0)
    bsdf.inputs["Roughness"].default_value = 0.0
    nt.links.new(bsdf.outputs["BSDF"], out.inputs["Surface"])
    return mat
