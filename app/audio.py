"""Audio loading for audio-driven scenes: any file libsndfile reads, as mono float64
(``load_audio``) or with its channels (``load_audio_channels``, for per-channel features).

WAV, FLAC, OGG (Vorbis/Opus) and MP3 (libsndfile >= 1.1) at any sample rate, integer or
float samples.  Multichannel files are mixed down to mono by the mean of the channels, so a
stereo file with two equal channels gives exactly that channel.  Every way a file can be
unusable raises ``AudioError`` whose ``str()`` is one line, ``"<file>: <problem>"``; the CLI
turns it into exit status 2.

``soundfile`` is imported inside the loaders only: GPU machines without cffi can still
import this module (and run every scene that has no audio).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np


class AudioError(Exception):
    """An audio file cannot be used; ``str()`` is ``"<file>: <problem>"`` on one line."""

    def __init__(self, path: str | Path, problem: str):
        self.path = str(path)
        self.problem = " ".join(str(problem).split())   # one line, whatever libsndfile said
        super().__init__(f"{self.path}: {self.problem}")


def _read_frames(path: Path) -> tuple[np.ndarray, int]:
    """(data (frames, channels) float64, rate) after the checks every loader shares."""
    if not path.exists():
        raise AudioError(path, "file not found")
    if path.is_dir():
        raise AudioError(path, "is a directory, not an audio file")
    if path.stat().st_size == 0:
        raise AudioError(path, "file is empty (0 bytes)")
    try:
        import soundfile
    except (ImportError, OSError) as err:   # OSError: libsndfile itself missing
        raise AudioError(path, f"cannot read audio here: the soundfile package is unavailable ({err})")
    try:
        data, sample_rate = soundfile.read(str(path), dtype="float64", always_2d=True)
    except Exception as err:  # noqa: BLE001 -- libsndfile errors come as LibsndfileError, RuntimeError, TypeError, EOFError
        raise AudioError(path, f"not a readable audio file ({err})") from None
    if data.shape[0] == 0:
        raise AudioError(path, "contains no audio frames")
    if not np.all(np.isfinite(data)):
        raise AudioError(path, "contains NaN or Inf samples")
    return data, int(sample_rate)


def _check_length(path: Path, frames: int, min_samples: int) -> None:
    if frames < min_samples:
        raise AudioError(path, f"is too short: {frames} samples, at least {min_samples} "
                               "needed (one analysis frame)")


def load_audio(path: str | Path, min_samples: int = 1) -> tuple[np.ndarray, int]:
    """Read ``path`` and return ``(samples, sample_rate)``.

    ``samples`` is a float64 array of shape (frames,) in [-1, 1]: integer files are scaled
    by libsndfile (int16 / 32768 ...); float files whose peak exceeds 1 are divided by that
    peak (the shape of the spectrum is kept; clipping would add harmonics).

    Raises ``AudioError`` for a missing file, a directory, an empty file, bytes libsndfile
    cannot decode, NaN/Inf samples, a silent file (every sample zero) and a file with fewer
    than ``min_samples`` frames.
    """
    path = Path(path)
    min_samples = max(int(min_samples), 1)
    data, sample_rate = _read_frames(path)
    samples = data.mean(axis=1)                       # mono mix-down: mean of the channels
    peak = float(np.max(np.abs(samples)))
    if peak == 0.0:
        raise AudioError(path, "is silent (every sample is zero)")
    _check_length(path, samples.shape[0], min_samples)
    if peak > 1.0:
        samples = samples / peak
    return np.ascontiguousarray(samples, dtype=np.float64), int(sample_rate)


def load_audio_channels(path: str | Path, min_samples: int = 1) -> tuple[np.ndarray, int]:
    """Read ``path`` keeping its channels: ``(data, sample_rate)``, data float64 (frames, channels).

    Same scaling and errors as ``load_audio``, per file rather than per mix: float files whose
    peak over all channels exceeds 1 are divided by that peak (the channels keep their balance);
    "silent" means every sample of every channel is zero.
    """
    path = Path(path)
    min_samples = max(int(min_samples), 1)
    data, sample_rate = _read_frames(path)
    peak = float(np.max(np.abs(data)))
    if peak == 0.0:
        raise AudioError(path, "is silent (every sample is zero)")
    _check_length(path, data.shape[0], min_samples)
    if peak > 1.0:
        data = data / peak
    return np.ascontiguousarray(data, dtype=np.float64), int(sample_rate)
