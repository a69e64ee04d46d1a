"""Build the extension zip: fetch the manifest's wheels, then Blender's own validate + build.

    .venv/bin/python tools/build_extension.py                 # -> build/radiosity-<version>.zip
    .venv/bin/python tools/build_extension.py --validate-only
    .venv/bin/python tools/build_extension.py --no-download   # wheels/ already filled

Blender's extension tool (what ``blender --command extension validate|build`` runs) ships inside
the bpy wheel as ``bpy/<version>/scripts/addons_core/bl_pkg/cli/blender_ext.py`` and runs with
plain Python. Wheels listed in blender_manifest.toml (``./wheels/<file>.whl``) that are missing
are downloaded with pip for CPython 3.11 / manylinux x86-64 (the platforms Blender 4.5 and 5.0
use on Linux). Exit status is non-zero when any step fails.
"""

from __future__ import annotations

import argparse
import glob
import importlib.util
import os
import re
import subprocess
import sys
import tomllib

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PLATFORM_TAGS = ("manylinux_2_28_x86_64", "manylinux2014_x86_64")


def blender_ext_path():
    """Path of blender_ext.py inside the installed bpy package."""
    spec = importlib.util.find_spec("bpy")
    if spec is None or not spec.submodule_search_locations:
        raise SystemExit("build_extension: the bpy module is not installed in this Python "
                         f"({sys.executable}); use the project's venv")
    base = list(spec.submodule_search_locations)[0]
    found = sorted(glob.glob(os.path.join(base, "*", "scripts", "addons_core", "bl_pkg", "cli", "blender_ext.py")))
    if not found:
        raise SystemExit(f"build_extension: no blender_ext.py under {base}")
    return found[-1]


def wheel_requirement(filename):
    """'embreex-4.4.0.post1-cp311-...whl' -> 'embreex==4.4.0.post1'."""
    m = re.match(r"([^-]+)-([^-]+)-", os.path.basename(filename))
    if not m:
        raise SystemExit(f"build_extension: cannot read name and version from wheel {filename!r}")
    return f"{m.group(1).replace('_', '-')}=={m.group(2)}"


def fetch_wheels(manifest):
    """Download every wheel the manifest lists and wheels/ lacks. Returns the missing ones left."""
    wanted = [os.path.normpath(os.path.join(ROOT, w)) for w in manifest.get("wheels", [])]
    missing = [w for w in wanted if not os.path.isfile(w)]
    if not missing:
        return []
    dest = os.path.dirname(missing[0])
    os.makedirs(dest, exist_ok=True)
    cmd = [sys.executable, "-m", "pip", "download", "--no-deps", "--only-binary=:all:",
           "--python-version", "3.11", "-d", dest]
    for tag in PLATFORM_TAGS:
        cmd += ["--platform", tag]
    cmd += [wheel_requirement(w) for w in missing]
    print("build_extension:", " ".join(cmd), file=sys.stderr)
    subprocess.run(cmd, check=False)
    return [w for w in wanted if not os.path.isfile(w)]


def run(cmd):
    print("build_extension:", " ".join(cmd), file=sys.stderr)
    return subprocess.run(cmd).returncode


def main(argv):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--output-dir", default=os.path.join(ROOT, "build"))
    ap.add_argument("--no-download", action="store_true", help="do not fetch missing wheels")
    ap.add_argument("--validate-only", action="store_true")
    ap.add_argument("--split-platforms", action="store_true", help="one zip per platform")
    args = ap.parse_args(argv)

    with open(os.path.join(ROOT, "blender_manifest.toml"), "rb") as fh:
        manifest = tomllib.load(fh)
    if not args.no_download:
        still = fetch_wheels(manifest)
        if still:
            print(f"build_extension: wheels still missing: {still}", file=sys.stderr)
            return 1
    tool = blender_ext_path()
    if run([sys.executable, tool, "validate", ROOT]) != 0:
        return 1
    if args.validate_only:
        return 0
    os.makedirs(args.output_dir, exist_ok=True)
    cmd = [sys.executable, tool, "build", "--source-dir", ROOT, "--output-dir", args.output_dir]
    if args.split_platforms:
        cmd.append("--split-platforms")
    if run(cmd) != 0:
        return 1
    zips = sorted(glob.glob(os.path.join(args.output_dir, f"{manifest['id']}-{manifest['version']}*.zip")))
    for z in zips:
        print(f"build_extension: built {z} ({os.path.getsize(z) / 2**20:.1f} MB)", file=sys.stderr)
    return 0 if zips else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
