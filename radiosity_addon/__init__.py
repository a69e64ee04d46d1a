"""The Blender side of the radiosity lightmapper: export, bake operators, write-back, UI, CLI.

bpy appears only here; the math lives in ``core`` (which never imports bpy). Inside Blender the
extension package is ``bl_ext.<repo>.radiosity`` with ``core`` and ``radiosity_addon`` beside
each other; from the repository (tests, ``python -m radiosity_addon.cli``) both are top-level
packages. ``get_core()`` finds ``core`` in either layout. Heavy imports (the core, and through it
embreex and xatlas) happen on first use, so enabling the add-on is instant.
"""

from __future__ import annotations

import importlib

_core = None


def get_core():
    """The ``core`` package: the sibling of this package inside the extension, else top-level."""
    global _core
    if _core is None:
        parent = __name__.rpartition(".")[0]
        if parent:
            try:
                _core = importlib.import_module(parent + ".core")
            except ModuleNotFoundError as exc:
                if exc.name != parent + ".core":
                    raise
        if _core is None:
            _core = importlib.import_module("core")
    return _core


def optional_module(name):
    """A sibling module owned by another part of the project, or None if it is not installed."""
    try:
        return importlib.import_module(f"{__name__}.{name}")
    except ModuleNotFoundError as exc:
        if exc.name != f"{__name__}.{name}":
            raise
        return None


_modules = ("properties", "operators", "panels", "material_report", "cli")


def register():
    for name in _modules:
        importlib.import_module(f"{__name__}.{name}").register()


def unregister():
    for name in reversed(_modules):
        importlib.import_module(f"{__name__}.{name}").unregister()
