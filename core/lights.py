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

from .errors import InputError
from .raycast import thread_pool
from .sampling import _blocks, _cosine_turned_block, _disk_jitter, _stratified_cosine_block, fixed_frames, norm3


def _vec3(name, value):
    arr = np.asarray(value, dtype=np.float64).reshape(-1)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise InputError(f"{name}: expected 3 finite numbers, got {value!r}")
    return arr


def _unit(name, value):
    v = _vec3(name, value)
    n = np.linalg.norm(v)
    if n == 0:
        raise InputError(f"{name}: expected a non-zero direction, got {value!r}")
    return v / n


def _colour(name, value):
    c = _vec3(name, value)
    if c.min() < 0:
        raise InputError(f"{name}: expected non-negative RGB, got {value!r}")
    return c


class Light:
    """Base class of the singular lights; see the subclasses."""

    casts_shadows: bool = True


def _radius(name, value):
    try:
        r = float(value)
    except (TypeError, ValueError):
        r = float("nan")
    if not np.isfinite(r):
        raise InputError(f"{name}: expected a finite number of metres, got {value!r}")
    return max(0.0, r)


def _flag(name, value):
    # Only real booleans: bool("False") is True, so a string or a stray number is refused.
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    raise InputError(f"{name}: expected True or False, got {value!r}")


@dataclass(eq=False)
class PointLight(Light):
    """An isotropic point light, optionally with a ``radius`` (soft shadows, softer falloff).

    position : (3,) metres. intensity : (3,) RGB radiant intensity in H units (radiance units x
    m^2): with radius 0, H = intensity x cos(theta) / d^2 at a receiver at distance d whose normal
    makes the angle theta with the direction to the light. radius : metres >= 0 (Blender's
    shadow_soft_size). casts_shadows : bool.

    soft_falloff : bool, Blender's "Soft Falloff" (``use_soft_falloff``, on by default in
    Blender, off by default here so that radius-0 and sphere lights keep their plain 1/d^2).
    What Cycles does (intern/cycles/kernel/light/point.h, point_light_sample; spot.h likewise;
    the Blender sync sets ``is_sphere = !use_soft_falloff`` and both shapes get the radiance
    L = intensity / (pi R^2) in these units):

    * soft_falloff False, radius R > 0: a sphere of radius R, sampled over the cone it subtends,
      sin^2(sigma) = R^2 / d^2. Fully above the receiver's horizon this is exactly the point
      light, H = intensity cos / d^2; inside the sphere (d <= R) H = intensity / R^2.
    * soft_falloff True, radius R > 0: a disk of radius R centred on the light and always turned
      to face the receiver (ls->Ng = -D, pdf = t^2 / (pi R^2 cos_light)), i.e. a Lambertian disk
      of radiance L. A receiver on the axis of a disk gets E = pi L sin^2(sigma) cos(theta) with
      sin^2(sigma) = R^2 / (d^2 + R^2) while the disk is wholly above its horizon, so

          H = intensity x cos(theta) / (d^2 + R^2)                (never infinite, even at d = 0)

      Measured against a Cycles bake (tests/data/cycles_light_point_radius_soft.npz, R = 0.3 m,
      1 m over a plane): Cycles / this = 1.00001 in the mean, 0.03% per-texel RMSE
      (radiosity_addon/light_convert.py, tests/blender/test_light_conversion.py).

    Both shapes subtend a cone of half-angle sigma; where it straddles the receiver's horizon
    (|cos theta| < sin sigma) the clipped cone's exact cosine integral is used (Snyder 1996,
    "Area light sources for real-time graphics"; the form in Lagarde & de Rousiers 2014,
    "Moving Frostbite to PBR", eq. 27), see ``_cone_cosine``. Soft shadows average shadow rays
    to points spread over the light's disk; with soft_falloff each ray is weighted by its
    share of the disk's light, cos_receiver x cos_disk / t^2, as Cycles' estimator weights it.
    """

    position: np.ndarray
    intensity: np.ndarray
    radius: float = 0.0
    casts_shadows: bool = True
    soft_falloff: bool = False

    def __post_init__(self):
        self.position = _vec3("PointLight.position", self.position)
        self.intensity = _colour("PointLight.intensity", self.intensity)
        self.radius = _radius("PointLight.radius", self.radius)
        self.soft_falloff = _flag("PointLight.soft_falloff", self.soft_falloff)


@dataclass(eq=False)
class SpotLight(Light):
    """A point light restricted to a cone, with Blender's smooth blend at the cone's edge.

    direction : (3,) the cone axis (where the light points). spot_size : full cone angle, radians
    in (0, pi]. spot_blend : [0, 1], the fraction of the cone over which it fades (Blender's
    smoothstep). Other fields as ``PointLight`` (``radius``, ``soft_falloff``: the same sphere
    or receiver-facing disk and the same falloff, H = intensity x cone x cos / (d^2 + R^2) with
    soft_falloff); ``intensity`` is the on-axis value. The cone is evaluated for the direction
    from the light's centre; Cycles evaluates it per sampled point of the sphere / disk, which
    differs only inside the blend band, within atan(R / d) of its edge.
    """

    position: np.ndarray
    direction: np.ndarray
    intensity: np.ndarray
    spot_size: float = np.pi / 4
    spot_blend: float = 0.15
    radius: float = 0.0
    casts_shadows: bool = True
    soft_falloff: bool = False

    def __post_init__(self):
        self.position = _vec3("SpotLight.position", self.position)
        self.direction = _unit("SpotLight.direction", self.direction)
        self.intensity = _colour("SpotLight.intensity", self.intensity)
        self.spot_size = float(np.clip(self.spot_size, 1e-6, np.pi))
        self.spot_blend = float(np.clip(self.spot_blend, 0.0, 1.0))
        self.radius = _radius("SpotLight.radius", self.radius)
        self.soft_falloff = _flag("SpotLight.soft_falloff", self.soft_falloff)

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


def _cone_cosine(cos, sin2):
    """(N,) the cosine-weighted solid angle of a cone, over pi sin^2(sigma): 1 x cos when whole.

    cos : (N,) cos(theta), the receiver's normal against the cone's axis. sin2 : (N,)
    sin^2(sigma) of the cone's half-angle, in [0, 1]. Returns g with
    integral over the cone of max(n . w, 0) dw = pi sin^2(sigma) g, so g = max(cos, 0) while the
    cone is wholly above the horizon (cos^2 >= sin^2 sigma) or wholly below (then 0), and in the
    band between, the closed form of Snyder (1996) / Lagarde & de Rousiers (2014, eq. 27):
    x = cot(sigma), y = -x cot(theta),
    pi sin^2(sigma) g = (cos acos(y) - x sin(theta) sqrt(1 - y^2)) sin^2(sigma)
                        + atan(sin(theta) sqrt(1 - y^2) / x).
    Checked against Monte Carlo to 1e-4 for sigma 0.1-1.2 rad over theta 0-pi.
    """
    cos = np.asarray(cos, np.float64)
    sin2 = np.broadcast_to(np.asarray(sin2, np.float64), cos.shape)
    g = np.maximum(cos, 0.0)
    band = (cos * cos < sin2) & (sin2 > 0)
    if band.any():
        c, s2 = cos[band], np.minimum(sin2[band], 1.0)
        sin = np.sqrt(np.maximum(1.0 - c * c, 0.0))
        x = np.sqrt(np.maximum(1.0 / s2 - 1.0, 0.0))
        y = np.clip(-x * c / np.maximum(sin, 1e-300), -1.0, 1.0)
        q = sin * np.sqrt(1.0 - y * y)
        e = (c * np.arccos(y) - x * q) * s2 + np.arctan2(q, x)
        g = g.copy()
        g[band] = np.maximum(e, 0.0) / (np.pi * s2)
    return g


def _falloff(light, cos, d2):
    """(N,) H per unit intensity of a point or spot light (before its cone) at squared distances
    ``d2`` (N,) with cos(theta) ``cos`` (N,); see ``PointLight`` for the shapes and the source."""
    R2 = light.radius ** 2
    if R2 == 0.0:
        return np.maximum(cos, 0.0) / d2
    if light.soft_falloff:
        # The receiver-facing disk: H = I g / (d^2 + R^2), sin^2(sigma) = R^2 / (d^2 + R^2).
        D2 = d2 + R2
        return _cone_cosine(cos, R2 / D2) / D2
    # The sphere: I g / d^2 outside (sin^2 sigma = R^2 / d^2); L = I / R^2 everywhere inside.
    outside = d2 > R2
    return np.where(outside, _cone_cosine(cos, np.minimum(R2 / d2, 1.0)) / np.maximum(d2, R2), 1.0 / R2)


def direct_from_lights(scene, caster, x, nx, offset, rng, samples=16, sky_samples=64, stratified_sky=False):
    """H (N, 3) at points ``x`` (N, 3) with unit normals ``nx`` from the scene's lights and sky.

    Shadow rays per receiver: one for a hard light, ``samples`` over the light's disk for a soft
    one (radius or angle > 0), ``sky_samples`` cosine-weighted rays for the sky: independent
    directions (``sampling._cosine_dirs``, the solvers' element light), or with ``stratified_sky`` one
    stratified pattern shifted per point (``sampling._stratified_cosine_block``; texels: less noise for
    the rays, and no frame per ray).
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
            value = _falloff(light, cos, r2)[:, None] * light.intensity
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
        org_rep = np.take(org, rep, axis=0)          # (np.take: as indexing, several times faster)
        if isinstance(light, SunLight):
            dirs = np.take(to_light, rep, axis=0)
            if soft:
                dirs = dirs + _disk_jitter(to_light[lit], np.tan(0.5 * light.angle), len(rep), rng, n_rays)
            dist = np.full(len(rep), far)
        else:
            target = light.position + (_disk_jitter(to_light[lit], light.radius, len(rep), rng, n_rays) if soft else 0.0)
            dirs = target - org_rep
            dist = norm3(dirs) - offset
        if getattr(caster, "transparency", None) is not None:
            # Cut-outs and glass on the way: each ray keeps a colour (no noise from drawing).
            thr = caster.transmittance(org_rep, dirs, dist).reshape(len(lit), n_rays, 3)
            if soft and not isinstance(light, SunLight) and light.soft_falloff:
                to_pt = target - x[rep]
                t2 = np.maximum(np.einsum("ij,ij->i", to_pt, to_pt), 1e-300)
                w = (np.maximum(np.einsum("ij,ij->i", to_pt, nx[rep]), 0.0)
                     * np.abs(np.einsum("ij,ij->i", to_pt, to_light[rep])) / (t2 * t2)).reshape(len(lit), n_rays)
                wsum = np.maximum(w.sum(axis=1), 1e-300)
                vis3 = np.where((w.sum(axis=1) > 0)[:, None], (thr * w[:, :, None]).sum(axis=1) / wsum[:, None],
                                thr.mean(axis=1))
            else:
                vis3 = thr.mean(axis=1)
            full = np.ones((N, 3))
            full[lit] = vis3
            H += value * full
            continue
        occ = caster.occluded(org_rep, dirs, dist).reshape(len(lit), n_rays)
        vis = np.ones(N)
        if soft and not isinstance(light, SunLight) and light.soft_falloff:
            # Each point of the disk carries cos_receiver x cos_disk / t^2 of its light.
            to_pt = target - x[rep]
            t2 = np.maximum(np.einsum("ij,ij->i", to_pt, to_pt), 1e-300)
            w = (np.maximum(np.einsum("ij,ij->i", to_pt, nx[rep]), 0.0)
                 * np.abs(np.einsum("ij,ij->i", to_pt, to_light[rep])) / (t2 * t2)).reshape(len(lit), n_rays)
            wsum = w.sum(axis=1)
            free = np.where(wsum > 0, ((1.0 - occ) * w).sum(axis=1) / np.maximum(wsum, 1e-300),
                            1.0 - occ.mean(axis=1))
            vis[lit] = free
        else:
            vis[lit] = 1.0 - occ.mean(axis=1)
        H += value * vis[:, None]
    if scene.sky is not None and scene.sky.radiance.max() > 0:
        # sky_samples cosine-weighted rays per point (independent: ``sampling._cosine_dirs``' random
        # numbers, drawn in its order; or one stratified pattern per point), a block of points
        # at a time on the thread pool: each block's rays and temporaries stay in cache.
        frames = fixed_frames(nx)
        see_through = getattr(caster, "transparency", None) is not None
        if stratified_sky:
            xi = rng.random((N, 2))
        else:
            M = N * sky_samples
            phi = rng.random(M) * 2 * np.pi
            a, b = rng.random(M), rng.random(M)

        def open_sky(block):
            lo, hi = block
            k = hi - lo
            if stratified_sky:
                dirs = _stratified_cosine_block(frames, xi, lo, hi, sky_samples)
            else:
                dirs = _cosine_turned_block(frames, phi, a, b, lo, hi, sky_samples)
            if see_through:
                o = np.repeat(org[lo:hi], sky_samples, axis=0)
                tr = caster.transmittance(o, dirs, np.full(len(o), far), threads=1)
                return tr.reshape(k, sky_samples, 3).mean(axis=1)
            # In the caster's unit box directly: each point moved there once, not per ray, and the
            # directions are unit already.
            o = np.repeat(((org[lo:hi] - caster.centre) / caster.scale).astype(np.float32), sky_samples, axis=0)
            stop = np.full(len(o), far / caster.scale, np.float32)
            occ = caster.occluded_unit(o, dirs.astype(np.float32), stop).reshape(k, sky_samples)
            return (1.0 - occ.mean(axis=1))[:, None]

        blocks = _blocks(N, sky_samples)
        threads = int(getattr(caster, "threads", 1))
        parts = map(open_sky, blocks) if threads == 1 else thread_pool(threads).map(open_sky, blocks)
        H += np.concatenate(list(parts)) * scene.sky.radiance
    return H
