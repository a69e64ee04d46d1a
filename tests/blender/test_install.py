"""The built extension zip installs and works like any Blender extension.

Builds the zip with tools/build_extension.py (Blender's own validate + build), then, in fresh
processes with BLENDER_USER_RESOURCES pointing to a temporary folder (it must be set before
``import bpy``), installs it with ``bpy.ops.extensions.package_install_files``, bakes the Cornell
box through the installed package, and enables / disables it again in a new process.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap

import pytest

pytest.importorskip("bpy")

from conftest import ROOT, SAMPLES_DIR  # noqa: E402

MODULE = "bl_ext.user_default.radiosity"

INSTALL = textwrap.dedent(f"""
    import json, os, sys
    import bpy
    zip_path, blend = sys.argv[1:3]
    bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
    pkg = sys.modules["{MODULE}"]
    core = pkg.radiosity_addon.get_core()
    bpy.ops.wm.open_mainfile(filepath=blend, load_ui=False)
    props = bpy.context.scene.radiosity
    props.target, props.quality, props.element_size = 'VERTEX_COLORS', 'PREVIEW', 0.5
    result = bpy.ops.radiosity.bake()
    attr = bpy.data.objects["Floor"].data.color_attributes.get("Radiosity")
    site = os.path.join(os.environ["BLENDER_USER_RESOURCES"], "extensions", ".local", "lib",
                        "python3.11", "site-packages")
    bpy.ops.wm.save_userpref()
    print("RESULT " + json.dumps(dict(
        operator=hasattr(bpy.types, "RADIOSITY_OT_bake"), core=core.__name__,
        addon_file=pkg.__file__, bake=sorted(result), attribute=attr is not None,
        wheels=sorted({{n.split(".")[0].split("-")[0] for n in os.listdir(site)}} & {{"embreex", "xatlas"}})
               if os.path.isdir(site) else [],
        cli=pkg.radiosity_addon.cli._handle is not None)))
""")

ENABLE = textwrap.dedent(f"""
    import json, sys
    import bpy, addon_utils
    before = hasattr(bpy.types, "RADIOSITY_OT_bake")
    addon_utils.enable("{MODULE}", default_set=True)
    enabled = hasattr(bpy.types, "RADIOSITY_OT_bake") and hasattr(bpy.types.Scene, "radiosity")
    addon_utils.disable("{MODULE}", default_set=True)
    disabled = not hasattr(bpy.types, "RADIOSITY_OT_bake") and not hasattr(bpy.types.Scene, "radiosity")
    print("RESULT " + json.dumps(dict(before=before, enabled=enabled, disabled=disabled)))
""")


def run_python(code, args, env, cwd):
    proc = subprocess.run([sys.executable, "-c", code, *map(str, args)], env=env, cwd=cwd,
                          capture_output=True, text=True, timeout=600)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, f"child failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return json.loads(lines[-1][len("RESULT "):])


@pytest.fixture(scope="module")
def extension_zip(tmp_path_factory):
    out = tmp_path_factory.mktemp("build")
    proc = subprocess.run([sys.executable, str(ROOT / "tools" / "build_extension.py"), "--output-dir", str(out)],
                          capture_output=True, text=True, timeout=600)
    if proc.returncode != 0:
        if "wheels still missing" in proc.stderr:
            pytest.skip("the extension's wheels could not be downloaded (no network?)")
        pytest.fail(f"build failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-2000:]}")
    zips = sorted(out.glob("radiosity-*.zip"))
    assert len(zips) == 1
    return zips[0]


def test_zip_contents(extension_zip):
    import zipfile
    names = zipfile.ZipFile(extension_zip).namelist()
    assert "blender_manifest.toml" in names and "__init__.py" in names
    assert "radiosity_addon/operators.py" in names and "core/solve/driver.py" in names
    assert any(n.startswith("wheels/embreex-") for n in names)
    assert any(n.startswith("wheels/xatlas-") for n in names)
    # Tests, tools, samples, benchmarks and OpenImageIO stay out.
    assert not [n for n in names if n.split("/")[0] in ("tests", "tools", "sample_blends", "bench", "docs")]
    assert not [n for n in names if "openimageio" in n.lower() or n.endswith(".blend")]


def test_install_zip_into_isolated_user_folder(extension_zip, tmp_path):
    user = tmp_path / "user"
    user.mkdir()
    blend = tmp_path / "cornell.blend"
    shutil.copy(SAMPLES_DIR / "cornell_box.blend", blend)
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(user))
    env.pop("PYTHONPATH", None)
    # cwd outside the repository, so that nothing is imported from the source tree.
    got = run_python(INSTALL, [extension_zip, blend], env, cwd=tmp_path)
    assert got["operator"] and got["cli"]
    assert got["core"] == f"{MODULE}.core"
    assert str(user) in got["addon_file"]
    assert got["bake"] == ["FINISHED"] and got["attribute"]
    assert got["wheels"] == ["embreex", "xatlas"]

    # A fresh process finds the installed extension and enables / disables it.
    got = run_python(ENABLE, [], env, cwd=tmp_path)
    assert got["enabled"] and got["disabled"]
