"""Lightmap files belong to the .blend and scene that wrote them (issue 15), and a file that was
never saved bakes into images packed inside it.

- Two .blend files in one folder, batch-baked by the command line into the folder's shared
  ``//lightmaps/``: each keeps its own lightmaps, byte-identical to its bake on its own.
- A bake refuses to overwrite a file it did not write (another .blend's, or one no bake wrote),
  naming the file and its owner, and changes nothing.
- An unsaved file bakes into float images packed into the .blend (no file anywhere); they survive
  a save and reopen, a re-bake replaces them, a failed re-bake puts them back, Clear removes them.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from conftest import ROOT, SAMPLES_DIR, open_blend  # noqa: E402
from test_hard_cases_bpy import _raise_on_call, files_in, full_state  # noqa: E402

FAST = ["--quality", "PREVIEW", "--element-size", "0.5", "--texels-per-meter", "3", "--target", "IMAGE_TEXTURES"]


def _make_pair(folder):
    """a.blend (the white room; Pack into .blend on, which the batch command must ignore) and
    b.blend (the same room with a 3x brighter emitter) in ``folder``: same object, material and
    scene names, so without owners their lightmap files would have the same names."""
    folder.mkdir(parents=True, exist_ok=True)
    open_blend(SAMPLES_DIR / "white_room.blend")
    bpy.context.scene.radiosity.pack_lightmaps = True
    bpy.ops.wm.save_as_mainfile(filepath=str(folder / "a.blend"))
    open_blend(SAMPLES_DIR / "white_room.blend")
    mat = bpy.data.materials["Emitter"]
    node = next(n for n in mat.node_tree.nodes if n.type in ('EMISSION', 'BSDF_PRINCIPLED'))
    socket = node.inputs["Strength"] if node.type == 'EMISSION' else node.inputs["Emission Strength"]
    socket.default_value *= 3.0
    bpy.ops.wm.save_as_mainfile(filepath=str(folder / "b.blend"))
    return folder / "a.blend", folder / "b.blend"


def _run_cli(args):
    env = dict(os.environ)
    env.pop("PYTHONPATH", None)
    return subprocess.run([sys.executable, str(ROOT / "tools" / "radiosity_cli.py"), *args], env=env,
                          capture_output=True, text=True, timeout=600)


def _exrs(folder):
    return {k: v for k, v in files_in(folder).items() if k.endswith(".exr")}


def test_batch_bake_of_two_files_in_one_folder_keeps_each_files_lightmaps(addon, tmp_path):
    """The issue's case: ``radiosity_cli.py bake a.blend b.blend --target IMAGE_TEXTURES`` in one
    folder. Both files write into the same ``//lightmaps/``; each file's lightmaps are its own
    (named after it, its header naming it), byte-identical to a bake of that file alone, and
    each saved .blend shows its own files."""
    from radiosity_addon import cli, lightmap_apply
    # Each file alone, in a folder of its own (the owner is recorded relative to the file).
    alone = {}
    for name in ("a", "b"):
        a, b = _make_pair(tmp_path / f"alone_{name}")
        path = a if name == "a" else b
        assert cli.cli_command(["bake", str(path), *FAST]) == 0
        alone[name] = _exrs(path.parent / "lightmaps")
        assert alone[name] and all(k.startswith(f"{name}_Scene_") for k in alone[name]), alone[name]
    # Both in one batch, in one folder.
    a, b = _make_pair(tmp_path / "batch")
    proc = _run_cli(["bake", str(a), str(b), *FAST])
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "2 of 2 file(s) baked" in proc.stderr
    both = _exrs(tmp_path / "batch" / "lightmaps")
    assert both == {**alone["a"], **alone["b"]}          # same names, same bytes
    assert set(alone["a"]).isdisjoint(alone["b"])
    assert alone["a"] != {k.replace("b_", "a_", 1): v for k, v in alone["b"].items()}   # they do differ
    # Each file records its owner, and each saved .blend shows its own files (a was packed in
    # the scene's settings: the batch command wrote files anyway).
    for path, name in ((a, "a"), (b, "b")):
        for f in alone[name]:
            owner = lightmap_apply.file_owner(str(tmp_path / "batch" / "lightmaps" / f))
            assert owner == (str(path), "Scene"), owner
        open_blend(path)
        shown = {os.path.basename(bpy.path.abspath(im.filepath)) for im in bpy.data.images
                 if lightmap_apply.TAG in im.keys()}
        assert shown == set(alone[name]) and not any(im.packed_file for im in bpy.data.images)


def test_bake_refuses_to_overwrite_lightmaps_it_did_not_write(addon, tmp_path):
    """a.blend's bake would write the file names b.blend's lightmap sits under (copied there), or a
    file no bake wrote: refused before anything changes, naming the file and its owner."""
    from radiosity_addon import cli, lightmap_apply, operators
    a, b = _make_pair(tmp_path)
    assert cli.cli_command(["bake", str(b), *FAST]) == 0
    maps = tmp_path / "lightmaps"
    b_file = next(maps.glob("b_Scene_Lightmap_Atlas*.exr"))
    target = maps / b_file.name.replace("b_", "a_", 1)
    for content, owner in ((b_file.read_bytes(), f"belongs to '{b}', scene 'Scene'"),
                           (b"not an image", "no radiosity bake recorded itself as its owner")):
        target.write_bytes(content)
        open_blend(a)
        props = bpy.context.scene.radiosity
        props.pack_lightmaps = False
        for key, value in dict(quality='PREVIEW', element_size=0.5, texels_per_meter=3.0).items():
            setattr(props, key, value)
        before = full_state(maps)
        with pytest.raises(operators.BakeError) as info:
            operators.bake(bpy.context)
        message = str(info.value)
        assert str(target) in message and owner in message, message
        assert full_state(maps) == before
    # Its own files it does overwrite: bake, then bake again.
    target.unlink()
    operators.bake(bpy.context)
    first = files_in(maps)
    bpy.context.scene.radiosity.texels_per_meter = 4.0
    operators.bake(bpy.context)
    again = files_in(maps)
    assert set(again) == set(first) and again != first
    assert lightmap_apply.file_owner(str(target)) == (str(a), "Scene")


# --- Unsaved files -------------------------------------------------------------------------------

def _unsaved_room():
    bpy.ops.wm.read_homefile(use_empty=True)
    from test_hard_cases_bpy import _grid, _lamp, _material, _mesh, _object
    _object("Floor", _mesh("Floor", *_grid(-1, 1, -1, 1, 4), _material("White", (0.8,) * 3)))
    _lamp((0.0, 0.2), 0.3, 1.0)
    props = bpy.context.scene.radiosity
    for key, value in dict(target='IMAGE_TEXTURES', bake_type='LIGHT', output_dir="//lightmaps/",
                           texels_per_meter=8.0, quality='PREVIEW', element_size=0.25).items():
        setattr(props, key, value)
    assert not bpy.data.filepath
    return props


def _pixels(img):
    px = np.empty(img.size[0] * img.size[1] * 4, np.float32)
    img.pixels.foreach_get(px)
    return px.reshape(img.size[1], img.size[0], 4)[..., :3]


def test_unsaved_file_bakes_into_packed_images(addon, tmp_path, monkeypatch):
    """Never saved, output folder relative to it: the bake packs float images into the .blend
    (no file written anywhere, the report says so), equal to the core's texels within half
    precision; they survive a save and reopen; a re-bake replaces them (one image per object, same
    names); a re-bake failing while writing into the .blend puts them back; Clear removes them."""
    from radiosity_addon import lightmap_apply, operators
    monkeypatch.chdir(tmp_path)
    props = _unsaved_room()
    job = operators.prepare(bpy.context)
    output = operators.compute(job)
    notes = operators.finish(bpy.context, job, output)
    assert any("packed into the .blend" in n and "never saved" in n for n in notes), notes
    assert files_in(tmp_path) == {}
    floor = bpy.data.objects["Floor"]
    img = floor.radiosity.lightmap
    assert img is not None and img.packed_file is not None and img.name == "Lightmap Floor"
    assert img.filepath == "//lightmaps/untitled_Scene_Lightmap_Floor.exr"
    k = next(i for i, m in enumerate(output.lightmaps.lightmaps)
             if job.info.objects[m.objects[0]].name == "Floor")
    core_px = output.lightmaps.lightmaps[k].image
    assert np.allclose(_pixels(img), core_px, rtol=2e-3, atol=1e-4) and core_px.max() > 0.01
    first = full_state()

    # A re-bake whose write-back fails half-way puts the packed images back as they were.
    calls = _raise_on_call(monkeypatch, lightmap_apply, "hook_material", "injected failure", 1, once=True)
    with pytest.raises(operators.BakeFailed):
        operators.finish(bpy.context, job, output)
    assert calls[0] > 1
    monkeypatch.undo()
    monkeypatch.chdir(tmp_path)
    assert full_state() == first
    assert np.allclose(_pixels(floor.radiosity.lightmap), core_px, rtol=2e-3, atol=1e-4)

    # A re-bake replaces them: the same images by name, brighter.
    props.texels_per_meter = 6.0
    operators.bake(bpy.context)
    img = floor.radiosity.lightmap
    assert img.name == "Lightmap Floor" and img.packed_file is not None
    assert sorted(i.name for i in bpy.data.images) == sorted(first["images"])
    assert tuple(img.size) != tuple(first["images"]["Lightmap Floor"][2])
    baked = _pixels(img).copy()

    # Saved and reopened, the packed images are still there, linear.
    saved = tmp_path / "saved.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(saved))
    open_blend(saved)
    img = bpy.data.objects["Floor"].radiosity.lightmap
    assert img.packed_file is not None and np.allclose(_pixels(img), baked, atol=1e-6)
    assert files_in(tmp_path) == {"saved.blend": files_in(tmp_path)["saved.blend"]}

    # Clear removes them.
    bpy.ops.radiosity.clear()
    assert not [i for i in bpy.data.images if lightmap_apply.TAG in i.keys()]


def test_unsaved_file_with_an_absolute_folder_writes_files(addon, tmp_path):
    """The user asked for a folder: files there, owned by 'an unsaved .blend', and a re-bake of the
    same session overwrites them (its images show them)."""
    from radiosity_addon import lightmap_apply, operators
    props = _unsaved_room()
    props.output_dir = str(tmp_path / "maps")
    operators.bake(bpy.context)
    names = sorted(files_in(tmp_path / "maps"))
    assert names and all(n.startswith("untitled_Scene_") for n in names)
    img = bpy.data.objects["Floor"].radiosity.lightmap
    assert img.packed_file is None and os.path.isfile(bpy.path.abspath(img.filepath))
    assert lightmap_apply.file_owner(bpy.path.abspath(img.filepath)) == ("", "Scene")
    props.texels_per_meter = 6.0
    operators.bake(bpy.context)
    assert sorted(files_in(tmp_path / "maps")) == names
