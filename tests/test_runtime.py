"""sim.runtime's cheaper kernel launch: the same template keys and attribute reads as Taichi's.

Reference: Taichi 1.7.4's own ``TaichiCallableTemplateMapper.extract_arg`` (kept as
``_sandbox_taichi_extract_arg``) and its ``ti.data_oriented`` reader.  Keys decide which compiled
instance a launch runs, so equal keys mean the same kernels and the same bits.
"""
import numpy as np
import pytest
import taichi as ti
from taichi.lang import kernel_impl

from sim import runtime

pytestmark = pytest.mark.skipif(not runtime._FAST_LAUNCH, reason="fast launch off (SANDBOX_FAST_LAUNCH=0 or "
                                "another Taichi than 1.7.4)")


@pytest.fixture(scope="module", autouse=True)
def _cpu():
    runtime.init("cpu", "f32", threads=1)


@runtime.data_oriented
class Holder:
    def __init__(self, n=4):
        self.values = ti.field(ti.f32, n)
        self.scale = 2.0

    @property
    def size(self):
        return self.values.shape[0]

    @ti.kernel
    def fill(self, v: ti.f32):
        for i in self.values:
            self.values[i] = v * self.scale


class Subclass(Holder):      # not decorated again: Taichi's reader still binds its kernels
    @ti.kernel
    def add(self, v: ti.f32):
        for i in self.values:
            self.values[i] += v


def _key(extract, arg, anno):
    try:
        return extract(arg, anno, "x")
    except Exception as e:      # a list as a template: Taichi cannot take a weak reference; nor can we
        return ("raises", type(e))


def test_template_keys_are_taichis():
    mapper = kernel_impl.TaichiCallableTemplateMapper
    ours, theirs = mapper.extract_arg, mapper._sandbox_taichi_extract_arg
    assert ours is not theirs
    holder, other = Holder(), Holder()
    f = ti.field(ti.i32, 3)
    vec = ti.Vector.field(3, ti.f64, 2)
    cases = [holder, other, f, vec, f.snode, 3, True, False, 0.5, "name", (f, vec), (holder, 1), [f], {"a": 1},
             None, np.float64(2.0)]
    annotations = [ti.template(), ti.f64, ti.i32]
    for anno in annotations:
        for arg in cases:
            assert _key(ours, arg, anno) == _key(theirs, arg, anno), (arg, anno)
    arr = np.zeros((3, 2), np.float32)
    nd = ti.types.ndarray(dtype=ti.f32, ndim=2)
    assert ours(arr, nd, "x") == theirs(arr, nd, "x")
    # two objects of one class stay two instances; one object is one key
    assert ours(holder, ti.template(), "x") != ours(other, ti.template(), "x")
    assert ours(holder, ti.template(), "x") == ours(holder, ti.template(), "x")


def test_the_fast_reader_gives_taichis_attributes_and_bound_kernels():
    h = Holder()
    assert h.scale == 2.0 and h.size == 4 and isinstance(h.values, ti.Field)
    assert type(h.fill).__name__ == "_BoundedDifferentiableMethod"
    h.fill(1.5)
    np.testing.assert_array_equal(h.values.to_numpy(), np.full(4, 3.0, np.float32))
    with pytest.raises(AttributeError):
        _ = h.missing
    s = Subclass(2)
    s.fill(1.0)
    s.add(0.5)
    np.testing.assert_array_equal(s.values.to_numpy(), np.full(2, 2.5, np.float32))


def test_a_launch_with_objects_compiles_one_instance_per_object():
    @ti.kernel
    def copy(dst: ti.template(), src: ti.template(), k: ti.f32):
        for i in dst.values:
            dst.values[i] = src.values[i] * k

    a, b = Holder(), Holder()
    a.fill(1.0)
    copy(b, a, 3.0)
    copy(b, a, 3.0)
    np.testing.assert_array_equal(b.values.to_numpy(), np.full(4, 6.0, np.float32))
    copy(a, b, 0.5)
    np.testing.assert_array_equal(a.values.to_numpy(), np.full(4, 3.0, np.float32))
    assert len(copy._primal.mapper.mapping) == 2        # (b, a) and (a, b)


@pytest.mark.skipif(not runtime._FAST_FRONTEND, reason="quick frontend off (SANDBOX_FAST_FRONTEND=0 or another Taichi)")
def test_the_memoised_frontend_gives_taichis_messages_sources_and_errors(monkeypatch):
    # Reference: Taichi's own ``ASTTransformerContext.get_pos_info`` (kept as
    # ``_sandbox_taichi_get_pos_info``), ``inspect.getsourcelines`` / ``getsourcefile`` and
    # ``textwrap.fill``: for every node and function that a World's kernels transform (a fresh
    # program: all of them again, the memo already full from the other tests or not), the
    # memoised answers equal what the originals compute now.  A compile error still names its
    # file, line and caret.
    import inspect
    import textwrap

    from taichi.lang.ast import ast_transformer_utils

    from app.builder import build_world
    from app.scene import load_scene
    from tests.conftest import SCENES
    context = ast_transformer_utils.ASTTransformerContext
    memo_pos, taichi_pos = context.get_pos_info, context._sandbox_taichi_get_pos_info
    memo_lines, memo_file, memo_fill = kernel_impl.getsourcelines, kernel_impl.getsourcefile, kernel_impl.textwrap.fill
    seen = {"pos": 0, "lines": 0, "fill": 0}

    def pos(self, node):
        got = memo_pos(self, node)
        assert got == taichi_pos(self, node)
        seen["pos"] += 1
        return got

    def lines(obj):
        got = memo_lines(obj)
        assert got == inspect.getsourcelines(obj) and memo_file(obj) == inspect.getsourcefile(obj)
        seen["lines"] += 1
        return got

    def fill(text, **kw):
        got = memo_fill(text, **kw)
        assert got == textwrap.fill(text, **kw)
        seen["fill"] += 1
        return got

    monkeypatch.setattr(context, "get_pos_info", pos)
    monkeypatch.setattr(kernel_impl, "getsourcelines", lines)
    monkeypatch.setattr(kernel_impl.textwrap, "fill", fill)
    runtime.init("cpu", "f32", threads=1)
    scene = load_scene(SCENES / "test_small.toml")
    w, _ = build_world(scene)
    w.advance(scene.meta.substeps)
    assert seen["pos"] > 10_000 and seen["lines"] > 100 and seen["fill"] > 1_000, seen

    @ti.kernel
    def broken(x: ti.types.ndarray()) -> ti.i32:
        return x.undefined_attribute      # line of the error

    with pytest.raises(ti.TaichiCompilationError) as e:
        broken(np.zeros(2, np.int32))
    line = inspect.getsourcelines(broken.__wrapped__ if hasattr(broken, "__wrapped__") else broken)[1] + 2
    assert f'line {line}, in broken' in str(e.value) and "x.undefined_attribute" in str(e.value), str(e.value)
    runtime.init("cpu", "f32", threads=1)    # (the module's runtime again)
