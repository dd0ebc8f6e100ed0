"""The gathered big clusters' visit order (sim.impulses ``PackedClusters.visit``) chosen over
several scenes and seeds, in one process: accuracy first, then time.

    PYTHONPATH=. python bench/ab_visit_order.py SCENE [SCENE ...] [--seeds 3] [--jitter J]
        [--frames F] [--variants 4:0,4:32,1:0]

A variant ``S:R`` builds its Worlds with ``sim.impulses.STREAMS = S`` and ``RUN = R``: S
interleaved runs of the key order, over the whole cluster (R = 0, the default 4:0) or inside
every block of S R key-order contacts (R > 0); ``1:0`` is the key order itself.  The orders
are different Gauss-Seidel orders of the same contacts, so the states differ, and one landing's
deepest overlap is one sample of a chaotic quantity: each scene runs with seeds 0..seeds-1
added to its own (with ``--jitter J``, every block of particles gets jitter J so the seed
moves the particles; a scene whose blocks are jittered already keeps its jitter).  Per scene,
seed and variant: the deepest overlap of every frame (``contact_report()
['penetration_frame_max']``, depth / r) and its mean overlap (``penetration_frame_mean``);
printed per variant: the median over runs of the worst frame, of the median frame, and of the
worst frame mean, the frames above 10 % r, and ms/step (median over frames; the variants
advance frame by frame in rotation, so the machine's load falls on all alike).  cpu arch, the
scene's precision.
"""
import argparse
import os
import re
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, os.environ.get("SANDBOX_TREE", str(Path(__file__).resolve().parents[1])))


def scene_text(path: Path, seed_offset: int, jitter: float) -> str:
    text = path.read_text()
    seed = int(re.search(r"^seed\s*=\s*(\d+)", text, re.M).group(1))
    text = re.sub(r"^seed\s*=\s*\d+", f"seed = {seed + seed_offset}", text, count=1, flags=re.M)
    if jitter > 0:
        blocks = text.split("[[particles]]")
        for i in range(1, len(blocks)):
            if 'kind = "block"' in blocks[i] and "jitter" not in blocks[i]:
                blocks[i] = blocks[i].replace('kind = "block"', f'kind = "block"\njitter = {jitter}', 1)
        text = "[[particles]]".join(blocks)
    return text


def seeded_scene(path: Path, seed_offset: int, jitter: float):
    """The scene at ``path`` loaded with its seed + ``seed_offset`` (and ``jitter``:
    ``scene_text``), from a copy beside it so that its relative paths hold."""
    from app.scene import load_scene
    with tempfile.NamedTemporaryFile("w", suffix=".toml", dir=path.parent, delete=False) as f:
        f.write(scene_text(path, seed_offset, jitter))
    try:
        return load_scene(f.name)
    finally:
        os.unlink(f.name)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("scenes", nargs="+")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--jitter", type=float, default=0.0)
    ap.add_argument("--frames", type=int, default=0, help="0: the scene's")
    ap.add_argument("--variants", default="4:0,4:32,1:0")
    a = ap.parse_args()
    import numpy as np

    from app.builder import build_world
    from sim import impulses, runtime
    from timing import rotate
    variants = [tuple(int(x) for x in v.split(":")) for v in a.variants.split(",")]
    default = (impulses.STREAMS, impulses.RUN)
    started = False
    rows = {v: [] for v in variants}
    for scene_path in a.scenes:
        path = Path(scene_path)
        for seed in range(a.seeds):
            scene = seeded_scene(path, seed, a.jitter)
            if not started:
                runtime.init("cpu", scene.meta.precision)
                started = True
            worlds = []
            for s, r in variants:
                impulses.STREAMS, impulses.RUN = s, r
                worlds.append(build_world(scene)[0])
            deep = [[] for _ in variants]
            mean = [[] for _ in variants]

            def before(k):
                # the solver is built again when the contact buffer grows: keep the variant
                impulses.STREAMS, impulses.RUN = variants[k]

            def after(k):
                rep = worlds[k].contact_report()
                deep[k].append(rep["penetration_frame_max"])
                mean[k].append(rep["penetration_frame_mean"])
            ms = rotate(worlds, scene.meta.substeps, a.frames or scene.meta.frames, before, after)
            impulses.STREAMS, impulses.RUN = default
            for k, v in enumerate(variants):
                d, m = np.asarray(deep[k]), np.asarray(mean[k])
                row = {"scene": path.stem, "seed": seed, "worst": float(d.max()), "median": float(np.median(d)),
                       "worst_mean": float(m.max()), "over10": int((d > 0.10).sum()),
                       "ms": float(np.median(ms[k][1:]))}
                rows[v].append(row)
                print(f"{path.stem} seed+{seed} {v[0]}:{v[1]}: worst {row['worst']:.4f} median {row['median']:.4f} "
                      f"worst mean {row['worst_mean']:.4f} frames>10% {row['over10']} {row['ms']:.2f} ms/step",
                      flush=True)
    print(f"summary over {a.seeds} seeds (median over runs per scene; ms/step as the ratio to {a.variants.split(',')[0]}):")
    for scene_name in dict.fromkeys(r["scene"] for r in rows[variants[0]]):
        base = [r for r in rows[variants[0]] if r["scene"] == scene_name]
        for v in variants:
            sel = [r for r in rows[v] if r["scene"] == scene_name]
            ratio = np.median([r["ms"] / b["ms"] for r, b in zip(sel, base)])
            print(f"  {scene_name} {v[0]}:{v[1]}: worst {np.median([r['worst'] for r in sel]):.4f} "
                  f"median {np.median([r['median'] for r in sel]):.4f} worst mean "
                  f"{np.median([r['worst_mean'] for r in sel]):.4f} frames>10% "
                  f"{np.median([r['over10'] for r in sel]):.0f} time x{ratio:.3f}")
    print(f"load {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
