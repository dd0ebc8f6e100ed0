"""Shared fixtures.

Arch handling: ``ti.init`` resets every field, so each test that needs Taichi asks for a
runtime through ``runtime_for(arch, precision)``; the Vulkan arch (Mesa lavapipe on this
CPU machine) is probed once in a subprocess and its cases skip with the reason where it is
absent.  Nothing here needs a GPU or a display.
"""
from __future__ import annotations

import functools
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCENES = ROOT / "scenes"


# The arch matrix: cpu and vulkan here; bench/gpu_check.sh sets SANDBOX_ARCHES=cpu,cuda on a GPU.
ARCH_MATRIX = [a for a in os.environ.get("SANDBOX_ARCHES", "cpu,vulkan").split(",") if a]


@functools.lru_cache(maxsize=None)
def arch_reason(arch: str) -> str | None:
    """None when ``arch`` starts here (probed in a subprocess), else why not."""
    if arch == "cpu":
        return None
    code = (f"import taichi as ti; ti.init(arch=ti.{arch}, log_level=ti.ERROR);"
            f"import sys; sys.exit(0 if ti.lang.impl.current_cfg().arch == ti.{arch} else 7)")
    try:
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    except subprocess.TimeoutExpired:
        return f"probing the {arch} arch timed out"
    if r.returncode == 0:
        return None
    hint = ("install mesa-vulkan-drivers libvulkan1 for lavapipe" if arch == "vulkan"
            else "needs an NVIDIA GPU (see bench/gpu_check.sh)")
    return (f"{arch} is absent ({hint}): "
            + (r.stderr.strip().splitlines() or ["taichi fell back to cpu"])[-1][:200])


def vulkan_reason() -> str | None:
    return arch_reason("vulkan")


def require_arch(arch: str) -> None:
    reason = arch_reason(arch)
    if reason:
        pytest.skip(reason)


def runtime_for(arch: str = "cpu", precision: str = "f64", threads: int | None = None):
    from sim import runtime
    require_arch(arch)
    return runtime.init(arch, precision, threads=threads)


@pytest.fixture(params=ARCH_MATRIX)
def arch(request) -> str:
    """Arch matrix: cpu and vulkan (lavapipe) here, cpu and cuda on a GPU machine."""
    require_arch(request.param)
    return request.param
