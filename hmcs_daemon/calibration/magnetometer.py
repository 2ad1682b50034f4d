"""Magnetometer hard- and soft-iron correction by least-squares ellipsoid fit.

Model: ``m_c = A_inv @ (m_u - b)`` with hard-iron offset ``b`` (3,) microtesla and symmetric soft-iron
matrix ``A_inv`` (3, 3), scaled so that ``|m_c|`` equals the field norm ``F``.

The fit is the ellipsoid-specific least-squares method of Q. Li and J. G. Griffiths, "Least squares
ellipsoid specific fitting", Proc. Geometric Modeling and Processing, 2004 (the method behind Magneto):
the quadric ``x^T M x + 2 n^T x + d = 0`` is fitted to the samples under the constraint that makes it an
ellipsoid (k = 4), then ``b = -M^-1 n`` and ``A_inv = F / sqrt(n^T M^-1 n - d) * sqrtm(M)``.
The samples are centred and scaled before the fit for numerical conditioning.

Quality report (:class:`MagFit`): the RMS of ``(|m_c| - F) / F``, the coverage of the sphere of field
directions (fraction of the 72 cells of an equal-area partition that hold a sample), the axis ratio of the
fitted ellipsoid and the flatness of the raw data. :func:`fit_magnetometer` refuses with
:class:`~hmcs_daemon.errors.CalibrationError` when the data cannot support a fit: too few samples, samples
lying near a plane (the node was turned about one axis only), directions covering too little of the
sphere, a quadric that is not an ellipsoid, or an implausible soft-iron matrix.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from hmcs_daemon.errors import CalibrationError

log = logging.getLogger(__name__)

#: equal-area partition of the sphere: bands of equal height in z (equal area, Archimedes) x sectors
Z_BANDS = 6
SECTORS = 12


@dataclass(frozen=True, slots=True)
class MagFit:
    """A magnetometer calibration and its quality.

    :param hard_iron: ``b`` (3,) uT. :param soft_iron: ``A_inv`` (3, 3). :param field_norm: ``F`` uT.
    :param rms_residual: RMS of ``(|m_c| - F) / F`` over the samples (dimensionless; 0.01 = 1 %).
    :param max_residual: largest ``||m_c| - F| / F``.
    :param coverage: fraction (0..1) of direction cells holding at least one corrected sample.
    :param axis_ratio: longest / shortest semi-axis of the fitted ellipsoid (1 = sphere).
    :param flatness: sqrt(smallest / largest eigenvalue) of the raw samples' covariance (0 = planar).
    :param n_samples: samples used.
    """

    hard_iron: np.ndarray
    soft_iron: np.ndarray
    field_norm: float
    rms_residual: float
    max_residual: float
    coverage: float
    axis_ratio: float
    flatness: float
    n_samples: int

    def apply(self, mag) -> np.ndarray:
        """Corrected field, (..., 3) uT."""
        return (np.asarray(mag, dtype=float) - self.hard_iron) @ self.soft_iron.T

    def report(self) -> str:
        """A few human-readable lines."""
        return "\n".join((
            f"hard iron    {np.array2string(self.hard_iron, precision=3)} uT",
            f"soft iron    {np.array2string(self.soft_iron, precision=4).replace(chr(10), chr(10) + ' ' * 13)}",
            f"field norm   {self.field_norm:.3f} uT",
            f"residual     {100 * self.rms_residual:.2f} % RMS, {100 * self.max_residual:.2f} % max of |m|",
            f"coverage     {100 * self.coverage:.0f} % of the sphere of directions",
            f"axis ratio   {self.axis_ratio:.3f} (ellipsoid longest/shortest semi-axis)",
            f"flatness     {self.flatness:.3f} (0 = samples in one plane)",
            f"samples      {self.n_samples}",
        ))


def sphere_coverage(directions) -> float:
    """Fraction of the ``Z_BANDS x SECTORS`` equal-area cells of the unit sphere hit by ``directions`` (N, 3)."""
    d = np.asarray(directions, dtype=float).reshape(-1, 3)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    band = np.clip(((d[:, 2] + 1.0) * 0.5 * Z_BANDS).astype(int), 0, Z_BANDS - 1)
    sector = np.clip(((np.arctan2(d[:, 1], d[:, 0]) + np.pi) / (2 * np.pi) * SECTORS).astype(int), 0, SECTORS - 1)
    return len(set(zip(band.tolist(), sector.tolist()))) / (Z_BANDS * SECTORS)


def _sqrtm_spd(M: np.ndarray) -> np.ndarray:
    w, V = np.linalg.eigh(M)
    return (V * np.sqrt(w)) @ V.T


def fit_ellipsoid(points, field_norm: float | None = None) -> tuple[np.ndarray, np.ndarray, float]:
    """Li & Griffiths ellipsoid fit: ``(b, A_inv, F)`` with ``|A_inv @ (p - b)| ~= F``.

    :param points: (N >= 9, 3) samples. :param field_norm: target norm; ``None`` means the ellipsoid's
        mean radius (cube root of the product of its semi-axes), so the correction keeps the volume.
    :raises CalibrationError: the best quadric is not an ellipsoid.
    """
    p = np.asarray(points, dtype=float).reshape(-1, 3)
    if len(p) < 9:
        raise CalibrationError(f"ellipsoid fit needs at least 9 points, got {len(p)}")
    mu = p.mean(axis=0)
    scale = float(np.sqrt(np.mean(np.sum((p - mu) ** 2, axis=1))))
    if not scale > 0:
        raise CalibrationError("ellipsoid fit: all samples are equal")
    x, y, z = ((p - mu) / scale).T
    D = np.stack((x * x, y * y, z * z, 2 * y * z, 2 * x * z, 2 * x * y, 2 * x, 2 * y, 2 * z, np.ones_like(x)))
    S = D @ D.T
    S11, S12, S21, S22 = S[:6, :6], S[:6, 6:], S[6:, :6], S[6:, 6:]
    k = 4.0
    C = np.zeros((6, 6))
    C[:3, :3] = k / 2 - 1
    np.fill_diagonal(C[:3, :3], -1.0)
    C[3:, 3:] = -k * np.eye(3)
    try:
        S22_inv_S21 = np.linalg.solve(S22, S21)
        E = np.linalg.solve(C, S11 - S12 @ S22_inv_S21)
    except np.linalg.LinAlgError as err:
        raise CalibrationError("ellipsoid fit: the samples do not determine a quadric") from err
    evals, evecs = np.linalg.eig(E)
    v1 = np.real(evecs[:, int(np.argmax(np.real(evals)))])
    if v1[0] < 0:
        v1 = -v1
    v2 = -S22_inv_S21 @ v1
    M = np.array([[v1[0], v1[5], v1[4]], [v1[5], v1[1], v1[3]], [v1[4], v1[3], v1[2]]])
    n = v2[:3]
    d = v2[3]
    w = np.linalg.eigvalsh(M)
    if not np.all(w > 0):
        raise CalibrationError("ellipsoid fit: the best quadric is not an ellipsoid (data too flat or too noisy)")
    Minv_n = np.linalg.solve(M, n)
    g = float(n @ Minv_n - d)
    if not g > 0:
        raise CalibrationError("ellipsoid fit: degenerate quadric (imaginary ellipsoid)")
    b_n = -Minv_n
    # unit-norm correction in normalised coordinates: |A_n (x - b_n)| = 1
    A_n = _sqrtm_spd(M) / np.sqrt(g)
    if field_norm is None:
        # semi-axes of the ellipsoid in original units are scale / eig(A_n); their geometric mean
        field_norm = float(scale / np.prod(np.linalg.eigvalsh(A_n)) ** (1.0 / 3.0))
    if not field_norm > 0:
        raise ValueError(f"field_norm must be positive, got {field_norm!r}")
    return mu + scale * b_n, field_norm * A_n / scale, float(field_norm)


def fit_magnetometer(mag, *, field_norm: float | None = None, min_samples: int = 150, min_coverage: float = 0.4,
                     min_flatness: float = 0.15, max_axis_ratio: float = 2.0) -> MagFit:
    """Hard- and soft-iron calibration from a recording of the node turned through many orientations.

    :param mag: (N, 3) uT; rows with NaN (no reading) are dropped.
    :param field_norm: the local field magnitude in uT (e.g. from a geomagnetic model); ``None`` keeps the
        sensor's own mean radius.
    :param min_samples: fewest usable samples (jremington collects 300 while rotating slowly in 3D).
    :param min_coverage: fewest fraction of direction cells that must hold a sample.
    :param min_flatness: the raw samples must not lie closer to a plane than this (see :class:`MagFit`).
    :param max_axis_ratio: largest accepted ellipsoid axis ratio (strong soft iron or a failed fit).
    :raises CalibrationError: with the reason the data cannot support a fit.
    """
    m = np.asarray(mag, dtype=float)
    if m.ndim != 2 or m.shape[1] != 3:
        raise ValueError(f"mag must be (N, 3), got {m.shape}")
    m = m[np.isfinite(m).all(axis=1)]
    if len(m) < min_samples:
        raise CalibrationError(
            f"magnetometer: {len(m)} usable samples, need at least {min_samples}; "
            "record longer while turning the node slowly through all orientations")
    cov_w = np.linalg.eigvalsh(np.cov(m.T))
    flatness = float(np.sqrt(max(cov_w[0], 0.0) / cov_w[-1])) if cov_w[-1] > 0 else 0.0
    if flatness < min_flatness:
        raise CalibrationError(
            f"magnetometer: the samples lie close to a plane (flatness {flatness:.3f} < {min_flatness}): "
            "the node was turned about one axis only; turn it through many orientations "
            "(figure-eights, every face up in turn)")
    b, A_inv, F = fit_ellipsoid(m, field_norm)
    mc = (m - b) @ A_inv.T
    rel = np.linalg.norm(mc, axis=1) / F - 1.0
    semi = 1.0 / np.linalg.eigvalsh(A_inv)
    fit = MagFit(hard_iron=b, soft_iron=A_inv, field_norm=F, rms_residual=float(np.sqrt(np.mean(rel**2))),
                 max_residual=float(np.max(np.abs(rel))), coverage=sphere_coverage(mc),
                 axis_ratio=float(semi.max() / semi.min()), flatness=flatness, n_samples=int(len(m)))
    if fit.coverage < min_coverage:
        raise CalibrationError(
            f"magnetometer: the field directions cover {100 * fit.coverage:.0f} % of the sphere, need "
            f"{100 * min_coverage:.0f} %; turn the node through more orientations")
    if fit.axis_ratio > max_axis_ratio:
        raise CalibrationError(
            f"magnetometer: fitted ellipsoid axis ratio {fit.axis_ratio:.2f} > {max_axis_ratio}; "
            "strong soft iron nearby or a bad recording (magnets, steel, overflow)")
    log.info("magnetometer fit: rms %.2f %%, coverage %.0f %%", 100 * fit.rms_residual, 100 * fit.coverage)
    return fit
