"""Blender lights and world to the core's light types, exactly as Cycles converts them.

Every factor here was measured by baking with Cycles (bpy 5.0.1) and comparing the texels with
the analytic value: a white (albedo 1) 4 x 4 m diffuse plane alone under one light, Cycles
DIFFUSE bake with Direct + Indirect (no Color), clamping and adaptive sampling off, 32 x 32
texels (tools/make_cycles_light_refs.py makes the cached references, and
tests/blender/test_light_conversion.py checks every case). The core's unit is H = irradiance / pi,
the value such a bake stores on a white receiver (core/lights.py), so each conversion below is
"Cycles' irradiance E at the receiver, divided by pi".

Common to every light: Cycles' strength is (sync_light in intern/cycles/blender/light.cpp)

    S = Color x temperature_color (if use_temperature) x Power x 2^exposure      (RGB)

and, when the light uses nodes, x the Emission node's Color x Strength (measured: a 100 W point
light with an Emission node of Color (0.5, 1, 0.25) and Strength 2 baked exactly 2 x (0.5, 1,
0.25) times the plain light; "point_nodes"). Temperature x exposure measured to 0.01% (case
"point_temperature_exposure": 3000 K, exposure 1.3). A light whose object is invisible to
diffuse rays (``visible_diffuse`` off) contributes nothing to a diffuse bake (measured: zero).
The light's Diffuse factor is EEVEE's: Cycles ignores it (measured: 0.5 changed nothing), and
so does this module.

Point (W): Cycles' point light radiates S / (4 pi) W/sr in every direction, so
    E = S cos / (4 pi d^2),  H = E / pi = S cos / (4 pi^2 d^2),  PointLight.intensity = S / (4 pi^2).
    Measured k = H d^2 / (S cos) = 0.0253263 over 1024 texels against 1 / (4 pi^2) = 0.0253303
    (0.016%; off the UV diagonal the per-texel rms is 0.05%). A radius R (shadow_soft_size) does
    not change the power. With "Soft Falloff" OFF the light is a sphere, exactly
    H = S cos / (4 pi^2 d^2) beyond it (measured 1.0001). With Soft Falloff ON (Blender's
    default) Cycles treats it as a disk of radius R facing the receiver, and
    H = S cos / (4 pi^2 (d^2 + R^2)): measured ratio to the sphere 0.921 at d = 1.00-1.05 m with
    R = 0.3 m against 1 / (1 + R^2/d^2) = 0.922, 0.9665 vs 0.9663 at d = 1.5-1.7 m. Passed on as
    core.PointLight / SpotLight ``soft_falloff`` (core/lights.py derives it from Cycles' point.h:
    a Lambertian disk turned to the receiver); measured with it, Cycles / ours = 1.00001, 0.03%.
Spot (W): the same intensity as a point light of that power (the cone does not concentrate it),
    times Cycles' spot attenuation smoothstep((cos a - cos(size/2)) / (blend (1 - cos(size/2)))),
    zero outside the cone: exactly core.lights.SpotLight.cone_factor. Measured on a 70 degree /
    blend 0.4 spot tilted 25 degrees: mean 1.0001, per-texel rms 0.28% once the prediction is
    averaged the way Cycles' bake jitters its samples (a box of half a texel, see the test).
Sun (W/m^2): E = S cos on a receiver, so SunLight.irradiance (in H units) = S / pi. Measured
    ratio 0.9999998 (angle 0) and 1.000007 (angle 20 degrees; the angle only softens shadows).
Area (W): one-sided, emitting from the light's -Z side, Lambertian with radiance
    L = S / (pi A)   (Normalize on, Blender's default; A the world-space area incl. object scale)
    L = S / pi       (Normalize off: Power is then per square metre)
    An emitter of radiance L gives H = L x (point-to-polygon form factor), measured
    L A pi / S = 1.00017 (square), 1.00057 (rectangle), 1.00025 (disk), 1.00027 (ellipse),
    1.00023 (square under object scale 1.5 x 0.75); Normalize off: L pi / S = 1.00026.
    Returned as emissive geometry (a dict of arrays, below), not a singular light; disk and
    ellipse become a fan of ``DISK_SEGMENTS`` triangles scaled to the true area (so radiance and
    power are both exact). Spread below 180 degrees is NOT supported: the emitter stays a full
    Lambertian (a warning says so).
World: a uniform Background of Color x Strength is a sky of that radiance, and a white receiver
    open to the whole hemisphere bakes H = radiance (measured 1.0000003). In Blender 5.0 a World
    always uses its node tree (``use_nodes`` cannot be turned off and World.color is ignored);
    World.color is used only for a world without a node tree (or use_nodes off, Blender 4.x).

Agreement per cached case (tests/blender/test_light_conversion.py; Cycles mean / ours, and the
per-texel RMSE relative to the mean, off the receiver's triangle diagonal, prediction averaged
over Cycles' +-1/4 texel bake jitter; Blender 5.0.1):

    point                        1.00002   0.06%     area_square        1.00000   0.05%
    point_radius_sphere          1.00001   0.04%     area_rectangle     0.99999   0.06%
    point_radius_soft            1.00001   0.03% (*) area_disk          0.99998   0.06%
    point_temperature_exposure   1.00000   0.03%     area_ellipse       0.99998   0.08%
    point_nodes                  1.00000   0.06%     area_unnormalized  0.99999   0.05%
    spot (blend 0.4)             0.99988   0.28%     area_scaled        0.99999   0.05%
    spot_hard (blend 0)          0.99921   1.06%     world              1.00001   0.00%
    sun                          1.00000   0.00%     sun_angle          1.00001   0.01%

    (*) with core.PointLight(soft_falloff=True), H = I cos / (d^2 + R^2); it was 0.95749 / 7.49%
        with the sphere's I cos / d^2 before the core had the field. Through the whole pipeline
        (export, solve, incoming_at) ours / Cycles = 0.99999, 0.03% (sphere: 0.99999, 0.04%).

Both functions take Blender data and return core objects, nothing else; they never modify the
scene. Approximations are appended to the optional ``warnings`` list as one sentence each.
"""

from __future__ import annotations

import math

import numpy as np

DISK_SEGMENTS = 32


def _core_lights():
    """core.lights, found the way the rest of the add-on finds the core (``get_core``)."""
    try:
        from . import get_core
    except ImportError:             # loaded on its own, outside the add-on package
        import core
        return core.lights
    return get_core().lights


def _light_strength(light, warnings):
    """Cycles' RGB strength: Color x temperature x Power x 2^exposure x the Emission node, (3,)."""
    colour = np.array(light.color[:3], dtype=np.float64)
    if getattr(light, "use_temperature", False) and hasattr(light, "temperature_color"):
        colour = colour * np.array(light.temperature_color[:3], dtype=np.float64)
    strength = colour * float(light.energy) * 2.0 ** float(getattr(light, "exposure", 0.0))
    if light.node_tree is not None and getattr(light, "use_nodes", False):
        strength = strength * _emission_node_factor(light.node_tree, light.name, warnings)
    return strength


def _emission_node_factor(tree, name, warnings):
    """Color x Strength of the Emission node feeding the active Light Output, (3,); 1 if none."""
    out = next((n for n in tree.nodes if n.bl_idname == "ShaderNodeOutputLight"
                and getattr(n, "is_active_output", True)), None)
    if out is None or not out.inputs["Surface"].is_linked:
        warnings.append(f"light {name!r}: its node tree has no Light Output with a shader; "
                        "taking it as emitting nothing, as Cycles does")
        return np.zeros(3)
    node = out.inputs["Surface"].links[0].from_node
    if node.bl_idname != "ShaderNodeEmission":
        warnings.append(f"light {name!r}: its node tree feeds a {node.bl_idname}, not an Emission "
                        "node; using the light's own colour and power only")
        return np.ones(3)
    colour_in, strength_in = node.inputs["Color"], node.inputs["Strength"]
    if colour_in.is_linked or strength_in.is_linked:
        warnings.append(f"light {name!r}: its Emission node's Color or Strength is driven by other "
                        "nodes; using their unconnected values")
    return np.array(colour_in.default_value[:3], np.float64) * float(strength_in.default_value)


def _soft_falloff_kwargs(cls, light):
    """``soft_falloff=...`` for the core light when the core supports it (Cycles' default is on)."""
    fields = getattr(cls, "__dataclass_fields__", {})
    if "soft_falloff" in fields:
        return {"soft_falloff": bool(getattr(light, "use_soft_falloff", False))}
    return {}


def convert_light(ob, depsgraph=None, matrix=None, warnings=None):
    """Convert one Blender light object to a list of core lights or emissive-geometry dicts.

    ob : a bpy Object of type 'LIGHT' (evaluated or original; evaluated through ``depsgraph``
        when given). matrix : optional 4x4 world matrix (an instance's), default
        ``ob.matrix_world``. warnings : optional list; one sentence is appended per approximation.

    Returns a list (empty if the light gives no diffuse light), each item either
      * core.PointLight / SpotLight / SunLight in H units (see the module docstring), or
      * for an area light, a dict of arrays, one emitter, one-sided:
        ``positions`` (V, 3) m, ``triangles`` (T, 3) int (their normal is the emitting side),
        ``emission`` (T, 3) radiance, ``reflectance`` (T, 3) zeros, ``two_sided`` False,
        ``casts_shadows`` False, ``receives_light`` False (bools for the whole emitter),
        ``name`` str.
    """
    if warnings is None:
        warnings = []
    if ob.type != "LIGHT":
        raise ValueError(f"convert_light: {ob.name!r} is a {ob.type}, expected a LIGHT object")
    if depsgraph is not None and not getattr(ob, "is_evaluated", False):
        ob = ob.evaluated_get(depsgraph)
    light = ob.data
    lights = _core_lights()

    # Lights that cannot reach a diffuse bake: invisible to diffuse rays, or a portal.
    if not getattr(ob, "visible_diffuse", True):
        return []
    if light.type == "AREA" and getattr(getattr(light, "cycles", None), "is_portal", False):
        return []
    strength = _light_strength(light, warnings)
    if not np.any(strength > 0):
        return []
    M = np.array(matrix if matrix is not None else ob.matrix_world, dtype=np.float64).reshape(4, 4)
    origin = M[:3, 3]
    axis_down = M[:3, :3] @ np.array([0.0, 0.0, -1.0])    # where the light points
    shadows = bool(getattr(light, "use_shadow", True))

    if light.type == "POINT":
        # Intensity S / (4 pi) W/sr, and H = E / pi.
        return [lights.PointLight(position=origin, intensity=strength / (4.0 * math.pi ** 2),
                                  radius=float(light.shadow_soft_size), casts_shadows=shadows,
                                  **_soft_falloff_kwargs(lights.PointLight, light))]

    if light.type == "SPOT":
        # A point light of the same intensity, cut by Cycles' smoothstep cone.
        scale_xy = np.linalg.norm(M[:3, :2], axis=0)
        if abs(scale_xy[0] - scale_xy[1]) > 1e-6 * max(scale_xy.max(), 1e-12):
            warnings.append(f"spot {ob.name!r}: non-uniform object scale makes Cycles' cone "
                            "elliptical; using a round cone of the light's Spot Size")
        return [lights.SpotLight(position=origin, direction=axis_down,
                                 intensity=strength / (4.0 * math.pi ** 2),
                                 spot_size=float(light.spot_size), spot_blend=float(light.spot_blend),
                                 radius=float(light.shadow_soft_size), casts_shadows=shadows,
                                 **_soft_falloff_kwargs(lights.SpotLight, light))]

    if light.type == "SUN":
        # Strength is irradiance in W/m^2 on a receiver facing the sun; H = E / pi.
        return [lights.SunLight(direction=axis_down, irradiance=strength / math.pi,
                                angle=float(light.angle), casts_shadows=shadows)]

    if light.type == "AREA":
        return [area_light_geometry(ob.name, light, M, strength, warnings)]

    warnings.append(f"light {ob.name!r}: unknown light type {light.type!r}; skipped")
    return []


def area_light_geometry(name, light, M, strength, warnings=None):
    """The emitter of an area light as a dict of arrays (see ``convert_light``).

    name : str. light : bpy AreaLight. M : (4, 4) world matrix. strength : (3,) Cycles strength
    (``_light_strength``). Radiance L = strength / (pi A) with Normalize on, strength / pi off.
    """
    if warnings is None:
        warnings = []
    if getattr(light, "spread", math.pi) < math.pi - 1e-4:
        warnings.append(f"area light {name!r}: Spread {math.degrees(light.spread):.0f} degrees is "
                        "not supported; it emits as a full 180 degree Lambertian emitter")

    # The outline in the light's local XY plane, counter-clockwise seen from +Z.
    sx = float(light.size)
    sy = float(light.size_y) if light.shape in ("RECTANGLE", "ELLIPSE") else sx
    if light.shape in ("SQUARE", "RECTANGLE"):
        local = np.array([[-sx, -sy], [sx, -sy], [sx, sy], [-sx, sy]]) * 0.5
        fan = np.array([[0, 1, 2], [0, 2, 3]])
    else:
        # A fan of DISK_SEGMENTS triangles, radii scaled so its area is the ellipse's pi a b.
        n = DISK_SEGMENTS
        grow = math.sqrt(math.pi / (0.5 * n * math.sin(2.0 * math.pi / n)))
        a = 2.0 * math.pi * np.arange(n) / n
        ring = np.stack([0.5 * sx * grow * np.cos(a), 0.5 * sy * grow * np.sin(a)], axis=1)
        local = np.vstack([[0.0, 0.0], ring])
        fan = np.array([[0, 1 + i, 1 + (i + 1) % n] for i in range(n)])

    # To world space; reverse the winding so every normal points along the light's -Z.
    local3 = np.hstack([local, np.zeros((len(local), 1)), np.ones((len(local), 1))])
    positions = (local3 @ M.T)[:, :3]
    triangles = fan[:, ::-1].copy()
    corners = positions[triangles]
    cross = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    area = 0.5 * float(np.linalg.norm(cross, axis=1).sum())
    T = len(triangles)
    if area <= 0:
        warnings.append(f"area light {name!r}: zero area; skipped")
        radiance = np.zeros(3)
    elif getattr(light, "normalize", True):
        radiance = strength / (math.pi * area)
    else:
        radiance = strength / math.pi
    return {"name": name, "positions": positions, "triangles": triangles,
            "emission": np.tile(radiance, (T, 1)), "reflectance": np.zeros((T, 3)),
            "two_sided": False, "casts_shadows": False, "receives_light": False}


def world_sky(scene, warnings=None):
    """The world's uniform background as core.Sky (radiance = Color x Strength), or None.

    scene : bpy Scene. None when there is no world, it is black, it is invisible to diffuse rays,
    or its background is not a plain colour (a texture: a warning says so).
    """
    if warnings is None:
        warnings = []
    world = scene.world
    if world is None:
        return None
    vis = getattr(world, "cycles_visibility", None)
    if vis is not None and not getattr(vis, "diffuse", True):
        return None

    # Blender 5.0 always renders the node tree; World.color only without one (or nodes off, 4.x).
    import bpy

    tree = world.node_tree
    if tree is None or (bpy.app.version < (5, 0, 0) and not world.use_nodes):
        radiance = np.array(world.color[:3], np.float64)
    else:
        radiance = _background_radiance(tree, world.name, warnings)
        if radiance is None:
            return None
    if not np.any(radiance > 0):
        return None
    return _core_lights().Sky(radiance=radiance)


def _background_radiance(tree, name, warnings):
    """Color x Strength of the Background node feeding the active World Output, (3,) or None."""
    out = next((n for n in tree.nodes if n.bl_idname == "ShaderNodeOutputWorld"
                and getattr(n, "is_active_output", True)), None)
    if out is None or not out.inputs["Surface"].is_linked:
        return None
    node = out.inputs["Surface"].links[0].from_node
    if node.bl_idname != "ShaderNodeBackground":
        warnings.append(f"world {name!r}: its surface is a {node.bl_idname}, not a Background node; "
                        "no sky light is baked")
        return None
    colour_in, strength_in = node.inputs["Color"], node.inputs["Strength"]
    if colour_in.is_linked or strength_in.is_linked:
        warnings.append(f"world {name!r}: its Background Color or Strength is a texture or other "
                        "node; only a uniform colour is supported, so no sky light is baked")
        return None
    return np.array(colour_in.default_value[:3], np.float64) * float(strength_in.default_value)
