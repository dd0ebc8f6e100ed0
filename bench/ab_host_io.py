"""The solver's parameters and the detection gate through kernel arguments and a kernel's
return value, against ``from_numpy`` / ``to_numpy`` as before 2026-12-23, in one process.

    PYTHONPATH=. python bench/ab_host_io.py SCENE [--skip S] [--frames F]

Two Worlds of the scene; before each World's frame the module's parameter writer and the
World's gate read are set to the old (``from_numpy`` of the values, no host cache; ``to_numpy``
of the gate) or the new path.  ``skip`` frames untimed (the first compiles), then ``frames``
frames alternately, the order swapped every frame.  Prints the median ms/step of each, their
ratio, and whether the states agree bit for bit.  cpu arch, the scene's precision.
"""
import os
import sys
from pathlib import Path

sys.path.insert(0, os.environ.get("SANDBOX_TREE", str(Path(__file__).resolve().parents[1])))


def main() -> None:
    from timing import ab_line, alternate, scene_frames_args, start_scene
    a = scene_frames_args()
    import numpy as np
    import taichi as ti

    import sim.impulses as impulses
    import sim.world as world
    from app.builder import build_world
    scene = start_scene(a.scene)

    def old_set(field, values, held):
        field.from_numpy(np.array(values, np.float64 if field.dtype == ti.f64 else np.float32))
        return None

    def old_found(self, live=True):
        world._gate_kernel(self.contacts, self.state, self.solver.contact_impulses.held, self.h, self._gate,
                           self.grid.serial, 1)
        found, live = (int(c) for c in self._gate.to_numpy())
        return found, live

    paths = ((old_set, old_found), (impulses._set_parameters, world.World._found))

    def use(k):
        impulses._set_parameters, world.World._found = paths[k]
    worlds = [build_world(scene)[0] for _ in range(2)]
    times, same = alternate(worlds, scene.meta.substeps, a.skip, a.frames, before=use)
    use(1)
    print(ab_line(a, ("from_numpy/to_numpy", "kernel arguments/return value"), times, same))


if __name__ == "__main__":
    main()
