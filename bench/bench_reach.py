"""Cost of the speculative reach and the shock pass on a scene (docs/benchmarks.md).

    PYTHONPATH=. python bench/bench_reach.py SCENE STEPS REACH SHOCK     # e.g. dam_break.toml 40 1 1

Steps the scene through World on cpu with ``speculative_reach = REACH`` and the shock pass on
(SHOCK = 1) or off (0); prints the contact count of the last step, the shock pass's ms per
step and every stage's ms per step (the first 5 steps excluded).
"""
import dataclasses
import sys
import time

import taichi as ti

from app.builder import build_world
from app.scene import load_scene
from sim import runtime

scene = load_scene(sys.argv[1])
runtime.init('cpu', scene.meta.precision)
w, _ = build_world(scene)
reach = float(sys.argv[3])
w.cfg = dataclasses.replace(w.cfg, speculative_reach=reach)
if sys.argv[4] == "0":
    w.shock = None
tshock = [0.0]
if w.shock is not None:
    f = w.shock.velocities
    def timed(*a, **k):
        ti.sync()
        t = time.perf_counter()
        r = f(*a, **k)
        ti.sync()
        tshock[0] += time.perf_counter() - t
        return r

    w.shock.velocities = timed
steps = int(sys.argv[2])
for k in range(steps):
    w.step()
    if k == 4:
        w.reset_timers()
        tshock[0] = 0
ms = {k: round(v, 1) for k, v in w.stage_ms().items()}
print("reach", reach, "shock", sys.argv[4], "contacts", w.contact_last,
      "shock ms", round(1e3 * tshock[0] / (steps - 5), 2), ms, "total", round(sum(ms.values()), 1))
