"""The software renderer of a base tree against this tree's, in one process, frames alternating
(block_100k at 960 x 540, cpu arch): per part (colours, occlusion grid, render) wall and CPU
medians, and how many pixels the two frames differ in.  One process because on a shared 2-core
machine the neighbour's load moves between separate runs.

    git worktree add /tmp/render_base 3db19e6        # the base tree (any commit)
    BASE_TREE=/tmp/render_base F=16 PYTHONPATH=. python bench/ab_render.py
"""
import os, sys, time, statistics, importlib.util
sys.path.insert(0, os.getcwd())
import taichi as ti
import app
from app.scene import load_scene
from app.session import Session
spec = importlib.util.spec_from_file_location("app.render_base", os.path.join(os.environ["BASE_TREE"], "app", "render.py"))
rb = importlib.util.module_from_spec(spec); sys.modules["app.render_base"] = rb; spec.loader.exec_module(rb)
import app.render as rn
s = Session(load_scene("scenes/bench/block_100k.toml"), arch="cpu", width=960, height=540, renderer="software")
w = s.world
lo, hi, radius = s._grid_box()
bg = s.scene.render.background
sets = {}
for name, m in (("base", rb), ("new", rn)):
    colors = m.ParticleColors(w.capacity); grid = m.OcclusionGrid(w.capacity, lo, hi, radius)
    r = m.Renderer(w.capacity, 960, 540, bg, colors, grid); r.set_scene(w.cfg.domain_min, w.cfg.domain_max, w.cfg.colliders)
    sets[name] = (colors, grid, r)
def frame(name):
    colors, grid, r = sets[name]
    t = [(time.perf_counter(), time.process_time())]
    colors.color(w.state, w.model, s.color_by, s._color_scale, None); ti.sync(); t.append((time.perf_counter(), time.process_time()))
    grid.update(w.state, w.model); ti.sync(); t.append((time.perf_counter(), time.process_time()))
    r.render(w.state, w.model, s.camera, s.scene_radius); ti.sync(); t.append((time.perf_counter(), time.process_time()))
    return [(1e3 * (b[0] - a[0]), 1e3 * (b[1] - a[1])) for a, b in zip(t, t[1:])], r.to_uint8()
imgs = {k: frame(k)[1] for k in sets}
import numpy as np
d = np.abs(imgs["base"].astype(int) - imgs["new"].astype(int))
print("image: max |diff|", d.max(), "pixels differing", int((d.max(-1) > 0).sum()))
res = {k: [] for k in sets}
F = int(os.environ.get("F", "16"))
for f in range(F):
    for k in (("base", "new") if f % 2 == 0 else ("new", "base")):
        res[k].append(frame(k)[0])
for k, rows in res.items():
    parts = list(zip(*rows))
    print(k, "  ".join(f"{n} wall {statistics.median(x[0] for x in p):.1f} cpu {statistics.median(x[1] for x in p):.1f}" for n, p in zip(("colors", "grid", "render"), parts)),
          f"| total wall {statistics.median(sum(x[0] for x in r) for r in rows):.1f} cpu {statistics.median(sum(x[1] for x in r) for r in rows):.1f}")
print(f"load {os.getloadavg()}")
