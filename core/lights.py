"""Lights that are not geometry: point, spot and sun lights (singular) and a uniform sky.

Every light here is evaluated as direct light only, with shadow rays per receiver point; none of
them becomes an element. Their strength is given in the core's own unit of incoming light,
``H`` = irradiance / pi, which is the radiance a white (albedo 1) diffuse surface would reflect and
exactly what a Cycles Diffuse bake with Direct + Indirect (no Color) stores. A receiver with
albedo rho then leaves with radiance rho x H. The add-on converts Blender's Power / Strength to
these (radiosity_addon/light_convert.py documents the derivation).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def _vec3(name, value):
    arr = np.asarray(value, dtype=np.float64).reshape(-1)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        from .scene import InputError
        raise InputError(f"{name}: expected 3 finite numbers, got {value!r}")
    return arr


def _unit(name, value):
    v = _vec3(name, value)
    n = np.linalg.norm(v)
    if n == 0:
        from .scene import InputError
        raise InputError(f"{name}: expected a non-zero direction, got {value!r}")
    return v / n


def _colour(name, value):
    c = _vec3(name, value)
    if c.min() < 0:
        from .scene import InputError
        raise InputError(f"{name}: expected non-negative RGB, got {value!r}")
    return c


class Light:
    """Base class of the singular lights; see the subclasses."""

    casts_shadows: bool = True


@dataclass(eq=False)
class PointLight(Light):
    """An isotropic point light (a sphere of ``radius`` for soft shadows).

    position : (3,) metres. intensity : (3,) RGB, H = intensity x cos(theta) / r^2 at a receiver
    at distance r (radiance units x m^2). radius : metres >= 0 (Blender's shadow_soft_size).
    """

    position: np.ndarray
    intensity: np.ndarray
    radius: float = 0.0
    casts_shadows: bool = True

    def __post_init__(self):
        self.position = _vec3("PointLight.position", self.position)
        self.intensity = _colour("PointLight.intensity", self.intensity)
        self.radius = max(0.0, float(self.radius))


@dataclass(eq=False)
class SpotLight(Light):
    """A point light restricted to a cone, with Blender's smooth blend at the cone's edge.

    direction : (3,) the cone axis (where the light points). spot_size : full cone angle, radians
    in (0, pi]. spot_blend : [0, 1], the fraction of the cone over which it fades (Blender's
    smoothstep). Other fields as ``PointLight``; ``intensity`` is the on-axis value.
    """

    position: np.ndarray
    direction: np.ndarray
    intensity: np.ndarray
    spot_size: float = np.pi / 4
    spot_blend: float = 0.15
    radius: float = 0.0
    casts_shadows: bool = True

    def __post_init__(self):
        self.position = _vec3("SpotLight.position", self.position)
        self.direction = _unit("SpotLight.direction", self.direction)
        self.intensity = _colour("SpotLight.intensity", self.intensity)
        self.spot_size = float(np.clip(self.spot_size, 1e-6, np.pi))
        self.spot_blend = float(np.clip(self.spot_blend, 0.0, 1.0))
        self.radius = max(0.0, float(self.radius))

    def cone_factor(self, to_receiver: np.ndarray) -> np.ndarray:
        """(N,) attenuation in [0, 1] for unit directions (N, 3) from the light to receivers.

        Cycles' spot_attenuation: t = cos(angle); x = (t - cos(size/2)) / (blend x (1 - cos(size/2)))
        smoothstep-ed, zero outside the cone.
        """
        cos_angle = to_receiver @ self.direction
        cos_half = np.cos(0.5 * self.spot_size)
        inside = cos_angle > cos_half
        spread = self.spot_blend * (1.0 - cos_half)
        if spread <= 0:
            return inside.astype(np.float64)
        t = np.clip((cos_angle - cos_half) / spread, 0.0, 1.0)
        return np.where(inside, t * t * (3.0 - 2.0 * t), 0.0)


@dataclass(eq=False)
class SunLight(Light):
    """A directional light from a disk of angular diameter ``angle`` (radians).

    direction : (3,) where the light travels (Blender: matrix_world @ (0, 0, -1)).
    irradiance : (3,) RGB, H = irradiance x cos(theta) on a receiver facing it.
    """

    direction: np.ndarray
    irradiance: np.ndarray
    angle: float = 0.0
    casts_shadows: bool = True

    def __post_init__(self):
        self.direction = _unit("SunLight.direction", self.direction)
        self.irradiance = _colour("SunLight.irradiance", self.irradiance)
        self.angle = float(np.clip(self.angle, 0.0, np.pi))


@dataclass(eq=False)
class Sky:
    """A uniform background of ``radiance`` (3,) RGB seen wherever a ray escapes the scene.

    A receiver gets H = radiance x (the cosine-weighted fraction of its hemisphere that is open).
    """

    radiance: np.ndarray

    def __post_init__(self):
        self.radiance = _colour("Sky.radiance", self.radiance)
