"""``solve(scene) -> Solution``: mesh, form factors, solver, adaptive refinement, reconstruction.

The system is solved at the patch level and received at the element level (two-level radiosity,
Cohen et al. 1986): element j's incoming light is H_j = H_lights_j + sum_p F_jp B_p, with F_jp
the form factor from element j's centre to patch p (``formfactors.form_factor_block``) and B_p the
patch's outgoing radiance, B_p = E_p + (area-weighted mean over p's elements of rho_j H_j).
All four methods work on the same F: shooting (Southwell; Cohen, Chen, Wallace & Greenberg 1988)
computes its columns on demand, Jacobi / Gauss-Seidel (gathering) and the direct solve use them
all. Radiance is in Blender's emission units throughout; H = irradiance / pi. The hierarchical
solver (``core.hierarchy``) takes the same ``Settings`` and gives the same ``Solution``.

One stage per module:
  * ``settings``: ``Settings``, ``Stats``, ``estimate`` (the size of a solve before it allocates);
  * ``sides``: the triangle sides that take part, and the side pairs that need visibility rays;
  * ``gaps``: gaps with light in them, the sides behind cut along their outline, refined;
  * ``contacts``: elements split along contact lines;
  * ``twolevel``: the two-level form factors, the near-field detail, the four methods on them;
  * ``driver``: ``solve``, the stages in order with one progress callback and cancel flag.
"""

from .driver import solve
from .settings import AUTO_PAIRS, LUMA, METHODS, Cancelled, Settings, Stats, estimate

__all__ = ["solve", "estimate", "Settings", "Stats", "Cancelled", "METHODS", "AUTO_PAIRS", "LUMA"]
