"""`sandbox run` end to end: frames, run.json and state.npz as DESIGN.md specifies, and the
exit-3 contract for numerical failures."""
import json
import subprocess
import sys

import numpy as np

from tests.conftest import ROOT, SCENES, SMALL_RUN_FRAMES

RUN_FIELDS = ("scene", "arch", "precision", "particle_count", "frames", "steps", "wall_time_s", "stage_ms",
              "stages_run", "clusters", "contacts", "health", "time_to_first_frame_s")
HEALTH_FIELDS = ("kinetic_energy", "potential_energy", "total_energy", "linear_momentum", "nonfinite_count",
                 "outside_domain", "penetration_max", "penetration_mean", "contacts", "contact_overflow")


def sandbox(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "app.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=ROOT, timeout=timeout)


def test_run_writes_frames_run_json_and_state(small_cpu_run):
    out = small_cpu_run                     # `sandbox run test_small.toml --frames 4 --arch cpu` (conftest)
    import imageio.v3 as iio
    frames = sorted(out.glob("frame_*.png"))
    assert [f.name for f in frames] == [f"frame_{i:05d}.png" for i in range(SMALL_RUN_FRAMES)]
    for f in frames:
        img = iio.imread(f)
        assert img.shape == (72, 96, 3) and img.dtype == np.uint8
        assert img.reshape(-1, 3).astype(float).var(axis=0).sum() > 50.0   # not blank
    state = np.load(out / "state.npz")
    n = json.loads((out / "run.json").read_text())["particle_count"]
    assert set(state.files) == {"x", "v", "m", "r"}
    for k, shape in (("x", (n, 3)), ("v", (n, 3)), ("m", (n,)), ("r", (n,))):
        assert state[k].dtype == np.float64 and state[k].shape == shape
    doc = json.loads((out / "run.json").read_text())
    for k in RUN_FIELDS:
        assert k in doc, k
    for k in HEALTH_FIELDS:
        assert k in doc["health"], k
    assert doc["arch"] == "cpu" and doc["frames"] == SMALL_RUN_FRAMES and doc["steps"] == 2 * (SMALL_RUN_FRAMES - 1)
    assert doc["particle_count"] == 9 * 9 * 9
    assert "integrate_velocities" in doc["stages_run"] and "integrate_positions" in doc["stages_run"]
    assert "emission" not in doc["stages_run"]          # nothing is emitted later: stage skipped
    assert doc["health"]["nonfinite_count"] == 0 and doc["health"]["outside_domain"] == 0
    assert all(v >= 0 for v in doc["stage_ms"].values())
    # the paper's cluster events, one entry per step: every particle is in exactly one cluster
    ev = doc["cluster_events"]
    assert ev["step"] == list(range(doc["steps"]))
    for count, largest, hist in zip(ev["cluster_count"], ev["cluster_largest"], ev["cluster_size_histogram_log2"]):
        assert 1 <= largest and count >= 1 and sum(hist) == count


def test_frames_change_over_time(small_cpu_run):
    import imageio.v3 as iio
    a, b = iio.imread(small_cpu_run / "frame_00000.png"), iio.imread(small_cpu_run / "frame_00003.png")
    assert np.abs(a.astype(int) - b.astype(int)).sum() > 0


def test_numerical_blow_up_exits_3_naming_step_particle_stage(tmp_path):
    # gravity of 1e9 m/s^2 (the largest a scene may give): after one velocity update (h = 1/60 s)
    # |v| ~ 1.7e7 m/s, past the speed limit of 1e6 m/s
    scene = (SCENES / "test_small.toml").read_text().replace("gravity = [0.0, -9.81, 0.0]",
                                                             "gravity = [0.0, -1e9, 0.0]")
    scene = scene.replace("[domain]\nmin = [-0.5, 0.0, -0.5]\nmax = [0.5, 1.0, 0.5]\n", "")
    # contacts off: the blow-up is in the dynamics, and detecting 1e33 m displacements is moot
    scene = scene.replace("restitution = 0.5\n", "restitution = 0.5\nstages = { collisions = false }\n")
    path = tmp_path / "boom.toml"
    path.write_text(scene)
    p = sandbox("run", path, "--headless", "--frames", 3, "--out", tmp_path / "o", "--arch", "cpu")
    assert p.returncode == 3, p.stderr
    msg = p.stderr.strip().splitlines()[-1]
    assert "step 0" in msg and "particle 0" in msg and "stage integrate_velocities" in msg, msg  # |v| passes the limit first
    assert "Traceback" not in p.stderr
    doc = json.loads((tmp_path / "o" / "run.json").read_text())
    assert doc["status"] == "numerical_failure" and doc["failure"]["stage"] == "integrate_velocities"
    assert doc["complete"] is False and doc["exit_code"] == 3 and doc["frames_written"] == doc["frames"]
    assert not (tmp_path / "o" / "state.npz").exists()        # no state of a blown-up run


def test_sandbox_without_display_says_headless(tmp_path):
    env_run = subprocess.run([sys.executable, "-m", "app.cli", str(SCENES / "test_small.toml"), "--frames", "2",
                              "--out", str(tmp_path / "h"), "--arch", "cpu"], capture_output=True, text=True,
                             cwd=ROOT, env={k: v for k, v in __import__("os").environ.items()
                                            if k not in ("DISPLAY", "WAYLAND_DISPLAY")})
    assert env_run.returncode == 0, env_run.stderr
    assert "running headless" in env_run.stderr
    assert len(list((tmp_path / "h").glob("frame_*.png"))) == 2


def test_video_export_has_every_frame(tmp_path):
    out, video = tmp_path / "o", tmp_path / "clip.mp4"
    p = sandbox("run", SCENES / "test_small.toml", "--headless", "--frames", 5, "--out", out, "--arch", "cpu",
                "--video", video, "--no-png")
    assert p.returncode == 0, p.stderr
    assert not list(out.glob("frame_*.png"))
    import imageio_ffmpeg
    reader = imageio_ffmpeg.read_frames(str(video))
    meta = next(reader)
    assert tuple(meta["size"]) == (96, 72)
    n = sum(1 for _ in reader)
    assert n == 5


def test_bench_writes_json_per_arch(tmp_path):
    js = tmp_path / "b.json"
    p = sandbox("bench", SCENES / "test_small.toml", "--arch", "cpu", "--frames", 1, "--repeats", 1, "--json", js)
    assert p.returncode == 0, p.stderr
    doc = json.loads(js.read_text())
    (res,) = doc["results"]
    assert res["arch"] == "cpu" and res["steps"] == 2 and res["ms_per_step"] > 0
    assert set(res["stage_ms"]) == set(res["stages_run"])


def _streams(path):
    import imageio_ffmpeg
    p = subprocess.run([imageio_ffmpeg.get_ffmpeg_exe(), "-hide_banner", "-i", str(path)], capture_output=True,
                       text=True)
    return [line for line in p.stderr.splitlines() if "Stream #" in line]


def test_audio_scene_streams_particles_and_muxes_its_sound(tmp_path):
    out, video = tmp_path / "o", tmp_path / "a.mp4"
    p = sandbox("run", SCENES / "test_audio.toml", "--headless", "--frames", 6, "--out", out, "--arch", "cpu",
                "--video", video)
    assert p.returncode == 0, p.stderr
    doc = json.loads((out / "run.json").read_text())
    assert "emission" in doc["stages_run"]
    live = [h["live_particles"] for h in doc["health_series"]]
    assert live == sorted(live) and live[-1] > live[0]          # particles enter over time
    streams = _streams(video)
    assert any("Video:" in s for s in streams) and any("Audio:" in s for s in streams), streams


def test_bad_audio_file_exits_2_naming_the_file(tmp_path):
    (tmp_path / "noise.wav").write_bytes(b"RIFF this is not a wave file at all" * 10)
    scene = (SCENES / "test_audio.toml").read_text().replace("../assets/chord.wav", "noise.wav")
    path = tmp_path / "s.toml"
    path.write_text(scene)
    p = sandbox("run", path, "--headless", "--frames", 2, "--out", tmp_path / "o", "--arch", "cpu")
    assert p.returncode == 2
    line = p.stderr.strip().splitlines()[-1]
    assert line.startswith("s.toml: particles[0].file:") and "noise.wav" in line, line
    assert not (tmp_path / "o").exists()


def test_audio_shorter_than_the_video_is_muxed_whole(tmp_path):
    # Reference: the video sets the length; a shorter track leaves silence after it (the
    # demo's 4 s drum loop under a 5 s video once broke ffmpeg's pipe with -shortest).
    import soundfile as sf
    rate = 44100
    t = np.arange(int(0.1 * rate)) / rate
    sf.write(tmp_path / "blip.wav", 0.5 * np.sin(2 * np.pi * 440 * t), rate)
    scene = (SCENES / "test_audio.toml").read_text().replace("../assets/chord.wav", "blip.wav")
    (tmp_path / "s.toml").write_text(scene)
    video = tmp_path / "v.mp4"
    p = sandbox("run", tmp_path / "s.toml", "--headless", "--frames", 9, "--out", tmp_path / "o", "--arch", "cpu",
                "--video", video, "--no-png")
    assert p.returncode == 0, p.stderr
    streams = _streams(video)
    assert any("Audio:" in s for s in streams), streams
    import imageio_ffmpeg
    reader = imageio_ffmpeg.read_frames(str(video))
    next(reader)
    assert sum(1 for _ in reader) == 9
