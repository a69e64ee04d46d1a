"""The two-level solver's form factors (element rows x patch columns, on demand or all), the
near-field detail, and the methods that solve on them: shooting, Gauss-Seidel, Jacobi, direct."""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from .. import formfactors as ffm
from .. import mesh as meshm
from .. import sampling
from .sides import _emits

# ``_normalise``: the most an enclosed patch's near receivers are scaled to close its column.
NEAR_SCALE_MAX = 2.0


class _FormFactors:
    """F (E_total, P) float32, columns computed on demand, rows added when elements split."""

    def __init__(self, scene, mesh, settings, caster, caster_all, rng, occl, progress, in_gap=None, lit_gap=None):
        self.scene, self.mesh, self.s = scene, mesh, settings
        self.caster, self.caster_all, self.rng, self.occl, self.progress = caster, caster_all, rng, occl, progress
        self.F = np.zeros((len(mesh.elements), len(mesh.patches)), np.float32)
        self.done = np.zeros(len(mesh.patches), bool)
        self.offset = 2e-5 * scene.diagonal
        self.rays = 0
        self.pairs_total = 0
        self.pairs_skipped = 0
        self.gain = None
        self.closed = np.zeros(len(mesh.patches), bool)
        self.seconds = 0.0
        self.closure = np.zeros(len(mesh.patches))
        self._gain_leaves = -1
        self._gained = np.zeros(len(mesh.patches), bool)
        em = _emits(scene)[mesh.patches.tri]
        self._emitting = em
        # Emitters, and patches inside a gap (seen from the room only through a slit, and as bright
        # as a light), take emitter_rays and the exact kernel: one far ray through a 1 cm slit
        # would make the light they pass on all or nothing.
        self._gap = np.zeros(len(em), bool) if in_gap is None else np.asarray(in_gap, bool)
        self._exact = em | self._gap
        # Receivers close to these take k-point integrals: emitters, and the pieces inside the
        # outline of an emitter in front (the ceiling over a light, the light's back).
        self._integrate = em | (np.zeros(len(em), bool) if lit_gap is None else np.asarray(lit_gap, bool))
        self.samples = np.where(self._exact, settings.emitter_rays, settings.rays_per_ff)

    def _side_id(self, cells):
        return 2 * cells.tri + (cells.side < 0)

    def _block(self, rows, cols):
        """Fill F[rows][:, cols] by the receiver-sampled kernel, in blocks of bounded size."""
        t0 = time.perf_counter()
        self._fill(rows, cols)
        self.seconds += time.perf_counter() - t0

    def _fill(self, rows, cols):
        for emitting in (True, False):
            cs_all = cols[self._emitting[cols] == emitting]
            # Every column at the element centres; emitters' columns then integrated over the
            # elements close to them (within 3 sums of radii), where direct light varies fastest.
            for S in np.unique(self.samples[cs_all]):
                cs = cs_all[self.samples[cs_all] == S]
                per = max(1, 2_000_000 // max(len(rows), 1))
                for lo in range(0, len(cs), per):
                    self._fill_block(rows, cs[lo:lo + per], int(S), 1)
            # Emitters and patches inside a lit gap: their near receivers are large against the
            # distance (a light 1 cm under a ceiling), so the centre alone is a poor quadrature.
            # A gap patch's receivers outside the gap see it through the slit only: centres do.
            k = max(1, int(self.s.direct_points))
            ex = cs_all[self._integrate[cs_all]]
            if k > 1 and ex.size:
                in_gap_rows = rows[self._gap[self.mesh.element_patch[rows]]]
                self._integrate_near(rows if emitting else in_gap_rows, ex, k)

    def _integrate_near(self, rows, cols, k):
        """Replace F[rows][:, cols] by k-point element integrals where element and patch are close."""
        el, pa = self.mesh.elements, self.mesh.patches
        r_e = np.linalg.norm(el.vertices[rows] - el.centroid[rows][:, None], axis=2).max(axis=1)
        r_p = np.linalg.norm(pa.vertices[cols] - pa.centroid[cols][:, None], axis=2).max(axis=1)
        d2 = np.sum((el.centroid[rows][:, None, :] - pa.centroid[cols][None, :, :]) ** 2, axis=2)
        near = d2 < (3.0 * (r_e[:, None] + r_p[None, :])) ** 2
        sub = np.flatnonzero(near.any(axis=1))
        for S in np.unique(self.samples[cols]):
            cs = np.flatnonzero(self.samples[cols] == S)
            rs = sub[near[np.ix_(sub, cs)].any(axis=1)]
            per = max(1, 2_000_000 // max(len(cs) * k, 1))
            for lo in range(0, len(rs), per):
                r = rs[lo:lo + per]
                old = self.F[np.ix_(rows[r], cols[cs])].copy()
                self._fill_block(rows[r], cols[cs], int(S), k)
                keep = ~near[np.ix_(r, cs)]
                block = self.F[np.ix_(rows[r], cols[cs])]
                block[keep] = old[keep]
                self.F[np.ix_(rows[r], cols[cs])] = block

    def _fill_block(self, rows, c, S, k):
        """F[rows][:, c]: the mean over k stratified points per element (the centre when k = 1)
        of the point-to-patch form factors, S visibility rays per pair in all (at least one per point)."""
        el, pa = self.mesh.elements, self.mesh.patches
        self.progress.check()
        check = None if self.occl is None else self.occl[self._side_id(el)[rows]][:, self._side_id(pa)[c]]
        self.pairs_total += len(rows) * len(c)
        if check is not None:
            self.pairs_skipped += int(check.size - np.count_nonzero(check))
        if k == 1:
            x, nx, ids = el.centroid[rows], el.normal[rows], rows
        else:
            uv = sampling.stratified_uv(k, len(rows), None, keys=rows.astype(np.uint64) + np.uint64(self.s.seed << 32))
            x = meshm.bary_to_points(el.vertices[rows], uv).reshape(-1, 3)
            nx = np.repeat(el.normal[rows], k, axis=0)
            ids = (rows[:, None] * k + np.arange(k)[None, :]).ravel() + (1 << 40)
            check = None if check is None else np.repeat(check, k, axis=0)
            S = max(1, -(-S // k))
        far = dict(far_ratio=self.s.far_ratio, far_rays=self.s.far_rays) if not self._exact[c].any() else {}
        F, rays = ffm.form_factor_block(x, nx, pa.vertices[c], pa.normal[c], S, check, self.caster, self.offset,
                                        self.rng, self.s.threads, row_ids=ids, col_ids=c, seed=self.s.seed, **far)
        if k > 1:
            F = F.reshape(len(rows), k, len(c)).mean(axis=1)
        self.rays += rays
        self.F[rows[:, None], c[None, :]] = F.astype(np.float32)

    def columns(self, cols):
        """Make sure columns ``cols`` are computed for every leaf element (and their gains)."""
        cols = np.asarray(cols)[~self.done[cols]]
        if cols.size:
            self._block(self.mesh.leaves, cols)
            self.done[cols] = True
            self._probe_closed(cols)
            self._normalise(cols)
            self._gain_columns(cols)

    def _probe_closed(self, cols, n_probe=128):
        """Mark enclosed patches (no probe ray escapes or meets a surface without elements)."""
        if not self.s.conserve_energy:
            return
        pa, mesh = self.mesh.patches, self.mesh
        # Probe points on the live part of each patch: random points in randomly chosen live leaves.
        leaves = mesh.leaves
        leaves = leaves[mesh.element_live[leaves]]
        order = np.argsort(mesh.element_patch[leaves], kind="stable")
        leaves = leaves[order]
        owner = mesh.element_patch[leaves]
        start = np.searchsorted(owner, cols)
        count = np.searchsorted(owner, cols, side="right") - start
        has = count > 0
        cols, start, count = cols[has], start[has], count[has]
        if cols.size == 0:
            return
        # Random numbers keyed by (seed, patch, probe), so a patch's verdict does not depend on
        # which batch computed it.
        reps = np.repeat(cols, n_probe)
        key = ((np.uint64(self.s.seed) * np.uint64(7_368_787) + reps.astype(np.uint64)) * np.uint64(1024)
               + np.tile(np.arange(n_probe, dtype=np.uint64), len(cols))) * np.uint64(8)
        r = [sampling.hash_uniform(key + np.uint64(k)) for k in range(5)]
        pick = leaves[np.repeat(start, n_probe) + np.minimum((r[0] * np.repeat(count, n_probe)).astype(np.int64),
                                                           np.repeat(count, n_probe) - 1)]
        uv = sampling.square_to_triangle(np.stack([r[1], r[2]], 1))[:, None, :]
        pts = meshm.bary_to_points(mesh.elements.vertices[pick], uv)[:, 0]
        frame = sampling.fixed_frames(pa.normal[reps])
        local = np.stack([np.sqrt(r[3]) * np.cos(2 * np.pi * r[4]), np.sqrt(r[3]) * np.sin(2 * np.pi * r[4]),
                          np.sqrt(1 - r[3])], 1)
        dirs = np.einsum("rk,rkd->rd", local, frame)
        hit, _, _, _, back = self.caster_all.intersect(pts + self.offset * pa.normal[reps], dirs, barycentrics=True)
        # Rays that meet the inside of a closed volume started from a buried spot: they do not
        # count. Any ray that escapes, or meets a side without elements from outside, opens it.
        side = mesh.side_lookup[2 * np.maximum(hit, 0) + back]
        lost = (hit < 0) | ((side < 0) & ~back)
        self.closed[cols] = ~lost.reshape(len(cols), n_probe).any(axis=1)

    def _normalise(self, cols):
        """Scale the columns of enclosed patches so all their power lands (sum_e A_e F_ep = A_p).

        The exact per-pair formula leaves quadrature error where receivers are large against
        their distance; in a closed room that error would be amplified by 1 / (1 - rho). Only the
        near-field entries are rescaled; open patches keep their computed columns, and so do
        patches inside a gap (a light 1 cm under a ceiling): their near receivers are integrated
        over points instead, and scaling them up put the missing power back into the gap, whose
        light then escaped into the room 3-5 % too bright (Cornell box walls against Cycles).
        """
        cols = cols[self.closed[cols]]
        if cols.size == 0:
            return
        leaves = self.mesh.leaves
        Fl = self.F[np.ix_(leaves, cols)].astype(np.float64)
        w = self.mesh.weight(leaves)
        area = self.mesh.patches.area[cols]
        # The missing (or extra) power is a near-field quadrature error: put it on the receivers
        # that see the patch at close range (F_ep > 0.05), not on the far walls.
        near = Fl > 0.05
        near_part = (w @ (Fl * near)) / area
        far_part = (w @ (Fl * ~near)) / area
        # At most NEAR_SCALE_MAX x: a centre's quadrature is not that far off (at most 1.8 x on the
        # Cornell box); a larger deficit is light that lands where the elements do not count it
        # (the boxes' bottoms over a table's edge, a tray's underside skipped as unlit), and
        # scaled onto the few near receivers it made the boxes beside a tray 2-100 x too bright.
        s_near = np.where(near_part > 0, (1.0 - far_part) / np.maximum(near_part, 1e-300), 1.0)
        ok = (near_part > 0) & (s_near > 0)
        bounded = s_near >= NEAR_SCALE_MAX
        s_near = np.minimum(s_near, NEAR_SCALE_MAX)
        Fl = np.where(near & ok[None, :], Fl * s_near[None, :], Fl)
        # What is left (no receiver close by, all far or too coarse to see it close; or the
        # near scale at its bound): the whole column is scaled.
        closure = (w @ Fl) / area
        whole = (~ok | bounded) & (closure > 0)
        Fl[:, whole] /= closure[whole]
        self.F[leaves[:, None], cols[None, :]] = Fl.astype(np.float32)

    def refresh_gain(self, leaves):
        """Recompute the patch-level gains of every computed column for the current leaves."""
        P = len(self.mesh.patches)
        if self.gain is None or self.gain.shape[1] != P or self._gain_leaves != len(leaves):
            self.gain = np.zeros((P, P, 3), np.float32)
            self.closure = np.zeros(P)
            self._gained = np.zeros(P, bool)
        self._gain_leaves = len(leaves)
        # Same leaves: only the columns computed since the last refresh need their gains.
        self._gain_columns(np.flatnonzero(self.done & ~self._gained))

    def sinks(self) -> np.ndarray:
        """(P,) bool: patches whose column is computed and lands on no element (closure 0)."""
        return self._gained & (self.closure <= 0)

    def _gain_columns(self, cols):
        """gain[p, q, c] = sum over q's elements e of (A_e / A_q) rho_e,c F_ep (stored by shooter p,
        so a shot reads one contiguous (P, 3) block); closure[p] =
        sum_e A_e F_ep / A_p, the fraction of p's power that lands on elements."""
        if cols.size == 0:
            return
        mesh, leaves = self.mesh, self.mesh.leaves
        P = len(mesh.patches)
        patch_of = mesh.element_patch[leaves]
        Fl = self.F[np.ix_(leaves, cols)].astype(np.float64)
        area = mesh.weight(leaves)
        rho = self.scene.reflectance[mesh.elements.tri[leaves]]
        w = area / mesh.patches.area[patch_of]
        # Per-patch sums of element rows: rows sorted by patch, then one reduceat per channel.
        order = np.argsort(patch_of, kind="stable")
        sorted_patch = patch_of[order]
        starts = np.flatnonzero(np.r_[True, sorted_patch[1:] != sorted_patch[:-1]])
        Fs = Fl[order]
        for c in range(3):
            g = np.zeros((P, len(cols)))
            g[sorted_patch[starts]] = np.add.reduceat((w * rho[:, c])[order, None] * Fs, starts, axis=0)
            self.gain[cols, :, c] = g.T
        self.closure[cols] = (area @ Fl) / mesh.patches.area[cols]
        self._gained[cols] = True

    def all_columns(self, report=None):
        todo = np.flatnonzero(~self.done)
        step = max(1, len(todo) // 20)
        for i in range(0, len(todo), step):
            self.columns(todo[i:i + step])
            if report:
                report(min(1.0, (i + step) / max(len(todo), 1)))

    def add_rows(self, new):
        """Grow F for new elements ``new`` and fill them for the columns already computed."""
        grow = len(self.mesh.elements) - self.F.shape[0]
        if grow > 0:
            self.F = np.concatenate([self.F, np.zeros((grow, self.F.shape[1]), np.float32)])
        cols = np.flatnonzero(self.done)
        if cols.size:
            self._block(np.asarray(new), cols)
            self._normalise(cols)

    def hemicube(self, report=None):
        """Fill all of F by hemicube rays from every leaf element (Cohen & Greenberg 1985)."""
        t0 = time.perf_counter()
        self._hemicube(report)
        self.seconds += time.perf_counter() - t0

    def _hemicube(self, report):
        mesh, el = self.mesh, self.mesh.elements
        dirs, w = ffm.hemicube_directions(self.s.hemicube_resolution)
        leaves = mesh.leaves
        per = max(1, 2_000_000 // len(dirs))
        P = len(mesh.patches)
        for lo in range(0, len(leaves), per):
            self.progress.check()
            rows = leaves[lo:lo + per]
            frames = sampling.random_frames(el.normal[rows], self.rng)
            world = np.einsum("ck,rkd->rcd", dirs, frames).reshape(-1, 3)
            org = np.repeat(el.centroid[rows] + self.offset * el.normal[rows], len(dirs), axis=0)
            hit, _, u, v, back = self.caster_all.intersect(org, world, barycentrics=True)
            self.rays += len(hit)
            wr = np.tile(w, len(rows))
            rr = np.repeat(np.arange(len(rows)), len(dirs))
            ok = hit >= 0
            key = np.full(len(hit), -1)
            side_idx = mesh.side_lookup[2 * hit[ok] + back[ok]]
            good = side_idx >= 0
            sel = np.flatnonzero(ok)[good]
            if sel.size:
                _, patch, _ = meshm.locate(mesh, side_idx[good], u[sel], v[sel])
                key[sel] = patch
            m = key >= 0
            block = np.zeros((len(rows), P))
            np.add.at(block, (rr[m], key[m]), wr[m])
            self.F[rows] = block.astype(np.float32)
            if report:
                report(min(1.0, (lo + per) / len(leaves)))
        self.done[:] = True


class _NearDetail:
    """The near-field correction of two-level radiosity: a receiver j close to patch p (within
    ``far_ratio`` of its radius, or with p crossing j's horizon) gets F_jp B~_jp instead of
    F_jp B_p, B~_jp the mean of p's element radiances weighted by w_je = A_e cos_j cos_e /
    (pi r^2 + A_e) r^-2 (each element's unoccluded share of p's light at j, the disk formula;
    F_jp keeps the patch's visibility). Far away the weights are uniform and B~ = B_p; close by
    the near elements dominate: the foot of a wall sees the dark edge of the floor beside it,
    not the floor patch's bright mean. The weights depend on geometry only and are kept.

    Emitters take part too, with what they reflect (the caller passes reflected radiance: the
    emission is uniform and would only cancel): the back of a light 1 cm under a ceiling reflects
    more than it emits, brightest in the middle of the gap; leaving emitters out put the ceiling
    there 3 % low.
    """

    def __init__(self, s, mesh, ffs, leaves):
        el, pa = mesh.elements, mesh.patches
        order, starts = mesh.members(leaves)
        x, nx = el.centroid[leaves], el.normal[leaves]
        A = mesh.weight(leaves)
        F = ffs.F if len(leaves) == ffs.F.shape[0] else ffs.F[leaves]
        use = np.flatnonzero(ffs.done)
        near = ffm.near_pairs(x, nx, pa.vertices[use], pa.centroid[use], s.far_ratio) & (F[:, use] > 0)
        self.blocks = []
        self.pairs = 0
        for j, p in enumerate(use):
            mem = order[starts[p]:starts[p + 1]]                 # leaf positions of p's elements
            if mem.size < 2:
                continue
            rows = np.flatnonzero(near[:, j])
            if rows.size == 0:
                continue
            w = ffm.element_weights(x[rows], nx[rows], x[mem], nx[mem], A[mem])
            ok = w.sum(axis=1) > 0
            if not ok.any():
                continue
            rows, w = rows[ok], w[ok].astype(np.float32)
            f = F[rows, p].astype(np.float64)
            self.blocks.append((p, rows, mem, w, f, A[rows] * f / max(float(np.sum(A[rows] * f)), 1e-300)))
            self.pairs += rows.size

    def correction(self, B_e, B_p):
        """(E_leaf, 3): sum over near pairs of F_jp (B~_jp - B_p), from element radiances B_e
        (E_leaf, 3) and patch means B_p (P, 3); per patch the power it moves sums to zero over its
        near receivers (the patch still sends A_p B_p in all, so a closed room stays a furnace)."""
        out = np.zeros_like(B_e)
        for p, rows, mem, w, f, share in self.blocks:
            dev = w @ B_e[mem] - B_p[p][None, :]
            out[rows] += f[:, None] * (dev - share @ dev)
        return out


def _display_H(s, mesh, ffs, H, shot, E_p, aggregate, refl_e, leaves, reached_only=False):
    """H at leaves (E_leaf, 3) as displayed: with the ambient term of what is still unshot.

    Cohen et al.'s (1988) ambient term, scaled by the fraction of shot power that landed on
    elements (``closure``), so an open scene does not get the closed-room estimate. Progressive
    displays add it everywhere (light has not reached most elements yet: that is what it
    estimates); the final result (``reached_only``) only where light has arrived, so a sealed
    room beside lit ground stays black.
    """
    out = H[leaves].copy()
    if s.ambient and s.method == "shooting":
        B = E_p + aggregate(refl_e(leaves) * H[leaves], leaves)
        unshot = B - shot          # signed: overshooting leaves negative unshot radiance
        A = mesh.patches.area
        rho = np.average(refl_e(leaves), axis=0, weights=mesh.weight(leaves) + 1e-300)
        done = ffs.done
        closure = float(np.average(ffs.closure[done], weights=A[done])) if done.any() else 1.0
        ambient = closure * (unshot * A[:, None]).sum(axis=0) / A.sum() / np.maximum(1.0 - closure * rho, 1e-3)
        # Only where light has already arrived: a sealed room beside lit surfaces stays black.
        reached = H[leaves].max(axis=1) > 0 if reached_only else np.ones(len(leaves), bool)
        out[reached] += ambient
        np.maximum(out, 0.0, out=out)     # negative unshot light (overshooting) never shows as negative
    return out


def _run_method(s, mesh, ffs, E_p, shot, H, H_lights, leaves, aggregate, refl_e, total_power, stats, pg, t0,
                watch=None):
    """Run the chosen solver from the current state; updates ``shot`` and ``H`` in place.

    State: ``shot`` (P, 3) radiance shot so far from each patch (for the gathering methods, the
    patch solution itself); H at leaves = H_lights + F shot. B = E_p + Agg(rho H) is each patch's
    current radiance and B - shot its unshot radiance.
    """
    P = len(mesh.patches)
    A = mesh.patches.area
    norm = max(total_power, 1e-300)
    ffs.refresh_gain(leaves)

    def power(x):
        return np.pi * np.abs(x).sum(axis=1) * A

    # Emission + first bounce of the lights per patch: the tolerance is a share of the power of
    # the patches whose light lands somewhere (``exchanged``).
    B_first = E_p + aggregate(refl_e(leaves) * H_lights[leaves], leaves)
    P_first = power(B_first)

    def exchanged():
        """The emitted-plus-lit power less that of the patches whose computed column lands on no
        element (``closure`` 0): a sunlit roof that sees only sky is left out, as the hierarchical
        solver leaves it out (its power was 17 x a test room's beside it, whose solve then
        stopped 4-5 % short). Columns not computed yet count: it changes only as columns come."""
        return max(norm - float(P_first[ffs.sinks()].sum()), 1e-300)

    def update_H():
        Fv = ffs.F if len(leaves) == ffs.F.shape[0] else ffs.F[leaves]    # no copy when unsplit
        H[leaves] = H_lights[leaves] + (Fv @ shot.astype(np.float32)).astype(np.float64)

    if s.method == "shooting":
        # Southwell: shoot the patch with the most unshot power; columns come in batches on demand.
        update_H()
        unshot = E_p + aggregate(refl_e(leaves) * H[leaves], leaves) - shot
        x_norm = exchanged()
        for it in range(s.max_iterations - stats.iterations):
            pw = power(unshot)
            total = float(pw.sum())
            if it % 16 == 0:
                stats.unshot_history.append(total / x_norm)
                stats.time_history.append(time.perf_counter() - t0)
                pg.report(0.1 + 0.85 * min(1.0, np.log(max(total / x_norm, s.tolerance)) / np.log(s.tolerance)),
                          f"shooting: unshot {total / x_norm:.2e}")
            if total <= s.tolerance * x_norm:
                stats.converged = True
                break
            if watch is not None and it % max(1, P // 20) == 0:
                update_H()
                watch(shot, H)
            p = int(np.argmax(pw))
            if not ffs.done[p]:
                # Compute p's column with the 15 next most powerful undone ones (amortised numpy).
                todo = np.flatnonzero(~ffs.done & (np.arange(P) != p))
                ffs.columns(np.r_[p, todo[np.argsort(-pw[todo], kind="stable")[:15]]])
                x_norm = exchanged()
            amount = s.overshoot * unshot[p]
            shot[p] += amount
            unshot[p] -= amount
            unshot += ffs.gain[p] * amount[None, :]
            stats.iterations += 1
        stats.residual = float(power(unshot).sum()) / x_norm
        update_H()
        if stats.converged or not s.fallback:
            return
        # Shooting stalls in closed rooms of very high albedo: finish with a direct solve (small
        # systems) or Gauss-Seidel from the current state, and say so.
        method = "direct" if P <= 4000 else "gauss_seidel"
        stats.warnings.append(f"shooting reached its bound of {s.max_iterations} shots at residual "
                              f"{stats.residual:.2e}; finished with {method}")
        s = replace(s, method=method, max_iterations=s.max_iterations + max(1000, s.max_iterations))

    # Gathering and direct solves need every column: K = Agg rho F at the patch level.
    ffs.all_columns(lambda f: pg.report(0.1 + 0.5 * f, "form factors"))
    K = np.ascontiguousarray(ffs.gain.transpose(2, 1, 0), dtype=np.float64)   # (3, P, P): K[c, q, p]
    Bp = B_first                                    # emission + first bounce of lights
    X = shot.copy() if shot.any() else Bp.copy()
    x_norm = exchanged()                            # (every column is computed now)

    def residual(X):
        R = Bp.T + np.einsum("cpq,qc->cp", K, X) - X.T
        return float(power(R.T).sum()) / x_norm

    if s.method == "direct":
        for c in range(3):
            X[:, c] = np.linalg.solve(np.eye(P) - K[c], Bp[:, c])
        stats.iterations += 1
    else:
        for it in range(s.max_iterations - stats.iterations):
            res = residual(X)
            stats.unshot_history.append(res)
            stats.time_history.append(time.perf_counter() - t0)
            pg.report(0.6 + 0.35 * min(1.0, np.log(max(res, s.tolerance)) / np.log(s.tolerance)),
                      f"{s.method}: residual {res:.2e}")
            if watch is not None:
                shot[:] = X
                update_H()
                watch(shot, H)
            if res <= s.tolerance:
                break
            if s.method == "jacobi":
                X = Bp + np.einsum("cpq,qc->pc", K, X)
            else:
                Kt = np.ascontiguousarray(K.transpose(1, 0, 2))    # (P, 3, P): row q of each channel
                for q in range(P):
                    X[q] = Bp[q] + np.einsum("cq,qc->c", Kt[q], X)
            stats.iterations += 1
    stats.residual = residual(X)
    stats.converged = stats.residual <= s.tolerance
    shot[:] = X
    update_H()
