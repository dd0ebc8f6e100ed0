"""Write the scaling scenes: the same falling block and dam break at 1k, 10k, 100k and 1M.

    PYTHONPATH=. python bench/make_bench_scenes.py [--check]

Every size of a family is one geometry scaled by its particle count, so the cost against N
compares like with like:

* ``fall_N``: a cubic block (k^3 particles, r = 8 mm, spacing 2.06 r, as ``block_100k.toml``)
  0.3 m above the floor of a box 1.5x as wide; it falls freely for ~7 frames, lands and settles.
* ``dam_N``: a jittered column (a x 1.5a x a particles, r = 9.8 mm, spacing 2 cm, jitter 5 %,
  as ``dam_break.toml``) at one end of a tank 5x as long: it collapses from the first step.

``--check`` loads every written scene and prints its particle count and the memory estimate
(app.memory) against what the machine has available; it exits 1 if a file differs from what
this script writes (the shipped scenes are this script's output).
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "scenes" / "bench"
SIZES = {"1k": 1_000, "10k": 10_000, "100k": 100_000, "1m": 1_000_000}

FALL = """# Scaling family (bench/make_bench_scenes.py writes it; do not edit by hand): a cubic block of
# {k}^3 = {n:,} particles (r = 8 mm, spacing 2.06 r) 0.3 m above the floor: free fall for ~7
# frames, impact, settling.
[scene]
name = "fall_{tag}"
seed = 11
fps = 30
substeps = 4
frames = 30
precision = "f32"

[physics]
gravity = [0.0, -9.81, 0.0]
restitution = 0.1
solver_iterations = 8

[domain]
min = [{dlo:.4f}, 0.0, {dlo:.4f}]
max = [{dhi:.4f}, {dtop:.4f}, {dhi:.4f}]

[[particles]]
kind = "block"
min = [{lo:.5f}, 0.308, {lo:.5f}]
max = [{hi:.5f}, {top:.5f}, {hi:.5f}]
spacing = 0.01648
radius = 0.008
density = 1000.0

[render]
width = 640
height = 480
color_by = "speed"
"""

DAM = """# Scaling family (bench/make_bench_scenes.py writes it; do not edit by hand): a dam break, a
# jittered column of {a} x {b} x {a} = {n:,} particles (r = 9.8 mm, spacing 2 cm) at one end of a
# tank 5x its width: it collapses from the first step.
[scene]
name = "dam_{tag}"
seed = 5
fps = 60
substeps = 4
frames = 60
precision = "f32"

[physics]
gravity = [0.0, -9.81, 0.0]
restitution = 0.2
solver_iterations = 8

[domain]
min = [0.0, 0.0, 0.0]
max = [{tx:.4f}, {ty:.4f}, {tz:.4f}]

[[particles]]
kind = "block"
min = [0.02, 0.02, 0.02]
max = [{cx:.5f}, {cy:.5f}, {cz:.5f}]
spacing = 0.02
jitter = 0.05
radius = 0.0098
density = 1000.0

[render]
width = 800
height = 400
color_by = "speed"
"""


def fall_text(tag: str, n: int) -> str:
    k = round(n ** (1 / 3))
    s = 0.01648
    side = (k - 1) * s
    lo = -side / 2
    half = 0.75 * side + 0.1                       # room to spread on landing
    return FALL.format(tag=tag, k=k, n=k ** 3, lo=lo, hi=lo + side + 1e-6, top=0.308 + side + 1e-6,
                       dlo=-half, dhi=half, dtop=0.308 + side + 0.3)


def dam_text(tag: str, n: int) -> str:
    a = round((n / 1.5) ** (1 / 3))
    b = round(1.5 * a)
    s = 0.02
    cx, cy, cz = (0.02 + (c - 1) * s + 1e-6 for c in (a, b, a))
    return DAM.format(tag=tag, a=a, b=b, n=a * a * b, cx=cx, cy=cy, cz=cz,
                      tx=5 * (cx + 0.02), ty=1.7 * (cy + 0.02), tz=cz + 0.02)


def scenes() -> dict[str, str]:
    out = {}
    for tag, n in SIZES.items():
        out[f"fall_{tag}.toml"] = fall_text(tag, n)
        out[f"dam_{tag}.toml"] = dam_text(tag, n)
    return out


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--check", action="store_true", help="compare with the shipped files, print counts and memory")
    args = ap.parse_args()
    stale = []
    for name, text in scenes().items():
        path = OUT / name
        if args.check:
            if not path.exists() or path.read_text() != text:
                stale.append(name)
            continue
        path.write_text(text)
    if args.check:
        sys.path.insert(0, str(ROOT))
        from app.memory import available_bytes, estimate, human
        from app.scene import load_scene
        for name in scenes():
            scene = load_scene(OUT / name)
            est = estimate(scene, render=False)
            print(f"{name}: {scene.particle_count:,} particles, estimate {human(est.total)} "
                  f"(available {human(available_bytes() or math.nan)})")
        for name in stale:
            print(f"{name}: differs from what bench/make_bench_scenes.py writes", file=sys.stderr)
    return 1 if stale else 0


if __name__ == "__main__":
    sys.exit(main())
