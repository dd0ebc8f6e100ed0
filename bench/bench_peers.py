"""Peers on the same falling block: ours, NVIDIA Warp's DEM example (cpu) and MuJoCo.

    PYTHONPATH=. python bench/bench_peers.py [--scene scenes/bench/fall_1k.toml] [--seconds 0.4]
        [--peers warp,mujoco] [--json FILE]

Each engine simulates the scene's block (positions, radius, mass from the scene) from rest for
``--seconds`` (it lands at ~0.25 s), and reports simulated seconds per wall second, particle-steps
per second and the deepest overlap it reached (fraction of r).  Peers are optional
(``pip install 'particle-sandbox[bench]'``); one that is not installed is skipped with the reason.

* **ours**: the scene as it ships (h = 1/120 s, 8 iterations, f32), run once to compile, rewound
  and run again, only ``World.step`` timed.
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


def warp_dem(x0, radius, mass, e, seconds, target_overlap) -> dict:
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

    ln_e = math.log(max(e, 1e-6))
    zeta = -ln_e / math.sqrt(math.pi ** 2 + ln_e ** 2)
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
    # a first guess: the impact at 2.4 m/s stopped within the target overlap, delta = v sqrt(m_eff / k)
    v_hit = math.sqrt(2 * 9.81 * 0.3)
    k = m_eff * (v_hit / max(target_overlap * radius, 1e-9)) ** 2
    first = run(k)
    k2 = k * (first["deepest_overlap_r"] / target_overlap) ** 2
    second = run(k2)
    second["calibration"] = {"k_first": k, "overlap_first": first["deepest_overlap_r"]}
    return second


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


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scene", default="scenes/bench/fall_1k.toml")
    ap.add_argument("--seconds", type=float, default=0.4)
    ap.add_argument("--peers", default="warp,mujoco")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--target-overlap", type=float, default=None,
                    help="calibrate Warp to this deepest overlap (fraction of r) instead of ours; ours is not run")
    args = ap.parse_args()
    from app.scene import load_scene
    from sim import runtime
    scene = load_scene(args.scene)
    if not args.target_overlap:
        runtime.init("cpu", scene.meta.precision)
    (group,) = scene.particles
    x0, radius, mass = group.positions, float(group.radii[0]), float(group.masses[0])
    rows = [] if args.target_overlap else [ours(scene, args.seconds)]
    target = args.target_overlap or rows[0]["deepest_overlap_r"]
    peers = [p.strip() for p in args.peers.split(",") if p.strip()]
    if "warp" in peers:
        rows.append(warp_dem(x0, radius, mass, scene.physics.restitution, args.seconds, target))
    if "mujoco" in peers:
        for h in (scene.meta.dt, MUJOCO_DEFAULT_DT):
            rows.append(mujoco_run(x0, radius, mass, scene.domain.min, scene.domain.max, h, args.seconds))
    print(f"{args.scene}: {len(x0)} particles, {args.seconds} s simulated from rest")
    print("| engine | dt s | steps | simulated s / wall s | M particle-steps/s | deepest overlap r |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        if "skipped" in r:
            print(f"| {r['engine']} | skipped: {r['skipped']} | | | | |")
            continue
        print(f"| {r['engine']} | {r['dt']:.3g} | {r['steps']} | {r['simulated_s_per_wall_s']:.4g} | "
              f"{r['particle_steps_per_s'] / 1e6:.3g} | {r['deepest_overlap_r']:.3g} |")
    if args.json:
        args.json.write_text(json.dumps({"scene": args.scene, "rows": rows}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
