"""The scenes of the run-time-against-error sweep and of the stress suite, and their errors.

Every case is an ordinary scene (TOML text, loaded by ``app.scene``), so its defaults are the
scene loader's; ``sweep_case`` / ``stress_case`` return the text and what to measure.  Errors
are measured against an analytic answer where there is one:

* ``two_body``: two spheres meeting head-on (no gravity, e = 0.5).  After the impact the
  velocities are v1' = (m1 v1 + m2 v2 - m2 e (v1 - v2)) / (m1 + m2) and
  v2' = (m1 v1 + m2 v2 + m1 e (v1 - v2)) / (m1 + m2); momentum is kept exactly.
* ``cradle``: five touching balls, e = 1, the first moving at v0: after the chain has solved,
  the last ball leaves at v0 and the others rest (momentum and energy kept).
* ``free_fall``: a sparse lattice (spacing 3 r) falling without touching: y(t) = y0 - g t^2 / 2;
  symplectic Euler is exact at the steps up to g h t / 2, so the error shows the step.
* ``gas``: an elastic gas (e = 1, no gravity): kinetic energy is conserved exactly by the
  collision and wall impulses; deepest overlap is the error.
* ``pile``: a close-packed block dropped 6 cm (``pile.toml`` at ~1/30 of its particles): deepest
  overlap once landed, settling, energy growth.
* ``dam``: ``dam_1k`` collapsing: no analytic answer, so the distance of its centre of mass to
  a reference run (f64, h / 4, 32 iterations) is the error.
"""
from __future__ import annotations

import numpy as np

# ------------------------------------------------------------------ sweep scenes

TWO_BODY = """
[scene]
name = "two_body"
fps = 240
substeps = 1
precision = "f32"
[physics]
gravity = [0.0, 0.0, 0.0]
restitution = 0.5
restitution_threshold = 0.0
[[particles]]
kind = "list"
positions = [[-0.05, 0.0, 0.0], [0.05, 0.0, 0.0]]
velocities = [[1.5, 0.0, 0.0], [-0.5, 0.0, 0.0]]
radius = 0.01
masses = [0.001, 0.004]
"""

CRADLE = """
[scene]
name = "cradle"
fps = 60
substeps = 4
precision = "f32"
[physics]
gravity = [0.0, 0.0, 0.0]
restitution = 1.0
restitution_threshold = 0.0
solver_iterations = 16
[[particles]]
kind = "list"
positions = [[-0.2, 0.0, 0.0], [0.0, 0.0, 0.0], [0.2, 0.0, 0.0], [0.4, 0.0, 0.0], [0.6, 0.0, 0.0]]
velocities = [[1.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]
radius = 0.1
mass = 1.0
"""

FREE_FALL = """
[scene]
name = "free_fall"
fps = 60
substeps = 4
precision = "f32"
[physics]
gravity = [0.0, -9.81, 0.0]
restitution = 0.1
[domain]
min = [-0.3, 0.0, -0.3]
max = [0.3, 3.0, 0.3]
[[particles]]
kind = "block"
min = [-0.105, 1.5, -0.105]
max = [0.105, 1.71, 0.105]
spacing = 0.03
radius = 0.01
"""

GAS = """
[scene]
name = "gas"
seed = 7
fps = 60
substeps = 2
precision = "f32"
[physics]
gravity = [0.0, 0.0, 0.0]
restitution = 1.0
restitution_threshold = 0.0
[domain]
min = [0.0, 0.0, 0.0]
max = [0.4, 0.4, 0.4]
restitution = 1.0
[[particles]]
kind = "block"
min = [0.02, 0.02, 0.02]
max = [0.38, 0.38, 0.38]
spacing = 0.045
jitter = 0.2
radius = 0.01
velocity = [0.0, 0.0, 0.0]
"""

PILE = """
[scene]
name = "pile_small"
seed = 3
fps = 60
substeps = 8
precision = "f32"
[physics]
gravity = [0.0, -9.81, 0.0]
restitution = 0.1
solver_iterations = 12
[domain]
min = [-0.2, 0.0, -0.2]
max = [0.2, 1.0, 0.2]
[[particles]]
kind = "block"
min = [-0.18, 0.08, -0.18]
max = [0.18, 0.30, 0.18]
spacing = 0.04
lattice = "hexagonal"
radius = 0.0195
"""

SWEEP_SECONDS = {"two_body": 0.1, "cradle": 0.5, "free_fall": 0.3, "gas": 0.5, "pile": 0.75, "dam": 0.4}
SWEEP_CASES = tuple(SWEEP_SECONDS)
PRIMARY_ERROR = {
    "two_body": "velocity_error", "cradle": "velocity_error", "free_fall": "position_error_r",
    "gas": "deepest_overlap_r", "pile": "deepest_overlap_r", "dam": "reference_distance_r",
}
"""The error each case's Pareto front is drawn against (the others are in the table)."""


def sweep_scene_text(case: str, root) -> tuple[str, str]:
    """(TOML text, file name) of a sweep case; ``dam`` is the shipped ``scenes/bench/dam_1k.toml``."""
    texts = {"two_body": TWO_BODY, "cradle": CRADLE, "free_fall": FREE_FALL, "gas": GAS, "pile": PILE}
    if case == "dam":
        return (root / "scenes" / "bench" / "dam_1k.toml").read_text(), "dam_1k.toml"
    if case not in texts:
        raise ValueError(f"unknown sweep case {case!r}")
    return texts[case], f"{case}.toml"


def gas_velocities(n: int, seed: int = 7) -> np.ndarray:
    """1 m/s in random directions, zero mean: ~0.4 r a step at the gas's 120 Hz."""
    rng = np.random.default_rng(seed)
    v = rng.normal(0, 1, (n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return v - v.mean(axis=0)


def two_body_answer(m, v0, e):
    """Head-on impact along x (Newton's restitution law + momentum): velocities after."""
    m1, m2 = m
    v1, v2 = v0
    p = m1 * v1 + m2 * v2
    return np.array([(p - m2 * e * (v1 - v2)) / (m1 + m2), (p + m1 * e * (v1 - v2)) / (m1 + m2)])


class Recorder:
    """Per-step figures of one run: deepest and mean overlap, energy, momentum, non-finite count."""

    def __init__(self, world):
        self.w = world
        self.deep, self.mean, self.energy, self.kinetic = [], [], [], []
        self.nonfinite = 0

    def after_step(self) -> None:
        c = self.w.contact_report()
        h = self.w.health()
        self.deep.append(c["penetration_max"])
        self.mean.append(c["penetration_mean"])
        self.energy.append(h["total_energy"])
        self.kinetic.append(h["kinetic_energy"])
        self.nonfinite = max(self.nonfinite, h["nonfinite_count"])

    def energy_growth(self, e0: float, ke0: float) -> float:
        """Largest rise of the total energy over its start, per peak kinetic energy (> 0: the
        solver made energy; impulses with e <= 1 must not)."""
        scale = max(max(self.kinetic, default=0.0), ke0, 1e-300)
        return max(0.0, (max(self.energy, default=e0) - e0) / scale)


def sweep_errors(case: str, rec: Recorder, start: dict, end: dict, e0: float, ke0: float, t: float,
                 gravity, reference: dict | None) -> dict:
    """The case's errors from a finished run (``start`` / ``end``: World.arrays())."""
    deep = np.asarray(rec.deep)
    half = deep[len(deep) // 2:] if case in ("pile", "dam") else deep     # once landed / past the jittered start
    m = end["m"]
    p0 = (start["m"][:, None] * start["v"]).sum(axis=0)
    p1 = (m[:, None] * end["v"]).sum(axis=0)
    p_scale = float(np.sum(start["m"] * np.linalg.norm(start["v"], axis=1))) or 1.0
    out = {"deepest_overlap_r": float(half.max()) if half.size else 0.0,
           "mean_overlap_r": float(np.mean(rec.mean)) if rec.mean else 0.0,
           "energy_growth": rec.energy_growth(e0, ke0),
           "energy_drift": float((rec.energy[-1] - e0) / max(abs(e0), ke0, 1e-300)) if rec.energy else 0.0,
           "nonfinite": rec.nonfinite}
    g = np.asarray(gravity, np.float64)
    free = [k for k in range(3) if g[k] == 0.0]
    if case in ("two_body", "cradle"):        # no walls, no gravity: momentum is exact
        out["momentum_error"] = float(np.linalg.norm(p1 - p0) / p_scale)
    if case == "two_body":
        want = two_body_answer(start["m"], start["v"][:, 0], 0.5)
        out["velocity_error"] = float(np.abs(end["v"][:, 0] - want).max() / abs(start["v"][0, 0] - start["v"][1, 0]))
    elif case == "cradle":
        v0 = start["v"][0, 0]
        want = np.zeros(len(m))
        want[-1] = v0
        out["velocity_error"] = float(np.abs(end["v"][:, 0] - want).max() / abs(v0))
    elif case == "free_fall":
        y = start["x"][:, 1] + start["v"][:, 1] * t + 0.5 * g[1] * t * t
        out["position_error_r"] = float(np.abs(end["x"][:, 1] - y).max() / end["r"].min())
        out["momentum_error"] = float(np.linalg.norm((p1 - p0)[free]) / max(p_scale, float(np.sum(m)) * abs(g[1]) * t))
    elif case == "gas":
        out["kinetic_drift"] = float((rec.kinetic[-1] - ke0) / ke0)
    elif case == "pile":
        ke = np.asarray(rec.kinetic)
        out["kinetic_end_over_peak"] = float(ke[-1] / max(ke.max(), 1e-300))
    if reference is not None:
        com = (m[:, None] * end["x"]).sum(axis=0) / m.sum()
        ref_m = reference["m"]
        ref_com = (ref_m[:, None] * reference["x"]).sum(axis=0) / ref_m.sum()
        out["reference_distance_r"] = float(np.linalg.norm(com - ref_com) / end["r"].min())
        out["reference_mean_dx_r"] = float(np.linalg.norm(end["x"] - reference["x"], axis=1).mean() / end["r"].min())
    return out


def sweep_settings(substeps: int, iterations: int) -> list[tuple[str, dict]]:
    """(label, World.reconfigure changes + "substeps") of the sweep, one factor at a time from the
    scene's defaults (label "default"); precision is the process's (f32 / f64 rows)."""
    rows = [("default", {})]
    for k in (0.5, 2, 4):
        s = max(1, int(round(substeps * k)))
        if s != substeps:
            rows.append((f"substeps {s}", {"substeps": s}))
    for it in (2, 4, 8, 16, 32):
        if it != iterations:
            rows.append((f"iterations {it}", {"solver_iterations": it}))
    rows += [("solver sequential", {"solver_mode": "sequential"}), ("solver parallel", {"solver_mode": "parallel"}),
             ("ccd on", {"ccd": "on"}), ("ccd off", {"ccd": "off"}),
             ("shell 0.25", {"speculative_shell": 0.25}), ("shell 1", {"speculative_shell": 1.0}),
             ("reach 0", {"speculative_reach": 0.0}), ("reach 0.5", {"speculative_reach": 0.5}),
             ("passes 2", {"collision_passes": 2}),
             ("omega 1 (Gauss-Seidel)", {"contact_relaxation": 1.0}),
             ("omega 1.8, tail 3", {"contact_relaxation": 1.8, "contact_relaxation_tail": 3}),
             (f"substeps {2 * substeps}, iterations {2 * iterations}", {"substeps": 2 * substeps,
                                                                        "solver_iterations": 2 * iterations})]
    return rows


QUICK_SETTINGS = ("default", "iterations 4", "iterations 16")
REFERENCE = {"substeps_factor": 4, "solver_iterations": 32}
"""The reference run where there is no analytic answer: f64, h / 4, 32 iterations."""


# ------------------------------------------------------------------ stress scenes

def _list_scene(name, positions, velocities, radius, masses, gravity, restitution, box, fps=60, substeps=4,
                precision="f32", extra="") -> str:
    def rows(a):
        return "[" + ", ".join("[" + ", ".join(repr(float(c)) for c in p) + "]" for p in a) + "]"
    lo, hi = box
    return (f'[scene]\nname = "{name}"\nfps = {fps}\nsubsteps = {substeps}\nprecision = "{precision}"\n'
            f"[physics]\ngravity = {list(map(float, gravity))}\nrestitution = {restitution}\n{extra}"
            f"[domain]\nmin = {list(map(float, lo))}\nmax = {list(map(float, hi))}\n"
            f'[[particles]]\nkind = "list"\npositions = {rows(positions)}\nvelocities = {rows(velocities)}\n'
            f"radius = {radius}\nmasses = [{', '.join(repr(float(m)) for m in masses)}]\n")


def stress_scene(case: str, full: bool, root) -> tuple[str, float]:
    """(TOML text, simulated seconds) of a stress case at the report's size, or at the issue's
    full size with ``full``."""
    r = 0.01
    if case == "mass_ratio":
        # a ball 10^4 times heavier than each of the 49 it lands on (a 7 x 7 layer on the floor)
        g = (np.arange(7) - 3) * 2.02 * r
        layer = np.array([[x, r, z] for x in g for z in g])
        heavy = np.array([[0.0, 0.1, 0.0]])
        x = np.concatenate([layer, heavy])
        m = np.concatenate([np.full(len(layer), 1e-3), [10.0]])
        return _list_scene(case, x, np.zeros_like(x), r, m, (0, -9.81, 0), 0.1,
                           ((-0.1, 0, -0.1), (0.1, 0.5, 0.1)), extra="solver_iterations = 16\n"), 1.0 if full else 0.5
    if case == "fast":
        # 100 radii a step: 1 particle at 60 m/s (h = 1/600 s, r = 1 mm) into a wall of 10 x 10
        # touching particles, and a second one straight at the domain wall
        rr = 0.001
        g = (np.arange(10) - 4.5) * 2.0 * rr
        wall = np.array([[0.0, y + 0.05, z] for y in g for z in g])
        bullets = np.array([[-0.05, 0.05, 0.0], [0.0, 0.02, 0.0]])
        x = np.concatenate([wall, bullets])
        v = np.zeros_like(x)
        v[-2] = [60.0, 0, 0]
        v[-1] = [0, 0, -60.0]
        m = np.full(len(x), 4e-6)
        return _list_scene(case, x, v, rr, m, (0, 0, 0), 0.5, ((-0.1, 0, -0.1), (0.1, 0.1, 0.1)),
                           fps=60, substeps=10), 0.5 if full else 0.1
    if case == "coincident":
        # pairs and a triple sharing their centres exactly, at rest, no gravity
        x = np.array([[0, 0.1, 0], [0, 0.1, 0], [0.1, 0.1, 0], [0.1, 0.1, 0], [0.1, 0.1, 0], [-0.1, 0.1, 0.05],
                      [-0.1, 0.1, 0.05]])
        return _list_scene(case, x, np.zeros_like(x), r, np.full(len(x), 1e-3), (0, 0, 0), 0.5,
                           ((-0.3, 0, -0.3), (0.3, 0.3, 0.3))), 1.0 if full else 0.5
    if case == "touching":
        # a cubic block of 8^3 particles exactly touching (spacing 2 r), resting on the floor
        g = np.arange(8) * 2 * r
        x = np.array([[a, r + b, c] for a in g for b in g for c in g]) - [7 * r, 0, 7 * r]
        return _list_scene(case, x, np.zeros_like(x), r, np.full(len(x), 1e-3), (0, -9.81, 0), 0.1,
                           ((-0.2, 0, -0.2), (0.2, 0.4, 0.2))), 2.0 if full else 0.5
    if case == "one_cell":
        # 64 particles with their centres inside one grid cell (a cube of r / 2): all overlap
        rng = np.random.default_rng(3)
        x = rng.uniform(-0.25 * r, 0.25 * r, (64, 3)) + [0, 0.1, 0]
        return _list_scene(case, x, np.zeros_like(x), r, np.full(len(x), 1e-3), (0, 0, 0), 0.5,
                           ((-0.3, 0, -0.3), (0.3, 0.3, 0.3))), 2.0 if full else 0.5
    if case == "elastic_long":
        # the sweep's gas (e = 1) for 100,000 steps with --full, 2,000 here
        text, _ = sweep_scene_text("gas", root)
        return text, (100_000 if full else 2_000) / 120.0
    if case == "pile_1m":
        # the scaling family's falling block: 1M with --full, 10k here; it lands after ~0.25 s
        name = "fall_1m.toml" if full else "fall_10k.toml"
        return (root / "scenes" / "bench" / name).read_text(), 0.1 if full else 0.4
    if case == "emitter":
        # a box nozzle streaming at a rate no nozzle can hold (it emits where there is room)
        return ('[scene]\nname = "emitter"\nfps = 60\nsubsteps = 2\nprecision = "f32"\n'
                "[physics]\ngravity = [0.0, -9.81, 0.0]\nrestitution = 0.2\n"
                "[domain]\nmin = [-0.5, 0.0, -0.5]\nmax = [0.5, 1.5, 0.5]\n"
                '[[emitters]]\nname = "hose"\nemit = "stream"\nnozzle = "disc"\nposition = [0.0, 1.2, 0.0]\n'
                "size = 0.1\ndirection = [0.0, -1.0, 0.0]\nspread = 10\nspeed = 2.0\nrate = 1000000\n"
                f"count = {40_000 if full else 3_000}\nradius = 0.008\n"), 60.0 if full else 2.0
    raise ValueError(f"unknown stress case {case!r}")


STRESS_CASES = ("mass_ratio", "fast", "coincident", "touching", "one_cell", "elastic_long", "pile_1m", "emitter")
QUICK_STRESS = ("coincident",)
