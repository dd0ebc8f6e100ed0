"""Shared fixtures.

Arch handling: ``ti.init`` resets every field, so each test that needs Taichi asks for a
runtime through ``runtime_for(arch, precision)``; the Vulkan arch (Mesa lavapipe on this
CPU machine) is probed once in a subprocess and its cases skip with the reason where it is
absent.  Nothing here needs a GPU or a display.
"""
from __future__ import annotations

import functools
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCENES = ROOT / "scenes"


# The arch matrix: cpu and vulkan here; bench/gpu_check.sh sets SANDBOX_ARCHES=cpu,cuda on a GPU.
ARCH_MATRIX = [a for a in os.environ.get("SANDBOX_ARCHES", "cpu,vulkan").split(",") if a]


@functools.lru_cache(maxsize=None)
def arch_reason(arch: str) -> str | None:
    """None when ``arch`` starts here (probed in a subprocess), else why not."""
    if arch == "cpu":
        return None
    code = (f"import taichi as ti; ti.init(arch=ti.{arch}, log_level=ti.ERROR);"
            f"import sys; sys.exit(0 if ti.lang.impl.current_cfg().arch == ti.{arch} else 7)")
    try:
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    except subprocess.TimeoutExpired:
        return f"probing the {arch} arch timed out"
    if r.returncode == 0:
        return None
    hint = ("install mesa-vulkan-drivers libvulkan1 for lavapipe" if arch == "vulkan"
            else "needs an NVIDIA GPU (see bench/gpu_check.sh)")
    return (f"{arch} is absent ({hint}): "
            + (r.stderr.strip().splitlines() or ["taichi fell back to cpu"])[-1][:200])


def vulkan_reason() -> str | None:
    return arch_reason("vulkan")


def require_arch(arch: str) -> None:
    reason = arch_reason(arch)
    if reason:
        pytest.skip(reason)


def runtime_for(arch: str = "cpu", precision: str = "f64", threads: int | None = None):
    from sim import runtime
    require_arch(arch)
    return runtime.init(arch, precision, threads=threads)


def world_from_scene(scene_path, precision=None):
    """(scene, World) of a shipped scene as users run it, on the cpu at the scene's precision
    (or ``precision``)."""
    from app.builder import build_world
    from app.scene import load_scene
    scene = load_scene(scene_path)
    runtime_for("cpu", precision or scene.meta.precision)
    world, _ = build_world(scene)
    return scene, world


@pytest.fixture(params=ARCH_MATRIX)
def arch(request) -> str:
    """Arch matrix: cpu and vulkan (lavapipe) here, cpu and cuda on a GPU machine."""
    require_arch(request.param)
    return request.param


# ---------------------------------------------------------------------------- the default suite's budget
# CI runs the default suite on a 2-core machine with a cold kernel cache and must stay under
# 15 minutes (measured per test with `pytest -n 2 -v` and time stamps, 2026-12-16).  These
# tests run under `-m slow` (`make test-slow`) instead; each keeps a sibling in the default suite
# that covers the same code path more cheaply, named after the arrow.
SLOW_IN_DEFAULT_BUDGET = {
    "test_world_physics.py::test_calm_steps_skip_the_detection_with_the_same_bits":
        "test_inert_steps_are_skipped_with_the_same_bits (its World skips calm detections, bitwise against none skipped)",
    "test_colliders.py::test_toi_matches_reference": "test_ccd thin box [auto], test_tunnelling",
    "test_cli.py::test_bench_writes_json_per_arch": "sandbox bench is benchmark code; test_cli run tests",
    "test_cli.py::test_audio_shorter_than_the_video_is_muxed_whole": "test_video_export audio cut",
    "test_cli.py::test_video_export_has_every_frame": "test_video_export container matrix",
    "test_run_folder.py::test_signal_stops_at_a_frame_boundary_with_a_playable_video[SIGINT]": "[SIGTERM]",
    "test_run_folder.py::test_disk_full_mid_run_says_what_failed_and_leaves_no_temporary":
        "test_run_folder internal error (same exit path)",
    "test_emission.py::test_emission_repeats_bitwise_across_thread_counts": "test_world_solver determinism",
    "test_emission.py::test_run_json_reports_particles_waiting": "test_emission stream at one point (the queue)",
    "test_ccd.py::test_fast_particle_through_thin_box[on]": "[auto]",
    "test_ccd.py::test_fast_particle_through_thin_box[off]": "[auto]",
    "test_dynamics.py::test_wall_bounce_keeps_e_times_speed_at_50_radii_per_step[0.0]": "[0.5]",
    "test_dynamics.py::test_wall_bounce_keeps_e_times_speed_at_50_radii_per_step[1.0]": "[0.5]",
    "test_dynamics.py::test_free_fall_matches_exact_discrete_solution[f32]": "[f64], test_world_physics free fall",
    "test_impulses.py::test_vulkan_deterministic_across_runs[vulkan]": "test_arch vulkan vs cpu",
    "test_impulses.py::test_resting_column_settles": "test_world_physics stacks (through the World)",
    "test_impulses.py::test_elastic_gas_keeps_energy": "test_world_solver gas energy (through the World)",
    "test_impulses.py::test_linear_momentum_conserved[f32-1e-06]": "[f64-1e-12]",
    "test_impulses.py::test_two_body_head_on_matches_analytic[f32]": "[f64], test_world_physics head-on",
    "test_narrow_phase.py::test_collider_and_overflow_on_arch[vulkan]": "[cpu], test_narrow_phase_on_arch[vulkan]",
    "test_audio_reactive.py::test_brightness_binding_sets_the_colour_key_of_each_particle": "test_emitters bindings",
    "test_audio_reactive.py::test_audio_group_emits_its_spectrum_on_onsets": "test_params frame mapping",
    "test_audio_reactive.py::test_a_binding_reads_the_channel_it_names": "test_features channels",
    "test_audio_reactive.py::test_a_burst_larger_than_its_nozzle_never_spawns_particles_into_each_other":
        "test_emission room check",
    "test_audio_reactive.py::test_sandbox_live_from_a_file_writes_its_frames": "the live latency test",
    "test_audio_reactive.py::test_live_without_an_input_device_is_a_clear_exit_2": "the no-microphone test",
    "test_audio_reactive.py::test_a_bound_gravity_follows_the_binding_each_frame": "test_emitters bindings",
    # second pass, from `pytest -n 2 --durations=40` on the default suite (29.5 min, warm cache)
    "test_world_solver.py::test_momentum_conserved_by_particle_collisions[f32-1e-06]": "[f64] (251 s)",
    "test_shock.py::test_falling_stack_is_caught_by_the_speculative_reach": "test_shock falling column (169 s)",
    "test_shock.py::test_shock_pass_matches_sequential_reference[False]": "[True]",
    "test_tunnelling.py::test_fast_particle_bounces_off_a_thin_box[on]": "[auto]",
    "test_tunnelling.py::test_thin_box_is_tunnelled_with_ccd_off": "test_ccd thin box [auto]",
    "test_tunnelling.py::test_fast_particle_hits_a_resting_particle[off-False]": "[auto-True]",
    "test_video_export.py::test_explicit_fps_and_crf_reach_the_encoder": "test_video_export --every",
    "test_cli.py::test_sandbox_without_display_says_headless": "test_video_export webm with a display",
    "test_run_folder.py::test_force_clears_the_earlier_run_and_nothing_else": "test_run_folder refusals",
    "test_world_physics.py::test_free_fall_of_a_touching_lattice_f32": "the f64 lattice free fall",
    # issue 13 (reliability): each interrupted-and-resumed run is three sandbox processes
    "test_checkpoint.py::test_resume_after_a_signal_ends_bitwise_equal[SIGINT]": "[SIGTERM+video]",
    "test_window.py::test_a_reset_in_the_live_window_keeps_reading_the_same_source":
        "test_window::test_live_input_drives_the_window (the reset builds a second World: its kernels compile again)",
    # third pass, from `pytest -n 2 --durations=80` on the default suite (47.9 min under a load of 6-15,
    # 2026-12-17): the two longest calls that a cheaper default test covers
    "test_emission.py::test_fountain_newly_emitted_particles_do_not_overlap":
        "test_emission stream at one point never overlaps (brute force every step), release kernel vs "
        "reference (268 s: 48 steps of the shipped fountain, all particles read back every step)",
    "test_checkpoint.py::test_save_and_load_state_round_trip_in_process":
        "test_checkpoint resume [SIGTERM+video] (save_state / load_state end to end, bitwise; 194 s)",
    "test_window.py::test_orbit_pause_reset_and_screenshots_show_each_change":
        "test_window::test_window_opens_takes_screenshot_and_closes_on_escape, test_controls (its reset "
        "rebuilds the World: minutes of kernel compiles under load)",
    # fourth pass (2026-12-17, `pytest -n 2 --durations=25`, 33.5 min at load 2-4)
    "test_builder.py::test_a_reused_world_runs_bitwise_as_a_fresh_build_of_the_new_scene":
        "test_builder::test_reset_reuses_world_and_renderer_and_draws_frame_2_again_to_the_level "
        "(the same reuse path; 423 s: two f64 worlds stepped 12 frames, every figure compared)",
}


@pytest.hookimpl(tryfirst=True)          # before -m deselects: the marks must be on already
def pytest_collection_modifyitems(config, items):
    for item in items:
        key = f"{Path(item.fspath).name}::{item.name}"
        if key in SLOW_IN_DEFAULT_BUDGET:
            item.add_marker(pytest.mark.slow)


SMALL_RUN_FRAMES = 4


@pytest.fixture(scope="session")
def small_cpu_run(tmp_path_factory) -> Path:
    """One `sandbox run test_small.toml --frames 4 --arch cpu --threads 2` (PNGs, run.json,
    state.npz) shared by the tests that read a finished run: each `sandbox run` process spends
    tens of seconds loading kernels, whatever it then simulates.  Read it, never write into it
    (copy it first)."""
    out = tmp_path_factory.mktemp("small_cpu_run") / "o"
    p = subprocess.run([sys.executable, "-m", "app.cli", "run", str(SCENES / "test_small.toml"), "--frames",
                        str(SMALL_RUN_FRAMES), "--out", str(out), "--arch", "cpu", "--threads", "2"], cwd=ROOT,
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    return out


def signal_mid_run(args: list, ready, sig, seconds: float = 240, before_signal=None):
    """Start ``sandbox ARGS`` in a subprocess, wait until ``ready()`` (e.g. a frame file
    exists: the run is mid-way), call ``before_signal()`` if given, send ``sig``; returns
    (exit status, stderr).  The child is killed if anything fails on the way."""
    import time
    proc = subprocess.Popen([sys.executable, "-m", "app.cli", *map(str, args)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + seconds
        while not ready():
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, f"not ready within {seconds} s"
            time.sleep(0.05)
        if before_signal is not None:
            before_signal()
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return proc.returncode, err
