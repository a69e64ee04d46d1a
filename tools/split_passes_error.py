import sys, time, numpy as np
sys.path.insert(0, "/work/main")
from bench import bench_vs_cycles as B
from bench.cycles_bake import bake_diffuse
from core import lightmap as lm
import core
name = sys.argv[1]; q = sys.argv[2]
p = B.prepare(name)
names = list(p.objects.values())
cyc = {}
for part in ("DIRECT", "INDIRECT"):
    r = bake_diffuse(names, uv_map=B.UV_NAME, resolution=p.resolution, samples=4096, seed=5, max_bounces=64, diffuse_bounces=64, threads=2, passes=(part,))
    cyc[part] = r
sol = core.solve(p.scene, core.Settings.from_quality(q, diagonal=p.scene.diagonal))
def make(part):
    def f(sol, pts, nrm, part_=None, final_gather=False, direct_samples=None, triangles=None, uv=None, **kw):
        return core.incoming_at(sol, pts, nrm, part=part, final_gather=final_gather, direct_samples=direct_samples, triangles=triangles, uv=uv)
    return f
for part in ("DIRECT", "INDIRECT"):
    res = lm.bake_lightmaps(sol, p.scene, p.lm_settings, layout=p.layout, incoming=make(part.lower()))
    line = []
    for oid, n in p.objects.items():
        m = res.lightmaps[p.layout.object_atlas[oid]]
        mask = np.isin(m.kind, (lm.KIND_COVERED, lm.KIND_TOUCHED)) & cyc[part].masks[n]
        o, c = m.image[mask].mean(), cyc[part].images[n][mask].mean()
        line.append(f"{n} {o / max(c, 1e-12):.3f} ({c:.4f})")
    print(part, " ".join(line), flush=True)
