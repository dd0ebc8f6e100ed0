"""Arch matrix: the same scene on cpu and vulkan (lavapipe here) gives the same result.

Reference: the cpu run.  Tolerance from precision: the two backends may round each of the
~4 floating-point operations of a step differently (FMA contraction, division), so after
k steps positions agree to 8 k eps (1 + max|x|), eps = 2^-23 in f32.
"""
import json

import numpy as np
import pytest

from tests.conftest import ARCH_MATRIX, SCENES, SMALL_RUN_FRAMES, require_arch
from tests.test_cli import sandbox


@pytest.mark.parametrize("other", [a for a in ARCH_MATRIX if a != "cpu"])
def test_other_arch_matches_cpu(small_cpu_run, tmp_path, other):
    require_arch(other)
    cpu_run = small_cpu_run
    out = tmp_path / other
    p = sandbox("run", SCENES / "test_small.toml", "--headless", "--frames", SMALL_RUN_FRAMES, "--out", out,
                "--arch", other)
    assert p.returncode == 0, p.stderr
    doc = json.loads((out / "run.json").read_text())
    assert doc["arch"] == other
    a, b = np.load(cpu_run / "state.npz"), np.load(out / "state.npz")
    k = doc["steps"]
    eps = 2.0 ** -23
    tol = 8 * k * eps * (1 + np.abs(a["x"]).max())
    np.testing.assert_allclose(b["x"], a["x"], rtol=0, atol=tol)
    np.testing.assert_allclose(b["v"], a["v"], rtol=0, atol=8 * k * eps * (1 + np.abs(a["v"]).max()))
    np.testing.assert_array_equal(b["m"], a["m"])
    # the frames agree too: at most a few pixels on sphere silhouettes may differ
    import imageio.v3 as iio
    fa = iio.imread(cpu_run / "frame_00003.png").astype(int)
    fb = iio.imread(out / "frame_00003.png").astype(int)
    assert np.mean(np.abs(fa - fb)) < 1.0
