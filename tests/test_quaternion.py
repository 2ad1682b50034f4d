import numpy as np
import pytest

from hmcs_daemon.fusion import quaternion as Q

rng = np.random.default_rng(1)
QS = Q.normalize(rng.normal(size=(50, 4)))
VS = rng.normal(size=(50, 3))


def test_rotate_is_hamilton_sandwich():
    vq = np.concatenate((np.zeros((50, 1)), VS), axis=1)
    sandwich = Q.multiply(Q.multiply(QS, vq), Q.conjugate(QS))
    np.testing.assert_allclose(sandwich[:, 0], 0.0, atol=1e-12)
    np.testing.assert_allclose(sandwich[:, 1:], Q.rotate(QS, VS), atol=1e-12)


def test_known_rotation_about_up_turns_east_to_north():
    q = Q.from_axis_angle([0, 0, 1], np.pi / 2)
    np.testing.assert_allclose(Q.rotate(q, [1.0, 0, 0]), [0, 1.0, 0], atol=1e-12)
    np.testing.assert_allclose(Q.to_euler_deg(q), [0, 0, 90], atol=1e-9)


def test_matrix_euler_rotvec_round_trips():
    np.testing.assert_allclose(Q.rotate(QS, VS), (Q.to_matrix(QS) @ VS[..., None])[..., 0], atol=1e-12)
    np.testing.assert_allclose(Q.from_matrix(Q.to_matrix(QS)), Q.canonical(QS), atol=1e-12)
    np.testing.assert_allclose(Q.canonical(Q.from_euler(*Q.to_euler(QS).T)), Q.canonical(QS), atol=1e-12)
    np.testing.assert_allclose(Q.canonical(Q.from_rotation_vector(Q.to_rotation_vector(QS))),
                               Q.canonical(QS), atol=1e-12)


def test_rotate_inverse_undoes_rotate():
    np.testing.assert_allclose(Q.rotate_inverse(QS, Q.rotate(QS, VS)), VS, atol=1e-12)


@pytest.mark.parametrize("i", range(10))
def test_from_acc_mag_recovers_orientation(i):
    q = QS[i]
    acc = Q.rotate_inverse(q, [0, 0, 9.81])
    mag = Q.rotate_inverse(q, [0, 22.0, -41.0])  # field points North and down (northern hemisphere)
    assert np.degrees(Q.angle_between(Q.from_acc_mag(acc, mag), q)) < 1e-6


def test_from_acc_only_levels_the_body():
    q = QS[3]
    est = Q.from_acc_mag(Q.rotate_inverse(q, [0, 0, 9.81]))
    np.testing.assert_allclose(Q.rotate(est, Q.rotate_inverse(q, [0, 0, 1.0])), [0, 0, 1.0], atol=1e-12)


def test_angle_between_ignores_sign():
    assert Q.angle_between(QS[0], -QS[0]) == pytest.approx(0.0, abs=1e-7)
    q = Q.from_axis_angle([1, 0, 0], 0.3)
    assert Q.angle_between(q, Q.IDENTITY) == pytest.approx(0.3)


def test_euler_rows_equal_the_scalar_angles_of_each_row():
    """The Rerun output takes a chunk's Euler angles at once; they are each row's own values (to the
    bit where numpy's arctan2/arcsin are the C library's, as here; within a few ulp where numpy has
    SIMD versions of them), NaN and out-of-range included."""
    rng = np.random.default_rng(3)
    q = rng.normal(size=(20000, 4))
    q[:50] = [np.cos(np.pi / 4), 0.0, np.sin(np.pi / 4), 0.0]  # pitch at +90: asin's argument clipped
    q[50:100] = [np.cos(np.pi / 4), 0.0, -np.sin(np.pi / 4), 0.0]
    q[100] = np.nan
    q[101] = [1.0, 0.0, 0.0, 0.0]
    scalar = np.array([Q.euler_deg_one(r) for r in q])
    rows = Q.euler_deg_rows(q)
    assert rows.shape == (20000, 3)
    np.testing.assert_array_equal(np.isnan(rows), np.isnan(scalar))
    ok = ~np.isnan(scalar)
    np.testing.assert_array_max_ulp(rows[ok], scalar[ok], maxulp=4)
    finite = ~np.isnan(q).any(axis=1)
    np.testing.assert_allclose(rows[finite], Q.to_euler_deg(q)[finite], atol=1e-9)
