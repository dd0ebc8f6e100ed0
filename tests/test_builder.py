"""A reload or reset that keeps the running World (app.builder.load_into_world).

Reference: a World built fresh for scene B.  The World built for scene A, stepped, its live
parameters and stage toggles moved as the panel moves them, then loaded with B, must from there
on be that fresh World: the same initial state, the same settings, and bitwise the same
positions, velocities, cluster events and health figures after every frame (f64, cpu: the
deterministic solver order), because it runs the same kernels on the same values.  Where B needs
other fields (another particle count, other radii, domain or gravity), the World is left as it
was and a new one is built.  Each World compiles its kernels anew, so the tests build as few as
they can.
"""
import dataclasses

import numpy as np

from tests.conftest import SCENES, runtime_for

SMALL = (SCENES / "test_small.toml").read_text()


def scene_from(tmp_path, name, text):
    from app.scene import load_scene
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return load_scene(path)


def test_a_reused_world_runs_bitwise_as_a_fresh_build_of_the_new_scene(tmp_path):
    runtime_for("cpu", "f64")
    from app.builder import build_world, load_into_world
    a = scene_from(tmp_path, "a", SMALL)
    b = scene_from(tmp_path, "b", SMALL.replace("seed = 7", "seed = 8").replace("substeps = 2", "substeps = 3")
                   .replace("restitution = 0.5", "restitution = 0.4"))
    world, built = build_world(a)
    for _ in range(10):                         # contacts, clusters, warm-start impulses in the buffers
        world.advance(2)
    x0 = world.state.particle_x.to_numpy()
    others = {"count": SMALL.replace("spacing = 0.05", "spacing = 0.06"),
              "radii": SMALL.replace("radius = 0.02", "radius = 0.021"),
              "gravity (the stage plan, the shock pass)": SMALL.replace("gravity = [0.0, -9.81", "gravity = [0.0, -5.0"),
              "domain": SMALL.replace("max = [0.5, 1.0, 0.5]", "max = [0.5, 1.2, 0.5]")}
    for what, text in others.items():
        assert load_into_world(world, built, scene_from(tmp_path, "other", text)) is None, what
        assert np.array_equal(world.state.particle_x.to_numpy(), x0), what      # untouched
    world.set_parameters(gravity=(0.0, -4.0, 0.0), restitution=0.9)      # the panel's sliders
    world.cfg = dataclasses.replace(world.cfg, solver_iterations=3)
    world.enabled.discard("contact_impulses")
    loaded = load_into_world(world, built, b)
    assert loaded is not None
    fresh, expected = build_world(b)
    for key in ("x", "v", "radius", "mass", "tag", "emit_time"):
        assert np.array_equal(getattr(loaded, key), getattr(expected, key)), key
    assert not np.array_equal(loaded.x, built.x)                         # another jitter: other particles
    for attr in ("cfg", "gravity", "restitution", "threshold", "wall_restitution", "enabled", "step_index",
                 "time", "position_limit", "max_push_speed", "slop", "margin", "max_radius"):
        assert getattr(world, attr) == getattr(fresh, attr), attr
    assert np.array_equal(world.colliders.collider_restitution.to_numpy(), fresh.colliders.collider_restitution.to_numpy())
    for frame in range(12):
        world.advance(b.meta.substeps)
        fresh.advance(b.meta.substeps)
        for f in ("particle_x", "particle_v"):
            assert np.array_equal(getattr(world.state, f).to_numpy(), getattr(fresh.state, f).to_numpy()), (frame, f)
        assert world.health() == fresh.health(), frame
    # the contact buffer keeps the capacity it grew to in scene A (a fresh one starts smaller)
    grown = ("contact_capacity", "contact_grows")
    assert {k: v for k, v in world.contact_report().items() if k not in grown} == \
        {k: v for k, v in fresh.contact_report().items() if k not in grown}
    assert world.cluster_report() == fresh.cluster_report()
    ours, theirs = world.cluster_events, fresh.cluster_events
    for column in ("step", "cluster_count", "cluster_largest", "histogram"):
        assert np.array_equal(getattr(ours, column).values, getattr(theirs, column).values), column


def test_reset_reuses_world_and_renderer_and_draws_frame_2_again_to_the_level(tmp_path):
    # Reference: the frame the session drew at frame 2 before the reset (r: the scene from frame 0).
    runtime_for("cpu", "f64")
    from app.session import Session
    a = scene_from(tmp_path, "a", SMALL)
    old = Session(a, reuse_runtime=True)
    for _ in range(2):
        old.advance_frame()
    before = old.draw()
    x_before = old.world.state.particle_x.to_numpy()
    for _ in range(3):
        old.advance_frame()
    reset = Session(a, reuse=old)
    reset.attach_renderer("software", reuse=old)
    assert reset.reused and reset.world is old.world and reset.renderer is old.renderer
    assert reset.frame_index == 0 and reset.world.step_index == 0
    for _ in range(2):
        reset.advance_frame()
    assert np.array_equal(reset.world.state.particle_x.to_numpy(), x_before)
    assert np.array_equal(reset.draw(), before)
