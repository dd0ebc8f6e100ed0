"""Checkpoints and resume (issue 13 item 2): ``--checkpoint-every K`` saves the full state
(positions, velocities, warm-start impulses, the emission cursor = live count, step and frame
counters) atomically into the output folder; after SIGINT / SIGTERM the same command with
``--resume DIR`` continues from the last checkpoint and, in deterministic mode (cpu), ends
with a state.npz bitwise equal to the uninterrupted run's."""
import contextlib
import io
import json
import signal
import subprocess
import sys

import numpy as np
import pytest

from tests import media_probe as mp
from tests.conftest import ROOT, SCENES, signal_mid_run

FRAMES = 30
EVERY = 12          # the first checkpoint at frame 12 (t = 0.4 s): the block has landed, warm start in use


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """test_small with the cpu's own solver order (physics.solver = "auto" -> "cluster"):
    its "parallel" order compiles a sweep kernel per colour count, minutes on a loaded
    2-core machine, for no extra coverage here."""
    path = tmp_path_factory.mktemp("scene") / "small.toml"
    path.write_text((SCENES / "test_small.toml").read_text().replace('solver = "parallel"', 'solver = "auto"'))
    return path


def sandbox(*args, **kw):
    return subprocess.run([sys.executable, "-m", "app.cli", *map(str, args)], cwd=ROOT, capture_output=True,
                          text=True, timeout=600, **kw)


def refused_here(*args) -> tuple[int, str]:
    """``sandbox ARGS`` in this process, for a refusal that comes before anything is built (no
    Taichi runtime, no interpreter to start): (exit status, stderr)."""
    from app.cli import main
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        rc = main([str(a) for a in args])
    return rc, err.getvalue()


def one_line(err: str) -> str:
    lines = [s for s in err.strip().splitlines() if s.strip() and not s.startswith("[Taichi]")]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory, small):
    out = tmp_path_factory.mktemp("ref") / "o"
    p = sandbox("run", small, "--frames", FRAMES, "--out", out, "--arch", "cpu", "--no-png")
    assert p.returncode == 0, p.stderr
    return np.load(out / "state.npz")


def _interrupt(small, out, sig, *extra):
    """Start a checkpointing run, stop it with ``sig`` two frames after a checkpoint."""
    return signal_mid_run(["run", small, "--frames", FRAMES, "--out", out, "--arch", "cpu", "--checkpoint-every",
                           EVERY, *extra],
                          lambda: (out / "checkpoint.npz").exists() and (out / f"frame_{EVERY + 2:05d}.png").exists(),
                          sig, seconds=400)


@pytest.mark.parametrize("sig, code, video", [(signal.SIGINT, 130, None), (signal.SIGTERM, 143, "clip.mp4")],
                         ids=["SIGINT", "SIGTERM+video"])
def test_resume_after_a_signal_ends_bitwise_equal(tmp_path, small, uninterrupted, sig, code, video):
    out = tmp_path / "o"
    extra = ["--video", str(out / video)] if video else []
    rc, err = _interrupt(small, out, sig, *extra)
    assert rc == code, err
    stopped = json.loads((out / "run.json").read_text())
    assert stopped["complete"] is False and stopped["checkpoint_frame"] is not None
    assert stopped["checkpoint_frame"] % EVERY == 0 and stopped["checkpoint_frame"] < FRAMES - 1
    assert not list(out.glob("*.sandbox-tmp"))                   # the checkpoint was written whole
    with np.load(out / "checkpoint.npz") as cp:                  # it carries resting contacts' impulses
        assert cp["has_previous"] and np.any(cp["field/previous_impulse"] != 0)

    p = sandbox("run", small, "--frames", FRAMES, "--arch", "cpu", "--checkpoint-every", EVERY,
                "--resume", out, *extra)
    assert p.returncode == 0, p.stderr
    doc = json.loads((out / "run.json").read_text())
    assert doc["complete"] is True and doc["resumed_from"]["frame"] == stopped["checkpoint_frame"]
    assert doc["frames"] == FRAMES and [h["frame"] for h in doc["health_series"]] == list(range(FRAMES))
    assert doc["steps"] == (FRAMES - 1) * 2
    assert sorted(p.name for p in out.glob("frame_*.png")) == [f"frame_{i:05d}.png" for i in range(FRAMES)]
    state = np.load(out / "state.npz")
    for k in ("x", "v", "m", "r"):
        assert np.array_equal(state[k], uninterrupted[k]), k                # bitwise
    if video:
        assert doc["video_encoding"]["frames"] == FRAMES and mp.decode_errors(out / video) == ""


def test_resume_refuses_what_it_cannot_continue(tmp_path, small):
    out = tmp_path / "o"
    p = sandbox("run", small, "--frames", 8, "--out", out, "--arch", "cpu", "--no-png")
    assert p.returncode == 0, p.stderr
    rc, err = refused_here("run", small, "--frames", 8, "--resume", out, "--arch", "cpu")
    assert rc == 2 and "holds no checkpoint.npz" in one_line(err)

    p = sandbox("run", small, "--frames", 8, "--out", out, "--force", "--arch", "cpu", "--no-png",
                "--checkpoint-every", 3)
    assert p.returncode == 0 and (out / "checkpoint.npz").is_file(), p.stderr
    p = sandbox("run", small, "--frames", 9, "--resume", out, "--arch", "cpu", "--no-png")
    assert p.returncode == 2 and "of another run: frames was 8, now 9" in one_line(p.stderr)
    rc, err = refused_here("run", small, "--frames", 8, "--resume", out, "--arch", "cpu", "--no-png", "--force")
    assert rc == 2 and "--force would remove it" in one_line(err)
    rc, err = refused_here("run", small, "--frames", 8, "--resume", out, "--out", tmp_path / "elsewhere",
                           "--arch", "cpu")
    assert rc == 2 and "--resume" in one_line(err)
    rc, err = refused_here("run", small, "--frames", 8, "--resume", out, "--arch", "cpu", "--no-png",
                           "--video", out / "v.mp4")
    assert rc == 2 and "the video is made again from the PNG frames" in one_line(err)

    (out / "checkpoint.npz").write_bytes((out / "checkpoint.npz").read_bytes()[:100])   # truncated
    rc, err = refused_here("run", small, "--frames", 8, "--resume", out, "--arch", "cpu", "--no-png")
    assert rc == 2 and "is not a readable checkpoint" in one_line(err)


def test_force_removes_a_checkpoint_and_a_checkpoint_marks_the_folder(tmp_path):
    from app.export import holds_run, run_files
    (tmp_path / "checkpoint.npz").write_bytes(b"x")
    assert holds_run(tmp_path) and tmp_path / "checkpoint.npz" in run_files(tmp_path)


def test_save_and_load_state_round_trip_in_process(small):
    """World.save_state / load_state: a world restored from a checkpoint steps exactly as the
    original (cpu, deterministic), warm-start impulses included."""
    from app.builder import build_world
    from app.scene import load_scene
    from tests.conftest import runtime_for
    scene = load_scene(small)
    runtime_for("cpu", "f32")
    world, _ = build_world(scene, deterministic=True)
    world.advance(40)                   # the block has landed (0.28 s of fall): resting contacts
    saved = world.save_state()
    assert saved["has_previous"] and np.any(saved["field/previous_impulse"] != 0)   # warm start in use
    world.advance(8)
    want = world.arrays()
    world.load_state(saved)
    assert world.step_index == 40
    world.advance(8)
    got = world.arrays()
    for k in ("x", "v"):
        assert np.array_equal(got[k], want[k]), k
    bad = dict(saved, **{"field/particle_x": saved["field/particle_x"][:-1]})
    with pytest.raises(ValueError, match="particle_x"):
        world.load_state(bad)
