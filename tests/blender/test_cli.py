"""The batch command line: ``blender -c radiosity bake ...`` is ``cli.cli_command(argv)``; the bpy
module has no ``-c``, so it is called directly, and the repo entry points run in subprocesses."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import pytest

bpy = pytest.importorskip("bpy")

from conftest import ROOT, SAMPLES_DIR, attribute_values, open_blend  # noqa: E402

FAST = ["--target", "VERTEX_COLORS", "--quality", "PREVIEW", "--element-size", "0.5"]


@pytest.fixture
def cornell_copy(tmp_path):
    path = tmp_path / "in" / "cornell.blend"
    path.parent.mkdir()
    shutil.copy(SAMPLES_DIR / "cornell_box.blend", path)
    return path


def broken_file(tmp_path):
    path = tmp_path / "in" / "broken.blend"
    path.parent.mkdir(exist_ok=True)
    path.write_bytes(b"BLENDER-v999 this is not a blend file" * 10)
    return path


def test_cli_command_is_registered(addon):
    from radiosity_addon import cli
    assert cli._handle is not None


def test_cli_bakes_a_file(addon, cornell_copy, tmp_path, capfd):
    from radiosity_addon import cli
    out = tmp_path / "out" / "baked.blend"
    out.parent.mkdir()
    code = cli.cli_command(["bake", str(cornell_copy), "--output", str(out), "--bake-type", "LIGHT", *FAST])
    assert code == 0
    err = capfd.readouterr().err
    assert "1 of 1 file(s) baked" in err and "%" in err  # summary and progress on stderr
    open_blend(out)
    values = attribute_values(bpy.data.objects["Floor"].data)
    assert values is not None and values[:, :3].max() > 0
    # The input was not modified.
    open_blend(cornell_copy)
    assert bpy.data.objects["Floor"].data.color_attributes.get("Radiosity") is None


def test_cli_skips_broken_file_and_fails(addon, cornell_copy, tmp_path, capfd):
    from radiosity_addon import cli
    broken = broken_file(tmp_path)
    missing = tmp_path / "in" / "missing.blend"
    outdir = tmp_path / "out"
    code = cli.cli_command(["bake", str(broken), str(missing), str(cornell_copy), "--output", str(outdir),
                            "--vertex-mode", "ELEMENT_MESH", *FAST])
    assert code == 1
    err = capfd.readouterr().err
    assert "FAILED" in err and "broken.blend" in err and "1 of 3 file(s) baked" in err
    assert (outdir / "cornell.blend").exists() and not (outdir / "broken.blend").exists()
    open_blend(outdir / "cornell.blend")
    assert "Radiosity Results" in bpy.data.collections


def test_cli_bad_arguments(addon, tmp_path):
    from radiosity_addon import cli
    assert cli.cli_command(["bake"]) == 2
    assert cli.cli_command(["bake", "a.blend", "--quality", "ULTRA"]) == 2
    assert cli.cli_command(["bake", "a.blend", "b.blend", "--output", str(tmp_path / "x.blend")]) == 2
    assert not (tmp_path / "x.blend").exists()


def run(args, cwd):
    env = dict(os.environ)
    env.pop("PYTHONPATH", None)
    return subprocess.run([sys.executable, *args], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=300)


def test_repo_entry_points_exit_codes(tmp_path):
    broken = broken_file(tmp_path)
    # The script works from any directory; the module form from the repository root.
    proc = run([str(ROOT / "tools" / "radiosity_cli.py"), "bake", str(broken)], cwd=tmp_path)
    assert proc.returncode == 1, proc.stderr
    assert "FAILED" in proc.stderr and "0 of 1 file(s) baked" in proc.stderr
    proc = run(["-m", "radiosity_addon.cli", "bake"], cwd=ROOT)
    assert proc.returncode == 2, proc.stderr


def stats_lines(out):
    """The RADIOSITY_STATS records a run printed on stdout."""
    from radiosity_addon import cli
    return [json.loads(line[len(cli.STATS_PREFIX):]) for line in out.splitlines()
            if line.startswith(cli.STATS_PREFIX)]


def test_parse_overrides_converts_to_field_types(addon):
    from radiosity_addon import cli, get_core
    Settings = get_core().Settings
    got = cli.parse_overrides(["method=gauss_seidel", "rays_per_ff=8", "tolerance=1e-4", "gap_cuts=off",
                               "element_size=none", "patch_size=0.5", "memory_budget=8e9"], Settings)
    assert got == dict(method="gauss_seidel", rays_per_ff=8, tolerance=1e-4, gap_cuts=False, element_size=None,
                       patch_size=0.5, memory_budget=8_000_000_000)
    assert type(got["rays_per_ff"]) is int and type(got["gap_cuts"]) is bool
    with pytest.raises(ValueError, match="not a core.Settings field; valid: .*rays_per_ff"):
        cli.parse_overrides(["rays_per_ffx=8"], Settings)
    for bad in ("rays_per_ff=2.5", "gap_cuts=maybe", "tolerance=x", "rays_per_ff"):
        with pytest.raises(ValueError, match="--set"):
            cli.parse_overrides([bad], Settings)


def test_cli_set_reaches_the_solver_and_stats_line(addon, cornell_copy, tmp_path, capfd):
    from radiosity_addon import cli
    out = tmp_path / "out.blend"
    code = cli.cli_command(["bake", str(cornell_copy), "--output", str(out), *FAST,
                            "--set", "element_size=0.6", "--set", "rays_per_ff=2"])
    assert code == 0
    captured = capfd.readouterr()
    (rec,) = stats_lines(captured.out)
    assert rec["ok"] and rec["file"] == str(cornell_copy)
    assert rec["settings"]["element_size"] == pytest.approx(0.6)     # --set wins over --element-size 0.5
    assert rec["stats"]["n_elements"] > 0 and rec["stats"]["n_patches"] > 0
    assert rec["estimate"]["elements"] > 0 and rec["triangles"] > 0
    assert {"export", "meshing", "form factors", "write", "save", "total"} <= set(rec["seconds"])
    # An unknown field is a command-line error naming the valid ones; nothing is baked.
    assert cli.cli_command(["bake", str(cornell_copy), "--set", "no_such_field=1"]) == 2
    err = capfd.readouterr().err
    assert "no_such_field" in err and "rays_per_ff" in err


def test_cli_refusal_is_a_stats_record(addon, cornell_copy, tmp_path, capfd):
    from radiosity_addon import cli
    code = cli.cli_command(["bake", str(cornell_copy), "--output", str(tmp_path / "o.blend"), *FAST,
                            "--solver", "TWO_LEVEL", "--set", "memory_budget=1000"])
    assert code == 1
    (rec,) = stats_lines(capfd.readouterr().out)
    assert not rec["ok"] and rec["message"].startswith("Too many elements")
    assert rec["estimate"]["bytes"] > 1000 and "stats" not in rec
    assert not (tmp_path / "o.blend").exists()


def test_cli_image_textures_go_beside_the_output(addon, tmp_path, capfd):
    from radiosity_addon import cli, optional_module
    if optional_module("lightmap_apply") is None:
        pytest.skip("lightmap_apply is not installed")
    src = tmp_path / "in" / "white.blend"
    src.parent.mkdir()
    shutil.copy(SAMPLES_DIR / "white_room.blend", src)
    out = tmp_path / "out" / "white_baked.blend"
    code = cli.cli_command(["bake", str(src), "--output", str(out), "--target", "IMAGE_TEXTURES",
                            "--quality", "PREVIEW", "--element-size", "0.5", "--texels-per-meter", "3"])
    assert code == 0
    maps = sorted((tmp_path / "out" / "lightmaps").glob("*.exr"))
    assert maps and not (tmp_path / "in" / "lightmaps").exists()
    open_blend(out)
    assert bpy.context.scene.radiosity.output_dir == "//lightmaps/"
    images = [im for im in bpy.data.images if im.filepath]
    assert images and all(os.path.isfile(bpy.path.abspath(im.filepath)) for im in images)
    # The stats line counts the texels of the lightmaps written (--texels-per-meter 3).
    (rec,) = stats_lines(capfd.readouterr().out)
    assert rec["ok"] and rec["lightmaps"]["images"] == len(maps)
    assert 0 < rec["lightmaps"]["texels"] <= rec["lightmaps"]["pixels"]
    assert "lightmaps" in rec["seconds"]
