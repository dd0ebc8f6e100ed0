"""Emission only where there is room (sim.emission), through the World that app.builder builds.

References: a brute-force numpy pair check of the live particles (``world.arrays()``) for
overlap; the emission schedule t_emit <= t + h/2 (the first version's rule) for scenes whose
spawn points never collide; kinematics of a stream at one point (a particle at speed v clears
its predecessor's 2 r after ceil(2 r / (v h)) steps); the numpy ``release_reference`` for the
kernel's decisions; and bitwise repeat across thread counts.
"""
import math
import shutil

import numpy as np

from app.builder import build_world
from app.scene import load_scene
from tests.conftest import ROOT, SCENES, runtime_for

CHORD = ROOT / "assets" / "chord.wav"       # 2 s at 22,050 Hz: 86 frames of hop 512


def _stream_scene(tmp_path, name, count, radius, lo, hi, v, mapping="paper", gravity=(0.0, 0.0, 0.0)):
    text = f"""
[scene]
name = "{name}"
seed = 3
fps = 30
substeps = 4
precision = "f32"

[physics]
gravity = {list(gravity)}

[[particles]]
kind = "audio"
file = "chord.wav"
count = {count}
frame_size = 1024
hop = 512
mapping = "{mapping}"
emit = "stream"
radius = {radius}
position_min = {list(lo)}
position_max = {list(hi)}
velocity_min = {list(v)}
velocity_max = {list(v)}
"""
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    audio = tmp_path / "chord.wav"         # beside the scene: an asset path may not leave its folder
    if not audio.exists():
        shutil.copyfile(CHORD, audio)
    return path


def _world(scene_path, precision="f32", threads=None):
    scene = load_scene(scene_path)
    runtime_for("cpu", precision, threads=threads)
    world, init = build_world(scene)
    return scene, world, init


def _deepest_overlap(x, r, among=None):
    """Brute force: max over pairs (i, j), i != j, of (r_i + r_j - |x_i - x_j|) / min(r_i, r_j);
    with ``among``, only pairs with at least one particle in ``among``.  0 without overlap."""
    if len(x) < 2:
        return 0.0
    rows = np.arange(len(x)) if among is None else np.asarray(among)
    if rows.size == 0:
        return 0.0
    d = np.linalg.norm(x[rows, None, :] - x[None, :, :], axis=2)
    depth = (r[rows, None] + r[None, :] - d) / np.minimum(r[rows, None], r[None, :])
    depth[np.arange(rows.size), rows] = -np.inf                  # a particle with itself
    return max(0.0, float(depth.max()))


def test_stream_at_one_point_never_overlaps_and_all_particles_leave(tmp_path):
    # Reference: 100 particles drawn from 2 s of audio at one point, all at v = 1 m/s upward,
    # no gravity, h = 1/120 s: each clears the one before it (2 r = 4 cm, less the 0.5 % r
    # tolerance) after ceil(0.0399 / (v h)) = 5 steps, so the nozzle passes one per 5 steps
    # while the schedule asks for one per ~2.4 steps: a queue builds.  Every step the deepest
    # overlap (brute force) stays within the tolerance, and all 100 leave within
    # 5 steps each after the first.
    r, v = 0.02, 1.0
    path = _stream_scene(tmp_path, "point_stream", 100, r, (0.0, 0.1, 0.0), (0.0, 0.1, 0.0), (0.0, v, 0.0))
    scene, w, init = _world(path)
    tol = 0.005 * r
    steps_per_particle = math.ceil((2 * r - tol) / (v * w.h))
    assert steps_per_particle == 5
    first_due = int(np.ceil(init.emit_time[0] / w.h - 0.5))
    max_waiting, deepest = 0, 0.0
    for _ in range(first_due + 100 * steps_per_particle + 1):
        w.step()
        a = w.arrays()
        deepest = max(deepest, _deepest_overlap(a["x"], a["r"]))
        max_waiting = max(max_waiting, w.emitter.waiting_count())
    assert max_waiting > 20                       # the premise: emitted faster than they can leave
    assert deepest <= 0.005 + 1e-4, deepest       # tolerance (0.5 % r) plus f32 rounding of the gaps
    assert w.state.count() == 100 and w.emitter.waiting_count() == 0


def test_spawn_points_that_never_collide_release_on_schedule(tmp_path):
    # Reference: the schedule alone, live(step) = #{t_emit <= t + h/2} (the first version's
    # rule), and every particle exactly at its spawn point (no jitter) — when no two spawn
    # points are within 2 r (checked below: the premise) and nothing moves (v = 0, no gravity).
    path = _stream_scene(tmp_path, "sparse_stream", 60, 0.001, (-0.9, -0.9, -0.9), (0.9, 0.9, 0.9),
                         (0.0, 0.0, 0.0))
    scene, w, init = _world(path)
    assert _deepest_overlap(init.x, init.radius) == 0.0
    spawn = init.x.astype(np.float32).astype(np.float64)
    for s in range(250):                          # 2.08 s: past the clip's last frame
        w.step()
        due = int(np.searchsorted(init.emit_time, s * w.h + 0.5 * w.h, side="right"))
        assert w.state.count() == due, s
        assert w.emitter.waiting_count() == 0
    assert w.state.count() == 60
    np.testing.assert_array_equal(w.arrays()["x"], spawn)


def test_fountain_newly_emitted_particles_do_not_overlap():
    # Reference: brute-force overlap of each step's newly released particles with every live
    # particle at the end of that step (after the solver), on the shipped fountain for 24
    # frames (f32): the first version measured up to 1.99 r there (coincident spawn points);
    # with the room check the deepest must stay within 10 % r.
    scene = load_scene(SCENES / "fountain.toml")
    runtime_for("cpu", "f32")
    w, init = build_world(scene)
    deepest, released = 0.0, 0
    for _ in range(24 * scene.meta.substeps):
        before = w.state.count()
        w.step()
        a = w.arrays()
        released += len(a["x"]) - before
        deepest = max(deepest, _deepest_overlap(a["x"], a["r"], among=np.arange(before, len(a["x"]))))
    assert released > 1000                        # the stream did run
    assert deepest <= 0.10, deepest


def test_release_kernel_matches_the_reference_on_random_queues():
    # Reference: release_reference (numpy, plain loops) fed the kernel's own trial positions:
    # same new count and same positions, on random crowded nozzles (f64).
    runtime_for("cpu", "f64")
    import taichi as ti

    from sim.emission import Emitter, release_reference
    from sim.model import Model, State
    rng = np.random.default_rng(5)
    for _ in range(4):
        n, live, r = 120, 60, 0.02
        x = rng.uniform(-0.1, 0.1, (n, 3))
        radius = rng.uniform(0.5 * r, r, n)
        emit_time = np.concatenate([np.zeros(live), np.sort(rng.uniform(0.001, 0.002, n - live))])
        model, state = Model(n, ti.f64), State(n, ti.f64)
        model.load(radius, np.ones(n), emit_time)
        state.load(x, np.zeros((n, 3)), live)
        em = Emitter(n, model.real, emit_time, x, radius, tolerance=1e-4, box_lo=x - 0.05, box_hi=x + 0.05,
                     batch=40, h=0.01)
        em.release(state, model, time=0.0, h=0.01, step_index=1)
        nc = em.candidate_count[None]
        trial_x = em.trial_x.to_numpy()[:nc * em.trials].reshape(nc, em.trials, 3)
        count, x_ref = release_reference(x, radius, live, n, em.batch, 1e-4, trial_x)
        assert state.count() == count
        assert em.waiting_count() == n - count
        np.testing.assert_array_equal(state.particle_x.to_numpy()[:count], x_ref[:count])


def test_emission_repeats_bitwise_across_thread_counts(tmp_path):
    # Reference: bitwise repeat.  The kernel decides with an any-of per trial and a sequential
    # FIFO pass, never with a float atomic, so 1 and 2 threads give the same bytes.  A crowded
    # 6 cm nozzle (200 particles of r = 1 cm in 2 s) so that the jittered trials are used.
    path = _stream_scene(tmp_path, "crowded", 200, 0.01, (-0.03, 0.1, -0.03), (0.03, 0.16, 0.03), (0.0, 0.1, 0.0))
    runs = []
    for threads in (2, 1):
        scene, w, _ = _world(path, threads=threads)
        waiting = []
        for _ in range(60):
            w.step()
            waiting.append(w.emitter.waiting_count())
        runs.append((w.state.count(), waiting, w.arrays()["x"]))
    assert max(runs[0][1]) > 0                     # the premise: some were held back
    assert runs[0][0] == runs[1][0] and runs[0][1] == runs[1][1]
    np.testing.assert_array_equal(runs[0][2], runs[1][2])


def test_run_json_reports_particles_waiting(tmp_path):
    # Reference: DESIGN.md's run.json health series; one number per frame.
    import json

    from tests.test_cli import sandbox
    out = tmp_path / "out"
    p = sandbox("run", SCENES / "test_audio.toml", "--headless", "--frames", 3, "--out", out, "--no-png",
                "--arch", "cpu")
    assert p.returncode == 0, p.stderr
    series = json.loads((out / "run.json").read_text())["health_series"]
    assert len(series) == 3 and all(isinstance(h["emission_waiting"], int) and h["emission_waiting"] >= 0
                                    for h in series)
