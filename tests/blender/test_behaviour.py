"""What a bake may change: nothing on cancel or refusal, only its own outputs on re-bake, and
nothing left after Clear. Plus the checks a user sees before a bake starts."""

from __future__ import annotations

import re

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from conftest import attribute_values, snapshot  # noqa: E402

# These tests are about what changes in the file, not accuracy: coarse and loose to stay fast.
FAST = dict(element_size=0.5, tolerance=0.05)


def cancel_after(n):
    """A cancel callback that asks to stop once the solve has reported progress ``n`` times."""
    calls = {"progress": 0}

    def progress(fraction, message=""):
        calls["progress"] += 1

    def cancel():
        return calls["progress"] >= n

    return progress, cancel, calls


def all_values():
    return {ob.name: attribute_values(ob.data).copy() for ob in bpy.data.objects
            if ob.type == 'MESH' and ob.data.color_attributes.get("Radiosity") is not None}


def add_user_colours():
    """User data the bake must never touch: an active 'Paint' attribute and a 'Radiosity' one."""
    floor = bpy.data.objects["Floor"].data
    paint = floor.color_attributes.new("Paint", 'BYTE_COLOR', 'POINT')
    paint.data.foreach_set("color", np.full(len(paint.data) * 4, 0.25, np.float32))
    floor.color_attributes.active_color_name = "Paint"
    floor.color_attributes.default_color_name = "Paint"
    ceiling = bpy.data.objects["Ceiling"].data
    mine = ceiling.color_attributes.new("Radiosity", 'BYTE_COLOR', 'CORNER')
    mine.data.foreach_set("color", np.full(len(mine.data) * 4, 0.5, np.float32))


@pytest.mark.parametrize("mode", ["MESH_VERTICES", "ELEMENT_MESH"])
def test_cancel_leaves_file_unchanged(sample, mode):
    from radiosity_addon import operators
    import core
    sample("white_room", vertex_mode=mode, **FAST)
    before = snapshot()
    progress, cancel, calls = cancel_after(3)
    with pytest.raises(core.Cancelled):
        operators.bake(bpy.context, progress=progress, cancel=cancel)
    assert calls["progress"] >= 3
    assert snapshot() == before


def test_cancelled_rebake_keeps_previous_results(sample):
    from radiosity_addon import operators
    import core
    sample("white_room", **FAST)
    assert bpy.ops.radiosity.bake() == {'FINISHED'}
    before, values = snapshot(), all_values()
    progress, cancel, _ = cancel_after(2)
    with pytest.raises(core.Cancelled):
        operators.bake(bpy.context, progress=progress, cancel=cancel)
    assert snapshot() == before
    after = all_values()
    assert after.keys() == values.keys()
    assert all(np.array_equal(after[k], values[k]) for k in values)


def test_worker_thread_reports_progress_and_cancels(sample):
    """The modal operator's worker: progress reaches the main thread, cancel stops it cleanly,
    and nothing changes until the main thread writes a finished solution."""
    import time
    from radiosity_addon import operators
    sample("white_room")
    before = snapshot()
    job = operators.prepare(bpy.context)
    worker = operators.BackgroundSolve(job).start()
    t0 = time.perf_counter()
    while worker.alive and worker.progress()[0] <= 0.0 and time.perf_counter() - t0 < 60:
        time.sleep(0.01)
    assert worker.progress()[0] > 0.0
    worker.cancel()
    worker.join(60)
    assert not worker.alive and worker.result[0] == 'cancelled'
    assert snapshot() == before

    job = operators.prepare(bpy.context)
    job.settings.tolerance = 0.05
    worker = operators.BackgroundSolve(job).start()
    ticks = 0
    while worker.alive:  # the main thread stays free while the worker solves
        ticks += 1
        time.sleep(0.02)
    assert worker.result[0] == 'ok', worker.result
    assert snapshot() == before
    assert isinstance(worker.result[1], operators.BakeOutput)
    operators.finish(bpy.context, job, worker.result[1])
    assert attribute_values(bpy.data.objects["Floor"].data) is not None


def test_failed_solve_leaves_file_unchanged(sample, monkeypatch):
    from radiosity_addon import operators
    sample("cornell_box")
    add_user_colours()
    before = snapshot()

    def broken(job, progress=None, cancel=None):
        raise RuntimeError("solver exploded")
    monkeypatch.setattr(operators, "run_solve", broken)
    with pytest.raises(RuntimeError, match="exploded"):
        operators.bake(bpy.context)
    assert snapshot() == before


@pytest.mark.parametrize("mode", ["MESH_VERTICES", "ELEMENT_MESH"])
def test_rebake_is_idempotent(sample, mode):
    sample("cornell_box", vertex_mode=mode, **FAST)
    assert bpy.ops.radiosity.bake() == {'FINISHED'}
    first, first_values = snapshot(), all_values()
    assert bpy.ops.radiosity.bake() == {'FINISHED'}
    assert snapshot() == first  # no duplicate attributes, objects, meshes, collections
    second = all_values()
    assert second.keys() == first_values.keys()
    for k in first_values:
        assert np.allclose(second[k], first_values[k], rtol=1e-5, atol=1e-7), k


def test_switching_modes_replaces_previous_outputs(sample):
    scene = sample("cornell_box", vertex_mode='MESH_VERTICES', **FAST)
    assert bpy.ops.radiosity.bake() == {'FINISHED'}
    scene.radiosity.vertex_mode = 'ELEMENT_MESH'
    assert bpy.ops.radiosity.bake() == {'FINISHED'}
    originals = [ob for ob in scene.objects if ob.type == 'MESH' and "radiosity_result" not in ob.keys()]
    assert all(ob.data.color_attributes.get("Radiosity") is None for ob in originals)
    scene.radiosity.vertex_mode = 'MESH_VERTICES'
    assert bpy.ops.radiosity.bake() == {'FINISHED'}
    assert "Radiosity Results" not in bpy.data.collections
    assert not [ob for ob in bpy.data.objects if "radiosity_result" in ob.keys()]


def test_element_mesh_rebake_replaces_the_objects_under_their_names(sample):
    # The new element meshes are made while the old ones still exist (so a failed write can put
    # them back); once the old ones are gone the new ones take their names, not 'Floor_radiosity.001'.
    scene = sample("cornell_box", vertex_mode='ELEMENT_MESH', **FAST)
    assert bpy.ops.radiosity.bake() == {'FINISHED'}
    first = sorted(ob.name for ob in scene.objects if "radiosity_result" in ob.keys())
    assert bpy.ops.radiosity.bake() == {'FINISHED'}
    second = [ob for ob in scene.objects if "radiosity_result" in ob.keys()]
    assert sorted(ob.name for ob in second) == first
    assert all(ob.data.name == ob.name for ob in second)
    assert len([c for c in bpy.data.collections if c.name.startswith("Radiosity Results")]) == 1


@pytest.mark.parametrize("mode", ["MESH_VERTICES", "ELEMENT_MESH"])
def test_clear_removes_everything_and_keeps_user_data(sample, mode):
    sample("cornell_box", vertex_mode=mode, **FAST)
    add_user_colours()
    before = snapshot()
    ceiling_before = attribute_values(bpy.data.objects["Ceiling"].data).copy()
    assert bpy.ops.radiosity.bake() == {'FINISHED'}
    assert snapshot() != before
    # The user's own 'Radiosity' attribute on the ceiling was not overwritten.
    assert np.array_equal(attribute_values(bpy.data.objects["Ceiling"].data), ceiling_before)
    assert bpy.ops.radiosity.clear() == {'FINISHED'}
    assert snapshot() == before
    assert np.array_equal(attribute_values(bpy.data.objects["Ceiling"].data), ceiling_before)


# --- Validation before baking ------------------------------------------------------------------

def refused(match):
    from radiosity_addon import operators
    with pytest.raises(operators.BakeError, match=match):
        operators.prepare(bpy.context)
    before = snapshot()
    # The operator reports the same error and cancels (bpy.ops turns an ERROR report into RuntimeError).
    with pytest.raises(RuntimeError, match=match):
        bpy.ops.radiosity.bake()
    assert snapshot() == before


def test_refuses_nothing_to_bake(addon):
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.context.scene.radiosity.target = 'VERTEX_COLORS'
    refused("Nothing to bake")


def test_refuses_when_nothing_included(sample):
    sample("cornell_box")
    for ob in bpy.data.objects:
        ob.radiosity.include = False
    refused("Nothing to bake")


def test_refuses_without_light(sample):
    sample("cornell_box")
    light = bpy.data.materials["Light"]
    next(n for n in light.node_tree.nodes if n.type == 'BSDF_PRINCIPLED').inputs['Emission Strength'].default_value = 0
    refused("No light in the scene")


def test_refuses_huge_element_count_with_estimate(sample):
    sample("cornell_box", element_size=0.002, solver='TWO_LEVEL')
    refused(r"Too many elements: about [\d,]+ elements .* GB")


def test_auto_solver_takes_the_hierarchy_where_the_two_level_mesh_is_large(sample):
    """Solver Automatic (the default): the Cornell box as it is solves two-level; at 2 mm elements
    (far over the two-level budget) the hierarchical solver takes it instead of a refusal, and the
    report says which; over the hierarchy's own budget the refusal says so."""
    import dataclasses

    import core
    from radiosity_addon import operators
    sample("cornell_box")
    assert bpy.context.scene.radiosity.solver == 'AUTO'
    report = {}
    job = operators.prepare(bpy.context, report=report)
    assert report["settings"]["method"] == "shooting" and job.estimate["patches"] > 0
    bpy.context.scene.radiosity.element_size = 0.002
    report = {}
    job = operators.prepare(bpy.context, report=report)
    assert report["settings"]["method"] == "hierarchical"
    two = core.estimate(job.scene, dataclasses.replace(job.settings, method="shooting"))
    assert two["bytes"] > job.settings.memory_budget      # the two-level mesh would be refused
    assert job.estimate["bytes"] <= job.settings.memory_budget
    with pytest.raises(operators.BakeError, match=r"Too many links for the hierarchical solver: .* GB") as info:
        operators.prepare(bpy.context, overrides=dict(memory_budget=1000))
    # It says how many triangle sides would fit (none at a 1000-byte budget: about 1).
    assert re.search(r"about [\d,]+ sides fit", str(info.value)), str(info.value)


def test_hierarchical_estimate_samples_on_the_worker_and_refuses_there(sample):
    """The hierarchical estimate's sampled refinement makes the solve's first stage (seconds on a
    large scene): ``prepare`` (the UI's main thread) checks only the tree's lower bound, and
    ``compute`` (its worker thread) samples and refuses over the budget, saying what would fit,
    before the solve allocates anything, with the file unchanged."""
    import core
    import core.hierarchy as hier
    from radiosity_addon import operators
    sample("cornell_box")
    bpy.context.scene.radiosity.element_size = 0.002
    before = snapshot()
    job = operators.prepare(bpy.context)
    assert job.estimate["bound"] and not [k for k in hier._PROBES if k[0] == id(job.scene)]
    sampled = core.estimate(job.scene, job.settings)
    assert not sampled["bound"] and sampled["bytes"] > job.estimate["bytes"]
    # A budget the tree fits in but the links do not: prepare accepts, compute refuses.
    budget = (job.estimate["bytes"] + sampled["bytes"]) // 2
    job = operators.prepare(bpy.context, overrides=dict(memory_budget=budget))
    report = {}
    with pytest.raises(operators.BakeError, match=r"Too many links for the hierarchical solver: about") as info:
        operators.compute(job, report=report)
    assert re.search(r"about [\d,]+ sides fit", str(info.value)), str(info.value)
    assert report["estimate"]["links"] > 0 and "stats" not in report
    assert snapshot() == before
    # Within the budget the sample runs in compute, and the solve takes its first stage over.
    import importlib
    prepare = importlib.import_module("core.solve.prepare")   # (core.solve is also the function)
    job = operators.prepare(bpy.context)
    report = {}
    out = operators.compute(job, report=report)
    assert not job.estimate["bound"] and report["estimate"]["links"] == job.estimate["links"]
    assert [k for k in hier._PROBES if k[0] == id(job.scene)]
    assert not prepare.kept(job.scene) and out.solution.stats.n_links > 0


def test_unsaved_file_with_relative_output_folder_is_not_refused_for_it(addon):
    """An unsaved file packs its lightmaps (test_lightmap_files.py): the bake goes on to the next
    check (here: nothing to bake) instead of asking to save first."""
    from radiosity_addon import optional_module
    bpy.ops.wm.read_homefile(use_empty=True)
    props = bpy.context.scene.radiosity
    props.target = 'IMAGE_TEXTURES'
    props.output_dir = "//lightmaps/"
    if optional_module("lightmap_apply") is None:
        refused("lightmap module")
    else:
        refused("Nothing to bake")


def test_results_of_other_scenes_are_left_alone(sample):
    a = sample("cornell_box", vertex_mode='ELEMENT_MESH', **FAST)
    assert bpy.ops.radiosity.bake() == {'FINISHED'}
    results_a = sorted(ob.name for ob in a.objects if "radiosity_result" in ob.keys())
    b = bpy.data.scenes.new("Other")
    for name in ("Floor", "Ceiling", "Light"):
        b.collection.objects.link(bpy.data.objects[name])
    for key, value in dict(target='VERTEX_COLORS', quality='PREVIEW', vertex_mode='ELEMENT_MESH', **FAST).items():
        setattr(b.radiosity, key, value)
    bpy.context.window.scene = b
    assert bpy.ops.radiosity.bake() == {'FINISHED'}
    assert len([ob for ob in b.objects if "radiosity_result" in ob.keys()]) == 3
    assert bpy.ops.radiosity.clear() == {'FINISHED'}
    assert not [ob for ob in b.objects if "radiosity_result" in ob.keys()]
    assert sorted(ob.name for ob in a.objects if "radiosity_result" in ob.keys()) == results_a


def test_image_textures_cancel_in_lightmap_stage_writes_nothing(sample, tmp_path):
    """Image Textures: the worker also bakes the texels; cancelling there leaves file and folder."""
    from radiosity_addon import operators, optional_module
    import core
    if optional_module("lightmap_apply") is None:
        pytest.skip("lightmap_apply is not installed")
    out = tmp_path / "maps"
    sample("white_room", target='IMAGE_TEXTURES', output_dir=str(out), texels_per_meter=4.0, **FAST)
    before = snapshot()
    seen = []

    def progress(fraction, message=""):
        seen.append(message)

    with pytest.raises(core.Cancelled):
        operators.bake(bpy.context, progress=progress, cancel=lambda: bool(seen) and seen[-1].startswith("lightmaps:"))
    assert any(m.startswith("lightmaps:") for m in seen)
    assert snapshot() == before
    assert not out.exists() or not list(out.iterdir())


def test_objects_that_cannot_take_corner_colours_are_reported(sample):
    """Shared meshes, topology-changing modifiers: skipped with a note, never written wrongly."""
    from radiosity_addon import operators
    scene = sample("cornell_box", **FAST)
    twin = bpy.data.objects.new("ShortBoxTwin", bpy.data.objects["ShortBox"].data)
    twin.location = (-0.5, -0.6, 0.0)
    scene.collection.objects.link(twin)
    bpy.data.objects["TallBox"].modifiers.new("Subsurf", 'SUBSURF').levels = 1
    notes, _ = operators.bake(bpy.context)
    text = "\n".join(notes)
    assert "shares its mesh" in text and "'ShortBox" in text
    assert "change its topology" in text and "Element Mesh" in text
    assert bpy.data.objects["TallBox"].data.color_attributes.get("Radiosity") is None
    assert bpy.data.objects["ShortBox"].data.color_attributes.get("Radiosity") is not None


def test_invoke_in_background_runs_synchronously(sample):
    """What the Bake button calls (invoke) falls back to the synchronous bake without a UI."""
    sample("white_room", **FAST)
    assert bpy.app.background
    assert bpy.ops.radiosity.bake('INVOKE_DEFAULT') == {'FINISHED'}
    assert attribute_values(bpy.data.objects["Floor"].data) is not None
