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


def _cosine_dirs(normals, rng):
    """(N, 3) cosine-weighted random directions about unit ``normals`` (N, 3)."""
    from .formfactors import random_frames
    frame = random_frames(normals, rng)
    a, b = rng.random(len(normals)), rng.random(len(normals))
    local = np.stack([np.sqrt(a) * np.cos(2 * np.pi * b), np.sqrt(a) * np.sin(2 * np.pi * b),
                      np.sqrt(np.maximum(1 - a, 0))], 1)
    return np.einsum("nk,nkd->nd", local, frame)


def _disk_jitter(axis, radius, n, rng):
    """(n, 3) offsets uniformly on a disk of ``radius`` perpendicular to unit ``axis`` (n, 3)."""
    from .formfactors import random_frames
    frame = random_frames(axis, rng)
    r = radius * np.sqrt(rng.random(len(axis)))
    phi = 2 * np.pi * rng.random(len(axis))
    return r[:, None] * (np.cos(phi)[:, None] * frame[:, 0] + np.sin(phi)[:, None] * frame[:, 1])


def direct_from_lights(scene, caster, x, nx, offset, rng, samples=16, sky_samples=64):
    """H (N, 3) at points ``x`` (N, 3) with unit normals ``nx`` from the scene's lights and sky.

    Shadow rays per receiver: one for a hard light, ``samples`` over the light's disk for a soft
    one (radius or angle > 0), ``sky_samples`` cosine-weighted rays for the sky.
    """
    N = len(x)
    H = np.zeros((N, 3))
    if N == 0:
        return H
    org = x + offset * nx
    far = 4.0 * max(scene.diagonal, 1e-30)
    for light in scene.lights:
        # Unshadowed value first: the light's strength times the receiver's cosine (and the cone).
        if isinstance(light, SunLight):
            to_light = np.broadcast_to(-light.direction, (N, 3))
            cos = nx @ -light.direction
            value = np.maximum(cos, 0)[:, None] * light.irradiance
            soft = light.angle > 0
        else:
            vec = light.position - x
            r2 = np.maximum(np.einsum("ij,ij->i", vec, vec), 1e-300)
            to_light = vec / np.sqrt(r2)[:, None]
            cos = np.einsum("ij,ij->i", to_light, nx)
            value = (np.maximum(cos, 0) / r2)[:, None] * light.intensity
            if isinstance(light, SpotLight):
                value = value * light.cone_factor(-to_light)[:, None]
            soft = light.radius > 0
        lit = np.flatnonzero(value.max(axis=1) > 0)
        if lit.size == 0 or not light.casts_shadows:
            H += value
            continue
        # Shadows: the fraction of rays to points on the light's disk (or the sun's cone) that pass.
        n_rays = samples if soft else 1
        rep = np.repeat(lit, n_rays)
        if isinstance(light, SunLight):
            dirs = to_light[rep]
            if soft:
                dirs = dirs + _disk_jitter(dirs, np.tan(0.5 * light.angle), len(rep), rng)
            dist = np.full(len(rep), far)
        else:
            target = light.position + (_disk_jitter(to_light[rep], light.radius, len(rep), rng) if soft else 0.0)
            dirs = target - org[rep]
            dist = np.linalg.norm(dirs, axis=1) - offset
        occ = caster.occluded(org[rep], dirs, dist).reshape(len(lit), n_rays)
        vis = np.ones(N)
        vis[lit] = 1.0 - occ.mean(axis=1)
        H += value * vis[:, None]
    if scene.sky is not None and scene.sky.radiance.max() > 0:
        rep = np.repeat(np.arange(N), sky_samples)
        dirs = _cosine_dirs(np.repeat(nx, sky_samples, axis=0), rng)
        occ = caster.occluded(org[rep], dirs, np.full(len(rep), far)).reshape(N, sky_samples)
        H += (1.0 - occ.mean(axis=1))[:, None] * scene.sky.radiance
    return H
