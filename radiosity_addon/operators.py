"""The bake and clear operators, and the three steps they share with the command line.

A bake is ``prepare`` (main thread: validate, export to arrays, estimate) -> ``compute`` (pure
core, no bpy: the solve, then lightmap texels for Image Textures; may run on a worker thread)
-> ``finish`` (main thread: write results and files). Nothing in the file (or the output folder)
changes before ``finish``, so a cancelled or failed bake leaves everything as it was.

- In the UI, ``radiosity.bake`` is modal: the solve runs on a worker thread; a timer on the main
  thread shows its progress (status bar and the window manager's progress cursor) and Esc sets
  the cancel flag the core checks.
- Under ``blender -b`` and in the bpy module (``bpy.app.background``) timers do not fire, so it
  runs synchronously and prints progress to stderr.

Every stage reports progress and checks the cancel flag: the export ("export: ..."), the core's
stages (meshing, form factors, the solve, lightmap texels) and the write-back ("write-back: ...",
up to the last moment before the file changes). A cancelled bake raises ``core.Cancelled`` and an
unexpected error ``BakeFailed``; both messages name the stage, and neither leaves a change behind.
"""

from __future__ import annotations

import dataclasses
import math
import re
import sys
import threading
import time
import traceback
from dataclasses import dataclass, field
from types import SimpleNamespace

import bpy
import numpy as np

from . import apply, export, get_core, optional_module
from .properties import solver_settings

#: Warn (not refuse) above this many elements: the bake will be slow.
LARGE_ELEMENT_COUNT = 200_000


class BakeError(Exception):
    """Something the user can fix; the message says what and how."""


class BakeFailed(RuntimeError):
    """An unexpected error in a stage of the bake; the message names the stage and the cause (the
    original exception is ``__cause__``)."""


def _steps(progress, cancel, stage):
    """step(fraction, message): report progress, then raise ``core.Cancelled`` (naming ``stage``)
    if cancel() asks to stop."""
    def step(fraction, message):
        if progress is not None:
            progress(float(fraction), message)
        if cancel is not None and cancel():
            raise get_core().Cancelled(f"Bake cancelled during {stage}: nothing was changed")
    return step


def _core_stage(last_message, exc):
    """The stage of the core a cancel or an error came from, in words: the frames of its traceback
    tell form factors (computed on demand inside the solve); else the last progress message does."""
    tb = exc.__traceback__
    while tb is not None:
        if type(tb.tb_frame.f_locals.get("self")).__name__ == "_FormFactors":
            return "form factors"
        tb = tb.tb_next
    m = last_message or ""
    if m.startswith("lightmaps:"):
        return "the lightmap texels"
    if not m or m.startswith("building ray-tracing scenes"):
        return "meshing"
    if re.match(r"\d+ elements, \d+ patches", m):
        return "direct light"
    if "form factors" in m:
        return "form factors"
    return "the solve"


@dataclass
class BakeJob:
    """Everything a solve needs, captured on the main thread (no bpy inside)."""

    scene: object            # core.Scene
    info: export.ExportInfo
    settings: object         # core.Settings
    options: SimpleNamespace  # target, bake_type, vertex_mode at the time of the bake
    estimate: dict
    notes: list = field(default_factory=list)
    lightmap_settings: object = None  # Image Textures: lightmap_apply.lightmap_settings(...)
    lightmap_uvs: dict | None = None  # Image Textures with Reuse Lightmap UVs: the user's UVs


@dataclass
class BakeOutput:
    """What the worker computed: the solution, and the lightmap texels for Image Textures."""

    solution: object               # core.Solution
    lightmaps: object = None       # lightmap_apply.bake_texels(...) result, or None


def _lightmap_module():
    return optional_module("lightmap_apply")


def prepare(context, progress=None, cancel=None, overrides=None, report=None, blend_path=None, force_files=False):
    """Validate and export; returns a ``BakeJob`` or raises ``BakeError`` in the user's words.

    progress / cancel as for ``bake``: "export: ..." steps, cancel checked between them and
    before each object the export reads. overrides, report: as for ``bake``; blend_path /
    force_files as for ``finish``."""
    core = get_core()
    t_start = time.perf_counter()
    report = {} if report is None else report
    step = _steps(progress, cancel, "export")
    props = context.scene.radiosity
    options = SimpleNamespace(target=props.target, bake_type=props.bake_type, vertex_mode=props.vertex_mode)

    # Checks that need no export: where files would go, and whether the target is available.
    if props.target == 'IMAGE_TEXTURES':
        if _lightmap_module() is None:
            raise BakeError("Image Textures needs the lightmap module (lightmap_apply), which is not "
                            "installed; choose Target: Color Attributes")
        # Files or images packed into the .blend (an unsaved file packs; the batch command refuses).
        owner = _lightmap_module().this_owner(context, blend_path)
        _lightmap_module().storage(props, owner.blend, force_files)

    # Export the scene to arrays (the only bpy read of the bake).
    step(0.0, "export: reading the scene")
    try:
        scene, info = export.export_scene(context, progress=step)
    except export.ExportError as exc:
        raise BakeError(str(exc)) from None
    except core.InputError as exc:
        raise BakeError(f"The scene cannot be baked: {exc}") from None
    if not (scene.receives_light & scene.valid).any():
        raise BakeError("Nothing to bake: no included object has 'Receives Light' on")
    if not scene.has_light:
        raise BakeError("No light in the scene: add a lamp, give a material Emission Strength above 0, or "
                        "give the world a colour")

    # Size of the solve before anything large is allocated.
    step(0.0, f"export: {scene.T:,} triangles; estimating the solve")
    settings = solver_settings(props, core)
    for key, value in (overrides or {}).items():
        # On the preset's instance, as solver_settings does, so that its derived fields survive.
        if key not in {f.name for f in dataclasses.fields(settings)}:
            raise BakeError(f"Bake settings: {key!r} is not a solver setting; valid: "
                            f"{', '.join(sorted(f.name for f in dataclasses.fields(settings)))}")
        setattr(settings, key, value)
    report.update(triangles=int(scene.T), objects=len(info.objects))
    try:
        t_est = time.perf_counter()
        resolved = settings.validated(scene)
        # The hierarchical solver's estimate samples its first refinement on the solve's own first
        # stage (seconds on a large scene, kept for the solve): here only its tree's lower bound,
        # the sample with the solve (``compute``: on the worker thread in the UI, not freezing it).
        est = core.estimate(scene, settings, probe=resolved.method != "hierarchical")
        t_est = time.perf_counter() - t_est
    except core.InputError as exc:
        raise BakeError(f"Bake settings: {exc}") from None
    report["settings"] = dict(method=resolved.method, element_size=resolved.element_size,
                              patch_size=resolved.patch_size, memory_budget=resolved.memory_budget)
    report.setdefault("seconds", {})["export"] = time.perf_counter() - t_start - t_est
    report["seconds"]["estimate"] = t_est
    notes = list(info.notes) + _accepted(core, scene, settings, resolved, est, report)
    job = BakeJob(scene, info, settings, options, est, notes)

    # Image Textures: everything the texel stage needs from bpy, read now (main thread).
    if props.target == 'IMAGE_TEXTURES':
        step(0.0, "export: lightmap settings")
        lightmaps = _lightmap_module()
        job.notes.append(lightmaps.check_lightmap_budget(context, scene, info, props))
        job.lightmap_settings = lightmaps.lightmap_settings(context, info, props, scene)
        if getattr(props, "reuse_lightmap_uv", False):
            job.lightmap_uvs = lightmaps.existing_uvs(info, scene, lightmaps._baked_objects(info, scene))
    step(0.0, "export: done")
    report["seconds"]["export"] = time.perf_counter() - t_start - t_est
    return job


def _accepted(core, scene, settings, resolved, est, report):
    """The estimate ``est`` recorded in ``report``; raises ``BakeError`` (what would fit) over the
    memory budget, else returns [a note that the bake will be large] or [] (none for the tree's
    bound alone: its count is not the elements')."""
    report["estimate"] = {k: int(v) for k, v in est.items()}
    if est["bytes"] > settings.memory_budget:
        raise BakeError(_too_large(core, scene, settings, resolved, est))
    if est.get("bound") or est["elements"] <= LARGE_ELEMENT_COUNT:
        return []
    return [f"Large bake: about {est['elements']:,} elements and {est['bytes'] / 2 ** 30:.1f} GB; it may take a "
            f"long time (raise Element Size to speed it up)"]


def _sampled_estimate(job, report, progress):
    """The hierarchical estimate's sampled refinement that ``prepare`` left to the worker (no
    bpy): ``job.estimate`` and the report's estimate and seconds updated, the large-bake note
    added; raises ``BakeError`` (what would fit) over the memory budget (``_accepted``)."""
    core = get_core()
    resolved = job.settings.validated(job.scene)
    if resolved.method != "hierarchical" or not job.estimate.get("bound"):
        return
    if progress is not None:
        progress(0.0, "estimating the solve")
    t0 = time.perf_counter()
    try:
        est = core.estimate(job.scene, job.settings)
    except core.InputError as exc:
        raise BakeError(f"Bake settings: {exc}") from None
    seconds = report.setdefault("seconds", {})
    seconds["estimate"] = seconds.get("estimate", 0.0) + time.perf_counter() - t0
    job.estimate = est
    job.notes += _accepted(core, job.scene, job.settings, resolved, est, report)


def _too_large(core, scene, settings, resolved, est):
    """The refusal of a solve over the memory budget, saying what to change: the element size that
    would fit, or, when not even one element and one patch per triangle side fits, the triangles."""
    budget = settings.memory_budget
    if resolved.method == "hierarchical":
        import importlib
        hier_estimate = importlib.import_module(core.__name__ + ".hierarchy").estimate
        rows = scene.valid & (scene.receives_light | (scene.emission.max(axis=1) > 0))
        sides = int(np.sum(1 + scene.two_sided[rows]))
        # The most triangle sides whose estimate fits the budget (the estimate grows with them).
        # (Where even the tree was over the budget, the scene was not probed: its bounds say at
        # most how many fit.)
        bound = bool(est.get("bound"))
        lo, hi = 1, max(sides, 2)
        while hi - lo > max(1, lo // 100):
            mid = (lo + hi) // 2
            lo, hi = (mid, hi) if hier_estimate(scene, resolved, mid, probe=not bound)["bytes"] <= budget else (lo, mid)
        need = (f"its tree alone ({est.get('nodes', 0):,} nodes) would need at least {est['bytes'] / 2 ** 30:,.1f} GB"
                if bound else f"about {est.get('nodes', 0):,} nodes and {est.get('links', 0):,} links would need "
                              f"{est['bytes'] / 2 ** 30:,.1f} GB")
        return (f"Too many links for the hierarchical solver: {need} (limit "
                f"{budget / 2 ** 30:.1f} GB). The scene has {int(np.count_nonzero(rows)):,} triangles that receive "
                f"or emit light ({sides:,} sides); "
                + (f"at most about {lo:,} sides fit (counting the tree alone; its links take more). " if bound else
                   f"about {lo:,} sides fit. ") +
                f"Reduce them "
                f"(a Decimate modifier, simpler stand-ins for detailed objects) or turn off 'Receives Light' on "
                f"detailed objects (they still cast shadows)")
    switch = " or set Solver to Automatic or Hierarchical (memory grows with the scene, not its square)"

    def estimate_at(size):
        trial = dataclasses.replace(settings, element_size=size,
                                    patch_size=None if settings.patch_size is None else max(settings.patch_size, size))
        return core.estimate(scene, trial)["bytes"]

    head = (f"Too many elements: about {est['elements']:,} elements x {est['patches']:,} patches would need "
            f"{est['bytes'] / 2 ** 30:,.1f} GB (limit {budget / 2 ** 30:.1f} GB).")
    coarsest = 2.0 * max(scene.diagonal, 1e-9)          # one element and one patch per triangle side
    floor = estimate_at(coarsest)
    if floor > budget:
        rows = scene.valid & (scene.receives_light | (scene.emission.max(axis=1) > 0))
        sides = int(np.sum(1 + scene.two_sided[rows]))
        fits = int(sides * math.sqrt(budget / floor))
        return (f"{head} The scene has {int(np.count_nonzero(rows)):,} triangles that receive or emit light "
                f"({sides:,} sides), and every side needs at least one element and one patch, so no Element "
                f"Size fits: even the coarsest would need {floor / 2 ** 30:,.0f} GB; about {fits:,} sides fit. "
                f"Reduce the triangle count (a Decimate modifier, simpler stand-ins for detailed objects), turn "
                f"off 'Receives Light' on detailed objects (they still cast shadows), turn off 'Two-Sided' "
                f"where only one side is seen,{switch}")
    # Bisect (in log size) for the smallest element size that fits; estimates are cheap here
    # (scenes this small in triangles).
    lo, hi = resolved.element_size, coarsest
    for _ in range(30):
        if hi / lo < 1.05:
            break
        mid = math.sqrt(lo * hi)
        lo, hi = (lo, mid) if estimate_at(mid) <= budget else (mid, hi)
    digits = 10 ** (math.floor(math.log10(hi)) - 1)
    fit = math.ceil(hi / digits) * digits               # two significant digits, rounded up
    return (f"{head} Raise Element Size to about {fit:.2g} m (now {resolved.element_size:.3g} m), choose a "
            f"lower Quality,{switch}")


def run_solve(job, progress=None, cancel=None):
    """The core solve of ``job``; touches no bpy, so it may run on a worker thread."""
    return get_core().solve(job.scene, job.settings, progress=progress, cancel=cancel)


def _scaled(progress, lo, hi, prefix=""):
    if progress is None:
        return None
    return lambda fraction, message="": progress(lo + (hi - lo) * float(fraction), prefix + str(message))


def _stats_record(stats):
    """The counts and figures of a ``core.Stats`` (whatever fields it has) as JSON-ready values:
    numbers, strings, and dicts or lists of them; per-iteration histories left out."""
    def plain(value):
        if isinstance(value, (bool, int, float, str)) or value is None:
            return value
        if isinstance(value, np.generic):
            return value.item()
        if isinstance(value, dict):
            return {str(k): plain(v) for k, v in value.items()}
        if isinstance(value, (list, tuple)) and len(value) <= 64:
            return [plain(v) for v in value]
        return None
    fields = dataclasses.fields(stats) if dataclasses.is_dataclass(stats) else ()
    return {f.name: plain(getattr(stats, f.name)) for f in fields if not f.name.endswith("_history")}


def compute(job, progress=None, cancel=None, report=None):
    """Everything slow of a bake, with no bpy (worker-thread safe): the hierarchical estimate's
    sample (``_sampled_estimate``), the solve, then for Image Textures the lightmap texels.
    Returns a ``BakeOutput``; raises ``core.Cancelled``. report : as for ``bake``."""
    core = get_core()
    report = {} if report is None else report
    seconds = report.setdefault("seconds", {})
    images = job.options.target == 'IMAGE_TEXTURES'
    last = [None]     # the last progress message: which stage a cancel or an error came from

    def tracked(fraction, message=""):
        last[0] = str(message)
        if progress is not None:
            progress(fraction, message)

    try:
        _sampled_estimate(job, report, tracked)
        if cancel is not None and cancel():
            raise core.Cancelled("the bake was cancelled")
        t0 = time.perf_counter()
        try:
            solution = run_solve(job, _scaled(tracked, 0.0, 0.6 if images else 1.0), cancel)
        except core.InputError as exc:
            raise BakeError(str(exc)) from None
        seconds["core"] = time.perf_counter() - t0
        seconds.update({k: float(v) for k, v in solution.stats.seconds.items()})
        report["stats"] = _stats_record(solution.stats)
        if not images:
            return BakeOutput(solution)
        t0 = time.perf_counter()
        try:
            texels = _lightmap_module().bake_texels(solution, job.lightmap_settings, job.info, job.lightmap_uvs,
                                                    _scaled(tracked, 0.6, 1.0, "lightmaps: "), cancel)
        except core.InputError as exc:
            raise BakeError(f"Lightmaps: {exc}") from None
        seconds["lightmaps"] = time.perf_counter() - t0
        report["lightmaps"] = dict(texels=int(texels.stats.get("texels", 0)), images=len(texels.lightmaps),
                                   pixels=int(sum(m.image.shape[0] * m.image.shape[1] for m in texels.lightmaps)),
                                   seconds={k: float(v) for k, v in texels.stats.get("seconds", {}).items()})
        return BakeOutput(solution, texels)
    except BakeError:
        raise
    except core.Cancelled as exc:
        raise core.Cancelled(f"Bake cancelled during {_core_stage(last[0], exc)}: nothing was changed") from exc
    except Exception as exc:
        raise BakeFailed(f"Bake failed during {_core_stage(last[0], exc)}: {type(exc).__name__}: {exc}; "
                         f"nothing was changed") from exc


def _has_results(context, target):
    """Whether an earlier bake's results for ``target`` are in the file (what a failed write-back loses)."""
    if target == 'VERTEX_COLORS':
        return any(apply.ATTR_KEY in ob.data.keys() for ob in context.scene.objects
                   if ob.type == 'MESH' and ob.data is not None) or \
            any(export.RESULT_KEY in ob.keys() for ob in context.scene.objects)
    lightmaps = _lightmap_module()
    return lightmaps is not None and any(lightmaps.TAG in img.keys() for img in bpy.data.images)


def finish(context, job, output, progress=None, cancel=None, blend_path=None, force_files=False):
    """Write a ``BakeOutput`` (or a bare solution) into the file (main thread). Returns report lines.

    blend_path : the .blend the result will be saved as (default: the open file): it owns the
    lightmap files. force_files : write lightmap files, never pack them (the batch command).

    progress / cancel: "write-back: ..." steps; cancel is honoured up to the moment the file (or
    the output folder) would change. An error while writing removes what this write-back added,
    puts the previous bake back as it was (colour attributes and element meshes; lightmap files,
    UV maps, images, material hooks and pointers) and raises ``BakeFailed``.
    """
    core = get_core()
    step = _steps(progress, cancel, "writing the results")
    if not isinstance(output, BakeOutput):
        output = BakeOutput(output)
    solution = output.solution
    lightmaps = _lightmap_module()
    if job.options.target != 'VERTEX_COLORS' and lightmaps is None:
        raise BakeError("The lightmap module (lightmap_apply) is not installed")
    had_results = _has_results(context, job.options.target)
    try:
        if job.options.target == 'VERTEX_COLORS':
            step(1.0, "write-back: colour attributes")      # the last moment to cancel
            # All or nothing: on an error the earlier bake's outputs are put back.
            notes = apply.write_vertex_colors(context, job.info, solution, job.options)
        else:
            # ``step`` reports and checks cancel; apply_lightmaps calls it only before the point
            # where files or the .blend change.
            notes = list(lightmaps.apply_lightmaps(context, job.info, solution, context.scene.radiosity,
                                                   result=output.lightmaps, settings=job.lightmap_settings,
                                                   progress=step, blend_path=blend_path,
                                                   force_files=force_files) or [])
    except (BakeError, core.Cancelled):
        raise
    except Exception as exc:
        lost = "the previous bake's results are as they were" if had_results else "nothing was changed"
        raise BakeFailed(f"Bake failed during writing the results: {type(exc).__name__}: {exc}; {lost}") from exc
    return notes + list(getattr(solution.stats, "warnings", []) or [])


class StderrProgress:
    """Progress for synchronous bakes: a line on stderr when 5 % more is done, a new stage starts
    (the text before its first ':') or 10 s passed; plus the window manager's progress (works in
    background mode)."""

    def __init__(self, wm=None, prefix="radiosity"):
        self.wm, self.prefix = wm, prefix
        self.last = (-1.0, None, 0.0)

    def __call__(self, fraction, message=""):
        fraction = min(max(float(fraction), 0.0), 1.0)
        stage = str(message).split(":")[0]
        now = time.perf_counter()
        last_fraction, last_stage, last_time = self.last
        if fraction - last_fraction >= 0.05 or stage != last_stage or now - last_time > 10.0 or \
                (fraction >= 1.0 > last_fraction):
            print(f"{self.prefix}: {100 * fraction:5.1f}%  {message}", file=sys.stderr, flush=True)
            self.last = (fraction, stage, now)
        if self.wm is not None:
            self.wm.progress_update(100 * fraction)


def bake(context, progress=None, cancel=None, overrides=None, report=None, blend_path=None, force_files=False):
    """A whole bake on the calling (main) thread: prepare, solve, finish.

    blend_path / force_files: as for ``finish`` (the batch command passes the file it saves to).

    progress(fraction, message) and cancel() -> bool go to the core. Returns (notes, solution).
    overrides : {core.Settings field: value} set on the scene's solver settings (the command
    line's ``--set``); an unknown field is a ``BakeError``. report : a dict the stages fill as
    they go, also on a refusal or a failure: triangles, objects, estimate, settings (resolved
    sizes), seconds per stage (export, the core's own stages, core = the whole solve, lightmaps,
    write), stats (the core.Stats fields) and lightmaps (texels, images, pixels, seconds).
    (The UI's modal path runs the same three steps, with ``compute`` on a worker thread.)
    Raises ``BakeError`` (fixable), ``core.Cancelled`` (nothing written) or ``BakeFailed`` (an
    unexpected error; the message names the stage), each saying what happened.
    """
    core = get_core()
    report = {} if report is None else report
    try:
        job = prepare(context, progress, cancel, overrides, report, blend_path, force_files)
    except (BakeError, core.Cancelled):
        raise
    except Exception as exc:
        raise BakeFailed(f"Bake failed during export: {type(exc).__name__}: {exc}; nothing was changed") from exc
    output = compute(job, progress, cancel, report)
    t0 = time.perf_counter()
    notes = finish(context, job, output, progress, cancel, blend_path, force_files)
    report["seconds"]["write"] = time.perf_counter() - t0
    return job.notes + notes, output.solution


class BackgroundSolve:
    """The solve of a ``BakeJob`` on a worker thread that touches no bpy.

    The main thread calls ``start()``, then ``progress()`` from a timer, ``cancel()`` on Esc, and
    reads ``result`` once ``alive`` is False: ('ok', BakeOutput) | ('cancelled', None) |
    ('error', exception, traceback text).
    """

    def __init__(self, job):
        self.job = job
        self._lock = threading.Lock()
        self._progress = (0.0, "Starting")
        self._cancel = threading.Event()
        self.result = None
        self._thread = threading.Thread(target=self._work, name="radiosity-solve", daemon=True)

    def start(self):
        self._thread.start()
        return self

    @property
    def alive(self):
        return self._thread.is_alive()

    @property
    def cancelled(self):
        return self._cancel.is_set()

    def progress(self):
        """(fraction in [0, 1], message) as last reported by the core."""
        with self._lock:
            return self._progress

    def cancel(self):
        self._cancel.set()

    def join(self, timeout=None):
        self._thread.join(timeout)

    def _report(self, fraction, message=""):
        with self._lock:
            self._progress = (float(fraction), str(message))

    def _work(self):
        core = get_core()
        try:
            self.result = ('ok', compute(self.job, self._report, self._cancel.is_set))
        except core.Cancelled as exc:
            self.result = ('cancelled', str(exc))
        except Exception as exc:  # reported on the main thread
            self.result = ('error', exc, traceback.format_exc())


_running = threading.Event()  # one bake at a time


class RADIOSITY_OT_bake(bpy.types.Operator):
    """Bake radiosity (diffuse global illumination) into lightmaps or color attributes"""

    bl_idname = "radiosity.bake"
    bl_label = "Bake Radiosity"
    bl_options = {'REGISTER', 'UNDO'}

    @classmethod
    def poll(cls, context):
        if _running.is_set():
            cls.poll_message_set("A radiosity bake is already running")
            return False
        return context.scene is not None

    # Synchronous path (background mode, scripts).
    def execute(self, context):
        core = get_core()
        wm = context.window_manager
        _running.set()
        wm.progress_begin(0, 100)
        t0 = time.perf_counter()
        try:
            notes, solution = bake(context, progress=StderrProgress(wm))
        except BakeError as exc:
            self.report({'ERROR'}, str(exc))
            return {'CANCELLED'}
        except core.Cancelled as exc:
            self.report({'WARNING'}, str(exc) or "Bake cancelled: nothing was changed")
            return {'CANCELLED'}
        except Exception as exc:
            self._report_failure(exc)
            return {'CANCELLED'}
        finally:
            wm.progress_end()
            _running.clear()
        self._report_done(notes, solution, time.perf_counter() - t0)
        return {'FINISHED'}

    def _report_failure(self, exc):
        """An unexpected error: its stage and cause in the report, the traceback on the console."""
        traceback.print_exception(exc, file=sys.stderr)
        text = str(exc) if isinstance(exc, BakeFailed) else f"Bake failed: {type(exc).__name__}: {exc}"
        self.report({'ERROR'}, f"{text} (details in the system console)")

    def _report_done(self, notes, solution, seconds):
        for line in notes:
            self.report({'INFO'}, line)
        summary = solution.stats.summary().split("\n")[0] if hasattr(solution.stats, "summary") else ""
        self.report({'INFO'}, f"Radiosity bake finished in {seconds:.1f} s: {summary}")

    # Modal path (the UI): a worker thread solves, the timer shows progress, Esc cancels.
    def invoke(self, context, event):
        if bpy.app.background or context.window is None:
            return self.execute(context)
        try:
            self._job = prepare(context)
        except BakeError as exc:
            self.report({'ERROR'}, str(exc))
            return {'CANCELLED'}
        except Exception as exc:
            self._report_failure(BakeFailed(f"Bake failed during export: {type(exc).__name__}: {exc}; nothing "
                                            f"was changed"))
            return {'CANCELLED'}
        for line in self._job.notes:
            self.report({'INFO'}, line)
        self._t0 = time.perf_counter()
        _running.set()
        wm = context.window_manager
        wm.progress_begin(0, 100)
        self._timer = wm.event_timer_add(0.2, window=context.window)
        wm.modal_handler_add(self)
        self._solve = BackgroundSolve(self._job).start()
        return {'RUNNING_MODAL'}

    def modal(self, context, event):
        if event.type == 'ESC' and event.value == 'PRESS':
            self._solve.cancel()
            self._status(context, "Radiosity: cancelling...")
            return {'RUNNING_MODAL'}
        if event.type != 'TIMER':
            return {'PASS_THROUGH'}
        if self._solve.alive:
            fraction, message = self._solve.progress()
            context.window_manager.progress_update(100 * fraction)
            if not self._solve.cancelled:
                self._status(context, f"Radiosity: {100 * fraction:.0f}%  {message}  (Esc to cancel)")
            return {'RUNNING_MODAL'}
        return self._done(context)

    def _status(self, context, text):
        if context.workspace is not None:
            context.workspace.status_text_set(text)

    def _cleanup(self, context):
        wm = context.window_manager
        wm.event_timer_remove(self._timer)
        wm.progress_end()
        self._status(context, None)
        _running.clear()

    def _done(self, context):
        self._cleanup(context)
        result = self._solve.result or ('error', RuntimeError("the solve thread stopped"), "")
        if result[0] == 'cancelled':
            self.report({'WARNING'}, result[1] or "Bake cancelled: nothing was changed")
            return {'CANCELLED'}
        if result[0] == 'error':
            exc = result[1]
            if isinstance(exc, (BakeError, get_core().InputError)):
                self.report({'ERROR'}, str(exc))
            else:
                print(result[2], file=sys.stderr)
                self.report({'ERROR'}, f"{exc if isinstance(exc, BakeFailed) else f'Bake failed: {exc}'} "
                                       f"(details in the system console)")
            return {'CANCELLED'}
        # Esc pressed after the worker's last check still cancels: finish checks the flag before
        # anything changes.
        try:
            notes = finish(context, self._job, result[1], cancel=self._solve._cancel.is_set)
        except BakeError as exc:
            self.report({'ERROR'}, str(exc))
            return {'CANCELLED'}
        except get_core().Cancelled as exc:
            self.report({'WARNING'}, str(exc))
            return {'CANCELLED'}
        except Exception as exc:
            self._report_failure(exc)
            return {'CANCELLED'}
        self._report_done(notes, result[1].solution, time.perf_counter() - self._t0)
        return {'FINISHED'}

    def cancel(self, context):
        # Blender ends the operator (file load, window closed): stop the worker, write nothing.
        self._solve.cancel()
        self._solve.join(timeout=30)
        self._cleanup(context)


class RADIOSITY_OT_clear(bpy.types.Operator):
    """Remove everything radiosity bakes added to this scene (attributes, result objects, lightmaps)"""

    bl_idname = "radiosity.clear"
    bl_label = "Clear Radiosity Bake"
    bl_options = {'REGISTER', 'UNDO'}

    @classmethod
    def poll(cls, context):
        return context.scene is not None and not _running.is_set()

    def execute(self, context):
        meshes, objects = apply.clear_vertex_results(context.scene)
        parts = [f"{meshes} color attribute{'s' if meshes != 1 else ''}",
                 f"{objects} result object{'s' if objects != 1 else ''}"]
        lightmaps = _lightmap_module()
        if lightmaps is not None:
            lightmaps.clear_lightmaps(lightmaps.scene_targets(context.scene))
            parts.append("lightmaps")
        self.report({'INFO'}, "Removed " + ", ".join(parts))
        return {'FINISHED'}


classes = (RADIOSITY_OT_bake, RADIOSITY_OT_clear)


def register():
    for cls in classes:
        bpy.utils.register_class(cls)


def unregister():
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
