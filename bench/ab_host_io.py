"""The solver's parameters and the detection gate through kernel arguments and a kernel's
return value, against ``from_numpy`` / ``to_numpy`` as before 2026-12-23, in one process.

    PYTHONPATH=. python bench/ab_host_io.py SCENE [--skip S] [--frames F]

Two Worlds of the scene; before each World's frame the module's parameter writer and the
World's gate read are set to the old (field ``from_numpy`` of the values, ``to_numpy`` of the
gate, no host cache) or the new path.  ``skip`` frames untimed (the first compiles), then
``frames`` frames alternately, the order swapped every frame.  Prints the median ms/step of
each, their ratio, and whether the states agree bit for bit.  cpu arch, the scene's precision.
"""
import os, sys, time
from pathlib import Path
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import numpy as np, taichi as ti
from app.builder import build_world
from app.scene import load_scene
from sim import runtime
import sim.impulses as imp
import sim.world as W
from timing import scene_frames_args
args = scene_frames_args()
scene = load_scene(args.scene); skip, frames = args.skip, args.frames
runtime.init("cpu", scene.meta.precision)
sub = scene.meta.substeps
new_set, new_found = imp._set_parameters, W.World._found
def old_set(field, values, held):
    field.from_numpy(np.array(values, np.float64 if field.dtype == ti.f64 else np.float32))
    return None
def old_found(self):
    held = self.solver.contact_impulses.held
    W._gate_kernel(self.contacts, self.state, held, self.h, self._gate, self.grid.serial)
    found, live = (int(c) for c in self._gate.to_numpy())
    return found, live
def mode(k):
    imp._set_parameters = (old_set, new_set)[k]
    W.World._found = (old_found, new_found)[k]
worlds = [build_world(scene)[0] for _ in range(2)]
for _ in range(skip + 1):
    for k, w in enumerate(worlds):
        mode(k); w.advance(sub)
times = ([], [])
for f in range(frames):
    for k in ((0, 1) if f % 2 == 0 else (1, 0)):
        mode(k)
        t = time.perf_counter(); worlds[k].advance(sub); times[k].append((time.perf_counter() - t) / sub * 1e3)
same = all((getattr(worlds[0].state, n).to_numpy() == getattr(worlds[1].state, n).to_numpy()).all() for n in ("particle_x", "particle_v"))
a, b = (float(np.median(t)) for t in times)
print(f"{args.scene}: old {a:.2f} new {b:.2f} ms/step ratio {b/a:.3f} same {same} load {os.getloadavg()[0]:.2f}")
