"""No traceback, for any input (issue 13 item 3): hypothesis feeds `sandbox validate` (in this
process, for speed) random TOML documents, mutations of every shipped scene, random CLI
arguments and broken audio files; every case must end with exit 0, 2 or 3 and, unless 0,
exactly one line on stderr — never a traceback, never exit 1 (an internal error).  A few
cases go through a subprocess and `run` as well.

Budget: the default suite runs FUZZ_EXAMPLES examples per strategy (< ~90 s on the 2-core
machine); ``-m slow`` runs FUZZ_EXAMPLES_SLOW."""
from __future__ import annotations

import contextlib
import io
import json
import math
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.conftest import ROOT, SCENES

FUZZ_EXAMPLES = 60
FUZZ_EXAMPLES_SLOW = 600
SHIPPED = sorted(SCENES.glob("**/*.toml"))
ALLOWED = (0, 2, 3)


def _settings(n):
    return settings(max_examples=n, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture,
                                           HealthCheck.data_too_large, HealthCheck.filter_too_much])


def fuzz_pair(check, **strategies):
    """(default test, slow test) calling ``check(tmp_path_factory, **drawn)``: FUZZ_EXAMPLES
    examples in the default suite, FUZZ_EXAMPLES_SLOW under -m slow."""
    def make(n):
        @settings(parent=_settings(n))
        @given(**strategies)
        def test(tmp_path_factory, **drawn):
            check(tmp_path_factory, **drawn)
        return test
    return make(FUZZ_EXAMPLES), pytest.mark.slow(make(FUZZ_EXAMPLES_SLOW))


def sandbox_in_process(args: list[str]) -> tuple[int, str, str]:
    from app.cli import main
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = main(args)
        except SystemExit as e:
            rc = e.code if isinstance(e.code, int) else 2
    return rc, out.getvalue(), err.getvalue()


def assert_clean(rc: int, err: str, what) -> None:
    assert rc in ALLOWED, (what, rc, err)
    assert "Traceback" not in err, (what, err)
    if rc != 0:
        lines = [s for s in err.splitlines() if s.strip()]
        assert len(lines) == 1, (what, err)


# ---------------------------------------------------------------------------- TOML text

def _key(k: str) -> str:
    return k if k and all(c.isalnum() or c in "_-" for c in k) else json.dumps(k)


def _value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, str):
        return json.dumps(v)                     # a TOML basic string is JSON-compatible here
    if isinstance(v, list):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_key(k)} = {_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(type(v))


def to_toml(doc: dict) -> str:
    """A TOML document of ``doc`` (top-level tables and arrays of tables as sections)."""
    lines = [f"{_key(k)} = {_value(v)}" for k, v in doc.items()
             if not isinstance(v, dict) and not (isinstance(v, list) and v and all(isinstance(x, dict) for x in v))]
    for k, v in doc.items():
        if isinstance(v, dict):
            lines.append(f"[{_key(k)}]")
            lines += [f"{_key(a)} = {_value(b)}" for a, b in v.items()]
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            for t in v:
                lines.append(f"[[{_key(k)}]]")
                lines += [f"{_key(a)} = {_value(b)}" for a, b in t.items()]
    return "\n".join(lines) + "\n"


EXTREMES = [0, -1, 1, 2 ** 63 - 1, -(2 ** 63), 1e308, -1e308, 1e-300, 5e-324, math.nan, math.inf, -math.inf, 0.5,
            1e300, 3, 1024, 2 ** 31]
scalars = st.one_of(st.sampled_from(EXTREMES), st.booleans(), st.integers(), st.floats(allow_nan=True),
                    st.text(max_size=12), st.sampled_from(["auto", "cpu", "f64", "block", "audio", "list", "",
                                                           "../../etc/passwd", "/dev/zero", "é☃𝄞", "a" * 300]))
values = st.recursive(scalars, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                         st.dictionaries(st.text(max_size=6), inner, max_size=3)),
                      max_leaves=12)


def deep(depth: int) -> str:
    return "[" * depth + "1" + "]" * depth


# ---------------------------------------------------------------------------- mutations of shipped scenes

SHIPPED_DOCS = {p: tomllib.loads(p.read_text()) for p in SHIPPED}


def _paths(doc, prefix=()):
    """Every key path into ``doc`` (tables, arrays of tables, arrays)."""
    if isinstance(doc, dict):
        for k, v in doc.items():
            yield prefix + (k,)
            yield from _paths(v, prefix + (k,))
    elif isinstance(doc, list):
        for i, v in enumerate(doc[:3]):
            yield prefix + (i,)
            yield from _paths(v, prefix + (i,))


def _set(doc, path, value):
    node = doc
    for p in path[:-1]:
        node = node[p]
    node[path[-1]] = value


@st.composite
def mutated_scene(draw):
    src = draw(st.sampled_from(SHIPPED))
    doc = json.loads(json.dumps(SHIPPED_DOCS[src]))          # a deep copy
    paths = list(_paths(doc))
    for _ in range(draw(st.integers(1, 3))):
        path = draw(st.sampled_from(paths))
        kind = draw(st.sampled_from(["value", "drop", "unknown", "huge_list"]))
        try:
            if kind == "value":
                _set(doc, path, draw(values))
            elif kind == "drop" and len(path) >= 1:
                node = doc
                for p in path[:-1]:
                    node = node[p]
                del node[path[-1]]
            elif kind == "unknown":
                node = doc
                for p in path[:-1]:
                    node = node[p]
                if isinstance(node, dict):
                    node[draw(st.text(min_size=1, max_size=8))] = draw(scalars)
            else:
                _set(doc, path, [[draw(st.floats(-10, 10))] * 3] * draw(st.integers(0, 3000)))
        except (KeyError, IndexError, TypeError):
            pass
    return src, doc


def _write_scene(folder: Path, src: Path, text: str) -> Path:
    """Beside the shipped scene's folder layout, so its relative asset paths resolve."""
    scenes = folder / "scenes"
    (scenes / "bench").mkdir(parents=True, exist_ok=True)
    if not (folder / "assets").exists():
        os.symlink(ROOT / "assets", folder / "assets")
    path = scenes / ("bench" if src.parent.name == "bench" else "") / "fuzz.toml"
    path.write_text(text)
    return path


def _check_mutations(tmp_path_factory, case):
    src, doc = case
    try:
        text = to_toml(doc)
    except (TypeError, ValueError):
        return
    folder = tmp_path_factory.mktemp("mut")
    path = _write_scene(folder, src, text)
    rc, _, err = sandbox_in_process(["validate", str(path)])
    assert_clean(rc, err, (src.name, text[:2000]))


test_mutated_shipped_scenes_validate_cleanly, test_mutated_shipped_scenes_validate_cleanly_long = \
    fuzz_pair(_check_mutations, case=mutated_scene())


# ---------------------------------------------------------------------------- random documents

@st.composite
def random_document(draw):
    kind = draw(st.sampled_from(["dict", "text", "deep", "bytes"]))
    if kind == "dict":
        top = draw(st.dictionaries(st.sampled_from(["scene", "physics", "domain", "particles", "render", "output",
                                                    "audio", "emitters", "bindings", "colliders", "x"]),
                                   values, max_size=5))
        return to_toml(top).encode()
    if kind == "text":
        return draw(st.text(max_size=300)).encode("utf-8", "surrogatepass")
    if kind == "deep":
        return f"[[particles]]\nkind = \"list\"\npositions = {deep(draw(st.integers(1, 3000)))}\n".encode()
    return draw(st.binary(max_size=300))


def _check_document(tmp_path_factory, data: bytes):
    path = tmp_path_factory.mktemp("doc") / "r.toml"
    path.write_bytes(data)
    rc, _, err = sandbox_in_process(["validate", str(path)])
    assert_clean(rc, err, data[:500])


test_random_documents_validate_cleanly, test_random_documents_validate_cleanly_long = \
    fuzz_pair(_check_document, data=random_document())


# ---------------------------------------------------------------------------- CLI arguments

FLAGS = ["--frames", "--width", "--height", "--threads", "--arch", "--precision", "--out", "--video", "--crf", "--fps",
         "--every", "--checkpoint-every", "--resume", "--allow-outside-paths", "--no-png", "--window", "--json",
         "--bands", "--hop", "--frame-size", "--plot", "--repeats", "--help-me", "-x"]
ARG_VALUES = ["0", "-1", "1", "9223372036854775808", "1e308", "nan", "inf", "cpu", "gpu", "f16", "x.webm", "x.avi",
              "", "é", "/dev/null", "/nonexistent/dir", "--"]


@st.composite
def cli_args(draw, occupied: str, scene: str):
    cmd = draw(st.sampled_from(["run", "validate", "bench", "live", "analyze", "plot", "nonsense"]))
    args = [cmd, draw(st.sampled_from([scene, "/nonexistent.toml", "/dev/zero", str(SCENES), "x.wav"]))]
    for _ in range(draw(st.integers(0, 5))):
        args.append(draw(st.sampled_from(FLAGS)))
        if draw(st.booleans()):
            args.append(draw(st.sampled_from(ARG_VALUES)))
    if cmd in ("run", "live", "bench"):
        # never a real run: the output folder holds a run and --force is not in the vocabulary,
        # so `run` ends at the folder check at the latest (bench and live: an arch or flag error
        # or a refused --out; what does start is cut by --frames 1 elsewhere)
        args += ["--out", occupied]
        if cmd == "bench" or cmd == "live":
            args += ["--arch", draw(st.sampled_from(["gpu", "nonsense"]))]
    return args


def test_cli_arguments_never_trace_back(tmp_path):
    occupied = tmp_path / "occupied"
    occupied.mkdir()
    (occupied / "run.json").write_text("{}")
    scene = str(SCENES / "test_small.toml")

    @settings(parent=_settings(FUZZ_EXAMPLES))
    @given(args=cli_args(str(occupied), scene))
    def check(args):
        rc, _, err = sandbox_in_process(args)
        assert_clean(rc, err, args)

    check()


# ---------------------------------------------------------------------------- audio files

@st.composite
def audio_file(draw):
    """(name, bytes) of a sound file that may be broken in one of many ways."""
    import soundfile
    kind = draw(st.sampled_from(["ok", "truncated", "wrong_ext", "zero", "nan", "u8", "float", "six", "1hz", "huge",
                                 "text", "silent", "short"]))
    fmt, ext, subtype = draw(st.sampled_from([("WAV", ".wav", "PCM_16"), ("FLAC", ".flac", "PCM_16"),
                                              ("OGG", ".ogg", "VORBIS"), ("WAV", ".wav", "FLOAT")]))
    rate, channels, frames = 8000, 1, 4096
    if kind == "u8":
        fmt, ext, subtype = "WAV", ".wav", "PCM_U8"
    if kind in ("float", "nan"):
        fmt, ext, subtype = "WAV", ".wav", "FLOAT"
    if kind == "six":
        channels = 6
        if fmt == "OGG":
            fmt, ext, subtype = "WAV", ".wav", "PCM_16"
    if kind == "1hz":
        rate, fmt, ext, subtype = 1, "WAV", ".wav", "PCM_16"
    if kind == "short":
        frames = draw(st.integers(1, 50))
    data = np.sin(np.arange(frames * channels, dtype=np.float64) * 0.3).reshape(frames, channels) * 0.5
    if kind == "nan":
        data[draw(st.integers(0, frames - 1))] = np.nan
    if kind == "silent":
        data[:] = 0
    if kind == "text":
        return "a" + ext, b"not audio at all\n" * draw(st.integers(0, 40))
    if kind == "zero":
        return "a" + ext, b""
    buf = io.BytesIO()
    soundfile.write(buf, data, rate, format=fmt, subtype=subtype)
    raw = buf.getvalue()
    if kind == "truncated":
        raw = raw[: draw(st.integers(0, len(raw)))]
    if kind == "huge" and fmt == "WAV":                 # the header declares ~4 GB of samples
        raw = raw[:4] + (0xFFFFFFF0).to_bytes(4, "little") + raw[8:40] + (0xFFFFFFC0).to_bytes(4, "little") + raw[44:]
    if kind == "wrong_ext":
        ext = draw(st.sampled_from([".mp3", ".ogg", ".flac", ".wav", ".txt"]))
    return "a" + ext, raw


def _check_audio(tmp_path_factory, case, group):
    name, raw = case
    folder = tmp_path_factory.mktemp("aud")
    (folder / name).write_bytes(raw)
    body = (f'[[particles]]\nkind = "audio"\nfile = "{name}"\ncount = 100\n' if group else
            f'[audio]\nfile = "{name}"\n[[emitters]]\nname = "k"\nemit = "onset"\nposition = [0, 0, 0]\n')
    (folder / "s.toml").write_text(body)
    rc, _, err = sandbox_in_process(["validate", str(folder / "s.toml")])
    assert_clean(rc, err, (name, len(raw)))


test_broken_audio_validates_cleanly, test_broken_audio_validates_cleanly_long = \
    fuzz_pair(_check_audio, case=audio_file(), group=st.booleans())


@pytest.mark.parametrize("target", ["/dev/zero", "/dev/null", "/dev/urandom", "/proc/self/mem", "/", "/etc/passwd"])
def test_device_and_system_files_as_audio(tmp_path, target):
    (tmp_path / "s.toml").write_text(f'[[particles]]\nkind = "audio"\nfile = "{target}"\n')
    for extra in ([], ["--allow-outside-paths"]):
        rc, _, err = sandbox_in_process(["validate", str(tmp_path / "s.toml"), *extra])
        assert_clean(rc, err, target)
        assert rc == 2


# ---------------------------------------------------------------------------- through a subprocess, and `run`

@pytest.mark.parametrize("text", [
    '[scene]\nfps = 1e308\n[[particles]]\nkind = "list"\npositions = [[0, 0, 0]]\nradius = 0.1\nmass = 1\n',
    "[[particles]]\nkind = \"list\"\npositions = " + deep(800) + "\n",
    '[[particles]]\nkind = "block"\nmin = [0, 0, 0]\nmax = [1, 1, 1]\nspacing = 1e-300\n',
    '[[particles]]\nkind = "audio"\nfile = "/etc/passwd"\n',
])
def test_bad_scenes_through_run_in_a_subprocess(tmp_path, text):
    (tmp_path / "s.toml").write_text(text)
    p = subprocess.run([sys.executable, "-m", "app.cli", "run", str(tmp_path / "s.toml"), "--frames", "1",
                        "--out", str(tmp_path / "o")], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert_clean(p.returncode, p.stderr, text[:80])
    assert p.returncode == 2 and not (tmp_path / "o").exists()
