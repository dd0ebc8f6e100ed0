"""Shared fixtures.

Arch handling: ``ti.init`` resets every field, so each test that needs Taichi asks for a
runtime through ``runtime_for(arch, precision)``; the Vulkan arch (Mesa lavapipe on this
CPU machine) is probed once in a subprocess and its cases skip with the reason where it is
absent.  Nothing here needs a GPU or a display.
"""
from __future__ import annotations

import functools
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCENES = ROOT / "scenes"


@functools.lru_cache(maxsize=None)
def vulkan_reason() -> str | None:
    """None when the vulkan arch starts here, else why not."""
    code = ("import taichi as ti; ti.init(arch=ti.vulkan, log_level=ti.ERROR);"
            "import sys; sys.exit(0 if ti.lang.impl.current_cfg().arch == ti.vulkan else 7)")
    try:
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    except subprocess.TimeoutExpired:
        return "probing the vulkan arch timed out"
    if r.returncode == 0:
        return None
    return ("Vulkan is absent (install mesa-vulkan-drivers libvulkan1 for lavapipe): "
            + (r.stderr.strip().splitlines() or ["taichi fell back to cpu"])[-1][:200])


def require_arch(arch: str) -> None:
    if arch == "vulkan":
        reason = vulkan_reason()
        if reason:
            pytest.skip(reason)
    elif arch == "cuda":
        pytest.skip("cuda needs a GPU machine (see bench/gpu_check.sh)")


def runtime_for(arch: str = "cpu", precision: str = "f64", threads: int | None = None):
    from sim import runtime
    require_arch(arch)
    return runtime.init(arch, precision, threads=threads)


@pytest.fixture(params=["cpu", "vulkan"])
def arch(request) -> str:
    """Arch matrix for this CPU machine: cpu and vulkan (lavapipe)."""
    require_arch(request.param)
    return request.param
