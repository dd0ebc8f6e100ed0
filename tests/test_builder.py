"""A reload or reset that keeps the running World (app.builder.load_into_world).

Reference: a World built fresh for scene B.  The World built for scene A, stepped, its live
parameters and stage toggles moved as the panel moves them, then loaded with B, must from there
on be that fresh World: the same initial state, the same settings, and bitwise the same
positions, velocities, cluster events and health figures after every frame (f64, cpu: the
deterministic solver order), because it runs the same kernels on the same values.  That holds
for a B with fewer particles than the World's capacity, or more where the World was built with
headroom (the window's), and other radii: the slots past B's count are never live, and what the
World derives from the radii are kernel arguments; so does another gravity, domain box or
collider placement (fields and kernel arguments), colliders added or removed where the World
has room for them (the window's: their number is read from a field), and gravity turned off,
or on where the World has the shock pass's fields (built with gravity, or with headroom).
Where B needs other fields (more particles than the capacity, a domain more or less, another
count of colliders in a World without room, a first hull, gravity turned on in a World built
without it and without headroom), the World is left as it was and a new one is built.  A
scene that emits (the audio stream) loads its new schedule into the World's emitter the same
way, where its candidates fit the emitter's buffers.  Each World compiles its kernels anew, so
the tests build as few as they can.
"""
import dataclasses
import shutil

import numpy as np

from tests.conftest import SCENES, runtime_for

SMALL = (SCENES / "test_small.toml").read_text()
SPHERE = '\n[[colliders]]\nshape = "sphere"\ncenter = {center}\nradius = {radius}\n'
BOX = ('\n[[colliders]]\nshape = "box"\ncenter = [0.13, 0.2, 0.1]\nhalf_extents = [0.06, 0.14, 0.06]\n'
       'rotation = [0.0, 30.0, 10.0]\nrestitution = 0.2\n')
CAPSULE = '\n[[colliders]]\nshape = "capsule"\na = [-0.2, 0.1, -0.15]\nb = [-0.05, 0.15, -0.15]\nradius = 0.05\n'
STREAM = (SCENES / "test_audio.toml").read_text().replace('file = "../assets/chord.wav"', 'file = "chord.wav"')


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
    others = {"more particles than the capacity": SMALL.replace("min = [-0.2, 0.4", "min = [-0.3, 0.4"),
              "a collider (none built)": SMALL + SPHERE.format(center="[0.0, 0.2, 0.0]", radius=0.1)}
    for what, text in others.items():
        assert load_into_world(world, scene_from(tmp_path, "other", text)) is None, what
        assert np.array_equal(world.state.particle_x.to_numpy(), x0), what      # untouched
    world.set_parameters(gravity=(0.0, -4.0, 0.0), restitution=0.9)      # the panel's sliders
    world.cfg = dataclasses.replace(world.cfg, solver_iterations=3)
    world.enabled.discard("contact_impulses")
    loaded = load_into_world(world, b)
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


def test_a_world_with_headroom_takes_more_particles_of_other_radii_and_runs_bitwise_as_a_fresh_build(tmp_path):
    # The window builds its World with headroom (sim.world.headroom_capacity: 729 -> 1024 slots;
    # app.builder.COLLIDER_SLOTS: room for colliders, their number read from a field);
    # B has 810 particles of radius 21 mm instead of 729 of 20 mm, another gravity (its
    # direction too: the shock pass's up), a bigger domain, its sphere collider moved and
    # grown and a box and a capsule more, which the block lands on.  Reference: B built fresh,
    # with no headroom (its 810 slots, its count of colliders compiled in); the grid's budget is
    # the same for both (4 x 1024 cells).  Then A again, two colliders fewer: the World's own
    # first frames from its build again, bit for bit.  A hull where none was built (its test is
    # compiled in or not), and another count in a World built without room, still need a new
    # World.
    runtime_for("cpu", "f64")
    from app.builder import build_world, load_into_world
    a = scene_from(tmp_path, "a", SMALL + SPHERE.format(center="[0.0, 0.2, 0.0]", radius=0.1))
    b = scene_from(tmp_path, "b", SMALL.replace("max = [0.2, 0.8, 0.2]", "max = [0.25, 0.8, 0.2]")
                   .replace("radius = 0.02", "radius = 0.021").replace("seed = 7", "seed = 9")
                   .replace("gravity = [0.0, -9.81, 0.0]", "gravity = [0.5, -5.0, 0.0]")
                   .replace("max = [0.5, 1.0, 0.5]", "max = [0.6, 1.2, 0.5]")
                   + SPHERE.format(center="[0.05, 0.25, 0.0]", radius=0.12) + BOX + CAPSULE)
    world, built = build_world(a, headroom=True)
    assert world.particle_total == built.x.shape[0] == 729 and world.capacity == 1024
    first = []
    for _ in range(6):
        world.advance(2)
        first.append((world.state.particle_x.to_numpy(), world.state.particle_v.to_numpy()))
    x0 = world.state.particle_x.to_numpy()
    a_text = a.path.read_text()
    hull = '\n[[colliders]]\nshape = "convex"\npoints = [[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1]]\n'
    others = {"1,053 particles": a_text.replace("max = [0.2, 0.8, 0.2]", "max = [0.4, 0.8, 0.2]"),
              "a hull": a_text + hull, "no domain": a_text.replace("[domain]\nmin = [-0.5, 0.0, -0.5]\nmax = [0.5, 1.0, 0.5]\n", "")}
    assert "[domain]" not in others["no domain"]
    for what, text in others.items():
        assert load_into_world(world, scene_from(tmp_path, "c", text)) is None, what
        assert np.array_equal(world.state.particle_x.to_numpy(), x0), what       # untouched
    loaded = load_into_world(world, b)
    assert loaded is not None and loaded.x.shape[0] == 810 == world.particle_total == world.state.count()
    fresh, expected = build_world(b)
    assert fresh.capacity == 810 and world.grid.cell_budget == fresh.grid.cell_budget
    for key in ("x", "v", "radius", "mass"):
        assert np.array_equal(getattr(loaded, key), getattr(expected, key)), key
    for attr in ("cfg", "gravity", "up", "threshold", "max_push_speed", "slop", "margin", "max_radius", "min_radius",
                 "band_width", "cell_size_floor", "position_limit", "enabled"):
        assert getattr(world, attr) == getattr(fresh, attr), attr
    assert world.grid.cell_size_min == fresh.grid.cell_size_min
    assert world.colliders.dynamic and not fresh.colliders.dynamic and world.colliders.count == fresh.colliders.count == 4
    for f in ("collider_shape", "collider_a", "collider_b", "collider_radius", "collider_restitution"):
        assert np.array_equal(getattr(world.colliders, f).to_numpy()[:4], getattr(fresh.colliders, f).to_numpy()), f
    for frame in range(10):
        world.advance(b.meta.substeps)
        fresh.advance(b.meta.substeps)
        ours, theirs = world.arrays(), fresh.arrays()
        for key in ("x", "v", "m", "r"):
            assert np.array_equal(ours[key], theirs[key]), (frame, key)
        assert world.health() == fresh.health(), frame
    assert world.cluster_report() == fresh.cluster_report()
    assert world.contact_report()["contacts"] == fresh.contact_report()["contacts"] > 0
    contacts = world.contacts.contact_b.to_numpy()[: world.contacts.count()]
    assert set(contacts[contacts < 0].tolist()) == {-2, -3, -4}     # on the sphere, the box and the capsule
    assert load_into_world(world, a) is not None and world.colliders.count == 2     # two colliders fewer
    for frame, (x, v) in enumerate(first):
        world.advance(a.meta.substeps)
        assert np.array_equal(world.state.particle_x.to_numpy(), x), frame
        assert np.array_equal(world.state.particle_v.to_numpy(), v), frame
    x0 = fresh.state.particle_x.to_numpy()
    assert load_into_world(fresh, a) is None                 # B's World, no room: two colliders fewer
    assert np.array_equal(fresh.state.particle_x.to_numpy(), x0)


def test_gravity_turned_on_then_off_keeps_the_world_and_runs_bitwise_as_fresh_builds(tmp_path):
    # What a step does under gravity and without it is a host-side choice (Eq. 11 on velocities
    # and the shock pass, one collision pass; or the push-out on positions alone and up to 8
    # passes: sim.world.WorldConfig) plus a kernel argument, so a World can turn gravity on or
    # off in place where it has the shock pass's fields: the window's World (headroom) has
    # them without gravity too.  Reference: fresh builds of the two scenes (f64, cpu): after
    # each load the World must run bit for bit as the fresh one, with its settings, threshold
    # and stage reasons.  A World built without gravity and without headroom has no shock pass
    # and refuses gravity (a new World is built).
    runtime_for("cpu", "f64")
    from app.builder import build_world, load_into_world
    off_text = SMALL.replace("gravity = [0.0, -9.81, 0.0]", "gravity = [0.0, 0.0, 0.0]")
    a = scene_from(tmp_path, "a", off_text)
    on = scene_from(tmp_path, "on", SMALL.replace("seed = 7", "seed = 8"))
    off = scene_from(tmp_path, "off", off_text.replace("seed = 7", "seed = 9"))
    world, _ = build_world(a, headroom=True)
    assert world.shock is not None and not any(world.gravity)
    for _ in range(4):
        world.advance(2)
    for scene in (on, off):
        loaded = load_into_world(world, scene)
        assert loaded is not None, scene.path
        fresh, expected = build_world(scene)
        assert np.array_equal(loaded.x, expected.x)
        for attr in ("cfg", "gravity", "threshold", "enabled"):
            assert getattr(world, attr) == getattr(fresh, attr), (scene.path, attr)
        if any(fresh.gravity):
            assert world.up == fresh.up
        assert [(s.name, s.enabled, s.reason) for s in world.plan] == [(s.name, s.enabled, s.reason) for s in fresh.plan]
        for frame in range(8):
            world.advance(scene.meta.substeps)
            fresh.advance(scene.meta.substeps)
            ours, theirs = world.arrays(), fresh.arrays()
            for key in ("x", "v"):
                assert np.array_equal(ours[key], theirs[key]), (scene.path, frame, key)
        assert world.contact_report()["contacts"] == fresh.contact_report()["contacts"] > 0
    # ``fresh`` is the last scene's: built without gravity and without headroom, no shock pass
    assert fresh.shock is None and not fresh.takes_gravity((0.0, -9.81, 0.0))
    x0 = fresh.state.particle_x.to_numpy()
    assert load_into_world(fresh, on) is None
    assert np.array_equal(fresh.state.particle_x.to_numpy(), x0)        # untouched
    try:
        fresh.set_parameters(gravity=(0.0, -9.81, 0.0))
        raise AssertionError("gravity turned on without the shock pass's fields")
    except ValueError as e:
        assert "any_gravity" in str(e)


def test_an_emitting_world_takes_a_new_schedule_and_runs_bitwise_as_a_fresh_build(tmp_path):
    # The audio stream: 400 particles released over ~1.9 s through the room check (sim.emission).
    runtime_for("cpu", "f64")
    from app.builder import build_world, load_into_world
    shutil.copy(SCENES.parent / "assets" / "chord.wav", tmp_path)       # beside the scenes, as a user has it
    a = scene_from(tmp_path, "a", STREAM)
    b = scene_from(tmp_path, "b", STREAM.replace("seed = 2", "seed = 3")
                   .replace("velocity_max = [0.0, 4.0, 0.0]", "velocity_max = [0.3, 5.0, 0.0]")
                   .replace("[physics]", "[physics]\nrestitution = 0.4"))
    world, built = build_world(a)
    assert "emission" in world.enabled and world.emitter.batch * world.emitter.trials == world.emitter.trial_slots
    for _ in range(8):                          # emitted particles, contacts and impulses in the buffers
        world.advance(2)
    assert 0 < world.state.count() < world.capacity
    x0, count0 = world.state.particle_x.to_numpy(), world.state.count()
    emit0 = world.emit_time.copy()
    # h = 0.2 s makes ~40 particles due a step: more candidates than the emitter's 16-slot batch
    # holds, so its buffers (Taichi fields, sized at build) would have to grow
    others = {"count": STREAM.replace("count = 400", "count = 401"),
              "a bigger batch": STREAM.replace("fps = 30", "fps = 5").replace("substeps = 2", "substeps = 1"),
              "nothing emitted later": STREAM.replace('emit = "stream"', 'emit = "start"')}
    for what, text in others.items():
        assert load_into_world(world, scene_from(tmp_path, "other", text)) is None, what
        assert np.array_equal(world.state.particle_x.to_numpy(), x0) and world.state.count() == count0, what
        assert np.array_equal(world.emit_time, emit0) and np.shares_memory(world.emitter.emit_time, world.emit_time), what
    loaded = load_into_world(world, b)
    assert loaded is not None
    fresh, expected = build_world(b)
    for key in ("x", "v", "emit_time", "nozzle_lo", "nozzle_hi"):
        assert np.array_equal(getattr(loaded, key), getattr(expected, key)), key
    assert not np.array_equal(loaded.v, built.v)
    for attr in ("batch", "trials", "initial", "recheck_from", "tolerance", "r_max"):
        assert getattr(world.emitter, attr) == getattr(fresh.emitter, attr), attr
    for f in ("spawn_x", "box_lo", "box_hi"):
        assert np.array_equal(getattr(world.emitter, f).to_numpy(), getattr(fresh.emitter, f).to_numpy()), f
    assert np.array_equal(world.emitter.emit_time, fresh.emitter.emit_time)
    assert world.state.count() == fresh.state.count()
    for frame in range(10):
        world.advance(b.meta.substeps)
        fresh.advance(b.meta.substeps)
        assert world.state.count() == fresh.state.count(), frame
        for f in ("particle_x", "particle_v"):
            assert np.array_equal(getattr(world.state, f).to_numpy(), getattr(fresh.state, f).to_numpy()), (frame, f)
        assert world.health() == fresh.health(), frame
    assert world.state.count() > count0 // 2          # the stream ran: particles entered after the load
    assert world.cluster_report() == fresh.cluster_report()


def test_an_emitting_world_with_headroom_takes_a_longer_schedule_and_runs_bitwise_as_a_fresh_build(tmp_path):
    # The audio stream with 450 particles instead of 400, loaded into a World the window built
    # for 400 (1,024 slots): the emitter takes the longer schedule, padded to its slots at
    # t = inf.  Reference: the 450-particle stream built fresh (450 slots).
    runtime_for("cpu", "f64")
    from app.builder import build_world, load_into_world
    shutil.copy(SCENES.parent / "assets" / "chord.wav", tmp_path)
    a = scene_from(tmp_path, "a", STREAM)
    b = scene_from(tmp_path, "b", STREAM.replace("count = 400", "count = 450").replace("seed = 2", "seed = 3"))
    world, _ = build_world(a, headroom=True)
    assert world.capacity == 1024 and world.particle_total == 400
    for _ in range(6):
        world.advance(2)
    assert load_into_world(world, b) is not None and world.particle_total == 450
    fresh, _ = build_world(b)
    for attr in ("batch", "trials", "initial", "recheck_from", "tolerance", "r_max"):
        assert getattr(world.emitter, attr) == getattr(fresh.emitter, attr), attr
    assert np.all(np.isinf(world.emit_time[450:]))           # the headroom is never due
    for frame in range(12):
        world.advance(b.meta.substeps)
        fresh.advance(b.meta.substeps)
        assert world.state.count() == fresh.state.count(), frame
        ours, theirs = world.arrays(), fresh.arrays()
        for key in ("x", "v", "m", "r"):
            assert np.array_equal(ours[key], theirs[key]), (frame, key)
    assert world.state.count() > 50                          # the stream ran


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
