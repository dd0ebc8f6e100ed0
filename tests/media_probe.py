"""What a video file holds, asked of imageio-ffmpeg's bundled ffmpeg (there is no ffprobe):
container, streams and codec names from ``ffmpeg -i``; frames and audio length by decoding
the whole file (so a file that does not decode fails here)."""
from __future__ import annotations

import re
import subprocess
from pathlib import Path

AUDIO_RATE = 48000     # decoded audio is resampled to this rate to count its samples


def ffmpeg() -> str:
    import imageio_ffmpeg
    return imageio_ffmpeg.get_ffmpeg_exe()


def streams(path: Path) -> dict:
    """``{"container": "mov,mp4,...", "video": ["h264"], "audio": ["aac"], "size": (w, h)}``."""
    p = subprocess.run([ffmpeg(), "-hide_banner", "-i", str(path)], capture_output=True, text=True, timeout=60)
    out = {"container": None, "video": [], "audio": [], "size": None}
    m = re.search(r"Input #0, (.+?), from", p.stderr)
    if m:
        out["container"] = m.group(1)
    for line in p.stderr.splitlines():
        m = re.search(r"Stream #\d+:\d+.*?: (Video|Audio): (\w+)", line)
        if not m:
            continue
        out[m.group(1).lower()].append(m.group(2))
        size = re.search(r", (\d+)x(\d+)", line)
        if m.group(1) == "Video" and size:
            out["size"] = (int(size.group(1)), int(size.group(2)))
    return out


def decode_errors(path: Path) -> str:
    """ffmpeg's complaints while decoding every stream ('' for a clean file)."""
    p = subprocess.run([ffmpeg(), "-v", "error", "-i", str(path), "-f", "null", "-"], capture_output=True,
                       text=True, timeout=120)
    return p.stderr.strip() if p.returncode == 0 else (p.stderr.strip() or f"ffmpeg exited {p.returncode}")


def video_frames(path: Path) -> int:
    """Frames in the first video stream, counted by decoding them (one framecrc line each)."""
    p = subprocess.run([ffmpeg(), "-v", "error", "-i", str(path), "-map", "0:v:0", "-f", "framecrc", "-"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    return sum(1 for line in p.stdout.splitlines() if line and not line.startswith("#"))


def audio_seconds(path: Path) -> float:
    """Length of the first audio stream, from the samples it decodes to."""
    p = subprocess.run([ffmpeg(), "-v", "error", "-i", str(path), "-map", "0:a:0", "-f", "s16le", "-ac", "1",
                        "-ar", str(AUDIO_RATE), "-"], capture_output=True, timeout=120)
    assert p.returncode == 0, p.stderr.decode(errors="replace")
    return len(p.stdout) / 2 / AUDIO_RATE


def processes_mentioning(text: str) -> list[tuple[int, str]]:
    """Live processes whose command line contains ``text`` (from /proc; Linux)."""
    found = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if text in cmd:
            found.append((int(d.name), cmd.strip()))
    return found
