"""Hard cases of issue 6 at the bpy level: what a bake does with a scene too large for memory,
a cancel or an exception at every stage (both targets), a lightmap re-bake whose files fail to
write half-way, mirrored objects and instanced collections in lightmaps.

Covered elsewhere and not repeated here: the core's own memory refusal
(tests/core/test_hard_cases.py, test_solvers.py); cancel during the solve in both Color
Attributes modes, a cancelled re-bake, the worker thread, cancel in the lightmap texel stage and
a failing ``run_solve`` (tests/blender/test_behaviour.py); broken files in a batch (test_cli.py).
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import subprocess
import sys
import traceback
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from conftest import ROOT, snapshot  # noqa: E402

# Coarse and loose: these tests are about what changes, not accuracy (as in test_behaviour.py).
FAST = dict(element_size=0.5, tolerance=0.05)
MAPS = dict(target='IMAGE_TEXTURES', texels_per_meter=4.0)


# --- What a bake could change ------------------------------------------------------------------

def _digest(buf):
    return hashlib.sha256(np.ascontiguousarray(buf).tobytes()).hexdigest()[:16]


def files_in(folder):
    """{relative path: content hash} of every file under ``folder`` (hidden ones too)."""
    folder = Path(folder)
    if not folder.exists():
        return {}
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def full_state(folder=None):
    """``conftest.snapshot()`` plus values: UV and colour data, mesh custom properties, images and
    where they point, material links and active nodes, lightmap pointers, and the files on disk."""
    state = snapshot()
    meshes = {}
    for mesh in bpy.data.meshes:
        uvs = {}
        for layer in mesh.uv_layers:
            buf = np.empty(len(mesh.loops) * 2, np.float32)
            layer.uv.foreach_get("vector", buf)
            uvs[layer.name] = _digest(buf)
        colours = {}
        for attr in mesh.color_attributes:
            buf = np.empty(len(attr.data) * 4, np.float32)
            attr.data.foreach_get("color", buf)
            colours[attr.name] = _digest(buf)
        meshes[mesh.name_full] = dict(uvs=uvs, colours=colours, props=sorted((k, str(mesh[k])) for k in mesh.keys()))
    state["mesh_values"] = meshes
    state["images"] = {img.name_full: (img.filepath, img.source, tuple(img.size), sorted(img.keys()))
                       for img in bpy.data.images}
    state["materials"] = {
        m.name_full: dict(links=sorted((lk.from_node.name, lk.from_socket.identifier, lk.to_node.name,
                                        lk.to_socket.identifier) for lk in m.node_tree.links),
                          active=m.node_tree.nodes.active.name if m.node_tree.nodes.active else None,
                          props=sorted(m.keys()))
        for m in bpy.data.materials if m.node_tree is not None}
    state["lightmap_pointers"] = {ob.name_full: ob.radiosity.lightmap.name_full if ob.radiosity.lightmap else None
                                  for ob in bpy.data.objects}
    if folder is not None:
        state["files"] = files_in(folder)
    return state


# --- Small scenes built in code ------------------------------------------------------------------

def _material(name, colour, emission=None):
    mat = bpy.data.materials.new(name)
    mat.use_nodes = True
    bsdf = mat.node_tree.nodes["Principled BSDF"]
    bsdf.inputs["Base Color"].default_value = (*colour, 1.0)
    bsdf.inputs["Specular IOR Level"].default_value = 0.0
    if emission is not None:
        bsdf.inputs["Emission Color"].default_value = (*emission, 1.0)
        bsdf.inputs["Emission Strength"].default_value = 1.0
    return mat


def _mesh(name, verts, faces, mat):
    me = bpy.data.meshes.new(name)
    me.from_pydata([tuple(v) for v in verts], [], [list(f) for f in faces])
    me.update()
    me.materials.append(mat)
    return me


def _object(name, mesh, collection=None):
    ob = bpy.data.objects.new(name, mesh)
    (collection or bpy.context.scene.collection).objects.link(ob)
    return ob


def _grid(x0, x1, y0, y1, n, z=0.0):
    xs, ys = np.linspace(x0, x1, n + 1), np.linspace(y0, y1, n + 1)
    verts = [(x, y, z) for y in ys for x in xs]
    faces = [(j * (n + 1) + i, j * (n + 1) + i + 1, (j + 1) * (n + 1) + i + 1, (j + 1) * (n + 1) + i)
             for j in range(n) for i in range(n)]
    return verts, faces


def _box(lo, hi):
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    verts = [(x0, y0, z0), (x1, y0, z0), (x1, y1, z0), (x0, y1, z0),
             (x0, y0, z1), (x1, y0, z1), (x1, y1, z1), (x0, y1, z1)]
    faces = [(0, 3, 2, 1), (4, 5, 6, 7), (0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7)]
    return verts, faces


def _lamp(centre, size, z, radiance=10.0):
    cx, cy = centre
    h = size / 2
    verts = [(cx - h, cy - h, z), (cx - h, cy + h, z), (cx + h, cy + h, z), (cx + h, cy - h, z)]  # faces down
    return _object("Lamp", _mesh("Lamp", verts, [(0, 1, 2, 3)], _material("Glow", (0, 0, 0), (radiance,) * 3)))


def _image_props(folder, **extra):
    props = bpy.context.scene.radiosity
    settings = dict(target='IMAGE_TEXTURES', bake_type='LIGHT', output_dir=str(folder), texels_per_meter=16.0,
                    quality='PREVIEW', element_size=0.25)
    settings.update(extra)
    for key, value in settings.items():
        setattr(props, key, value)
    return props


def _pixels(img):
    px = np.empty(img.size[0] * img.size[1] * 4, np.float32)
    img.pixels.foreach_get(px)
    return px.reshape(img.size[1], img.size[0], 4)[..., :3]


def lightmap_at_loops(ob):
    """(n_loops,) red channel of ``ob``'s lightmap, bilinear at each face corner's lightmap UV: what
    the viewport shows at that corner (the scenes here are grey, so one channel is enough)."""
    mesh = ob.data
    layer = mesh.uv_layers[mesh.get("radiosity_lightmap_uv") or "Lightmap"]
    uv = np.empty(len(mesh.loops) * 2, np.float32)
    layer.uv.foreach_get("vector", uv)
    uv = uv.reshape(-1, 2).astype(np.float64)
    px = _pixels(ob.radiosity.lightmap)[..., 0].astype(np.float64)   # row 0 = v 0 in Blender
    H, W = px.shape
    x = np.clip(uv[:, 0] * W - 0.5, 0, W - 1)
    y = np.clip(uv[:, 1] * H - 0.5, 0, H - 1)
    x0, y0 = np.minimum(np.floor(x).astype(int), W - 2), np.minimum(np.floor(y).astype(int), H - 2)
    fx, fy = x - x0, y - y0
    return ((1 - fx) * (1 - fy) * px[y0, x0] + fx * (1 - fy) * px[y0, x0 + 1]
            + (1 - fx) * fy * px[y0 + 1, x0] + fx * fy * px[y0 + 1, x0 + 1])


def loops_at_vertex(ob, co, tol=1e-6):
    """Loop indices of ``ob``'s mesh at the vertex whose world position is ``co``."""
    M = np.array(ob.matrix_world)
    verts = np.array([(M @ np.r_[v.co[:], 1.0])[:3] for v in ob.data.vertices])
    vi = int(np.argmin(np.linalg.norm(verts - np.asarray(co), axis=1)))
    assert np.linalg.norm(verts[vi] - co) < tol + 1e-4, f"no vertex of {ob.name} at {co}"
    return [lp.index for lp in ob.data.loops if lp.vertex_index == vi]


# --- 1. A scene too large for memory ---------------------------------------------------------------

BIG_N = 708   # 708 x 708 vertices: 707 x 707 quads, 999,698 triangles on a 10 m plane


def build_big_plane(n=BIG_N, size=10.0):
    """A 1M-triangle plane under a sun, built with foreach_set (about 0.5 s)."""
    xs = np.linspace(-size / 2, size / 2, n)
    X, Y = np.meshgrid(xs, xs, indexing="xy")
    co = np.c_[X.ravel(), Y.ravel(), np.zeros(n * n)].astype(np.float32)
    i, j = np.meshgrid(np.arange(n - 1), np.arange(n - 1), indexing="ij")
    a = (i * n + j).ravel()
    quads = np.c_[a, a + 1, a + n + 1, a + n].astype(np.int32)
    me = bpy.data.meshes.new("Big")
    me.vertices.add(len(co))
    me.vertices.foreach_set("co", co.ravel())
    me.loops.add(quads.size)
    me.loops.foreach_set("vertex_index", quads.ravel())
    me.polygons.add(len(quads))
    me.polygons.foreach_set("loop_start", np.arange(0, quads.size, 4, dtype=np.int32))
    me.polygons.foreach_set("loop_total", np.full(len(quads), 4, np.int32))
    me.update(calc_edges=True)
    ob = _object("Big", me)
    sun = bpy.data.objects.new("Sun", bpy.data.lights.new("Sun", 'SUN'))
    bpy.context.scene.collection.objects.link(sun)
    return ob


def _maxrss_mib():
    import resource
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def big_scene_worker(folder):
    """Run in a fresh process (``ru_maxrss`` then measures these bakes alone): build the 1M-triangle
    plane, save it, and try to bake it with both targets and through the command line at a 1 mm
    element size. Prints one JSON line."""
    import time
    import radiosity_addon
    from radiosity_addon import cli, operators
    if not hasattr(bpy.types, "RADIOSITY_OT_bake"):
        radiosity_addon.register()
    bpy.ops.wm.read_homefile(use_empty=True)
    folder = Path(folder)
    ob = build_big_plane()
    blend = folder / "big.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    n_tris = len(ob.data.loops) - 2 * len(ob.data.polygons)
    out = dict(triangles=n_tris)
    base = _maxrss_mib()
    for target in ("VERTEX_COLORS", "IMAGE_TEXTURES"):
        props = bpy.context.scene.radiosity
        # The two-level solver: no element size fits it (the automatic choice would take the
        # hierarchical one, whose own refusal test_auto_solver_takes_the_hierarchy_for_large_scenes checks).
        props.target, props.element_size, props.output_dir = target, 0.001, str(folder / "maps")
        props.solver = 'TWO_LEVEL'
        before = full_state(folder / "maps")
        t0 = time.perf_counter()
        try:
            operators.bake(bpy.context)
            message = None
        except operators.BakeError as exc:
            message = str(exc)
        out[target] = dict(message=message, seconds=time.perf_counter() - t0, growth_mib=_maxrss_mib() - base,
                           unchanged=full_state(folder / "maps") == before)
    blend_hash = hashlib.sha256(blend.read_bytes()).hexdigest()
    t0 = time.perf_counter()
    code = cli.cli_command(["bake", str(blend), "--output", str(folder / "out.blend"), "--element-size", "0.001",
                            "--target", "VERTEX_COLORS", "--solver", "TWO_LEVEL"])
    out["cli"] = dict(code=code, seconds=time.perf_counter() - t0, growth_mib=_maxrss_mib() - base,
                      saved=(folder / "out.blend").exists(),
                      input_unchanged=hashlib.sha256(blend.read_bytes()).hexdigest() == blend_hash)
    print("RESULT " + json.dumps(out), flush=True)


def test_million_triangle_scene_is_refused_before_allocating(tmp_path):
    """~1M triangles at a 1 mm element size: both targets and the CLI refuse after the export and
    the estimate, with a message saying what to change; the process grows by well under 1 GiB
    (the solve would need more than a terabyte: at least one element and one patch per triangle
    side); the file, the output folder and the saved .blend stay as they were."""
    code = ("import sys; sys.path[:0] = [{root!r}, {here!r}]; import test_hard_cases_bpy as t; "
            "t.big_scene_worker({folder!r})").format(root=str(ROOT), here=str(Path(__file__).parent),
                                                     folder=str(tmp_path))
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    line = next((x for x in run.stdout.splitlines() if x.startswith("RESULT ")), None)
    assert line is not None, run.stdout[-2000:] + run.stderr[-4000:]
    res = json.loads(line[len("RESULT "):])
    print(json.dumps(res, indent=1))
    assert res["triangles"] > 990_000
    for target in ("VERTEX_COLORS", "IMAGE_TEXTURES"):
        r = res[target]
        msg = r["message"]
        assert msg is not None, f"{target}: the 1M-triangle bake was not refused"
        # Says how big it would be and what to change; here the triangle count is the problem
        # (no element size fits), so it must not send the user to raise the element size alone.
        gb = float(re.search(r"would need ([\d,.]+) GB", msg).group(1).replace(",", ""))
        assert gb > 1000
        assert f"{res['triangles']:,} triangle" in msg
        assert "Decimate" in msg and "Receives Light" in msg
        assert r["unchanged"], target
        assert r["growth_mib"] < 1024, r
    cli = res["cli"]
    assert cli["code"] == 1 and not cli["saved"] and cli["input_unchanged"]
    assert cli["growth_mib"] < 1024, cli
    assert "Too many" in run.stderr and "Decimate" in run.stderr


def test_too_fine_elements_suggest_an_element_size_that_fits(addon):
    """A small scene at 1 mm elements: refused, and the element size the message suggests fits
    the budget (and is not much larger than needed)."""
    import core
    from radiosity_addon import operators
    from radiosity_addon.properties import solver_settings
    bpy.ops.wm.read_homefile(use_empty=True)
    _object("Floor", _mesh("Floor", *_grid(-5, 5, -5, 5, 24), _material("White", (0.8,) * 3)))
    _lamp((0, 0), 0.5, 2.0)
    props = bpy.context.scene.radiosity
    props.target, props.quality, props.element_size = 'VERTEX_COLORS', 'PREVIEW', 0.001
    props.solver = 'TWO_LEVEL'
    before = full_state()
    with pytest.raises(operators.BakeError, match=r"Too many elements: about [\d,]+ elements .* GB") as info:
        operators.bake(bpy.context)
    assert full_state() == before
    m = re.search(r"Raise Element Size to about ([\d.]+) m", str(info.value))
    assert m, str(info.value)
    suggested = float(m.group(1))
    props.element_size = suggested
    job = operators.prepare(bpy.context)     # accepted: no refusal
    assert job.estimate["bytes"] <= job.settings.memory_budget
    props.element_size = suggested / 1.5
    from radiosity_addon import export
    scene, _ = export.export_scene(bpy.context)
    assert core.estimate(scene, solver_settings(props, core))["bytes"] > job.settings.memory_budget


# --- 2. Cancel at every stage ----------------------------------------------------------------------

# stage: (asked(messages so far) -> True once cancel is requested, a word the Cancelled message must
# hold); ``_at`` asks at the first message that matches.
def _at(match):
    return lambda seen: any(match(m) for m in seen)


CANCEL_AT = {
    "export": (_at(lambda m: m.startswith("export:")), "export"),
    # Part-way through the export: before the second object's mesh is read.
    "export, part-way": (lambda seen: sum(m.startswith("export: reading '") for m in seen) >= 2, "export"),
    "meshing": (_at(lambda m: m == "building ray-tracing scenes"), "meshing"),
    # Shooting computes form factors on demand: right after its first report it computes the
    # column of the first patch it shoots, and the core checks cancel per block of form factors.
    "form factors": (_at(lambda m: m.startswith("shooting:")), "form factors"),
    "solve": (_at(lambda m: m.startswith("solving (")), "solve"),
    "write-back": (_at(lambda m: m.startswith("write-back:")), "writing the results"),
    # Image Textures only: after the first EXR was written (to a temporary name), and after all of
    # them, just before the .blend changes.
    "write-back, one file written": (_at(lambda m: m.startswith("write-back:") and "lightmap 2/" in m),
                                     "writing the results"),
    "write-back, before the .blend": (_at(lambda m: m.startswith("write-back: updating")), "writing the results"),
}
CANCEL_CASES = [(t, s) for t in ("VERTEX_COLORS", "IMAGE_TEXTURES") for s in CANCEL_AT
                if t == "IMAGE_TEXTURES" or not s.startswith("write-back,")]


@pytest.mark.parametrize("target,stage", CANCEL_CASES, ids=[f"{t}-{s}" for t, s in CANCEL_CASES])
def test_cancel_at_every_stage_changes_nothing(sample, tmp_path, target, stage):
    import core
    from radiosity_addon import operators
    out = tmp_path / "maps"
    sample("white_room", target=target, output_dir=str(out), texels_per_meter=4.0, **FAST)
    before = full_state(out)
    asked, word = CANCEL_AT[stage]
    seen = []

    def progress(fraction, message=""):
        seen.append(str(message))

    with pytest.raises(core.Cancelled) as info:
        operators.bake(bpy.context, progress=progress, cancel=lambda: asked(seen))
    # Honoured at the next check: nothing of a later step was reported.
    assert seen and asked(seen) and not asked(seen[:-1]), seen[-4:]
    message = str(info.value)
    assert "cancelled" in message.lower() and word in message and "nothing was changed" in message, message
    assert full_state(out) == before


# --- 3. An exception at every stage ----------------------------------------------------------------

def _raise_on_call(monkeypatch, owner, name, text, after=0, once=False):
    """Make ``owner.name`` raise RuntimeError(text) from its (after + 1)-th call on (only on that
    call if ``once``: a passing fault, so that what runs after it can call the function again)."""
    original = getattr(owner, name)
    calls = [0]

    def broken(*args, **kwargs):
        calls[0] += 1
        if calls[0] > after and not (once and calls[0] > after + 1):
            raise RuntimeError(text)
        return original(*args, **kwargs)

    monkeypatch.setattr(owner, name, broken)
    return calls


def _fail_points():
    import importlib
    from radiosity_addon import apply, export, lightmap_apply
    # (``core.solve`` is the function; the package's modules are reached by their full names.)
    # Each function is replaced where its caller looks it up: ``rasterize`` in core.lightmap.bake
    # (bake_lightmaps calls it), ``write_exr`` in core.lightmap (the add-on calls it there).
    mod = {name: importlib.import_module(f"core.{name}")
           for name in ("formfactors", "lightmap", "lightmap.bake", "mesh", "solve.driver")}
    # stage: (where, function, calls that succeed first, a word the message must hold, targets)
    both = ("VERTEX_COLORS", "IMAGE_TEXTURES")
    return {
        "export": (export, "_mesh_arrays", 2, "export", both),
        "meshing": (mod["mesh"], "build_two_level", 0, "meshing", both),
        "form factors": (mod["formfactors"], "form_factor_block", 1, "form factors", both),
        "solve": (mod["solve.driver"], "_run_method", 0, "solve", both),
        "lightmap texels": (mod["lightmap.bake"], "rasterize", 1, "lightmap", ("IMAGE_TEXTURES",)),
        # Write-back: the second object's attribute, the second image file, the second material.
        "write-back": (apply, "_make_active", 1, "writing the results", ("VERTEX_COLORS",)),
        "write-back, files": (mod["lightmap"], "write_exr", 1, "writing the results", ("IMAGE_TEXTURES",)),
        "write-back, materials": (lightmap_apply, "hook_material", 1, "writing the results", ("IMAGE_TEXTURES",)),
    }


FAIL_CASES = [("VERTEX_COLORS", s) for s in ("export", "meshing", "form factors", "solve", "write-back")] + \
    [("IMAGE_TEXTURES", s) for s in ("export", "meshing", "form factors", "solve", "lightmap texels",
                                     "write-back, files", "write-back, materials")]
WORKER_STAGES = {"meshing", "form factors", "solve", "lightmap texels"}


@pytest.mark.parametrize("target,stage", FAIL_CASES, ids=[f"{t}-{s}" for t, s in FAIL_CASES])
def test_exception_at_every_stage_is_named_and_changes_nothing(sample, tmp_path, monkeypatch, target, stage):
    """Worker stages run on ``BackgroundSolve`` (the UI's worker thread); export and write-back on
    the main thread through ``operators.bake``. The error names the stage and the cause."""
    from radiosity_addon import operators
    out = tmp_path / "maps"
    sample("white_room", target=target, output_dir=str(out), texels_per_meter=4.0, **FAST)
    before = full_state(out)
    owner, name, after, word, _ = _fail_points()[stage]
    text = f"injected failure in {name}"
    if stage in WORKER_STAGES:
        job = operators.prepare(bpy.context)
        calls = _raise_on_call(monkeypatch, owner, name, text, after)
        worker = operators.BackgroundSolve(job).start()
        worker.join(120)
        assert not worker.alive and worker.result[0] == 'error', worker.result
        message = str(worker.result[1])
    else:
        calls = _raise_on_call(monkeypatch, owner, name, text, after)
        with pytest.raises(Exception) as info:
            operators.bake(bpy.context)
        assert not isinstance(info.value, operators.BakeError)   # not the user's fault
        message = str(info.value)
    assert calls[0] > after, "the failure was never injected"
    assert "failed" in message and word in message and text in message, message
    assert full_state(out) == before


@pytest.mark.parametrize("target,mode", [("VERTEX_COLORS", "MESH_VERTICES"), ("VERTEX_COLORS", "ELEMENT_MESH"),
                                         ("IMAGE_TEXTURES", "MESH_VERTICES")])
def test_rebake_failing_in_the_file_write_back_puts_the_previous_bake_back(sample, tmp_path, monkeypatch, target,
                                                                           mode):
    """A re-bake whose write into the .blend fails half-way (the second object): the previous
    bake's outputs are put back exactly as they were (colour attributes; lightmaps: UV maps,
    images and where they point, material hooks, lightmap pointers, and the files on disk) and
    the message says so."""
    from radiosity_addon import apply, lightmap_apply, operators
    out = tmp_path / "maps"
    sample("white_room", target=target, vertex_mode=mode, output_dir=str(out), texels_per_meter=4.0, **FAST)
    pristine = full_state()
    job = operators.prepare(bpy.context)
    output = operators.compute(job)
    operators.finish(bpy.context, job, output)
    files = files_in(out)
    first = full_state()
    assert first != pristine
    owner, name = (apply, "_make_active") if target == 'VERTEX_COLORS' else (lightmap_apply, "hook_material")
    # A passing fault: putting the previous hooks back calls hook_material again.
    calls = _raise_on_call(monkeypatch, owner, name, "injected failure", 1, once=True)
    again = output if target == 'VERTEX_COLORS' else _brighter(output)
    with pytest.raises(operators.BakeFailed, match="previous bake's results are as they were"):
        operators.finish(bpy.context, job, again)
    assert calls[0] > 1, "the failure was never injected"
    assert full_state() == first
    assert files_in(out) == files
    if target == 'IMAGE_TEXTURES':
        # The images show the previous files' pixels again, and a later re-bake still works.
        monkeypatch.undo()
        operators.finish(bpy.context, job, again)
        assert files_in(out) != files


def test_operator_reports_the_failing_stage(sample, monkeypatch):
    """What the user reads: the operator reports the stage and the cause and cancels (bpy.ops turns
    an ERROR report into RuntimeError), instead of a bare Python traceback."""
    import core.formfactors
    sample("white_room", **FAST)
    before = full_state()
    _raise_on_call(monkeypatch, core.formfactors, "form_factor_block", "disk on fire", 0)
    with pytest.raises(RuntimeError) as info:
        bpy.ops.radiosity.bake()
    assert "Bake failed during form factors" in str(info.value) and "disk on fire" in str(info.value)
    assert "Traceback" not in str(info.value)
    assert full_state() == before


# --- 4. Atomic lightmap files on a failed re-bake ------------------------------------------------

def _brighter(output):
    """The same bake output with every lightmap doubled (so new files differ from the old)."""
    import copy
    new = copy.copy(output)
    new.lightmaps = copy.copy(output.lightmaps)
    new.lightmaps.lightmaps = [copy.copy(m) for m in output.lightmaps.lightmaps]
    for m in new.lightmaps.lightmaps:
        m.image = m.image * 2.0
    return new


def test_failed_lightmap_rebake_keeps_previous_files_and_file(sample, tmp_path, monkeypatch):
    """Bake lightmaps, then re-bake with the k-th file rename failing, for every k a re-bake makes
    (the core's own temporary -> final renames and the add-on's moves into place), with the EXR
    writer failing on the second image, and with a cancel after the first image: each time the
    previous EXRs stay byte-identical, no temporary file is left, and the .blend still shows the
    old images. Finally a re-bake that succeeds does change the files (the checks can see it)."""
    import core
    from core import lightmap as lm
    from radiosity_addon import operators
    out = tmp_path / "maps"
    sample("white_room", output_dir=str(out), **MAPS, **FAST)
    job = operators.prepare(bpy.context)
    output = operators.compute(job)
    operators.finish(bpy.context, job, output)
    first_files, first_state = files_in(out), full_state(out)
    assert len([f for f in first_files if f.endswith(".exr")]) >= 2   # the failure can fall between files
    assert not [f for f in first_files if f.startswith(".")]
    again = _brighter(output)

    real_replace = os.replace
    k = 0
    while True:
        k += 1
        calls = [0]

        def failing_replace(src, dst, _k=k):
            calls[0] += 1
            if calls[0] == _k:
                raise OSError(28, "No space left on device (injected)")
            return real_replace(src, dst)

        monkeypatch.setattr(os, "replace", failing_replace)
        try:
            operators.finish(bpy.context, job, again)
        except Exception as exc:  # noqa: BLE001 - any error is fine, as long as nothing changed
            assert "No space left" in str(exc), traceback.format_exc()
            assert files_in(out) == first_files, f"rename {k} failed and the folder changed"
            assert full_state(out) == first_state, f"rename {k} failed and the file changed"
        else:
            break
        finally:
            monkeypatch.setattr(os, "replace", real_replace)
        assert k < 100
    renames = k - 1
    assert renames >= 2, "a re-bake renames at least once per image"
    assert files_in(out) != first_files      # the successful re-bake did write new files
    assert not [f for f in files_in(out) if f.startswith(".")]

    # The same from the pristine first bake: the EXR writer fails on the second image, and a cancel
    # after the first image was written.
    operators.finish(bpy.context, job, output)
    first_files, first_state = files_in(out), full_state(out)
    real_oiio = lm.files._oiio

    class FailSecondWrite:
        """OpenImageIO whose writer writes the first image and fails on the second's pixels."""

        def __init__(self):
            self.oiio, self.n = real_oiio(), 0

        def __getattr__(self, name):
            return getattr(self.oiio, name)

        @property
        def ImageOutput(self):  # noqa: N802 - OIIO's name
            outer = self

            class Creator:
                @staticmethod
                def create(path):
                    real = outer.oiio.ImageOutput.create(path)

                    class Writer:
                        def __getattr__(self, name):
                            return getattr(real, name)

                        def write_image(self, pixels):
                            outer.n += 1
                            return False if outer.n == 2 else real.write_image(pixels)

                        def geterror(self):
                            return "injected write failure"
                    return Writer()
            return Creator

    fake = FailSecondWrite()
    # write_exr looks _oiio up in its own module, core.lightmap.files.
    monkeypatch.setattr(lm.files, "_oiio", lambda: fake)
    with pytest.raises(Exception, match="injected write failure"):
        operators.finish(bpy.context, job, again)
    monkeypatch.setattr(lm.files, "_oiio", real_oiio)
    assert fake.n == 2
    assert files_in(out) == first_files and full_state(out) == first_state

    seen = []
    with pytest.raises(core.Cancelled):
        operators.finish(bpy.context, job, again, progress=lambda f, m="": seen.append(m),
                         cancel=lambda: any("lightmap 2/" in m for m in seen))
    assert files_in(out) == first_files and full_state(out) == first_state


# --- 5. Mirrored objects and instanced collections in lightmaps ----------------------------------

def test_mirrored_object_gets_the_lightmap_of_its_unmirrored_twin(addon, tmp_path):
    """Two 1 x 1 m floors side by side under a lamp at x = 0: 'Left' as modelled, 'Right' a copy of
    its mesh with scale x = -1. The mirrored floor's lightmap shows its lit (upper) side and, at
    every face corner, the value of its twin's mirrored corner within a few per cent."""
    from radiosity_addon import operators
    bpy.ops.wm.read_homefile(use_empty=True)
    left = _object("Left", _mesh("Left", *_grid(-1, 0, -0.5, 0.5, 4), _material("White L", (0.8,) * 3)))
    right_mesh = left.data.copy()
    right_mesh.name = "Right"
    right_mesh.materials[0] = _material("White R", (0.8,) * 3)
    right = _object("Right", right_mesh)
    right.scale = (-1.0, 1.0, 1.0)
    _lamp((0.0, 0.2), 0.3, 1.0)   # off-centre in y, so a flip of the lightmap in v would show
    _image_props(tmp_path)
    bpy.context.view_layer.update()
    assert np.linalg.det(np.array(right.matrix_world)[:3, :3]) < 0
    notes, _ = operators.bake(bpy.context)
    assert left.radiosity.lightmap is not None and right.radiosity.lightmap is not None
    assert left.radiosity.lightmap != right.radiosity.lightmap
    vl, vr = lightmap_at_loops(left), lightmap_at_loops(right)
    # Loop i of the copy sits at the mirror image of loop i of the original.
    assert vl.min() > 0.01 and vl.max() > 2 * vl.min()       # lit, and varying across the floor
    rel = np.abs(vr - vl) / vl.mean()
    print(f"mirrored vs twin: median {np.median(rel):.4f}, max {rel.max():.4f}")
    assert np.median(rel) < 0.02 and rel.max() < 0.06
    assert abs(vr.mean() / vl.mean() - 1) < 0.02


def instance_lightmap_at_loops(crate, instancer):
    """(n_loops,) red channel of ``crate``'s lightmap at each face corner as the hook shows it for
    the instance ``instancer`` makes: (UV x the object's scale + offset) x the instancer's tile."""
    mesh = crate.data
    uv = np.empty(len(mesh.loops) * 2, np.float32)
    mesh.uv_layers[mesh.get("radiosity_lightmap_uv") or "Lightmap"].uv.foreach_get("vector", uv)
    uv = uv.reshape(-1, 2).astype(np.float64)
    uv = uv * np.asarray(crate["radiosity_lightmap_scale"])[:2] + np.asarray(crate["radiosity_lightmap_offset"])[:2]
    uv = uv * np.asarray(instancer["radiosity_lightmap_instance_scale"])[:2] \
        + np.asarray(instancer["radiosity_lightmap_instance_offset"])[:2]
    px = _pixels(crate.radiosity.lightmap)[..., 0].astype(np.float64)
    H, W = px.shape
    x, y = np.clip(uv[:, 0] * W - 0.5, 0, W - 1), np.clip(uv[:, 1] * H - 0.5, 0, H - 1)
    x0, y0 = np.minimum(np.floor(x).astype(int), W - 2), np.minimum(np.floor(y).astype(int), H - 2)
    fx, fy = x - x0, y - y0
    return ((1 - fx) * (1 - fy) * px[y0, x0] + fx * (1 - fy) * px[y0, x0 + 1]
            + (1 - fx) * fy * px[y0 + 1, x0] + fx * fy * px[y0 + 1, x0 + 1])


def test_instanced_collection_occludes_and_receives_and_is_reported(addon, tmp_path):
    """A crate in a collection that is only instanced (not in the scene itself), twice: once as is
    and once mirrored, at the same distance from the lamp. In the solve both cast shadows on the
    floor and receive light; each instance gets its own region of the crate's image (issue 15): the
    crate's mesh is laid out once, the crate's region of the collection's tile is an Object
    attribute, each instancer's tile an Instancer attribute; the two tops read the same light; the
    bake says so, naming them; Clear removes all of it."""
    from radiosity_addon import lightmap_apply, operators
    bpy.ops.wm.read_homefile(use_empty=True)
    floor = _object("Floor", _mesh("Floor", *_grid(-1, 1, -1, 1, 8), _material("White", (0.8,) * 3)))
    _lamp((0.0, 0.0), 0.3, 1.5)
    props_coll = bpy.data.collections.new("Props")   # not linked to the scene: instanced only
    crate = _object("Crate", _mesh("Crate", *_box((-0.2, -0.2, 0.0), (0.2, 0.2, 0.4)), _material("Wood", (0.6,) * 3)),
                    props_coll)
    instances = []
    for name, loc, scale in (("CrateInstance", (0.5, 0.0, 0.2), (1, 1, 1)),
                             ("MirroredCrateInstance", (0.0, -0.5, 0.2), (-1, 1, 1))):
        empty = bpy.data.objects.new(name, None)
        empty.instance_type = 'COLLECTION'
        empty.instance_collection = props_coll
        empty.location, empty.scale = loc, scale
        bpy.context.scene.collection.objects.link(empty)
        instances.append(empty)
    _image_props(tmp_path)
    pristine = full_state()
    job = operators.prepare(bpy.context)
    output = operators.compute(job)
    notes = operators.finish(bpy.context, job, output)

    # In the solve: both instances are there, and their tops receive light.
    sol = output.solution
    inst = [(k, o) for k, o in enumerate(job.info.objects) if o.is_instance]
    assert sorted(o.instancer for _, o in inst) == ["CrateInstance", "MirroredCrateInstance"]
    H = sol.element_incoming[:, 0]
    lit_floor = None
    for k, o in inst:
        rows = np.arange(o.tri_start, o.tri_end)
        top = rows[sol.scene.normals[rows, 2] > 0.9]
        assert top.size, f"{o.instancer}: no upward face (the mirrored winding was not flipped?)"
        on_top = np.isin(sol.element_triangle, top) & (sol.element_side > 0)
        assert H[on_top].mean() > 0.01, o.instancer
    # They cast shadows on the floor: under each, the floor's lightmap is far darker than at the
    # unoccluded point at the same distance from the lamp.
    shade = lambda xy: lightmap_at_loops(floor)[loops_at_vertex(floor, (*xy, 0.0))].mean()  # noqa: E731
    lit_floor = shade((-0.5, 0.0))
    assert abs(shade((0.0, 0.5)) / lit_floor - 1) < 0.05
    assert shade((0.5, 0.0)) < 0.4 * lit_floor
    assert shade((0.0, -0.5)) < 0.4 * lit_floor

    # Each instance its own region: the crate's mesh has one layout, its lightmap is one image, the
    # instancers' tiles differ; the two tops (same distance from the lamp) read the same light.
    text = "\n".join(notes)
    for name in ("CrateInstance", "MirroredCrateInstance"):
        assert re.search(rf"Crate \(instance from '{name}'\).*its own region", text), text
    assert "Make Instances Real" not in text
    assert crate.radiosity.lightmap is not None and floor.radiosity.lightmap is not None
    assert crate.data.uv_layers.keys() == ["Lightmap"]
    tiles = {tuple(e["radiosity_lightmap_instance_offset"]) for e in instances}
    assert len(tiles) == 2
    top_loops = [i for p in crate.data.polygons if p.normal.z > 0.9 for i in p.loop_indices]
    tops = [instance_lightmap_at_loops(crate, e)[top_loops].mean() for e in instances]
    print("instance tops", tops)
    assert tops[0] > 0.01 and abs(tops[1] / tops[0] - 1) < 0.05
    # The material reads them: Attribute nodes of type Object and Instancer.
    attrs = {(n.attribute_type, n.attribute_name) for n in bpy.data.materials["Wood"].node_tree.nodes
             if n.bl_idname == "ShaderNodeAttribute"}
    assert attrs == {('OBJECT', lightmap_apply.SCALE_KEY), ('OBJECT', lightmap_apply.OFFSET_KEY),
                     ('INSTANCER', lightmap_apply.INST_SCALE_KEY), ('INSTANCER', lightmap_apply.INST_OFFSET_KEY)}
    bpy.ops.radiosity.clear()
    assert full_state() == pristine
