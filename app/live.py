"""Live input: sound arriving hop by hop drives a scene's emitters and bindings.

``sandbox live SCENE`` reads the default input device (``sounddevice``, the ``live`` extra;
Debian's ``libportaudio2``); ``--input FILE`` feeds a file through the same path at real-time
pace (``--fast``: as fast as the simulation runs), which is how the tests run it.

Per video frame k (t_k = k / fps) ``LiveDriver.before_frame``:

1. reads the audio up to t_(k+1) from the source and pushes it into one
   ``sim.features.FeatureStream`` per channel the scene reads — the same kernels as the
   offline ``analyze`` (bitwise equal rows);
2. evaluates the bindings on the newest feature values (``app.bindings.LiveBindings``) and
   sets gravity / restitution for the frame and the colour grade (``render.color``) it is drawn with;
3. runs every emitter's ``sim.nozzles.EmitterClock`` for [t_k, t_(k+1)) with this frame's
   parameters and the onsets decided in it, each fired at the instant it was decided, and
   writes the new particles into the world's free slots (``sim.emission.Emitter.schedule``,
   one kernel launch); the World releases them at their step, where there is room.

So a burst is emitted at most the onset's look-ahead (≤ 2 hops, ``sim.features``) after the
hop that holds it arrived, plus the wait for room; ``latencies()`` reports it per burst.
Beats live come from the stream's running tempo estimate (causal: not the offline DP).
"""
from __future__ import annotations

import time

import numpy as np

from .audio import AudioError, load_audio_channels
from .bindings import PHYSICS_TARGETS, LiveBindings, physics_parameters, render_grade
from .emitters import PARAMETERS, live_triggers, particles_for, scene_value
from .scene import SceneError


class LiveError(Exception):
    """No usable live input; one line (exit 2)."""


class FileSource:
    """A file played as if it were arriving live: ``read(n)`` returns the next n frames
    (zeros after the end), waiting for real time unless ``realtime`` is False."""

    def __init__(self, path, realtime: bool = True):
        try:
            self.data, self.sample_rate = load_audio_channels(path)
        except AudioError as e:
            raise LiveError(str(e)) from None
        self.channels = self.data.shape[1]
        self.realtime = bool(realtime)
        self.position = 0
        self._t0 = None

    def read(self, n: int) -> np.ndarray:
        n = int(n)
        if self.realtime:
            if self._t0 is None:
                self._t0 = time.perf_counter()
            wait = self._t0 + (self.position + n) / self.sample_rate - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
        out = np.zeros((n, self.channels))
        take = self.data[self.position:self.position + n]
        out[: take.shape[0]] = take
        self.position += n
        return out

    def close(self) -> None:
        pass


class DeviceSource:
    """The default input device through sounddevice (imported here only)."""

    def __init__(self, sample_rate: int = 44100, channels: int = 2):
        try:
            import sounddevice
        except (ImportError, OSError) as e:   # OSError: PortAudio library missing
            raise LiveError(f"sandbox live: no audio input here: {e} (pip install 'particle-sandbox[live]'; "
                            "Debian: apt install libportaudio2), or use --input FILE") from None
        import queue
        self._queue = queue.Queue()
        self._buffer = np.zeros((0, channels))
        self.sample_rate, self.channels = int(sample_rate), int(channels)
        try:
            sounddevice.check_input_settings(samplerate=sample_rate, channels=channels)
            self._stream = sounddevice.InputStream(samplerate=sample_rate, channels=channels, dtype="float32",
                                                   callback=lambda data, *_: self._queue.put(data.copy()))
            self._stream.start()
        except Exception as e:  # noqa: BLE001 -- PortAudioError, ValueError: no device / bad settings
            raise LiveError(f"sandbox live: no usable input device ({' '.join(str(e).split())}); use --input FILE") from None

    def read(self, n: int) -> np.ndarray:
        while self._buffer.shape[0] < n:
            self._buffer = np.concatenate([self._buffer, np.asarray(self._queue.get(), np.float64)])
        out, self._buffer = self._buffer[:n], self._buffer[n:]
        return out

    def close(self) -> None:
        self._stream.stop()
        self._stream.close()


def channel_names(scene) -> list[str]:
    """The channels the scene's bindings and emitters read ("mix" always)."""
    used = {"mix"} | {b.channel for b in scene.bindings} | {e.channel for e in scene.emitters}
    return [c for c in ("mix", "left", "right") if c in used]


def check_live_scene(scene) -> None:
    """Live drives emitters and bindings; particle groups that stream from a file cannot follow."""
    for g in scene.particles:
        if g.audio is not None and g.audio.emit != "start":
            raise SceneError(f"{scene.path.name}: particles[{g.index}].emit: live drives [[emitters]]; an audio "
                             f"group with emit = {g.audio.emit!r} streams from its file (use emit = 'start' or an emitter)")
    if not scene.emitters and not scene.bindings:
        raise SceneError(f"{scene.path.name}: emitters: live input drives [[emitters]] and [[bindings]]; the scene has neither")


def load_live_scene(path):
    """A scene read for live input (the window's reload on save reads it so): one live can drive."""
    from .scene import load_scene
    scene = load_scene(path)
    check_live_scene(scene)
    return scene


def summary(scene, frames: int, particles: int, driver, out=None) -> str:
    """The line ``sandbox live`` prints at the end: frames, particles, the worst burst latency."""
    lat = driver.latencies()
    worst = f", burst latency <= {1000 * lat.max():.1f} ms" if lat.size else ""
    return f"{scene.path.name}: live, {frames} frames, {particles} particles{worst}" + (f" -> {out}" if out else "")


class LiveDriver:
    """Feeds the source into the feature streams and the world, one video frame at a time."""

    def __init__(self, session, source, seed: int | None = None):
        from sim.features import FeatureStream

        from .builder import feature_config
        scene = session.scene
        self.scene, self.session, self.source = scene, session, source
        self.fps = float(scene.meta.fps)
        self.sample_rate = float(source.sample_rate)
        analysis = scene.audio
        if analysis is None:
            from .scene import AudioAnalysis
            analysis = AudioAnalysis(file=scene.path)
        cfg = feature_config(analysis)
        try:
            self.streams = {c: FeatureStream(cfg, self.sample_rate) for c in channel_names(scene)}
        except ValueError as e:
            raise SceneError(f"{scene.path.name}: audio: {e}") from None
        self.bindings = LiveBindings(scene.bindings, self.fps)
        self.latest = {c: {} for c in self.streams}
        from sim.nozzles import EmitterClock
        self.clocks = [EmitterClock(e.emit, e.count, e.start, e.stop) for e in scene.emitters]
        base = scene.meta.seed if seed is None else seed
        self.rngs = [np.random.default_rng([base, 104729, e.index]) for e in scene.emitters]
        world = session.world
        self.next_slot = getattr(world, "live_slots_from", None)
        if scene.emitters and self.next_slot is None:
            raise ValueError("the session's world was not built with live slots (build_world(live=True))")
        self.samples_read = 0
        self.bursts: list[dict] = []    # per burst: onset time, hop arrival, decision, emission, first slot
        self.frame_rows: list = []      # per frame: the FeatureRows of the mix (tests compare with analyze)

    # ------------------------------------------------------------------ one frame

    def _read_until(self, t_end: float) -> dict:
        target = int(round(t_end * self.sample_rate))
        n = max(0, target - self.samples_read)
        chunk = self.source.read(n) if n else np.zeros((0, max(1, getattr(self.source, "channels", 1))))
        self.samples_read += n
        chunk = np.asarray(chunk, np.float64).reshape(n, -1)
        per = {"mix": chunk.mean(axis=1), "left": chunk[:, 0], "right": chunk[:, min(1, chunk.shape[1] - 1)]}
        return {c: s.push(per[c]) for c, s in self.streams.items()}

    def _update_latest(self, rows: dict) -> None:
        for c, r in rows.items():
            latest = self.latest[c]
            if r.frames.size:
                latest.update({"rms": r.rms[-1], "centroid": r.centroid[-1], "flux": r.flux[-1],
                               "beat_phase": r.beat_phase[-1]})
                for k in range(r.band_smooth.shape[1]):
                    latest[f"band:{k}"] = r.band_smooth[-1, k]
                    latest[f"band_raw:{k}"] = r.band_energy[-1, k]
                    latest[f"band_flux:{k}"] = r.band_onset[-1, k]
            bands = r.band_smooth.shape[1]
            pulses = {"onset": 0.0, **{f"band_onset:{k}": 0.0 for k in range(bands)}}
            for e in r.onsets:
                key = "onset" if e.column == 0 else f"band_onset:{e.column - 1}"
                pulses[key] = max(pulses[key], e.strength)
            latest.update(pulses)
            latest["beat"] = 1.0 if len(r.beats) else 0.0

    def before_frame(self, session) -> None:
        k = session.frame_index
        t0, t1 = k / self.fps, (k + 1) / self.fps
        rows = self._read_until(t1)
        self.frame_rows.append(rows["mix"])
        self._update_latest(rows)
        values = self.bindings.frame(self.latest)
        world = session.world
        if any(t in PHYSICS_TARGETS for t in values):
            world.set_parameters(**physics_parameters(self.scene, values))
        session.color_grade = render_grade(values)        # for the frame drawn after these steps
        made = []
        for spec, clock, rng in zip(self.scene.emitters, self.clocks, self.rngs):
            params = {p: np.array([values.get(f"{spec.name}.{p}", scene_value(spec, p))]) for p in PARAMETERS}
            chosen = []
            if spec.emit == "beat":
                trig = np.clip(np.asarray(rows[spec.channel].beats, np.float64), t0, np.nextafter(t1, -np.inf))
                strength = np.ones_like(trig)
            else:
                trig, strength, chosen = live_triggers(spec, rows[spec.channel].onsets, t0, t1, self.sample_rate)
            times = clock.frame(t0, t1, params["rate"][0], params["burst"][0], trig, strength)
            if times.size == 0:
                continue
            made.append(particles_for(spec, times, params, self.fps, len(self.scene.particles) + spec.index, rng,
                                      frame_offset=k))
            for t, ev in zip(trig, chosen):
                if np.any(times == t):
                    self.bursts.append({"emitter": spec.name, "onset_time": ev.time,
                                        "decided_at_s": ev.decided_at / self.sample_rate, "arrival_s": self._arrival(ev),
                                        "emit_time": float(t), "slot": None, "released_s": None})
        if made:
            merged = {key: np.concatenate([p[key] for p in made]) for key in made[0]}
            order = np.argsort(merged["t"], kind="stable")
            merged = {key: v[order] for key, v in merged.items()}
            start = self.next_slot
            n = merged["t"].size
            free = world.capacity - start
            if n > free:
                merged = {key: v[:free] for key, v in merged.items()}
                n = free
            if n:
                world.emitter.schedule(world.state, world.model, start, merged)
                for b in self.bursts:
                    if b["slot"] is None:
                        hit = np.flatnonzero(merged["t"] == b["emit_time"])
                        if hit.size:
                            b["slot"] = start + int(hit[0])
                self.next_slot = start + n

    def after_frame(self, session) -> None:
        """Record when pending bursts were released (one host read of the live count)."""
        pending = [b for b in self.bursts if b["slot"] is not None and b["released_s"] is None]
        if not pending:
            return
        live = session.world.state.count()
        for b in pending:
            if b["slot"] < live:
                b["released_s"] = session.frame_index / self.fps

    def _arrival(self, ev) -> float:
        """[s] when the hop holding the onset had arrived: its frame's last sample."""
        cfg = next(iter(self.streams.values())).config
        return (ev.frame * cfg.hop + cfg.frame_size) / self.sample_rate

    def latencies(self) -> np.ndarray:
        """[s] per released burst: release (end of the frame it left in) minus the arrival of its hop."""
        return np.array([b["released_s"] - b["arrival_s"] for b in self.bursts if b["released_s"] is not None])

    def close(self) -> None:
        self.source.close()
