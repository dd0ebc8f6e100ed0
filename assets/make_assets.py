"""Write the small audio files the demo scenes use (deterministic; run from anywhere).

    python assets/make_assets.py

* ``chord.wav``  — C major triad (C4 261.63 Hz, E4 329.63 Hz, G4 392.00 Hz), 2 s, 22.05 kHz,
  16-bit PCM mono: three clean spectral lines (tests check the particles land on them).
* ``chirp.flac`` — exponential sweep 110 Hz → 7040 Hz (six octaves), 3 s, 22.05 kHz, 16-bit
  stereo (right channel at half level): a pitch that rises linearly in log-frequency.
* ``drums.ogg``  — a 120 bpm drum loop (kick on 1 and 3, snare on 2 and 4, eighth-note
  hi-hats), 4 s, 44.1 kHz stereo Vorbis: the fountain scene's music.
* ``drumloop.ogg`` — a 2-bar, 112 bpm groove played twice (8.6 s, 44.1 kHz stereo Vorbis):
  kicks on 1, the "and" of 2 and 3 (and a pickup on the "and" of 4 in bar 2), snares on 2
  and 4 panned a little left, sixteenth-note hats with accents panned right and an open hat
  on the last "and": the demo's music.  Each instrument keeps to its own bands (kick < 150 Hz
  with a 4 ms attack, snare body 240 Hz plus noise high-passed above ~3 kHz, hats a fourth
  difference of noise, mostly above 8 kHz), so its kicks, snares and hats fire separate emitters.
* ``tune.mp3``   — an A-minor arpeggio over a bass note, 3 s, 44.1 kHz mono MP3 (libsndfile
  >= 1.1 writes and reads MP3).

Together well under 1 MB.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import soundfile

HERE = Path(__file__).resolve().parent


def envelope(n: int, sample_rate: int, attack: float = 0.02, release: float = 0.2) -> np.ndarray:
    t = np.arange(n) / sample_rate
    return np.minimum(1.0, t / attack) * np.minimum(1.0, (n / sample_rate - t) / release)


def chord(sample_rate: int = 22050, seconds: float = 2.0) -> np.ndarray:
    t = np.arange(int(sample_rate * seconds)) / sample_rate
    tone = sum(np.sin(2 * np.pi * f * t) for f in (261.63, 329.63, 392.00)) / 3.0
    return 0.8 * tone * envelope(t.size, sample_rate)


def chirp(sample_rate: int = 22050, seconds: float = 3.0, f0: float = 110.0, f1: float = 7040.0) -> np.ndarray:
    t = np.arange(int(sample_rate * seconds)) / sample_rate
    rate = np.log(f1 / f0) / seconds
    phase = 2 * np.pi * f0 * (np.exp(rate * t) - 1.0) / rate       # ∫ f0·e^{rate·t} dt
    mono = 0.7 * np.sin(phase) * envelope(t.size, sample_rate, 0.01, 0.05)
    return np.stack([mono, 0.5 * mono], axis=1)


def drums(sample_rate: int = 44100, seconds: float = 4.0, bpm: float = 120.0) -> np.ndarray:
    rng = np.random.default_rng(5)
    n = int(sample_rate * seconds)
    out = np.zeros(n)
    beat = int(sample_rate * 60.0 / bpm)

    def add(at: int, hit: np.ndarray) -> None:
        end = min(n, at + hit.size)
        out[at:end] += hit[:end - at]

    tk = np.arange(int(0.35 * sample_rate)) / sample_rate
    kick = np.sin(2 * np.pi * (50 * tk + 60 * (1 - np.exp(-tk * 30)) / 30)) * np.exp(-tk * 9)
    ts = np.arange(int(0.2 * sample_rate)) / sample_rate
    snare = (0.6 * rng.standard_normal(ts.size) + 0.5 * np.sin(2 * np.pi * 190 * ts)) * np.exp(-ts * 22)
    th = np.arange(int(0.05 * sample_rate)) / sample_rate
    noise = rng.standard_normal(th.size + 1)
    hat = np.diff(noise) * 0.25 * np.exp(-th * 90)                     # first difference: high-passed
    for b in range(int(seconds * bpm / 60.0)):
        add(b * beat, 0.9 * kick if b % 2 == 0 else 0.7 * snare)
        add(b * beat, hat)
        add(b * beat + beat // 2, hat)
    out /= np.max(np.abs(out)) / 0.9
    return np.stack([out, out], axis=1)


DRUMLOOP_KICKS = (0, 6, 8, 16, 22, 24, 30)     # sixteenths of the 2-bar pattern
DRUMLOOP_SNARES = (4, 12, 20, 28)


def drumloop(sample_rate: int = 44100, bpm: float = 112.0, repeats: int = 2, kicks=DRUMLOOP_KICKS,
             snares=DRUMLOOP_SNARES) -> np.ndarray:
    """The demo groove (module docstring); ``kicks`` / ``snares``: other sixteenths of the 2-bar
    pattern with the same instruments and hats (tests synthesise grooves of known tempo with it)."""
    rng = np.random.default_rng(11)
    sixteenth = 60.0 / bpm / 4.0
    bars = 2
    n = int(sample_rate * (repeats * bars * 16 * sixteenth + 0.6))
    left, right = np.zeros(n), np.zeros(n)

    def add(step: int, hit: np.ndarray, pan: float = 0.0) -> None:   # pan -1 left .. +1 right
        at = int(round(step * sixteenth * sample_rate))
        end = min(n, at + hit.size)
        left[at:end] += hit[:end - at] * np.sqrt(0.5 * (1 - pan))
        right[at:end] += hit[:end - at] * np.sqrt(0.5 * (1 + pan))

    tk = np.arange(int(0.4 * sample_rate)) / sample_rate
    ramp = np.minimum(1.0, tk / 0.004)                                   # 4 ms attack: a thump, not a click
    kick = np.sin(2 * np.pi * (45 * tk + 60 * (1 - np.exp(-tk * 35)) / 35)) * np.exp(-tk * 8) * ramp
    ts = np.arange(int(0.25 * sample_rate)) / sample_rate
    body = np.sin(2 * np.pi * 240 * ts) * np.exp(-ts * 30) * np.minimum(1.0, ts / 0.002)
    noise = rng.standard_normal(ts.size)
    for width in (4, 4):                                                 # remove the lows (< ~3 kHz)
        noise = noise - np.convolve(noise, np.ones(width) / width, mode="same")
    snare = (0.35 * body + 0.6 * noise * np.exp(-ts * 16))
    def hat(seconds: float, decay: float) -> np.ndarray:
        th = np.arange(int(seconds * sample_rate)) / sample_rate
        w = np.diff(rng.standard_normal(th.size + 4), n=4)                  # fourth difference: mostly > 8 kHz
        return w * 0.03 * np.exp(-th * decay)
    for r in range(repeats):
        base = r * bars * 16
        for s in kicks:
            add(base + s, 0.95 * kick)
        for s in snares:
            add(base + s, 0.75 * snare, -0.25)
        for s in range(bars * 16):
            if s == 30:
                add(base + s, 1.3 * hat(0.3, 9), 0.5)                   # open hat
            elif s != 31:
                add(base + s, (1.0 if s % 4 == 2 else 0.55) * hat(0.06, 70), 0.5)
    out = np.stack([left, right], axis=1)
    return 0.9 * out / np.max(np.abs(out))


def tune(sample_rate: int = 44100, seconds: float = 3.0) -> np.ndarray:
    t = np.arange(int(sample_rate * seconds)) / sample_rate
    notes = [220.00, 261.63, 329.63, 440.00, 329.63, 261.63]          # A3 C4 E4 A4 E4 C4
    step = seconds / (2 * len(notes))
    out = 0.3 * np.sin(2 * np.pi * 110.0 * t)                          # bass A2
    for i in range(2 * len(notes)):
        local = t - i * step
        on = (local >= 0) & (local < step)
        out += on * 0.5 * np.sin(2 * np.pi * notes[i % len(notes)] * t) * np.exp(-np.maximum(local, 0) * 6)
    return 0.9 * out / np.max(np.abs(out)) * envelope(t.size, sample_rate, 0.01, 0.1)


def main() -> None:
    soundfile.write(HERE / "chord.wav", chord(), 22050, subtype="PCM_16")
    soundfile.write(HERE / "chirp.flac", chirp(), 22050, subtype="PCM_16")
    soundfile.write(HERE / "drums.ogg", drums(), 44100, format="OGG", subtype="VORBIS")
    soundfile.write(HERE / "drumloop.ogg", drumloop(), 44100, format="OGG", subtype="VORBIS")
    soundfile.write(HERE / "tune.mp3", tune(), 44100, format="MP3", subtype="MPEG_LAYER_III")
    for name in ("chord.wav", "chirp.flac", "drums.ogg", "drumloop.ogg", "tune.mp3"):
        print(f"{name:12s} {(HERE / name).stat().st_size / 1024:7.1f} KiB")


if __name__ == "__main__":
    main()
