"""Objects whose modifiers change their topology (Bevel, Subdivision, Array, Mirror, Solidify) are
baked as the user sees them (issue 15): on the evaluated mesh, the lightmap UVs reaching it through
a Geometry Nodes modifier added at the end of the stack; the object's own mesh is untouched.

Scene: a floor under a lamp at x = 0 and three 0.4 m cubes at x = -0.7 (plain), 0.7 (Bevel, the
mirror image of the plain one about the lamp) and y = 0.7 (Subdivision level 1 after a Bevel,
then an Array of 2 along y). Checked: each gets a lightmap; the evaluated mesh's ``Lightmap`` UV
map is the layout's, per face corner; the original meshes are as they were; the bevelled cube's
top reads what its plain twin's top reads (within 5 %); a failed re-bake puts the modifiers back;
Clear removes the modifiers, node groups and helper objects.
"""

from __future__ import annotations

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from test_hard_cases_bpy import (_box, _grid, _image_props, _lamp, _material, _mesh, _object, _pixels,  # noqa: E402
                                 _raise_on_call, full_state)


def _scene(tmp_path):
    bpy.ops.wm.read_homefile(use_empty=True)
    _object("Floor", _mesh("Floor", *_grid(-1.5, 1.5, -1.5, 1.5, 6), _material("White", (0.8,) * 3)))
    _lamp((0.0, 0.0), 0.3, 1.2)
    grey = _material("Grey", (0.6,) * 3)
    plain = _object("Plain", _mesh("Plain", *_box((-0.9, -0.2, 0.0), (-0.5, 0.2, 0.4)), grey))
    bevel = _object("Bevelled", _mesh("Bevelled", *_box((0.5, -0.2, 0.0), (0.9, 0.2, 0.4)), grey))
    m = bevel.modifiers.new("Bevel", 'BEVEL')
    m.width, m.segments = 0.03, 2
    sub = _object("Subdivided", _mesh("Subdivided", *_box((-0.2, 0.5, 0.0), (0.2, 0.9, 0.4)), grey))
    m = sub.modifiers.new("Bevel", 'BEVEL')
    m.width = 0.05
    sub.modifiers.new("Subdivision", 'SUBSURF').levels = 1
    arr = sub.modifiers.new("Array", 'ARRAY')
    arr.relative_offset_displace = (0.0, 1.2, 0.0)
    arr.count = 2
    _image_props(tmp_path, texels_per_meter=24.0)
    bpy.context.view_layer.update()
    return plain, bevel, sub


def evaluated_uvs(ob, name="Lightmap", positions=False):
    """(n_loops, 2) UVs of ``ob``'s evaluated mesh's UV map ``name``, (n_loops,) bool: corners of its
    top faces, and with ``positions`` the (n_loops, 3) world position of each corner."""
    dg = bpy.context.evaluated_depsgraph_get()
    ev = ob.evaluated_get(dg)
    me = ev.to_mesh()
    try:
        layer = me.uv_layers.get(name)
        if layer is None:
            return None, None
        uv = np.empty(len(me.loops) * 2, np.float32)
        layer.uv.foreach_get("vector", uv)
        up = np.array([p.normal.z > 0.99 and p.center.z > 0.39 for p in me.polygons])
        top = np.zeros(len(me.loops), bool)
        for p in np.flatnonzero(up):
            top[list(me.polygons[int(p)].loop_indices)] = True
        if positions:
            co = np.empty(len(me.vertices) * 3, np.float32)
            me.vertices.foreach_get("co", co)
            vi = np.empty(len(me.loops), np.int32)
            me.loops.foreach_get("vertex_index", vi)
            M = np.array(ob.matrix_world)
            world = co.reshape(-1, 3).astype(np.float64) @ M[:3, :3].T + M[:3, 3]
            return uv.reshape(-1, 2), top, world[vi]
        return uv.reshape(-1, 2), top
    finally:
        ev.to_mesh_clear()


def lookup(img, uv):
    px = _pixels(img)[..., 0].astype(np.float64)
    H, W = px.shape
    x, y = np.clip(uv[:, 0] * W - 0.5, 0, W - 1), np.clip(uv[:, 1] * H - 0.5, 0, H - 1)
    x0, y0 = np.minimum(np.floor(x).astype(int), W - 2), np.minimum(np.floor(y).astype(int), H - 2)
    fx, fy = x - x0, y - y0
    return ((1 - fx) * (1 - fy) * px[y0, x0] + fx * (1 - fy) * px[y0, x0 + 1]
            + (1 - fx) * fy * px[y0 + 1, x0] + fx * fy * px[y0 + 1, x0 + 1])


def modifiers():
    return {ob.name: [(m.name, m.type) for m in ob.modifiers] for ob in bpy.data.objects}


def test_modified_objects_are_baked_as_shown(addon, tmp_path, monkeypatch):
    from radiosity_addon import lightmap_apply, operators
    plain, bevel, sub = _scene(tmp_path)
    pristine, pristine_mods = full_state(), modifiers()
    job = operators.prepare(bpy.context)
    output = operators.compute(job)
    notes = operators.finish(bpy.context, job, output)
    text = "\n".join(notes)
    for ob in (bevel, sub):
        assert f"{ob.name}: its modifiers change its topology: baked as shown" in text, text
        assert ob.radiosity.lightmap is not None
        assert ob.modifiers[-1].name == lightmap_apply.CARRY_NAME
        assert pristine["mesh_values"][ob.data.name] == full_state()["mesh_values"][ob.data.name]
    assert "no lightmap" not in text

    # The evaluated mesh's UVs are the layout's, per face corner.
    layout = output.lightmaps.unwrap
    for ob in (bevel, sub):
        oid = next(k for k, o in enumerate(job.info.objects) if o.name == ob.name)
        exp = job.info.objects[oid]
        want, _ = lightmap_apply.loop_uvs(exp, layout, exp.n_loops)
        got, top = evaluated_uvs(ob)
        assert got is not None and got.shape == want.shape
        assert np.abs(got - want).max() < 1e-6

    # The bevelled cube (mirror image of the plain one about the lamp) reads on its top what the
    # plain one reads at the mirrored points. Each top is one quad (an affine map from position to
    # UV); the points: halfway from the top's centre to its corners, and the centre (texels on the
    # top's outline also cover the bevel, which faces away from the lamp).
    uv_b, top_b, pos_b = evaluated_uvs(bevel, positions=True)
    mesh = plain.data
    uv_p = np.empty(len(mesh.loops) * 2, np.float32)
    mesh.uv_layers["Lightmap"].uv.foreach_get("vector", uv_p)
    uv_p = uv_p.reshape(-1, 2).astype(np.float64)
    top_p = [i for p in mesh.polygons if p.normal.z > 0.9 for i in p.loop_indices]
    M = np.array(plain.matrix_world)
    xy_p = np.array([(M @ np.r_[mesh.vertices[mesh.loops[i].vertex_index].co[:], 1.0])[:2] for i in top_p])

    def affine(xy, uv):
        A, *_ = np.linalg.lstsq(np.c_[xy, np.ones(len(xy))], uv, rcond=None)
        return lambda q: np.c_[q, np.ones(len(q))] @ A

    xy_b = pos_b[top_b][:, :2]
    centre = xy_b.mean(axis=0)
    points = np.r_[centre[None], 0.5 * (xy_b + centre)]
    v_bevel = lookup(bevel.radiosity.lightmap, affine(xy_b, uv_b[top_b])(points))
    v_plain = lookup(plain.radiosity.lightmap, affine(xy_p, uv_p[top_p])(points * [-1.0, 1.0]))
    rel = v_bevel / v_plain - 1
    print(f"bevelled top vs plain twin: {np.round(v_bevel, 4)} / {np.round(v_plain, 4)}")
    assert v_plain.min() > 0.01 and np.abs(rel).max() < 0.05
    uv_s, top_s = evaluated_uvs(sub)
    assert lookup(sub.radiosity.lightmap, uv_s).max() > 0.01

    # A re-bake failing while it writes into the .blend puts the modifiers back as they were.
    first, first_mods = full_state(), modifiers()
    _raise_on_call(monkeypatch, lightmap_apply, "hook_material", "injected failure", 1, once=True)
    with pytest.raises(operators.BakeFailed):
        operators.finish(bpy.context, job, output)
    monkeypatch.undo()
    assert full_state() == first and modifiers() == first_mods
    got, _ = evaluated_uvs(bevel)
    assert np.abs(got - uv_b).max() < 1e-6

    # A re-bake replaces them (one modifier each), Clear removes all of it.
    operators.finish(bpy.context, job, output)
    assert modifiers() == first_mods
    bpy.ops.radiosity.clear()
    assert full_state() == pristine and modifiers() == pristine_mods
