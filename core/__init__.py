"""Radiosity core: pure Python/NumPy, never imports bpy (relative imports only).

Public API (see docs/api.md):
    Scene, InputError, Settings, Solution, Stats, Cancelled, solve, estimate, incoming_at,
    lights.PointLight / SpotLight / SunLight / Sky.
"""

from .scene import Scene, InputError
from .lights import PointLight, SpotLight, SunLight, Sky, Light
from .solve import Settings, Stats, Cancelled, solve, estimate
from .solution import Solution
from . import samples
from .gather import incoming_at

__all__ = ["Scene", "InputError", "Settings", "Solution", "Stats", "Cancelled", "solve", "estimate",
           "incoming_at", "PointLight", "SpotLight", "SunLight", "Sky", "Light"]
