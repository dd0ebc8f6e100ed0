"""Output that never lies (issue 13 item 1): a run owns its folder, files appear whole
(temporary name, then rename), run.json is rewritten on every way out with the status and
the last whole frame, SIGINT / SIGTERM stop at a frame boundary with a playable video and no
encoder left behind, an internal error is one line and a logged traceback."""
import errno
import json
import os
import signal
import subprocess
import sys

import pytest

from tests import media_probe as mp
from tests.conftest import ROOT, SCENES, signal_mid_run

SMALL = SCENES / "test_small.toml"


def run_json(out):
    return json.loads((out / "run.json").read_text())


def temporaries(root):
    return sorted(p.name for p in root.rglob("*.sandbox-tmp"))


def one_line(err: str) -> str:
    lines = [s for s in err.strip().splitlines() if s.strip() and not s.startswith("[Taichi]")]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


def main_in_process(capsys, *args) -> tuple[int, str]:
    """``sandbox ...`` in this process (so a test can monkeypatch the exporter)."""
    from app.cli import main
    rc = main([str(a) for a in args])
    return rc, capsys.readouterr().err


# ---------------------------------------------------------------------------- signals

@pytest.mark.parametrize("sig, code, status, scene, clip", [
    (signal.SIGINT, 130, "interrupted", "test_small.toml", "clip.mp4"),
    (signal.SIGTERM, 143, "terminated", "test_audio.toml", "clip.webm"),    # with sound: cut at the last frame
], ids=["SIGINT", "SIGTERM"])
def test_signal_stops_at_a_frame_boundary_with_a_playable_video(tmp_path, sig, code, status, scene, clip):
    out = tmp_path / "o"
    video = out / clip
    def mid_run():
        assert run_json(out)["status"] == "running" and run_json(out)["complete"] is False
        assert mp.processes_mentioning(str(video)), "the encoder runs while frames come"

    rc, err = signal_mid_run(["run", SCENES / scene, "--frames", "400", "--out", out, "--arch", "cpu",
                              "--video", video], lambda: (out / "frame_00001.png").exists(), sig,
                             before_signal=mid_run)          # the first frames exist: mid-run
    assert rc == code, err
    line = one_line(err)
    assert status in line and signal.Signals(sig).name in line and "run.json" in line, line

    doc = run_json(out)
    assert doc["complete"] is False and doc["status"] == status and doc["exit_code"] == code
    n = doc["frames_written"]
    assert sorted(p.name for p in out.glob("frame_*.png")) == [f"frame_{i:05d}.png" for i in range(n)]
    assert n >= 2 and doc["last_frame"] == n - 1 and doc["frames"] == len(doc["health_series"]) == n
    assert doc["state_frame"] == n - 1 and (out / "state.npz").is_file()     # the state of the last whole frame
    assert doc["video_encoding"]["frames"] == n
    assert mp.decode_errors(video) == ""                    # closed properly: moov atom written
    assert mp.video_frames(video) == n
    if mp.streams(video)["audio"]:
        # the sound is cut where the last frame ends, (n + 0.5) / fps, by a stream copy, which
        # cuts at an Opus packet boundary (20 ms); it still covers the last frame (n / fps)
        assert doc["video_encoding"]["audio_trimmed"] is True
        seconds, cut = mp.audio_seconds(video), (n + 0.5) / 30.0
        assert abs(seconds - cut) <= 0.021 and seconds >= n / 30.0, seconds
    assert not mp.processes_mentioning(str(video)), "an ffmpeg outlived the run"
    assert temporaries(tmp_path) == []


# ---------------------------------------------------------------------------- the folder

def _earlier_run(out):
    """A folder as an earlier run leaves it, plus files that are not the sandbox's."""
    (out / "plots").mkdir(parents=True)
    (out / "run.json").write_text(json.dumps({"status": "ok", "video": str(out / "old.webm")}))
    for i in range(8):
        (out / f"frame_{i:05d}.png").write_bytes(b"old")
    for name in ("state.npz", "old.webm", "frame_00008.png.sandbox-tmp", "plots/energy.png"):
        (out / name).write_bytes(b"old")
    for name in ("notes.txt", "frame_notes.png", "plots/mine.txt"):
        (out / name).write_text("mine")


def listing(root):
    return sorted(str(p.relative_to(root)) for p in root.rglob("*"))


@pytest.mark.parametrize("marker", ["run.json", "frame_00000.png", "state.npz"])
def test_a_folder_holding_a_run_is_refused(tmp_path, marker):
    out = tmp_path / "o"
    out.mkdir()
    (out / marker).write_bytes(b"old")
    (out / "notes.txt").write_text("mine")
    before = listing(out)
    p = subprocess.run([sys.executable, "-m", "app.cli", "run", str(SMALL), "--frames", "2", "--out", str(out)],
                       cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert p.returncode == 2
    line = one_line(p.stderr)
    assert str(out) in line and "--force" in line and "--out" in line, line
    assert listing(out) == before


def test_force_clears_the_earlier_run_and_nothing_else(tmp_path, capsys):
    out = tmp_path / "o"
    _earlier_run(out)
    rc, err = main_in_process(capsys, "run", SMALL, "--frames", 2, "--out", out, "--arch", "cpu", "--force")
    assert rc == 0, err
    assert listing(out) == ["frame_00000.png", "frame_00001.png", "frame_notes.png", "notes.txt", "plots",
                            "plots/mine.txt", "run.json", "state.npz"]
    assert (out / "frame_00000.png").read_bytes() != b"old" and (out / "state.npz").read_bytes() != b"old"
    doc = run_json(out)
    assert doc["complete"] is True and doc["status"] == "ok" and doc["frames_written"] == 2


def test_run_files_are_only_the_sandboxs(tmp_path):
    from app.export import run_files
    out = tmp_path / "o"
    _earlier_run(out)
    (tmp_path / "outside.mp4").write_bytes(b"mine")              # an earlier video outside the folder stays
    doc = json.loads((out / "run.json").read_text())
    doc["video_encoding"] = {"path": str(tmp_path / "outside.mp4")}
    (out / "run.json").write_text(json.dumps(doc))
    names = sorted(str(p.relative_to(tmp_path)) for p in run_files(out, video=out / "new.mp4"))
    assert names == ["o/frame_00000.png", "o/frame_00001.png", "o/frame_00002.png", "o/frame_00003.png",
                     "o/frame_00004.png", "o/frame_00005.png", "o/frame_00006.png", "o/frame_00007.png",
                     "o/frame_00008.png.sandbox-tmp", "o/old.webm", "o/plots/energy.png", "o/run.json",
                     "o/state.npz"]


def test_out_that_is_a_file_is_refused(tmp_path):
    (tmp_path / "f").write_text("x")
    p = subprocess.run([sys.executable, "-m", "app.cli", "run", str(SMALL), "--out", str(tmp_path / "f")],
                       cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert p.returncode == 2 and "not a directory" in one_line(p.stderr)


# ---------------------------------------------------------------------------- failures

def test_disk_full_mid_run_says_what_failed_and_leaves_no_temporary(tmp_path, capsys, monkeypatch):
    import app.export as export
    write = export._write_tmp

    def full_at_frame_2(tmp, data):            # half the PNG reaches the disk, then ENOSPC
        if tmp.name.startswith("frame_00002.png"):
            write(tmp, data[: len(data) // 2])
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        write(tmp, data)

    monkeypatch.setattr(export, "_write_tmp", full_at_frame_2)
    out = tmp_path / "o"
    rc, err = main_in_process(capsys, "run", SMALL, "--frames", 5, "--out", out, "--arch", "cpu",
                              "--video", out / "clip.mp4")
    assert rc == 2, err
    line = one_line(err)
    assert "frame_00002.png" in line and "No space left on device" in line, line
    doc = run_json(out)
    assert doc["complete"] is False and doc["status"] == "write_failed" and doc["exit_code"] == 2
    assert doc["failure"]["path"].endswith("frame_00002.png") and doc["failure"]["error"] == "No space left on device"
    assert doc["frames_written"] == 2 and doc["last_frame"] == 1
    assert sorted(p.name for p in out.glob("frame_*.png")) == ["frame_00000.png", "frame_00001.png"]
    assert temporaries(tmp_path) == [] and not (out / "state.npz").exists()
    assert mp.decode_errors(out / "clip.mp4") == "" and mp.video_frames(out / "clip.mp4") == 2


def test_read_only_folder_exits_2(tmp_path):
    out = tmp_path / "ro"
    out.mkdir()
    out.chmod(0o500)
    try:
        try:
            (out / "probe").write_text("x")
            (out / "probe").unlink()
            pytest.skip("chmod does not stop this user from writing (running as root)")
        except PermissionError:
            pass
        p = subprocess.run([sys.executable, "-m", "app.cli", "run", str(SMALL), "--frames", "2", "--out", str(out),
                            "--arch", "cpu"], cwd=ROOT, capture_output=True, text=True, timeout=300)
        assert p.returncode == 2
        assert "cannot write" in one_line(p.stderr) and str(out) in p.stderr
        assert os.listdir(out) == []
    finally:
        out.chmod(0o700)


def test_internal_error_is_one_line_and_a_logged_traceback(tmp_path, capsys, monkeypatch):
    from app.session import Session
    draw = Session.draw

    def buggy(self):
        if self.frame_index == 2:
            return 1 / 0
        return draw(self)

    monkeypatch.setattr(Session, "draw", buggy)
    out = tmp_path / "o"
    rc, err = main_in_process(capsys, "run", SMALL, "--frames", 4, "--out", out, "--arch", "cpu")
    assert rc == 1
    line = one_line(err)
    assert "internal error" in line and "ZeroDivisionError" in line and str(out / "error.log") in line, line
    log = (out / "error.log").read_text()
    assert "Traceback" in log and "buggy" in log and "ZeroDivisionError" in log
    doc = run_json(out)
    assert doc["status"] == "internal_error" and doc["exit_code"] == 1 and doc["complete"] is False
    assert doc["frames_written"] == 2 and "ZeroDivisionError" in doc["failure"]["error"]
    assert temporaries(tmp_path) == []


def test_internal_error_outside_a_run_logs_to_a_temporary_file(capsys, monkeypatch):
    def boom(path, **options):
        raise RuntimeError("a bug in the loader")

    monkeypatch.setattr("app.scene.load_scene", boom)
    rc, err = main_in_process(capsys, "validate", SMALL)
    assert rc == 1
    line = one_line(err)
    assert "internal error" in line and "RuntimeError: a bug in the loader" in line, line
    log = line.rsplit("traceback in ", 1)[1].strip()
    try:
        assert "Traceback" in open(log).read()
    finally:
        os.unlink(log)
