"""The benchmark suite (app.bench_suite, app.bench_report, app.bench_cases) and `sandbox stress`.

Default suite: the report's shape from `sandbox bench --suite --quick` (never its speeds), the
Pareto logic on hand-made points, the analytic two-body answer, the shipped scaling scenes
against their generator, and World.rewind / reconfigure (what the sweep relies on).
``-m slow``: every stress case at the report's size, with the assertions of issue 12 (no
NaN/Inf, no particle centre through a wall, energy growth <= 1 % of the peak kinetic energy for
e <= 1, memory flat to 5 % over the long elastic run).
"""
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from app.bench_cases import PRIMARY_ERROR, STRESS_CASES, SWEEP_CASES, two_body_answer
from app.bench_report import STAGES, dominators, pareto_front

ROOT = Path(__file__).resolve().parents[1]


def sandbox(*args, timeout=600):
    return subprocess.run([sys.executable, "-m", "app.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=ROOT, timeout=timeout)


# ------------------------------------------------------------------ pure logic

def test_pareto_front_keeps_exactly_the_undominated_points():
    pts = [(1.0, 1.0), (2.0, 0.5), (3.0, 0.5), (0.5, 2.0), (2.5, 2.5), (1.0, 1.0)]
    # (3, .5) is beaten by (2, .5); (2.5, 2.5) by (1, 1); the two (1, 1) tie and dominate neither
    assert pareto_front(pts) == [0, 1, 3, 5]


def test_dominators_ignore_differences_inside_the_timing_noise():
    pts = [(1.0, 1e-3), (0.95, 1e-3), (0.5, 1e-3), (1.0, 0.95e-3), (1.0, 0.5e-3)]
    # 5 % faster or 5 % less error is noise (TIME_MARGIN = 0.9); twice as fast or half the error is not
    assert dominators(pts, 0) == [2, 4]


def test_dominators_weigh_time_against_the_spread_of_the_repeats():
    # with the repeats' times known, "faster" needs every repeat of the setting faster than every
    # repeat of point 0; "no more time" (for less error) compares the medians
    pts = [(1.0, 1e-3), (0.5, 1e-3), (0.5, 1e-3), (1.0, 0.5e-3), (1.1, 0.5e-3)]
    runs = [[0.8, 1.0, 1.2],
            [0.4, 0.5, 0.9],      # half the median time, but a repeat slower than point 0's fastest
            [0.45, 0.5, 0.55],    # every repeat faster: dominates
            [0.7, 1.0, 1.3],      # half the error at the same median time: dominates
            [0.9, 1.1, 1.2]]      # half the error, 1.1x the median time: no
    assert dominators(pts, 0, runs) == [2, 3]
    assert dominators(pts, 0, [None] * 5) == [1, 2, 3]      # unknown repeats: the medians alone


def test_two_body_answer_keeps_momentum_and_follows_newtons_restitution_law():
    m, v, e = (1e-3, 4e-3), (1.5, -0.5), 0.5
    v1, v2 = two_body_answer(m, v, e)
    assert m[0] * v1 + m[1] * v2 == pytest.approx(m[0] * v[0] + m[1] * v[1], rel=1e-15)
    assert v2 - v1 == pytest.approx(e * (v[0] - v[1]), rel=1e-15)


def test_every_sweep_case_names_its_pareto_error():
    assert set(PRIMARY_ERROR) == set(SWEEP_CASES)


def test_scaling_scenes_are_the_generators_output_at_their_nominal_sizes():
    p = subprocess.run([sys.executable, "bench/make_bench_scenes.py", "--check"], capture_output=True, text=True,
                       cwd=ROOT, timeout=120)
    assert p.returncode == 0, p.stderr
    counts = {line.split(":")[0]: int(line.split(": ")[1].split()[0].replace(",", "")) for line in p.stdout.splitlines()}
    nominal = {"1k": 1_000, "10k": 10_000, "100k": 100_000, "1m": 1_000_000}
    for name, n in counts.items():
        want = nominal[name.split("_")[1].split(".")[0]]
        assert abs(n - want) / want < 0.15, (name, n)      # a lattice rounds its side to whole particles


# ------------------------------------------------------------------ the peers (bench/bench_peers.py)

def _bench(name):
    """The script bench/NAME.py as a module."""
    import importlib.util
    spec = importlib.util.spec_from_file_location(name, ROOT / "bench" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _peers():
    return _bench("bench_peers")


def _lammps_or_skip(peers):
    """The lammps module, or a skip with the reason (the optional `bench` extra)."""
    try:
        lammps = peers.load_lammps()
        lammps.lammps(cmdargs=["-log", "none", "-screen", "none"]).close()
    except Exception as err:            # not installed, or libmpi.so.12 not found
        pytest.skip(f"lammps not usable: {err}")
    return lammps


@pytest.mark.parametrize("exponent", [-0.5, -0.8, -1.0])
def test_stiffness_calibration_reaches_the_target_overlap(exponent):
    """An impact's deepest overlap goes as k^-1/2 (the first correction is then exact); a pile
    pressed by its weight nearer k^-1: the later corrections fit the exponent from two runs."""
    peers = _peers()
    calls = []

    def run(k):
        calls.append(k)
        return {"k_n": k, "deepest_overlap_r": 0.04 * (k / 5e4) ** exponent}
    got = peers.calibrate(run, 1e5, 0.16, tries=4)
    assert got["deepest_overlap_r"] == pytest.approx(0.16, rel=0.03)
    assert len(calls) == len(got["calibration"]) <= (2 if exponent == -0.5 else 4)
    # a run that never touched (overlap 0) stops the calibration instead of dividing by it
    assert len(peers.calibrate(lambda k: {"k_n": k, "deepest_overlap_r": 0.0}, 1e5, 0.16, tries=4)["calibration"]) == 1


def test_stiffness_calibration_brackets_an_overlap_that_is_not_smooth_in_k():
    """A pile's deepest overlap is set by which wedges form: over a stiffness range it can rise with
    k.  The calibration then interpolates (or bisects) between the nearest runs on each side of the
    target, returns the run nearest it, and says whether that is within the tolerance; the
    comparison line does not call a target met or missed against a peer at another overlap."""
    peers = _peers()

    def wedgy(k):                        # falls as k^-0.9 with a 50 % bump near 9e5 (it rises there)
        x = math.log(k / 9e5)
        return {"k_n": k, "deepest_overlap_r": 0.03 * (3e5 / k) ** 0.9 * (1 + 0.5 * math.exp(-x * x / 0.05))}
    assert wedgy(8.4e5)["deepest_overlap_r"] > wedgy(6.6e5)["deepest_overlap_r"]    # not monotone
    for target in (0.0122, 0.02, 0.008):
        got = peers.calibrate(wedgy, 3e5, target, tries=6)
        assert got["calibrated"] and got["deepest_overlap_r"] == pytest.approx(target, rel=0.03), target
    short = peers.calibrate(wedgy, 3e5, 0.0122, tries=2)                        # stopped early
    nearest = min(short["calibration"], key=lambda c: abs(np.log(c["deepest_overlap_r"] / 0.0122)))
    assert short["deepest_overlap_r"] == nearest["deepest_overlap_r"]
    assert short["calibrated"] == (abs(nearest["deepest_overlap_r"] / 0.0122 - 1) <= 0.03)
    rows = [{"engine": "ours (cpu, f32)", "simulated_s_per_wall_s": 0.03, "deepest_overlap_r": 0.0122},
            {"engine": "lammps x (2 threads)", "simulated_s_per_wall_s": 0.021, "deepest_overlap_r": 0.029,
             "calibrated": False}]
    line = peers.comparisons(rows)[1]
    assert "not decided" in line and "met" not in line.replace("not decided", "")


def test_damping_ratio_gives_a_linear_dashpots_restitution():
    # a spring-dashpot's restitution: e = exp(-zeta pi / sqrt(1 - zeta^2))
    zeta = _peers().damping_ratio(0.1)
    assert np.exp(-zeta * np.pi / np.sqrt(1 - zeta ** 2)) == pytest.approx(0.1, rel=1e-12)


def test_peer_comparison_takes_each_peers_fastest_row_against_ours():
    rows = [{"engine": "ours (cpu, f32)", "simulated_s_per_wall_s": 0.6, "deepest_overlap_r": 0.16},
            {"engine": "lammps x (1 thread)", "simulated_s_per_wall_s": 0.1, "deepest_overlap_r": 0.16},
            {"engine": "lammps x (2 threads)", "simulated_s_per_wall_s": 0.01, "deepest_overlap_r": 0.16},
            {"engine": "warp", "skipped": "not installed"}]
    (blank, line) = _peers().comparisons(rows)
    assert "(1 thread)" in line and "**6x**" in line and "not met" in line


def test_lammps_peer_lands_the_block_at_the_calibrated_overlap():
    """LAMMPS (optional `bench` extra) on a 4^3 block dropped 5 cm: nothing lost through the
    wall/gran walls, and the calibration lands within 3 % of the asked-for deepest overlap."""
    peers = _peers()
    lammps = _lammps_or_skip(peers)
    r, m = 0.008, 1000 * 4 / 3 * np.pi * 0.008 ** 3
    g = np.arange(4) * 2.06 * r
    x0 = np.array([[a, 0.05 + b, c] for a in g for b in g for c in g])
    lo, hi = (-0.1, 0.0, -0.1), (0.2, 0.3, 0.2)

    def run(k):
        return peers.lammps_run(lammps, x0, r, m, 0.1, lo, hi, 0.15, k, 1, record=True)
    got = peers.calibrate(run, peers.impact_stiffness(x0, r, m, 0.0, 0.05), 0.05, tries=4)
    assert got["atoms_left"] == len(x0)
    assert got["deepest_overlap_r"] == pytest.approx(0.05, rel=0.03)
    zeta = peers.damping_ratio(0.1)             # t_c of a damped pair (m_eff = m / 2); dt = t_c / 20
    assert got["dt"] == pytest.approx(np.pi / (np.sqrt(got["k_n"] / (m / 2)) * np.sqrt(1 - zeta ** 2)) / 20, rel=1e-9)


def test_dem_pile_reference_falls_freely_then_comes_to_rest():
    """bench/pile_dem_reference.py (LAMMPS, optional `bench` extra) on a 4^3 block dropped 5 cm.
    Reference: in free fall every sphere has v = g t (velocity Verlet integrates a constant force
    exactly, so to rounding); after the landing (t = sqrt(2 h / g) ~ 0.1 s) the walls keep every
    sphere and the dashpots (damping ratio 0.59 for e = 0.1: an e-fold in ~1 ms at this k) bring the
    aligned block to rest standing in columns, so 0.9 s later nothing moves faster than 1 mm/s."""
    _lammps_or_skip(_peers())
    mod = _bench("pile_dem_reference")
    r, m, g = 0.008, 1000 * 4 / 3 * np.pi * 0.008 ** 3, 9.81
    s = np.arange(4) * 2.06 * r
    x0 = np.array([[a, 0.05 + r + b, c] for a in s for b in s for c in s]) + [0.03, 0.0, 0.03]
    doc = mod.settle(x0, r, m, 0.1, g, (0.0, 0.0, 0.0), (0.12, 0.3, 0.12), 1.0, 0.02, 2e3)
    rows = doc["rows"]
    falling = [row for row in rows if row["t"] < 0.09]
    assert len(falling) >= 3
    for row in falling:
        assert row["fastest"] == pytest.approx(g * row["t"], rel=1e-9)
        assert row["moving"] == len(x0) and row["ke_over_peak"] == 1.0
    assert all(row["atoms"] == len(x0) for row in rows)
    assert max(row["deepest_overlap_r"] for row in rows) > 0          # it landed
    assert rows[-1]["moving"] == 0 and rows[-1]["ke_over_peak"] < 1e-6


# ------------------------------------------------------------------ World.rewind / reconfigure

def _small_world():
    from sim import runtime
    from sim.world import World, WorldConfig
    runtime.init("cpu", "f64")
    r = 0.01
    g = np.arange(4) * 2.06 * r
    x = np.array([[a, 0.03 + b, c] for a in g for b in g for c in g])
    cfg = WorldConfig(dt=1 / 240, restitution=0.3, domain_min=(-0.1, 0, -0.1), domain_max=(0.2, 0.5, 0.2),
                      solver_mode="cluster")
    return World(cfg, x, np.zeros_like(x), np.full(len(x), r), np.full(len(x), 1e-3)), x


def _run(w, steps):
    for _ in range(steps):
        w.step()
    return w.arrays()["x"]


def test_rewind_and_reconfigure_round_trip_reproduce_a_run_bitwise():
    """The sweep runs every setting on one world: after other settings ran, rewinding and setting the
    first ones back must give the first run's bits (cpu, deterministic)."""
    w, x0 = _small_world()
    first = _run(w, 30)                    # lands on the floor at step ~15: contacts, warm start, shock pass
    base = {k: getattr(w.cfg, k) for k in w.RECONFIGURABLE}
    w.reconfigure(dt=1 / 480, solver_iterations=3, speculative_shell=0.25)
    w.rewind(x0, np.zeros_like(x0))
    other = _run(w, 30)
    assert w.h == 1 / 480 and not np.array_equal(other, first)
    w.reconfigure(**base)
    w.rewind(x0, np.zeros_like(x0))
    assert w.step_index == 0 and len(w.cluster_events) == 0
    assert np.array_equal(_run(w, 30), first)
    with pytest.raises(ValueError, match="restitution"):
        w.reconfigure(restitution=0.5)


@pytest.mark.slow
def test_reconfigured_world_steps_as_a_world_built_with_those_settings():
    from sim.world import World
    w, x0 = _small_world()
    w.reconfigure(dt=1 / 480, solver_iterations=3)
    w.rewind(x0, np.zeros_like(x0))
    got = _run(w, 40)
    import dataclasses
    fresh = World(dataclasses.replace(w.cfg), x0, np.zeros_like(x0), np.full(len(x0), 0.01), np.full(len(x0), 1e-3))
    assert np.array_equal(_run(fresh, 40), got)


# ------------------------------------------------------------------ the quick suite: shape, not speed

def test_quick_suite_writes_the_report_with_every_part(tmp_path):
    p = sandbox("bench", "--suite", "--quick", "--out", tmp_path, timeout=900)
    assert p.returncode == 0, p.stderr
    doc = json.loads((tmp_path / "suite.json").read_text())
    m = doc["machine"]
    assert m["cores"] >= 1 and m["cpu_model"] and m["commit"] and m["date"].endswith("UTC")
    scenes = {r["scene"]: r for r in doc["scaling"]}
    assert set(scenes) == {"fall_1k"}
    for r in scenes.values():
        assert r["steps"] == 4 * r["frames"] and r["ms_per_step"] > 0 and r["peak_rss"] > 0
        assert set(r["stage_ms"]) <= set(STAGES) and {"narrow_phase", "contact_impulses"} <= set(r["stage_ms"])
        assert r["particle_steps_per_s"] == pytest.approx(r["particles"] * r["steps"] / (r["ms_per_step"] * 1e-3 * r["steps"]))
    (sweep,) = doc["sweep"]
    assert sweep["case"] == "two_body" and {row["setting"] for row in sweep["rows"]} == {"default", "iterations 4",
                                                                                          "iterations 16"}
    for row in sweep["rows"]:
        assert row["cpu_s_per_simulated_s"] > 0 and row["errors"]["nonfinite"] == 0
        # two spheres, one contact: the impulse is exact to f32 rounding of the velocities (2^-23 relative)
        assert row["errors"]["velocity_error"] < 1e-6 and row["errors"]["momentum_error"] < 1e-6
    (stress,) = doc["stress"]
    assert stress["case"] == "coincident" and stress["nonfinite"] == 0 and stress["failure"] is None
    report = (tmp_path / "benchmarks_suite.md").read_text()
    for heading in ("## Scaling", "## Run time against error", "## Stress", "Machine: "):
        assert heading in report
    assert report.count("| fall_1k |") == 1 and "default:" in report
    for png in ("bench_scaling.png", "bench_pareto.png"):
        assert (tmp_path / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_bench_without_a_scene_or_suite_exits_2_with_one_line():
    p = sandbox("bench", timeout=60)
    assert p.returncode == 2 and p.stderr.strip() == "sandbox bench: a scene is required (or --suite)"
    p = sandbox("stress", "--case", "nope", timeout=60)
    assert p.returncode == 2 and p.stderr.strip().startswith("sandbox stress: --case: must be one of")


# ------------------------------------------------------------------ stress (slow)

@pytest.mark.slow
@pytest.mark.parametrize("case", STRESS_CASES)
def test_stress_case_finishes_without_nan_energy_or_memory_growth(case):
    from app.bench_suite import run_worker
    r = run_worker("stress", case=case, full=False)
    assert "error" not in r, r.get("error")
    assert r["failure"] is None, r["failure"]
    # no particle through a wall: its centre beyond it (resting heaps press surfaces a little past the
    # contact slop, 0.5 % r, into the floor: health's outside_domain counts those, which is not tunnelling)
    assert r["nonfinite"] == 0 and r["escaped"] == 0
    if r["energy_growth"] is not None and r["restitution"] <= 1.0:
        # impulses with e <= 1 take energy out or keep it; the bound is 1 % (of the peak KE here)
        assert r["energy_growth"] <= 0.01, r["energy_growth"]
    if case == "elastic_long":
        assert abs(r["rss_growth"]) <= 0.05, r["rss_samples"]          # the issue's ±5 %
    if case == "fast":
        assert r["checks"]["bullet_x_over_r"] < 0.0                     # bounced off the wall of particles at x = 0
    if case == "mass_ratio":
        assert r["checks"]["heavy_y_over_r"] > 1.5                      # still on the layer (centres at 1 r)
    if case in ("coincident", "one_cell"):
        assert r["final_deepest_overlap_r"] < r["deepest_overlap_r"]    # pushed apart, if slowly (0.01 r a step)
    if case == "emitter":
        assert r["live_particles"] > 0
