"""``sandbox analyze AUDIO [--json FILE] [--plot FILE.png] [--bands N] [--hop N] [--frame-size N]``.

Describes a sound with sim/features (the mix of its channels): prints duration, rate, channels,
tempo and the number of onsets and beats; ``--json`` writes the per-hop features (atomically: a
temporary file beside it, then a rename); ``--plot`` draws the log-frequency spectrogram with onset
ticks and beat lines, the band envelopes and the RMS below (matplotlib, imported only for --plot).

Exit status 2 with one line for bad input: ``"<file>: <problem>"`` for audio (``AudioError``), and
``"sandbox: --flag: problem"`` for arguments.
"""
from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np

from .audio import AudioError, load_audio_channels

EXIT_OK, EXIT_INPUT = 0, 2
FLAG_OF_FIELD = {"frame_size": "--frame-size", "hop": "--hop", "bands": "--bands"}
BAND_RANGE_DB = 40.0            # the band envelopes' plotted range below the loudest band
PLOT_HINT = "pip install matplotlib (or the plot extra: pip install 'particle-sandbox[plot]')"


def _fail(message: str) -> int:
    print(message, file=sys.stderr)
    return EXIT_INPUT


def _config(args):
    from sim.features import FeatureConfig
    given = {"frame_size": args.frame_size, "hop": args.hop, "bands": args.bands}
    return FeatureConfig(**{k: v for k, v in given.items() if v is not None})


def _config_error(err: ValueError) -> str:
    text = str(err)
    field = text.split(" ", 1)[0]
    flag = FLAG_OF_FIELD.get(field)
    return f"sandbox: {flag}: {text.split(' ', 1)[1]}" if flag else f"sandbox: analyze: {text}"


def _runtime(arch: str, precision: str):
    """The current Taichi runtime when it already is (arch, precision), else a new one."""
    from sim import runtime
    try:
        rt = runtime.current()
    except RuntimeError:
        rt = None
    if rt is not None and rt.precision == precision and arch in (rt.arch, "auto"):
        return rt
    return runtime.init(arch, precision)


def report(path: Path, data: np.ndarray, sample_rate: int, mix) -> dict:
    """The --json document (plain numbers and lists): the mix's features per hop."""
    return {
        "file": str(path),
        "duration_s": data.shape[0] / sample_rate,
        "sample_rate": int(sample_rate),
        "channels": int(data.shape[1]),
        "tempo_bpm": float(mix.tempo_bpm),
        "beats": mix.beats.tolist(),
        "onsets": mix.onsets.tolist(),
        "onset_strengths": mix.onset_strengths.tolist(),
        "band_edges_hz": mix.band_edges.tolist(),
        "bands": mix.band_energy.T.tolist(),                  # [band][hop], mean-square power
        "bands_smooth": mix.band_smooth.T.tolist(),           # [band][hop], attack/decay envelope
        "band_onsets": [b.tolist() for b in mix.band_onsets],
        "rms": mix.rms.tolist(),
        "centroid_hz": mix.centroid.tolist(),
        "times_s": mix.times.tolist(),                        # frame centres
        "hop": int(mix.hop),
        "frame_size": int(mix.frame_size),
    }


def write_json_atomic(path: Path, doc: dict) -> None:
    """Write ``doc`` to a temporary file beside ``path``, then rename it over ``path``."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "w") as fh:
            json.dump(doc, fh)
            fh.write("\n")
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def plot(path: Path, title: str, mix, magnitudes: np.ndarray, amplitude_scale: float) -> None:
    """Spectrogram (log frequency, dBFS) with onset ticks and beat lines; band envelopes (dB, 40 dB
    below the loudest band) with their onsets; RMS (dBFS)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    sr, hop, n = float(mix.sample_rate), mix.hop, mix.frame_size
    times = mix.times
    t_edges = np.r_[times - 0.5 * hop / sr, times[-1] + 0.5 * hop / sr]
    df = sr / n
    f_edges = (np.arange(magnitudes.shape[1] + 1) - 0.5) * df
    f_lo = max(df * 0.5, min(20.0, mix.band_edges[0]))
    level = 20.0 * np.log10(np.maximum(magnitudes * amplitude_scale, 1e-10))      # dBFS (sine amplitude)
    top = float(level.max())

    fig = Figure(figsize=(12, 8), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(3, 2, height_ratios=[3.0, 1.6, 0.9], width_ratios=[60, 1])
    ax = fig.add_subplot(grid[0, 0])
    image = ax.pcolormesh(t_edges, np.maximum(f_edges, f_lo * 0.5), level[:, :].T, cmap="magma",
                          vmin=top - 80.0, vmax=top, shading="flat", rasterized=True)
    ax.set_yscale("log")
    ax.set_ylim(f_lo, sr / 2)
    ax.set_ylabel("frequency [Hz]")
    for edge in mix.band_edges:
        ax.axhline(edge, color="white", lw=0.4, alpha=0.25)
    for beat in mix.beats:
        ax.axvline(beat, color="#9ff3ff", lw=1.1, alpha=0.8, ls=(0, (4, 3)))
    ax.scatter(mix.onsets, np.full(mix.onsets.size, sr / 2 * 0.78), s=18 + 50 * mix.onset_strengths, marker="v",
               color="#b6ff4d", edgecolors="black", linewidths=0.5, zorder=3, label="onsets (size: strength)")
    ax.plot([], [], color="#9ff3ff", ls=(0, (4, 3)), label="beats")
    ax.legend(loc="lower right", fontsize=8, framealpha=0.7)
    ax.set_title(title, fontsize=11)
    cbar = fig.colorbar(image, cax=fig.add_subplot(grid[0, 1]))
    cbar.set_label("dBFS")

    bands = fig.add_subplot(grid[1, 0], sharex=ax)
    env = mix.band_smooth
    from matplotlib import colormaps
    colors = colormaps["viridis"](np.linspace(0.05, 0.9, mix.bands))
    reference = float(env.max()) if env.size else 0.0          # the loudest band's peak = 0 dB
    for b in range(mix.bands):
        level = 10.0 * np.log10(np.maximum(env[:, b], 1e-30) / reference) if reference > 0 else np.full(times.size, -99.0)
        y = np.clip(1.0 + level / BAND_RANGE_DB, 0.0, 1.0)     # 0 at −40 dB, 1 at the loudest band's peak
        bands.fill_between(times, b, b + 0.9 * y, color=colors[b], alpha=0.75, lw=0)
        onsets = mix.band_onsets[b]
        bands.plot(onsets, np.full(onsets.size, b + 0.05), ls="none", marker="|", ms=7, color="black", mew=1.0)
    bands.set_yticks(np.arange(mix.bands) + 0.45)
    bands.set_yticklabels([_hz(lo) + "–" + _hz(hi) for lo, hi in zip(mix.band_edges[:-1], mix.band_edges[1:])],
                          fontsize=7)
    bands.set_ylim(-0.1, mix.bands)
    bands.set_ylabel(f"bands, {BAND_RANGE_DB:.0f} dB below\nthe loudest; | onsets", fontsize=8)
    for beat in mix.beats:
        bands.axvline(beat, color="#3a9bb0", lw=0.7, alpha=0.5, ls=(0, (4, 3)))

    loud = fig.add_subplot(grid[2, 0], sharex=ax)
    rms_db = 20.0 * np.log10(np.maximum(mix.rms, 1e-6))
    loud.fill_between(times, -200.0, rms_db, color="#d0563b", alpha=0.6, lw=0)
    loud.plot(times, rms_db, color="#8c2a16", lw=0.8)
    peak_db = float(rms_db.max())
    loud.set_ylim(peak_db - 60.0, peak_db + 3.0)                     # 60 dB below the loudest hop
    loud.set_ylabel("RMS [dBFS]", fontsize=8)
    loud.set_xlabel("time [s] (frame centres)")
    loud.set_xlim(t_edges[0], t_edges[-1])
    for a in (ax, bands):
        a.tick_params(labelbottom=False)
    fig.savefig(path, format="png")


def _tempo(bpm: float) -> str:
    return f"{bpm:.1f} BPM" if bpm > 0 else "no tempo"


def _hz(f: float) -> str:
    return f"{f / 1000:.3g}k" if f >= 1000 else f"{f:.0f}"


def run_analyze(args) -> int:
    """Entry point of ``sandbox analyze`` (args: audio, json, plot, bands, hop, frame_size, arch)."""
    from sim import features, fourier
    for flag, value in (("--bands", args.bands), ("--hop", args.hop), ("--frame-size", args.frame_size)):
        if value is not None and value <= 0:
            return _fail(f"sandbox: {flag}: must be > 0 (got {value})")
    if args.plot is not None:
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            return _fail(f"sandbox: --plot needs matplotlib: {PLOT_HINT}")
        if args.plot.suffix.lower() != ".png":
            return _fail(f"sandbox: --plot: must end in .png (got {args.plot})")
    for out in (args.json, args.plot):
        if out is not None and not out.parent.is_dir():
            return _fail(f"{out}: cannot write: folder {out.parent} does not exist")
    try:
        config = _config(args)
        config.validate()
    except ValueError as err:
        return _fail(_config_error(err))
    try:
        data, sample_rate = load_audio_channels(args.audio)
    except AudioError as err:
        return _fail(str(err))
    try:
        config.validate(sample_rate)
    except ValueError as err:
        return _fail(f"{args.audio}: {err}")
    from sim.runtime import ArchUnavailable
    try:
        _runtime(args.arch or "cpu", "f32")
    except ArchUnavailable as err:
        return _fail(f"sandbox: --arch: {err}")
    except ValueError as err:
        return _fail(f"sandbox: --arch: {err}")
    result = features.analyze_channels(data, sample_rate, config)
    mix = result["mix"]
    duration = data.shape[0] / sample_rate
    print(f"{args.audio.name}: {duration:.2f} s, {sample_rate} Hz, {data.shape[1]} channel"
          f"{'s' if data.shape[1] != 1 else ''}, {'tempo ' * (mix.tempo_bpm > 0)}{_tempo(mix.tempo_bpm)}, {mix.onsets.size} onsets, "
          f"{mix.beats.size} beats ({mix.frames} hops of {mix.hop} samples, {mix.bands} bands)")
    if args.json is not None:
        try:
            write_json_atomic(args.json, report(args.audio, data, sample_rate, mix))
        except OSError as err:
            return _fail(f"{args.json}: cannot write ({err.strerror or err})")
        print(f"  features -> {args.json}")
    if args.plot is not None:
        samples = data.mean(axis=1) if data.shape[1] > 1 else data[:, 0]
        magnitudes = fourier.spectrogram(samples, config.frame_size, config.hop, config.window,
                                         layout=features.stft_layout())
        plan = features.FeaturePlan.build(config, sample_rate)
        title = (f"{args.audio.name} — {_tempo(mix.tempo_bpm)} · {mix.onsets.size} onsets · {mix.beats.size} beats · "
                 f"{duration:.1f} s, {sample_rate} Hz, {data.shape[1]} ch")
        try:
            plot(args.plot, title, mix, magnitudes, plan.amplitude_scale)
        except OSError as err:
            return _fail(f"{args.plot}: cannot write ({err.strerror or err})")
        print(f"  plot -> {args.plot}")
    return EXIT_OK
