"""A pile scene run by LAMMPS's granular DEM: an independent reference for how long it moves.

    PYTHONPATH=. python bench/pile_dem_reference.py scenes/pile.toml [--seconds 3] [--every 0.05]
        [--stiffness K] [--threads 1] [--json FILE]

Our pile test asks of ``scenes/pile.toml`` that it be at rest from its first second on (issue 14:
kinetic energy <= 1e-5 of its peak, every speed < 1 mm/s within 3 s).  Whether a pile of
frictionless spheres *can* be at rest by then is a question about the physics, not our solver, so
this script asks a code built on other principles: LAMMPS (PyPI ``lammps``, ``pair_style
gran/hooke``, frictionless, a normal dashpot for the scene's restitution, the domain's six walls as
``fix wall/gran hooke`` planes; the same set-up as ``bench/bench_peers.py``), from the same initial
positions, radius, mass, gravity and restitution.  A spring contact approaches rigid spheres as the
stiffness grows: the default ``K`` keeps the static overlap under the pile's weight at ~0.1 % r
(1e5 N/m for r = 19.5 mm, 31 g; dt = t_collision / 20).

Prints, every ``--every`` simulated seconds: kinetic energy over its peak so far, the particles
moving faster than 1 mm/s, the fastest speed and where that particle is (distance to the nearest
side wall, radii), and the deepest pair overlap (fraction of r, LAMMPS's ``pair/local dist``).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))     # bench_peers


def settle(x0, radius, mass, e, g, lo, hi, seconds, every, k_n, threads=1, report=None) -> dict:
    """LAMMPS's frictionless granular DEM of spheres (one radius, one mass) starting at rest at
    ``x0`` in the box [lo, hi] under gravity ``g`` [m/s^2] along -y, restitution ``e``, spring
    ``k_n``; a row every ``every`` simulated seconds (``report(row)`` as it comes).  Returns the
    run's settings and rows."""
    from bench_peers import lammps_setup, load_lammps
    lmp, dt = lammps_setup(load_lammps(), x0, radius, mass, e, lo, hi, k_n, threads, g=g)
    chunk = max(1, int(round(every / dt)))
    chunks = max(1, round(seconds / (chunk * dt)))      # rows of whole chunks, nearest to ``seconds``
    n = len(x0)
    lmp.commands_string("""
compute pairs all pair/local dist
compute closest all reduce min c_pairs inputs local
thermo_style custom step c_closest
""")
    doc = {"particles": n, "k_n": k_n, "dt": dt, "steps_a_row": chunk, "lammps": lmp.version(), "threads": threads,
           "rows": []}
    peak, t0 = 0.0, time.perf_counter()
    for c in range(chunks):
        lmp.command(f"run {chunk}")
        v = np.array(lmp.numpy.extract_atom("v")[:n], dtype=np.float64)
        x = np.array(lmp.numpy.extract_atom("x")[:n], dtype=np.float64)
        speed = np.linalg.norm(v, axis=1)
        ke = 0.5 * mass * float((speed ** 2).sum())
        peak = max(peak, ke)
        i = int(speed.argmax())
        side = min(x[i, 0] - lo[0], hi[0] - x[i, 0], x[i, 2] - lo[2], hi[2] - x[i, 2]) / radius - 1.0
        closest = lmp.extract_compute("closest", 0, 0)     # current: thermo evaluated it at the run's last step
        row = {"t": (c + 1) * chunk * dt, "ke_over_peak": ke / peak if peak > 0 else 0.0,
               "moving": int((speed > 1e-3).sum()), "fastest": float(speed[i]),
               "fastest_wall_distance_r": float(side), "deepest_overlap_r": max(0.0, (2 * radius - closest) / radius),
               "atoms": int(lmp.get_natoms())}
        doc["rows"].append(row)
        if report is not None:
            report(row)
    doc["wall_s"] = time.perf_counter() - t0
    lmp.close()
    return doc


def main():
    from bench_peers import scene_spheres

    from app.scene import load_scene
    ap = argparse.ArgumentParser()
    ap.add_argument("scene")
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--every", type=float, default=0.05)
    ap.add_argument("--stiffness", type=float, default=1e5)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json")
    a = ap.parse_args()
    scene = load_scene(a.scene)
    x0, radius, mass = scene_spheres(scene)
    g, e = float(np.linalg.norm(scene.physics.gravity)), float(scene.physics.restitution)
    print(f"{a.scene}: {len(x0)} particles, r {radius} m, m {mass:.4g} kg, e {e}, k_n {a.stiffness:g} N/m, "
          f"{a.threads} thread(s)", flush=True)
    print("| t (s) | KE / peak | speeds > 1 mm/s | fastest (m/s) | its distance to a side wall (r) | deepest pair overlap (r) |")
    print("|---|---|---|---|---|---|")
    doc = settle(x0, radius, mass, e, g, scene.domain.min, scene.domain.max, a.seconds, a.every,
                 a.stiffness, a.threads,
                 report=lambda r: print(f"| {r['t']:.3f} | {r['ke_over_peak']:.2e} | {r['moving']} | {r['fastest']:.4f} "
                                        f"| {r['fastest_wall_distance_r']:.2f} | {r['deepest_overlap_r']:.4f} |", flush=True))
    print(f"LAMMPS {doc['lammps']}, dt {doc['dt']:.3g} s (t_c / 20), {len(doc['rows']) * doc['steps_a_row']} steps "
          f"in {doc['wall_s']:.0f} s", flush=True)
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"scene": a.scene, **doc}, f, indent=1)


if __name__ == "__main__":
    main()
