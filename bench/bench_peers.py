"""Peers on the same falling block: ours, LAMMPS's granular DEM, NVIDIA Warp's DEM example (cpu), MuJoCo.

    PYTHONPATH=. python bench/bench_peers.py [--scene scenes/bench/fall_1k.toml] [--seconds 0.4]
        [--peers lammps,warp,mujoco] [--lammps-threads 1,2] [--json FILE]

Each engine simulates the scene's block (positions, radius, mass from the scene) from rest for
``--seconds`` (it lands at ~0.25 s), and reports simulated seconds per wall second, particle-steps
per second and the deepest overlap it reached (fraction of r).  Peers are optional
(``pip install 'particle-sandbox[bench]'``); one that is not installed is skipped with the reason.

* **ours**: the scene as it ships (h = 1/120 s, 8 iterations, f32), run once to compile, rewound
  and run again, only ``World.step`` timed.
* **lammps**: PyPI ``lammps`` (its wheel links ``libmpi.so.12``: PyPI ``mpich`` installs it into
  the venv's ``lib/``, which is loaded here first, so no ``LD_LIBRARY_PATH`` is needed), units si,
  ``atom_style sphere``, ``pair_style gran/hooke`` (spring ``k_n``, normal dashpot
  ``m_eff gamma_n v_n``, friction ``xmu = 0``: frictionless), the domain's six walls as three
  ``fix wall/gran hooke`` plane pairs with the same ``k_n`` and a ``gamma_n`` for the same damping ratio against a wall
  (``m_eff = m`` there), ``fix nve/sphere``, ``fix gravity``; dt = t_collision / 20 (particle
  pair), neighbour skin 0.3 r, rebuilt when needed.  ``k_n`` is calibrated (one thread, deepest
  overlap recorded every step inside LAMMPS: ``compute pair/local dist`` and the walls) until the
  deepest overlap is within 3 % of ours (4 runs at most, bracketing the target once runs lie on both
  sides of it: a pile's overlap is not smooth in k; the run nearest it is kept, and where that is not
  within 3 % the comparison says so instead of calling the target met or missed); the calibrated
  input is then run again per OpenMP thread count (``-sf omp -pk omp N``) with nothing recorded,
  and only that ``run`` is timed.
* **warp**: ``warp.examples.core.example_dem``'s contact model (its ``contact_force``:
  spring ``k_n`` + dashpot ``k_d``, Coulomb friction, here 0: our spheres are frictionless) and its
  explicit integrator, on ``wp.HashGrid``, device ``cpu``; its hard-coded cohesion (lengths for its
  r = 0.1 scene) is left out.  Stiffness is calibrated so its deepest overlap equals ours (one
  run at a guess, deepest overlap ~ k^-1/2 for an impact, a second run at the corrected k); the
  dashpot gives the scene's restitution (damping ratio from ln e), dt = t_collision / 20.
* **mujoco**: every sphere a free body (condim 1: frictionless), floor and four walls as planes,
  at the scene's h and at MuJoCo's default 2 ms; its soft contacts are left at MuJoCo's defaults
  (not calibrated to our overlap).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def ours(scene, seconds: float) -> dict:
    """The run twice: the first compiles every kernel the landing needs (a kernel first called at
    the impact would otherwise compile inside the timed window), the second, rewound, is timed."""
    from app.session import Session
    s = Session(scene, arch="cpu", render=False)
    w = s.world
    steps = round(seconds / w.h)
    x0, v0 = s.initial.x.copy(), s.initial.v.copy()
    for _ in range(steps):
        w.step()
    w.rewind(x0, v0)
    deep, wall = 0.0, 0.0
    for _ in range(steps):
        t0 = time.perf_counter()
        w.step()
        wall += time.perf_counter() - t0
        deep = max(deep, w.contact_report()["penetration_max"])
    return {"engine": "ours (cpu, f32)", "particles": w.capacity, "dt": w.h, "steps": steps,
            "simulated_s_per_wall_s": steps * w.h / wall, "particle_steps_per_s": w.capacity * steps / wall,
            "deepest_overlap_r": deep}


def impact_stiffness(x0, radius, mass, lo_y, target_overlap) -> float:
    """A first guess: the block's bottom layer hitting the floor at sqrt(2 g h) stopped within the
    target overlap by a spring on the pair's reduced mass: delta = v sqrt(m_eff / k)."""
    v_hit = math.sqrt(2 * 9.81 * max(float(np.min(x0[:, 1])) - radius - lo_y, 1e-3))
    return mass / 2 * (v_hit / max(target_overlap * radius, 1e-9)) ** 2


def _miss(run, target) -> float:
    """How far a run's deepest overlap is from the target: |log(overlap / target)| (a run that
    never touched counts as infinitely far)."""
    d = run["deepest_overlap_r"]
    return abs(math.log(d / target)) if d > 0 else math.inf


def _next_stiffness(runs, target) -> float:
    """The next stiffness to try.  With a run on each side of the target (one too deep, one too
    shallow), interpolate between the nearest of each in log k, log overlap (or bisect in log k
    where those two disagree with a stiffer spring overlapping less: a pile's deepest overlap is
    set by which wedges form and is not a smooth function of k).  Else extrapolate from the last
    run: an impact's overlap goes as k^-1/2 (the first correction), later ones take the exponent
    from the last two runs (a pile pressed by its weight goes nearer k^-1)."""
    deep = [r for r in runs if r["deepest_overlap_r"] > target]
    shallow = [r for r in runs if 0 < r["deepest_overlap_r"] < target]
    if deep and shallow:
        a, b = (min(side, key=lambda r: _miss(r, target)) for side in (deep, shallow))
        (ka, da), (kb, db) = (a["k_n"], a["deepest_overlap_r"]), (b["k_n"], b["deepest_overlap_r"])
        same_side = len(runs) >= 3 and ((runs[-1]["deepest_overlap_r"] > target) == (runs[-2]["deepest_overlap_r"] > target))
        if kb > ka and not same_side:                      # a stiffer spring overlaps less: interpolate
            p = math.log(db / da) / math.log(kb / ka)
            return ka * (target / da) ** (1 / p)
        return math.sqrt(ka * kb)                          # (after two on one side: bisect, or it stalls)
    p = -0.5
    if len(runs) >= 2:
        (k1, d1), (k2, d2) = [(r["k_n"], r["deepest_overlap_r"]) for r in runs[-2:]]
        if k1 != k2 and d1 > 0 and d2 > 0:
            p = min(-0.2, max(-1.5, math.log(d2 / d1) / math.log(k2 / k1)))
    return runs[-1]["k_n"] * (runs[-1]["deepest_overlap_r"] / target) ** (-1 / p)


def calibrate(run, k, target, tries, tol=0.03) -> dict:
    """Run at stiffness ``k``, then correct it (``_next_stiffness``) until the deepest overlap is
    within ``tol`` of the target or ``tries`` runs were made.  Returns the run nearest the target,
    with ``calibrated`` (whether it is within ``tol``) and every run's k and overlap."""
    runs = [run(k)]
    while len(runs) < tries and runs[-1]["deepest_overlap_r"] > 0 and abs(runs[-1]["deepest_overlap_r"] / target - 1) > tol:
        runs.append(run(_next_stiffness(runs, target)))
    best = dict(min(runs, key=lambda r: _miss(r, target)))   # (a run that never touched ends the loop)
    best["calibrated"] = abs(best["deepest_overlap_r"] / target - 1) <= tol
    best["calibration"] = [{"k_n": r["k_n"], "deepest_overlap_r": r["deepest_overlap_r"]} for r in runs]
    return best


def damping_ratio(e: float) -> float:
    """A linear spring-dashpot's damping ratio whose coefficient of restitution is e."""
    ln_e = math.log(max(e, 1e-6))
    return -ln_e / math.sqrt(math.pi ** 2 + ln_e ** 2)


def load_lammps():
    """The lammps module, with mpich's libmpi.so.12 loaded first from the venv (PyPI ``mpich``) or
    the system (Debian ``libmpich12``) if the dynamic linker would not find it on its own."""
    import ctypes
    import os
    for d in (os.path.join(sys.prefix, "lib"), "/usr/lib/x86_64-linux-gnu"):
        lib = os.path.join(d, "libmpi.so.12")
        if os.path.exists(lib):
            ctypes.CDLL(lib, mode=ctypes.RTLD_GLOBAL)
            break
    import lammps
    return lammps


LAMMPS_SKIN = 0.3
"""Neighbour skin, in radii."""


def lammps_setup(lammps, x0, radius, mass, e, lo, hi, k_n, threads, g=9.81):
    """A LAMMPS instance holding spheres of one radius and mass at rest at ``x0`` in the box [lo, hi]:
    frictionless ``gran/hooke`` with a normal dashpot for restitution ``e``, the six walls as
    ``wall/gran hooke`` planes, ``nve/sphere``, gravity ``g`` along -y, dt = t_collision / 20.
    Returns (lmp, dt)."""
    zeta = damping_ratio(e)
    m_eff = mass / 2
    gamma_pair = 2 * zeta * math.sqrt(k_n / m_eff)       # LAMMPS's dashpot force is m_eff gamma_n v_n
    gamma_wall = 2 * zeta * math.sqrt(k_n / mass)        # against a wall m_eff = m: the same damping ratio
    t_c = math.pi / (math.sqrt(k_n / m_eff) * math.sqrt(1 - zeta ** 2))
    dt = t_c / 20
    lmp = lammps.lammps(cmdargs=["-log", "none", "-screen", "none", "-nocite", "-sf", "omp", "-pk", "omp", str(threads)])
    pad = 4 * radius
    box = " ".join(f"{lo[a] - pad} {hi[a] + pad}" for a in range(3))
    lmp.commands_string(f"""
units si
atom_style sphere
atom_modify map array
boundary f f f
newton off
comm_modify vel yes
region box block {box}
create_box 1 box
""")
    n = len(x0)
    lmp.create_atoms(n, list(range(1, n + 1)), [1] * n, np.ascontiguousarray(x0, dtype=np.float64).ravel().tolist())
    walls = "\n".join(f"fix w{a} all wall/gran hooke {k_n} NULL {gamma_wall} NULL 0.0 0 {a}plane {lo[i]} {hi[i]}"
                      for i, a in enumerate("xyz"))
    lmp.commands_string(f"""
set type 1 diameter {2 * radius}
set type 1 mass {mass}
velocity all set 0 0 0
pair_style gran/hooke {k_n} NULL {gamma_pair} NULL 0.0 0
pair_coeff * *
neighbor {LAMMPS_SKIN * radius} bin
neigh_modify delay 0 every 1 check yes
fix integrate all nve/sphere
fix gravity all gravity {g} vector 0 -1 0
{walls}
timestep {dt}
thermo 0
""")
    return lmp, dt


def lammps_run(lammps, x0, radius, mass, e, lo, hi, seconds, k_n, threads, record) -> dict:
    """One LAMMPS run of the block from rest; ``record``: the deepest overlap (pairs, the floor and
    the four side walls; the block never reaches the ceiling; fraction of r) every step, else
    nothing but the timed ``run``."""
    lmp, dt = lammps_setup(lammps, x0, radius, mass, e, lo, hi, k_n, threads)
    steps = int(round(seconds / dt))
    n = len(x0)
    lmp.command("run 0")                                   # setup (neighbour lists, threads) outside the timing
    if record:
        lmp.commands_string("""
compute pairs all pair/local dist
compute closest all reduce min c_pairs inputs local
compute low all reduce min x y z
compute high all reduce max x z
fix record all vector 1 c_closest c_low[1] c_low[2] c_low[3] c_high[1] c_high[2]
""")
    t0 = time.perf_counter()
    lmp.command(f"run {steps}")
    wall = time.perf_counter() - t0
    deep = None
    if record:
        a = np.array([[lmp.extract_fix("record", lammps.LMP_STYLE_GLOBAL, lammps.LMP_TYPE_ARRAY, i, j)
                       for j in range(6)] for i in range(steps)])
        depth = np.stack([2 * radius - a[:, 0], lo[0] + radius - a[:, 1], lo[1] + radius - a[:, 2],
                          lo[2] + radius - a[:, 3], a[:, 4] - hi[0] + radius, a[:, 5] - hi[2] + radius], axis=1)
        deep = float(depth.max()) / radius
    atoms = lmp.get_natoms()
    version = lmp.version()
    lmp.close()
    print(f"lammps: k_n {k_n:.4g}, {threads} thread(s), {steps} steps in {wall:.1f} s"
          + (f", deepest overlap {deep:.4g} r" if record else ""), file=sys.stderr, flush=True)
    return {"engine": f"lammps {version} gran/hooke (cpu, {threads} OpenMP thread{'s' if threads > 1 else ''})",
            "particles": n, "atoms_left": atoms, "dt": dt, "steps": steps, "k_n": k_n, "threads": threads,
            "simulated_s_per_wall_s": steps * dt / wall, "particle_steps_per_s": n * steps / wall,
            "deepest_overlap_r": deep}


def lammps_dem(x0, radius, mass, e, lo, hi, seconds, target_overlap, threads=(1, 2)) -> list[dict]:
    try:
        lammps = load_lammps()
    except (ImportError, OSError) as err:
        return [{"engine": "lammps", "skipped": f"lammps not usable ({err})"}]

    def run(k, n_threads=1, record=True):
        return lammps_run(lammps, x0, radius, mass, e, lo, hi, seconds, k, n_threads, record)
    try:
        cal = calibrate(run, impact_stiffness(x0, radius, mass, lo[1], target_overlap), target_overlap, tries=4)
    except Exception as err:          # lammps raises its own errors (lost atoms, a bad command) as Exception
        return [{"engine": "lammps", "skipped": f"lammps failed: {err}"}]
    rows = []
    for n in threads:                 # the calibrated input again, timed alone (nothing recorded)
        row = run(cal["k_n"], n, record=False)
        row["deepest_overlap_r"] = cal["deepest_overlap_r"]
        row["overlap_from"] = "the calibration run (1 thread, same input)"
        row["calibrated"] = cal["calibrated"]
        row["calibration"] = cal["calibration"]
        rows.append(row)
    return rows


def warp_dem(x0, radius, mass, e, lo_y, seconds, target_overlap) -> dict:
    try:
        import warp as wp
        from warp.examples.core.example_dem import contact_force
    except ImportError as err:
        return {"engine": "warp", "skipped": f"warp-lang not installed ({err})"}
    wp.config.quiet = True
    wp.init()

    @wp.kernel
    def forces(grid: wp.uint64, x: wp.array(dtype=wp.vec3), v: wp.array(dtype=wp.vec3), f: wp.array(dtype=wp.vec3),
               radius: float, k_n: float, k_d: float, deep: wp.array(dtype=float)):
        tid = wp.tid()
        i = wp.hash_grid_point_id(grid, tid)
        xi = x[i]
        vi = v[i]
        fi = wp.vec3()
        c = xi[1] - radius                                  # the floor (y = 0)
        if c < 0.0:
            fi = fi + contact_force(wp.vec3(0.0, 1.0, 0.0), vi, c, k_n, k_d, 0.0, 0.0)
            wp.atomic_max(deep, 0, -c / radius)
        for j in wp.hash_grid_query(grid, xi, radius * 2.0):
            if j != i:
                n = xi - x[j]
                d = wp.length(n)
                err = d - radius * 2.0
                if err < 0.0:
                    fi = fi + contact_force(n / d, vi - v[j], err, k_n, k_d, 0.0, 0.0)
                    wp.atomic_max(deep, 0, -err / radius)
        f[i] = fi

    @wp.kernel
    def integrate(x: wp.array(dtype=wp.vec3), v: wp.array(dtype=wp.vec3), f: wp.array(dtype=wp.vec3),
                  inv_mass: float, dt: float):
        tid = wp.tid()
        vn = v[tid] + (f[tid] * inv_mass + wp.vec3(0.0, -9.81, 0.0)) * dt
        v[tid] = vn
        x[tid] = x[tid] + vn * dt

    zeta = damping_ratio(e)
    m_eff = mass / 2

    def run(k_n):
        k_d = 2 * zeta * math.sqrt(k_n * m_eff)
        t_c = math.pi / math.sqrt(k_n / m_eff * (1 - zeta ** 2))
        dt = t_c / 20
        steps = int(round(seconds / dt))
        with wp.ScopedDevice("cpu"):
            x = wp.array(x0, dtype=wp.vec3)
            v = wp.zeros_like(x)
            f = wp.zeros_like(x)
            deep = wp.zeros(1, dtype=float)
            grid = wp.HashGrid(128, 128, 128)
            t0 = None
            for k in range(steps):
                if k == 10:                     # the first launches compile
                    wp.synchronize()
                    t0 = time.perf_counter()
                grid.build(x, radius * 2.0)
                wp.launch(forces, dim=len(x0), inputs=[grid.id, x, v, f, radius, k_n, k_d, deep])
                wp.launch(integrate, dim=len(x0), inputs=[x, v, f, 1.0 / mass, dt])
            wp.synchronize()
            wall = time.perf_counter() - t0
            return {"engine": "warp DEM example (cpu)", "particles": len(x0), "dt": dt, "steps": steps,
                    "k_n": k_n, "simulated_s_per_wall_s": (steps - 10) * dt / wall,
                    "particle_steps_per_s": len(x0) * (steps - 10) / wall,
                    "deepest_overlap_r": float(deep.numpy()[0])}
    return calibrate(run, impact_stiffness(x0, radius, mass, lo_y, target_overlap), target_overlap, tries=2)


MUJOCO_DEFAULT_DT = 0.002      # MuJoCo's own default timestep (its soft contacts are tuned for it)


def mujoco_run(x0, radius, mass, lo, hi, h, seconds) -> dict:
    try:
        import mujoco
    except ImportError as err:
        return {"engine": "mujoco", "skipped": f"mujoco not installed ({err})"}
    bodies = "\n".join(f'<body pos="{p[0]:.6f} {p[2]:.6f} {p[1]:.6f}"><freejoint/>'
                       f'<geom type="sphere" size="{radius}" mass="{mass}" condim="1"/></body>' for p in x0)
    # MuJoCo is z-up: our y is its z
    walls = (f'<geom type="plane" size="0 0 1" pos="0 0 0"/>'
             f'<geom type="plane" size="0 0 1" pos="{lo[0]} 0 0" zaxis="1 0 0"/>'
             f'<geom type="plane" size="0 0 1" pos="{hi[0]} 0 0" zaxis="-1 0 0"/>'
             f'<geom type="plane" size="0 0 1" pos="0 {lo[2]} 0" zaxis="0 1 0"/>'
             f'<geom type="plane" size="0 0 1" pos="0 {hi[2]} 0" zaxis="0 -1 0"/>')
    xml = (f'<mujoco><option timestep="{h}" gravity="0 0 -9.81"/><worldbody>{walls}{bodies}'
           f"</worldbody></mujoco>")
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    steps = int(round(seconds / h))
    deep = 0.0
    t0 = time.perf_counter()
    wall_steps = 0.0
    for _ in range(steps):
        s0 = time.perf_counter()
        mujoco.mj_step(model, data)
        wall_steps += time.perf_counter() - s0
        if data.ncon:
            deep = max(deep, float(-data.contact.dist[: data.ncon].min()) / radius)
    return {"engine": f"mujoco {mujoco.__version__} (cpu, 1 thread)", "particles": len(x0), "dt": h, "steps": steps,
            "simulated_s_per_wall_s": steps * h / wall_steps, "particle_steps_per_s": len(x0) * steps / wall_steps,
            "deepest_overlap_r": deep, "wall_s_total": time.perf_counter() - t0}


PEER_TARGETS = {"lammps": 10.0, "warp": 20.0}
"""Issue 12: at equal deepest overlap, ours simulates >= 10x the simulated seconds per wall second
of LAMMPS (its better thread count) and >= 20x those of Warp's DEM, same CPU, same run."""


def comparisons(rows) -> list[str]:
    """One line per calibrated peer: ours against its fastest row, with both deepest overlaps."""
    mine = next((r for r in rows if r["engine"].startswith("ours")), None)
    if mine is None:
        return []
    lines = [""]
    for peer, target in PEER_TARGETS.items():
        theirs = [r for r in rows if r["engine"].startswith(peer) and "skipped" not in r]
        if not theirs:
            continue
        best = max(theirs, key=lambda r: r["simulated_s_per_wall_s"])
        ratio = mine["simulated_s_per_wall_s"] / best["simulated_s_per_wall_s"]
        verdict = 'met' if ratio >= target else 'not met'
        if best.get("calibrated") is False:    # its overlap is not ours: the ratio is not at equal accuracy
            verdict = (f"not decided: its stiffness calibration ended {best['deepest_overlap_r'] / mine['deepest_overlap_r']:.2f}x "
                       f"from our deepest overlap")
        lines.append(f"- ours / {best['engine']}: **{ratio:.3g}x** the simulated seconds per wall second at deepest "
                     f"overlap {mine['deepest_overlap_r']:.3g} r (ours) vs {best['deepest_overlap_r']:.3g} r "
                     f"(target >= {target:g}x: {verdict})")
    return lines if len(lines) > 1 else []


def scene_spheres(scene):
    """(x0, radius, mass) of a scene of one particle group of one radius and one mass (what the
    peers model); SystemExit naming the scene's problem otherwise."""
    if len(scene.particles) != 1:
        raise SystemExit(f"{scene.meta.name}: the peers take one particle group, not {len(scene.particles)}")
    (group,) = scene.particles
    x0, radius, mass = group.positions, float(group.radii[0]), float(group.masses[0])
    if not (np.allclose(group.radii, radius) and np.allclose(group.masses, mass)):
        raise SystemExit(f"{scene.meta.name}: the peers take one radius and one mass")
    return x0, radius, mass


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scene", default="scenes/bench/fall_1k.toml")
    ap.add_argument("--seconds", type=float, default=0.4)
    ap.add_argument("--peers", default="lammps,warp,mujoco")
    ap.add_argument("--lammps-threads", default="1,2", help="OpenMP thread counts for LAMMPS's timed runs")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--target-overlap", type=float, default=None,
                    help="calibrate LAMMPS and Warp to this deepest overlap (fraction of r) instead of ours; ours is not run")
    args = ap.parse_args()
    from app.scene import load_scene
    from sim import runtime
    scene = load_scene(args.scene)
    if not args.target_overlap:
        runtime.init("cpu", scene.meta.precision)
    x0, radius, mass = scene_spheres(scene)
    rows = [] if args.target_overlap else [ours(scene, args.seconds)]
    target = args.target_overlap or rows[0]["deepest_overlap_r"]
    peers = [p.strip() for p in args.peers.split(",") if p.strip()]
    if "lammps" in peers:
        threads = tuple(int(t) for t in args.lammps_threads.split(","))
        rows += lammps_dem(x0, radius, mass, scene.physics.restitution, scene.domain.min, scene.domain.max,
                           args.seconds, target, threads)
    if "warp" in peers:
        rows.append(warp_dem(x0, radius, mass, scene.physics.restitution, scene.domain.min[1], args.seconds, target))
    if "mujoco" in peers:
        for h in (scene.meta.dt, MUJOCO_DEFAULT_DT):
            rows.append(mujoco_run(x0, radius, mass, scene.domain.min, scene.domain.max, h, args.seconds))
    print(f"{args.scene}: {len(x0)} particles, {args.seconds} s simulated from rest")
    print("| engine | dt s | steps | k_n N/m | simulated s / wall s | M particle-steps/s | deepest overlap r |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        if "skipped" in r:
            print(f"| {r['engine']} | skipped: {r['skipped']} | | | | | |")
            continue
        k = f"{r['k_n']:.4g}" if "k_n" in r else "—"
        print(f"| {r['engine']} | {r['dt']:.3g} | {r['steps']} | {k} | {r['simulated_s_per_wall_s']:.4g} | "
              f"{r['particle_steps_per_s'] / 1e6:.3g} | {r['deepest_overlap_r']:.3g} |")
    for line in comparisons(rows):
        print(line)
    if args.json:
        args.json.write_text(json.dumps({"scene": args.scene, "rows": rows}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
