"""Batch command line: bake several .blend files in one call.

In a real Blender with the extension enabled (``bpy.utils.register_cli_command``)::

    blender -c radiosity bake a.blend b.blend [--output OUT] [--target VERTEX_COLORS]
                              [--quality PREVIEW] [--solver AUTO] [--bake-type LIGHT]
                              [--vertex-mode ELEMENT_MESH]
                              [--element-size 0.25] [--output-dir DIR] [--texels-per-meter 32]
                              [--scene NAME] [--set KEY=VALUE ...]

From the repository with the bpy module (registers the add-on itself)::

    .venv/bin/python -m radiosity_addon.cli bake sample_blends/cornell_box.blend --output /tmp/out.blend
    .venv/bin/python tools/radiosity_cli.py bake ...            # the same, from any directory

Each file is opened, baked with its own scene settings (options given here override them) and
saved to ``--output`` (lightmaps in a folder relative to the .blend, like the default
``//lightmaps/``, go beside the saved file) (a file for one input, a folder for several; without it the input is
overwritten, Blender keeping a .blend1 backup). Lightmaps are always written as files (never packed),
named ``<blend name>_<scene>_Lightmap <object>.exr`` and owned by the saved file: files that share a
lightmaps folder keep their own, and a file another .blend wrote is never overwritten (that bake
fails, naming the file and its owner). A file that fails to open or bake is reported and
skipped. Progress and a summary go to stderr. ``--set KEY=VALUE`` (repeatable) sets a
``core.Settings`` field on top of the quality preset (``--set method=gauss_seidel --set
rays_per_ff=8``); an unknown field is a command-line error that lists the valid ones.

For each file, one machine-readable line goes to stdout, also for a refusal or a failure:
``RADIOSITY_STATS {json}`` with file, ok, message, seconds (total, and per stage: export, the
core's stages as ``core.Stats.seconds`` names them, core, lightmaps, write, save), triangles,
objects, estimate (what ``core.estimate`` predicted), settings (the method that ran, resolved element and patch size),
stats (every count of ``core.Stats``) and lightmaps (texels, images, pixels). Keys a stage did
not reach are absent.

Exit status: 0 when every file baked, 1 when any failed, 2 for a bad command line.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
import traceback

import bpy

from .properties import BAKE_TYPE_ITEMS, QUALITY_ITEMS, SOLVER_ITEMS, TARGET_ITEMS, VERTEX_MODE_ITEMS

_handle = None


def _names(items):
    return [item[0] for item in items]


def build_parser():
    parser = argparse.ArgumentParser(
        prog="blender -c radiosity", description="Radiosity lightmapper: batch bakes of .blend files.")
    sub = parser.add_subparsers(dest="command", required=True)
    bake = sub.add_parser("bake", help="bake .blend files and save them",
                          description="Bake each file with its scene's settings (overridden by the options "
                                      "given) and save it.")
    bake.add_argument("files", nargs="+", metavar="FILE.blend")
    bake.add_argument("-o", "--output", help="output .blend for one input, or a folder for several "
                                             "(default: overwrite each input)")
    bake.add_argument("--target", choices=_names(TARGET_ITEMS))
    bake.add_argument("--quality", choices=_names(QUALITY_ITEMS))
    bake.add_argument("--solver", choices=_names(SOLVER_ITEMS),
                      help="AUTO (default: by the scene's size), TWO_LEVEL or HIERARCHICAL")
    bake.add_argument("--bake-type", choices=_names(BAKE_TYPE_ITEMS))
    bake.add_argument("--vertex-mode", choices=_names(VERTEX_MODE_ITEMS))
    bake.add_argument("--element-size", type=float, help="largest element edge in metres (0: automatic)")
    bake.add_argument("--output-dir", help="folder for lightmap images (Image Textures)")
    bake.add_argument("--texels-per-meter", type=float, help="lightmap density (Image Textures)")
    bake.add_argument("--scene", help="name of the scene to bake (default: the file's active scene)")
    bake.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="overrides",
                      help="set a core.Settings field over the quality preset (repeatable), e.g. "
                           "--set method=gauss_seidel --set rays_per_ff=8")
    return parser


STATS_PREFIX = "RADIOSITY_STATS "
_TRUE, _FALSE = {"1", "true", "yes", "on"}, {"0", "false", "no", "off"}


def parse_overrides(pairs, settings_cls):
    """``KEY=VALUE`` strings to {field: value} of the dataclass ``settings_cls`` (core.Settings),
    each value converted to its field's type (bool: true/false/1/0/yes/no/on/off; int; float;
    str; ``none`` where the field may be None). Raises ValueError naming the bad pair (and, for an
    unknown key, the valid ones)."""
    fields = {f.name: f for f in dataclasses.fields(settings_cls)}
    out = {}
    for pair in pairs:
        key, sep, text = pair.partition("=")
        key, text = key.strip(), text.strip()
        if not sep or not key:
            raise ValueError(f"--set {pair!r}: expected KEY=VALUE")
        if key not in fields:
            raise ValueError(f"--set {key}: not a core.Settings field; valid: {', '.join(sorted(fields))}")
        kind = str(fields[key].type).replace(" ", "")
        default = fields[key].default
        kinds = set(kind.split("|"))
        if "None" in kinds and text.lower() == "none":
            out[key] = None
            continue
        try:
            if "bool" in kinds or isinstance(default, bool):
                if text.lower() not in _TRUE | _FALSE:
                    raise ValueError("expected true or false")
                value = text.lower() in _TRUE
            elif "int" in kinds or (isinstance(default, int) and not isinstance(default, bool)):
                number = float(text)
                if number != int(number):
                    raise ValueError("expected a whole number")
                value = int(number)
            elif "float" in kinds or isinstance(default, float):
                value = float(text)
            else:
                value = text
        except ValueError as exc:
            raise ValueError(f"--set {key}={text}: {exc} ({kind})") from None
        out[key] = value
    return out


def _log(text):
    print(text, file=sys.stderr, flush=True)


def _output_paths(files, output):
    """The path each input is saved to; raises ValueError for an --output that cannot work."""
    if output is None:
        return [os.path.abspath(f) for f in files]
    if len(files) > 1 and output.lower().endswith(".blend") and not os.path.isdir(output):
        raise ValueError(f"--output {output!r}: with {len(files)} inputs it must be a folder")
    is_dir = os.path.isdir(output) or output.endswith(os.sep) or len(files) > 1
    output = os.path.abspath(output)
    if is_dir:
        if os.path.exists(output) and not os.path.isdir(output):
            raise ValueError(f"--output {output!r} is a file; with {len(files)} inputs it must be a folder")
        os.makedirs(output, exist_ok=True)
        return [os.path.join(output, os.path.basename(f)) for f in files]
    if not output.lower().endswith(".blend"):
        raise ValueError(f"--output {output!r}: expected a .blend file or a folder")
    return [output]


def _apply_options(scene, args):
    props = scene.radiosity
    for name in ("target", "quality", "solver", "bake_type", "vertex_mode", "element_size", "output_dir",
                 "texels_per_meter"):
        value = getattr(args, name)
        if value is not None:
            setattr(props, name, value)


def bake_file(path, out_path, args, overrides=None, report=None):
    """Open, bake and save one file. Returns (ok, message). overrides: core.Settings fields to
    set; report: a dict that ``operators.bake`` fills (see there), plus the save's seconds."""
    from . import operators, get_core
    core = get_core()
    report = {} if report is None else report
    if not os.path.isfile(path):
        return False, "no such file"
    try:
        bpy.ops.wm.open_mainfile(filepath=path, load_ui=False)
    except Exception as exc:  # Blender raises RuntimeError for unreadable files
        return False, f"could not open: {str(exc).strip().splitlines()[-1] if str(exc).strip() else exc}"
    context = bpy.context
    if args.scene:
        scene = bpy.data.scenes.get(args.scene)
        if scene is None:
            return False, f"no scene named {args.scene!r} (has {[s.name for s in bpy.data.scenes]})"
        if context.window is None:
            return False, "--scene needs a window context"
        context.window.scene = scene
    _apply_options(context.scene, args)
    props = context.scene.radiosity
    # A folder relative to the .blend ("//lightmaps/") means beside the file being written, not
    # beside the input; the saved file keeps the relative path, which then points there.
    relative_dir = props.output_dir if props.output_dir.startswith("//") else None
    if relative_dir is not None:
        props.output_dir = os.path.join(os.path.dirname(out_path), relative_dir[2:])
    name = os.path.basename(path)
    t0 = time.perf_counter()
    try:
        notes, solution = operators.bake(context, progress=operators.StderrProgress(prefix=f"radiosity [{name}]"),
                                         overrides=overrides, report=report, blend_path=out_path,
                                         force_files=True)
    except operators.BakeError as exc:
        return False, str(exc)
    except core.Cancelled as exc:
        return False, str(exc) or "cancelled"
    except operators.BakeFailed as exc:   # names the stage and the cause; the traceback goes to stderr
        traceback.print_exc(file=sys.stderr)
        return False, str(exc)
    except Exception as exc:
        traceback.print_exc(file=sys.stderr)
        return False, f"bake failed: {type(exc).__name__}: {exc}"
    finally:
        if relative_dir is not None:
            props.output_dir = relative_dir
    for line in notes:
        _log(f"radiosity [{name}]: {line}")
    t_save = time.perf_counter()
    try:
        bpy.ops.wm.save_as_mainfile(filepath=out_path, check_existing=False)
    except Exception as exc:
        return False, f"baked but could not save {out_path}: {exc}"
    report.setdefault("seconds", {})["save"] = time.perf_counter() - t_save
    stats = solution.stats
    return True, (f"{time.perf_counter() - t0:.1f} s, {getattr(stats, 'n_elements', '?')} elements, "
                  f"saved {out_path}")


def cli_command(argv):
    """Entry of ``blender -c radiosity ...``: ``argv`` is the list after the command id."""
    parser = build_parser()
    try:
        args = parser.parse_args(list(argv))
    except SystemExit as exc:  # argparse already printed why
        return 2 if exc.code else 0
    from . import get_core
    try:
        outputs = _output_paths(args.files, args.output)
        overrides = parse_overrides(args.overrides, get_core().Settings)
    except ValueError as exc:
        _log(f"radiosity: {exc}")
        return 2
    results = []
    for path, out in zip(args.files, outputs):
        _log(f"radiosity: baking {path}")
        report = {}
        t0 = time.perf_counter()
        ok, message = bake_file(os.path.abspath(path), out, args, overrides, report)
        results.append((path, ok, message))
        _log(f"radiosity: {'done' if ok else 'FAILED'} {path}: {message}")
        report.setdefault("seconds", {})["total"] = time.perf_counter() - t0
        print(STATS_PREFIX + json.dumps(dict(file=os.path.abspath(path), ok=ok, message=message, **report),
                                        default=str), flush=True)
    failed = [r for r in results if not r[1]]
    _log(f"radiosity: {len(results) - len(failed)} of {len(results)} file(s) baked"
         + (", failed: " + ", ".join(os.path.basename(p) for p, _, _ in failed) if failed else ""))
    return 1 if failed else 0


def register():
    global _handle
    if hasattr(bpy.utils, "register_cli_command"):
        _handle = bpy.utils.register_cli_command("radiosity", cli_command)


def unregister():
    global _handle
    if _handle is not None:
        bpy.utils.unregister_cli_command(_handle)
        _handle = None


def main(argv=None):
    """Run from the repository with the bpy module: registers the add-on, then runs the command."""
    import radiosity_addon
    if not hasattr(bpy.types, "RADIOSITY_OT_bake"):
        radiosity_addon.register()
    from radiosity_addon import cli as registered
    return registered.cli_command(sys.argv[1:] if argv is None else argv)


if __name__ == "__main__":
    sys.exit(main())
