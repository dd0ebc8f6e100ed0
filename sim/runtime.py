"""Taichi runtime: one place that picks the arch, the precision and the kernel cache.

``init`` is the only function in the package that calls ``ti.init``.  It resets every
field and kernel of the process, so a ``World`` must be built after it.
"""
from __future__ import annotations

import contextlib
import io
import os
from dataclasses import dataclass

import taichi as ti

ARCHES = ("cpu", "cuda", "vulkan", "auto")
PRECISIONS = ("f32", "f64")


class ArchUnavailable(RuntimeError):
    """The requested arch cannot start on this machine."""


@dataclass(frozen=True)
class Runtime:
    arch: str          # resolved: "cpu" | "cuda" | "vulkan"
    precision: str     # "f32" | "f64"
    threads: int       # CPU threads Taichi may use (cpu arch)

    @property
    def real(self):
        return ti.f64 if self.precision == "f64" else ti.f32

    @property
    def eps(self) -> float:
        """Unit round-off of the working precision."""
        return 2.0 ** -52 if self.precision == "f64" else 2.0 ** -23


_current: Runtime | None = None

_TI_ARCH = {"cpu": ti.cpu, "cuda": ti.cuda, "vulkan": ti.vulkan}


def _arch_name(arch) -> str:
    if arch == ti.cuda:
        return "cuda"
    if arch == ti.vulkan:
        return "vulkan"
    return "cpu"


def init(arch: str = "cpu", precision: str = "f32", threads: int | None = None,
         debug: bool = False) -> Runtime:
    """Start Taichi on ``arch`` ("auto": cuda where present, else cpu) with ``precision``.

    Raises ``ArchUnavailable`` where an explicitly named arch cannot start (Taichi itself
    would silently fall back to the CPU).
    """
    global _current
    if arch not in ARCHES:
        raise ValueError(f"arch must be one of {', '.join(ARCHES)} (got {arch!r})")
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(PRECISIONS)} (got {precision!r})")
    threads = int(threads or os.cpu_count() or 1)
    fp = ti.f64 if precision == "f64" else ti.f32
    # Taichi's own output (its log: the offline cache's lock contention when two processes share
    # it, the CUDA fallback of "auto"; its "[Taichi] Starting on arch=..." line) stays out of the
    # user's terminal: a message there breaks the one-line error contract.
    # SANDBOX_TAICHI_LOG=warn|info|debug|trace (what `sandbox --verbose` sets) shows it.
    level = {"warn": ti.WARN, "info": ti.INFO, "debug": ti.DEBUG, "trace": ti.TRACE}.get(
        os.environ.get("SANDBOX_TAICHI_LOG", "").lower(), ti.ERROR)
    quiet = contextlib.redirect_stdout(io.StringIO()) if level == ti.ERROR else contextlib.nullcontext()
    kwargs = dict(default_fp=fp, default_ip=ti.i32, offline_cache=True, debug=debug,
                  log_level=level, random_seed=0,
                  # SANDBOX_KERNEL_PROFILER=1: Taichi's per-kernel timings (bench/profile_kernels.py)
                  kernel_profiler=os.environ.get("SANDBOX_KERNEL_PROFILER", "") not in ("", "0"))
    want = "cuda" if arch == "auto" else arch
    with quiet:
        ti.init(arch=_TI_ARCH[want], cpu_max_num_threads=threads, **kwargs)
    got = _arch_name(ti.lang.impl.current_cfg().arch)
    if got != want:
        if arch != "auto":
            raise ArchUnavailable(f"arch {arch!r} is not available on this machine "
                                  f"(Taichi fell back to {got})")
    _current = Runtime(arch=got, precision=precision, threads=threads)
    return _current


SERIAL_PARTICLES = 16_384   # a cpu World of at most this capacity runs its light loops on one thread


def serial_loops(particles: int) -> bool:
    """Whether a World of ``particles`` capacity runs its *light* loops (O(1) work per particle,
    contact or cell: scans, sorts, resets, gates) serially: on the cpu arch, at most
    ``SERIAL_PARTICLES``.  A parallel top-level loop costs a dispatch to Taichi's thread pool
    on every launch, ~30 us on the 2-core VM even for one iteration (a serial one ~0), and a
    step launches some 600 kernels in the fountain's 8 collision passes; below this size the
    work saved by a second thread is smaller than that.  Measured in one process, two Worlds
    alternating frame by frame (``bench/ab_serial_loops.py``; docs/benchmarks.md, "Serial
    light loops"): drumloop 0.75x the parallel step, dam 1k 0.80x, fountain 0.85x, dam 10k
    0.89x; with every loop but the pair loops and sweeps serial, the pile (24k) gained 0.95x
    and the 100k dam lost 1.12x, hence the bound.  The pair loops and the sweeps stay
    parallel at every size.  Serial or parallel, a loop computes the same bits of the state:
    the light loops use no float atomics, or order-free ones (min/max); the one float sum,
    the penetration report's (``sim.world._penetration``), is a figure of the report only."""
    return _current is not None and _current.arch == "cpu" and int(particles) <= SERIAL_PARTICLES


def current() -> Runtime:
    if _current is None:
        raise RuntimeError("sim.runtime.init() has not been called")
    return _current
