"""`sandbox plot DIR` (issue 11 item 5): a run's run.json drawn as PNGs; bad input exits 2
with one line naming the file."""
import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

from tests.conftest import ROOT, SCENES

PNGS = ["clusters.png", "energy.png", "momentum.png", "overlap.png", "stage_times.png"]
SIZE = (650, 1000)        # app/plot.py: 10 x 6.5 inches at 100 dpi


@pytest.fixture(scope="module")
def small_run(tmp_path_factory, small_cpu_run):
    """A copy of the shared test_small run (plot writes DIR/plots)."""
    out = tmp_path_factory.mktemp("plot") / "run"
    shutil.copytree(small_cpu_run, out)
    return out


def plot(capsys, *args):
    from app.cli import main
    rc = main(["plot", *map(str, args)])
    return rc, capsys.readouterr()


def check_pngs(folder):
    import imageio.v3 as iio
    assert sorted(p.name for p in folder.iterdir()) == PNGS
    for name in PNGS:
        img = iio.imread(folder / name)
        assert img.shape[:2] == SIZE, name
        assert (folder / name).stat().st_size > 20_000, name
        rgb = img[..., :3].reshape(-1, 3).astype(float)
        assert rgb.var(axis=0).sum() > 500.0, name                    # drawn, not blank
        assert (rgb.min(axis=1) < 128).mean() > 0.01, name            # some ink: text, lines


def test_plot_writes_the_pngs_into_dir_plots(small_run, capsys):
    rc, cap = plot(capsys, small_run)
    assert rc == 0, cap.err
    check_pngs(small_run / "plots")
    assert "5 plots" in cap.out


def test_plot_out_elsewhere_and_an_interrupted_old_format_run(small_run, tmp_path, capsys):
    # an interrupted run whose run.json predates the per-frame stage times and had no clusters stage
    run = tmp_path / "old"
    run.mkdir()
    doc = json.loads((small_run / "run.json").read_text())
    doc.update(status="interrupted", complete=False, last_frame=2, health_series=doc["health_series"][:3])
    doc.pop("stage_ms_series")
    doc["cluster_events"] = {"step": [], "cluster_count": [], "cluster_largest": [], "cluster_size_histogram_log2": []}
    (run / "run.json").write_text(json.dumps(doc))
    rc, cap = plot(capsys, run, "--out", tmp_path / "figs")
    assert rc == 0, cap.err
    check_pngs(tmp_path / "figs")
    assert not (run / "plots").exists()


@pytest.mark.parametrize("content, words", [
    (None, "no such file"),
    ("{ not json", "not valid JSON"),
    ("[1, 2]", "not a sandbox run.json"),
    (json.dumps({"status": "running", "complete": False}), "no frames recorded"),
    (json.dumps({"status": "ok", "health_series": []}), "no frames recorded"),
    (b"\xff\xfe\x00binary", "not a text file"),
])
def test_bad_or_missing_run_json_exits_2_naming_the_file(tmp_path, capsys, content, words):
    if isinstance(content, bytes):
        (tmp_path / "run.json").write_bytes(content)
    elif content is not None:
        (tmp_path / "run.json").write_text(content)
    rc, cap = plot(capsys, tmp_path)
    assert rc == 2
    line = cap.err.strip()
    assert "\n" not in line and str(tmp_path / "run.json") in line and words in line, line
    assert not (tmp_path / "plots").exists()


def test_plot_without_matplotlib_names_the_extra(small_run, tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib", None)          # import matplotlib -> ImportError
    rc, cap = plot(capsys, small_run, "--out", tmp_path / "figs")
    assert rc == 2
    assert "matplotlib" in cap.err and "particle-sandbox[plot]" in cap.err and "\n" not in cap.err.strip()


def test_plot_cli_missing_dir_is_one_line(tmp_path):
    p = subprocess.run([sys.executable, "-m", "app.cli", "plot", str(tmp_path / "nowhere")], cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert p.stderr.strip() == (f"sandbox plot: {tmp_path / 'nowhere' / 'run.json'}: no such file "
                                f"(DIR must be the --out folder of a `sandbox run`)")


def test_plots_follow_the_run_json_numbers(small_run):
    """The energy curve drawn is run.json's: the figure's line data equal the health series."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from app.plot import _energy, load_run
    doc = load_run(small_run)
    fig = plt.figure()
    try:
        _energy(fig, doc)
        lines = {ln.get_label(): ln for ln in fig.axes[0].get_lines()}
        assert np.allclose(lines["total"].get_ydata(), [h["total_energy"] for h in doc["health_series"]])
        assert np.allclose(lines["kinetic"].get_xdata(), [h["time"] for h in doc["health_series"]])
    finally:
        plt.close(fig)
    shutil.rmtree(small_run / "plots", ignore_errors=True)
