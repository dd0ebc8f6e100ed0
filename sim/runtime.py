"""Taichi runtime: one place that picks the arch, the precision and the kernel cache.

``init`` is the only function in the package that calls ``ti.init``.  It resets every
field and kernel of the process, so a ``World`` must be built after it.
"""
from __future__ import annotations

import contextlib
import functools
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
                  log_level=level, random_seed=0, offline_cache_max_size_of_files=cache_bytes(),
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


CACHE_MB = 1024    # the offline cache's size before Taichi deletes its least recently used kernels


def cache_bytes() -> int:
    """The offline cache's bound (``SANDBOX_KERNEL_CACHE_MB``, default ``CACHE_MB``).  Taichi's
    own default, 100 MB, held about ten Worlds' kernels: past it Taichi deletes a quarter of the
    files, least recently used first, when a program ends, so a warm start went cold again after
    a few other scenes, precisions or window reloads had been compiled.  Here the cache stood at
    93 MB, 1,623 files, every one of them written within the last hour of a day's work: all the
    older ones had been deleted, and a warm start of test_small took 26 s instead of 7."""
    try:
        mb = float(os.environ.get("SANDBOX_KERNEL_CACHE_MB", CACHE_MB))
    except ValueError:
        mb = CACHE_MB
    return int(min(max(mb, 1.0), 2047.0) * 2 ** 20)      # (Taichi holds it in 32 bits)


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


# ---------------------------------------------------------------------------- launch cost
# A kernel launch from Python costs more in Taichi's front end than many of our kernels run:
# ~60 us for a kernel given three data-oriented objects and two scalars on the 2-core VM, of
# which ~30 us is finding the compiled instance for the arguments (``bench/launch_cost.py``).
# Two reasons, both in Taichi 1.7.4's Python layer: ``ti.data_oriented`` makes every attribute
# read of a decorated object a Python call (``__getattribute__`` wraps kernels into bound
# methods on access), and the template key of each argument goes through up to eight
# ``isinstance`` tests, each of which reads ``__class__`` through that Python call when the
# argument is such an object.  A step launches 60-600 kernels, so the demo scene spent a
# quarter of its step there.  The two replacements below compute the same things, faster:
# the same attribute values and bound kernels, and the same template keys (so the same
# compiled instances and offline-cache entries).  ``SANDBOX_FAST_LAUNCH=0`` turns both off
# (for A/B runs); they are not installed on another Taichi version than the one pinned.

_FAST_LAUNCH = os.environ.get("SANDBOX_FAST_LAUNCH", "1") != "0" and tuple(ti.__version__) == (1, 7, 4)
_readers: list = []     # (class, Taichi's reader, ours) for every class decorated here


def data_oriented(cls):
    """``ti.data_oriented`` with a cheaper attribute read: a plain attribute is returned by
    ``object.__getattribute__``; a kernel (a function marked ``_is_wrapped_kernel``) and the
    class's own properties still go through Taichi's reader, which binds the kernel to the
    object as before."""
    import types
    cls = ti.data_oriented(cls)
    if not _FAST_LAUNCH:
        return cls
    taichi_read = cls.__getattribute__
    own_properties = frozenset(k for k, v in vars(cls).items() if isinstance(v, property))
    plain_read = object.__getattribute__
    function_types = (types.MethodType, types.FunctionType)

    def __getattribute__(self, item):
        if item in own_properties:      # Taichi's reader also calls a property whose getter is a kernel
            return taichi_read(self, item)
        x = plain_read(self, item)
        if type(x) in function_types and hasattr(x, "_is_wrapped_kernel"):
            return taichi_read(self, item)
        return x

    cls.__getattribute__ = __getattribute__
    _readers.append((cls, taichi_read, __getattribute__))
    return cls


def set_fast_launch(on: bool) -> None:
    """Switch between the cheaper launch path and Taichi's own at run time (``bench/ab_launch.py``
    times one World both ways, frame by frame).  Either way the same kernels run."""
    if not _FAST_LAUNCH:
        return
    from taichi.lang.kernel_impl import TaichiCallableTemplateMapper as mapper
    mapper.extract_arg = staticmethod(mapper._sandbox_extract_arg if on else mapper._sandbox_taichi_extract_arg)
    for cls, taichi_read, ours in _readers:
        cls.__getattribute__ = ours if on else taichi_read


def _install_template_keys() -> None:
    """Replace ``TaichiCallableTemplateMapper.extract_arg`` by a version that decides a
    ``ti.template()`` argument's key from its *type*, cached, where Taichi's own tests would
    (data-oriented objects: a weak reference; fields, numbers and other plain objects: the
    object itself); SNodes, expressions, containers, ndarrays and every other annotation go
    to Taichi's own function.  Tested against it in tests/test_runtime.py."""
    import weakref

    from taichi.lang import _ndarray, expr, kernel_impl, snode

    mapper = kernel_impl.TaichiCallableTemplateMapper
    if getattr(mapper, "_sandbox_taichi_extract_arg", None) is not None:
        return
    taichi_extract = mapper.extract_arg
    template = kernel_impl.template
    special = (snode.SNode, expr.Expr, kernel_impl._ti_core.Expr, tuple, _ndarray.Ndarray, list, dict, set)
    kinds: dict = {}

    def kind(t) -> int:     # 0: Taichi decides, 1: weak reference, 2: the object itself
        k = kinds.get(t)
        if k is None:
            if issubclass(t, special):
                k = 0
            elif hasattr(t, "_data_oriented"):
                k = 1
            else:
                k = 2
            kinds[t] = k
        return k

    def extract_arg(arg, anno, arg_name):
        if type(anno) is template:
            k = kind(type(arg))
            if k == 1:
                return weakref.ref(arg)
            if k == 2:
                return arg
        return taichi_extract(arg, anno, arg_name)

    mapper._sandbox_taichi_extract_arg = taichi_extract
    mapper._sandbox_extract_arg = extract_arg
    mapper.extract_arg = staticmethod(extract_arg)


if _FAST_LAUNCH:
    _install_template_keys()


# ---------------------------------------------------------------------------- compile cost
# Taichi 1.7.4 turns every kernel instance's Python source into its IR on first launch, also when
# the offline cache then serves the compiled kernel: ``taichi.lang.kernel_impl._get_tree_and_ctx``
# reads each function's source (``inspect.getsourcelines``, per inlined ``ti.func`` call site) and
# the AST transformer writes a debug message for every node it builds
# (``ASTTransformerContext.get_pos_info``: the source line and a caret line, each through
# ``textwrap.wrap``).  Both are pure functions of what they read, computed again and again for the
# same functions and nodes: test_small's first frame with a warm cache made 74,221 messages (4.1 s
# of its 8.8 s in the transformer, cProfile).  The replacements below memoise them, keyed by
# everything the originals read, so the same messages (the IR's debug info, Taichi's error
# messages), the same IR and the same offline-cache keys come out (tests/test_runtime.py compares
# every message of a World's kernels with Taichi's own).  ``SANDBOX_FAST_FRONTEND=0`` turns them off.

_FAST_FRONTEND = os.environ.get("SANDBOX_FAST_FRONTEND", "1") != "0" and tuple(ti.__version__) == (1, 7, 4)


def _install_quick_frontend() -> None:
    import textwrap
    import types
    import weakref

    from taichi.lang import kernel_impl
    from taichi.lang.ast import ast_transformer_utils

    context = ast_transformer_utils.ASTTransformerContext
    if getattr(context, "_sandbox_taichi_get_pos_info", None) is not None:
        return
    taichi_pos_info = context.get_pos_info
    messages: dict = {}

    def get_pos_info(self, node):
        lo, hi = node.lineno, node.end_lineno
        body = getattr(node, "body", None)          # (a For / While / If / def: its first line bounds the message)
        key = (self.file, self.lineno_offset, self.func.func.__name__, self.indent, type(node).__name__, lo, hi,
               node.col_offset, node.end_col_offset, body[0].lineno if isinstance(body, list) and body else None,
               tuple(self.src[lo - 1:hi]))
        msg = messages.get(key)
        if msg is None:
            msg = messages[key] = taichi_pos_info(self, node)
        return msg

    # by function, weakly: a kernel made inside a test or a closure is not kept alive by its entry
    sources = weakref.WeakKeyDictionary()
    files = weakref.WeakKeyDictionary()
    taichi_lines, taichi_file = kernel_impl.getsourcelines, kernel_impl.getsourcefile

    def getsourcelines(obj):
        # (a function's source as first read: a file edited later in the process is not read
        # again, where Taichi's reader would take the new text at the old code's line numbers)
        try:
            got = sources.get(obj)
            if got is None:
                got = sources[obj] = taichi_lines(obj)
        except TypeError:                           # (not weakly referable: read, not kept)
            got = taichi_lines(obj)
        return list(got[0]), got[1]

    def getsourcefile(obj):
        try:
            got = files.get(obj, files)
            if got is files:
                got = files[obj] = taichi_file(obj)
        except TypeError:
            got = taichi_file(obj)
        return got

    fill = functools.lru_cache(maxsize=None)(textwrap.fill)   # kernel_impl fills every source line

    context._sandbox_taichi_get_pos_info = taichi_pos_info
    context.get_pos_info = get_pos_info
    kernel_impl.getsourcelines = getsourcelines
    kernel_impl.getsourcefile = getsourcefile
    kernel_impl.textwrap = types.SimpleNamespace(fill=fill, dedent=textwrap.dedent)


if _FAST_FRONTEND:
    _install_quick_frontend()
