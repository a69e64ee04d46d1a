"""Radiosity lightmapper extension: registration only; everything lives in ``radiosity_addon``."""

from . import radiosity_addon


def register():
    radiosity_addon.register()


def unregister():
    radiosity_addon.unregister()
