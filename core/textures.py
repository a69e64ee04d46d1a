"""Materials evaluated per surface point: image textures, mixes, cut-out alpha and thin glass.

Pure NumPy (never imports bpy). The add-on translates each material's node tree into a small
expression tree of the classes below (``Const``, ``Attribute``, ``Affine``, ``ImageTexture``,
``Mix``, ``Multiply``, ``Fresnel``), and a ``SurfaceTextures`` holds one ``Material`` per
material and the per-corner coordinates (UV maps, Generated, Object) of every scene triangle.
Every expression maps a batch of N surface points (a ``Points`` context: input triangle rows and
barycentrics) to an (N, k) array, k = 3 for colours and 1 for factors.

What uses it:
* ``core.lightmap.bake_lightmaps`` (COMBINED): emission(texel) + albedo(texel) x H(texel).
* ``triangle_means``: the per-triangle mean albedo and emission the solve uses (indirect light
  is per element, so a texture's detail inside a triangle only reaches the room as its mean).
* ``core.raycast.RayCaster(transparency=...)``: what a shadow or visibility ray keeps when it
  passes a cut-out leaf (alpha under the clip threshold, or 1 - alpha for blended alpha and
  Transparent BSDF mixes) or a thin glass pane (transmission colour x (1 - Fresnel)).
Colours are linear RGB; the add-on converts image pixels to linear before they get here.

Thin glass, the model and how it differs from Cycles. A window pane is a thin slab: light that
crosses it leaves parallel to how it came (displaced by a fraction of the pane's thickness), so
the physically right shadow-ray model is "pass straight through, keep the transmitted part".
Each glass interface a ray crosses keeps colour x (1 - F(cos)), F the exact unpolarised
dielectric Fresnel at the ray's angle (``Fresnel``): a pane modelled as a box (two interfaces)
keeps colour^2 (1 - F)^2, 0.92 colour^2 at normal incidence for IOR 1.5, as Cycles' two
refractions do (Cycles applies the colour at each); the light reflected inside the pane
(another (F^2) ~ 0.2 %) is left out. What differs from Cycles: Cycles' shadow rays stop at
glass, so its light through a window comes only from paths that refract at the pane and then
happen to hit the sun's disk (a caustic: noisy, and absent for a sun of angle 0, which no
sampled path can hit); ours is the expected value of those paths, noise-free, for any sun.
A pane modelled as a single plane (no thickness) refracts once in Cycles and the light goes on
bent inside an unbounded "glass"; here it is one interface: colour x (1 - F). Glass reflects
nothing diffusely (albedo 0); its specular reflection is not part of a diffuse bake.
Cut-outs follow Cycles too: Cycles ignores the material's blend mode and always treats
Principled Alpha as a mix with a Transparent BSDF, so the export gives transmit = 1 - alpha
whatever the blend mode (an alpha thresholded in the node tree, Math Greater Than / Round, is
followed as such); ``Material.alpha_clip`` is the core's own threshold for callers that want
EEVEE's Alpha Clip instead.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import InputError


@dataclass
class Points:
    """A batch of N surface points: ``tri`` (N,) input triangle rows, ``bary`` (N, 3) their
    barycentrics (point = sum_k bary_k corner_k), ``cos`` (N,) |cosine| between a ray and the
    triangle's normal where a ray passes (transparency only; 1 elsewhere)."""

    tri: np.ndarray
    bary: np.ndarray
    coords: dict
    cos: np.ndarray | None = None
    approx: bool = False          # images read as their mean colour (the export's fallback value)

    def attribute(self, name):
        arr = self.coords.get(name)
        if arr is None:
            raise InputError(f"texture coordinates '{name}': not among the exported ones {sorted(self.coords)}")
        return np.einsum("nk,nkd->nd", self.bary, arr[self.tri])


class Expr:
    """A value per point: ``expr(points) -> (N, k)``; ``k`` is 3 (colour) or 1 (factor)."""

    k = 3

    def __call__(self, pts: Points) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    @property
    def constant(self):
        """The value (k,) when the expression is the same everywhere, else None."""
        return None


class Const(Expr):
    def __init__(self, value):
        self.value = np.atleast_1d(np.asarray(value, np.float64))
        self.k = self.value.size

    def __call__(self, pts):
        return np.broadcast_to(self.value, (len(pts.tri), self.k))

    @property
    def constant(self):
        return self.value


class Attribute(Expr):
    """Per-corner coordinates interpolated over the triangle: a UV map ('uv:<name>', k = 3 with
    z = 0), 'generated' (object bounds mapped to [0, 1]^3) or 'object' (object space)."""

    def __init__(self, name):
        self.name = name

    def __call__(self, pts):
        v = pts.attribute(self.name)
        if v.shape[1] == 2:
            v = np.c_[v, np.zeros(len(v))]
        return v


class Affine(Expr):
    """``matrix`` (4, 4) applied to a vector expression (Blender's Mapping node: Point or
    Texture type become one affine matrix; Vector drops the translation)."""

    def __init__(self, inner, matrix, translate=True):
        self.inner, self.matrix, self.translate = inner, np.asarray(matrix, np.float64), bool(translate)

    def __call__(self, pts):
        v = self.inner(pts)
        out = v @ self.matrix[:3, :3].T
        return out + self.matrix[:3, 3] if self.translate else out


class ImageTexture(Expr):
    """An image looked up at ``vector`` (u, v = its x, y) as Cycles' Image Texture node does.

    pixels : (H, W, 4) float linear RGBA, row 0 at v = 0. interpolation : 'Closest' or 'Linear'
    ('Cubic' and 'Smart' are read as 'Linear'). extension : 'REPEAT', 'EXTEND', 'CLIP' or
    'MIRROR'. channel : 'color' (k = 3) or 'alpha' (k = 1).
    """

    def __init__(self, pixels, vector, interpolation="Linear", extension="REPEAT", channel="color"):
        px = np.ascontiguousarray(pixels, np.float32)
        if px.ndim != 3 or px.shape[2] != 4 or px.shape[0] < 1 or px.shape[1] < 1:
            raise InputError(f"ImageTexture.pixels: expected (H, W, 4) RGBA, got {px.shape}")
        self.pixels, self.vector = px, vector
        self.interpolation = interpolation
        self.extension = extension
        self.channel = channel
        self.k = 3 if channel == "color" else 1
        self.mean = px.reshape(-1, 4).astype(np.float64).mean(axis=0)

    def _index(self, i, n):
        """Integer texel indices (any shape) wrapped / clamped by the extension; and a mask of
        indices inside the image (for CLIP)."""
        inside = (i >= 0) & (i < n)
        if self.extension == "REPEAT":
            return np.mod(i, n), np.ones_like(inside)
        if self.extension == "MIRROR":
            m = np.mod(i, 2 * n)
            return np.where(m < n, m, 2 * n - 1 - m), np.ones_like(inside)
        return np.clip(i, 0, n - 1), (inside if self.extension == "CLIP" else np.ones_like(inside))

    def sample(self, uv):
        """(N, 4) RGBA at (N, 2) texture coordinates."""
        H, W = self.pixels.shape[:2]
        x = uv[:, 0] * W - 0.5
        y = uv[:, 1] * H - 0.5
        if self.interpolation == "Closest":
            ix, mx = self._index(np.floor(x + 0.5).astype(np.int64), W)
            iy, my = self._index(np.floor(y + 0.5).astype(np.int64), H)
            return self.pixels[iy, ix].astype(np.float64) * (mx & my)[:, None]
        x0, y0 = np.floor(x), np.floor(y)
        fx, fy = (x - x0)[:, None], (y - y0)[:, None]
        x0, y0 = x0.astype(np.int64), y0.astype(np.int64)
        out = np.zeros((len(uv), 4))
        for dx, dy, w in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
            ix, mx = self._index(x0 + dx, W)
            iy, my = self._index(y0 + dy, H)
            out += w * self.pixels[iy, ix] * (mx & my)[:, None]
        return out

    def __call__(self, pts):
        if pts.approx:
            rgba = np.broadcast_to(self.mean, (len(pts.tri), 4))
        else:
            rgba = self.sample(self.vector(pts)[:, :2])
        return rgba[:, :3] if self.channel == "color" else rgba[:, 3:4]


def _clip01(x):
    return np.clip(x, 0.0, 1.0)


class Mix(Expr):
    """Blender's Mix (colour) node: ``blend`` of ``b`` over ``a`` by ``factor`` (Cycles' svm_mix):
    MIX, MULTIPLY, ADD, SUBTRACT, SCREEN, DARKEN, LIGHTEN, DIFFERENCE. Also the Mix Shader's
    blend of two shaders' albedos (MIX). clamp : clamp the result to [0, 1]."""

    BLENDS = ("MIX", "MULTIPLY", "ADD", "SUBTRACT", "SCREEN", "DARKEN", "LIGHTEN", "DIFFERENCE")

    def __init__(self, factor, a, b, blend="MIX", clamp=False, clamp_factor=True):
        if blend not in self.BLENDS:
            raise InputError(f"Mix.blend: expected one of {self.BLENDS}, got {blend!r}")
        self.factor, self.a, self.b = factor, a, b
        self.blend, self.clamp, self.clamp_factor = blend, bool(clamp), bool(clamp_factor)
        self.k = max(a.k, b.k)

    def __call__(self, pts):
        f = self.factor(pts)
        f = _clip01(f) if self.clamp_factor else f
        a, b = self.a(pts), self.b(pts)
        g = 1.0 - f
        if self.blend == "MIX":
            out = g * a + f * b
        elif self.blend == "MULTIPLY":
            out = a * (g + f * b)
        elif self.blend == "ADD":
            out = a + f * b
        elif self.blend == "SUBTRACT":
            out = a - f * b
        elif self.blend == "SCREEN":
            out = 1.0 - (g + f * (1.0 - b)) * (1.0 - a)
        elif self.blend == "DARKEN":
            out = g * a + f * np.minimum(a, b)
        elif self.blend == "LIGHTEN":
            out = g * a + f * np.maximum(a, b)
        else:
            out = g * a + f * np.abs(a - b)
        return _clip01(out) if self.clamp else out

    @property
    def constant(self):
        parts = [self.factor.constant, self.a.constant, self.b.constant]
        if any(p is None for p in parts):
            return None
        pts = Points(np.zeros(1, np.int64), np.ones((1, 3)) / 3, {})
        return self(pts)[0]


class Multiply(Expr):
    """The product of two expressions (a colour times a strength, a Vector Math Multiply)."""

    def __init__(self, a, b):
        self.a, self.b = a, b
        self.k = max(a.k, b.k)

    def __call__(self, pts):
        return self.a(pts) * self.b(pts)

    @property
    def constant(self):
        a, b = self.a.constant, self.b.constant
        return None if a is None or b is None else a * b


class Luminance(Expr):
    """A colour expression as a factor (k = 1): its Rec.709 luminance, as Blender converts a
    colour plugged into a float socket."""

    k = 1
    WEIGHTS = np.array([0.2126, 0.7152, 0.0722])

    def __init__(self, inner):
        self.inner = inner

    def __call__(self, pts):
        return (np.asarray(self.inner(pts)) @ self.WEIGHTS)[:, None]

    @property
    def constant(self):
        c = self.inner.constant
        return None if c is None else np.array([c @ self.WEIGHTS])


class Math(Expr):
    """Blender's Math node on factors (k = 1): MULTIPLY, ADD, SUBTRACT, MINIMUM, MAXIMUM,
    GREATER_THAN, LESS_THAN (1 or 0: an alpha-clip threshold built from nodes), ROUND."""

    OPS = ("MULTIPLY", "ADD", "SUBTRACT", "MINIMUM", "MAXIMUM", "GREATER_THAN", "LESS_THAN", "ROUND")
    k = 1

    def __init__(self, op, a, b, clamp=False):
        if op not in self.OPS:
            raise InputError(f"Math.op: expected one of {self.OPS}, got {op!r}")
        self.op, self.a, self.b, self.clamp = op, a, b, bool(clamp)

    def __call__(self, pts):
        a, b = self.a(pts), self.b(pts)
        out = {"MULTIPLY": lambda: a * b, "ADD": lambda: a + b, "SUBTRACT": lambda: a - b,
               "MINIMUM": lambda: np.minimum(a, b), "MAXIMUM": lambda: np.maximum(a, b),
               "GREATER_THAN": lambda: (a > b).astype(np.float64), "LESS_THAN": lambda: (a < b).astype(np.float64),
               "ROUND": lambda: np.floor(a + 0.5)}[self.op]()
        return _clip01(out) if self.clamp else out

    @property
    def constant(self):
        a, b = self.a.constant, self.b.constant
        if a is None or b is None:
            return None
        return self(Points(np.zeros(1, np.int64), np.ones((1, 3)) / 3, {}))[0]


class Fresnel(Expr):
    """What a thin dielectric pane of index ``ior`` lets through at one interface, per point:
    1 - F(cos), F the unpolarised Fresnel reflectance (exact dielectric formula), for the cosine
    the passing ray makes with the surface (``Points.cos``; 1 when none is given). k = 1."""

    k = 1

    def __init__(self, ior):
        self.ior = float(ior)

    def __call__(self, pts):
        cos = np.ones(len(pts.tri)) if pts.cos is None else np.clip(np.abs(pts.cos), 0.0, 1.0)
        return (1.0 - dielectric_fresnel(cos, self.ior))[:, None]


class NormalMap(Expr):
    """A tangent-space normal map (Blender's Normal Map node, Tangent space) as world normals.

    colour : the map's colour expression (a Non-Color image: n = 2 c - 1). strength : float
    (Blender mixes the geometric and the mapped normal by it). uv : the UV map key whose
    tangents the map uses; the per-corner coordinates 'tangent:<map>' (T, 3, 4: world tangent
    and the bitangent sign, Blender's MikkTSpace) and 'normal' (T, 3, 3: world corner normals)
    must be exported. Returns unit normals (N, 3).
    """

    def __init__(self, colour, strength=1.0, uv="uv:"):
        self.colour, self.strength, self.uv = colour, float(strength), uv
        self.k = 3

    def __call__(self, pts):
        tn = 2.0 * np.asarray(self.colour(pts), np.float64) - 1.0
        tan = pts.attribute("tangent:" + self.uv[3:])
        T, sign = tan[:, :3], np.where(tan[:, 3] < 0, -1.0, 1.0)
        N = pts.attribute("normal")
        N /= np.maximum(np.linalg.norm(N, axis=1, keepdims=True), 1e-300)
        T = T - np.einsum("ij,ij->i", T, N)[:, None] * N
        T /= np.maximum(np.linalg.norm(T, axis=1, keepdims=True), 1e-300)
        B = sign[:, None] * np.cross(N, T)
        n = tn[:, :1] * T + tn[:, 1:2] * B + tn[:, 2:3] * N
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
        if self.strength != 1.0:
            n = N + self.strength * (n - N)
            n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
        return n


def dielectric_fresnel(cos, ior):
    """(N,) unpolarised Fresnel reflectance of light arriving at ``cos`` (N,) from the outside of
    a dielectric of relative index ``ior`` (the same formula as Cycles' fresnel_dielectric_cos)."""
    c = np.abs(np.asarray(cos, np.float64))
    g2 = ior * ior - 1.0 + c * c
    g = np.sqrt(np.maximum(g2, 0.0))
    a = (g - c) / np.maximum(g + c, 1e-300)
    b = (c * (g + c) - 1.0) / np.maximum(c * (g - c) + 1.0, 1e-300)
    f = 0.5 * a * a * (1.0 + b * b)
    return np.where(g2 > 0, f, 1.0)


@dataclass
class Material:
    """One material's surface, each part an ``Expr`` (None: zero).

    albedo : (k=3) diffuse reflectance. emission : (k=3) emitted radiance. transmit : (k=3) the
    fraction of light a shadow or visibility ray keeps when it passes the surface (0: opaque;
    cut-out alpha, Transparent BSDF mixes, thin glass). alpha_clip : None, or the threshold: a
    point lets rays through wholly where its alpha (1 - transmit) is under it, else not at all
    (Blender's Alpha Clip). name : for messages.
    """

    name: str
    albedo: Expr | None = None
    emission: Expr | None = None
    transmit: Expr | None = None
    alpha_clip: float | None = None
    normal: Expr | None = None          # a NormalMap: shading normals for the direct light per texel

    @property
    def transparent(self) -> bool:
        if self.transmit is None:
            return False
        c = self.transmit.constant
        return c is None or float(np.max(c)) > 0.0

    @property
    def textured(self) -> bool:
        return any(e is not None and e.constant is None for e in (self.albedo, self.emission))

    def fallback(self):
        """(albedo (3,), emission (3,), transmit (3,)) with every image read as its mean colour
        (and glass at normal incidence): the material's one value where per-point evaluation
        is not possible."""
        pts = Points(np.zeros(1, np.int64), np.ones((1, 3)) / 3, {}, np.ones(1), approx=True)
        def val(e):
            return np.zeros(3) if e is None else np.broadcast_to(np.asarray(e(pts), np.float64)[0], (3,)).copy()
        return np.clip(val(self.albedo), 0, 1), np.maximum(val(self.emission), 0), np.clip(val(self.transmit), 0, 1)


def _zeros(n):
    return np.zeros((n, 3))


@dataclass
class SurfaceTextures:
    """Materials of a scene's triangles, evaluated per point.

    material : (T,) int, the index into ``materials`` of each triangle (-1: none, i.e. the
    scene's per-triangle reflectance and emission hold everywhere and nothing is transparent).
    materials : list of ``Material``. coords : {name: (T, 3, d) float} per-corner coordinates the
    expressions read ('uv:<map>', 'generated', 'object').
    """

    material: np.ndarray
    materials: list
    coords: dict = field(default_factory=dict)

    def __post_init__(self):
        self.material = np.ascontiguousarray(self.material, np.int64)
        T = len(self.material)
        if self.material.ndim != 1 or (T and self.material.max() >= len(self.materials)):
            raise InputError(f"SurfaceTextures.material: expected (T,) indices below {len(self.materials)}, "
                             f"got shape {self.material.shape} and max {self.material.max() if T else None}")
        for name, arr in self.coords.items():
            a = np.asarray(arr)
            if a.ndim != 3 or a.shape[:2] != (T, 3):
                raise InputError(f"SurfaceTextures.coords['{name}']: expected ({T}, 3, d), got {a.shape}")
        self.transparent_materials = np.array([m.transparent for m in self.materials], bool)

    @property
    def T(self):
        return len(self.material)

    def _groups(self, tri):
        mat = self.material[tri]
        for m in np.unique(mat):
            if m >= 0:
                yield int(m), np.flatnonzero(mat == m)

    def surface(self, tri, bary, reflectance, emission):
        """(albedo (N, 3), emission (N, 3)) at points ``tri`` (N,), ``bary`` (N, 3); triangles
        without a material (or parts a material leaves constant) take ``reflectance`` /
        ``emission`` (T, 3), the scene's own per-triangle values."""
        tri = np.asarray(tri, np.int64)
        albedo = np.array(reflectance[tri], np.float64)
        emit = np.array(emission[tri], np.float64)
        for m, sel in self._groups(tri):
            mat = self.materials[m]
            pts = Points(tri[sel], np.asarray(bary)[sel], self.coords)
            if mat.albedo is not None and mat.albedo.constant is None:
                albedo[sel] = np.clip(mat.albedo(pts), 0.0, 1.0)
            if mat.emission is not None and mat.emission.constant is None:
                emit[sel] = np.maximum(mat.emission(pts), 0.0)
        return albedo, emit

    def shading_normals(self, tri, bary, normals):
        """(N, 3) unit normals at points: a material's normal map where it has one, else
        ``normals`` (N, 3), the geometric ones. A mapped normal is kept on the geometric side."""
        tri = np.asarray(tri, np.int64)
        out = np.array(normals, np.float64)
        for m, sel in self._groups(tri):
            mat = self.materials[m]
            if mat.normal is None:
                continue
            n = mat.normal(Points(tri[sel], np.asarray(bary)[sel], self.coords))
            # Flip back to the side the geometric normal is on (a back-side sample, a mirror).
            flip = np.einsum("ij,ij->i", n, out[sel]) < 0
            n[flip] = n[flip] - 2 * np.einsum("ij,ij->i", n[flip], out[sel][flip])[:, None] * out[sel][flip]
            out[sel] = n
        return out

    @property
    def has_normal_maps(self) -> bool:
        return any(m.normal is not None for m in self.materials)

    def transmittance(self, tri, bary, cos):
        """(N, 3) fraction of light a ray keeps passing points ``tri``, ``bary`` at |cosine|
        ``cos`` (N,) to the surface: 0 for opaque materials; Alpha Clip gives 0 or 1."""
        tri = np.asarray(tri, np.int64)
        out = np.zeros((len(tri), 3))
        for m, sel in self._groups(tri):
            mat = self.materials[m]
            if not mat.transparent:
                continue
            pts = Points(tri[sel], np.asarray(bary)[sel], self.coords, np.asarray(cos)[sel])
            t = np.clip(np.broadcast_to(mat.transmit(pts), (sel.size, 3)), 0.0, 1.0)
            if mat.alpha_clip is not None:
                # Alpha Clip: alpha = 1 - transmit; under the threshold the point is not there.
                t = np.where((1.0 - t.mean(axis=1, keepdims=True)) < mat.alpha_clip, 1.0, 0.0) * np.ones(3)
            out[sel] = t
        return out

    def transparent_triangles(self):
        """(T,) bool: triangles whose material can let a ray through."""
        ok = self.material >= 0
        out = np.zeros(self.T, bool)
        out[ok] = self.transparent_materials[self.material[ok]]
        return out

    def triangle_means(self, scene, level=16, rows=None, seed=0):
        """(reflectance (T, 3), emission (T, 3), transmit (T, 3)): each triangle's mean over
        level^2 points, one at a random place in each cell of a level x level subdivision of it
        (stratified: a regular grid aliases with regular textures, bricks read 27 % dark).

        Only triangles whose material has a textured part are evaluated; the rest keep the scene's
        values (transmit 0 for opaque ones). rows : restrict to these triangles.
        """
        T = self.T
        refl, emit = np.array(scene.reflectance, np.float64), np.array(scene.emission, np.float64)
        trans = np.zeros((T, 3))
        # The level^2 cells of the subdivision, as barycentric corners (C, 3 corners, 2: u, v).
        i, j = np.meshgrid(np.arange(level), np.arange(level), indexing="ij")
        up = i + j < level
        cu = np.stack([np.c_[i[up], j[up]], np.c_[i[up] + 1, j[up]], np.c_[i[up], j[up] + 1]], 1)
        dn = i + j < level - 1
        cd = np.stack([np.c_[i[dn] + 1, j[dn]], np.c_[i[dn] + 1, j[dn] + 1], np.c_[i[dn], j[dn] + 1]], 1)
        cells = np.concatenate([cu, cd]).astype(np.float64) / level
        S = len(cells)
        rng = np.random.default_rng(seed)
        todo = np.arange(T) if rows is None else np.asarray(rows, np.int64)
        has = self.material[todo] >= 0
        todo = todo[has]
        textured = np.array([m.textured or m.transparent for m in self.materials], bool)
        todo = todo[textured[self.material[todo]]] if todo.size else todo
        per = max(1, 200_000 // S)
        for lo in range(0, todo.size, per):
            rows_k = todo[lo:lo + per]
            n = rows_k.size * S
            # A uniform random point in each cell (Turk's square-root mapping).
            r1, r2 = np.sqrt(rng.random(n)), rng.random(n)
            c = np.tile(cells, (rows_k.size, 1, 1))
            uv = (1 - r1)[:, None] * c[:, 0] + (r1 * (1 - r2))[:, None] * c[:, 1] + (r1 * r2)[:, None] * c[:, 2]
            b = np.c_[1.0 - uv.sum(axis=1), uv]
            tri = np.repeat(rows_k, S)
            a, e = self.surface(tri, b, scene.reflectance, scene.emission)
            t = self.transmittance(tri, b, np.ones(n))
            refl[rows_k] = a.reshape(-1, S, 3).mean(axis=1)
            emit[rows_k] = e.reshape(-1, S, 3).mean(axis=1)
            trans[rows_k] = t.reshape(-1, S, 3).mean(axis=1)
        return refl, emit, trans

    def take(self, rows):
        """The same materials for a scene whose triangle i is this one's ``rows[i]`` (a merged
        copy: its unmerged triangles keep their corners, so barycentrics carry over)."""
        rows = np.asarray(rows, np.int64)
        return SurfaceTextures(self.material[rows], self.materials, {k: np.asarray(v)[rows] for k, v in self.coords.items()})
