"""Gathering against shooting (Cohen, Chen, Wallace & Greenberg 1988), reproduced on our core.

Error of the displayed solution against wall-clock time for Jacobi, Gauss-Seidel, and shooting
with and without the ambient term, on the Cornell box and the computer room. The reference is a
direct solve on the same mesh and form factors (same seed, so identical F); the error is the
area-weighted relative RMS of the displayed incoming light H. Writes docs/gather_vs_shoot.png
and a table in docs/gather_vs_shoot.md.
"""

from __future__ import annotations

import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import core  # noqa: E402
from core import samples  # noqa: E402

RUNS = [("Jacobi", dict(method="jacobi")), ("Gauss-Seidel", dict(method="gauss_seidel")),
        ("shooting", dict(method="shooting", ambient=False)),
        ("shooting + ambient", dict(method="shooting", ambient=True))]


def curves(scene, base):
    ref = core.solve(scene, core.Settings(method="direct", **base))
    H_ref = ref.element_incoming.sum(axis=1)
    out = {}
    for label, extra in RUNS:
        pts = []

        def observe(t, tri, area, H):
            h = H.sum(axis=1)
            if len(h) == len(H_ref):
                err = np.sqrt(np.average((h - H_ref) ** 2, weights=area)) / np.average(H_ref, weights=area)
                pts.append((t, err))
        core.solve(scene, core.Settings(tolerance=1e-4, **base, **extra), observer=observe)
        out[label] = np.array(pts)
    return out


def main():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    scenes = {"Cornell box": samples.cornell_box_scene()[0],
              "computer room": samples.scene_from_objects(samples.computer_room())[0]}
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    lines = ["| scene | method | first display (s) | error then | time to 1 % error (s) |", "|---|---|---|---|---|"]
    for ax, (name, scene) in zip(axes, scenes.items()):
        base = dict(element_fraction=1 / 25, adaptive=False, seed=3)
        res = curves(scene, base)
        for label, c in res.items():
            ax.loglog(c[:, 0], np.maximum(c[:, 1], 1e-5), label=label, marker=".", ms=3)
            below = c[c[:, 1] < 0.01]
            lines.append(f"| {name} | {label} | {c[0, 0]:.2f} | {c[0, 1]:.3f} | "
                         f"{below[0, 0]:.2f} |" if len(below) else f"| {name} | {label} | {c[0, 0]:.2f} | {c[0, 1]:.3f} | - |")
        ax.set_title(name)
        ax.set_xlabel("seconds (form factors included)")
        ax.set_ylabel("relative RMS error of displayed H")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
    fig.tight_layout()
    here = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "docs")
    os.makedirs(here, exist_ok=True)
    fig.savefig(os.path.join(here, "gather_vs_shoot.png"), dpi=110)
    text = "\n".join(lines)
    with open(os.path.join(here, "gather_vs_shoot.md"), "w") as fh:
        fh.write("# Gathering against shooting\n\nMade by `bench/bench_gather_vs_shoot.py`.\n\n" + text + "\n")
    print(text)


if __name__ == "__main__":
    main()
