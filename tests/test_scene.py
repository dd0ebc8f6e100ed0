"""Scene loader: defaults, expansion, and one clear exit-2 message per bad input.

Reference: DESIGN.md's contract — bad input exits 2 with one line naming the file and the
key path, never a traceback.
"""
import subprocess
import sys

import numpy as np
import pytest

from app.cli import main
from app.scene import SceneError, load_scene, parse_scene
from tests.conftest import ROOT, SCENES

GOOD = """
[scene]
name = "t"
fps = 50
substeps = 2
[domain]
min = [0, 0, 0]
max = [1, 1, 1]
[[particles]]
kind = "list"
positions = [[0.5, 0.5, 0.5], [0.2, 0.2, 0.2]]
radius = 0.05
mass = 1.0
"""


def test_good_scene_defaults_and_units(tmp_path):
    s = parse_scene(GOOD, tmp_path / "t.toml")
    assert s.meta.dt == pytest.approx(1.0 / 100.0)  # h = 1 / (fps * substeps)
    assert s.physics.gravity == (0.0, -9.81, 0.0)
    assert s.particle_count == 2
    g = s.particles[0]
    assert g.positions.shape == (2, 3) and g.velocities.shape == (2, 3)
    np.testing.assert_array_equal(g.radii, [0.05, 0.05])


def _block(tmp_path, keys: str):
    """GOOD with its particles replaced by one block with these keys."""
    text = GOOD.split("[[particles]]")[0] + '\n[[particles]]\nkind = "block"\n' + keys
    return parse_scene(text, tmp_path / "b.toml").particles[0]


def test_block_expands_to_a_lattice(tmp_path):
    g = _block(tmp_path, "min = [0.1, 0.1, 0.1]\nmax = [0.3, 0.5, 0.3]\nspacing = 0.1\ndensity = 1000.0\n")
    assert g.count == 3 * 5 * 3
    # mass = density * 4/3 pi r^3 with the default radius spacing / 2
    np.testing.assert_allclose(g.masses, 1000.0 * 4.0 / 3.0 * np.pi * 0.05 ** 3)


def test_hexagonal_block_is_close_packed(tmp_path):
    # Reference: face-centred cubic packing with nearest-neighbour distance d: every interior
    # point has 12 neighbours at exactly d, none closer, and the number density is sqrt(2)/d^3.
    from scipy.spatial import cKDTree
    x = _block(tmp_path, "min = [0.05, 0.05, 0.05]\nmax = [0.95, 0.95, 0.95]\nspacing = 0.05\nradius = 0.02\n"
                         'lattice = "hexagonal"\n').positions
    assert np.all(x >= 0.05 - 1e-12) and np.all(x <= 0.95 + 1e-12)
    d, _ = cKDTree(x).query(x, 13)
    assert d[:, 1].min() >= 0.05 * (1 - 1e-9)
    interior = np.all((x > 0.2) & (x < 0.8), axis=1)
    np.testing.assert_allclose(d[interior, 1:13], 0.05, rtol=1e-9)
    assert abs(len(x) / (0.9 ** 3 * np.sqrt(2) / 0.05 ** 3) - 1) < 0.15   # edges lose a few


def test_shipped_scenes_validate():
    for path in sorted(SCENES.glob("*.toml")):
        load_scene(path)  # raises on any problem


BAD = [
    # (replacement applied to GOOD, key the message must name)
    (("fps = 50", "fps = 0"), "scene.fps"),
    (("fps = 50", "fps = -3"), "scene.fps"),
    (("fps = 50", 'fps = "fast"'), "scene.fps"),
    (("substeps = 2", "substeps = 1.5"), "scene.substeps"),
    (("radius = 0.05", "radius = -1.0"), "particles[0].radius"),
    (("mass = 1.0", "mass = 0.0"), "particles[0].mass"),
    (("mass = 1.0", "mass = -2.0"), "particles[0].mass"),
    (("mass = 1.0", "masses = [1.0, -1.0]"), "particles[0].masses[1]"),
    (("name = \"t\"", "name = \"t\"\ncolour = 3"), "scene.colour"),
    (("[domain]", "[physics]\ngravty = [0, -9.8, 0]\n[domain]"), "physics.gravty"),
    (("[domain]", "[physics]\ngravity = [0, -9.8]\n[domain]"), "physics.gravity"),
    (("[domain]", "[physics]\nccd = \"sometimes\"\n[domain]"), "physics.ccd"),
    (("[domain]", "[physics]\nspeculative_reach = 2.0\n[domain]"), "physics.speculative_reach"),
    (("[domain]", "[physics]\nshock_propagation = 1\n[domain]"), "physics.shock_propagation"),
    (("[0.5, 0.5, 0.5]", "[1.5, 0.5, 0.5]"), "particles[0].positions[0]"),
    (("max = [1, 1, 1]", "max = [1, -1, 1]"), "domain.max"),
    (('kind = "list"', 'kind = "cloud"'), "particles[0].kind"),
    (("radius = 0.05", "radius = 0.05\nradii = [0.1, 0.1]"), "particles[0].radii"),
    (("[[particles]]", "[render]\ncolor_by = \"rainbow\"\n[[particles]]"), "render.color_by"),
    (("[[particles]]", "[[colliders]]\nshape = \"torus\"\n[[particles]]"), "colliders[0].shape"),
    (("[[particles]]", "[[colliders]]\nshape = \"sphere\"\ncenter = [0,0,0]\nradius = 0\n[[particles]]"),
     "colliders[0].radius"),
    (("positions = [[0.5, 0.5, 0.5], [0.2, 0.2, 0.2]]", "positions = [[0.5, 0.5]]"), "particles[0].positions"),
    (("[[particles]]", "[[particles]]\nkind = \"audio\"\nfile = \"missing.wav\"\n[[particles]]"),
     "particles[0].file"),
    (("fps = 50", "fps = = 50"), "TOML syntax error"),
]


@pytest.mark.parametrize("change,key", BAD, ids=[k for _, k in BAD])
def test_bad_scene_exits_2_naming_the_key(tmp_path, capsys, change, key):
    old, new = change
    assert old in GOOD
    path = tmp_path / "bad.toml"
    path.write_text(GOOD.replace(old, new, 1))
    code = main(["validate", str(path)])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1, err
    assert err.startswith("bad.toml: "), err
    assert key in err, err


def test_missing_scene_file(tmp_path, capsys):
    assert main(["validate", str(tmp_path / "nope.toml")]) == 2
    assert "nope.toml" in capsys.readouterr().err


def test_run_rejects_bad_arguments(capsys):
    assert main(["run", str(SCENES / "drop.toml"), "--frames", "0"]) == 2
    assert "--frames" in capsys.readouterr().err
    assert main(["run", str(SCENES / "drop.toml"), "--arch", "tpu"]) == 2
    assert "--arch" in capsys.readouterr().err


def test_bad_input_never_prints_a_traceback(tmp_path):
    path = tmp_path / "drop.toml"
    path.write_text(GOOD.replace("radius = 0.05", "radius = -1.0"))
    p = subprocess.run([sys.executable, "-m", "app.cli", "run", str(path), "--headless", "--frames", "2",
                        "--out", str(tmp_path / "out")], capture_output=True, text=True, cwd=ROOT)
    assert p.returncode == 2
    assert p.stderr.strip() == "drop.toml: particles[0].radius: must be > 0 (got -1.0)"
    assert "Traceback" not in p.stderr
    assert not (tmp_path / "out").exists()  # nothing half-written


def test_scene_error_is_a_value_error():
    with pytest.raises(SceneError):
        parse_scene("[scene]\nfps = 0\n[[particles]]\nkind='list'\npositions=[[0,0,0]]\nradius=1\nmass=1\n",
                    __import__("pathlib").Path("x.toml"))
