"""Host round trips of a default step (the speed issue: "a default step makes no host read").

Counted by wrapping the Python-scope accessors of Taichi fields (``field[i]`` reads and
``to_numpy``) and the launch of every kernel that returns a value (the host waits for it) while
a World steps; writes from the host (``field[i] = v``) are launches, not waits for the device,
and are not counted.  The aim is 0.  What a default step still reads,
each once, is listed in ``REMAINING``; the test fails if a step reads more than those, so a new
round trip cannot creep in unnoticed.  (drop.toml has gravity, so its steps take one collision
pass; a recheck pass, ``WorldConfig.passes``, reads the gate and its solve's sweeps again.  Its
clusters are small enough for the serial union-find, which needs no hook-and-jump read.)
"""
import contextlib

import numpy as np

from tests.conftest import SCENES, runtime_for

# The reads a step still makes (each a single scalar), with where they are:
REMAINING = {
    "contact count and the inert gate after the narrow phase (overflow check; World._found)": 1,
    "hook-and-jump fixed point, once per batch of rounds (sim/clusters.py)": 1,
}
# No longer read: the sweeps a step of one collision pass used (``World.collision_sweeps`` reads them
# when asked; a recheck still reads each pass's, since they decide the next pass) and the live
# particle count (the clusters are built over the host's bound of it, ``World._live_bound``).


@contextlib.contextmanager
def count_reads():
    import sys

    import taichi  # noqa: F401  (loads the modules below)
    tf = sys.modules["taichi.lang.field"]    # ``taichi.lang.field`` the attribute is a function
    tm = sys.modules["taichi.lang.matrix"]
    tk = sys.modules["taichi.lang.kernel_impl"]
    calls = []
    patched = []
    for cls, name in ((tf.ScalarField, "__getitem__"), (tf.Field, "to_numpy"), (tm.MatrixField, "__getitem__"),
                      (tm.MatrixField, "to_numpy"), (tf.ScalarField, "to_numpy"), (tk.Kernel, "__call__")):
        orig = cls.__dict__.get(name)
        if orig is None:
            continue

        def wrapper(self, *a, _orig=orig, _name=name, **k):
            import traceback
            if _name == "__call__":
                if self.return_type:             # a launch without a return value: no wait
                    calls.append(f"the return value of {self.func.__name__}")
                return _orig(self, *a, **k)
            frame = traceback.extract_stack(limit=2)[0]
            calls.append(f"{_name} at {frame.filename.rsplit('/', 2)[-2]}/{frame.filename.rsplit('/', 1)[-1]}:"
                         f"{frame.lineno}")
            return _orig(self, *a, **k)
        setattr(cls, name, wrapper)
        patched.append((cls, name, orig))
    try:
        yield calls
    finally:
        for cls, name, orig in patched:
            setattr(cls, name, orig)


def test_default_step_host_reads():
    runtime_for("cpu", "f32")
    from app.builder import build_world
    from app.scene import load_scene
    scene = load_scene(SCENES / "drop.toml")
    w, _ = build_world(scene)
    for _ in range(3):                     # warm-up: compiles, first colouring / cluster builds
        w.step()
    steps = 4
    with count_reads() as calls:
        for _ in range(steps):
            w.step()
    per_step = len(calls) / steps
    print("host reads per step:", per_step, sorted(set(calls)))
    assert w.contact_last > 0 and "clusters" in w.enabled
    assert per_step <= sum(REMAINING.values()), (per_step, calls)
    assert not any("impulses.py" in c or "model.py" in c for c in calls), calls   # sweeps, live count: no read
    # a frame's reports are read once per frame, not per step: the cluster events of these
    # steps are still on the device until the frame's flush
    with count_reads() as calls:
        w.flush_events()
    assert len(calls) == 1
    assert len(w.cluster_events) == w.step_index
    assert np.all(np.diff(w.cluster_events.step.values) == 1)
