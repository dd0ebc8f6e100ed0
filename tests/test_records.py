"""sim.records and sim.clusters.ClusterEvents: the per-step and per-frame records a run keeps
for run.json give back exactly what was appended, and cost bytes per number, not objects."""
import json
import random
import tracemalloc

import numpy as np

from sim.records import Column, Rows


def _health_like(rng: random.Random, i: int) -> dict:
    """The shape of a frame's health row (app.export._frame_health): floats, ints, bools, vectors."""
    return {"kinetic_energy": rng.random() * 1e3, "linear_momentum": [rng.gauss(0, 1) for _ in range(3)],
            "nonfinite_count": 0, "outside_domain": rng.randrange(3), "max_speed": rng.random(),
            "momentum_free_axes": [0, 2], "frame": i, "time": i / 60, "contact_overflow": False,
            "penetration_max": 0.0 if i % 2 else rng.random()}


def test_rows_give_back_what_was_appended_types_and_key_order_included():
    rng = random.Random(3)
    rows = [_health_like(rng, i) for i in range(50)]
    rows[7]["outside_domain"] = 2.5                    # an int column meets a float: kept as given
    rows[9]["momentum_free_axes"] = [1]                # a vector of another length
    rows[11] = {"frame": 11, "note": None, "kinetic_energy": float("nan")}   # other keys, other order
    rows[12]["huge"] = 1 << 70                         # beyond int64: a Python object
    rows[13]["linear_momentum"] = [-0.0, float("inf"), 1e-308]
    r = Rows(rows)
    back = r.rows()
    assert len(r) == 50 and json.dumps(back) == json.dumps(rows)
    assert [list(b) for b in back] == [list(a) for a in rows]
    assert [[type(v) for v in b.values()] for b in back] == [[type(v) for v in a.values()] for a in rows]
    assert r[-1] == rows[-1] and json.dumps(r[11]) == json.dumps(rows[11])      # (NaN != NaN)
    # a checkpoint's rows come back through json.loads: compared with what the parser gave (in a
    # process where Taichi set flush-to-zero, strtod may read the subnormal 1e-308 as 0.0)
    loaded = json.loads(json.dumps(back))
    assert json.dumps(Rows(loaded).rows()) == json.dumps(loaded)


def test_rows_cost_numbers_not_python_objects():
    """A health-like row of 14 numbers: a dict of Python floats is ~1 KB; here ~120 bytes."""
    rng = random.Random(1)
    rows = [_health_like(rng, i) for i in range(2000)]
    r = Rows()
    for row in rows[:1000]:
        r.append(row)
    tracemalloc.start()
    before = tracemalloc.get_traced_memory()[0]
    kept = Rows()
    for row in rows:
        kept.append(row)
    grown = tracemalloc.get_traced_memory()[0] - before
    tracemalloc.stop()
    as_lists = sum(len(json.dumps(row)) for row in rows)      # a lower bound of the dicts' own size
    assert grown / len(rows) < 400, grown / len(rows)          # doubling: at most 2x the 14 x 8 bytes + filler
    assert grown < as_lists / 2, (grown, as_lists)


def test_a_column_grows_by_doubling_and_truncates():
    c = Column(np.int32, 3)
    for i in range(100):
        c.append([i, -i, 2 * i])
    c.extend(np.arange(30).reshape(10, 3))
    assert c.values.shape == (110, 3) and c.values[99].tolist() == [99, -99, 198] and c.tolist()[-1] == [27, 28, 29]
    assert len(c._data) == 128                   # 16 -> 32 -> 64 -> 128: amortised
    c.truncate(5)
    assert len(c) == 5 and c.values[-1].tolist() == [4, -4, 8]


def test_a_column_spills_to_a_file_and_reads_back_the_same_rows():
    """Past ``spill_rows`` rows a column's older rows go to a temporary file: the buffer stays
    that size, and values, row, truncate and extend see every row as appended."""
    rng = np.random.default_rng(2)
    want = rng.integers(-2 ** 40, 2 ** 40, (1000, 3))
    c = Column(np.int64, 3, spill_rows=64)
    for i in range(300):
        c.append(want[i])
    c.extend(want[300:])
    assert len(c) == 1000 and c._data.shape == (64, 3) and c._spilled == 960
    assert np.array_equal(c.values, want) and c.tolist() == want.tolist()
    assert all(np.array_equal(c.row(i), want[i]) for i in (0, 63, 64, 500, 959, 960, 999))
    c.truncate(970)                                   # within the buffer
    assert np.array_equal(c.values, want[:970])
    c.truncate(100)                                   # into the file
    c.extend(want[100:200])
    assert len(c) == 200 and np.array_equal(c.values, want[:200])
    rows = [{"a": float(i), "b": [i, -i], "c": i % 3 == 0} for i in range(100)]
    r = Rows(rows, spill_rows=8)
    assert r._shape_of._spilled == 96 and r._columns["a"].column._data.shape == (8,)
    assert r.rows() == rows and r[3] == rows[3] and r[-1] == rows[-1] and r[95] == rows[95]


def test_cluster_events_match_the_device_rows_and_round_trip():
    from sim.clusters import HISTOGRAM_BINS, ClusterEvents, histogram_list
    rng = np.random.default_rng(5)
    rows = np.zeros((40, 2 + HISTOGRAM_BINS), np.int32)
    rows[:, 0] = rng.integers(1, 100, 40)
    rows[:, 1] = rng.integers(1, 729, 40)
    rows[:, 2:12] = rng.integers(0, 5, (40, 10))     # 729 particles: bins 0..9
    rows[3, 2:] = 0                                   # a step without clusters
    ev = ClusterEvents(729)
    assert ev.bins == 10
    ev.extend(range(100, 140), rows)
    doc = ev.to_dict()
    assert doc["step"] == list(range(100, 140))
    assert doc["cluster_count"] == rows[:, 0].tolist() and doc["cluster_largest"] == rows[:, 1].tolist()
    assert doc["cluster_size_histogram_log2"] == [histogram_list(r[2:]) for r in rows]
    assert doc["cluster_size_histogram_log2"][3] == []
    assert ClusterEvents.from_dict(729, json.loads(json.dumps(doc))).to_dict() == doc
    ev.keep_before(120)
    assert ev.to_dict()["step"] == list(range(100, 120)) and len(ev) == 20
    bad = rows[:1].copy()
    bad[0, 2 + 10] = 1                                # a cluster of >= 1024 in a world of 729
    try:
        ev.extend([200], bad)
    except ValueError:
        pass
    else:
        raise AssertionError("a histogram bin beyond the capacity was dropped silently")
