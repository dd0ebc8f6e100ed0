"""app/audio.load_audio: formats, rates, mono mix-down, and every bad file → AudioError."""
from __future__ import annotations

import numpy as np
import pytest
import soundfile

from app.audio import AudioError, load_audio
from tests.conftest import ROOT

ASSETS = ROOT / "assets"


def tone(n: int, sample_rate: int, f: float = 440.0) -> np.ndarray:
    return 0.5 * np.sin(2 * np.pi * f * np.arange(n) / sample_rate)


@pytest.mark.parametrize("subtype, step", [("PCM_16", 2.0 ** -15), ("PCM_24", 2.0 ** -23),
                                           ("PCM_32", 2.0 ** -31), ("FLOAT", 2.0 ** -24),
                                           ("DOUBLE", 2.0 ** -53)])
@pytest.mark.parametrize("sample_rate", [8000, 44100, 96000])
def test_wav_round_trip_integer_and_float(tmp_path, subtype, step, sample_rate):
    # Reference: the written samples; quantisation error ≤ half a step (1 step for safety
    # against rounding vs truncation) of the subtype's scale (int16 / 32768 …).
    x = tone(1000, sample_rate)
    path = tmp_path / "t.wav"
    soundfile.write(path, x, sample_rate, subtype=subtype)
    got, rate = load_audio(path)
    assert rate == sample_rate and got.dtype == np.float64 and got.shape == x.shape
    np.testing.assert_allclose(got, x, rtol=0, atol=step)


def test_stereo_equals_its_mono_mix(tmp_path):
    # mono = (left + right) / 2 for a DOUBLE file: equal up to the sum's rounding order
    # (numpy's mean may pair differently on a strided view): |Δ| ≤ 2 ulp of 1 = 2^-52.
    rng = np.random.default_rng(2)
    stereo = rng.uniform(-0.9, 0.9, (777, 2))
    path = tmp_path / "stereo.wav"
    soundfile.write(path, stereo, 22050, subtype="DOUBLE")
    got, _ = load_audio(path)
    np.testing.assert_allclose(got, stereo.mean(axis=1), rtol=0, atol=2.0 ** -52)
    six = np.repeat(stereo[:, :1], 6, axis=1)                 # 6 equal channels → that channel (6a/6: 1 rounding)
    soundfile.write(tmp_path / "six.wav", six, 22050, subtype="DOUBLE")
    np.testing.assert_allclose(load_audio(tmp_path / "six.wav")[0], stereo[:, 0], rtol=0, atol=2.0 ** -52)


def test_float_file_above_full_scale_is_scaled_by_its_peak(tmp_path):
    x = 3.0 * tone(500, 8000)
    soundfile.write(tmp_path / "loud.wav", x, 8000, subtype="DOUBLE")
    got, _ = load_audio(tmp_path / "loud.wav")
    np.testing.assert_allclose(got, x / np.abs(x).max(), rtol=0, atol=1e-15)


@pytest.mark.parametrize("name, rate, frames, channels", [("chord.wav", 22050, 44100, 1),
                                                          ("chirp.flac", 22050, 66150, 2),
                                                          ("drums.ogg", 44100, 176400, 2),
                                                          ("tune.mp3", 44100, 132300, 1)])
def test_shipped_assets_load(name, rate, frames, channels):
    path = ASSETS / name
    info = soundfile.info(str(path))
    assert info.channels == channels
    got, sr = load_audio(path)
    assert sr == rate
    # lossy codecs may pad by up to one codec frame (MP3: 1152 samples)
    assert frames <= got.size <= frames + 2304
    assert 0.3 < np.abs(got).max() <= 1.0


def test_assets_are_small():
    total = sum(p.stat().st_size for p in ASSETS.iterdir() if p.suffix in {".wav", ".flac", ".ogg", ".mp3"})
    assert total <= 1_000_000


def test_chirp_channels_mix_to_three_quarters():
    # chirp.flac: right = left / 2 → mono = 0.75 · left (16-bit steps: atol 2^-15).
    data, _ = soundfile.read(str(ASSETS / "chirp.flac"), dtype="float64", always_2d=True)
    got, _ = load_audio(ASSETS / "chirp.flac")
    np.testing.assert_allclose(got, data.mean(axis=1), rtol=0, atol=1e-15)
    np.testing.assert_allclose(got, 0.75 * data[:, 0], rtol=0, atol=2.0 ** -15)


def problem(path, **kwargs) -> str:
    with pytest.raises(AudioError) as info:
        load_audio(path, **kwargs)
    message = str(info.value)
    assert "\n" not in message and message.startswith(f"{path}: ")
    return message


def test_bad_files_raise_audio_error_naming_the_file(tmp_path):
    assert "not found" in problem(tmp_path / "missing.wav")
    assert "directory" in problem(tmp_path)
    (tmp_path / "empty.wav").write_bytes(b"")
    assert "empty" in problem(tmp_path / "empty.wav")
    (tmp_path / "garbage.wav").write_bytes(np.random.default_rng(0).bytes(4000))
    assert "not a readable audio file" in problem(tmp_path / "garbage.wav")
    (tmp_path / "text.mp3").write_text("this is not music\n" * 50)
    assert "not a readable audio file" in problem(tmp_path / "text.mp3")
    soundfile.write(tmp_path / "silent.flac", np.zeros(4000), 8000, subtype="PCM_16")
    assert "silent" in problem(tmp_path / "silent.flac")
    soundfile.write(tmp_path / "short.wav", tone(100, 8000), 8000)
    assert "too short: 100 samples, at least 1024" in problem(tmp_path / "short.wav", min_samples=1024)
    soundfile.write(tmp_path / "nan.wav", np.full(100, np.nan), 8000, subtype="FLOAT")
    assert "NaN" in problem(tmp_path / "nan.wav")
    header_only = tmp_path / "header.wav"
    soundfile.write(header_only, np.zeros(0), 8000, subtype="PCM_16")
    assert "no audio frames" in problem(header_only) or "not a readable" in problem(header_only)


def test_truncated_file_is_an_audio_error_or_a_shorter_clip(tmp_path):
    # A file cut mid-stream: libsndfile either rejects it (AudioError) or returns the
    # frames it could decode — never a Python exception of another type.
    path = tmp_path / "cut.flac"
    soundfile.write(path, tone(20000, 22050), 22050, subtype="PCM_16")
    data = path.read_bytes()
    path.write_bytes(data[:60])
    try:
        got, _ = load_audio(path)
    except AudioError as err:
        assert str(err).startswith(f"{path}: ")
    else:
        assert got.size < 20000
