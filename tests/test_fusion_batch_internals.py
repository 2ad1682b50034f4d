"""``update_batch(..., internals=True)``: per-sample internal values as arrays, for every filter.

Each row must be exactly what ``internals`` gives after that sample of a per-sample run (same names,
same bits; a None there is a row of NaN here), on both AHF backends, and a run split in two must give
the rows of the run in one piece.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from hmcs_daemon.fusion import accel, ahf
from hmcs_daemon.fusion import quaternion as quat
from hmcs_daemon.fusion.base import available, create

RATE = 100.0
G = np.array([0.0, 0.0, 9.80665])
B = np.array([0.0, 24.0, -41.0])

CASES = [(name, {}) for name in available() if name != "ahf"]
CASES += [("ahf", {"backend": "python"})]
if accel.available():
    CASES += [("ahf", {"backend": "c"})]
CASES += [("ahf", {"backend": "python", "bias_mode": "paper", "decouple_heading": False, "acc_tau": 0.0,
                   "reject": False, "lambda_errors": "estimate"})]
IDS = [f"{n}-{p.get('backend', '')}{'-paper' if 'bias_mode' in p else ''}" for n, p in CASES]


def rough_motion(n: int, seed: int = 3):
    """Readings (N, 3) of a turning body with the events that raise flags: a 6-axis stretch, a
    magnetic disturbance, an acceleration burst, a saturated gyroscope sample, NaN readings, bad dts,
    a rest at the start."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / RATE
    move = (t > 2.5).astype(float)
    rates = move[:, None] * np.stack((np.sin(1.1 * t), 0.6 * np.cos(0.5 * t), 0.8 * np.sin(0.3 * t)), axis=1)
    q = np.empty((n, 4))
    q[0] = quat.from_euler(0.2, -0.1, 1.0)
    for i in range(1, n):
        q[i] = quat.normalize(quat.multiply(q[i - 1], quat.from_rotation_vector(rates[i] / RATE)))
    acc = quat.rotate_inverse(q, G) + rng.normal(0.0, 0.05, (n, 3))
    mag = quat.rotate_inverse(q, B) + rng.normal(0.0, 0.3, (n, 3))
    gyr = rates + np.radians([0.4, -0.2, 0.3]) + rng.normal(0.0, 0.003, (n, 3))
    k = n // 10
    mag[2 * k:3 * k] = np.nan  # 6-axis stretch
    mag[4 * k:5 * k] += 30.0  # magnet nearby
    acc[6 * k:6 * k + 20] *= 1.6  # acceleration burst
    gyr[7 * k] = 40.0  # saturated (AHF) 
    gyr[7 * k + 5] = np.nan
    acc[7 * k + 1] = np.nan
    dt = np.full(n, 1.0 / RATE) + rng.normal(0.0, 1e-5, n)
    dt[8 * k] = -0.01
    dt[8 * k + 1] = 2.0
    dt[8 * k + 2] = np.nan
    return gyr, acc, mag, dt


def per_sample(f, gyr, acc, mag, dt):
    qs, rows = [], []
    for i in range(len(gyr)):
        m = None if np.isnan(mag[i]).any() else mag[i]
        d = None if np.isnan(dt[i]) else float(dt[i])
        qs.append(f.update(gyr[i], acc[i], m, d))
        rows.append(f.internals)
    return np.array(qs), rows


def assert_rows_equal(values: dict, rows: list[dict]):
    assert list(values) == list(rows[0])
    for key, col in values.items():
        assert len(col) == len(rows)
        for i, r in enumerate(rows):
            want = r[key]
            if want is None:
                assert np.all(np.isnan(col[i])), (key, i)
            elif isinstance(want, (bool, np.bool_)):
                assert col.dtype == bool and bool(col[i]) is bool(want), (key, i)
            else:
                np.testing.assert_array_equal(col[i], want, err_msg=f"{key} at sample {i}")


@pytest.mark.parametrize("name, params", CASES, ids=IDS)
def test_batch_internals_equal_per_sample_internals(name, params):
    gyr, acc, mag, dt = rough_motion(1500)
    q_ref, rows = per_sample(create(name, sample_rate=RATE, **params), gyr, acc, mag, dt)
    q, values = create(name, sample_rate=RATE, **params).update_batch(gyr, acc, mag, dt, internals=True)
    np.testing.assert_array_equal(q, q_ref)
    assert_rows_equal(values, rows)
    # the flags that matter did happen, so the comparison covered them
    for key in ("acc_invalid", "dt_replaced", "gyr_invalid"):
        assert values[key].any(), key
    if name == "ahf" and params.get("reject", True):
        assert values["acc_rejected"].any() and values["mag_rejected"].any() and values["rest"].any()
    # and without internals the quaternions are the same
    q_plain = create(name, sample_rate=RATE, **params).update_batch(gyr, acc, mag, dt)
    np.testing.assert_array_equal(q_plain, q)


@pytest.mark.parametrize("name, params", CASES, ids=IDS)
def test_split_batch_internals_equal_one_run(name, params):
    gyr, acc, mag, dt = rough_motion(1200, seed=5)
    q1, v1 = create(name, sample_rate=RATE, **params).update_batch(gyr, acc, mag, dt, internals=True)
    f = create(name, sample_rate=RATE, **params)
    qa, va = f.update_batch(gyr[:437], acc[:437], mag[:437], dt[:437], internals=True)
    qb, vb = f.update_batch(gyr[437:], acc[437:], mag[437:], dt[437:], internals=True)
    np.testing.assert_array_equal(np.concatenate((qa, qb)), q1)
    assert list(va) == list(v1) == list(vb)
    for key in v1:
        np.testing.assert_array_equal(np.concatenate((va[key], vb[key])), v1[key], err_msg=key)


def test_ahf_blocks_and_backends_agree(monkeypatch):
    """States are copied out in blocks: a block size that does not divide N changes nothing, and the
    compiled and the Python batch give the same internals bit for bit."""
    gyr, acc, mag, dt = rough_motion(700, seed=8)
    _, whole = create("ahf", backend="python").update_batch(gyr, acc, mag, dt, internals=True)
    monkeypatch.setattr(ahf, "_STATE_BLOCK", 97)
    backends = ["python", "c"] if accel.available() else ["python"]
    for backend in backends:
        _, blocks = create("ahf", backend=backend).update_batch(gyr, acc, mag, 0.01, internals=True)
        _, ref = create("ahf", backend="python").update_batch(gyr, acc, mag, 0.01, internals=True)
        for key in ref:
            np.testing.assert_array_equal(blocks[key], ref[key], err_msg=f"{backend} {key}")
    assert set(whole) == set(ref)


@pytest.mark.parametrize("name", available())
def test_empty_batch_has_every_name(name):
    f = create(name, sample_rate=RATE)
    q, values = f.update_batch(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3)), internals=True)
    assert q.shape == (0, 4)
    assert set(values) == set(f.internals)
    assert all(len(v) == 0 for v in values.values())


def test_ahf_property_reads_the_same_state_fields():
    """The property and the batch read the state through STATE_FIELDS: a state written by name is
    seen under that name by both."""
    f = create("ahf", backend="python")
    st = f.state
    st["lambda"], st["mag_ref_norm"], st["mag_ref_up"], st["flags"] = 0.37, 50.0, -math.sin(math.radians(60)), 16 | 512
    f.state = st
    it = f.internals
    assert it["lambda"] == 0.37 and it["acc_rejected"] and it["rest"] and not it["mag_rejected"]
    assert it["mag_ref_dip"] == pytest.approx(60.0)
    np.testing.assert_allclose(it["mag_ref"], [0.0, 25.0, -50.0 * math.sin(math.radians(60))])
    v = ahf.internals_of(f._s[None, :])
    assert v["lambda"][0] == 0.37 and v["mag_ref_dip"][0] == it["mag_ref_dip"]


@pytest.mark.parametrize("name,params", CASES, ids=IDS)
def test_snapshots_read_as_the_internals_and_a_table_of_them_as_the_batch(name, params):
    """``internals_snapshot()`` after each sample reads as ``internals`` did then; the AHF's is a
    copy of its state (built when read), and ``internals_table`` of many gives the batch's arrays."""
    from hmcs_daemon.fusion.snapshot import StateInternals, internals_table

    gyr, acc, mag, dt = rough_motion(700)
    f = create(name, sample_rate=RATE, **params)
    snaps, wants = [], []
    for i in range(len(gyr)):
        m = None if np.isnan(mag[i]).any() else mag[i]
        f.update(gyr[i], acc[i], m, None if np.isnan(dt[i]) else float(dt[i]))
        snaps.append(f.internals_snapshot())
        wants.append(f.internals)
    for got, want in zip(snaps[::37], wants[::37]):
        assert list(got) == list(want)
        for key, v in want.items():
            if v is None:
                assert got[key] is None, key
            else:
                np.testing.assert_array_equal(got[key], v, err_msg=key)
    table = internals_table(snaps)
    if name != "ahf":
        assert table is None  # a plain dict per sample: read one by one
        return
    assert isinstance(snaps[0], StateInternals)
    _, batch = create(name, sample_rate=RATE, **params).update_batch(gyr, acc, mag, dt, internals=True)
    assert set(table) == set(batch)
    for key in batch:
        np.testing.assert_array_equal(table[key], batch[key], err_msg=key)


def test_ahf_snapshot_pickles_and_reads_the_same():
    import pickle

    f = create("ahf")
    gyr, acc, mag, dt = rough_motion(300)
    for i in range(300):
        f.update(gyr[i], acc[i], None if np.isnan(mag[i]).any() else mag[i], 0.01)
    snap = f.internals_snapshot()
    back = pickle.loads(pickle.dumps(snap))
    assert type(back) is type(snap) and list(back) == list(snap)
    for key, v in snap.items():
        if v is None:
            assert back[key] is None
        else:
            np.testing.assert_array_equal(back[key], v, err_msg=key)
