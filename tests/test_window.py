"""The interactive viewer in a real GGUI window under Xvfb, driven by xdotool.

Reference behaviour (README): the window opens titled "particle-sandbox - <scene>", `s`
saves a screenshot of the current frame, escape closes it and the command exits 0.
"""
import os
import shutil
import subprocess
import sys
import time

import pytest

from tests.conftest import ROOT, SCENES, require_arch

pytestmark = pytest.mark.window


@pytest.fixture
def xvfb():
    if not (shutil.which("Xvfb") and shutil.which("xdotool")):
        pytest.skip("Xvfb and xdotool are absent (Debian packages xvfb xdotool)")
    require_arch("vulkan")  # GGUI draws through Vulkan (lavapipe here)
    for n in range(90, 130):
        if not os.path.exists(f"/tmp/.X11-unix/X{n}") and not os.path.exists(f"/tmp/.X{n}-lock"):
            break
    display = f":{n}"
    proc = subprocess.Popen(["Xvfb", display, "-screen", "0", "1024x768x24", "-nolisten", "tcp"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    for _ in range(100):
        if os.path.exists(f"/tmp/.X11-unix/X{n}"):
            break
        time.sleep(0.05)
    yield display
    proc.terminate()
    proc.wait(timeout=10)


def test_window_opens_takes_screenshot_and_closes_on_escape(xvfb, tmp_path):
    env = dict(os.environ, DISPLAY=xvfb, PYTHONPATH=str(ROOT))
    viewer = subprocess.Popen([sys.executable, "-m", "app.cli", str(SCENES / "test_small.toml"), "--arch", "cpu",
                               "--frames", "100000"], cwd=tmp_path, env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True)
    try:
        found = subprocess.run(["xdotool", "search", "--sync", "--name", "particle-sandbox"], env=env,
                               capture_output=True, text=True, timeout=120)
        assert found.returncode == 0, viewer.stderr.read() if viewer.poll() is not None else found.stderr
        win = found.stdout.split()[0]
        time.sleep(1.0)
        subprocess.run(["xdotool", "windowactivate", "--sync", win], env=env, timeout=30)
        shot = tmp_path / "test_small_shot_000.png"
        # the first frame compiles the pipeline (a minute with a cold kernel cache): keep asking
        deadline = time.monotonic() + 240
        while not shot.exists() and time.monotonic() < deadline and viewer.poll() is None:
            subprocess.run(["xdotool", "key", "--window", win, "s"], env=env, timeout=30)
            for _ in range(10):
                time.sleep(0.2)
                if shot.exists():
                    break
        assert shot.exists(), "the s key did not save a screenshot"
        subprocess.run(["xdotool", "key", "--window", win, "Escape"], env=env, timeout=30)
        assert viewer.wait(timeout=60) == 0, viewer.stderr.read()
    finally:
        if viewer.poll() is None:
            viewer.kill()
    import imageio.v3 as iio
    img = iio.imread(shot)
    assert img.shape == (72, 96, 3)
    assert img.reshape(-1, 3).astype(float).var(axis=0).sum() > 50.0
