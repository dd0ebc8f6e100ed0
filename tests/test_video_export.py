"""`sandbox run --video`: the codec follows the container (issue 11 item 4), every stream is
probed with imageio-ffmpeg's own ffmpeg (tests/media_probe.py): container, codec names, the
decoded frame count and the decoded audio length.

Reference for the audio length: the track is cut at (frames + 0.5) / fps (app/export.py, so
the last frame is covered); an encoder adds at most its frame padding: AAC two frames of 1024
samples at the source rate (priming + last frame; the mp4 muxer trims the priming, Matroska
does not), Opus trims exactly (pre-skip and end trimming in the container)."""
import io
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tests import media_probe as mp
from tests.conftest import ROOT, SCENES

CHORD = ROOT / "assets" / "chord.wav"     # 2 s, 22050 Hz, mono: longer than every clip here
CHORD_RATE = 22050

# suffix -> (ffmpeg's demuxer name, video codec, audio codec or None)
MATRIX = {
    ".mp4": ("mov,mp4,m4a,3gp,3g2,mj2", "h264", "aac"),
    ".mov": ("mov,mp4,m4a,3gp,3g2,mj2", "h264", "aac"),
    ".mkv": ("matroska,webm", "h264", "aac"),
    ".webm": ("matroska,webm", "vp9", "opus"),
    ".gif": ("gif", "gif", None),
}


def sandbox(*args, env=None, timeout=300):
    return subprocess.run([sys.executable, "-m", "app.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=ROOT, timeout=timeout, env=env)


def last_line(p) -> str:
    lines = p.stderr.strip().splitlines()
    return lines[-1] if lines else ""


def audio_bounds(n_frames: int, fps: float, codec: str) -> tuple[float, float]:
    cut = (n_frames + 0.5) / fps
    slack = {"aac": 2 * 1024 / CHORD_RATE, "opus": 0.002}[codec]
    return cut - 1e-3, cut + slack


def check_clip(path: Path, suffix: str, frames: int, fps: float, size=(96, 72), audio=True) -> None:
    demuxer, vcodec, acodec = MATRIX[suffix]
    s = mp.streams(path)
    assert s["container"] == demuxer and s["video"] == [vcodec], s
    assert s["size"] == size, s
    assert mp.decode_errors(path) == ""
    assert mp.video_frames(path) == frames
    if audio and acodec:
        assert s["audio"] == [acodec], s
        lo, hi = audio_bounds(frames, fps, acodec)
        assert lo <= mp.audio_seconds(path) <= hi
    else:
        assert s["audio"] == [], s


def _frames(n: int, w: int = 96, h: int = 72):
    for i in range(n):
        img = np.zeros((h, w, 3), np.uint8)
        img[:, : (i + 1) * w // n] = (220, 40 * i % 256, 90)
        yield img


# ---------------------------------------------------------------------------- the writer alone

@pytest.mark.parametrize("suffix", list(MATRIX))
def test_writer_codec_follows_the_container(tmp_path, suffix):
    from app.export import VideoWriter
    path = tmp_path / f"clip{suffix}"
    w = VideoWriter(path, 96, 72, 30.0, CHORD, frames=4)
    for img in _frames(4):
        w.add(img)
    w.close()
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]       # renamed, no temporary left
    check_clip(path, suffix, 4, 30.0)
    rep = w.report()
    assert rep["video_codec"] == MATRIX[suffix][1] and rep["audio_codec"] == MATRIX[suffix][2]
    assert rep["frames"] == 4 and rep["crf"] == {".gif": None, ".webm": 31}.get(suffix, 18)


def test_writer_pads_odd_sizes_for_4_2_0(tmp_path):
    from app.export import VideoWriter
    path = tmp_path / "odd.mp4"
    w = VideoWriter(path, 95, 71, 24.0, None)
    for img in _frames(3, 95, 71):
        w.add(img)
    w.close()
    check_clip(path, ".mp4", 3, 24.0, size=(96, 72), audio=False)


def test_writer_failure_names_the_file_and_leaves_no_temporary(tmp_path):
    from app.export import OutputError, VideoWriter
    (tmp_path / "gone").mkdir()
    path = tmp_path / "gone" / "clip.mp4"
    w = VideoWriter(path, 96, 72, 30.0, None)
    (tmp_path / "gone").rmdir()                       # ffmpeg opens its output after the first frame
    with pytest.raises(OutputError) as e:
        for img in _frames(30):
            w.add(img)
        w.close()
    assert "clip.mp4" in str(e.value) and "ffmpeg" in str(e.value)
    assert not list(tmp_path.rglob("*.sandbox-tmp"))
    assert not mp.processes_mentioning(str(path))


def test_progress_bar_shows_frames_simulated_time_and_eta():
    from rich.console import Console

    from app.export import _Progress
    buf = io.StringIO()
    bar = _Progress(10, "test_small", True, console=Console(file=buf, force_terminal=True, width=160,
                                                             color_system=None))
    for k in range(3):
        time.sleep(0.05)
        bar.advance(sim_time=(k + 1) / 30)
    bar.bar.refresh()
    bar.close()
    text = buf.getvalue()
    assert "3/10" in text and "t = 0.100 s simulated" in text and "ETA" in text, text[-300:]


# ---------------------------------------------------------------------------- the CLI

@pytest.mark.parametrize("args, flag", [
    (("--video", "{tmp}/clip.avi"), "--video"),
    (("--video", "{tmp}/clip"), "--video"),
    (("--video", "{tmp}/c.mp4", "--crf", "52"), "--crf"),
    (("--video", "{tmp}/c.webm", "--crf", "64"), "--crf"),
    (("--video", "{tmp}/c.gif", "--crf", "20"), "--crf"),
    (("--crf", "20"), "--crf"),
    (("--video", "{tmp}/c.mp4", "--fps", "0"), "--fps"),
    (("--video", "{tmp}/c.mp4", "--fps", "nan"), "--fps"),
    (("--fps", "24"), "--fps"),
    (("--every", "0"), "--every"),
    (("--every", "x"), "--every"),
])
def test_bad_video_flags_exit_2_naming_the_flag(tmp_path, args, flag):
    p = sandbox("run", SCENES / "test_small.toml", "--frames", 2, "--out", tmp_path / "o",
                *(a.format(tmp=tmp_path) for a in args))
    assert p.returncode == 2, p.stderr
    lines = [s for s in p.stderr.strip().splitlines() if not s.startswith("[Taichi]")]
    assert len(lines) == 1 and flag in lines[0], p.stderr
    assert not (tmp_path / "o").exists() and not list(tmp_path.glob("c*"))


def test_webm_gets_vp9_and_opus_and_run_writes_files_with_a_display(tmp_path):
    # Before: .webm got H.264 + AAC (BrokenPipe), and `run` without --headless opened the
    # window where a display exists, dropping --out / --video.  DISPLAY is set here (to
    # nothing that answers): run must stay headless and write everything.
    out, video = tmp_path / "o", tmp_path / "a.webm"
    env = {**os.environ, "DISPLAY": ":77"}
    p = sandbox("run", SCENES / "test_audio.toml", "--frames", 4, "--out", out, "--arch", "cpu", "--video", video,
                env=env)
    assert p.returncode == 0, p.stderr
    assert len(list(out.glob("frame_*.png"))) == 4
    check_clip(video, ".webm", 4, 30.0)
    doc = json.loads((out / "run.json").read_text())
    enc = doc["video_encoding"]
    assert enc["container"] == "webm" and enc["video_codec"] == "vp9" and enc["audio_codec"] == "opus"
    assert enc["frames"] == 4 and enc["fps"] == 30.0 and doc["complete"] is True


def test_every_writes_every_nth_frame_and_a_real_time_video(tmp_path):
    # 7 frames, every 3rd written: frames 0, 3, 6; the simulation still runs all 7 (6 x 2 steps);
    # the video's default rate is fps / every = 10 fps, so it lasts as long as the simulation
    out, video = tmp_path / "o", tmp_path / "e.gif"
    p = sandbox("run", SCENES / "test_small.toml", "--frames", 7, "--every", 3, "--out", out, "--arch", "cpu",
                "--video", video)
    assert p.returncode == 0, p.stderr
    assert sorted(f.name for f in out.glob("frame_*.png")) == ["frame_00000.png", "frame_00003.png",
                                                               "frame_00006.png"]
    doc = json.loads((out / "run.json").read_text())
    assert doc["frames"] == 7 and doc["steps"] == 6 * 2 and doc["frames_written"] == 3 and doc["every"] == 3
    assert len(doc["health_series"]) == 7
    check_clip(video, ".gif", 3, 10.0, audio=False)
    assert doc["video_encoding"]["fps"] == 10.0


def test_explicit_fps_and_crf_reach_the_encoder(tmp_path):
    out, video = tmp_path / "o", tmp_path / "c.mkv"
    p = sandbox("run", SCENES / "test_small.toml", "--frames", 3, "--out", out, "--arch", "cpu", "--no-png",
                "--video", video, "--fps", 12, "--crf", 30)
    assert p.returncode == 0, p.stderr
    check_clip(video, ".mkv", 3, 12.0, audio=False)
    enc = json.loads((out / "run.json").read_text())["video_encoding"]
    assert enc["fps"] == 12.0 and enc["crf"] == 30
    r = subprocess.run([mp.ffmpeg(), "-hide_banner", "-i", str(video)], capture_output=True, text=True)
    assert "12 fps" in r.stderr, r.stderr
