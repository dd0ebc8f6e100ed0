"""Reliability (issue 13 items 3-6): asset paths stay in the scene's tree, `validate` checks
what `run` would reject (audio decoded, limits with the reason), memory is estimated before
anything is allocated, and no setting is silently ignored.  docs/reliability.md lists each
bad input and names the test here that holds it."""
import contextlib
import io
import os
import shutil
import textwrap

import numpy as np
import pytest

from app.scene import SceneError, load_scene, scene_root
from tests.conftest import ROOT, SCENES

CHORD = ROOT / "assets" / "chord.wav"


def validate(*args) -> tuple[int, str, str]:
    """``sandbox validate ...`` in this process: (exit status, stdout, stderr)."""
    from app.cli import main
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = main(["validate", *map(str, args)])
        except SystemExit as e:          # argparse's own exits (--help): still no traceback
            rc = e.code
    return rc, out.getvalue(), err.getvalue()


def one_line(err: str) -> str:
    lines = [s for s in err.strip().splitlines() if s.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def audio_scene(folder, file, extra=""):
    path = folder / "s.toml"
    path.write_text(textwrap.dedent(f"""
        [[particles]]
        kind = "audio"
        file = "{file}"
        count = 50
        {extra}
        """))
    return path


# ---------------------------------------------------------------------------- item 5: paths

def test_shipped_scenes_validate_in_their_tree():
    for path in sorted(SCENES.glob("**/*.toml")):
        rc, out, err = validate(path)
        assert rc == 0 and err == "", (path, err)
        assert "memory: about" in out and "stage broad_phase" in out and "contact_capacity" in out


def test_scene_root_is_the_project_for_scenes_in_a_scenes_folder(tmp_path):
    (tmp_path / "proj" / "scenes" / "bench").mkdir(parents=True)
    assert scene_root(tmp_path / "proj" / "scenes" / "bench" / "a.toml") == (tmp_path / "proj").resolve()
    assert scene_root(tmp_path / "x.toml") == tmp_path.resolve()
    assert scene_root(SCENES / "drop.toml") == ROOT


@pytest.mark.parametrize("name, words", [
    ("../outside.wav", "leaves the scene's folder tree"),
    ("sub/../../outside.wav", "leaves the scene's folder tree"),
    ("/etc/passwd", "absolute path '/etc/passwd' refused"),
])
def test_paths_leaving_the_scene_tree_are_refused(tmp_path, name, words):
    (tmp_path / "outside.wav").write_bytes(CHORD.read_bytes())
    (tmp_path / "scene" / "sub").mkdir(parents=True)
    rc, _, err = validate(audio_scene(tmp_path / "scene", name))
    line = one_line(err)
    assert rc == 2 and line.startswith("s.toml: particles[0].file: ") and words in line, line
    assert "--allow-outside-paths" in line


def test_allow_outside_paths_lets_them_through(tmp_path):
    (tmp_path / "outside.wav").write_bytes(CHORD.read_bytes())
    (tmp_path / "scene").mkdir()
    path = audio_scene(tmp_path / "scene", "../outside.wav")
    assert validate(path)[0] == 2
    rc, out, err = validate(path, "--allow-outside-paths")
    assert rc == 0 and err == "" and "outside.wav: 22050 Hz" in out
    absolute = audio_scene(tmp_path / "scene", CHORD.as_posix())
    assert validate(absolute, "--allow-outside-paths")[0] == 0


def test_a_symlink_out_of_the_tree_is_refused(tmp_path):
    (tmp_path / "scene").mkdir()
    os.symlink(CHORD, tmp_path / "scene" / "link.wav")          # resolves outside the tree
    rc, _, err = validate(audio_scene(tmp_path / "scene", "link.wav"))
    assert rc == 2 and "leaves the scene's folder tree" in one_line(err)


@pytest.mark.parametrize("make, words", [
    (lambda p: p.mkdir(), "is a directory, not an audio file"),
    (lambda p: os.mkfifo(p), "is a fifo, not a regular file"),
    (lambda p: os.symlink("/dev/zero", p), "is a character device, not a regular file"),
])
def test_non_regular_files_are_refused_saying_so(tmp_path, make, words):
    make(tmp_path / "thing.wav")
    rc, _, err = validate(audio_scene(tmp_path, "thing.wav"), "--allow-outside-paths")
    assert rc == 2 and words in one_line(err), err


def test_dev_zero_is_named_a_device_not_missing(tmp_path):
    rc, _, err = validate(audio_scene(tmp_path, "/dev/zero"), "--allow-outside-paths")
    line = one_line(err)
    assert rc == 2 and "character device" in line and "no such" not in line


def test_a_scene_that_is_a_device_or_fifo_is_refused(tmp_path):
    os.mkfifo(tmp_path / "f.toml")
    for path in (tmp_path / "f.toml", "/dev/zero"):
        rc, _, err = validate(path)
        assert rc == 2 and "not a regular file" in one_line(err)


# ---------------------------------------------------------------------------- item 3: validate = run's checks

def _write(path, data, rate, subtype=None):
    import soundfile
    soundfile.write(path, data, rate, subtype=subtype)
    return path


@pytest.mark.parametrize("make, words", [
    (lambda d: (d / "a.wav").write_text("this is not audio\n" * 40), "not a readable audio file"),
    (lambda d: (d / "a.wav").write_bytes(b""), "empty (0 bytes)"),
    (lambda d: _write(d / "a.wav", np.full(4096, np.nan), 8000, "FLOAT"), "NaN or Inf"),
    (lambda d: _write(d / "a.wav", np.zeros(4096), 8000), "silent"),
    (lambda d: _write(d / "a.wav", 0.5 * np.ones(10), 8000), "too short: 10 samples"),
    (lambda d: _write(d / "a.wav", np.sin(np.arange(4096.0)), 100), "sample rate 100 Hz"),
    (lambda d: (d / "a.wav").write_bytes(CHORD.read_bytes()[:40]), "a.wav"),          # header only
])
def test_validate_decodes_the_audio_as_run_does(tmp_path, make, words):
    make(tmp_path)
    rc, out, err = validate(audio_scene(tmp_path, "a.wav"))
    line = one_line(err)
    assert rc == 2 and line.startswith("s.toml: particles[0].file: ") and words in line, line


def test_validate_checks_the_features_against_the_sample_rate(tmp_path):
    _write(tmp_path / "a.wav", np.sin(np.arange(8192.0)), 8000)
    path = tmp_path / "s.toml"
    path.write_text('[audio]\nfile = "a.wav"\nfmax = 6000\n[[emitters]]\nname = "k"\nemit = "onset"\n'
                    'position = [0, 0, 0]\n')
    rc, _, err = validate(path)
    assert rc == 2 and "audio: fmax must be <= sample_rate/2 = 4000 Hz" in one_line(err)


@pytest.mark.parametrize("text, key, words", [
    ('[scene]\nfps = 1e308', "scene.fps", "must be <= 10000"),
    ('[scene]\nfps = 1e-9', "scene.fps", "gives a step h = 1 / (fps * substeps)"),
    ('[scene]\nsubsteps = 100000', "scene.substeps", "must be <= 10000"),
    ('[scene]\nframes = 9223372036854775807', "scene.frames", "must be <= 10000000"),
    ('[physics]\nsolver_iterations = 1000000000', "physics.solver_iterations", "must be <= 10000"),
    ('[physics]\ncontact_relaxation = 2', "physics.contact_relaxation", "must be <= 1.9"),
    ('[physics]\ncontact_relaxation = 0', "physics.contact_relaxation", "must be > 0"),
    ('[physics]\ncontact_relaxation_tail = -1', "physics.contact_relaxation_tail", "must be >= 0"),
    ('[physics]\ngravity = [0, 1e300, 0]', "physics.gravity", "within +-1e+09"),
    ('[render]\nwidth = 60000', "render.width", "must be <= 8192"),
])
def test_limits_are_checked_at_validation_with_the_reason(tmp_path, text, key, words):
    path = tmp_path / "s.toml"
    path.write_text(text + '\n[[particles]]\nkind = "list"\npositions = [[0, 0, 0]]\nradius = 0.1\nmass = 1\n')
    rc, _, err = validate(path)
    line = one_line(err)
    assert rc == 2 and line.startswith(f"s.toml: {key}: ") and words in line, line


@pytest.mark.parametrize("body, key, words", [
    ('kind = "block"\nmin = [0, 0, 0]\nmax = [1, 1, 1]\nspacing = 1e-300\nradius = 0.01', "particles[0].spacing",
     "gives more than 1e308 particles"),
    ('kind = "block"\nmin = [0, 0, 0]\nmax = [1, 1, 1]\nspacing = 1e-4\nradius = 0.01', "particles[0].spacing",
     "gives 1e+12 particles (1e+04 x 1e+04 x 1e+04), more than 50000000"),
    ('kind = "block"\nmin = [0, 0, 0]\nmax = [1, 1, 1]\nspacing = 0.1\nvelocity = [1e300, 0, 0]',
     "particles[0].velocity", "within +-1e+06"),
    ('kind = "list"\npositions = [[0, 0, 0]]\nvelocities = [[0, 2e6, 0]]\nradius = 0.1\nmass = 1',
     "particles[0].velocities[0]", "within +-1e+06"),
    ('kind = "list"\npositions = [[0, 0, 0]]\nradius = 1e-300\nmass = 1', "particles[0].radius", ">= 1e-06 m"),
    ('kind = "list"\npositions = [[0, 0, 1e300]]\nradius = 0.1\nmass = 1', "particles[0].positions[0]", "within"),
    ('kind = "list"\npositions = [[0, 0, 0]]\nradius = 0.1\nmass = 1e308', "particles[0].mass", "not a physical"),
    ('kind = "audio"\nfile = "a.wav"\ncount = 1000000000', "particles[0].count", "must be <= 50000000"),
    ('kind = "list"\npositions = [[0, 0, 99999999999999999999]]\nradius = 0.1\nmass = 1', "particles[0].positions",
     ""),
])
def test_magnitudes_and_counts_are_refused_at_validation(tmp_path, body, key, words):
    shutil.copyfile(CHORD, tmp_path / "a.wav")
    path = tmp_path / "s.toml"
    path.write_text("[[particles]]\n" + body + "\n")
    rc, _, err = validate(path)
    line = one_line(err)
    assert rc == 2 and line.startswith(f"s.toml: {key}") and words in line and len(line) < 300, line


def test_deep_nesting_is_a_one_line_error_not_a_recursion_error(tmp_path):
    path = tmp_path / "deep.toml"
    path.write_text('[[particles]]\nkind = "list"\npositions = ' + "[" * 2000 + "]" * 2000 + "\n")
    rc, _, err = validate(path)
    assert rc == 2 and "nested too deep" in one_line(err)
    path.write_text("a = " + "9" * 5000 + "\n")                 # past Python's int-string limit
    rc, _, err = validate(path)
    assert rc == 2 and one_line(err).startswith("deep.toml: ")


@pytest.mark.parametrize("args, words", [
    (("--width", "60000", "--height", "60000"), "--width: must be 16 .. 8192"),
    (("--height", "9000"), "--height: must be 16 .. 8192"),
    (("--frames", str(2 ** 63)), "--frames: must be <= 10000000"),
    (("--frames", "0"), "--frames: must be > 0"),
    (("--checkpoint-every", "0"), "--checkpoint-every: must be > 0"),
    (("--checkpoint-every", "4"), "--checkpoint-every: 4 frames is not less than the run's 4"),
])
def test_run_flags_are_limited_before_anything_is_built(tmp_path, capsys, args, words):
    from app.cli import main
    rc = main(["run", str(SCENES / "test_small.toml"), "--out", str(tmp_path / "o"), *args])
    err = capsys.readouterr().err
    assert rc == 2 and words in one_line(err) and not (tmp_path / "o").exists()


# ---------------------------------------------------------------------------- item 4: memory

def test_memory_estimate_grows_with_the_scene_and_is_printed():
    from app.memory import estimate
    small, big = load_scene(SCENES / "test_small.toml"), load_scene(SCENES / "dam_break.toml")
    e_small, e_big = estimate(small), estimate(big)
    assert e_small.contact_capacity == max(1024, 8 * small.particle_count)
    assert e_big.parts["contacts"] > 50 * e_small.parts["contacts"] and e_big.total > e_small.total
    f64 = estimate(big, precision="f64")
    assert f64.parts["particles"] > e_big.parts["particles"]
    wide = estimate(small, width=8000, height=8000)
    assert wide.parts["frames"] > 8000 * 8000 * 20


def test_a_scene_over_the_available_memory_exits_2_with_the_estimate(tmp_path, monkeypatch):
    shutil.copyfile(CHORD, tmp_path / "a.wav")
    path = audio_scene(tmp_path, "a.wav").read_text().replace("count = 50", "count = 40000000")
    (tmp_path / "s.toml").write_text(path)
    monkeypatch.setenv("SANDBOX_MEMORY_AVAILABLE", str(8 << 30))
    rc, _, err = validate(tmp_path / "s.toml")
    line = one_line(err)
    assert rc == 2 and "needs about" in line and "GiB" in line and "40000000 particles" in line
    assert "MemAvailable" in line
    monkeypatch.setenv("SANDBOX_MEMORY_AVAILABLE", str(1 << 50))
    assert validate(tmp_path / "s.toml")[0] == 0


def test_available_memory_is_read_from_proc_meminfo(monkeypatch):
    from app.memory import available_bytes
    monkeypatch.delenv("SANDBOX_MEMORY_AVAILABLE", raising=False)
    text = open("/proc/meminfo").read()
    kb = int(next(line for line in text.splitlines() if line.startswith("MemAvailable")).split()[1])
    assert abs(available_bytes() - kb * 1024) < 512 << 20         # it moves a little between the reads


# ---------------------------------------------------------------------------- item 6: no setting ignored

def _physics_scene(tmp_path, physics: str):
    path = tmp_path / "s.toml"
    path.write_text(f"[physics]\n{physics}\n" + '[[particles]]\nkind = "block"\nmin = [0, 0, 0]\nmax = [0.2, 0.2, 0.2]\n'
                    'spacing = 0.1\n[[colliders]]\nshape = "plane"\npoint = [0, -1, 0]\nnormal = [0, 1, 0]\n')
    return path


def test_stages_clusters_false_is_refused_while_an_impulse_stage_is_on(tmp_path):
    rc, _, err = validate(_physics_scene(tmp_path, "stages = { clusters = false }"))
    assert rc == 2 and one_line(err).startswith("s.toml: physics.stages.clusters: = false is refused")
    off = "stages = { clusters = false, collision_impulses = false, contact_impulses = false }"
    rc, out, _ = validate(_physics_scene(tmp_path, off))
    assert rc == 0 and "stage clusters: off" in out and "stage collision_impulses: off" in out


def test_stages_ccd_is_physics_ccd(tmp_path):
    scene = load_scene(_physics_scene(tmp_path, "stages = { ccd = false }"))
    assert scene.physics.ccd == "off"
    assert load_scene(_physics_scene(tmp_path, "stages = { ccd = true }")).physics.ccd == "on"
    rc, _, err = validate(_physics_scene(tmp_path, 'ccd = "on"\nstages = { ccd = false }'))
    assert rc == 2 and "physics.stages.ccd: = false contradicts physics.ccd = 'on'" in one_line(err)


def test_stages_colliders_false_removes_the_colliders(tmp_path):
    from app.builder import resolved_config, scene_colliders
    on, off = (load_scene(_physics_scene(tmp_path, f"stages = {{ colliders = {v} }}")) for v in ("true", "false"))
    assert len(scene_colliders(on)) == 1 and scene_colliders(off) == ()
    assert resolved_config(on)["colliders"] == 1 and resolved_config(off)["colliders"] == 0


def test_validate_prints_every_derived_value(tmp_path):
    rc, out, _ = validate(SCENES / "test_small.toml")
    for key in ("restitution_threshold = ", "cell_size = ", "contact_slop = ", "max_push_speed = ",
                "contact_capacity = 5832", "contact_margin = ", "solver_mode = parallel", "dt = "):
        assert key in out, (key, out)
    assert "stage contact_impulses: on" in out


def test_resolved_config_is_what_the_world_holds(tmp_path):
    """The derived values printed by validate (sim.world.resolved_settings) are those a built
    world uses: the formulas live in two places, this keeps them equal."""
    from app.builder import build_world, resolved_config
    from tests.conftest import runtime_for
    scene = load_scene(SCENES / "test_small.toml")
    runtime_for("cpu", "f32")
    world, _ = build_world(scene)
    doc = resolved_config(scene, arch="cpu")
    assert doc["restitution_threshold"] == world.threshold
    assert doc["contact_slop"] == world.slop and doc["max_push_speed"] == world.max_push_speed
    assert doc["contact_margin"] == world.margin and doc["contact_capacity"] == world.contacts.capacity
    assert doc["cell_size"] == pytest.approx(world.grid.cell_size_min, rel=1e-12)
    assert doc["stages"] == world.plan_report() and doc["deterministic"] == world.cfg.deterministic
    assert doc["shock_propagation"] == (world.shock is not None)
    assert doc["contact_relaxation"] == world.cfg.relaxation() == scene.physics.contact_relaxation
    assert doc["contact_relaxation_tail"] == world.cfg.relaxation_tail()


def test_taichi_python_warnings_stay_out_of_the_terminal(monkeypatch):
    """Taichi warns "You are unrolling more than 32 iterations" through the warnings module
    (module "taichi"), once per compiled colour sweep: kept off stderr unless --verbose or
    SANDBOX_TAICHI_LOG; the environment is as it was after the command."""
    import warnings

    import app.cli

    def noisy(args):
        seen_env.append(os.environ.get("SANDBOX_TAICHI_LOG"))
        warnings.warn_explicit("You are unrolling more than 32 iterations", SyntaxWarning, "impulses.py", 258,
                               module="taichi")
        return 0
    monkeypatch.setattr(app.cli, "_validate", noisy)
    for env, flag, shown in ((None, [], 0), ("warn", [], 1), (None, ["--verbose"], 1)):
        seen_env = []
        if env is None:
            monkeypatch.delenv("SANDBOX_TAICHI_LOG", raising=False)
        else:
            monkeypatch.setenv("SANDBOX_TAICHI_LOG", env)
        with warnings.catch_warnings(record=True) as seen:
            warnings.simplefilter("always")
            rc, _, err = validate(SCENES / "test_small.toml", *flag)
        assert rc == 0 and err == "" and len(seen) == shown, (env, flag, seen)
        assert seen_env == [env or ("warn" if flag else None)] and os.environ.get("SANDBOX_TAICHI_LOG") == env


TAICHI_LINE = ("[Taichi]", "[W ", "[I ", "unrolling more than", "falling back")


def test_taichi_output_is_shown_only_with_verbose(tmp_path):
    """A run of the small fixture on ``auto`` (on a machine without CUDA: the fallback warning;
    a kernel compile may add "Assign may lose precision"): without --verbose neither
    stream holds a line of Taichi's (banner, "Starting on arch", log, warnings); with it they
    are there.  (The "unrolling" SyntaxWarnings come with a kernel compile, not a cache hit:
    the in-process test above holds them.)"""
    import subprocess
    import sys

    def run(*flag):
        out = tmp_path / f"o{len(flag)}"
        p = subprocess.run([sys.executable, "-m", "app.cli", "run", str(SCENES / "test_small.toml"), "--arch", "auto",
                            "--frames", "2", "--no-png", "--out", str(out), *flag], cwd=ROOT, capture_output=True,
                           text=True, timeout=600, env={k: v for k, v in os.environ.items()
                                                        if k not in ("SANDBOX_TAICHI_LOG", "ENABLE_TAICHI_HEADER_PRINT")})
        assert p.returncode == 0, p.stderr
        return p.stdout, p.stderr
    out, err = run()
    assert [ln for ln in (out + err).splitlines() if any(t in ln for t in TAICHI_LINE)] == [], (out, err)
    assert err == "" and len(out.splitlines()) == 1 and "test_small.toml: 2 frames" in out, (out, err)
    out, err = run("--verbose")
    assert "[Taichi] version" in out and "[Taichi] Starting on arch=" in out, out
    if " on cpu in " in out:                             # auto fell back: Taichi says so, at level warn
        assert "falling back to CPU" in err, err


def test_a_wav_header_declaring_a_huge_length_is_read_for_what_it_holds(tmp_path):
    """RIFF and data sizes of ~4 GB over 0.37 s of samples: libsndfile reads what is there,
    nothing is allocated for the declared length, and validate answers at once."""
    raw = bytearray(CHORD.read_bytes()[:44 + 2 * 8192])      # 16-bit mono, 44-byte header
    raw[4:8] = (0xFFFFFFF0).to_bytes(4, "little")
    raw[40:44] = (0xFFFFFFC0).to_bytes(4, "little")
    (tmp_path / "a.wav").write_bytes(bytes(raw))
    rc, out, err = validate(audio_scene(tmp_path, "a.wav"))
    assert (rc, err) == (0, "") and "a.wav: 22050 Hz, 0.37" in out, (rc, err, out)


@pytest.mark.parametrize("table", ["[[particles]]\nkind", "[[colliders]]\nshape"])
def test_a_list_where_a_kind_or_shape_name_goes_is_exit_2(tmp_path, table):
    """Found by the slow fuzz: `shape = [1]` raised TypeError (unhashable list) out of a dict lookup."""
    path = tmp_path / "s.toml"
    path.write_text('[[emitters]]\nname = "e"\nposition = [0, 0, 0]\n' + table + " = [1, 2]\n")
    rc, _, err = validate(path)
    assert rc == 2 and "must be one of" in one_line(err)


def test_a_key_holding_a_line_break_is_shown_escaped_on_one_line(tmp_path):
    """Found by the slow fuzz: an unknown key "\\r" broke the one-line message in two."""
    path = tmp_path / "s.toml"
    path.write_text('"a\\rb\\u2028c" = 0\n[[particles]]\nkind = "list"\npositions = [[0, 0, 0]]\nradius = 0.1\nmass = 1\n')
    rc, _, err = validate(path)
    line = one_line(err)
    assert rc == 2 and line.startswith("s.toml: a\\rb\\u2028c: unknown key"), line
