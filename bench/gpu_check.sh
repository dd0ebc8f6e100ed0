#!/usr/bin/env bash
# The project's one GPU script (shared/GPU.md): on a machine with one NVIDIA H100/H200, Python 3.12,
# numpy, no Taichi and no network.  Brings Taichi from wheels in .whl/ (see GPU.md for the
# download command, run beforehand on a machine with network), then in one go, well inside
# 10 minutes:
#   1. the correctness tests that matter on cuda (arch matrix cpu + cuda),
#   2. the audio features on cuda (against numpy's rfft in the same process) and the benchmark
#      scenes timed on cuda and cpu in the same run,
#   3. a table in $OUT (or the folder given as $1).
# Usage: bash bench/gpu_check.sh [OUT_DIR]
set -uo pipefail
cd "$(dirname "$0")/.."
OUT_DIR="${1:-${OUT:-out/gpu_check}}"
mkdir -p "$OUT_DIR"
if ! python3 -c "import taichi" 2>/dev/null; then
  python3 -m pip install -q --no-index --no-deps --no-compile --target "$HOME/site" .whl/*.whl || exit 1
  export PYTHONPATH="$HOME/site:$PWD"
else
  export PYTHONPATH="$PWD"
fi
export PYTHONUNBUFFERED=1 SANDBOX_ARCHES=cpu,cuda
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader > "$OUT_DIR/gpu.txt" 2>&1
log="$OUT_DIR/log.txt"
{
  echo "== $(cat "$OUT_DIR/gpu.txt") $(date -u +%F)"
  echo "== tests (cpu + cuda arch matrix)"
  if python3 -c "import pytest" 2>/dev/null; then
    timeout 240 python3 -m pytest -q -x -p no:cacheprovider tests/test_arch.py tests/test_dynamics.py \
      $(ls tests/test_broad_phase.py tests/test_impulses.py tests/test_clusters.py tests/test_fourier.py 2>/dev/null) 2>&1 | tail -15
  else
    echo "pytest absent: arch parity via the CLI instead"
    for a in cpu cuda; do
      timeout 120 python3 -m app.cli run scenes/test_small.toml --headless --frames 4 --out "/tmp/gc_$a" --arch $a --no-png
    done
    python3 - <<'PY'
import numpy as np
a, b = np.load("/tmp/gc_cpu/state.npz"), np.load("/tmp/gc_cuda/state.npz")
print("cpu vs cuda max |dx| =", float(np.abs(a["x"] - b["x"]).max()))
PY
  fi
  echo "== audio features on cuda (issue 10: against numpy's rfft of the prepared frames, same process)"
  timeout 90 python3 bench/bench_features.py --arch cuda --repeats 5 2>&1 | tail -14
  echo "== benchmark scenes, cuda and cpu in the same run"
  for s in scenes/drop.toml scenes/pile.toml scenes/dam_break.toml; do
    timeout 150 python3 -m app.cli bench "$s" --arch cuda,cpu --frames 10 --repeats 2 \
      --json "$OUT_DIR/bench_$(basename "$s" .toml).json" 2>&1
  done
} 2>&1 | tee "$log"
python3 - "$OUT_DIR" <<'PY'
import json, pathlib, sys
out = pathlib.Path(sys.argv[1])
rows = ["| scene | arch | particles | ms/step | particle-steps/s |", "|---|---|---|---|---|"]
for f in sorted(out.glob("bench_*.json")):
    doc = json.loads(f.read_text())
    for r in doc["results"]:
        if "error" in r:
            rows.append(f"| {f.stem[6:]} | {r['arch']} | error: {r['error']} | | |")
        else:
            rows.append(f"| {f.stem[6:]} | {r['arch']} | {r['particles']} | {r['ms_per_step']:.3f} | {r['particle_steps_per_s']:.3g} |")
(out / "table.md").write_text("\n".join(rows) + "\n")
print("\n".join(rows))
PY
