"""What the panel says a bake will do to each object (``plan.bake_plan``), and what the bake's
report says it did (issue 15): a plain object, linked duplicates, a bevelled object, a collection
instancer, a geometry-nodes scattering of boxes, a curve and an object with Receives Light off.
The report's per-object line agrees with the plan (lightmap, shared region, evaluated mesh, shadow
only), and instances are named with what they get.
"""

from __future__ import annotations

import re

import pytest

bpy = pytest.importorskip("bpy")

from test_hard_cases_bpy import _box, _grid, _image_props, _lamp, _material, _mesh, _object  # noqa: E402


def scatter_modifier(ob, density=4.0):
    """A Geometry Nodes modifier on ``ob``: its mesh, plus 0.1 m cubes scattered over its faces."""
    ng = bpy.data.node_groups.new("Scatter", 'GeometryNodeTree')
    ng.interface.new_socket("Geometry", in_out='INPUT', socket_type='NodeSocketGeometry')
    ng.interface.new_socket("Geometry", in_out='OUTPUT', socket_type='NodeSocketGeometry')
    n, lk = ng.nodes, ng.links
    gin, gout = n.new("NodeGroupInput"), n.new("NodeGroupOutput")
    dist = n.new("GeometryNodeDistributePointsOnFaces")
    dist.inputs["Density"].default_value = density
    cube = n.new("GeometryNodeMeshCube")
    cube.inputs["Size"].default_value = (0.1, 0.1, 0.1)
    inst = n.new("GeometryNodeInstanceOnPoints")
    join = n.new("GeometryNodeJoinGeometry")
    lk.new(gin.outputs[0], dist.inputs["Mesh"])
    lk.new(dist.outputs["Points"], inst.inputs["Points"])
    lk.new(cube.outputs["Mesh"], inst.inputs["Instance"])
    lk.new(gin.outputs[0], join.inputs[0])
    lk.new(inst.outputs["Instances"], join.inputs[0])
    lk.new(join.outputs[0], gout.inputs[0])
    ob.modifiers.new("Scatter", 'NODES').node_group = ng
    return ob


def build(tmp_path):
    bpy.ops.wm.read_homefile(use_empty=True)
    white = _material("White", (0.8,) * 3)
    _object("Floor", _mesh("Floor", *_grid(-2, 2, -2, 2, 4), white))
    _lamp((0.0, 0.0), 0.4, 1.5)
    chair = _mesh("Chair", *_box((-0.1, -0.1, 0.0), (0.1, 0.1, 0.3)), white)
    for name, x in (("ChairA", -1.0), ("ChairB", -0.5)):
        _object(name, chair).location.x = x
    bevel = _object("Bevelled", _mesh("Bevelled", *_box((0.5, 0.5, 0.0), (0.8, 0.8, 0.3)), white))
    bevel.modifiers.new("Bevel", 'BEVEL').width = 0.02
    props = bpy.data.collections.new("Props")
    _object("Vase", _mesh("Vase", *_box((-0.05, -0.05, 0.0), (0.05, 0.05, 0.2)), white), props)
    shelf = bpy.data.objects.new("Shelf", None)
    shelf.instance_type, shelf.instance_collection = 'COLLECTION', props
    shelf.location = (1.0, -1.0, 0.0)
    bpy.context.scene.collection.objects.link(shelf)
    patch = _object("Patch", _mesh("Patch", *_grid(-1.5, -1.0, 0.8, 1.3, 1, z=0.01), white))
    scatter_modifier(patch, density=40.0)
    curve = bpy.data.curves.new("Rail", 'CURVE')
    curve.dimensions = '3D'
    curve.bevel_depth = 0.02
    spline = curve.splines.new('POLY')
    spline.points.add(1)
    spline.points[0].co, spline.points[1].co = (0.0, 1.5, 0.3, 1.0), (1.0, 1.5, 0.3, 1.0)
    _object("Rail", curve)
    blocker = _object("Blocker", _mesh("Blocker", *_box((1.2, 1.2, 0.0), (1.4, 1.4, 0.2)), white))
    blocker.radiosity.receives_light = False
    _image_props(tmp_path, texels_per_meter=8.0, element_size=0.5)
    bpy.context.view_layer.update()


def test_panel_plan_and_report_say_what_each_object_gets(addon, tmp_path):
    from radiosity_addon import operators, plan
    build(tmp_path)
    items = {i.name: i for i in plan.bake_plan(bpy.context)}
    kinds = {name: i.kind for name, i in items.items()}
    assert kinds == {"Floor": plan.LIGHTMAP, "Lamp": plan.LIGHTMAP, "ChairA": plan.SHARED_REGION,
                     "ChairB": plan.SHARED_REGION, "Bevelled": plan.MODIFIED, "Shelf": plan.INSTANCE_REGION,
                     "Patch": plan.LIGHTMAP, "Rail": plan.SHADOW_ONLY, "Blocker": plan.SHADOW_ONLY}, kinds
    assert "ChairB" in items["ChairA"].reason and "Props" in items["Shelf"].reason
    assert "Vase each get their own region per instance" in items["Shelf"].reason
    assert "Receives Light" in items["Blocker"].reason
    # The scattered cubes have no material of their own (Cycles shows them the default surface):
    # the bake's instance modifier gives them its own grey one, and each instance its region
    # (tests/blender/test_instance_cases.py checks their light).
    assert re.search(r"its \d+ geometry-node instances each get their own region \(Instancer attributes\) \(the "
                     r"mesh they instance has no material: the bake's instance modifier gives it its own grey one",
                     items["Patch"].reason), items["Patch"].reason

    notes, _ = operators.bake(bpy.context)
    line = next(n for n in notes if n.startswith("Objects: "))
    print(line)
    got = dict(part.split(": ", 1) for part in line[len("Objects: "):].split("; "))
    assert set(got["lightmap"].split(", ")) == {"Floor", "Lamp", "Patch"}
    assert set(got["shared region"].split(", ")) == {"ChairA", "ChairB"}
    assert got["lightmap (evaluated mesh)"] == "Bevelled"
    shadow = got["shadow only"]
    assert "Rail" in shadow and "Shelf" not in shadow
    assert re.fullmatch(r"Vase \(Shelf\), Patch \(its \d+ geometry-node instances\)", got["instance region"]), got
    assert "Patch" not in shadow, shadow
    # The other report lines name each instance and what to do.
    text = "\n".join(notes)
    assert re.search(r"Vase \(instance from 'Shelf'\).*its own region", text), text
    assert re.search(r"Patch: the mesh its \d+ geometry-node instances instance has no material: the bake's "
                     r"instance modifier gives it 'Radiosity Lightmap Default Patch Instances'", text), text
    # Switching the target to Color Attributes changes the plan accordingly.
    bpy.context.scene.radiosity.target = 'VERTEX_COLORS'
    kinds = {i.name: i.kind for i in plan.bake_plan(bpy.context)}
    assert kinds["Floor"] == plan.COLOR_ATTRIBUTE and kinds["Bevelled"] == plan.SHADOW_ONLY
    bpy.context.scene.radiosity.vertex_mode = 'ELEMENT_MESH'
    kinds = {i.name: i.kind for i in plan.bake_plan(bpy.context)}
    assert kinds["ChairB"] == plan.ELEMENT_MESH and kinds["Rail"] == plan.ELEMENT_MESH
    assert kinds["Shelf"] == plan.ELEMENT_MESH
