"""The Adaptive Hybrid Filter (AHF) of Lu et al. 2017, with documented extensions.

One step (see ``docs/ahf.md`` for how each equation of the paper is read):

1. gyroscope quaternion rate ``q_dot_w = 0.5 q * [0, w - bias]`` (eqs. 1-4);
2. error function of the normalised accelerometer and magnetometer against the gravity and geomagnetic
   reference vectors predicted in the body frame, ``q^-1 * ref * q``, weighted by ``rho_a``, ``rho_m``
   (eqs. 5-8), its analytic 6x4 Jacobian (eq. 10) and one Gauss-Newton direction
   ``nabla = (J^T J)^-1 J^T eps`` (eqs. 11-12);
3. fused rate ``q_dot_f = q_dot_w - gain * lambda * nabla / |nabla|`` integrated over ``dt``
   (eqs. 19-20), with ``lambda`` falling as the accelerometer and magnetometer errors grow (eqs. 21-23,
   low-pass filtered);
4. gyroscope drift compensation from the convergence direction (eqs. 24-25).

Extensions beyond the paper, each a constructor option: estimate-independent disturbance detection
(field norm and dip against a learned reference, accelerometer norm against g) with rejection flags and
a recovery time; a re-initialisation bound so a long disturbance cannot leave the filter wrong for good;
heading corrected from the magnetometer separately from the inclination (so a magnetic disturbance
cannot tilt roll and pitch); the inclination taken from a low-pass of the accelerometer in the
estimated earth frame, where linear accelerations average out; gyroscope bias estimated at rest and
while moving; a step limit so the normalised Gauss-Newton step never overshoots the measurement
solution.

The per-sample arithmetic lives in :func:`_step`, a scalar reference implementation over a flat state
vector; the optional compiled module ``_ahf_accel`` (see :mod:`hmcs_daemon.fusion.accel`) runs the same
arithmetic on the same layout. Units: rad/s, m/s^2, microtesla, seconds; quaternions ``[w, x, y, z]``
body to ENU earth.
"""

from __future__ import annotations

import math
import struct
from typing import Any

import numpy as np

from hmcs_daemon.fusion import accel
from hmcs_daemon.fusion import common
from hmcs_daemon.fusion.base import OrientationFilter
from hmcs_daemon.fusion.snapshot import StateInternals

# ---- parameter vector layout (shared with _ahf_accel.c; keep in sync) -------------------------------
P_RATE, P_RHO_A, P_RHO_M, P_LAM_MAX, P_LAM_MIN, P_LAM_GAIN, P_LAM_SMOOTH, P_GAIN = range(8)
P_LIMIT_STEP, P_DECOUPLE, P_DAMPING, P_BIAS_MODE, P_ZETA, P_BIAS_GAIN, P_BIAS_MAX = range(8, 15)
P_REST_GYR, P_REST_ACC, P_REST_RATE, P_REST_TIME, P_REST_TAU, P_BIAS_REST_TAU = range(15, 21)
P_REJECT, P_GRAVITY, P_ACC_TOL, P_MAG_NORM_TOL, P_MAG_DIP_TOL, P_RECOVERY, P_REINIT_ANGLE = range(21, 28)
P_MAG_REF_TAU, P_MAG_REF_FIXED, P_MAX_DT, P_GYR_RANGE, P_ACC_RANGE, P_MAG_RANGE = range(28, 34)
P_PREDICT_FIRST, P_LAM_SOURCE, P_ACC_TAU, P_REST_BIAS_RATE, P_GYR_AVERAGE, P_ACC_CONE = range(34, 40)
P_CONTINUOUS, P_RECOVERY_GAIN, P_MAG_TAU, P_BIAS_MOTION_RATE, P_MAG_CONSIST, P_RECOVERY_TAU = range(40, 46)
P_RECOVERY_ANGLE = 46
P_INCL_TAU, P_MAG_TAU_CLEAN = 47, 48
P_GYR_CLIP_RATE, P_RECOVERY_HOLD, P_BIAS_FIRST_REST = 49, 50, 51
P_MAG_INCONS, P_MAG_TIMING, P_MAG_TAU_MAX = 52, 53, 54
P_MAG_NORM_SCALE, P_START_MEAN = 55, 56
P_INCL_STAGE, P_BIAS_CLEAN = 57, 58
P_ACC_CONE_CONT = 59  # the raw reading's agreement cone in continuous mode, rad (derived: see acc_agree_angle)
P_DIP_REST = 60  # continuous mode: eq. 21's reference error counts the dip only once a rest has been seen
P_MAG_NEW_TIME = 61  # continuous mode: persistence time of a field off a rest-confirmed reference, s
P_GYR_G_SENS = 62  # (derived) gyroscope g-sensitivity over the drift a measured bias allows, 1/(m/s^2)
P_BIAS_KALMAN = 63  # continuous mode: the bias at rest as a random-walk Kalman filter (flag)
P_HDG_DRIFT = 64  # continuous mode: the heading's drift rate measured from its innovation's trend (flag)
P_HDG_FLOOR2 = 65  # (derived) the squared drift rate below which the heading cap stops growing, (rad/s)^2
P_HDG_RATE_MAX = 66  # continuous mode: the scale of the heading rates the drift estimate takes in, rad/s
P_CLIP_RECOVERY = 67  # continuous mode: after a clipped gyroscope, the heading as the mean of the fields since (flag)
P_RECOVERY_SPLIT = 68  # continuous mode: the inclination's own recovery level, the field's part by the rate (flag)
P_ACC_MEAN_TIME = 69  # continuous mode: the accelerometer read as its gyro-compensated mean over this time, s
P_RECOVERY_TILT = 70  # continuous mode: the field's recovery thresholds widened by tan(dip) times the accelerometer-made tilt (flag)
P_MAG_WEIGHT_ANGLE = 71  # continuous mode: the Cauchy weight's blend measures the inconsistency against the norm tolerance's angle (flag)
P_HDG_FIELD_TIME = 72  # continuous mode: the heading's lengthened time constant at most its base plus the time of field readings since a rest (flag)
P_CLIP_MIX = 73  # continuous mode (clip_recovery): the heading's step after a clip the two hypotheses' steps mixed (flag)
P_BIAS_MOTION_KALMAN = 74  # continuous mode: the motion bias learning as a second measurement of the rest bias's Kalman filter (flag)
P_REST_GATE = 75  # continuous mode: the rest bias's update weighed by its innovation against the rest's noise, in standard deviations (0 = off)
P_MAG_REF_FOLLOW = 76  # continuous mode: the field reference learned from the readings at the correction's weight (flag)
P_OFS_TAU = 77  # continuous mode (mag_offset_track): the body-fixed field offset's forgetting time, s (0 = off)
P_OFS_PAIR = 78  # (derived) the offset estimate's baseline in samples, less half a sample
P_OFS_NOISE2 = 79  # (derived) twice the magnetometer's noise variance per axis: a pair's difference's, uT^2
P_BIAS_MOTION_MEAN = 80  # continuous mode: before a rest, the motion learning's rate factor from the mean rate over its own time (flag)
P_GAIT_TIME = 81  # continuous mode: while the accelerometer shows a gait, the inclination time constant at least this, s (0 = off)
P_OFS_FRAME2 = 82  # (mag_offset_track, derived) the squared frame error of the field against the gyroscope's rotation, relative (0 = none)
P_HDG_FIELD_SPREAD = 83  # continuous mode: heading_field_time's bound by the share of the field's deviation since a rest that scatters (flag)
P_GAIT_LEVER = 84  # continuous mode (gait_incl_time): the gait's norm deviation less what a rotation on a lever this long makes, m (0 = off)
P_INCL_DRIFT = 85  # (incl_drift, derived) incl_stage_angle over mag_tau_max: the inclination's drift term is its correction's measured mean rate over this rate, rad/s (0 = off)
P_HDG_SCALE = 86  # continuous mode (heading_drift): the gyroscope's scale error the drift stage learns, relative, one sigma (0 = off)
N_PARAMS = 87

# ---- state vector layout -----------------------------------------------------------------------------
S_Q = 0  # 0..3 orientation
S_BIAS = 4  # 4..6 gyroscope bias, rad/s
S_ERR_LP, S_LAMBDA, S_ACC_ERR, S_MAG_ERR, S_REF_NORM, S_REF_UP, S_INIT = range(7, 14)
S_ACC_T, S_MAG_T, S_STUCK_T, S_REST_T = range(14, 18)
S_GYR_LP = 18  # 18..20
S_ACC_LP = 21  # 21..23
S_FLAGS, S_LP_INIT = 24, 25
S_AE = 26  # 26..28 accelerometer low-pass in the estimated earth frame, m/s^2
S_AE_INIT = 29
S_REST_SEEN = 30  # 1 once a rest has set the bias: rest then needs the bias-corrected rate small
S_AE2 = 31  # 31..33 second stage of the earth-frame accelerometer low-pass, m/s^2
S_GPREV = 34  # 34..36 previous valid gyroscope sample, rad/s
S_GPREV_INIT = 37
# continuous mode (continuous=True): per-sensor lambda, smooth weights, recovery boost, field consistency
S_ERR_LP_A, S_LAMBDA_A, S_BOOST, S_MAG_DIST, S_ACC_W, S_MAG_W, S_REST_W = range(38, 45)
S_MAG_E = 45  # 45..47 low-pass of the measured field direction in the estimated earth frame
S_MAG_E_INIT = 48
S_CLIP = 49  # 49..51 per gyroscope axis: evidence of a reading held at a clipped value (continuous)
S_GYR_MAX = 52  # largest gyroscope component magnitude seen, rad/s (continuous)
S_MAG_INCONS = 53  # low-pass of the field's normalised inconsistency with the rotation
S_RATE2_LP = 54  # low-pass of the squared bias-corrected rate, rad^2/s^2
S_START_T = 55  # time the earth-frame accelerometer low-pass has averaged since its first reading, s
S_START_W = 56  # start-up: the weight (s) of the samples the dip reference was averaged over
S_START_E = 57  # start-up: the largest disagreement of the estimate with the mean vertical (0..1)
S_STAGE2_LP = 58  # low-pass of the squared angle between the earth-frame low-pass's two stages, rad^2
S_INCL_RATE2_LP = 59  # low-pass of the squared bias-corrected rate alike, rad^2/s^2
S_LIN2_LP = 60  # low-pass of the squared deviation of the accelerometer norm from g, (m/s^2)^2
S_BIAS_REST_T = 61  # the rest bias's information: the time of resting gyroscope it is worth, s
S_HDG_LP = 62  # the heading innovation low-passed over mag_tau, in the estimate's frame, rad
S_HDG_RATE = 63  # the heading's drift rate measured from that low-pass's trend, rad/s
S_HDG_RATE_VAR = 64  # the spread (mean square about it) of the rates it is the mean of, (rad/s)^2
S_CLIP_U = 65  # the clip's share of the recovery level: how far the orientation is still unknown from a clip (0..1)
S_CLIP_T = 66  # the field readings since the clip that measure the heading, s
S_CLIP_H = 67  # S_CLIP_U times the accelerometer's agreement with the predicted vertical (0..1)
S_BOOST_INCL = 68  # (recovery_split) the inclination's recovery level, 0..1
S_ACC_MEAN = 69  # 69..71 (acc_mean_time) the accelerometer's gyro-compensated mean in the body frame, m/s^2
S_ACC_ROT = 72  # (recovery_tilt) the inclination correction's rotation about north, leaky sum over recovery_tau, rad
S_ACC_ROT_SLOW = 73  # (recovery_tilt) the same over mag_tau_max: the gyroscope's steady drift about north, rad
S_HDG_FIELD_T = 74  # (heading_field_time) the time of field readings since a rest, weighted by the field's weight, s
S_REST_NOISE = 75  # (rest_gate_sigma) the resting gyroscope's mean squared deviation from its low-pass, three axes summed, (rad/s)^2
# (mag_offset_track) the body-fixed field offset's estimate from pairs of readings mag_offset_baseline apart
S_OFS_M = 76  # 76..78 the raw field reading at the pair's start, body frame, uT (0: no pair yet)
S_OFS_Q = 79  # 79..81 the gyroscope's rotation since then, vector part (sign taken so its scalar part is >= 0)
S_OFS_N = 82  # samples since the pair's start
S_OFS_I = 83  # 83..88 the estimate's information, sum of H^T H forgotten over mag_offset_tau: xx, xy, xz, yy, yz, zz
S_OFS_O = 89  # 89..91 the offset estimate, body frame, uT
S_GYR_MEAN = 92  # 92..94 (bias_motion_mean) the bias-corrected rate's mean over 1 / bias_motion_gain until a rest, body frame, rad/s
S_GYR_MEAN_T = 95  # (bias_motion_mean) the time that mean has averaged since the start, s
S_OFS_MREF = 96  # 96..98 (mag_offset_track) the raw field reading the reference was learned from, body frame, uT (0: none yet)
S_OFS_MD = 100  # 100..102 (mag_offset_track) the rate of change the rotation gives the pair's start reading, w x m, body frame, uT/s
S_OFS_LLR = 99  # (mag_offset_track) evidence that the offset was there when the reference was learned (log-likelihood ratio, -36..36)
# (heading_field_spread) the field's norm since the last rest: the time away from rest, the mean of
# its relative deviation from the reference, the mean square about that mean
S_SPREAD_T = 103  # the time away from rest since the last rest, s
S_SPREAD_MEAN = 104  # the mean of |m| / ref - 1 over that time
S_SPREAD_VAR = 105  # the mean square of |m| / ref - 1 about that mean over that time
S_GAIT_W4 = 106  # (gait_lever) low-pass of the gyroscope's |w|^4 over recovery_time, (rad/s)^4
# (incl_drift) the inclination correction's rotation about the estimated earth frame's east and
# north, leaky sums over mag_tau_max, and the time those sums hold (a leaky sum of dt alike)
S_INCL_DRIFT = 107  # 107..108 east, north, rad
S_INCL_DRIFT_T = 109  # s
# (heading_scale) the rate about Up low-passed over mag_tau as the heading innovation is, and the moments
# over mag_tau_max (the drift's window and weight) of it, of its rate of change and of the drift rate's
# residual against both
S_HS_WLP = 110  # the bias-corrected rate about earth Up, low-passed over mag_tau, rad/s
S_HS_MEAN = 111  # 111..112 the means of that low-pass (rad/s) and of its rate of change (rad/s^2)
S_HS_VAR = 113  # 113..115 their variances and covariance about the means: (w, w), (w, dw), (dw, dw)
S_HS_COV = 116  # 116..117 the drift rate's residual's covariance with each, rad^2/s^2 and rad^2/s^3
_S_HS_END = S_HS_COV + 2  # (the end of heading_scale's moments, for reading them as one slice)
N_STATE = 118

#: names of the state fields, in layout order, with their lengths
STATE_FIELDS: tuple[tuple[str, int], ...] = (
    ("q", 4), ("bias", 3), ("error_lp", 1), ("lambda", 1), ("acc_error", 1), ("mag_error", 1),
    ("mag_ref_norm", 1), ("mag_ref_up", 1), ("initialized", 1), ("acc_reject_time", 1),
    ("mag_reject_time", 1), ("stuck_time", 1), ("rest_time", 1), ("gyr_lp", 3), ("acc_lp", 3),
    ("flags", 1), ("lp_initialized", 1), ("acc_earth_lp", 3), ("acc_earth_lp_initialized", 1),
    ("rest_seen", 1), ("acc_earth_lp2", 3), ("gyr_prev", 3), ("gyr_prev_valid", 1),
    ("error_lp_acc", 1), ("lambda_acc", 1), ("recovery", 1), ("mag_disturbed", 1), ("acc_weight", 1),
    ("mag_weight", 1), ("rest_weight", 1), ("mag_earth_lp", 3), ("mag_earth_lp_initialized", 1),
    ("gyr_clip", 3), ("gyr_max", 1), ("mag_inconsistency", 1), ("rate_sq_lp", 1),
    ("start_time", 1), ("start_weight", 1), ("start_error", 1),
    ("stage_sq_lp", 1), ("incl_rate_sq_lp", 1), ("acc_lin_sq_lp", 1),
    ("bias_rest_time", 1), ("heading_innovation_lp", 1), ("heading_drift", 1), ("heading_drift_spread", 1),
    ("clip_uncertainty", 1), ("clip_field_time", 1), ("clip_heading_weight", 1),
    ("recovery_level_incl", 1), ("acc_mean", 3), ("acc_tilt_north", 1), ("acc_tilt_north_slow", 1),
    ("heading_field_time", 1),
    ("rest_gyr_noise", 1),
    ("mag_offset_pair_reading", 3), ("mag_offset_pair_q", 3), ("mag_offset_pair_samples", 1),
    ("mag_offset_information", 6), ("mag_offset", 3),
    ("gyr_motion_mean", 3), ("gyr_motion_mean_time", 1),
    ("mag_offset_reference_reading", 3), ("mag_offset_at_reference", 1), ("mag_offset_pair_rate", 3),
    ("field_motion_time", 1), ("field_norm_mean", 1), ("field_norm_var", 1),
    ("gait_rate_quartic_lp", 1),
    ("incl_drift_sum", 2), ("incl_drift_time", 1),
    ("scale_rate_up_lp", 1), ("scale_means", 2), ("scale_moments", 3), ("scale_residual_moments", 2),
)

# ---- flag bits (internals["flags"]) ------------------------------------------------------------------
ACC_INVALID = 1  #: accelerometer zero, NaN/inf or saturated: skipped this step
MAG_INVALID = 2  #: magnetometer given but zero, NaN/inf or saturated: skipped this step
MAG_MISSING = 4  #: no magnetometer this step (6-axis update)
GYR_INVALID = 8  #: gyroscope NaN/inf or saturated: no integration this step
ACC_REJECTED = 16  #: accelerometer norm far from g: reading not used directly (still enters the low-pass)
MAG_REJECTED = 32  #: field norm or dip far from the reference: not used for correction
ACC_RECOVERY = 64  #: accelerometer disturbed longer than recovery_time: used anyway
MAG_RECOVERY = 128  #: field disturbed longer than recovery_time: new field accepted
DT_REPLACED = 256  #: dt invalid (nominal step used) or clamped to max_dt
REST = 512  #: rest detected (bias learned from the gyroscope low-pass)
REINIT = 1024  #: orientation (re)initialised from accelerometer and magnetometer this step
MAG_REF_SET = 2048  #: geomagnetic reference (re)learned from this sample
#: continuous mode: a gyroscope component at its full scale (``gyr_range``, or seen from the data: held at
#: the largest magnitude seen, ``gyr_clip_rate``); the clipped reading is integrated (the best rate
#: known, short of the true one) and the recovery phase starts at its full level
GYR_SATURATED = 4096
#: continuous mode: an accelerometer component at its full scale; the reading's norm is then far from g,
#: so it is left out of the correction by the norm weight and enters only the earth-frame low-pass
ACC_SATURATED = 8192

#: the paper's filter as read in docs/ahf.md: every extension off (the literal gain and eq. 20 step,
#: the joint 6-row Gauss-Newton step at the previous estimate, raw readings, eqs. 22-23 against the
#: estimate, eq. 21's 0.9 low-pass and no clip, eqs. 24-25 drift compensation, no rejection or
#: recovery); the geomagnetic reference is still learned, since the paper does not say what it is
PAPER_PARAMETERS: dict[str, Any] = dict(
    continuous=False, gain=1.0, limit_step=False, decouple_heading=False, correct_predicted=False,
    acc_tau=0.0, acc_raw_angle=0.0, bias_mode="paper", reject=False, lambda_errors="estimate",
    lambda_min=0.0, lambda_smoothing=0.9, reinit_angle=180.0, recovery_time=1e9,
)

#: the free parameters a tuner may move (name -> candidate values, the default included); every other
#: default comes from a sensor specification, a peer's published default or the paper
FREE_PARAMETERS: dict[str, tuple[float, ...]] = {
    "acc_tau": (1.5, 2.0, 3.0),
    "mag_tau": (5.0, 9.0, 15.0),
    "mag_tau_clean": (3.0, 5.0, 9.0),
    "bias_motion_gain": (0.02, 0.07, 0.2),
    "bias_motion_rate": (0.25, 0.5, 1.0),
    "recovery_gain": (5.0, 10.0, 20.0),
    "recovery_tau": (1.5, 3.0, 5.0),
    "incl_tau": (0.25, 0.5, 1.0),
    "mag_tau_max": (18.0, 36.0, 72.0),
    "mag_norm_scale": (0.06, 0.12, 0.24),
    "incl_stage_angle": (0.5, 1.0, 2.0),
}

# The plain-Python step (the reference) is written for the interpreter's cost without changing an
# operation: each product or quotient used twice is computed once into a local, a state or parameter
# entry read more than once is read once, and min() and max() of floats are written out as the
# conditional expression the builtin evaluates (it returns its first argument unless the second
# compares below, or above, it; so the same result for NaN and signed zeros): ``min(u, v)`` is
# ``v if v < u else u`` and ``max(u, v)`` is ``v if v > u else u`` (a builtin call costs about ten
# comparisons); a smoothstep whose argument is not above its lower end is 0 without the call
# (``_smooth(v, lo, hi) if v > lo else 0.0``, NaN included). Only exact identities are used beyond
# that: ``a + b == b + a``, ``a * b == b * a``, ``a - b == a + (-b)`` and ``(-a) * b == -(a * b)``;
# never a reassociation or a fused operation. Also: a helper that runs every sample and is handed
# tuples built for the call (``_rotate``, ``_angle``) is written out at that call, under a comment
# naming it; float constants as factors (``2.0 * u``: an int factor takes the generic multiply, the
# product is the same); comparisons one at a time (a chained one gets no float compare); and work
# whose result is known exactly is skipped (a product that is 0 once a factor in [0, 1] is; a stage
# whose weight or fraction is 0), each skip commented with why the result is the same; so is a
# smoothstep above its upper end, itself not below the lower (``1.0 if v > hi else _smooth(v, lo,
# hi)``: 1), and a value is computed only on the paths that read it. A helper handed values its
# caller holds as components takes them as components, not as a tuple built for the call.

_BIAS_MODES = {"off": 0.0, "paper": 1.0, "adaptive": 2.0}
#: samples per block of states copied out by ``update_batch(..., internals=True)`` (2.4 MB)
_STATE_BLOCK = 8192
_LAMBDA_SOURCES = {"estimate": 0.0, "reference": 1.0}
_TINY = 1e-12


def _from_acc_mag(ax, ay, az, mag):
    """Orientation (w, x, y, z) from a unit up vector and optionally a field; scalar twin of
    :func:`quaternion.from_acc_mag` (same maths, written out so the compiled twin matches it)."""
    if mag is not None:
        mx, my, mz = mag
        ex = my * az - mz * ay
        ey = mz * ax - mx * az
        ez = mx * ay - my * ax
        n = math.sqrt(ex * ex + ey * ey + ez * ez)
        if n > 1e-9:
            ex /= n
            ey /= n
            ez /= n
            nx = ay * ez - az * ey
            ny = az * ex - ax * ez
            nz = ax * ey - ay * ex
            # rows of R are the earth axes (east, north, up) in body coordinates
            return _from_rows(ex, ey, ez, nx, ny, nz, ax, ay, az)
    s = math.sqrt(ay * ay + ax * ax)  # |up x z|, axis (ay, -ax, 0)
    if s < 1e-12:
        return (1.0, 0.0, 0.0, 0.0) if az > 0 else (0.0, 1.0, 0.0, 0.0)
    half = 0.5 * math.atan2(s, az)
    k = math.sin(half) / s
    return (math.cos(half), ay * k, -ax * k, 0.0)


def _from_rows(m00, m01, m02, m10, m11, m12, m20, m21, m22):
    """Unit quaternion with w >= 0 from a rotation matrix (Shepperd's method)."""
    t = m00 + m11 + m22
    if t > 0:
        s = 2.0 * math.sqrt(1.0 + t)
        w, x, y, z = 0.25 * s, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s
    elif m00 > m11 and m00 > m22:
        s = 2.0 * math.sqrt(1.0 + m00 - m11 - m22)
        w, x, y, z = (m21 - m12) / s, 0.25 * s, (m01 + m10) / s, (m02 + m20) / s
    elif m11 > m22:
        s = 2.0 * math.sqrt(1.0 + m11 - m00 - m22)
        w, x, y, z = (m02 - m20) / s, (m01 + m10) / s, 0.25 * s, (m12 + m21) / s
    else:
        s = 2.0 * math.sqrt(1.0 + m22 - m00 - m11)
        w, x, y, z = (m10 - m01) / s, (m02 + m20) / s, (m12 + m21) / s, 0.25 * s
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    if w < 0:
        w, x, y, z = -w, -x, -y, -z
    return (w, x, y, z)


def predict(q, r):
    """Body-frame prediction ``q^-1 * r * q`` of earth vector ``r`` (homogeneous in ``q``, eqs. 6-7).

    :param q: (w, x, y, z); :param r: earth-frame vector (3,). :returns: (3,) tuple."""
    w, x, y, z = q
    r0, r1, r2 = r
    # each product once (the sums are those of the rotation matrix's rows, in their order)
    ww, xx, yy, zz = w * w, x * x, y * y, z * z
    xy, wz, xz, wy, yz, wx = x * y, w * z, x * z, w * y, y * z, w * x
    return (
        (ww + xx - yy - zz) * r0 + 2.0 * (xy + wz) * r1 + 2.0 * (xz - wy) * r2,
        2.0 * (xy - wz) * r0 + (ww - xx + yy - zz) * r1 + 2.0 * (yz + wx) * r2,
        2.0 * (xz + wy) * r0 + 2.0 * (yz - wx) * r1 + (ww - xx - yy + zz) * r2,
    )


def jacobian(q, r):
    """Analytic Jacobian (3, 4) of :func:`predict` with respect to ``(w, x, y, z)`` (eq. 10 rows)."""
    w, x, y, z = q
    r0, r1, r2 = r
    # each product once; ``-a * b`` is ``-(a * b)`` exactly, and ``-u + v`` is ``v - u``; 2.0 rather
    # than 2 (the same product: the int is converted exactly, but a float times an int is not the
    # interpreter's fast float multiply)
    w0, w1, w2 = w * r0, w * r1, w * r2
    x0, x1, x2 = x * r0, x * r1, x * r2
    y0, y1, y2 = y * r0, y * r1, y * r2
    z0, z1, z2 = z * r0, z * r1, z * r2
    return (
        (2.0 * (w0 + z1 - y2), 2.0 * (x0 + y1 + z2), 2.0 * (x1 - y0 - w2), 2.0 * (w1 - z0 + x2)),
        (2.0 * (w1 - z0 + x2), 2.0 * (y0 - x1 + w2), 2.0 * (x0 + y1 + z2), 2.0 * (-w0 - z1 + y2)),
        (2.0 * (y0 - x1 + w2), 2.0 * (z0 - w1 - x2), 2.0 * (w0 + z1 - y2), 2.0 * (x0 + y1 + z2)),
    )


def _accumulate(q, r, meas, rho, f=None):
    """The terms one reference adds to the normal equations, as a tuple (14,): ``rho^2 J^T J``'s lower
    triangle (00, 10, 11, 20, 21, 22, 30, 31, 32, 33: all the Cholesky solve reads), then
    ``rho^2 J^T (f - meas)`` (4). Written out: this runs every sample. ``f`` is :func:`predict` of
    ``q`` and ``r`` when the caller has it already."""
    f0, f1, f2 = predict(q, r) if f is None else f
    (a0, a1, a2, a3), (b0, b1, b2, b3), (c0, c1, c2, c3) = jacobian(q, r)
    rr = rho * rho
    m0, m1, m2 = meas
    e0, e1, e2 = f0 - m0, f1 - m1, f2 - m2
    return (rr * (a0 * a0 + b0 * b0 + c0 * c0),
            rr * (a1 * a0 + b1 * b0 + c1 * c0),
            rr * (a1 * a1 + b1 * b1 + c1 * c1),
            rr * (a2 * a0 + b2 * b0 + c2 * c0),
            rr * (a2 * a1 + b2 * b1 + c2 * c1),
            rr * (a2 * a2 + b2 * b2 + c2 * c2),
            rr * (a3 * a0 + b3 * b0 + c3 * c0),
            rr * (a3 * a1 + b3 * b1 + c3 * c1),
            rr * (a3 * a2 + b3 * b2 + c3 * c2),
            rr * (a3 * a3 + b3 * b3 + c3 * c3),
            rr * (a0 * e0 + b0 * e1 + c0 * e2),
            rr * (a1 * e0 + b1 * e1 + c1 * e2),
            rr * (a2 * e0 + b2 * e1 + c2 * e2),
            rr * (a3 * e0 + b3 * e1 + c3 * e2))


def _solve4(a00, a10, a11, a20, a21, a22, a30, a31, a32, a33, b0, b1, b2, b3):
    """Solve ``A x = b`` for a symmetric positive definite 4x4 A (given by its lower triangle) by
    Cholesky, written out; None if A is not positive definite."""
    s = a00
    if not s > 0.0:
        return None
    l00 = math.sqrt(s)
    l10 = a10 / l00
    s = a11 - l10 * l10
    if not s > 0.0:
        return None
    l11 = math.sqrt(s)
    l20 = a20 / l00
    l21 = (a21 - l20 * l10) / l11
    s = a22 - l20 * l20 - l21 * l21
    if not s > 0.0:
        return None
    l22 = math.sqrt(s)
    l30 = a30 / l00
    l31 = (a31 - l30 * l10) / l11
    l32 = (a32 - l30 * l20 - l31 * l21) / l22
    s = a33 - l30 * l30 - l31 * l31 - l32 * l32
    if not s > 0.0:
        return None
    l33 = math.sqrt(s)
    y0 = b0 / l00
    y1 = (b1 - l10 * y0) / l11
    y2 = (b2 - l20 * y0 - l21 * y1) / l22
    y3 = (b3 - l30 * y0 - l31 * y1 - l32 * y2) / l33
    x3 = y3 / l33
    x2 = (y2 - l32 * x3) / l22
    x1 = (y1 - l21 * x2 - l31 * x3) / l11
    x0 = (y0 - l10 * x1 - l20 * x2 - l30 * x3) / l00
    return [x0, x1, x2, x3]


def gauss_newton_direction(q, refs, meas, rhos, damping, preds=None):
    """One Gauss-Newton step ``(J^T J + d I)^-1 J^T eps`` (4,) for the stacked error of eq. 8.

    :param q: current quaternion; :param refs: earth reference vectors; :param meas: unit body-frame
        measurements; :param rhos: weights; :param damping: ``d`` relative to ``trace(J^T J) / 4``
        (Levenberg-Marquardt damping: keeps the 6-axis system, whose rank is 3, solvable);
        :param preds: per reference its :func:`predict` at ``q`` if known, else None (or no list).
    :returns: the step (4,) as a list, or None when no sensor contributes.
    """
    # the normal equations summed from 0.0 over the references, in their order
    s00 = s10 = s11 = s20 = s21 = s22 = s30 = s31 = s32 = s33 = u0 = u1 = u2 = u3 = 0.0
    for r, m, rho, f in zip(refs, meas, rhos, preds if preds is not None else [None] * len(refs)):
        t00, t10, t11, t20, t21, t22, t30, t31, t32, t33, v0, v1, v2, v3 = _accumulate(q, r, m, rho, f)
        s00 += t00
        s10 += t10
        s11 += t11
        s20 += t20
        s21 += t21
        s22 += t22
        s30 += t30
        s31 += t31
        s32 += t32
        s33 += t33
        u0 += v0
        u1 += v1
        u2 += v2
        u3 += v3
    tr = s00 + s11 + s22 + s33
    if not tr > 0.0:
        return None
    d = damping * tr * 0.25 + 1e-300
    return _solve4(s00 + d, s10, s11 + d, s20, s21, s22 + d, s30, s31, s32, s33 + d, u0, u1, u2, u3)


def _direction_one(q, r, meas, rho, damping, f=None):
    """:func:`gauss_newton_direction` for one reference ``r`` (the common case: the inclination's rows
    alone), the same operations in the same order written out in one function (:func:`jacobian`'s
    entries, :func:`_accumulate`'s terms, each added to 0.0 as the sum over the references starts);
    ``f`` is :func:`predict` of ``q`` and ``r`` when the caller has it already."""
    f0, f1, f2 = predict(q, r) if f is None else f
    w, x, y, z = q
    if r is _UP and w != 0.0 and x != 0.0 and y != 0.0 and z != 0.0 and w * w + x * x + y * y + z * z < _INF:
        # the Jacobian at Up (0, 0, 1), the same values: with q finite the products by r's zeros are
        # zeros, and each entry's one nonzero component plus or minus zeros is itself, so the entries
        # are exactly 2.0 times +-w, x, y or z ((-a) b is -(a b)); a zero component takes the long way
        tw, tx, ty, tz = 2.0 * w, 2.0 * x, 2.0 * y, 2.0 * z
        a0, a1, a2, a3 = -ty, tz, -tw, tx
        b0, b1, b2, b3 = tx, tw, tz, ty
        c0, c1, c2, c3 = tw, -tx, -ty, tz
    else:
        r0, r1, r2 = r
        w0, w1, w2 = w * r0, w * r1, w * r2
        x0, x1, x2 = x * r0, x * r1, x * r2
        y0, y1, y2 = y * r0, y * r1, y * r2
        z0, z1, z2 = z * r0, z * r1, z * r2
        a0, a1, a2, a3 = 2.0 * (w0 + z1 - y2), 2.0 * (x0 + y1 + z2), 2.0 * (x1 - y0 - w2), 2.0 * (w1 - z0 + x2)
        b0, b1, b2, b3 = 2.0 * (w1 - z0 + x2), 2.0 * (y0 - x1 + w2), 2.0 * (x0 + y1 + z2), 2.0 * (-w0 - z1 + y2)
        c0, c1, c2, c3 = 2.0 * (y0 - x1 + w2), 2.0 * (z0 - w1 - x2), 2.0 * (w0 + z1 - y2), 2.0 * (x0 + y1 + z2)
    rr = rho * rho
    m0, m1, m2 = meas
    e0, e1, e2 = f0 - m0, f1 - m1, f2 - m2
    s00 = 0.0 + rr * (a0 * a0 + b0 * b0 + c0 * c0)
    s11 = 0.0 + rr * (a1 * a1 + b1 * b1 + c1 * c1)
    s22 = 0.0 + rr * (a2 * a2 + b2 * b2 + c2 * c2)
    s33 = 0.0 + rr * (a3 * a3 + b3 * b3 + c3 * c3)
    tr = s00 + s11 + s22 + s33
    if not tr > 0.0:
        return None
    d = damping * tr * 0.25 + 1e-300
    return _solve4(s00 + d, 0.0 + rr * (a1 * a0 + b1 * b0 + c1 * c0), s11 + d,
                   0.0 + rr * (a2 * a0 + b2 * b0 + c2 * c0), 0.0 + rr * (a2 * a1 + b2 * b1 + c2 * c1), s22 + d,
                   0.0 + rr * (a3 * a0 + b3 * b0 + c3 * c0), 0.0 + rr * (a3 * a1 + b3 * b1 + c3 * c1),
                   0.0 + rr * (a3 * a2 + b3 * b2 + c3 * c2), s33 + d,
                   0.0 + rr * (a0 * e0 + b0 * e1 + c0 * e2), 0.0 + rr * (a1 * e0 + b1 * e1 + c1 * e2),
                   0.0 + rr * (a2 * e0 + b2 * e1 + c2 * e2), 0.0 + rr * (a3 * e0 + b3 * e1 + c3 * e2))


def _cross_l1(u, v):
    """L1 norm of ``u x v`` (the vector part of the pure-quaternion product ``u * v``)."""
    u0, u1, u2 = u
    v0, v1, v2 = v
    return abs(u1 * v2 - u2 * v1) + abs(u2 * v0 - u0 * v2) + abs(u0 * v1 - u1 * v0)


def _angle(u, v):
    """Angle (rad) between two vectors."""
    u0, u1, u2 = u
    v0, v1, v2 = v
    cx, cy, cz = u1 * v2 - u2 * v1, u2 * v0 - u0 * v2, u0 * v1 - u1 * v0
    return math.atan2(math.sqrt(cx * cx + cy * cy + cz * cz), u0 * v0 + u1 * v1 + u2 * v2)


def _resolve_dt(P, dt):
    """:func:`common.resolve_dt` on the parameter vector."""
    return common.resolve_dt(dt, P[P_RATE], P[P_MAX_DT])


def _smooth(x, lo, hi):
    """Smoothstep: 0 below ``lo``, 1 above ``hi``, a C1 cubic between (continuous weights, no switch)."""
    if not x > lo:
        return 0.0
    if not x < hi:
        return 1.0
    t = (x - lo) / (hi - lo)
    return t * t * (3.0 - 2.0 * t)


_UP = (0.0, 0.0, 1.0)  # gravity reference of eq. 6: earth Up


class _StepValues:
    """What one step's stages hand on to the later ones (this sample's locals; the state is ``S``).

    Each stage sets the fields listed under it, every one of them on every path it takes; a later
    stage reads only fields of the stages before it. Units: rad/s, m/s^2, microtesla, seconds.
    """

    __slots__ = (
        # the sample (set by _sample_values): readings validated or None, dt resolved, mode switches
        "gyr", "acc", "mag", "dt", "gyr_saturated", "flags", "cont", "fixed_ref", "reject", "g0",
        "an", "ah", "mn", "mh",  # norms and unit vectors of acc and mag (None without the reading)
        # disturbance
        "acc_dist", "w_raw", "have_ref", "dip_ok", "m_up", "norm_dev", "dip_dev", "acc_use", "mag_use",
        "w_mag",
        # rest
        "rest", "w_rest",
        # clipping
        "w_clip",
        # predict
        "q", "wx", "wy", "wz", "w2", "dw", "dx", "dy", "dz",
        # inclination reading
        "ag", "lp_on", "lp_norm", "fa", "w_acc", "lpv", "w_lp", "fa_ah",
        # errors and weights
        "heading_err", "h_lp", "dev_m", "have_mlp", "z_m", "lam",
        # Gauss-Newton direction
        "nabla",
        # recovery level
        "boost", "boost_incl",
        # correction
        "cw", "cx", "cy", "cz", "gn", "k",
        "hw", "hx", "hy", "hz", "off",  # (continuous) its heading part, and the field's norm blend
        "w_gait",  # (continuous) the gait weight, for the time constant and the bias learning
    )


def _sample_values(P, gyr, acc, mag, dt, mag_missing, gyr_saturated, acc_saturated):
    """A step's :class:`_StepValues` with the sample's fields set (the readings' norms and unit vectors,
    the flags of the readings, the mode switches). (A function rather than ``__init__``: calling a
    class's ``__init__`` costs about twice a function call.)"""
    x = _StepValues()
    flags = 0
    if gyr is None:
        flags = GYR_INVALID
    elif gyr_saturated:
        flags = GYR_SATURATED
    if acc is None:
        flags |= ACC_INVALID
        x.an = x.ah = None
    else:
        if acc_saturated:
            flags |= ACC_SATURATED
        a0, a1, a2 = acc
        an = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
        x.an, x.ah = an, (a0 / an, a1 / an, a2 / an)
    if mag is None:
        flags |= MAG_MISSING if mag_missing else MAG_INVALID
        x.mn = x.mh = None
    else:
        m0, m1, m2 = mag
        mn = math.sqrt(m0 * m0 + m1 * m1 + m2 * m2)
        x.mn, x.mh = mn, (m0 / mn, m1 / mn, m2 / mn)
    x.gyr = gyr
    x.acc = acc
    x.mag = mag
    x.dt = dt
    x.gyr_saturated = gyr_saturated
    x.flags = flags
    x.cont = P[P_CONTINUOUS] != 0.0
    x.fixed_ref = P[P_MAG_REF_FIXED] != 0.0
    x.reject = P[P_REJECT] != 0.0
    x.g0 = P[P_GRAVITY]
    x.w_clip = 0.0
    x.fa_ah = -1.0  # angle between the predicted and the measured up, rad (-1: not computed)
    return x


def _step(P, S, gyr, acc, mag, dt, mag_missing=False, gyr_saturated=False, acc_saturated=False):
    """Advance the flat state ``S`` (list, N_STATE) one sample with parameters ``P`` (sequence).

    ``gyr``, ``acc``, ``mag`` are validated (3,) tuples or ``None``; ``dt`` is already resolved
    (seconds, positive); the caller ORs its own flags into ``S[S_FLAGS]`` afterwards.

    The stages of ``docs/ahf.md`` ("The step, stage by stage"), in order; a stage may have a
    continuous-mode and a flags-mode variant. They pass their results on in a :class:`_StepValues`.
    """
    if acc is not None and P[P_ACC_MEAN_TIME] > 0.0 and P[P_CONTINUOUS] != 0.0:
        acc = _stage_acc_mean(P, S, gyr, acc, dt)
    ofs = P[P_OFS_TAU] > 0.0  # (0 unless continuous: the constructor's)
    if ofs:
        raw = mag
        trust = 1.0
        if mag is not None:
            mag, trust = _mag_offset_removed(P, S, mag)
    x = _sample_values(P, gyr, acc, mag, dt, mag_missing, gyr_saturated, acc_saturated)
    if S[S_INIT] == 0.0:
        _stage_initialise(P, S, x)
        S[S_FLAGS] = float(x.flags)
        return
    cont = x.cont
    _stage_disturbance(P, S, x)
    if cont:
        _stage_disturbance_continuous(P, S, x)
        if ofs and trust != 1.0:
            # the corrected field's weight by the applied offset's remaining error (1 when none:
            # w * 1.0 is w, so then skipped)
            x.w_mag = x.w_mag * trust
    else:
        _stage_disturbance_flags(P, S, x)
    _stage_rest(P, S, x)
    if cont:
        _stage_clipping(P, S, x)
    _stage_predict(P, S, x)
    _stage_inclination(P, S, x)
    _stage_errors_weights(P, S, x)
    _stage_direction(P, S, x)
    if cont:
        _stage_recovery_level(P, S, x)
        if P[P_CLIP_RECOVERY] != 0.0:
            _stage_clip_recovery(P, S, x)
        _stage_correction_continuous(P, S, x)
        if P[P_HDG_DRIFT] != 0.0:
            _stage_heading_drift(P, S, x)
    else:
        _stage_correction_flags(P, S, x)
    _stage_integrate(P, S, x)
    if cont:
        if not S[S_START_T] >= P[P_ACC_TAU]:  # (from there on the start-up fraction is 0: a no-op)
            _stage_start_align(P, S, x)
        _stage_correction_bias_continuous(P, S, x)
        if ofs:
            _stage_mag_offset(P, S, x, raw)
    else:
        _stage_correction_bias_flags(P, S, x)
        _stage_reinit(P, S, x)
    S[S_FLAGS] = float(x.flags)


def _sym3_adjugate(a, b, c, d, e, f):
    """The symmetric 3 x 3 matrix ``[[a, b, c], [b, d, e], [c, e, f]]``'s adjugate (its cofactors, the
    inverse times the determinant) as its six entries ``xx, xy, xz, yy, yz, zz``, and its determinant."""
    ca = d * f - e * e
    cb = c * e - b * f
    cc = b * e - c * d
    return ca, cb, cc, a * f - c * c, b * c - a * e, a * d - b * b, a * ca + b * cb + c * cc


def _mag_offset_removed(P, S, mag):
    """The field reading less the body-fixed offset's estimate as far as the data determine it
    (continuous mode, ``mag_offset_track``; docs/ahf.md "Continuous mode": the body-fixed field
    offset): ``m - w o``, ``w = smooth(chi2, 9, 36) (1 - smooth(V, r^2 / 4, r^2))`` where ``chi2 = o^T
    I o`` is the estimate's squared size in standard deviations (``I`` its information, 1/uT^2), so an
    estimate within three of them is not applied and one beyond six is, and ``V`` the trace of its
    covariance ``(I + eps)^-1`` against ``r = mag_norm_tol |b_ref|``, the error the field's tests let
    pass. A corrected reading of (near) zero norm is left as it was read.

    ``mag`` a valid (3,) tuple, uT; returns the (3,) tuple the step uses in its place and the factor
    of the field's weight, ``1 / (1 + w V / (2 sigma^2))`` (1 when nothing is applied)."""
    if S[S_OFS_MREF] == 0.0 and S[S_OFS_MREF + 1] == 0.0 and S[S_OFS_MREF + 2] == 0.0:
        if S[S_REF_NORM] > 0.0:
            S[S_OFS_MREF], S[S_OFS_MREF + 1], S[S_OFS_MREF + 2] = mag  # (the reading after the reference's)
        return mag, 1.0
    o0, o1, o2 = S[S_OFS_O], S[S_OFS_O + 1], S[S_OFS_O + 2]
    if o0 == 0.0 and o1 == 0.0 and o2 == 0.0:
        return mag, 1.0  # (m - w 0 is m exactly)
    i = S_OFS_I
    a, b, c, d, e, f = S[i:i + 6]  # (one slice: cheaper than six indexings from six)
    u0 = a * o0 + b * o1 + c * o2
    u1 = b * o0 + d * o1 + e * o2
    u2 = c * o0 + e * o1 + f * o2
    c2 = o0 * u0 + o1 * u1 + o2 * u2
    if not c2 > 9.0:
        return mag, 1.0
    # the estimate's variance (trace of (I + eps)^-1, uT^2) against the field tests' resolution: a
    # correction left off by the norm tolerance's share of the reference would pass them as a
    # slightly wrong field, so it applies as its error falls from that to half of it
    r = P[P_MAG_NORM_TOL] * S[S_REF_NORM]
    r2 = r * r
    eps = 1.0 / r2
    ca, _, _, cd, _, cf, det = _sym3_adjugate(a + eps, b, c, d + eps, e, f + eps)
    var = (ca + cd + cf) / det
    if not var < r2:
        return mag, 1.0
    w = _smooth(c2, 9.0, 36.0) * (1.0 - (_smooth(var, 0.25 * r2, r2) if var > 0.25 * r2 else 0.0))
    # was the offset there when the reference was learned? The corrected norm |m - o| is the
    # earth field's; had the reference been learned without the offset, it is the reference's
    # (ref), had it been learned with it, the reference reading's less the offset (ref |m_r - o| /
    # |m_r|). Each reading adds its evidence, the squared deviations' difference against the
    # pair's variance (2 sigma^2) at the estimate's weight, held within 6 standard deviations
    # either way; the offset is applied as far as the evidence says it came after the reference
    m0 = mag[0] - o0
    m1 = mag[1] - o1
    m2 = mag[2] - o2
    n_c = math.sqrt(m0 * m0 + m1 * m1 + m2 * m2)
    j0, j1, j2 = S[S_OFS_MREF], S[S_OFS_MREF + 1], S[S_OFS_MREF + 2]
    nr = math.sqrt(j0 * j0 + j1 * j1 + j2 * j2)
    j0, j1, j2 = j0 - o0, j1 - o1, j2 - o2
    ref = S[S_REF_NORM]
    d_abs = n_c - ref
    d_pres = n_c - ref * math.sqrt(j0 * j0 + j1 * j1 + j2 * j2) / nr
    llr = S[S_OFS_LLR] + w * (d_abs * d_abs - d_pres * d_pres) / P[P_OFS_NOISE2]
    llr = llr if llr < 36.0 else 36.0
    llr = llr if llr > -36.0 else -36.0
    S[S_OFS_LLR] = llr
    w = w * (1.0 - _smooth(llr, -9.0, 9.0))
    m0 = mag[0] - w * o0
    m1 = mag[1] - w * o1
    m2 = mag[2] - w * o2
    if not m0 * m0 + m1 * m1 + m2 * m2 > 1e-6:
        return mag, 1.0
    # the field's trust: the applied correction leaves an error of variance about w V, which the
    # tests cannot see; against the readings' own (2 sigma^2 a pair) it divides the field's weight
    return (m0, m1, m2), 1.0 / (1.0 + w * var / P[P_OFS_NOISE2])


def _stage_mag_offset(P, S, x, mag):
    """The body-fixed field offset's estimate (continuous mode, ``mag_offset_track``; docs/ahf.md
    "Continuous mode"), after the step: for a constant earth field ``b`` and an offset ``o`` fixed
    in the body, ``m = R^T b + o``; with ``R_rel`` the rotation from the body at reading ``j`` to the
    body at reading ``k`` (``R_j^T R_k``, integrated from the bias-corrected gyroscope, so the
    estimate's own corrections do not enter it), ``z = m_k - R_rel^T m_j = (I - R_rel^T) o = H o``.
    A recursive least squares on that, one pair every ``mag_offset_baseline`` (counted in samples,
    ended on a fresh reading): the information ``I`` is forgotten by ``tau / (tau + t)`` (``t`` the
    pair's nominal time) and grows by ``H^T H``; the estimate moves by ``(I + eps)^-1 H^T (z - H o)``,
    ``eps = 1 / (mag_norm_tol |b_ref|)^2`` the information of the error the field's tests let pass
    (in a direction no pair has turned, at rest or about one axis, it does not move). The pair's
    variance counts the readings' noise, the rotation the bias's uncertainty and the readings'
    timing leave (with ``mag_offset_frame_error`` the field's frame error against the gyroscope too);
    the forgetting is scaled by the pair's normalised squared residual (faster above 1, slower below). ``mag`` the raw reading (3,) or None (missing: the
    rotation is only integrated)."""
    if x.gyr is None or x.gyr_saturated or x.w_clip > 0.0:
        # the rotation is not known (no reading, or one at its full scale or clipped): the pair is
        # dropped and the next starts at the next reading
        S[S_OFS_M] = S[S_OFS_M + 1] = S[S_OFS_M + 2] = 0.0
        S[S_OFS_Q] = S[S_OFS_Q + 1] = S[S_OFS_Q + 2] = 0.0
        S[S_OFS_N] = 0.0
        return
    n = S[S_OFS_N] + 1.0
    S[S_OFS_N] = n
    # the rotation since the pair's start, q <- q (1, w dt / 2) normalised (kept with its scalar part >= 0)
    vx, vy, vz = S[S_OFS_Q], S[S_OFS_Q + 1], S[S_OFS_Q + 2]
    vw = 1.0 - (vx * vx + vy * vy + vz * vz)
    vw = math.sqrt(vw) if vw > 0.0 else 0.0
    h = 0.5 * x.dt
    ax, ay, az = h * x.wx, h * x.wy, h * x.wz
    if not (ax == 0.0 and ay == 0.0 and az == 0.0):  # (no rotation: q stays as it is)
        nw = vw - (vx * ax + vy * ay + vz * az)
        nx = vx + (vw * ax + vy * az - vz * ay)
        ny = vy + (vw * ay - vx * az + vz * ax)
        nz = vz + (vw * az + vx * ay - vy * ax)
        r = math.sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
        if nw < 0.0:
            r = -r
        vw, vx, vy, vz = nw / r, nx / r, ny / r, nz / r
        S[S_OFS_Q], S[S_OFS_Q + 1], S[S_OFS_Q + 2] = vx, vy, vz
    if mag is None:
        return
    j0, j1, j2 = S[S_OFS_M], S[S_OFS_M + 1], S[S_OFS_M + 2]
    have = not (j0 == 0.0 and j1 == 0.0 and j2 == 0.0)
    if have and not n >= P[P_OFS_PAIR]:
        return
    ref = S[S_REF_NORM]
    if have and ref > 0.0:
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = _matrix(vw, vx, vy, vz)
        m0, m1, m2 = mag
        # H = I - R_rel^T, z = m_k - R_rel^T m_j
        h00 = 1.0 - r00
        h01 = -r10
        h02 = -r20
        h10 = -r01
        h11 = 1.0 - r11
        h12 = -r21
        h20 = -r02
        h21 = -r12
        h22 = 1.0 - r22
        o0, o1, o2 = S[S_OFS_O], S[S_OFS_O + 1], S[S_OFS_O + 2]
        # the residual z - H o
        e0 = m0 - (r00 * j0 + r10 * j1 + r20 * j2) - (h00 * o0 + h01 * o1 + h02 * o2)
        e1 = m1 - (r01 * j0 + r11 * j1 + r21 * j2) - (h10 * o0 + h11 * o1 + h12 * o2)
        e2 = m2 - (r02 * j0 + r12 * j1 + r22 * j2) - (h20 * o0 + h21 * o1 + h22 * o2)
        # the pair's covariance: the two readings' noise and the rotation the bias's uncertainty
        # leaves over the pair's time (rest_max_rate until a rest has measured it, then
        # rest_bias_rate) times the field turned, per axis; and each reading's timing (mag_timing,
        # its standard deviation) along the change the rotation gives it there, w x m (a reading
        # late by d differs from the pair's model by d w x m: a residual along the rate is the
        # timing, not an offset)
        t = n / P[P_RATE]
        rmax = P[P_REST_RATE]
        u = (rmax + S[S_REST_SEEN] * (P[P_REST_BIAS_RATE] - rmax)) * t
        mt = P[P_MAG_TIMING]
        mt2 = mt * mt
        s0 = P[P_OFS_NOISE2] + u * u * (j0 * j0 + j1 * j1 + j2 * j2)
        if P[P_OFS_FRAME2] > 0.0:
            # the field's frame error against the gyroscope (mag_offset_frame_error: the magnetometer's
            # misalignment and scale residual, the gyroscope's scale error) turns the earth field's
            # part by that fraction of the pair's rotation: its chord (2 sin(angle / 2), |2 v|) times |b_ref|
            s0 = s0 + P[P_OFS_FRAME2] * 4.0 * (vx * vx + vy * vy + vz * vz) * (ref * ref)
        # the change at the pair's end, w_k x m_k, and the start's, R_rel^T (w_j x m_j)
        wx, wy, wz = x.wx, x.wy, x.wz
        p0 = wy * m2 - wz * m1
        p1 = wz * m0 - wx * m2
        p2 = wx * m1 - wy * m0
        d0, d1, d2 = S[S_OFS_MD], S[S_OFS_MD + 1], S[S_OFS_MD + 2]
        b0 = r00 * d0 + r10 * d1 + r20 * d2
        b1 = r01 * d0 + r11 * d1 + r21 * d2
        b2 = r02 * d0 + r12 * d1 + r22 * d2
        ca = s0 + mt2 * (p0 * p0 + b0 * b0)
        cb = mt2 * (p0 * p1 + b0 * b1)
        cc = mt2 * (p0 * p2 + b0 * b2)
        cd = s0 + mt2 * (p1 * p1 + b1 * b1)
        ce = mt2 * (p1 * p2 + b1 * b2)
        cf = s0 + mt2 * (p2 * p2 + b2 * b2)
        # its inverse W by the cofactors (symmetric, positive definite: s0 > 0)
        w00, w01, w02, w11, w12, w22, det = _sym3_adjugate(ca, cb, cc, cd, ce, cf)
        w00, w01, w02, w11, w12, w22 = w00 / det, w01 / det, w02 / det, w11 / det, w12 / det, w22 / det
        # W e and W H (columns)
        f0 = w00 * e0 + w01 * e1 + w02 * e2
        f1 = w01 * e0 + w11 * e1 + w12 * e2
        f2 = w02 * e0 + w12 * e1 + w22 * e2
        k00 = w00 * h00 + w01 * h10 + w02 * h20
        k10 = w01 * h00 + w11 * h10 + w12 * h20
        k20 = w02 * h00 + w12 * h10 + w22 * h20
        k01 = w00 * h01 + w01 * h11 + w02 * h21
        k11 = w01 * h01 + w11 * h11 + w12 * h21
        k21 = w02 * h01 + w12 * h11 + w22 * h21
        k02 = w00 * h02 + w01 * h12 + w02 * h22
        k12 = w01 * h02 + w11 * h12 + w12 * h22
        k22 = w02 * h02 + w12 * h12 + w22 * h22
        g0 = h00 * f0 + h10 * f1 + h20 * f2
        g1 = h01 * f0 + h11 * f1 + h21 * f2
        g2 = h02 * f0 + h12 * f1 + h22 * f2
        # forgotten over tau, faster by the residual's size against its covariance (its normalised
        # square per axis, 1 when the estimate explains the pair): a changed offset replaces the old
        # information as fast as the pairs show the change
        tau = P[P_OFS_TAU]
        lam = tau / (tau + t * ((e0 * f0 + e1 * f1 + e2 * f2) / 3.0))
        i = S_OFS_I
        a = lam * S[i] + (h00 * k00 + h10 * k10 + h20 * k20)
        b = lam * S[i + 1] + (h00 * k01 + h10 * k11 + h20 * k21)
        c = lam * S[i + 2] + (h00 * k02 + h10 * k12 + h20 * k22)
        d = lam * S[i + 3] + (h01 * k01 + h11 * k11 + h21 * k21)
        e = lam * S[i + 4] + (h01 * k02 + h11 * k12 + h21 * k22)
        f = lam * S[i + 5] + (h02 * k02 + h12 * k12 + h22 * k22)
        S[i], S[i + 1], S[i + 2], S[i + 3], S[i + 4], S[i + 5] = a, b, c, d, e, f
        # the prior: an offset change about the size of the error the field's tests let pass
        # (mag_norm_tol |b_ref|), so a direction the pairs have turned less than that is held
        r = P[P_MAG_NORM_TOL] * ref
        eps = 1.0 / (r * r)
        # (I + eps)^-1 g by the cofactors of the symmetric matrix
        ca, cb, cc, cd, ce, cf, det = _sym3_adjugate(a + eps, b, c, d + eps, e, f + eps)
        if det > 0.0:
            S[S_OFS_O] = o0 + (ca * g0 + cb * g1 + cc * g2) / det
            S[S_OFS_O + 1] = o1 + (cb * g0 + cd * g1 + ce * g2) / det
            S[S_OFS_O + 2] = o2 + (cc * g0 + ce * g1 + cf * g2) / det
    # the next pair starts here
    S[S_OFS_M], S[S_OFS_M + 1], S[S_OFS_M + 2] = mag
    S[S_OFS_MD] = x.wy * mag[2] - x.wz * mag[1]
    S[S_OFS_MD + 1] = x.wz * mag[0] - x.wx * mag[2]
    S[S_OFS_MD + 2] = x.wx * mag[1] - x.wy * mag[0]
    S[S_OFS_Q] = S[S_OFS_Q + 1] = S[S_OFS_Q + 2] = 0.0
    S[S_OFS_N] = 0.0


def _matrix(w, x, y, z):
    """The rotation matrix (rows, 9 values) of the unit quaternion ``(w, x, y, z)``, body to earth."""
    xx = x * x
    yy = y * y
    zz = z * z
    xy = x * y
    xz = x * z
    yz = y * z
    wx = w * x
    wy = w * y
    wz = w * z
    return (1.0 - 2.0 * (yy + zz), 2.0 * (xy - wz), 2.0 * (xz + wy),
            2.0 * (xy + wz), 1.0 - 2.0 * (xx + zz), 2.0 * (yz - wx),
            2.0 * (xz - wy), 2.0 * (yz + wx), 1.0 - 2.0 * (xx + yy))


def _stage_initialise(P, S, x):
    """Initialisation: the orientation from the first accelerometer (+ magnetometer) sample, the
    field reference from it (docs/ahf.md, "Extensions beyond the paper": the geomagnetic reference),
    lambda at its maximum; until an accelerometer sample arrives the step does nothing else.
    Sets nothing in ``x`` but flags."""
    if x.acc is None:
        return
    ah, mh = x.ah, x.mh
    q = _from_acc_mag(ah[0], ah[1], ah[2], x.mag)
    S[S_Q], S[S_Q + 1], S[S_Q + 2], S[S_Q + 3] = q
    if x.mag is not None and not x.fixed_ref:
        S[S_REF_NORM] = x.mn
        S[S_REF_UP] = ah[0] * mh[0] + ah[1] * mh[1] + ah[2] * mh[2]
        x.flags |= MAG_REF_SET
    S[S_INIT] = 1.0
    S[S_ERR_LP] = 0.0
    S[S_LAMBDA] = P[P_LAM_MAX]
    S[S_ERR_LP_A] = 0.0
    S[S_LAMBDA_A] = P[P_LAM_MAX]
    S[S_BOOST] = S[S_BOOST_INCL] = 1.0 if x.cont else 0.0  # start-up: converge in the recovery phase
    x.flags |= REINIT


def _stage_acc_mean(P, S, gyr, acc, dt):
    """The accelerometer as its mean over ``acc_mean_time`` (continuous mode; docs/ahf.md "Continuous
    mode"): a vibration (a phone's motor, a machine) is an acceleration whose mean over its period is
    zero, so the reading's tests (norm against g, agreement with the predicted vertical, the dip)
    read the mean over that time, the bandwidth of one sample at 100 Hz, the rate they were set at.
    A first-order low-pass in the body frame, its previous value turned with the bias-corrected
    gyroscope first (``v - dt w x v``), so a rotation does not make it lag. At a sampling interval
    of ``acc_mean_time`` or more the reading is used as it is (and kept as the mean).

    ``acc`` a valid (3,) tuple, m/s^2; returns the (3,) tuple the step uses in its place."""
    a0, a1, a2 = acc
    t = P[P_ACC_MEAN_TIME]
    v0, v1, v2 = S[S_ACC_MEAN], S[S_ACC_MEAN + 1], S[S_ACC_MEAN + 2]
    if dt >= t or (v0 == 0.0 and v1 == 0.0 and v2 == 0.0):
        # the interval covers the time (or the first reading): the reading is the mean
        S[S_ACC_MEAN], S[S_ACC_MEAN + 1], S[S_ACC_MEAN + 2] = a0, a1, a2
        return acc
    if gyr is not None:
        # the body-frame vector of a fixed direction turns by -w dt: v - dt (w x v)
        w0 = gyr[0] - S[S_BIAS]
        w1 = gyr[1] - S[S_BIAS + 1]
        w2 = gyr[2] - S[S_BIAS + 2]
        c0 = w1 * v2 - w2 * v1
        c1 = w2 * v0 - w0 * v2
        c2 = w0 * v1 - w1 * v0
        v0 = v0 - dt * c0
        v1 = v1 - dt * c1
        v2 = v2 - dt * c2
    k = dt / t
    v0 = v0 + k * (a0 - v0)
    v1 = v1 + k * (a1 - v1)
    v2 = v2 + k * (a2 - v2)
    S[S_ACC_MEAN], S[S_ACC_MEAN + 1], S[S_ACC_MEAN + 2] = v0, v1, v2
    return (v0, v1, v2)


def _stage_disturbance(P, S, x):
    """Disturbance, the part both modes share (docs/ahf.md, "Extensions beyond the paper": disturbance
    detection), estimate-independent: the accelerometer norm against g, the field norm and dip
    against the reference (learned here from the first field after a 6-axis start).

    Sets ``acc_dist``, ``w_raw`` (continuous: weight of the raw accelerometer reading, 1 = norm at g),
    ``have_ref``, ``dip_ok``, ``m_up``, ``norm_dev``, ``dip_dev``, ``acc_use``, ``mag_use``, ``w_mag``."""
    acc = x.acc
    mag = x.mag
    ah = x.ah
    mh = x.mh
    mn = x.mn
    g0 = x.g0
    acc_dist = False
    w_raw = 0.0
    if acc is not None:
        tol = P[P_ACC_TOL]
        an = x.an
        acc_dist = abs(an - g0) > tol * g0
        if x.cont:
            if x.reject:
                e, h = abs(an / g0 - 1.0), 0.5 * tol
                w_raw = 1.0 - (_smooth(e, h, tol) if e > h else 0.0)
            else:
                w_raw = 1.0
    ref_norm = S[S_REF_NORM]
    if mag is not None and ref_norm == 0.0 and acc is not None and not acc_dist:
        # first field seen after a 6-axis start: learn the reference and take the heading from it
        S[S_REF_NORM] = ref_norm = mn
        S[S_REF_UP] = ah[0] * mh[0] + ah[1] * mh[1] + ah[2] * mh[2]
        q = _from_acc_mag(ah[0], ah[1], ah[2], mag)
        S[S_Q], S[S_Q + 1], S[S_Q + 2], S[S_Q + 3] = q
        x.flags |= MAG_REF_SET | REINIT
    have_ref = ref_norm > 0.0
    dip_ok = acc is not None and (x.cont or not acc_dist)
    m_up = 0.0
    if dip_ok and mag is not None:
        m_up = ah[0] * mh[0] + ah[1] * mh[1] + ah[2] * mh[2]
    norm_dev = dip_dev = 0.0
    mag_use = mag is not None and have_ref
    if mag_use:
        norm_dev = abs(mn / ref_norm - 1.0)
        if dip_ok:
            # asin of each clipped to [-1, 1] as max(-1.0, min(1.0, u)) clips it
            u = m_up if m_up < 1.0 else 1.0
            v = S[S_REF_UP]
            v = v if v < 1.0 else 1.0
            dip_dev = abs(math.asin(u if u > -1.0 else -1.0) - math.asin(v if v > -1.0 else -1.0))
    x.acc_dist = acc_dist
    x.w_raw = w_raw
    x.have_ref = have_ref
    x.dip_ok = dip_ok
    x.m_up = m_up
    x.norm_dev, x.dip_dev = norm_dev, dip_dev
    x.acc_use = acc is not None
    x.mag_use = mag_use
    x.w_mag = 1.0 if mag_use else 0.0


def _stage_disturbance_continuous(P, S, x):
    """Disturbance, continuous mode: the field's smooth weight ``w_mag`` in [0, 1] from its norm and
    dip deviations, how persistently the field is off its reference, and the reference learned from
    undisturbed samples or moved to a field that has stayed off it (docs/ahf.md "Continuous mode").

    Updates ``w_mag``."""
    w_raw = x.w_raw
    mag_use = x.mag_use
    norm_dev = x.norm_dev
    dip_dev = x.dip_dev
    dt = x.dt
    new_time = P[P_MAG_NEW_TIME]
    if new_time > 0.0 and x.acc is not None:
        # the linear acceleration the gyroscope endures, as far as the accelerometer's norm shows it:
        # its squared deviation from g, low-passed over recovery_time
        e = x.an - x.g0
        k = dt / P[P_RECOVERY]
        k = k if k < 1.0 else 1.0
        lin2 = S[S_LIN2_LP]
        S[S_LIN2_LP] = lin2 + k * (e * e - lin2)
        if P[P_GAIT_LEVER] > 0.0 and x.gyr is not None:
            # (gait_lever) the rotation's share of it: a sensor turning at w on a lever r reads a
            # centripetal |w|^2 r; |w|^4 low-passed alike
            g0, g1, g2 = x.gyr
            w2 = g0 * g0 + g1 * g1 + g2 * g2
            w4 = S[S_GAIT_W4]
            S[S_GAIT_W4] = w4 + k * (w2 * w2 - w4)
    # the dip is only as good as the accelerometer: it counts by the raw reading's weight
    w_mag = x.w_mag
    if mag_use and x.reject:
        tol = P[P_MAG_DIP_TOL]
        h = 0.5 * tol
        w_dip = 1.0 - w_raw * (_smooth(dip_dev, h, tol) if dip_dev > h else 0.0)
        tol = P[P_MAG_NORM_TOL]
        h = 0.5 * tol
        w_mag = (1.0 - (_smooth(norm_dev, h, tol) if norm_dev > h else 0.0)) * w_dip
        x.w_mag = w_mag
        if P[P_MAG_NORM_SCALE] > 0.0 and P[P_MAG_INCONS] > 0.0:
            # the correction's weight: a field off its reference norm is off in direction by as
            # much only if the disturbance is not along it (a field varying in place, indoors, is
            # mostly in its norm); so beyond half the tolerance, towards a Cauchy weight in the
            # excess, 1 / (1 + (excess / mag_norm_scale)^2), instead of the cut-off, as far as the
            # field agrees with the rotation (1 / (1 + the normalised innovation of the previous
            # sample)) and that test has power (the share of the noise in its variance, small in
            # fast rotation where the timing term dominates), once a rest has measured the bias (before,
            # a bias moves the field against the rotation alike); the bookkeeping below (the flag, the
            # persistence, the reference) keeps the tolerance's weight
            e = norm_dev - 0.5 * tol
            e = (e if e > 0.0 else 0.0) / P[P_MAG_NORM_SCALE]
            c = P[P_MAG_INCONS]
            c2 = c * c
            mt = P[P_MAG_TIMING]
            n = S[S_MAG_INCONS]
            if P[P_MAG_WEIGHT_ANGLE] != 0.0:
                # (mag_weight_angle) the direction error it shows, in units of the one the norm's
                # tolerance stands for (a field mag_norm_tol off its norm is off in direction by up
                # to mag_norm_tol rad): a field moving by a degree against the rotation (one varying
                # in place, carried through it) is no reason to keep a weight made for a field that
                # far off
                n = n * c2 / (tol * tol)
            x.w_mag = (w_mag + (w_dip / (1.0 + e * e) - w_mag) / (1.0 + n)
                       * c2 / (c2 + S[S_RATE2_LP] * mt * mt) * S[S_REST_SEEN])
    if w_raw < 0.5 and x.acc is not None:
        x.flags |= ACC_REJECTED
    if mag_use:
        if w_mag < 0.5:
            x.flags |= MAG_REJECTED
        # how persistently the field is off its reference (a time constant, not a timer)
        # (mag_new_time: over recovery_time until a rest has confirmed the reference, then over
        # mag_new_time shortened as the gyroscope's expected drift grows with linear acceleration)
        tn = P[P_RECOVERY]
        if new_time > 0.0:
            gs = P[P_GYR_G_SENS]
            gs2 = gs * gs * S[S_LIN2_LP]
            tn = tn + S[S_REST_SEEN] * (new_time - tn) / (1.0 + gs2)
        kd = dt / tn
        kd = kd if kd < 1.0 else 1.0
        dist = S[S_MAG_DIST]
        S[S_MAG_DIST] = dist = dist + kd * ((1.0 - w_mag) - dist)
        if x.dip_ok and not x.fixed_ref:
            # learn the reference from undisturbed samples, and accept a field that has stayed
            # off it for about recovery_time as the new one (a node strapped on near steel)
            k_new = kd * (_smooth(dist, 0.6, 0.8) if dist > 0.6 else 0.0)
            if k_new > 0.5 * kd:
                x.flags |= MAG_RECOVERY
            k = dt / P[P_MAG_REF_TAU]
            # (mag_ref_follow) the reference is the mean of the field the correction takes in, at
            # the weight it takes it: a field varying from place to place moves it as it moves the heading
            w_ref = x.w_mag if P[P_MAG_REF_FOLLOW] != 0.0 else w_mag
            k = (k if k < 1.0 else 1.0) * w_ref * w_raw + w_raw * k_new
            if k > 0.0:
                S[S_REF_NORM] += k * (x.mn - S[S_REF_NORM])
                S[S_REF_UP] += k * (x.m_up - S[S_REF_UP])
                x.flags |= MAG_REF_SET if k_new > 0.5 * kd else 0


def _stage_disturbance_flags(P, S, x):
    """Disturbance, flags mode (docs/ahf.md, "Extensions beyond the paper": disturbance detection and
    recovery bound): a disturbed reading is rejected until its timer passes ``recovery_time``; a
    field disturbed that long becomes the new reference; an undisturbed field refines the reference.

    Updates ``acc_use``, ``mag_use``, ``w_mag``."""
    dt, reject = x.dt, x.reject
    mag_dist = False
    if x.mag is not None and x.have_ref:
        mag_dist = x.norm_dev > P[P_MAG_NORM_TOL]
        if x.dip_ok:
            mag_dist = mag_dist or x.dip_dev > P[P_MAG_DIP_TOL]
    if x.acc_dist and reject:
        S[S_ACC_T] += dt
        if S[S_ACC_T] > P[P_RECOVERY]:
            x.flags |= ACC_RECOVERY
        else:
            x.acc_use = False
            x.flags |= ACC_REJECTED
    else:
        S[S_ACC_T] = 0.0
    if mag_dist and reject:
        S[S_MAG_T] += dt
        if S[S_MAG_T] > P[P_RECOVERY]:
            x.flags |= MAG_RECOVERY
            if not x.fixed_ref and x.dip_ok:
                # the field has changed for good: accept it as the new reference
                S[S_REF_NORM] = x.mn
                S[S_REF_UP] = x.m_up
                S[S_MAG_T] = 0.0
                x.flags |= MAG_REF_SET
        else:
            x.mag_use = False
            x.w_mag = 0.0
            x.flags |= MAG_REJECTED
    else:
        S[S_MAG_T] = 0.0
        if x.mag is not None and x.have_ref and x.dip_ok and not x.fixed_ref and not mag_dist:
            k = dt / P[P_MAG_REF_TAU]
            k = k if k < 1.0 else 1.0
            S[S_REF_NORM] += k * (x.mn - S[S_REF_NORM])
            S[S_REF_UP] += k * (x.m_up - S[S_REF_UP])


def _stage_rest(P, S, x):
    """Rest and the bias at rest (docs/ahf.md, "Extensions beyond the paper": gyroscope bias): the
    gyroscope and accelerometer steady about their low-passes and the (bias-corrected) rate small for
    ``rest_time``; at rest the bias follows the gyroscope low-pass (``bias_mode="adaptive"``; continuous
    mode with ``bias_rest_kalman``: :func:`_rest_bias_kalman` and :func:`_rest_bias_forget`).
    Continuous mode uses smooth levels where flags mode uses a timer.

    Sets ``rest`` (bool) and ``w_rest`` (the rest weight in [0, 1])."""
    gyr = x.gyr
    acc = x.acc
    dt = x.dt
    cont = x.cont
    rest = False
    w_rest = 0.0
    if gyr is not None and acc is not None:
        gx, gy, gz = gyr
        ax, ay, az = acc
        if S[S_LP_INIT] == 0.0:
            lgx, lgy, lgz, lax, lay, laz = gx, gy, gz, ax, ay, az
            S[S_LP_INIT] = 1.0
        else:
            k = dt / P[P_REST_TAU]
            k = k if k < 1.0 else 1.0
            lgx, lgy, lgz = S[S_GYR_LP], S[S_GYR_LP + 1], S[S_GYR_LP + 2]
            lax, lay, laz = S[S_ACC_LP], S[S_ACC_LP + 1], S[S_ACC_LP + 2]
            lgx += k * (gx - lgx)
            lgy += k * (gy - lgy)
            lgz += k * (gz - lgz)
            lax += k * (ax - lax)
            lay += k * (ay - lay)
            laz += k * (az - laz)
        S[S_GYR_LP], S[S_GYR_LP + 1], S[S_GYR_LP + 2] = lgx, lgy, lgz
        S[S_ACC_LP], S[S_ACC_LP + 1], S[S_ACC_LP + 2] = lax, lay, laz
        ux, uy, uz = gx - lgx, gy - lgy, gz - lgz
        dg = ux * ux + uy * uy + uz * uz
        gdev = P[P_REST_GYR]
        gdev2 = gdev * gdev
        if cont:
            # the three steadiness factors, each in [0, 1], multiplied in this order; a product of 0
            # stays 0 (0 times a factor in [0, 1]), so in motion the later factors are not computed;
            # the first is 0 without the call past the smoothstep's upper end (there above its lower
            # end too, gdev2 being a square: the smoothstep is 1, and 1.0 - 1.0 is 0.0)
            inst = 0.0 if dg > gdev2 else 1.0 - _smooth(dg, 0.5 * gdev2, gdev2)
            if inst != 0.0:
                # (the accelerometer's deviation, computed only where it is read)
                ux, uy, uz = ax - lax, ay - lay, az - laz
                dacc = ux * ux + uy * uy + uz * uz
                adev = P[P_REST_ACC]
                adev2 = adev * adev
                inst = inst * (1.0 - _smooth(dacc, 0.5 * adev2, adev2))
            if inst != 0.0:
                # rate limit from rest_max_rate (bias unknown) to rest_bias_rate (once a rest has set it)
                ux, uy, uz = lgx - S[S_BIAS], lgy - S[S_BIAS + 1], lgz - S[S_BIAS + 2]
                rmax = P[P_REST_RATE]
                rlim = rmax + S[S_REST_SEEN] * (P[P_REST_BIAS_RATE] - rmax)
                rate = ux * ux + uy * uy + uz * uz
                rlim2 = rlim * rlim
                inst = inst * (1.0 - _smooth(rate, 0.25 * rlim * rlim, rlim2))
            # held steady: rises with time constant rest_time / 2, falls at once
            lvl = S[S_REST_T]
            if inst < lvl:
                lvl = inst
            else:
                rt = P[P_REST_TIME]
                if rt > 0.0:
                    k = 2.0 * dt / rt
                    lvl += (k if k < 1.0 else 1.0) * (inst - lvl)
                else:
                    lvl += 1.0 * (inst - lvl)
            S[S_REST_T] = lvl
            w_rest = _smooth(lvl, 0.6, 0.9) if lvl > 0.6 else 0.0
            rest = w_rest > 0.5
        else:
            ux, uy, uz = ax - lax, ay - lay, az - laz
            dacc = ux * ux + uy * uy + uz * uz
            adev = P[P_REST_ACC]
            adev2 = adev * adev
            if S[S_REST_SEEN] != 0.0:
                # the bias is known: a slow turn is not rest even when the bias hides it in the raw rate
                ux, uy, uz = lgx - S[S_BIAS], lgy - S[S_BIAS + 1], lgz - S[S_BIAS + 2]
                rlim = P[P_REST_BIAS_RATE]
            else:
                ux, uy, uz = lgx, lgy, lgz
                rlim = P[P_REST_RATE]
            rate = ux * ux + uy * uy + uz * uz
            if dg < gdev2 and dacc < adev2 and rate < rlim * rlim:
                S[S_REST_T] += dt
            else:
                S[S_REST_T] = 0.0
            rest = S[S_REST_T] >= P[P_REST_TIME]
            w_rest = 1.0 if rest else 0.0
    else:
        S[S_REST_T] = 0.0
    S[S_REST_W] = w_rest
    if w_rest > 0.0:
        if rest:
            x.flags |= REST
        if P[P_BIAS_MODE] == 2.0 and cont and P[P_BIAS_KALMAN] != 0.0:
            _rest_bias_kalman(P, S, x, w_rest)
        elif P[P_BIAS_MODE] == 2.0:
            bmax = P[P_BIAS_MAX]
            tau = P[P_BIAS_REST_TAU]
            if cont and P[P_BIAS_FIRST_REST] != 0.0:
                # until a rest has set the bias it is unknown (up to the ZRO tolerance): follow the
                # resting gyroscope's low-pass at that low-pass's own time constant; once set, refine
                # it with bias_rest_tau (averaging noise rather than following a slow turn's onset)
                tau = P[P_REST_TAU] + S[S_REST_SEEN] * (tau - P[P_REST_TAU])
            k = dt / tau
            k = (k if k < 1.0 else 1.0) * w_rest
            lo = -bmax
            for i in range(3):
                b = S[S_BIAS + i]
                b = b + k * (S[S_GYR_LP + i] - b)
                b = b if b < bmax else bmax  # max(-bmax, min(bmax, b))
                S[S_BIAS + i] = b if b > lo else lo
        ux, uy, uz = S[S_GYR_LP] - S[S_BIAS], S[S_GYR_LP + 1] - S[S_BIAS + 1], S[S_GYR_LP + 2] - S[S_BIAS + 2]
        r2 = ux * ux + uy * uy + uz * uz
        rb = P[P_REST_BIAS_RATE]
        lim2 = 0.25 * rb * rb
        if cont:
            # the bias has settled on the resting rate: a level, never lowered
            seen = w_rest * (1.0 - _smooth(r2, 0.5 * lim2, lim2))
            if seen > S[S_REST_SEEN]:
                S[S_REST_SEEN] = seen
        elif r2 < lim2:
            S[S_REST_SEEN] = 1.0
    if cont and P[P_BIAS_KALMAN] != 0.0 and P[P_BIAS_MODE] == 2.0 and S[S_BIAS_REST_T] != 0.0:
        # (an unknown bias, T = 0, stays unknown: the prediction leaves 0 at 0)
        _rest_bias_forget(P, S, x)
    x.rest, x.w_rest = rest, w_rest


def _rest_bias_kalman(P, S, x, w_rest):
    """The bias at rest as a random-walk Kalman filter (continuous mode, ``bias_rest_kalman``; docs/ahf.md
    "Extensions beyond the paper": the bias at rest as a random-walk Kalman filter), the update: ``T``, the time of resting gyroscope the estimate
    is worth (its information, in units of the white noise's: ``T = N^2 / var(bias)``), grows by
    ``w_rest dt``, and the bias moves toward the rest low-pass by the Kalman gain ``w_rest dt / T``.
    From an unknown bias (``T = 0``) that is the running mean of the rest, weighted by ``w_rest``."""
    dt = x.dt
    bmax = P[P_BIAS_MAX]
    if P[P_REST_GATE] > 0.0:
        w_rest = _rest_gate(P, S, x, w_rest)
    T = S[S_BIAS_REST_T] + w_rest * dt
    S[S_BIAS_REST_T] = T
    k = w_rest * dt / T
    lo = -bmax
    for i in range(S_BIAS, S_BIAS + 3):
        b = S[i]
        b += k * (S[S_GYR_LP - S_BIAS + i] - b)
        b = b if b < bmax else bmax
        S[i] = b if b > lo else lo


def _rest_gate(P, S, x, w_rest):
    """``rest_gate_sigma``: the rest weight as the Kalman update takes it, divided by ``1 + d^2 /
    (c^2 E)``: ``d`` the innovation ``LP(g) - b`` (three axes, rad/s), ``E`` its expected square if
    the sensor is still, ``v dt (1 / (2 rest_lp_tau) + 1 / T)`` (the rest low-pass's noise and the
    estimate's variance, in units of the white noise's: ``v dt`` is its density squared), ``c`` the
    gate in standard deviations. ``v`` (``S_REST_NOISE``) is the resting gyroscope's mean squared
    deviation from its low-pass, averaged with the update's own weights. A slow rotation that passes
    the rest test (a motion's onset) is an innovation many times the noise and is left out; an
    unknown bias (``T = 0``) is not gated. Returns the weight."""
    g = x.gyr
    l0, l1, l2 = S[S_GYR_LP], S[S_GYR_LP + 1], S[S_GYR_LP + 2]
    u0, u1, u2 = g[0] - l0, g[1] - l1, g[2] - l2
    dg = u0 * u0 + u1 * u1 + u2 * u2
    u0, u1, u2 = l0 - S[S_BIAS], l1 - S[S_BIAS + 1], l2 - S[S_BIAS + 2]
    d2 = u0 * u0 + u1 * u1 + u2 * u2
    v = S[S_REST_NOISE]
    T = S[S_BIAS_REST_T]
    dt = x.dt
    if T > 0.0 and v > 0.0:
        c = P[P_REST_GATE]
        e = v * dt * (1.0 / (2.0 * P[P_REST_TAU]) + 1.0 / T)
        w_rest = w_rest / (1.0 + d2 / (c * c * e))
    if v > 0.0:
        t = T + w_rest * dt
        if t > 0.0:
            v += w_rest * dt / t * (dg - v)
    else:
        v = dg
    S[S_REST_NOISE] = v
    return w_rest


def _rest_bias_forget(P, S, x):
    """The rest bias's Kalman prediction, every sample: the bias wanders as a random walk of intensity
    ``q``, ``var(bias) += q dt``, i.e. ``T <- T / (1 + dt T / tau^2)`` with ``tau = N / sqrt(q)``
    = ``bias_rest_tau``, the averaging time the estimate settles to at rest."""
    tau = P[P_BIAS_REST_TAU]
    T = S[S_BIAS_REST_T]
    S[S_BIAS_REST_T] = T / (1.0 + x.dt * T / (tau * tau))


#: clipping from the data: a reading repeated to within this fraction of itself counts as held (3 counts
#: of a 16-bit converter at its full scale: one count of noise either way still holds; below full
#: scale it is less than a count, so only an exact repeat)
CLIP_REPEAT = 1e-4
#: ... after arriving with a change of more than this fraction of itself in one sample (a rotation that
#: reaches its peak smoothly changes by less and less before it stops)
CLIP_SLEW = 0.02
#: ... within this fraction of the largest magnitude seen on any axis (a clipped value is the extreme;
#: the axes' and signs' limits differ by their offsets, well under 1 % of full scale). A held sample
#: below it (a frame repeated by the transport) is not clipping.
CLIP_LEVEL = 0.01
#: ... for this many samples (the first one the rise; a transport that repeats lost frames repeats
#: them up to 4 times in a row: BROAD)
CLIP_HELD = 6.0


def _stage_clipping(P, S, x):
    """Clipping from the data (continuous mode; docs/ahf.md "Continuous mode"): a gyroscope component
    above ``gyr_clip_rate`` that arrived with a large change and is then repeated, sample after
    sample, is held at its full scale: a converter at its limit repeats its last count, a moving
    gyroscope below it does not. The evidence per axis counts the samples held at the largest
    magnitude seen, by smooth weights of the change and the level, so one count of noise changes it
    by little; the weight is full once a value is held for ``CLIP_HELD`` samples.

    Sets ``w_clip`` in [0, 1] (1: a component held for ``CLIP_HELD`` samples after a fast rise)."""
    gyr, lo = x.gyr, P[P_GYR_CLIP_RATE]
    w = 0.0
    if gyr is not None and lo > 0.0:
        # max(S[S_GYR_MAX], |g0|, |g1|, |g2|), written out
        a0, a1, a2 = abs(gyr[0]), abs(gyr[1]), abs(gyr[2])
        m = S[S_GYR_MAX]
        m = a0 if a0 > m else m
        m = a1 if a1 > m else m
        m = a2 if a2 > m else m
        S[S_GYR_MAX] = m
        half = 0.5 * lo
        if S[S_GPREV_INIT] != 0.0 and (a0 > half or a1 > half or a2 > half):
            for i, a in ((0, a0), (1, a1), (2, a2)):
                r = 0.0
                if a > half:
                    rel = abs(gyr[i] - S[S_GPREV + i]) / a
                    held = rise = 0.0  # (each is 0 outside its branch: the smoothsteps' ends)
                    if rel < 1.4 * CLIP_REPEAT:
                        held = 1.0 - _smooth(rel, 0.7 * CLIP_REPEAT, 1.4 * CLIP_REPEAT)
                        held *= _smooth(a, (1.0 - 2.0 * CLIP_LEVEL) * m, (1.0 - CLIP_LEVEL) * m)
                    elif rel > 0.25 * CLIP_SLEW:
                        rise = _smooth(rel, 0.25 * CLIP_SLEW, CLIP_SLEW)
                    # held at the extreme: one more sample of evidence if the plateau began with a rise
                    r = S[S_CLIP + i]
                    r = _smooth(a, half, lo) * (held * (r + (1.0 if 1.0 < r else r)) + (1.0 - held) * rise)
                S[S_CLIP + i] = r
                if r > CLIP_HELD - 1.0:  # (max(w, the smoothstep), which is 0 up to there)
                    sm = _smooth(r, CLIP_HELD - 1.0, CLIP_HELD)
                    w = sm if sm > w else w
        else:
            # no previous sample, or no component above half the clipping rate: no evidence
            S[S_CLIP], S[S_CLIP + 1], S[S_CLIP + 2] = 0.0, 0.0, 0.0
    else:
        S[S_CLIP], S[S_CLIP + 1], S[S_CLIP + 2] = 0.0, 0.0, 0.0
    if w > 0.5:
        x.flags |= GYR_SATURATED
    x.w_clip = w


def _stage_predict(P, S, x):
    """Predict (eqs. 1-4): the gyroscope quaternion rate ``q_dot_w = 0.5 q * [0, w - bias]`` (with
    ``gyr_average`` the trapezoidal mean of the step's two samples); with ``correct_predicted`` the
    estimate is first moved to ``t + dt`` and the correction is made there. Continuous mode integrates
    the rate exactly (``q exp(w dt / 2)``: the Euler increment times ``tan(th) / th``).

    Sets ``q`` (the estimate the correction starts from, a tuple), ``wx, wy, wz`` (bias-corrected
    rate, rad/s), ``w2`` (its square ``wx^2 + wy^2 + wz^2``, rad^2/s^2; the later stages read it) and
    ``dw, dx, dy, dz`` (the rate still to integrate, 1/s)."""
    gyr = x.gyr
    qw = S[S_Q]
    qx = S[S_Q + 1]
    qy = S[S_Q + 2]
    qz = S[S_Q + 3]
    wx = wy = wz = w2 = 0.0
    if gyr is not None:
        g0, g1, g2 = gyr
        bx, by, bz = S[S_BIAS], S[S_BIAS + 1], S[S_BIAS + 2]
        if P[P_GYR_AVERAGE] != 0.0 and S[S_GPREV_INIT] != 0.0:
            # trapezoidal rule: the mean rate over the step from its two end samples
            wx = 0.5 * (S[S_GPREV] + g0) - bx
            wy = 0.5 * (S[S_GPREV + 1] + g1) - by
            wz = 0.5 * (S[S_GPREV + 2] + g2) - bz
        else:
            wx, wy, wz = g0 - bx, g1 - by, g2 - bz
        S[S_GPREV], S[S_GPREV + 1], S[S_GPREV + 2] = g0, g1, g2
        S[S_GPREV_INIT] = 1.0
        w2 = wx * wx + wy * wy + wz * wz
        dw = 0.5 * (-qx * wx - qy * wy - qz * wz)
        dx = 0.5 * (qw * wx + qy * wz - qz * wy)
        dy = 0.5 * (qw * wy - qx * wz + qz * wx)
        dz = 0.5 * (qw * wz + qx * wy - qy * wx)
        dt = x.dt
        if x.cont:
            # continuous mode: the exact rotation of the step's rate, exp(w dt / 2) (the Euler step
            # turns by 2 atan(|w| dt / 2), short by |w|^3 dt^3 / 12: 0.12 deg/s at 360 deg/s and
            # 100 Hz); bounded at a half-angle of 1 rad a step
            th = 0.5 * math.sqrt(w2) * dt
            if th > 0.0:
                kk = math.tan(1.0 if 1.0 < th else th) / th
                dw *= kk
                dx *= kk
                dy *= kk
                dz *= kk
        if P[P_PREDICT_FIRST] != 0.0:
            # compare the readings of t + dt with the gyroscope's prediction for t + dt
            pw = qw + dw * dt
            px = qx + dx * dt
            py = qy + dy * dt
            pz = qz + dz * dt
            n = math.sqrt(pw * pw + px * px + py * py + pz * pz)
            if n > _TINY and n < _INF:
                qw = pw / n
                qx = px / n
                qy = py / n
                qz = pz / n
            dw = dx = dy = dz = 0.0
    else:
        dw = dx = dy = dz = 0.0
        S[S_GPREV_INIT] = 0.0
    x.q = (qw, qx, qy, qz)
    x.wx, x.wy, x.wz = wx, wy, wz
    x.w2 = w2
    x.dw = dw
    x.dx = dx
    x.dy = dy
    x.dz = dz


def _stage_inclination(P, S, x):
    """Inclination reading (docs/ahf.md, "Extensions beyond the paper": accelerometer low-pass in the
    earth frame): the accelerometer, or with ``acc_tau > 0`` its two-stage low-pass in the estimated
    earth frame (where linear accelerations that come and go average out) turned back into the body
    frame, with a raw reading that agrees with the prediction used as it is.

    Sets ``ag`` (unit up vector for the correction, or None), ``lp_on``, ``lp_norm`` (the low-pass's
    norm, m/s^2), ``fa`` (predicted up, body frame), ``w_acc`` (its weight), ``lpv``, ``w_lp``
    (continuous: the low-passed up and its weight before any blending, or None and 0)."""
    acc = x.acc
    ah = x.ah
    q = x.q
    g0 = x.g0
    cont = x.cont
    reject = x.reject
    qw, qx, qy, qz = q
    ag = ah if x.acc_use else None
    lp_on = P[P_ACC_TAU] > 0.0
    lp_norm = 0.0
    # predict(q, _UP), written out for Up (0, 0, 1), the same values: with q finite (and its squares'
    # sum far from overflow, so every row's other terms are finite) the products by Up's zeros are
    # zeros, and each component is its third term plus zeros, itself unless that term is 0 (then,
    # or with q not finite, the long way)
    ww, xx, yy, zz = qw * qw, qx * qx, qy * qy, qz * qz
    f0 = 2.0 * (qx * qz - qw * qy)
    f1 = 2.0 * (qy * qz + qw * qx)
    f2 = ww - xx - yy + zz
    if f0 != 0.0 and f1 != 0.0 and f2 != 0.0 and ww + xx + yy + zz < 1e300:
        fa = (f0, f1, f2)
    else:
        fa = predict(q, _UP)
    w_acc = 1.0 if x.acc_use else 0.0
    lpv = None
    w_lp = 0.0
    if lp_on:
        if acc is not None:
            # _rotate(q, acc), written out (this runs every sample): the reading in the earth frame
            v0, v1, v2 = acc
            tx = 2.0 * (qy * v2 - qz * v1)
            ty = 2.0 * (qz * v0 - qx * v2)
            tz = 2.0 * (qx * v1 - qy * v0)
            ex = v0 + qw * tx + (qy * tz - qz * ty)
            ey = v1 + qw * ty + (qz * tx - qx * tz)
            ez = v2 + qw * tz + (qx * ty - qy * tx)
            if S[S_AE_INIT] == 0.0:
                b0, b1, b2 = ex, ey, ez
                S[S_AE], S[S_AE + 1], S[S_AE + 2] = ex, ey, ez
                S[S_AE2], S[S_AE2 + 1], S[S_AE2 + 2] = ex, ey, ez
                S[S_AE_INIT] = 1.0
                S[S_START_T] = x.dt
            else:
                # two first-order stages of acc_tau / 2 each: the same lag as one of acc_tau for a
                # slow drift, but a swing's linear acceleration attenuated with the square of frequency
                dt, tau = x.dt, P[P_ACC_TAU]
                k = k_stage = 2.0 * dt / tau
                if cont and P[P_START_MEAN] != 0.0 and S[S_START_T] < tau:
                    # until acc_tau of readings are in it, the mean of all of them (VQF's filter
                    # start): a first reading taken in motion does not outweigh the ones after it
                    t = S[S_START_T] + dt
                    S[S_START_T] = t
                    u = dt / t
                    k = u if u > k else k
                k = k if k < 1.0 else 1.0
                a0, a1, a2 = S[S_AE], S[S_AE + 1], S[S_AE + 2]
                a0 += k * (ex - a0)
                a1 += k * (ey - a1)
                a2 += k * (ez - a2)
                b0, b1, b2 = S[S_AE2], S[S_AE2 + 1], S[S_AE2 + 2]
                b0 += k * (a0 - b0)
                b1 += k * (a1 - b1)
                b2 += k * (a2 - b2)
                S[S_AE], S[S_AE + 1], S[S_AE + 2] = a0, a1, a2
                S[S_AE2], S[S_AE2 + 1], S[S_AE2 + 2] = b0, b1, b2
                if cont and P[P_INCL_STAGE] > 0.0:
                    _incl_error_lows(P, S, x, k_stage, a0, a1, a2, b0, b1, b2)
        else:
            b0, b1, b2 = S[S_AE2], S[S_AE2 + 1], S[S_AE2 + 2]
        ag = None
        w_acc = 0.0
        if S[S_AE_INIT] != 0.0:
            # (b0, b1, b2: the second stage, as the state holds it now)
            # _rotate((qw, -qx, -qy, -qz), (b0, b1, b2)), written out: the stage in the body frame
            # (the conjugate's negations taken into the products: (-u) v - (-w) z is w z - u v exactly)
            tx = 2.0 * (qz * b1 - qy * b2)
            ty = 2.0 * (qx * b2 - qz * b0)
            tz = 2.0 * (qy * b0 - qx * b1)
            bx = b0 + qw * tx + (qz * ty - qy * tz)
            by = b1 + qw * ty + (qx * tz - qz * tx)
            bz = b2 + qw * tz + (qy * tx - qx * ty)
            n = math.sqrt(bx * bx + by * by + bz * bz)
            lp_norm = n
            if cont:
                if n > _TINY:
                    ag = lpv = (bx / n, by / n, bz / n)
                    tol = P[P_ACC_TOL]
                    if reject:
                        e, h = abs(n / g0 - 1.0), 0.5 * tol
                        w_acc = w_lp = 1.0 - (_smooth(e, h, tol) if e > h else 0.0)
                    else:
                        w_acc = w_lp = 1.0
            elif n > _TINY and (not reject or abs(n - g0) <= P[P_ACC_TOL] * g0):
                ag = (bx / n, by / n, bz / n)
                w_acc = 1.0
        if cont:
            w_raw = x.w_raw
            if acc is not None and w_raw > 0.0:
                # an undisturbed reading that agrees with the prediction is used as it is (no lag; a
                # push that is never undone is not followed), blended in smoothly by norm and angle
                # (in the recovery phase the undisturbed reading is trusted: the low-pass lags)
                # _angle(fa, ah), written out (this runs every sample)
                f0, f1, f2 = fa
                h0, h1, h2 = ah
                cx, cy, cz = f1 * h2 - f2 * h1, f2 * h0 - f0 * h2, f0 * h1 - f1 * h0
                x.fa_ah = fa_ah = math.atan2(math.sqrt(cx * cx + cy * cy + cz * cz), f0 * h0 + f1 * h1 + f2 * h2)
                cone = P[P_ACC_CONE_CONT]
                h = 0.5 * cone
                u = 1.0 - (_smooth(fa_ah, h, cone) if fa_ah > h else 0.0)
                boost = S[S_BOOST] if P[P_RECOVERY_SPLIT] == 0.0 else S[S_BOOST_INCL]
                wr = w_raw * (boost if boost > u else u)  # max(u, boost)
                if wr > 0.0:
                    if ag is None:
                        ag = ah
                    else:
                        g0_, g1_, g2_ = ag
                        vx = g0_ + wr * (ah[0] - g0_)
                        vy = g1_ + wr * (ah[1] - g1_)
                        vz = g2_ + wr * (ah[2] - g2_)
                        n = math.sqrt(vx * vx + vy * vy + vz * vz)
                        if n > _TINY:
                            ag = (vx / n, vy / n, vz / n)
                    w_acc = wr + (1.0 - wr) * w_acc
        elif x.acc_use and _angle(fa, ah) < P[P_ACC_CONE]:
            # an undisturbed reading that agrees with the prediction is used as it is: no lag, and a
            # push that is never undone (which the low-pass cannot average out) is not followed
            ag = ah
            w_acc = 1.0
    elif cont and acc is not None:
        w_acc = x.w_raw
    S[S_ACC_W] = w_acc
    x.ag = ag
    x.lp_on = lp_on
    x.lp_norm = lp_norm
    x.fa = fa
    x.w_acc = w_acc
    x.lpv = lpv
    x.w_lp = w_lp


def _incl_error_lows(P, S, x, k, a0, a1, a2, b0, b1, b2):
    """The inclination reading's error and the gyroscope's drift as the inclination time constant
    weighs them (continuous mode, ``incl_stage_angle``): the squared angle between the earth-frame
    low-pass's two stages (what of a linear acceleration passes the first stage, so reaches the
    output) and the squared bias-corrected rate, each low-passed with one stage's time constant
    ``acc_tau / 2``. ``k``: ``2 dt / acc_tau`` (the caller's); ``a0..a2``, ``b0..b2``: the two stages
    (the state's, just updated)."""
    # _angle(a, b), written out (this runs every sample)
    cx, cy, cz = a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0
    d = math.atan2(math.sqrt(cx * cx + cy * cy + cz * cz), a0 * b0 + a1 * b1 + a2 * b2)
    k = k if k < 1.0 else 1.0
    S[S_STAGE2_LP] += k * (d * d - S[S_STAGE2_LP])
    S[S_INCL_RATE2_LP] += k * (x.w2 - S[S_INCL_RATE2_LP])


def _incl_time_constant(P, S, w_gait):
    """The inclination time constant, s (continuous mode): ``incl_tau``, and with ``incl_stage_angle``
    a Kalman filter's, ``sqrt(measurement error / drift)``: ``incl_tau`` times
    ``sqrt((1 + LP(stage angle^2) / incl_stage_angle^2) / (1 + LP(|w|^2) / bias_motion_rate^2))``,
    between ``incl_tau`` and ``acc_tau`` (no longer than the low-pass it follows); with ``incl_drift``
    the drift term's ``LP(|w|^2) / bias_motion_rate^2`` at most the correction's measured mean rate
    squared over ``(incl_stage_angle / mag_tau_max)^2`` (:func:`_incl_drift`); with
    ``gait_incl_time`` at least ``w gait_incl_time / (1 + LP(|w|^2) / bias_motion_rate^2)``, ``w``
    the gait weight ``w_gait`` (:func:`_gait_weight`, the caller's)."""
    ti = P[P_INCL_TAU]
    c, tau = P[P_INCL_STAGE], P[P_ACC_TAU]
    if c > 0.0 and tau > 0.0:
        f = 1.0 + S[S_STAGE2_LP] / (c * c)
        w0 = P[P_BIAS_MOTION_RATE]
        d0 = P[P_INCL_DRIFT]
        if w0 > 0.0:
            r = S[S_INCL_RATE2_LP] / (w0 * w0)
            if d0 > 0.0:
                # (incl_drift) the drift measured, as far as the rate allows it: the mean rate of the
                # correction over mag_tau_max (the part of the gyroscope's error that does not cancel),
                # at most the rate's term (a mean correction beyond it is the reading's own error)
                t = S[S_INCL_DRIFT_T]
                e, n = S[S_INCL_DRIFT], S[S_INCL_DRIFT + 1]
                m = (e * e + n * n) / (t * t * d0 * d0) if t > 0.0 else 0.0
                r = m if m < r else r
            f = f / (1.0 + r)
        # min(max(ti, ti sqrt(f)), max(ti, acc_tau)), written out
        u = ti * math.sqrt(f)
        u = u if u > ti else ti
        tau = tau if tau > ti else ti
        ti = tau if tau < u else u
    tg = P[P_GAIT_TIME]
    if tg > 0.0:
        w = w_gait
        if w > 0.0:
            # a gait's sustained accelerations (speeding up, bends) tilt the accelerometer's mean off
            # gravity for longer than acc_tau: the gyroscope carries the inclination over gait_incl_time,
            # less in fast rotation, where its scale-factor error grows (the drift term above)
            w0 = P[P_BIAS_MOTION_RATE]
            tg = w * tg
            if w0 > 0.0:
                tg = tg / (1.0 + S[S_INCL_RATE2_LP] / (w0 * w0))
            ti = tg if tg > ti else ti
    return ti


def _gait_weight(P, S):
    """``gait_incl_time``: how far the accelerometer shows a gait (0..1): the smoothstep of the RMS
    deviation of its norm from g over ``recovery_time`` (``S[S_LIN2_LP]``, kept while
    ``mag_new_time > 0``) from half of ``acc_norm_tol`` g to all of it: a body carried through space
    at a step's bounce and impacts, which can also be speeding up or turning on its path. With
    ``gait_lever`` the deviation is the part the rotation cannot make: its mean square less
    ``gait_lever^2`` times the low-passed ``|w|^4`` (``S[S_GAIT_W4]``), the centripetal ``|w|^2 r``
    of a sensor turned on the longest lever a hand or a limb gives it."""
    tl = P[P_ACC_TOL] * P[P_GRAVITY]
    h = 0.5 * tl
    lever = P[P_GAIT_LEVER]
    if lever > 0.0:
        # (gait_lever) a body carried through space, not a sensor turned
        e2 = S[S_LIN2_LP] - lever * lever * S[S_GAIT_W4]
        if not e2 > h * h:
            return 0.0
        e = math.sqrt(e2)
    else:
        e = math.sqrt(S[S_LIN2_LP])
    return _smooth(e, h, tl) if e > h else 0.0


def _stage_errors_weights(P, S, x):
    """Errors and weights (eqs. 21-23; per sensor: docs/ahf.md "Continuous mode"): the accelerometer
    and magnetometer errors (against the estimate, or with ``lambda_errors="reference"`` against g and the
    field reference), the heading error about Up, in continuous mode the earth-frame low-pass of the
    field direction, the field's consistency weight and its inconsistency with the rotation (the
    low-passed normalised innovation ``S[S_MAG_INCONS]``), and lambda (with ``continuous`` also the
    accelerometer's own ``lambda_acc``). Every valid sensor counts, rejected or not: lambda falls
    while they disagree with the estimate.

    Sets ``heading_err`` (rad), ``h_lp``, ``dev_m``, ``have_mlp`` (continuous: heading of the field
    low-pass, the current field's angle from it, whether it has a heading), ``z_m`` (field
    reference, earth frame, unit; None without field and reference), ``lam``; updates ``w_mag``."""
    acc = x.acc
    mag = x.mag
    q = x.q
    mh = x.mh
    dt = x.dt
    cont = x.cont
    acc_err = mag_err = 0.0
    by_estimate = P[P_LAM_SOURCE] == 0.0
    if acc is not None:
        if by_estimate:
            acc_err = _cross_l1(x.fa, x.ag if x.ag is not None else x.ah)
        else:
            acc_err = abs((x.lp_norm if x.lp_on else x.an) / x.g0 - 1.0)
    heading_err = 0.0
    h_lp = dev_m = 0.0
    have_mlp = False
    z_m = None
    w_mag = x.w_mag
    if mag is not None and x.have_ref:
        up = S[S_REF_UP]
        t = 1.0 - up * up
        z_m = (0.0, math.sqrt(t if t > 0.0 else 0.0), up)
        if by_estimate:
            mag_err = _cross_l1(predict(q, z_m), mh)
        else:
            # against the reference before this sample's learning; in continuous mode (dip_after_rest)
            # the dip counts as far as a rest has been seen: before, the reference was learned from
            # the verticals of a moving start and the reading's vertical is off by as much as the dip
            # it would test (a swing: tens of degrees), so the dip is no evidence against the estimate
            # and would hold lambda at its floor, the heading's recovery with it
            dip_w = S[S_REST_SEEN] if cont and P[P_DIP_REST] != 0.0 else 1.0
            mag_err = x.norm_dev + dip_w * x.dip_dev
        if x.mag_use:
            # measured field in the earth frame, horizontal part: heading error about Up
            # (_rotate(q, mh), written out: this runs every sample)
            qw, qx, qy, qz = q
            v0, v1, v2 = mh
            tx = 2.0 * (qy * v2 - qz * v1)
            ty = 2.0 * (qz * v0 - qx * v2)
            tz = 2.0 * (qx * v1 - qy * v0)
            ex = v0 + qw * tx + (qy * tz - qz * ty)
            ey = v1 + qw * ty + (qz * tx - qx * tz)
            ez = v2 + qw * tz + (qx * ty - qy * tx)
            if ex * ex + ey * ey > 1e-12:
                heading_err = math.atan2(ex, ey)
            if cont:
                # the measured field direction in the estimated earth frame, low-passed over
                # recovery_tau / 3: a heading error that persists shows as its heading, a field that
                # moves (a magnet on the sensor turning with it, a field changing in place) as the
                # distance of the current direction from it
                km = 3.0 * dt / P[P_RECOVERY_TAU]
                km = km if km < 1.0 else 1.0
                if S[S_MAG_E_INIT] == 0.0:
                    e0, e1, e2 = ex, ey, ez
                    S[S_MAG_E_INIT] = 1.0
                else:
                    e0, e1, e2 = S[S_MAG_E], S[S_MAG_E + 1], S[S_MAG_E + 2]
                    e0 += km * (ex - e0)
                    e1 += km * (ey - e1)
                    e2 += km * (ez - e2)
                S[S_MAG_E], S[S_MAG_E + 1], S[S_MAG_E + 2] = e0, e1, e2
                # _angle((e0, e1, e2), (ex, ey, ez)), written out (this runs every sample)
                cx, cy, cz = e1 * ez - e2 * ey, e2 * ex - e0 * ez, e0 * ey - e1 * ex
                dev_m = math.atan2(math.sqrt(cx * cx + cy * cy + cz * cz), e0 * ex + e1 * ey + e2 * ez)
                c = P[P_MAG_INCONS]
                if c > 0.0:
                    # the field's inconsistency with the rotation: its distance from that low-pass
                    # (which the gyroscope carries) over what the noise and the rotation's timing
                    # (|w| mag_timing) explain, squared and low-passed alike (a normalised innovation)
                    r2 = S[S_RATE2_LP]
                    S[S_RATE2_LP] = r2 = r2 + km * (x.w2 - r2)
                    mt = P[P_MAG_TIMING]
                    kc = km
                    if P[P_CLIP_RECOVERY] != 0.0:
                        # (clip_recovery: not what the rotation a clip lost explains; max(clip
                        # weight, clip share) written out)
                        u = 1.0 if x.gyr_saturated else x.w_clip
                        u = S[S_CLIP_U] if S[S_CLIP_U] > u else u
                        if u > 0.0:
                            kc = km * (1.0 - u)
                    S[S_MAG_INCONS] += kc * (dev_m * dev_m / (c * c + r2 * mt * mt) - S[S_MAG_INCONS])
                if e0 * e0 + e1 * e1 > 1e-12:
                    h_lp = math.atan2(e0, e1)
                    have_mlp = True
                c = P[P_MAG_CONSIST]
                if c > 0.0:
                    w_mag *= 1.0 - _smooth(dev_m, 0.5 * c, c)
    S[S_ACC_ERR] = acc_err
    S[S_MAG_ERR] = mag_err
    S[S_MAG_W] = w_mag

    if acc is not None or (mag is not None and x.have_ref):
        used_err = acc_err + mag_err
        # eq. 21 read as a low-pass of the scaled errors: E = s E + (1 - s) G (sum |e|)
        # (pow(s, 1) is s: at the nominal step the call is skipped, as the compiled twin skips it)
        steps = dt * P[P_RATE]
        s = P[P_LAM_SMOOTH] if steps == 1.0 else math.pow(P[P_LAM_SMOOTH], steps)
        gain = (1.0 - s) * P[P_LAM_GAIN]
        lmin, lmax = P[P_LAM_MIN], P[P_LAM_MAX]
        S[S_ERR_LP] = e = s * S[S_ERR_LP] + gain * used_err
        # max(lambda_min, min(lambda_max, lambda_max - E)), written out
        lam = lmax - e
        lam = lam if lam < lmax else lmax
        S[S_LAMBDA] = lam = lam if lam > lmin else lmin
        if cont:
            # the accelerometer's own lambda: a magnetic disturbance never slows the inclination
            S[S_ERR_LP_A] = e = s * S[S_ERR_LP_A] + gain * acc_err
            u = lmax - e
            u = u if u < lmax else lmax
            S[S_LAMBDA_A] = u if u > lmin else lmin
    else:
        lam = S[S_LAMBDA]
    x.heading_err = heading_err
    x.h_lp = h_lp
    x.dev_m = dev_m
    x.have_mlp = have_mlp
    x.z_m = z_m
    x.w_mag = w_mag
    x.lam = lam


def _stage_direction(P, S, x):
    """Gauss-Newton direction (eqs. 5-12): ``nabla = (J^T J + d I)^-1 J^T eps`` of the weighted
    error of the inclination reading (and, unless the heading is corrected on its own, the field)
    at the estimate ``q``.

    Sets ``nabla`` (a list (4,), or None when no sensor contributes or the system is singular)."""
    rho_a, rho_m = P[P_RHO_A], P[P_RHO_M]
    acc_rows = x.ag is not None and rho_a > 0.0
    mag_rows = x.mag_use and rho_m > 0.0 and P[P_DECOUPLE] == 0.0 and not x.cont
    # (the accelerometer's prediction at q is the inclination reading's fa)
    if acc_rows and mag_rows:
        x.nabla = gauss_newton_direction(x.q, (_UP, x.z_m), (x.ag, x.mh), (rho_a, rho_m), P[P_DAMPING],
                                         (x.fa, None))
    elif acc_rows:
        x.nabla = _direction_one(x.q, _UP, x.ag, rho_a, P[P_DAMPING], x.fa)
    elif mag_rows:
        x.nabla = _direction_one(x.q, x.z_m, x.mh, rho_m, P[P_DAMPING])
    else:
        x.nabla = None


#: a recovery level below this is 0: the boost 1 + b (gain - 1) is then 1 to a few ulps, and the
#: decay would otherwise end in subnormal numbers (about 2e-322, stuck there by rounding)
_LEVEL_FLOOR = 1e-15


def _stage_recovery_level(P, S, x):
    """Recovery level (continuous mode; docs/ahf.md "Continuous mode", x-io Fusion's recovery): a
    persistent large disagreement (the low-passed measurement far from the prediction while the
    current reading agrees with the low-pass: a state error, not a push or a passing field), or a
    saturated gyroscope, raises the level at once; it decays with ``recovery_tau / 3``.

    A level's rule: it follows a rise of its measure ``far`` at once (the measure is a low-pass
    already) and decays toward it with ``recovery_tau`` / 3; 0 below ``_LEVEL_FLOOR``. With
    ``recovery_split`` the inclination has its own level, by the rule on its own evidence: the
    accelerometer's disagreement, a saturated or clipped gyroscope and the field's disagreement only
    by :func:`_rate_share` (a field whose heading is off says the heading is wrong; the tilt only as
    far as the gyroscope can have lost tilt too); held by the accelerometer's disagreement and the
    field's by that share.

    Sets ``boost`` (the correction's rate factor, 1 to ``recovery_gain``) and ``boost_incl`` (the
    inclination's: ``boost``, or with ``recovery_split`` its own level's)."""
    fa = x.fa
    ah = x.ah
    w_raw = x.w_raw
    lpv = x.lpv
    far = 0.0
    hi = P[P_RECOVERY_ANGLE]
    lo = hi / 3.0
    if x.acc is not None and w_raw > 0.0:
        if lpv is not None:
            # _angle(fa, lpv), written out (this runs every sample)
            f0, f1, f2 = fa
            l0, l1, l2 = lpv
            cx, cy, cz = f1 * l2 - f2 * l1, f2 * l0 - f0 * l2, f0 * l1 - f1 * l0
            a = math.atan2(math.sqrt(cx * cx + cy * cy + cz * cz), f0 * l0 + f1 * l1 + f2 * l2)
            fr = w_raw * x.w_lp * (_smooth(a, lo, hi) if a > lo else 0.0)
            if fr != 0.0:  # (the reading's angle to the low-pass matters only then: most samples skip it)
                fr = fr * (1.0 - _smooth(_angle(ah, lpv), hi, 3.0 * hi))
        else:
            fr = w_raw * _smooth(_angle(fa, ah), lo, hi)
        far = fr if fr > far else far  # (each max(far, v) written out)
    split = P[P_RECOVERY_SPLIT] != 0.0
    far_i = far  # (recovery_split) the inclination's own measure
    if x.have_mlp:
        # (not while the field has recently been off its reference: a field just accepted as new
        # may carry a magnet's offset, and is followed at the normal rate only)
        a = abs(x.h_lp)
        lo_m, hi_m = lo, hi
        if a > lo and P[P_RECOVERY_TILT] != 0.0:
            # (recovery_tilt) the tilt's image in the field's heading, an independent error, widens
            # both thresholds in quadrature
            t = _tilt_shift(P, S)
            lo_m = math.sqrt(lo * lo + t * t)
            hi_m = math.sqrt(hi * hi + t * t)
        if a > lo_m:  # (else the smoothstep is 0: the product is 0 or NaN and raises neither level)
            d = x.dev_m
            v = ((x.w_mag * (1.0 - S[S_MAG_DIST]) * _smooth(a, lo_m, hi_m))
                 * (1.0 - (_smooth(d, lo, hi) if d > lo else 0.0)))
            far = v if v > far else far
            if split:
                share = _rate_share(P, S)
                v = v * share
                far_i = v if v > far_i else far_i
    if x.gyr_saturated:
        # the rate integrated was short of the true one by an unknown amount: the orientation is
        # wrong by as much, and the measurements are the only way back
        far = far_i = 1.0
    # the same, seen from the data (a reading held at its clipped value)
    v = x.w_clip
    far = v if v > far else far
    far_i = v if v > far_i else far_i
    hold_i = 0.0
    b = S[S_BOOST]
    if P[P_RECOVERY_HOLD] != 0.0 and b > 0.0:
        # a recovery lasts while the current readings still disagree with the estimate (a state
        # error is removed when they agree, not after a set time): their disagreement holds the
        # level where it is; scaled by the level, it never starts a recovery
        hold = 0.0
        if x.acc is not None and w_raw > 0.0:
            a = x.fa_ah if x.fa_ah >= 0.0 else _angle(fa, ah)
            hold = w_raw * (_smooth(a, lo, hi) if a > lo else 0.0)
        hold_i = hold
        if x.mag_use:
            a = abs(x.heading_err)
            v = x.w_mag * (1.0 - S[S_MAG_DIST]) * (_smooth(a, lo, hi) if a > lo else 0.0)
            hold = v if v > hold else hold
            if split:
                v = v * _rate_share(P, S)
                hold_i = v if v > hold_i else hold_i
        v = b * hold
        far = v if v > far else far
    # the level's rule (each level's written out: this runs every sample)
    dt = x.dt
    if far < b:
        k = 3.0 * dt / P[P_RECOVERY_TAU]
        b += (k if k < 1.0 else 1.0) * (far - b)
    else:
        b = far
    b = 0.0 if b < _LEVEL_FLOOR else b
    S[S_BOOST] = b
    if b > 0.5:
        x.flags |= ACC_RECOVERY
    x.boost = x.boost_incl = 1.0 + b * (P[P_RECOVERY_GAIN] - 1.0)
    if split:
        # (recovery_split) the inclination's level on its own evidence
        b = S[S_BOOST_INCL]
        v = b * hold_i
        far = v if v > far_i else far_i
        if far < b:
            k = 3.0 * dt / P[P_RECOVERY_TAU]
            b += (k if k < 1.0 else 1.0) * (far - b)
        else:
            b = far
        b = 0.0 if b < _LEVEL_FLOOR else b
        S[S_BOOST_INCL] = b
        x.boost_incl = 1.0 + b * (P[P_RECOVERY_GAIN] - 1.0)


def _tilt_shift(P, S):
    """``recovery_tilt``: how far the field's heading offset can be the tilt's, rad: ``tan(dip)``
    (of the field's reference) times the tilt about north the accelerometer's correction made (which
    the gyroscope did not see) over a recovery's time, ``S_ACC_ROT``, less the part a steady rate
    makes in that time, ``recovery_tau / mag_tau_max`` times ``S_ACC_ROT_SLOW`` (a correction that
    goes on at the same rate removes the gyroscope's drift, a tilt error it keeps making, and moves
    no vertical). The field's recovery thresholds are widened by it in quadrature (an independent
    error)."""
    u = S[S_REF_UP]
    c = 1.0 - u * u
    c = c if c > 1e-6 else 1e-6
    v = S[S_ACC_ROT]
    t = P[P_MAG_TAU_MAX]
    if t > P[P_RECOVERY_TAU]:
        v = v - P[P_RECOVERY_TAU] / t * S[S_ACC_ROT_SLOW]
    return abs(v) * abs(u) / math.sqrt(c)


def _rate_share(P, S):
    """``recovery_split``: how far a heading error the field shows is a tilt error too: the
    gyroscope's tilt drift, ``LP(|w|^2) / (LP(|w|^2) + bias_motion_rate^2)`` (the rate term of the
    inclination time constant; 1 without ``bias_motion_rate``, 0 while the rate's low-pass is 0), or
    the clip's share of the recovery level ``S_CLIP_U`` (a clip loses rotation about any axis),
    the larger."""
    r = S[S_INCL_RATE2_LP]
    w0 = P[P_BIAS_MOTION_RATE]
    r = r / (r + w0 * w0) if r > 0.0 else 0.0
    u = S[S_CLIP_U]
    return u if u > r else r


def _stage_clip_recovery(P, S, x):
    """After a clipped gyroscope (continuous mode, ``clip_recovery``; docs/ahf.md "Continuous mode"):
    the rotation the clip lost is unknown, so the heading is not known better than the fields read
    since, and they measure it only as far as the inclination is right (a tilt error ``e`` moves the
    field's heading by up to ``e tan(dip)``). ``S_CLIP_U``, the clip's share of the recovery level,
    is set by a clipped sample and follows the level down (so it decays as the readings agree
    again); ``S_CLIP_H`` is it times the raw accelerometer's agreement with the predicted vertical
    (the weight of the inclination stage's agreement cone, ``acc_agree_angle``); ``S_CLIP_T`` counts
    the field readings since the clip (seconds, by the field's weight and that agreement), restarted
    by a clipped sample, 0 while no clip is under way."""
    # how far this sample's gyroscope is clipped: 1 at a known full scale, else the evidence seen
    # from the data
    w = 1.0 if x.gyr_saturated else x.w_clip
    u = S[S_CLIP_U]
    if u == 0.0 and w == 0.0:
        # no clip under way (most samples): nothing to measure; the next one starts from T = 0
        S[S_CLIP_T] = S[S_CLIP_H] = 0.0
        return
    b = S[S_BOOST]
    u = b if b < u else u
    S[S_CLIP_U] = u = w if w > u else u
    g = 0.0
    if x.fa_ah >= 0.0:  # (an undisturbed accelerometer reading: its angle to the prediction)
        cone = P[P_ACC_CONE_CONT]
        h = 0.5 * cone
        g = x.w_raw * (1.0 - (_smooth(x.fa_ah, h, cone) if x.fa_ah > h else 0.0))
    S[S_CLIP_H] = u * g
    t = (1.0 - w) * S[S_CLIP_T]
    if x.mag_use:
        t += g * x.w_mag * x.dt
    S[S_CLIP_T] = t


def _clip_heading(P, S, x, tau, th, step):
    """``clip_recovery``: the heading time constant ``tau`` (s) shortened toward ``boost S_CLIP_T``
    (the running mean of the fields read since the clip), and the eq. 20 rate bound ``th`` (rad this
    sample) lifted toward the whole ``step`` (the heading error times the field's weight), both by
    ``S_CLIP_H``: a bound on the rate is no guard when the error is known to be the lost rotation.

    ``clip_heading_mix``: ``S_CLIP_H`` is the weight of the hypothesis that the clip lost the heading,
    so the correction is the two hypotheses' corrections mixed by it: the share of the error taken
    this sample, ``boost dt / tau`` (at most 1), is ``(1 - H)`` times the time constant's plus ``H``
    times the running mean's; returned as the time constant that takes that share. Without it the
    time constants are mixed, and the share follows ``(1 - H) tau``, the field's norm blend of one
    reading, until ``H`` is 1."""
    u = S[S_CLIP_H]
    m = x.boost * S[S_CLIP_T]
    if m < tau:
        if P[P_CLIP_MIX] != 0.0:
            bd = x.boost * x.dt
            kn = bd / tau if bd < tau else 1.0
            kc = bd / m if bd < m else 1.0
            tau = bd / (kn + u * (kc - kn))
        else:
            tau = tau - u * (tau - m)
    if step > th:
        th = th + u * (step - th)
    return tau, th


def _clip_inclination(S, x, bound, step):
    """``clip_recovery``: the eq. 20 rate bound ``bound`` of the inclination step lifted toward the
    time constant's ``step`` (the step to the measurement over ``incl_tau / boost``) by the clip's
    share ``S_CLIP_U`` times the raw reading's norm weight (an undisturbed reading measures the
    vertical the lost rotation moved)."""
    return bound + S[S_CLIP_U] * x.w_raw * (step - bound)


def _incl_drift(P, S, x, cw, cx, cy, cz):
    """``incl_drift``: the leaky sums over ``mag_tau_max`` of the inclination correction's
    rotation about the estimated earth frame's east and north (``-2 vec(c q^-1)``'s horizontal part,
    as recovery_tilt reads its north part) and of the time, so the sums over the time are the
    correction's mean rate: a correction that follows the reading's noise or a swing's acceleration
    back and forth sums to nothing, one that keeps removing the gyroscope's drift (an unknown bias,
    a scale or cross-axis error that a motion does not undo) to that drift. Counted always: what the
    correction removes before a rest or after a clip is the gyroscope's error too."""
    qw, qx, qy, qz = x.q
    re = 2.0 * (cw * qx - qw * cx + cy * qz - cz * qy)
    rn = 2.0 * (cw * qy - qw * cy + cz * qx - cx * qz)
    dt = x.dt
    k = dt / P[P_MAG_TAU_MAX]
    k = k if k < 1.0 else 1.0
    S[S_INCL_DRIFT] += re - k * S[S_INCL_DRIFT]
    S[S_INCL_DRIFT + 1] += rn - k * S[S_INCL_DRIFT + 1]
    S[S_INCL_DRIFT_T] += dt - k * S[S_INCL_DRIFT_T]


def _stage_correction_continuous(P, S, x):
    """Correction, continuous mode (eqs. 19-20 with per-sensor weights): the inclination along the
    normalised Gauss-Newton direction at ``gain * lambda_acc * boost * w_acc`` (``boost_incl`` with
    ``recovery_split``), with ``incl_tau`` at
    most ``w_acc`` times the step to the measurement over ``incl_tau / boost`` (bounded by the step
    to the measurement with ``limit_step``), the heading as a rotation about earth Up at most the
    eq. 20 rate and at most ``heading_err / tau`` (``tau`` from ``mag_tau_clean`` in a field whose
    norm is at its reference to ``mag_tau`` in one slightly off it, lengthened up to ``mag_tau_max`` when
    such a field also moves against the rotation, to ``bias_rest_tau`` at rest).

    Sets ``cw, cx, cy, cz`` (the correction, subtracted from the integrated estimate), ``gn`` (the
    direction's norm; above _TINY when a correction was applied), ``k`` (step / gn), ``hw, hx, hy, hz``
    (the heading's part of the correction), ``off`` (the field's norm blend, 0 at its reference) and
    ``w_gait`` (the gait weight, 0 without ``gait_incl_time``)."""
    # (the gait weight once a sample for the time constant and the bias learning: the state it reads
    # is not written between them)
    x.w_gait = w_gait = _gait_weight(P, S) if P[P_GAIT_TIME] > 0.0 else 0.0
    nabla = x.nabla
    dt = x.dt
    boost = x.boost_incl
    w_mag = x.w_mag
    qw, qx, qy, qz = x.q
    rho_a, rho_m = P[P_RHO_A], P[P_RHO_M]
    rmax = rho_m if rho_m > rho_a else rho_a  # max(rho_a, rho_m) (min and max written out below)
    cw = cx = cy = cz = 0.0
    gn = k = 0.0
    hw = hx = hy = hz = off = 0.0
    if nabla is not None:
        n0, n1, n2, n3 = nabla
        gn = math.sqrt(n0 * n0 + n1 * n1 + n2 * n2 + n3 * n3)
    if gn > _TINY:
        w_acc = x.w_acc
        step = P[P_GAIN] * S[S_LAMBDA_A] * dt * boost * w_acc * rho_a / rmax
        if P[P_INCL_TAU] > 0.0:
            # proportional, as the heading with mag_tau: at most the step to the measurement over
            # incl_tau, so the reading's noise is averaged over incl_tau instead of followed at the
            # full rate by the sign of the error; with incl_stage_angle longer while the low-pass
            # carries a slow linear acceleration and the gyroscope turns slowly (a Kalman gain)
            ti = _incl_time_constant(P, S, w_gait)
            u = boost * dt / ti
            u = gn * (u if u < 1.0 else 1.0) * w_acc
            if S[S_CLIP_U] > 0.0 and u > step:
                step = _clip_inclination(S, x, step, u)
            step = u if u < step else step
        if P[P_LIMIT_STEP] != 0.0 and step > gn:
            step = gn
        k = step / gn
        cw = k * n0
        cx = k * n1
        cy = k * n2
        cz = k * n3
    if P[P_RECOVERY_TILT] != 0.0:
        # (recovery_tilt) the leaky sum, over a recovery's time recovery_tau (the level a field offset
        # raises lasts that long), of the inclination correction's rotation about the estimated earth
        # frame's north (the field's horizontal: a tilt about north moves the field's heading by
        # tan(dip) times it, one about east only its dip). The estimate q - c is r q with
        # r = 1 - c q^-1: the rotation vector is -2 vec(c q^-1), its north part
        # 2 (cw qy - qw cy + cz qx - cx qz). Turns that cancel within the window (a correction that
        # follows noise or a vibration back and forth) leave no tilt and sum to nothing. Counted as
        # far as the gyroscope had no error of its own to be corrected: once a rest has measured the
        # bias (S_REST_SEEN) and by 1 - max(clip weight, S_CLIP_U) (after a clip the rotation it lost
        # is unknown). Before, the correction removes the gyroscope's own error, a real tilt error
        # that leaves no image in the field's heading once removed (the field's low-pass is turned
        # with the correction). (Written out here: this runs every sample.)
        uc = 1.0 if x.gyr_saturated else x.w_clip
        cu = S[S_CLIP_U]
        uc = cu if cu > uc else uc
        rot = 2.0 * (cw * qy - qw * cy + cz * qx - cx * qz) * S[S_REST_SEEN] * (1.0 - uc)
        kr = dt / P[P_RECOVERY_TAU]
        kr = kr if kr < 1.0 else 1.0
        S[S_ACC_ROT] += rot - kr * S[S_ACC_ROT]
        tm = P[P_MAG_TAU_MAX]
        if tm > P[P_RECOVERY_TAU]:
            # the gyroscope's steady drift about north, its mean rate measured over mag_tau_max (the
            # window over which the heading's drift rate is measured)
            kr = dt / tm
            kr = kr if kr < 1.0 else 1.0
            S[S_ACC_ROT_SLOW] += rot - kr * S[S_ACC_ROT_SLOW]
    if P[P_INCL_DRIFT] > 0.0:
        _incl_drift(P, S, x, cw, cx, cy, cz)
    heading_err = x.heading_err
    if x.mag_use and rho_m > 0.0 and heading_err != 0.0:
        # heading: a rotation about earth Up, at most the eq. 20 rate (2 gain lambda rad/s), and
        # with mag_tau at most heading_err / mag_tau: slow when the error is small
        a = abs(heading_err)
        boost = x.boost
        th = 2.0 * P[P_GAIN] * x.lam * dt * boost * w_mag * rho_m / rmax
        # the time constant trades the field's errors (averaged over it) against the gyroscope's
        # drift (accumulated over it): a field whose norm is off its reference is off in direction
        # by a like angle, so from mag_tau_clean (norm at the reference) to mag_tau (off by a quarter
        # of mag_norm_tol, below where its weight starts to fall); at rest the sensor does not move
        # through a spatially varying field: the bias's time constant at rest
        off = _smooth(x.norm_dev, 0.0, 0.25 * P[P_MAG_NORM_TOL])
        t0 = P[P_MAG_TAU_CLEAN]
        tau_m = t0 + off * (P[P_MAG_TAU] - t0)
        c = P[P_MAG_INCONS]
        if c > 0.0:
            # a field off its reference that also moves against the rotation is averaged longer, up
            # to mag_tau_max, once a rest has measured the bias (before, a bias moves it alike); so is
            # one read in fast rotation: the normalised innovation measures the error beyond what the
            # noise and the rotation's timing explain, but the timing error (|w| mag_timing, a lagging
            # or skewed reading) is an error of the field too, so its share of the variance over the
            # noise's, LP(|w|^2) mag_timing^2 / mag_inconsistency^2, is added to it
            c2 = c * c
            mt = P[P_MAG_TIMING]
            lag = S[S_RATE2_LP] * mt * mt / c2
            tn = tau_m * (1.0 + S[S_MAG_INCONS] + lag)
            if P[P_HDG_DRIFT] == 0.0:
                tmax = P[P_MAG_TAU_MAX]
            else:
                # (heading_drift) the cap, 1 deg over the drift rate the measured drift's compensation
                # leaves (at most heading_drift_tau_max): the cap's own principle, with the rate
                # measured instead of assumed (mag_tau_max's 1 deg in 36 s); that rate is
                # _heading_drift_used(P, S)[1], written out (this runs every sample, and needs only it)
                d = S[S_HDG_RATE]
                vd = S[S_HDG_RATE_VAR] * P[P_MAG_TAU] / (2.0 * P[P_MAG_TAU_MAX])
                s = d * d + vd
                tmax = _ONE_DEG / math.sqrt((d * d * vd / s if s > 0.0 else 0.0) + P[P_HDG_FLOOR2])
            tn = tmax if tmax < tn else tn
            if P[P_HDG_FIELD_TIME] != 0.0:
                # (heading_field_time) an average is no longer than the data it holds: after a rest
                # the heading is one position's field, and what the motion has added since is the
                # time of field readings taken (weighted as used)
                u = tau_m + S[S_HDG_FIELD_T]
                tn = u if u < tn else tn
            if P[P_HDG_FIELD_SPREAD] != 0.0:
                # (heading_field_spread) that bound as far as the rest is worth one sample of the
                # field since: by the share of the field's deviation from the rest's reference that
                # scatters about its mean since the rest (v / (v + mean^2): a field varying from place
                # to place) rather than holding off it (another place), and as far as the field
                # agrees with the rotation within the norm tolerance's angle (a disturbance moves it
                # by more: the mag_weight_angle blend's factor)
                mu = S[S_SPREAD_MEAN]
                v = S[S_SPREAD_VAR]
                den = v + mu * mu
                if den > 0.0:
                    tol = P[P_MAG_NORM_TOL]
                    u = tau_m + S[S_HDG_FIELD_T]
                    u = u if u < tn else tn
                    g = 1.0 / (1.0 + S[S_MAG_INCONS] * c2 / (tol * tol))
                    tn = tn + v / den * g * (u - tn)
            tn = tn if tn > tau_m else tau_m
            tau_m = tau_m + off * S[S_REST_SEEN] * (tn - tau_m)
        if P[P_HDG_FIELD_TIME] != 0.0 or P[P_HDG_FIELD_SPREAD] != 0.0:
            # a rest holds one position: the time restarts by the rest weight, and grows by the
            # field's weight away from rest
            f = S[S_HDG_FIELD_T]
            S[S_HDG_FIELD_T] = f + (1.0 - x.w_rest) * w_mag * x.dt - x.w_rest * f
        if P[P_HDG_FIELD_SPREAD] != 0.0:
            _field_spread(S, x)
        tau_m = tau_m + x.w_rest * (P[P_BIAS_REST_TAU] - tau_m)
        if S[S_CLIP_H] > 0.0:
            tau_m, th = _clip_heading(P, S, x, tau_m, th, a * w_mag)
        if tau_m > 0.0:
            u = boost * dt / tau_m
            u = a * (u if u < 1.0 else 1.0) * w_mag
            th = u if u < th else th
        if P[P_LIMIT_STEP] != 0.0 and th > a:
            th = a
        h = -0.5 * (th if heading_err > 0.0 else -th)
        hw = h * -qz
        hx = h * -qy
        hy = h * qx
        hz = h * qw
        cw += hw
        cx += hx
        cy += hy
        cz += hz
        u = 2.0 * _TINY
        gn = u if u > gn else gn  # a correction was applied
    x.cw = cw
    x.cx = cx
    x.cy = cy
    x.cz = cz
    x.gn = gn
    x.k = k
    x.hw = hw
    x.hx = hx
    x.hy = hy
    x.hz = hz
    x.off = off


def _field_spread(S, x):
    """``heading_field_spread``: the field's norm since the last rest, its relative deviation ``r =
    |m| / ref - 1`` as a running mean and mean square about it over the time away from rest (``t <-
    t + (1 - w_rest) dt - w_rest t``, gain ``(1 - w_rest) dt / t``, at most 1: a rest restarts them)."""
    wr = x.w_rest
    t = S[S_SPREAD_T] + (1.0 - wr) * x.dt - wr * S[S_SPREAD_T]
    S[S_SPREAD_T] = t
    ref = S[S_REF_NORM]
    if t > 0.0 and ref > 0.0:
        r = x.mn / ref - 1.0
        k = (1.0 - wr) * x.dt / t
        k = k if k < 1.0 else 1.0
        mu = S[S_SPREAD_MEAN] + k * (r - S[S_SPREAD_MEAN])
        S[S_SPREAD_MEAN] = mu
        S[S_SPREAD_VAR] += k * ((r - mu) * (r - mu) - S[S_SPREAD_VAR])


def _heading_drift_used(P, S):
    """The measured heading drift rate (rad/s) as far as its evidence goes, ``d^3 / (d^2 + var(d))``,
    and the mean square rate it leaves, ``d^2 var(d) / (d^2 + var(d))``; ``var(d)`` is the spread of
    the rates over the number of independent ones its mean holds, ``2 mag_tau_max / mag_tau``."""
    d = S[S_HDG_RATE]
    vd = S[S_HDG_RATE_VAR] * P[P_MAG_TAU] / (2.0 * P[P_MAG_TAU_MAX])
    s = d * d + vd
    if not s > 0.0:
        return 0.0, 0.0
    return d * d * d / s, d * d * vd / s


def _heading_scale_used(P, S):
    """``heading_scale``: the gyroscope's scale error about Up (relative) as far as its evidence goes.

    The drift rate's residual ``r`` (the innovation low-pass's rate less its mean) is regressed on the
    low-passed rate about Up ``w`` (a scale error ``s`` adds ``s w``) and on that low-pass's rate of
    change ``w'`` (a field reading late by ``l`` adds ``-l w'``), both about their means over the
    drift's window; the priors are ``s ~ N(0, heading_scale^2)`` (the gyroscope's datasheet
    sensitivity tolerance as three sigma) and ``l ~ N(0, (3 mag_timing)^2)`` (a field read late by up
    to three times the timing figure, a 75 Hz chip read at 100 Hz with its conversion, is taken for
    what it is, not for a scale error), the noise the residual's mean square ``var(r)`` plus the
    field's own trend, 1 deg over ``mag_tau`` (the heading cap's 1 deg), over ``n = 2 mag_tau_max /
    mag_tau`` independent rates (as for the drift's mean). The posterior mean ``s`` with variance
    ``v`` is taken as ``s^3 / (s^2 + v)``."""
    t1 = P[P_MAG_TAU]
    n = 2.0 * P[P_MAG_TAU_MAX] / t1
    f = _ONE_DEG / t1
    vr = S[S_HDG_RATE_VAR] + f * f
    sc = P[P_HDG_SCALE]
    _, _, v11, v12, v22, c1, c2 = S[S_HS_MEAN:_S_HS_END]  # (the moments as one slice)
    a11 = vr / (sc * sc) + n * v11
    c1 = n * c1
    mt = 3.0 * P[P_MAG_TIMING]
    s = v = 0.0
    if mt > 0.0:
        a22 = vr / (mt * mt) + n * v22
        a12 = n * v12
        det = a11 * a22 - a12 * a12
        if det > 0.0:
            s = (a22 * c1 - a12 * n * c2) / det
            v = vr * a22 / det
    elif a11 > 0.0:
        s = c1 / a11
        v = vr / a11
    t = s * s + v
    return s * s * s / t if t > 0.0 else 0.0


_ONE_DEG = math.radians(1.0)
_PI = math.pi
_TWO_PI = 2.0 * math.pi


def _stage_heading_drift(P, S, x):
    """Heading drift (continuous mode, ``heading_drift``; docs/ahf.md "Continuous mode"): the heading
    innovation low-passed over ``mag_tau`` in the estimate's frame (turned with every heading
    correction, so its trend is the field's heading against the gyroscope's alone), the rate of that
    low-pass, softly bounded by ``heading_drift_rate`` (a field's step or wander moves it faster than
    a gyroscope drifts), averaged with its spread over ``mag_tau_max`` once a rest has measured the
    bias and as far as the field agrees with the rotation; and, away from rest, the heading turned by that rate as far as its evidence goes, so a
    drifting gyroscope is followed without following a field's constant offset. With
    ``heading_scale`` the drift is also learned in proportion to the rate about Up (a gyroscope's scale
    error), see :func:`_heading_scale_used`.

    Updates ``cw..cz``, ``hw..hz``, ``gn`` (the turn is added to the correction's heading part)."""
    qw, qx, qy, qz = x.q
    seen = S[S_REST_SEEN]
    heading_err = x.heading_err
    lp = S[S_HDG_LP]
    sc = P[P_HDG_SCALE]
    if sc > 0.0:
        # (heading_scale) the bias-corrected rate about earth Up (the body rate along the predicted
        # up the inclination stage computed, the rotation's third row), low-passed over mag_tau as
        # the innovation is, and that low-pass's rate of change
        f0, f1, f2 = x.fa
        wu = f0 * x.wx + f1 * x.wy + f2 * x.wz
        wl = S[S_HS_WLP]
        t1 = P[P_MAG_TAU]
        e = wu - wl
        dl = e / t1
        v = x.dt / t1
        S[S_HS_WLP] = wl = wl + (v if v < 1.0 else 1.0) * e
    if x.mag_use and heading_err != 0.0:
        e = heading_err - lp
        if e > _PI:
            e -= _TWO_PI
        elif e < -_PI:
            e += _TWO_PI
        t1 = P[P_MAG_TAU]
        u = e / t1
        if sc > 0.0:
            # (heading_scale) a gyroscope drifts by its bias and by its scale error times the rate: the
            # soft bound's scale in quadrature with the scale error's tolerance (three sigma, as a
            # datasheet states it) times the low-passed rate about Up
            c = P[P_HDG_RATE_MAX]
            b = 3.0 * sc * wl
            ur = u / math.sqrt(1.0 + u * u / (c * c + b * b))
        else:
            uc = u / P[P_HDG_RATE_MAX]
            ur = u / math.sqrt(1.0 + uc * uc)
        v = x.dt / t1
        lp += (v if v < 1.0 else 1.0) * e
        S[S_HDG_LP] = lp
        # as far as the field agrees with the rotation (1 / (1 + its normalised innovation)): a magnet
        # fixed to the sensor, or one the sensor moves past, turns the field's heading with the
        # motion, which is no evidence of the gyroscope's drift
        v = x.dt / P[P_MAG_TAU_MAX]
        k = (v if v < 1.0 else 1.0) * seen / (1.0 + S[S_MAG_INCONS])
        d = S[S_HDG_RATE]
        d += k * (ur - d)
        S[S_HDG_RATE] = d
        r = ur - d
        vr = S[S_HDG_RATE_VAR]
        S[S_HDG_RATE_VAR] = vr + k * (r * r - vr)
        if sc > 0.0:
            # (heading_scale) the rate's residual against the rate about Up (a scale error turns the
            # heading by it) and against that rate's change (a reading late by a time turns the
            # field's heading by that time times the rate, so the low-pass's rate by the time times the
            # low-pass's change): their moments over the drift's window, at its weight
            # (the seven entries as one slice, read and written once)
            m1, m2, v11, v12, v22, c1, c2 = S[S_HS_MEAN:_S_HS_END]
            m1 = m1 + k * (wl - m1)
            m2 = m2 + k * (dl - m2)
            d1 = wl - m1
            d2 = dl - m2
            S[S_HS_MEAN:_S_HS_END] = (m1, m2, v11 + k * (d1 * d1 - v11), v12 + k * (d1 * d2 - v12),
                                      v22 + k * (d2 * d2 - v22), c1 + k * (r * d1 - c1), c2 + k * (r * d2 - c2))
    g = seen * (1.0 - x.w_rest)
    if g > 0.0:
        # the heading turned by the drift: the innovation then changes by the measured rate
        u = _heading_drift_used(P, S)[0]
        if sc > 0.0:
            # (heading_scale) and by the scale error's part, at the rate about Up less its mean (the
            # mean's part is in the measured rate)
            u += _heading_scale_used(P, S) * (wu - S[S_HS_MEAN])
        h = -0.5 * g * u * x.dt
        if h != 0.0:
            hw, hx, hy, hz = h * -qz, h * -qy, h * qx, h * qw
            x.cw += hw
            x.cx += hx
            x.cy += hy
            x.cz += hz
            x.hw += hw
            x.hx += hx
            x.hy += hy
            x.hz += hz
            u = 2.0 * _TINY
            gn = x.gn
            x.gn = u if u > gn else gn
    # the low-pass lives in the estimate's frame: turned by the heading the correction applies
    a = lp + 2.0 * (-x.hw * qz - x.hx * qy + x.hy * qx + x.hz * qw)
    if a > _PI:
        a -= _TWO_PI
    elif a < -_PI:
        a += _TWO_PI
    S[S_HDG_LP] = a


def _stage_correction_flags(P, S, x):
    """Correction, flags mode (eqs. 19-20): the normalised direction at ``gain * lambda`` (bounded by
    the step to the measurement with ``limit_step``); with ``decouple_heading`` the heading error
    enters the direction as a rotation about earth Up instead of through the field's rows of eq. 8.

    Sets ``cw, cx, cy, cz``, ``gn``, ``k`` as the continuous variant does; may replace ``nabla``."""
    nabla = x.nabla
    qw, qx, qy, qz = x.q
    rho_a, rho_m = P[P_RHO_A], P[P_RHO_M]
    cw = cx = cy = cz = 0.0
    gn = k = 0.0
    if P[P_DECOUPLE] != 0.0 and x.mag_use and rho_m > 0.0:
        wmax = max(rho_a, rho_m)
        if nabla is not None:
            wa = rho_a / wmax
            nabla = [wa * nabla[0], wa * nabla[1], wa * nabla[2], wa * nabla[3]]
        else:
            nabla = [0.0, 0.0, 0.0, 0.0]
        # q_target = exp(c/2 z) * q  =>  nabla = q - q_target = -(c/2) [0,0,0,1] * q
        h = -0.5 * x.heading_err * (rho_m / wmax)
        nabla[0] += h * -qz
        nabla[1] += h * -qy
        nabla[2] += h * qx
        nabla[3] += h * qw
        x.nabla = nabla
    if nabla is not None:
        gn = math.sqrt(nabla[0] * nabla[0] + nabla[1] * nabla[1] + nabla[2] * nabla[2] + nabla[3] * nabla[3])
    if gn > _TINY:
        step = P[P_GAIN] * x.lam * x.dt
        if P[P_LIMIT_STEP] != 0.0 and step > gn:
            step = gn
        k = step / gn
        cw, cx, cy, cz = k * nabla[0], k * nabla[1], k * nabla[2], k * nabla[3]
    x.cw, x.cx, x.cy, x.cz, x.gn, x.k = cw, cx, cy, cz, gn, k


def _turn_earth_lows(S, nw, nx, ny, nz, qw, qx, qy, qz, field):
    """Turn the earth-frame low-passes (gravity's two stages and, if ``field``, the field's) by
    ``C = n q^-1``, the rotation that took the estimate from the unit quaternion ``q`` to ``n`` (each
    given by its components, as the callers hold them: no tuple built for the call): the vectors
    keep their directions in the body frame."""
    # C, and each low-pass rotated by it as _rotate does (written out: this runs every sample; the
    # leading negation of x and y taken into the sum: (-a) b + c is c - a b exactly)
    w = nw * qw + nx * qx + ny * qy + nz * qz
    x = nx * qw - nw * qx - ny * qz + nz * qy
    y = nx * qz - nw * qy + ny * qw - nz * qx
    z = -nw * qz - nx * qy + ny * qx + nz * qw
    for i, j, k in _EARTH_LOWS_FIELD if field else _EARTH_LOWS:
        v0, v1, v2 = S[i], S[j], S[k]
        tx = 2.0 * (y * v2 - z * v1)
        ty = 2.0 * (z * v0 - x * v2)
        tz = 2.0 * (x * v1 - y * v0)
        S[i] = v0 + w * tx + (y * tz - z * ty)
        S[j] = v1 + w * ty + (z * tx - x * tz)
        S[k] = v2 + w * tz + (x * ty - y * tx)


#: the earth-frame low-passes :func:`_turn_earth_lows` turns (gravity's two stages, and the field's),
#: each as the indices of its three components
_EARTH_LOWS = tuple((i, i + 1, i + 2) for i in (S_AE, S_AE2))
_EARTH_LOWS_FIELD = tuple((i, i + 1, i + 2) for i in (S_AE, S_AE2, S_MAG_E))


def _stage_integrate(P, S, x):
    """Fused update (eqs. 19-20): ``q + q_dot_w dt - c``, normalised; the correction turns the
    estimated earth frame, so the earth-frame low-passes are turned with it (``C = u q^-1``).
    Sets nothing in ``x``."""
    qw, qx, qy, qz = x.q
    cw = x.cw
    cx = x.cx
    cy = x.cy
    cz = x.cz
    dt = x.dt
    nw = qw + x.dw * dt - cw
    nx = qx + x.dx * dt - cx
    ny = qy + x.dy * dt - cy
    nz = qz + x.dz * dt - cz
    n = math.sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
    if n > _TINY and n < _INF:
        S[S_Q], S[S_Q + 1], S[S_Q + 2], S[S_Q + 3] = nw / n, nx / n, ny / n, nz / n
    if x.lp_on and S[S_AE_INIT] != 0.0 and x.gn > _TINY:
        uw = qw - cw
        ux = qx - cx
        uy = qy - cy
        uz = qz - cz
        n = math.sqrt(uw * uw + ux * ux + uy * uy + uz * uz)
        if n > _TINY and n < _INF:
            _turn_earth_lows(S, uw / n, ux / n, uy / n, uz / n, qw, qx, qy, qz,
                             x.cont and S[S_MAG_E_INIT] != 0.0)


def _start_fraction(P, S):
    """Start-up (continuous mode, ``start_mean``): how much of the inclination is still to be taken
    from the mean of the readings, 1 until the earth-frame low-pass has averaged ``acc_tau / 2`` of
    them, 0 from ``acc_tau`` (a smoothstep of that time)."""
    tau = P[P_ACC_TAU]
    if P[P_START_MEAN] == 0.0 or tau <= 0.0 or S[S_AE_INIT] == 0.0:
        return 0.0
    t = S[S_START_T]
    if t >= tau:  # (the smoothstep is 1 there: 0.5 tau < tau)
        return 0.0
    return 1.0 - _smooth(t, 0.5 * tau, tau)


def _stage_start_align(P, S, x):
    """Start-up alignment (continuous mode, ``start_mean``; docs/ahf.md "Continuous mode"): until
    the earth-frame low-pass has averaged ``acc_tau`` of readings the orientation is not known
    better than the mean of the readings so far (the low-pass is their running mean until then). An
    inclination more than ``recovery_angle / 3`` off that vertical (smoothly: the smoothstep to
    ``recovery_angle``) is turned toward it by the start-up fraction (all of it at first, nothing
    from ``acc_tau``) about the body axis perpendicular to both, the heading toward the field's
    north likewise at the low-pass's gain, and the earth-frame low-passes are turned with the
    estimate. The dip reference, taken from the first reading, is as wrong as that reading's
    vertical: by the largest such disagreement seen, it becomes the mean of the field's component
    along the vertical. A first reading taken in motion (an impact, even one pointing down) then
    costs the time of the mean, not the time a correction needs; a start at rest, where the first
    reading is right, is left to the correction. Sets nothing in ``x``."""
    f = _start_fraction(P, S)
    if f <= 0.0 or x.lpv is None:
        return
    # the vertical: the low-pass's (body frame), with an undisturbed reading that agrees with the
    # prediction blended in as in the inclination reading
    lx, ly, lz = x.lpv
    if x.w_raw > 0.0 and x.fa_ah >= 0.0:
        wr = x.w_raw * (1.0 - _smooth(x.fa_ah, 0.5 * P[P_ACC_CONE_CONT], P[P_ACC_CONE_CONT]))
        if wr > 0.0:
            ah = x.ah
            lx, ly, lz = lx + wr * (ah[0] - lx), ly + wr * (ah[1] - ly), lz + wr * (ah[2] - lz)
            n = math.sqrt(lx * lx + ly * ly + lz * lz)
            if not n > _TINY:
                return
            lx, ly, lz = lx / n, ly / n, lz / n
    hi = P[P_RECOVERY_ANGLE]
    lo = hi / 3.0
    qw, qx, qy, qz = q = (S[S_Q], S[S_Q + 1], S[S_Q + 2], S[S_Q + 3])
    nw, nx, ny, nz = q
    fx, fy, fz = predict(q, _UP)
    cx, cy, cz = ly * fz - lz * fy, lz * fx - lx * fz, lx * fy - ly * fx
    sn = math.sqrt(cx * cx + cy * cy + cz * cz)
    a = math.atan2(sn, lx * fx + ly * fy + lz * fz)
    s = _smooth(a, lo, hi)
    if s > S[S_START_E]:
        S[S_START_E] = s
    mh = x.mh if x.mag_use else None
    if mh is not None and not x.fixed_ref:
        # each sample weighted by how far the vertical is known (the time averaged, up to
        # acc_tau / 2) and the start-up still open
        w = S[S_START_E] * f * _smooth(S[S_START_T], 0.0, 0.5 * P[P_ACC_TAU]) * x.dt
        if w > 0.0:
            S[S_START_W] += w
            S[S_REF_UP] += (w / S[S_START_W]) * (lx * mh[0] + ly * mh[1] + lz * mh[2] - S[S_REF_UP])
    if sn > 1e-12 and s > 0.0:
        h = 0.5 * f * s * a
        k = math.sin(h) / sn
        rw, rx, ry, rz = math.cos(h), cx * k, cy * k, cz * k
        # q (x) r: a rotation in the body frame that takes the vertical onto the predicted up
        nw = qw * rw - qx * rx - qy * ry - qz * rz
        nx = qw * rx + qx * rw + qy * rz - qz * ry
        ny = qw * ry - qx * rz + qy * rw + qz * rx
        nz = qw * rz + qx * ry - qy * rx + qz * rw
    if mh is not None:
        # the heading: the field's horizontal part in the estimated earth frame turned toward north
        # about earth Up, at the low-pass's gain (the mean of the headings at first)
        ex, ey, _ez = _rotate((nw, nx, ny, nz), mh)
        if ex * ex + ey * ey > 1e-12:
            a = math.atan2(ex, ey)
            s = _smooth(abs(a), lo, hi)
            if s > 0.0:
                h = 0.5 * f * s * min(1.0, max(2.0 * x.dt / P[P_ACC_TAU], x.dt / S[S_START_T])) * a
                rw, rz = math.cos(h), math.sin(h)
                nw, nx, ny, nz = rw * nw - rz * nz, rw * nx - rz * ny, rw * ny + rz * nx, rw * nz + rz * nw
    if nw == qw and nx == qx and ny == qy and nz == qz:
        return
    n = math.sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
    nw, nx, ny, nz = nw / n, nx / n, ny / n, nz / n
    S[S_Q], S[S_Q + 1], S[S_Q + 2], S[S_Q + 3] = nw, nx, ny, nz
    # the earth-frame low-passes turned with the estimate: their body-frame directions stay
    _turn_earth_lows(S, nw, nx, ny, nz, qw, qx, qy, qz, S[S_MAG_E_INIT] != 0.0)


def _stage_correction_bias_continuous(P, S, x):
    """Bias from the correction, continuous mode (eqs. 24-25, ``w_err = 2 q^-1 * d``): the applied
    correction's rate (``bias_mode="adaptive"``), less at rest, during recovery (a state error, not a
    bias) and in fast rotation, where the gyroscope's scale-factor error dominates it, and with
    ``bias_clean_heading`` its heading part only as far as the field is at its reference norm; or the paper's
    normalised direction (``bias_mode="paper"``). Sets nothing in ``x``."""
    gn, bias_mode, w_rest = x.gn, P[P_BIAS_MODE], x.w_rest
    qw, qx, qy, qz = x.q
    # (bias_motion_mean) before a rest has measured the bias: the mean rate kept, and the
    # inclination's part of the correction learned at its own gain
    seen = S[S_REST_SEEN]
    split = seen < 1.0 and P[P_BIAS_MOTION_MEAN] != 0.0
    if split:
        m0, m1, m2 = S[S_GYR_MEAN], S[S_GYR_MEAN + 1], S[S_GYR_MEAN + 2]
        if x.gyr is not None:
            # the bias-corrected rate's mean over the learning's own time constant, 1 /
            # bias_motion_gain, body frame: the running mean of the rates since the start until it
            # holds that time (gain dt / t), then the low-pass (gain dt bias_motion_gain), the
            # larger; kept until a rest has measured the bias (rest_seen 1: no longer read)
            dt = x.dt
            t = S[S_GYR_MEAN_T] + dt
            S[S_GYR_MEAN_T] = t
            k = dt * P[P_BIAS_GAIN]
            u = dt / t
            k = u if u > k else k
            k = k if k < 1.0 else 1.0
            m0 = m0 + k * (x.wx - m0)
            m1 = m1 + k * (x.wy - m1)
            m2 = m2 + k * (x.wz - m2)
            S[S_GYR_MEAN], S[S_GYR_MEAN + 1], S[S_GYR_MEAN + 2] = m0, m1, m2
    if gn > _TINY and bias_mode == 2.0 and w_rest < 1.0:
        gk = P[P_BIAS_GAIN] * (1.0 - w_rest) / x.boost
        gi = gk
        if P[P_BIAS_MOTION_RATE] > 0.0:
            rr = P[P_BIAS_MOTION_RATE] * P[P_BIAS_MOTION_RATE]
            w2 = x.w2
            if split:
                # the scale-factor error enters the learned bias as the learning's own average does,
                # through the mean rate over its time: a swing's averages out, a turn's does not;
                # blended by rest_seen (from a rest on, the squared rate as before; at rest_seen 0
                # the blend is the mean's square exactly, w2 being finite)
                mm = m0 * m0 + m1 * m1 + m2 * m2
                gi = gk / (1.0 + (mm if seen == 0.0 else w2 * seen + (1.0 - seen) * mm) / rr)
            r = w2 / rr
            gk = gk / (1.0 + r)
        if P[P_GAIT_TIME] > 0.0:
            # in a gait the corrections follow the accelerometer's sustained tilt (a bend's centripetal
            # acceleration, a start's speeding up) as much as the gyroscope's drift: not learned
            keep = 1.0 - x.w_gait
            gk = gk * keep
            gi = gi * keep
        if P[P_BIAS_MOTION_KALMAN] != 0.0 and P[P_BIAS_KALMAN] != 0.0:
            g0 = gk
            gk = _motion_bias_gain(P, S, gk, x.dt)
            if split and g0 != 0.0:  # (g0 is 0 only where a gait took the learning: gi is 0 too)
                gi = gi * (gk / g0)
        u = x.off if P[P_BIAS_CLEAN] != 0.0 else 0.0
        if split:
            # (bias_motion_mean) the inclination's part at its gain; the heading's, referenced to a
            # field whose errors as the sensor turns in it (its calibration's residue, its timing,
            # its variation from place to place) are functions of the orientation that a swing does
            # not average out, at the instantaneous rate's, and only as far as the field is at its
            # reference norm (bias_clean_heading)
            # (one step of the two parts' sum, each part times its gain: the step is linear in them;
            # gi (c - h) + v h written gi c + (v - gi) h)
            v = (1.0 - u) * gk - gi
            _bias_step(S, qw, qx, qy, qz, gi * x.cw + v * x.hw, gi * x.cx + v * x.hx, gi * x.cy + v * x.hy,
                       gi * x.cz + v * x.hz, 1.0, P[P_BIAS_MAX])
        elif u > 0.0:
            # the heading's part only as far as the field is at its reference norm: a field off it
            # is off in direction by a like angle, and its heading corrections are then the field's
            # error as much as the gyroscope's drift (the bias would carry it on into the motion)
            _bias_step(S, qw, qx, qy, qz, x.cw - u * x.hw, x.cx - u * x.hx, x.cy - u * x.hy, x.cz - u * x.hz,
                       gk, P[P_BIAS_MAX])
        else:
            _bias_step(S, qw, qx, qy, qz, x.cw, x.cx, x.cy, x.cz, gk, P[P_BIAS_MAX])
    elif gn > _TINY and bias_mode == 1.0 and x.nabla is not None:
        gk = P[P_ZETA] * x.dt / gn
        _bias_step(S, qw, qx, qy, qz, *x.nabla, gk, P[P_BIAS_MAX])


def _motion_bias_gain(P, S, gk, dt):
    """``bias_motion_kalman``: the motion learning's gain ``gk`` (1/s) as the Kalman gain of a second
    measurement of the rest bias's random-walk filter (``_rest_bias_kalman``). With the walk's
    ``tau = bias_rest_tau`` (``q = N^2 / tau^2``), a measurement that alone settles at the gain ``gk``
    has the noise ``R = q / gk^2``; it adds ``N^2 / R = (gk tau)^2`` seconds of resting gyroscope per
    second to ``T`` (``S_BIAS_REST_T``), and its gain is ``(gk tau)^2 / T``: ``gk`` times
    ``T_m / T`` with ``T_m = gk tau^2`` the information it holds alone, at most ``gk`` (before a
    rest, or once the walk has forgotten the rest's information, the learning as without the
    option). Returns the gain."""
    tau = P[P_BIAS_REST_TAU]
    tm = gk * tau * tau
    T = S[S_BIAS_REST_T] + tm * gk * dt
    S[S_BIAS_REST_T] = T
    return gk * tm / T if T > tm else gk


def _stage_correction_bias_flags(P, S, x):
    """Bias from the correction, flags mode (eqs. 24-25): the paper's normalised direction times
    ``zeta dt`` (``bias_mode="paper"``) or, away from rest, the applied correction's rate times
    ``bias_motion_gain`` (``bias_mode="adaptive"``). Sets nothing in ``x``."""
    gn, bias_mode = x.gn, P[P_BIAS_MODE]
    if gn > _TINY and (bias_mode == 1.0 or (bias_mode == 2.0 and not x.rest)):
        if bias_mode == 1.0:
            gk = P[P_ZETA] * x.dt / gn  # the paper: normalised direction
        else:
            gk = P[P_BIAS_GAIN] * x.k  # the applied correction: its rate times dt
        qw, qx, qy, qz = x.q
        _bias_step(S, qw, qx, qy, qz, *x.nabla, gk, P[P_BIAS_MAX])


def _stage_reinit(P, S, x):
    """Re-initialisation (flags mode; docs/ahf.md, "Extensions beyond the paper": recovery bound):
    undisturbed readings persistently farther than ``reinit_angle`` from the estimate for
    ``recovery_time`` re-initialise it from them (the earth-frame low-pass carried into the new
    frame). Sets nothing in ``x``."""
    ag, ah, mag_use = x.ag, x.ah, x.mag_use
    far = False
    if x.acc_use or ag is not None:
        lim = P[P_REINIT_ANGLE]
        far = _angle(x.fa, ag if ag is not None else ah) > lim or (mag_use and abs(x.heading_err) > lim)
    if far:
        S[S_STUCK_T] += x.dt
        if S[S_STUCK_T] > P[P_RECOVERY]:
            up = ag if ag is not None else ah
            qo = (S[S_Q], S[S_Q + 1], S[S_Q + 2], S[S_Q + 3])
            if mag_use:
                q = _from_acc_mag(up[0], up[1], up[2], x.mag)
            else:
                q = _tilt_fix(qo, up)
            S[S_Q], S[S_Q + 1], S[S_Q + 2], S[S_Q + 3] = q
            if x.lp_on and S[S_AE_INIT] != 0.0:
                # the low-pass lives in the estimated earth frame: carry both stages into the new one
                qi = (qo[0], -qo[1], -qo[2], -qo[3])
                S[S_AE], S[S_AE + 1], S[S_AE + 2] = _rotate(q, _rotate(qi, (S[S_AE], S[S_AE + 1], S[S_AE + 2])))
                S[S_AE2], S[S_AE2 + 1], S[S_AE2 + 2] = _rotate(q, _rotate(qi, (S[S_AE2], S[S_AE2 + 1], S[S_AE2 + 2])))
            S[S_STUCK_T] = 0.0
            S[S_ERR_LP] = 0.0
            S[S_LAMBDA] = P[P_LAM_MAX]
            x.flags |= REINIT
    else:
        S[S_STUCK_T] = 0.0


def _bias_step(S, qw, qx, qy, qz, dw, dx, dy, dz, gk, bmax):
    """Eqs. 24-25: add ``gk`` times the angular rate ``2 q^-1 * d`` (vector part) of the quaternion
    direction ``d`` to the bias in ``S``, each component bounded by ``bmax`` rad/s."""
    # each bounded as max(-bmax, min(bmax, b)) (written out: see the note on min and max above)
    lo = -bmax
    b = S[S_BIAS] + gk * (2.0 * (qw * dx - qx * dw - qy * dz + qz * dy))
    b = b if b < bmax else bmax
    S[S_BIAS] = b if b > lo else lo
    b = S[S_BIAS + 1] + gk * (2.0 * (qw * dy + qx * dz - qy * dw - qz * dx))
    b = b if b < bmax else bmax
    S[S_BIAS + 1] = b if b > lo else lo
    b = S[S_BIAS + 2] + gk * (2.0 * (qw * dz - qx * dy + qy * dx - qz * dw))
    b = b if b < bmax else bmax
    S[S_BIAS + 2] = b if b > lo else lo


def _rotate(q, v):
    """``q * v * q^-1`` for a unit quaternion (body to earth)."""
    w, x, y, z = q
    v0, v1, v2 = v
    tx = 2.0 * (y * v2 - z * v1)
    ty = 2.0 * (z * v0 - x * v2)
    tz = 2.0 * (x * v1 - y * v0)
    return (v0 + w * tx + (y * tz - z * ty), v1 + w * ty + (z * tx - x * tz), v2 + w * tz + (x * ty - y * tx))


def _tilt_fix(q, ah):
    """``q * r`` where ``r`` rotates the measured up ``ah`` onto the predicted one: the smallest change
    of ``q`` that makes its inclination agree with the accelerometer, heading kept."""
    f = predict(q, (0.0, 0.0, 1.0))
    cx, cy, cz = ah[1] * f[2] - ah[2] * f[1], ah[2] * f[0] - ah[0] * f[2], ah[0] * f[1] - ah[1] * f[0]
    s = math.sqrt(cx * cx + cy * cy + cz * cz)
    c = ah[0] * f[0] + ah[1] * f[1] + ah[2] * f[2]
    if s < 1e-12:
        return q
    half = 0.5 * math.atan2(s, c)
    k = math.sin(half) / s
    rw, rx, ry, rz = math.cos(half), cx * k, cy * k, cz * k
    w, x, y, z = q
    return (
        w * rw - x * rx - y * ry - z * rz,
        w * rx + x * rw + y * rz - z * ry,
        w * ry - x * rz + y * rw + z * rx,
        w * rz + x * ry - y * rx + z * rw,
    )


def _checked(v, limit, allow_zero):
    """:func:`common.check_vector` as a tuple or None; float64 arrays take a short cut with the
    same tests (this runs three times per sample)."""
    if type(v) is np.ndarray and v.dtype is _F64:
        # the shape (3,) tested by the unpacking instead of v.shape: another length does not unpack
        # and (3, ...) gives three lists, which do not multiply (check_vector's None for either)
        try:
            x, y, z = v.tolist()
            n2 = x * x + y * y + z * z
        except (TypeError, ValueError):
            return None
        if not n2 < _INF or (not allow_zero and not n2 > 1e-24):
            return None
        # |c| >= lim as two comparisons: exact for the finite components n2 has let through (each
        # written on its own: a chained comparison is not compiled to the interpreter's float compare);
        # not needed when n2 < lim * lim (the usual reading): a |c| >= lim would make c * c >= lim *
        # lim, rounded too (rounding is monotonic), and n2, a sum of that and squares, no smaller
        lim = _SAT * limit
        if not n2 < lim * lim:
            nlim = -lim
            if not (nlim < x and x < lim and nlim < y and y < lim and nlim < z and z < lim):
                return None
        return (x, y, z)
    a = common.check_vector(v, limit, allow_zero)
    return None if a is None else tuple(a.tolist())


def _checked_kept(P, v, limit, allow_zero):
    """The reading as :func:`_checked` gives it, and whether it is saturated: in continuous mode a
    finite saturated gyroscope or accelerometer reading is kept (flagged) rather than dropped."""
    g = _checked(v, limit, allow_zero)
    if g is not None or P[P_CONTINUOUS] == 0.0:
        return g, False
    g = _checked(v, math.inf, allow_zero)
    return g, g is not None


_F64 = np.dtype(np.float64)  # (float64 arrays share this object; another equal dtype takes the long way)
_INF = math.inf
_SAT = common.SATURATION_FRACTION


#: the state vector's bytes, for writing a step's list back into the numpy state in one call
_STATE_PACK = struct.Struct(f"{N_STATE}d")


def _py_step(P, state, gyr, acc, mag, dt):
    """Reference per-sample step on a numpy state vector (same contract as ``_ahf_accel.step``)."""
    S = state.tolist()
    _py_step_list(P, S, gyr, acc, mag, dt)
    _STATE_PACK.pack_into(state, 0, *S)  # state[:] = S, in half the time


def _py_step_list(P, S, gyr, acc, mag, dt):
    """:func:`_py_step` on the state as a list ``S`` (advanced in place): the readings checked, the
    step, the caller's dt flag."""
    # common.resolve_dt (_resolve_dt), its two usual cases written out: no dt (the nominal step), and
    # a float in (0, max_dt], itself (the float() of a float is the float)
    if dt is None:
        d = 1.0 / P[P_RATE]
        dflag = False
    elif type(dt) is float and dt > 0.0 and not dt > P[P_MAX_DT]:
        d = dt
        dflag = False
    else:
        d, dflag = common.resolve_dt(dt, P[P_RATE], P[P_MAX_DT])
    # the readings as _checked_kept gives them, written out (this runs every sample)
    g = _checked(gyr, P[P_GYR_RANGE], True)
    a = _checked(acc, P[P_ACC_RANGE], False)
    sat = asat = False
    if P[P_CONTINUOUS] != 0.0:
        if g is None:
            g = _checked(gyr, _INF, True)
            sat = g is not None
        if a is None:
            a = _checked(acc, _INF, False)
            asat = a is not None
    _step(P, S, g, a, _checked(mag, P[P_MAG_RANGE], False), d, mag is None, sat, asat)
    if dflag:
        S[S_FLAGS] = float(int(S[S_FLAGS]) | DT_REPLACED)


class _PyStepper:
    """The plain-Python backend's per-sample ``update``: :func:`_py_step` on the instance's state, with
    the state kept as a list from one sample to the next instead of taken from the array and written
    back every sample (about 15 k instructions a sample). After an update the list is the state
    (``dirty``) until :meth:`flush` writes it into the array, which the filter's ``_s`` does before
    any reader or writer gets the array; the list is then kept only while the array holds the bytes
    written (any other writer, as ``reset``, ``state = ...``, the batch or ``update_rows``, changes
    them and the list is taken from the array again). The array is float64 over the bytearray ``buf``."""

    __slots__ = ("_p", "_state", "_buf", "_view", "_list", "_bytes", "dirty", "_qbuf", "_q")

    def __init__(self, P, state: np.ndarray, buf: bytearray) -> None:
        self._p, self._state, self._buf = P, state, buf
        self._view = memoryview(buf)  # (a slice assignment through it costs half the bytearray's)
        self._list: list | None = None
        self._bytes: bytes | None = None
        self.dirty = False
        self._qbuf = bytearray(32)  # the orientation's bytes, copied out as a new array
        self._q = np.frombuffer(self._qbuf)

    def update(self, gyr, acc, mag=None, dt: float | None = None) -> np.ndarray:
        """:meth:`AdaptiveHybridFilter.update` (the orientation (4,) after the sample)."""
        S = self._list
        if not self.dirty:
            if self._buf != self._bytes:  # (bytes equal: the list holds exactly the array's values)
                S = self._list = self._state.tolist()
            self.dirty = True
        _py_step_list(self._p, S, gyr, acc, mag, dt)
        _Q_PACK.pack_into(self._qbuf, 0, S[0], S[1], S[2], S[3])
        return self._q.copy()

    def flush(self) -> None:
        """Write the list into the array (``state[:] = S``)."""
        b = self._bytes = _STATE_PACK.pack(*self._list)
        self._view[:] = b
        self.dirty = False


_Q_PACK = struct.Struct("4d")


def _py_batch(P, state, gyr, acc, mag, dt, out, states=None):
    """Reference batch loop (same contract as ``_ahf_accel.batch``): ``mag`` rows with a NaN are
    6-axis samples; ``dt`` is None, a float or an (N,) array whose NaN entries mean nominal; the state
    after each sample is written to ``states`` (N, N_STATE) unless it is None."""
    S = state.tolist()
    n = gyr.shape[0]
    dts = None if dt is None or np.ndim(dt) == 0 else np.asarray(dt, dtype=float)
    for i in range(n):
        m = None
        if mag is not None:
            row = mag[i]
            if not np.any(np.isnan(row)):
                m = row
        if dts is None:
            di = dt
        else:
            di = float(dts[i])
            di = None if math.isnan(di) else di
        d, dflag = _resolve_dt(P, di)
        g, sat = _checked_kept(P, gyr[i], P[P_GYR_RANGE], True)
        a, asat = _checked_kept(P, acc[i], P[P_ACC_RANGE], False)
        _step(P, S, g, a, _checked(m, P[P_MAG_RANGE], False), d, mag_missing=m is None, gyr_saturated=sat,
              acc_saturated=asat)
        if dflag:
            S[S_FLAGS] = float(int(S[S_FLAGS]) | DT_REPLACED)
        out[i] = S[S_Q:S_Q + 4]
        if states is not None:
            states[i] = S
    state[:] = S


#: offset and length of each state field, by name (from STATE_FIELDS)
_FIELD_AT: dict[str, tuple[int, int]] = {}
_at = 0
for _name, _len in STATE_FIELDS:
    _FIELD_AT[_name] = (_at, _len)
    _at += _len
assert _at == N_STATE, "STATE_FIELDS must cover the state vector"
del _at, _name, _len

#: the flag bits exposed as boolean internals, in the order of :attr:`AdaptiveHybridFilter.internals`
_FLAG_INTERNALS: tuple[tuple[str, int], ...] = (
    ("acc_rejected", ACC_REJECTED), ("mag_rejected", MAG_REJECTED), ("acc_invalid", ACC_INVALID),
    ("mag_invalid", MAG_INVALID), ("mag_missing", MAG_MISSING), ("gyr_invalid", GYR_INVALID),
    ("acc_recovery", ACC_RECOVERY), ("mag_recovery", MAG_RECOVERY), ("dt_replaced", DT_REPLACED),
    ("rest", REST), ("reinit", REINIT), ("gyr_saturated", GYR_SATURATED),
    ("acc_saturated", ACC_SATURATED),
)


def _field(S: np.ndarray, name: str) -> np.ndarray:
    """The state field ``name`` of a state vector (N_STATE,) or of states (N, N_STATE): a scalar
    field as (...,), a vector field as (..., n)."""
    i, n = _FIELD_AT[name]
    return S[..., i] if n == 1 else S[..., i:i + n]


#: internals copied from a state field of the same name, and their position among the internals
_COPIED = ("lambda", "lambda_acc", "acc_weight", "mag_weight", "rest_weight", "recovery", "acc_error",
           "mag_error", "bias")


def _dip_deg(up: np.ndarray) -> np.ndarray:
    """Field dip, degrees positive down, from ``mag_ref_up`` (the Up component of the unit reference).
    numpy's ``arcsin`` in both this and :func:`_internals_one` (it may round unlike ``math.asin``
    where numpy uses SIMD code), so the batch and the property give the same bits."""
    return -np.degrees(np.arcsin(np.clip(up, -1.0, 1.0)))


def internals_of(S: np.ndarray) -> dict[str, np.ndarray]:
    """The internal values of states ``S`` (N, N_STATE) as arrays, one row per state, under the names
    and with the values of :attr:`AdaptiveHybridFilter.internals` (scalars (N,), vectors (N, 3); a
    ``mag_ref`` that is None there is a row of NaN here). Vectorised; read through ``STATE_FIELDS``."""
    f = _field(S, "flags").astype(np.int64)
    norm = _field(S, "mag_ref_norm").copy()
    up = _field(S, "mag_ref_up")
    have = norm > 0
    mag_ref = norm[:, None] * np.stack((np.zeros_like(up), np.sqrt(np.maximum(0.0, 1.0 - up * up)), up), axis=1)
    mag_ref[~have] = np.nan
    out: dict[str, np.ndarray] = {k: _field(S, k).copy() for k in _COPIED}
    for name, bit in _FLAG_INTERNALS:
        out[name] = (f & bit) != 0
    out["initialized"] = _field(S, "initialized") != 0.0
    out["mag_ref"] = mag_ref
    out["mag_ref_norm"] = norm
    out["mag_ref_dip"] = np.where(have, _dip_deg(up), np.nan)
    out["flags"] = f
    return out


def _internals_one(s: np.ndarray) -> dict[str, Any]:
    """:func:`internals_of` for one state vector (N_STATE,), as Python scalars and (3,) arrays, with
    ``mag_ref`` None while there is no reference (the per-sample twin: a few microseconds, not 80)."""
    out: dict[str, Any] = {}
    for k in _COPIED:
        i, n = _FIELD_AT[k]
        out[k] = float(s[i]) if n == 1 else s[i:i + n].copy()
    f = int(s[_FIELD_AT["flags"][0]])
    for name, bit in _FLAG_INTERNALS:
        out[name] = bool(f & bit)
    out["initialized"] = bool(s[_FIELD_AT["initialized"][0]])
    norm = float(s[_FIELD_AT["mag_ref_norm"][0]])
    up = float(s[_FIELD_AT["mag_ref_up"][0]])
    if norm > 0:
        out["mag_ref"] = norm * np.array([0.0, math.sqrt(max(0.0, 1.0 - up * up)), up])
        out["mag_ref_norm"] = norm
        out["mag_ref_dip"] = -math.degrees(float(np.arcsin(max(-1.0, min(1.0, up)))))
    else:
        out["mag_ref"] = None
        out["mag_ref_norm"] = norm
        out["mag_ref_dip"] = float("nan")
    out["flags"] = f
    return out


#: the AHF's internal values after one sample, kept as a copy of the state and built when read
#: (:meth:`AdaptiveHybridFilter.internals_snapshot`); many convert at once through :func:`internals_of`
AhfInternals = StateInternals.kind("AhfInternals", _internals_one, internals_of, __name__)


class AdaptiveHybridFilter(OrientationFilter):
    """Adaptive Hybrid Filter (Lu et al. 2017) with disturbance rejection and bias estimation.

    Parameters (keyword-only; the paper's constants are the defaults of the paper's own terms; every
    gain is validated and a bad one raises ``ValueError`` naming it). See ``docs/ahf.md`` for a table.

    :param sample_rate: nominal rate, Hz (``dt=None`` means ``1 / sample_rate``).
    :param rho_a: accelerometer weight of eq. 8 (>= 0).
    :param rho_m: magnetometer weight of eq. 8 (>= 0).
    :param lambda_max: the constant 2 of eq. 21 (quaternion units per second; 1 is 2 rad/s).
    :param lambda_min: lower clip of lambda (eq. 21 can go negative; 0 keeps the literal reading).
    :param lambda_error_gain: the factor 10 of eq. 21 on the summed errors.
    :param lambda_smoothing: the 0.9 of eq. 21 (per nominal sample; 0 = no low-pass).
    :param lambda_errors: which errors drive eq. 21: "reference" (estimate-independent: accelerometer
        norm against gravity, field norm and dip against the reference) or "estimate" (each reading
        against its reference predicted by the current orientation, a cross product).
    :param gain: scale of the correction ``gain * lambda * nabla / |nabla|`` (1 is the literal paper,
        a 4 rad/s correction at lambda = 2; the default 0.02 was chosen on simulated motion).
    :param limit_step: never step past the Gauss-Newton solution in one sample.
    :param decouple_heading: magnetometer corrects heading only (about earth Up), accelerometer
        inclination only; False is the paper's joint 6-row Gauss-Newton.
    :param correct_predicted: evaluate the Gauss-Newton step at the gyroscope-propagated orientation
        (the readings of t + dt against the prediction for t + dt); False is eq. 20 literally, which
        makes the estimate lead the truth by one sample at a constant rate.
    :param acc_tau: time constant (s) of an accelerometer low-pass kept in the estimated earth frame
        and used for the inclination correction (linear accelerations average out there); 0 uses
        each raw reading, as the paper does.
    :param acc_raw_angle: with ``acc_tau > 0``, an undisturbed reading within this angle (degrees) of
        the predicted vertical is used as it is instead of the low-pass; 0 always uses the low-pass.
    :param acc_agree_angle: continuous mode: the scale (degrees) of the raw reading's agreement with
        the predicted vertical, at most ``acc_raw_angle``: full weight within half of it, none beyond
        it. What the estimate's error and the reading's noise explain (full weight to 1.25 deg), so that a
        swaying support's few degrees of acceleration are averaged by the low-pass instead of
        followed at each zero crossing; 0 uses ``acc_raw_angle``.
    :param dip_after_rest: continuous mode with ``lambda_errors="reference"``: the field's dip
        deviation counts in eq. 21's error only as far as a rest has been seen (the reference of a
        start in motion, and the vertical of a moving reading, are not good enough to test the dip
        with); False counts it from the start.
    :param mag_new_time: continuous mode: once a rest has confirmed the field reference, the time
        constant, s, of how persistently the field is off it before it is taken as the new reference
        (VQF's magNewTime; before a rest ``recovery_time``, VQF's magNewFirstTime), shortened by
        ``1 / (1 + (s a / r0)^2)`` as the gyroscope's expected drift grows: ``s`` is
        ``gyr_g_sensitivity``, ``a`` the RMS deviation of the accelerometer norm from g over
        ``recovery_time``, ``r0`` 1 deg over ``mag_tau_max`` (the drift a measured bias allows); 0
        uses ``recovery_time`` throughout.
    :param gyr_g_sensitivity: the gyroscope's linear-acceleration sensitivity, deg/s per g (MPU6050
        product specification: 0.1), for ``mag_new_time``.
    :param gyr_average: integrate the mean of this and the previous gyroscope sample (trapezoidal
        rule, for point-sampled rates); False integrates each sample over the step that ends at it.
    :param gn_damping: Levenberg-Marquardt damping of ``J^T J``, relative to its mean diagonal.
    :param bias_mode: "adaptive" (rest + motion), "paper" (eqs. 24-25 with ``zeta``) or "off".
    :param zeta: drift gain of eqs. 24-25 in "paper" mode, rad/s^2.
    :param bias_motion_gain: rate at which the bias absorbs the applied correction's angular rate while
        moving, 1/s (its inverse is the time constant; "adaptive").
    :param bias_max: bound of each bias component, rad/s.
    :param rest_gyr_dev: rest if the gyroscope stays within this of its low-pass, rad/s.
    :param rest_acc_dev: rest if the accelerometer stays within this of its low-pass, m/s^2.
    :param rest_max_rate: rest only if the low-passed rate is below this, rad/s (until the first rest:
        it must exceed the largest raw gyroscope bias).
    :param rest_bias_rate: after the first rest, rest only if the low-passed rate minus the bias
        estimate is below this, rad/s (a slow turn is then not taken for rest).
    :param rest_time: rest needs these conditions for this long, s.
    :param rest_lp_tau: time constant of the rest low-passes, s.
    :param bias_rest_tau: time constant of the bias update at rest, s (with ``bias_rest_kalman``: the
        averaging time the rest bias's Kalman filter settles to, ``N / sqrt(q)``).
    :param bias_rest_kalman: continuous mode: the bias at rest as a random-walk Kalman filter, its
        gain ``w_rest dt / T`` from its information ``T`` (s of resting gyroscope: from an unknown bias
        the rest's running mean), which the random walk forgets while moving; False: the exponential
        mean of ``bias_rest_tau`` (with ``bias_first_rest``'s shorter one until a rest has set the bias).
    :param bias_first_rest: continuous mode with ``bias_rest_kalman=False``: until a rest has set the
        bias, follow the resting low-pass at ``rest_lp_tau`` instead of ``bias_rest_tau``.
    :param reject: detect disturbances (acc norm vs gravity, field norm and dip vs the reference).
    :param gravity: local gravity, m/s^2.
    :param acc_norm_tol: accelerometer rejected when ``| |a| - g | > acc_norm_tol * g``.
    :param mag_norm_tol: field rejected when its norm deviates from the reference by this fraction.
    :param mag_dip_tol: field rejected when its dip deviates from the reference by this, degrees.
    :param recovery_time: longest rejection, s; also how long undisturbed sensors may disagree with the
        estimate by more than ``reinit_angle`` before the filter re-initialises.
    :param reinit_angle: see ``recovery_time``, degrees.
    :param mag_ref_tau: time constant of learning the field norm and dip while undisturbed, s.
    :param mag_reference: ``(norm_uT, dip_deg)`` of the local field (dip positive downward) to use
        instead of learning it; ``None`` learns it from the data.
    :param max_dt: longest step integrated, s (longer steps are clamped and flagged).
    :param gyr_range: gyroscope full scale, rad/s (a component near it counts as saturated).
    :param acc_range: accelerometer full scale, m/s^2.
    :param mag_range: magnetometer full scale, microtesla.
    :param incl_tau: continuous mode: the inclination correction is at most the step to the
        measurement times ``dt / incl_tau`` (a first-order time constant, s, as ``mag_tau`` for the
        heading), so the reading's noise is averaged instead of followed; 0 = the rate of eq. 20 only.
    :param gyr_clip_rate: continuous mode: a gyroscope component above this (rad/s) held at the largest
        magnitude seen after a fast rise counts as clipped, whatever ``gyr_range`` says; 0 = off.
    :param recovery_hold: continuous mode: the recovery level does not decay while the current readings
        disagree with the estimate by ``recovery_angle`` or more.
    :param start_mean: continuous mode: a start in motion. The earth-frame accelerometer low-pass is
        the running mean of its readings until it has averaged ``acc_tau`` of them, and until then an
        inclination (heading) more than ``recovery_angle / 3`` off that mean vertical (the field's
        north) is turned toward it, fading out between ``acc_tau / 2`` and ``acc_tau``; the dip
        reference is averaged against the same vertical by how far the first reading's was off.
    :param incl_stage_angle: continuous mode: the angle (degrees) between the earth-frame low-pass's
        two stages, low-passed as a square, at which the inclination time constant has grown by
        sqrt(2): it is ``incl_tau`` times ``sqrt((1 + LP(angle^2) / incl_stage_angle^2) / (1 +
        LP(|w|^2) / bias_motion_rate^2))``, between ``incl_tau`` and ``acc_tau``; 0 = ``incl_tau``.
    :param bias_clean_heading: continuous mode: the motion bias learns from the heading's part of
        the correction only as far as the field's norm is at its reference (``1 -`` the norm blend
        that moves the heading time constant from ``mag_tau_clean`` to ``mag_tau``); False: from all
        of it, as before.
    :param heading_drift: continuous mode, after a rest: the heading's drift rate measured from the
        trend of the heading innovation (its low-pass over ``mag_tau`` in the estimate's frame, the
        rate of that low-pass averaged with its spread over ``mag_tau_max``), the heading turned by
        it as far as its evidence goes (``d^3 / (d^2 + var(d))``), and the heading time constant's
        cap 1 deg over the drift that leaves instead of ``mag_tau_max`` (default True; inactive when
        ``mag_tau`` or ``mag_tau_max`` is 0, an error if then asked for by name); False: off.
    :param heading_drift_tau_max: with ``heading_drift``, the longest cap (no measured drift), s.
    :param heading_drift_rate: with ``heading_drift``, the scale (deg/s) beyond which the innovation
        low-pass's rate is taken in softly, ``u / sqrt(1 + (u / scale)^2)``: a field's step or
        wander moves it faster than a gyroscope drifts.
    :param heading_scale: with ``heading_drift``: the gyroscope's scale error (relative, one sigma),
        the prior of a drift learned in proportion to the rate about Up beside the measured constant
        rate (a regression of the drift rate's residual on that rate and, with ``mag_timing`` as its
        prior, on the rate's change, which a late field reading makes), the heading turned by it as
        far as its evidence goes; 0 = off.
    :param clip_recovery: continuous mode: after a clipped gyroscope (at 98 % of ``gyr_range`` or
        seen from the data) the rotation the clip lost is unknown: while the accelerometer agrees
        with the predicted vertical the heading's time constant is at most ``boost`` times the time
        of field readings since the clip (their running mean) and eq. 20's rate bound is lifted; the
        inclination's rate bound is lifted by the raw reading's norm weight; both by the clip's share
        of the recovery level; the field's inconsistency measure leaves out what that rotation
        explains (default True); False: off.
    :param recovery_split: continuous mode: the inclination's correction takes its recovery level
        from the accelerometer's disagreement and a saturated or clipped gyroscope, and from the
        field's heading disagreement (start and hold) only by the rate's share ``LP(|w|^2) /
        (LP(|w|^2) + bias_motion_rate^2)`` (needs ``incl_stage_angle`` for that low-pass) or the
        clip's share of the level, the larger, so a recovery the field starts turns the heading
        without letting the accelerometer's readings in; False: one level for both, as before.
    :param acc_mean_time: continuous mode: the accelerometer is read as its mean over this time, s
        (a first-order low-pass in the body frame turned with the gyroscope, so a vibration's zero
        mean is what its tests see; default 0.01, one sample at 100 Hz: a node sampled at 100 Hz or
        slower reads as before); 0: every reading as it is.
    :param recovery_tilt: continuous mode: the field's recovery thresholds (``recovery_angle`` / 3
        and ``recovery_angle`` on its low-passed heading offset) are widened in quadrature by
        ``tan(dip)`` times the tilt about north the accelerometer's correction made over
        ``recovery_tau`` (the gyroscope did not see it: it corrected a tilt error or followed a
        false vertical, so the field's heading offset can be that tilt's image), less the part a
        steady rate makes (the gyroscope's drift, its mean over ``mag_tau_max``), counted once a rest
        has measured the bias and not after a clip (default True); False: as before.
    :param mag_weight_angle: continuous mode: the norm's soft weight (``mag_norm_scale``) is blended
        in by ``1 / (1 + N mag_inconsistency^2 / mag_norm_tol^2)``: the field's inconsistency measure
        ``N`` in units of the direction error the norm tolerance stands for (``mag_norm_tol`` rad),
        not of the noise (default True: docs/ahf.md); False: ``1 / (1 + N)``.
    :param heading_field_time: continuous mode: the heading time constant's lengthening by the
        field's inconsistency is at most the base time constant plus the time of field readings
        since the last rest (s, weighted by the field's weight; a rest restarts it, by the rest
        weight): an average holds no more than the data it has seen, and a rest holds one position
        of a field that may vary from place to place (default False: docs/ahf.md "Known limits").
    :param heading_field_spread: continuous mode: ``heading_field_time``'s bound applied as far as the
        field since the last rest scatters about its mean rather than holding off the rest's
        reference (the share ``v / (v + m^2)`` of its norm's relative deviation, ``m`` its mean and
        ``v`` its mean square about it since the rest: a field varying from place to place, of
        which the rest held one sample) and as far as it agrees with the rotation within the norm
        tolerance's angle (``1 / (1 + N mag_inconsistency^2 / mag_norm_tol^2)``); a field off the
        rest's by a steady offset (another place) keeps the lengthening (default False:
        docs/ahf.md "Known limits").
    :param clip_heading_mix: continuous mode, with ``clip_recovery``: the heading's step after a clip
        is the two hypotheses' steps (the clip lost the heading: the running mean of the fields since;
        it did not: the time constant's) mixed by the clip's heading weight, so the field's norm blend
        of one reading no longer sets it (default True); False: the time constants mixed, as before.
    :param bias_motion_kalman: continuous mode with ``bias_rest_kalman``: the motion bias learning is
        a second measurement of the rest bias's random-walk Kalman filter: its information
        ``(g bias_rest_tau)^2`` per second (``g`` the learning's gain) is added to the rest's, and its
        gain is ``g`` times ``g bias_rest_tau^2 / T`` at most ``g`` (``T`` the information, s), so a
        bias a rest has just measured is learned from the corrections more slowly (default False:
        docs/ahf.md "Known limits"); False: the gain ``g`` always.
    :param rest_gate_sigma: continuous mode with ``bias_rest_kalman``: the rest bias's update is
        weighed by ``1 / (1 + d^2 / (c^2 E))``, ``d`` its innovation (the rest low-pass less the bias),
        ``E`` the square the resting gyroscope's own noise and the estimate's variance explain, ``c``
        this many standard deviations (3: a three-sigma gate), so a motion's slow onset that passes
        the rest test is not taken into the bias (default 0: off, docs/ahf.md "Known limits").
    :param mag_ref_follow: continuous mode: the field reference (norm and dip) learns at
        ``mag_ref_tau`` from each reading at the weight the heading correction gives it (the
        inconsistency-blended weight) instead of the norm tolerance's weight, so a field that varies
        from place to place, which the correction takes in, also moves the reference off a rest
        position's field (default False: docs/ahf.md "Known limits").
    :param bias_motion_mean: continuous mode: until a rest has measured the bias (``rest_seen``), the
        motion learning's factor ``1 / (1 + (|w| / bias_motion_rate)^2)`` reads the mean rate over
        the learning's own time constant ``1 / bias_motion_gain`` (body frame) instead of the
        instantaneous rate, blended by ``rest_seen``: the scale-factor error the factor guards
        against enters the learned bias only through that mean, so a swing's, which averages out,
        no longer holds back the bias of a start in motion; for the inclination's part of the
        correction only (the heading's keeps the instantaneous rate's); from a rest on nothing
        changes (default True: docs/ahf.md "Continuous mode"); False: the instantaneous rate always.
    :param gait_incl_time: continuous mode: while the accelerometer shows a gait (the RMS deviation
        of its norm from g over ``recovery_time`` from half of ``acc_norm_tol`` g to all of it, a
        smooth weight ``w``), the inclination time constant is at least ``w`` times this (seconds),
        divided by ``1 + LP(|w|^2) / bias_motion_rate^2`` as the inclination's drift term, and the
        motion bias learning is multiplied by ``1 - w``: a gait's sustained accelerations (speeding
        up, a bend's centripetal acceleration) tilt the accelerometer's mean off gravity for longer
        than ``acc_tau``, and the corrections that follow them are no drift of the gyroscope
        (default 9, ``mag_tau``: the time the gyroscope carries the heading; 0 = off).
    :param incl_drift: continuous mode, with ``incl_stage_angle``: the inclination time constant's
        drift term measured: ``LP(|w|^2) / bias_motion_rate^2`` is replaced by the smaller of it and
        ``|D|^2 / (incl_stage_angle / mag_tau_max)^2``, ``D`` the inclination correction's mean rate
        (rad/s, about the earth frame's east and north) over ``mag_tau_max``: a gyroscope whose error
        the correction does not keep removing gets the longer average. Needs ``mag_tau_max > 0``.
        False (default): the rate's term alone.
    :param gait_lever: continuous mode, with ``gait_incl_time``: the gait's weight reads only the part
        of the accelerometer norm's deviation that a rotation cannot make: its mean square over
        ``recovery_time`` less this lever (metres) squared times the gyroscope's ``|w|^4`` low-passed
        alike (a sensor turned on a lever ``r`` reads the centripetal ``|w|^2 r``): a sensor carried
        through space (a runner's, a translated one), not one turned by a hand or a limb (0.75 m, an
        arm's length, the longest lever a hand-held or limb-worn sensor turns on, by default; 0 = the
        whole deviation).
    :param mag_offset_track: continuous mode: estimate a body-fixed field offset ``o`` (uT; a magnet
        fixed to the node) online from pairs of readings ``mag_offset_baseline`` apart, ``m_k -
        R_rel^T m_j = (I - R_rel^T) o`` with ``R_rel`` the bias-corrected gyroscope's rotation
        between them, by a recursive least squares forgotten over ``mag_offset_tau``, and take the
        part the data determine off every reading before the field's stages: ``m - w o``, ``w`` from
        the estimate's size against its covariance and its covariance against the error the field's
        tests let pass, and only an offset that came after the field's reference was learned (default
        True: docs/ahf.md "Continuous mode", its costs under "Known limits"); False: no offset
        estimated.
    :param mag_offset_tau: with ``mag_offset_track``: the estimate's forgetting time, s (default 5).
    :param mag_offset_baseline: with ``mag_offset_track``: the time between a pair's readings, s
        (default 0.25; counted in samples of the nominal rate).
    :param mag_offset_noise: with ``mag_offset_track``: the magnetometer's noise per axis, uT
        (default 0.7, BROAD's at rest).
    :param mag_offset_frame_error: with ``mag_offset_track``: the field's frame error against the
        gyroscope's rotation, relative (the magnetometer's misalignment and scale residual after
        calibration, the gyroscope's scale error): a pair's rotation by ``theta`` then misplaces the
        earth field by about this times ``2 sin(theta / 2) |b_ref|``, which the pair's covariance
        counts per axis (default 0: not counted, docs/ahf.md "Known limits").
    :param backend: "auto" (compiled if available), "c" (compiled, else ``ValueError``), "python".
    """

    name = "ahf"

    _DEFAULTS: dict[str, Any] = dict(
        rho_a=1.0, rho_m=1.0, lambda_max=2.0, lambda_min=0.1, lambda_error_gain=10.0,
        lambda_smoothing=0.97, lambda_errors="reference", gain=0.01, limit_step=True, decouple_heading=True,
        correct_predicted=True, acc_tau=2.0, acc_raw_angle=5.0, gyr_average=False, gn_damping=1e-3,
        bias_mode="adaptive", zeta=0.005, bias_motion_gain=0.07, bias_max=0.35,
        rest_gyr_dev=0.035, rest_acc_dev=0.5, rest_max_rate=0.35, rest_bias_rate=0.0087, rest_time=1.5,
        rest_lp_tau=0.5, bias_rest_tau=2.0, reject=True, gravity=9.81, acc_norm_tol=0.1, mag_norm_tol=0.06,
        mag_dip_tol=5.0, recovery_time=5.0, reinit_angle=30.0, mag_ref_tau=20.0, mag_reference=None,
        continuous=True, recovery_gain=10.0, recovery_tau=3.0, recovery_angle=10.0, mag_tau=9.0,
        mag_tau_clean=5.0, bias_motion_rate=0.5,
        mag_consistency=0.0, incl_tau=0.5, gyr_clip_rate=math.radians(125.0), recovery_hold=True, bias_first_rest=True,
        mag_inconsistency=0.7, mag_timing=0.01, mag_tau_max=36.0, mag_norm_scale=0.12, start_mean=True,
        incl_stage_angle=1.0, bias_clean_heading=True, acc_agree_angle=2.5, dip_after_rest=True,
        mag_new_time=20.0, gyr_g_sensitivity=0.1, bias_rest_kalman=True, heading_drift=True,
        heading_drift_tau_max=144.0, heading_drift_rate=0.5, heading_scale=0.01, clip_recovery=True, recovery_split=True,
        acc_mean_time=0.01, recovery_tilt=True, mag_weight_angle=True, heading_field_time=False, heading_field_spread=False,
        clip_heading_mix=True, bias_motion_kalman=False, rest_gate_sigma=0.0, mag_ref_follow=False,
        bias_motion_mean=True, gait_incl_time=9.0, gait_lever=0.75, incl_drift=False,
        mag_offset_track=True, mag_offset_tau=5.0, mag_offset_baseline=0.25, mag_offset_noise=0.7,
        mag_offset_frame_error=0.0,
        max_dt=common.DEFAULT_MAX_DT, gyr_range=common.DEFAULT_GYR_RANGE,
        acc_range=common.DEFAULT_ACC_RANGE, mag_range=common.DEFAULT_MAG_RANGE, backend="auto",
    )

    def __init__(self, sample_rate: float = 100.0, **params: Any) -> None:
        super().__init__(sample_rate)
        unknown = {k: v for k, v in params.items() if k not in self._DEFAULTS}
        common.reject_unknown(self.name, unknown)
        cfg = dict(self._DEFAULTS)
        cfg.update(params)
        self.params: dict[str, Any] = cfg
        nn, pos, rng = common.non_negative, common.positive, common.in_range
        P = [0.0] * N_PARAMS
        P[P_RATE] = self.sample_rate
        P[P_RHO_A] = nn("rho_a", cfg["rho_a"])
        P[P_RHO_M] = nn("rho_m", cfg["rho_m"])
        P[P_LAM_MAX] = nn("lambda_max", cfg["lambda_max"])
        P[P_LAM_MIN] = rng("lambda_min", cfg["lambda_min"], 0.0, P[P_LAM_MAX])
        P[P_LAM_GAIN] = nn("lambda_error_gain", cfg["lambda_error_gain"])
        P[P_LAM_SMOOTH] = rng("lambda_smoothing", cfg["lambda_smoothing"], 0.0, 0.999999)
        P[P_GAIN] = nn("gain", cfg["gain"])
        P[P_LIMIT_STEP] = _flag("limit_step", cfg["limit_step"])
        P[P_DECOUPLE] = _flag("decouple_heading", cfg["decouple_heading"])
        P[P_DAMPING] = rng("gn_damping", cfg["gn_damping"], 1e-9, 1.0)
        P[P_PREDICT_FIRST] = _flag("correct_predicted", cfg["correct_predicted"])
        P[P_ACC_TAU] = common.non_negative("acc_tau", cfg["acc_tau"])
        P[P_GYR_AVERAGE] = _flag("gyr_average", cfg["gyr_average"])
        P[P_ACC_CONE] = math.radians(rng("acc_raw_angle", cfg["acc_raw_angle"], 0.0, 180.0))
        # continuous mode weighs the raw reading by its agreement on the smaller scale of the two
        # (0: acc_raw_angle's alone)
        agree = math.radians(rng("acc_agree_angle", cfg["acc_agree_angle"], 0.0, 180.0))
        P[P_ACC_CONE_CONT] = min(P[P_ACC_CONE], agree) if agree > 0.0 else P[P_ACC_CONE]
        P[P_DIP_REST] = _flag("dip_after_rest", cfg["dip_after_rest"])
        P[P_LAM_SOURCE] = _LAMBDA_SOURCES[common.one_of("lambda_errors", cfg["lambda_errors"], _LAMBDA_SOURCES)]
        P[P_BIAS_MODE] = _BIAS_MODES[common.one_of("bias_mode", cfg["bias_mode"], _BIAS_MODES)]
        P[P_ZETA] = nn("zeta", cfg["zeta"])
        P[P_BIAS_GAIN] = nn("bias_motion_gain", cfg["bias_motion_gain"])
        P[P_BIAS_MAX] = nn("bias_max", cfg["bias_max"])
        P[P_REST_GYR] = pos("rest_gyr_dev", cfg["rest_gyr_dev"])
        P[P_REST_ACC] = pos("rest_acc_dev", cfg["rest_acc_dev"])
        P[P_REST_RATE] = pos("rest_max_rate", cfg["rest_max_rate"])
        P[P_REST_BIAS_RATE] = pos("rest_bias_rate", cfg["rest_bias_rate"])
        P[P_REST_TIME] = nn("rest_time", cfg["rest_time"])
        P[P_REST_TAU] = pos("rest_lp_tau", cfg["rest_lp_tau"])
        P[P_BIAS_REST_TAU] = pos("bias_rest_tau", cfg["bias_rest_tau"])
        P[P_REJECT] = _flag("reject", cfg["reject"])
        P[P_GRAVITY] = pos("gravity", cfg["gravity"])
        P[P_ACC_TOL] = pos("acc_norm_tol", cfg["acc_norm_tol"])
        P[P_MAG_NORM_TOL] = pos("mag_norm_tol", cfg["mag_norm_tol"])
        P[P_MAG_DIP_TOL] = math.radians(rng("mag_dip_tol", cfg["mag_dip_tol"], 0.0, 180.0))
        P[P_RECOVERY] = pos("recovery_time", cfg["recovery_time"])
        P[P_REINIT_ANGLE] = math.radians(rng("reinit_angle", cfg["reinit_angle"], 0.0, 180.0))
        P[P_MAG_REF_TAU] = pos("mag_ref_tau", cfg["mag_ref_tau"])
        P[P_CONTINUOUS] = _flag("continuous", cfg["continuous"])
        P[P_RECOVERY_GAIN] = common.in_range("recovery_gain", cfg["recovery_gain"], 1.0, 1000.0)
        P[P_RECOVERY_TAU] = pos("recovery_tau", cfg["recovery_tau"])
        P[P_RECOVERY_ANGLE] = math.radians(common.in_range("recovery_angle", cfg["recovery_angle"], 0.1, 180.0))
        P[P_INCL_TAU] = nn("incl_tau", cfg["incl_tau"])
        P[P_MAG_TAU] = nn("mag_tau", cfg["mag_tau"])
        P[P_MAG_TAU_CLEAN] = nn("mag_tau_clean", cfg["mag_tau_clean"])
        P[P_BIAS_MOTION_RATE] = nn("bias_motion_rate", cfg["bias_motion_rate"])
        P[P_MAG_CONSIST] = math.radians(rng("mag_consistency", cfg["mag_consistency"], 0.0, 180.0))
        P[P_GYR_CLIP_RATE] = nn("gyr_clip_rate", cfg["gyr_clip_rate"])
        P[P_RECOVERY_HOLD] = _flag("recovery_hold", cfg["recovery_hold"])
        P[P_BIAS_FIRST_REST] = _flag("bias_first_rest", cfg["bias_first_rest"])
        P[P_MAG_INCONS] = math.radians(rng("mag_inconsistency", cfg["mag_inconsistency"], 0.0, 180.0))
        P[P_MAG_TIMING] = nn("mag_timing", cfg["mag_timing"])
        P[P_MAG_TAU_MAX] = nn("mag_tau_max", cfg["mag_tau_max"])
        P[P_MAG_NEW_TIME] = nn("mag_new_time", cfg["mag_new_time"])
        # the g-sensitivity (deg/s per g) over the drift a rest-measured bias allows, 1 deg in mag_tau_max
        # (the cap's own principle): 1 / (m/s^2); 0 without a cap or a sensitivity
        gsens = math.radians(nn("gyr_g_sensitivity", cfg["gyr_g_sensitivity"])) / common.STANDARD_GRAVITY
        P[P_GYR_G_SENS] = gsens * P[P_MAG_TAU_MAX] / math.radians(1.0) if P[P_MAG_TAU_MAX] > 0.0 else 0.0
        P[P_BIAS_KALMAN] = _flag("bias_rest_kalman", cfg["bias_rest_kalman"])
        P[P_HDG_DRIFT] = _flag("heading_drift", cfg["heading_drift"])
        # stored as the squared rate that accumulates 1 deg over it (the cap's floor)
        P[P_HDG_FLOOR2] = (math.radians(1.0) / pos("heading_drift_tau_max", cfg["heading_drift_tau_max"])) ** 2
        P[P_HDG_RATE_MAX] = math.radians(pos("heading_drift_rate", cfg["heading_drift_rate"]))
        if P[P_HDG_DRIFT] != 0.0 and not (P[P_MAG_TAU] > 0.0 and P[P_MAG_TAU_MAX] > 0.0):
            if "heading_drift" in params:  # asked for by name: say why it cannot work
                raise ValueError("heading_drift needs mag_tau > 0 and mag_tau_max > 0 (its two averaging times), "
                                 f"got mag_tau={cfg['mag_tau']!r}, mag_tau_max={cfg['mag_tau_max']!r}")
            P[P_HDG_DRIFT] = 0.0  # the default, where the averaging times it needs are turned off: inactive
        P[P_CLIP_RECOVERY] = _flag("clip_recovery", cfg["clip_recovery"])
        P[P_RECOVERY_SPLIT] = _flag("recovery_split", cfg["recovery_split"])
        P[P_RECOVERY_TILT] = _flag("recovery_tilt", cfg["recovery_tilt"])
        P[P_MAG_WEIGHT_ANGLE] = _flag("mag_weight_angle", cfg["mag_weight_angle"])
        P[P_HDG_FIELD_TIME] = _flag("heading_field_time", cfg["heading_field_time"])
        P[P_HDG_FIELD_SPREAD] = _flag("heading_field_spread", cfg["heading_field_spread"])
        P[P_CLIP_MIX] = _flag("clip_heading_mix", cfg["clip_heading_mix"])
        P[P_BIAS_MOTION_KALMAN] = _flag("bias_motion_kalman", cfg["bias_motion_kalman"])
        P[P_REST_GATE] = nn("rest_gate_sigma", cfg["rest_gate_sigma"])
        P[P_MAG_REF_FOLLOW] = _flag("mag_ref_follow", cfg["mag_ref_follow"])
        P[P_BIAS_MOTION_MEAN] = _flag("bias_motion_mean", cfg["bias_motion_mean"])
        P[P_GAIT_TIME] = nn("gait_incl_time", cfg["gait_incl_time"])
        P[P_GAIT_LEVER] = nn("gait_lever", cfg["gait_lever"])
        hs = nn("heading_scale", cfg["heading_scale"])
        P[P_HDG_SCALE] = hs if P[P_HDG_DRIFT] != 0.0 else 0.0  # (the stage it extends; 0: inactive)
        ofs_tau = pos("mag_offset_tau", cfg["mag_offset_tau"])
        ofs_pair = pos("mag_offset_baseline", cfg["mag_offset_baseline"]) * self.sample_rate - 0.5
        ofs_noise = pos("mag_offset_noise", cfg["mag_offset_noise"])
        # (continuous mode only: 0, the stage's switch, in flags mode)
        ofs_on = _flag("mag_offset_track", cfg["mag_offset_track"]) != 0.0 and P[P_CONTINUOUS] != 0.0
        P[P_OFS_TAU] = ofs_tau if ofs_on else 0.0
        P[P_OFS_PAIR] = ofs_pair if ofs_pair > 0.5 else 0.5
        P[P_OFS_NOISE2] = 2.0 * ofs_noise * ofs_noise
        ofs_frame = nn("mag_offset_frame_error", cfg["mag_offset_frame_error"])
        P[P_OFS_FRAME2] = ofs_frame * ofs_frame
        P[P_ACC_MEAN_TIME] = nn("acc_mean_time", cfg["acc_mean_time"])
        P[P_MAG_NORM_SCALE] = nn("mag_norm_scale", cfg["mag_norm_scale"])
        P[P_START_MEAN] = _flag("start_mean", cfg["start_mean"])
        P[P_INCL_STAGE] = math.radians(rng("incl_stage_angle", cfg["incl_stage_angle"], 0.0, 180.0))
        # (incl_drift) stored as the drift rate that accumulates incl_stage_angle over mag_tau_max,
        # the window it is measured over (0: off)
        P[P_INCL_DRIFT] = 0.0
        if _flag("incl_drift", cfg["incl_drift"]) != 0.0 and P[P_CONTINUOUS] != 0.0:
            if not P[P_MAG_TAU_MAX] > 0.0:
                raise ValueError("incl_drift measures the drift over mag_tau_max, which must then be > 0, "
                                 f"got mag_tau_max={cfg['mag_tau_max']!r}")
            P[P_INCL_DRIFT] = P[P_INCL_STAGE] / P[P_MAG_TAU_MAX]
        P[P_BIAS_CLEAN] = _flag("bias_clean_heading", cfg["bias_clean_heading"])
        self._ref0 = (0.0, 0.0)
        ref = cfg["mag_reference"]
        if ref is not None:
            try:
                norm, dip = (float(x) for x in ref)
            except (TypeError, ValueError):
                raise ValueError(f"mag_reference must be (norm_uT, dip_deg), got {ref!r}") from None
            if not (math.isfinite(norm) and norm > 0 and -90.0 <= dip <= 90.0):
                raise ValueError(f"mag_reference must have norm > 0 uT and dip within +-90 deg, got {ref!r}")
            self._ref0 = (norm, -math.sin(math.radians(dip)))
            P[P_MAG_REF_FIXED] = 1.0
        P[P_MAX_DT] = pos("max_dt", cfg["max_dt"])
        P[P_GYR_RANGE] = pos("gyr_range", cfg["gyr_range"])
        P[P_ACC_RANGE] = pos("acc_range", cfg["acc_range"])
        P[P_MAG_RANGE] = pos("mag_range", cfg["mag_range"])
        self._p = np.array(P, dtype=float)
        self._p_tuple = tuple(P)
        self.backend = accel.resolve_backend(cfg["backend"])
        self._sbuf = bytearray(8 * N_STATE)
        self._sa = np.frombuffer(self._sbuf)  # (float64, zeros, writable; the plain-Python stepper reads the bytes)
        self._qv = self._sa[:4]  # a view: the state array is only ever written in place
        self._py: _PyStepper | None = None
        if self.backend == "c":
            mod = accel.module()
            self._stepfn, self._batchfn, self._pp = mod.step, mod.batch, self._p
            # per-sample calls go straight to C, which holds the parameter and state buffers open
            # (the arrays can then not be resized, only written in place, as this class does)
            self._stepper = mod.Stepper(self._p, self._s, self._qv.copy)
            self.update = self._stepper.update  # type: ignore[method-assign]
            self.update_rows = self._stepper.rows  # type: ignore[method-assign]
            self.update_rows_arrays = self._stepper.rows_arrays  # type: ignore[method-assign]
        else:
            self._stepfn, self._batchfn, self._pp = _py_step, _py_batch, self._p_tuple
            self._py = _PyStepper(self._p_tuple, self._sa, self._sbuf)
            self.update = self._py.update  # type: ignore[method-assign]
        self.reset()

    @property
    def _s(self) -> np.ndarray:
        """The state vector (N_STATE,) float64, only ever written in place (with the plain-Python
        backend, the per-sample update's list written into it first: :class:`_PyStepper`)."""
        py = self._py
        if py is not None and py.dirty:
            py.flush()
        return self._sa

    def __getstate__(self) -> dict[str, Any]:
        # the compiled stepper holds raw buffers: copy and pickle by parameters and state instead
        return {"sample_rate": self.sample_rate, "params": dict(self.params), "state": self.state}

    def __setstate__(self, d: dict[str, Any]) -> None:
        self.__init__(d["sample_rate"], **d["params"])
        self.state = d["state"]

    # ---- OrientationFilter ------------------------------------------------------------------------
    def update(self, gyr, acc, mag=None, dt: float | None = None) -> np.ndarray:
        """Advance one sample; returns the orientation (4,). See :class:`OrientationFilter`.

        With the compiled backend the instance's ``update`` is the compiled twin of this method.
        """
        self._stepfn(self._pp, self._s, gyr, acc, mag, dt)
        return self._qv.copy()

    def update_batch(self, gyr, acc, mag=None, dt=None, internals: bool = False):
        """Run over ``(N, 3)`` arrays; returns ``(N, 4)``. ``mag`` rows with a NaN are 6-axis samples;
        ``dt`` is None, a scalar or ``(N,)`` (NaN entries mean the nominal step).

        With ``internals=True`` returns ``(q, values)``: ``values`` maps each name of :attr:`internals`
        to an array with one row per sample, what :attr:`internals` gives after that sample (see
        :func:`internals_of`). The states are taken in blocks, so memory stays bounded.
        """
        gyr = np.ascontiguousarray(gyr, dtype=float)
        acc = np.ascontiguousarray(acc, dtype=float)
        n = gyr.shape[0] if gyr.ndim == 2 else -1
        if gyr.shape != (n, 3) or acc.shape != (n, 3):
            raise ValueError(f"gyr and acc must be (N, 3) arrays of one length, got {gyr.shape}, {acc.shape}")
        if mag is not None:
            mag = np.ascontiguousarray(mag, dtype=float)
            if mag.shape != (n, 3):
                raise ValueError(f"mag must be (N, 3) like gyr, got {mag.shape}")
        if dt is not None and np.ndim(dt) != 0:
            dt = np.ascontiguousarray(dt, dtype=float)
            if dt.shape != (n,):
                raise ValueError(f"dt must be a scalar or (N,), got shape {dt.shape}")
        elif dt is not None:
            dt = float(dt)
        out = np.empty((n, 4))
        if not internals:
            self._batchfn(self._pp, self._s, gyr, acc, mag, dt, out)
            return out
        block = min(n, _STATE_BLOCK)
        states = np.empty((block, N_STATE))
        values: dict[str, np.ndarray] | None = None
        for a in range(0, max(n, 1), max(block, 1)):
            b = min(n, a + block)
            rows = states[:b - a]
            self._batchfn(self._pp, self._s, gyr[a:b], acc[a:b], None if mag is None else mag[a:b],
                          dt if not isinstance(dt, np.ndarray) else dt[a:b], out[a:b], rows)
            part = internals_of(rows)
            if b - a == n:  # one block: its arrays (new ones, not views of states) are the result
                values = part
                break
            if values is None:
                values = {k: np.empty((n,) + v.shape[1:], dtype=v.dtype) for k, v in part.items()}
            for k, v in part.items():
                values[k][a:b] = v
        if values is None:  # no samples: empty arrays of the right shapes
            values = {k: v[:0] for k, v in internals_of(self._s[None, :]).items()}
        return out, values

    def update_rows(self, gyrs, accs, mags, dts, out: np.ndarray | None, states: np.ndarray | None) -> None:
        """``N`` samples, item ``i`` of each sequence being what :meth:`update` takes (``gyr``, ``acc``,
        ``mag`` or None, ``dt`` or None), each stepped exactly as :meth:`update` steps it, into the
        caller's arrays (the daemon calls it once per node and read pass): ``out`` (N, 4) gets the
        orientation after each sample, ``states`` (N, N_STATE) or ``None`` the state after each sample
        (for :data:`AhfInternals`).

        With the compiled backend the instance's ``update_rows`` is the compiled twin of this method.
        """
        step, pp, s = self._stepfn, self._pp, self._s
        n = out.shape[0] if out is not None else len(gyrs)
        if not (len(gyrs) == len(accs) == len(mags) == len(dts) == n) or (out is None and states is None):
            raise ValueError(f"update_rows(): every sequence must have {n} rows, and out or states be given")
        for i in range(n):
            step(pp, s, gyrs[i], accs[i], mags[i], dts[i])
            if out is not None:
                out[i] = s[:4]
            if states is not None:
                states[i] = s

    def update_rows_arrays(self, gyr: np.ndarray, acc: np.ndarray, mag: np.ndarray, has_mag: bytes, dts,
                           out: np.ndarray | None, states: np.ndarray | None) -> None:
        """:meth:`update_rows` for samples held as (N, 3) float64 arrays: ``has_mag`` N bytes, 0 where
        the sample has no magnetometer reading (its ``mag`` row is then ignored, as ``mag=None``).
        ``out`` may be ``None`` when ``states`` is given (the orientation is its first four columns)."""
        self.update_rows(list(gyr), list(acc), [m if h else None for m, h in zip(mag, has_mag)], dts, out,
                         states)

    def reset(self, keep_bias: bool = False, gap: float = math.inf) -> None:
        """Start over: the next sample initialises the orientation (see :meth:`OrientationFilter.reset`).

        ``keep_bias=True`` is a warm start after ``gap`` seconds without data (a link that dropped and
        came back; docs/ahf.md "A warm re-initialisation"): what belongs to the chip is kept, the
        gyroscope bias (3,), its information ``bias_rest_time`` predicted over the gap by the random walk
        the rest's Kalman filter assumes (``T <- T / (1 + gap T / bias_rest_tau^2)``: the variance
        grows by ``q gap``), the resting gyroscope's noise and the largest reading seen; the orientation
        and everything tied to it start over, ``rest_seen`` (a rest confirmed the orientation's
        references too) and the field reference (the place's, learned again) included. An unknown
        ``gap`` (``inf``, the default) keeps the bias value with no information left.
        """
        s = self._s
        kept = None
        if keep_bias:
            if not gap >= 0.0:
                raise ValueError(f"gap must be a number of seconds >= 0 (inf: unknown), got {gap!r}")
            p = self._p
            T = float(s[S_BIAS_REST_T])
            if T > 0.0:
                tau = float(p[P_BIAS_REST_TAU])
                T = T / (1.0 + gap * T / (tau * tau))
            kept = (s[S_BIAS:S_BIAS + 3].copy(), T, float(s[S_REST_NOISE]), float(s[S_GYR_MAX]))
        s[:] = 0.0
        s[0] = 1.0
        s[S_LAMBDA] = self._p[P_LAM_MAX]
        s[S_LAMBDA_A] = self._p[P_LAM_MAX]
        s[S_REF_NORM], s[S_REF_UP] = self._ref0
        if kept is not None:
            s[S_BIAS:S_BIAS + 3] = kept[0]
            s[S_BIAS_REST_T], s[S_REST_NOISE], s[S_GYR_MAX] = kept[1:]

    @property
    def quaternion(self) -> np.ndarray:
        return self._s[:4].copy()

    @property
    def state(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        i = 0
        for name, n in STATE_FIELDS:
            out[name] = self._s[i:i + n].copy() if n > 1 else float(self._s[i])
            i += n
        return out

    @state.setter
    def state(self, value: dict[str, Any]) -> None:
        if not isinstance(value, dict):
            raise ValueError("state must be a dict as returned by AdaptiveHybridFilter.state")
        s = self._s.copy()
        i = 0
        for name, n in STATE_FIELDS:
            if name not in value:
                raise ValueError(f"state is missing {name!r}")
            v = np.asarray(value[name], dtype=float).reshape(-1)
            if v.shape != (n,) or not np.all(np.isfinite(v)):
                raise ValueError(f"state[{name!r}] must be {n} finite number(s)")
            s[i:i + n] = v
            i += n
        qn = float(np.linalg.norm(s[:4]))
        if not qn > 1e-12:
            raise ValueError("state['q'] must be a non-zero quaternion")
        if abs(qn - 1.0) > 1e-12:  # leave a unit quaternion bit for bit as it is
            s[:4] /= qn
        self._s[:] = s

    @property
    def internals(self) -> dict[str, Any]:
        """The values of :func:`internals_of` for the current state, as Python scalars (bool, int,
        float), (3,) arrays, and ``mag_ref`` None until a geomagnetic reference exists."""
        return _internals_one(self._s)

    def internals_snapshot(self) -> StateInternals:
        """:attr:`internals` as of now, for a reader that comes later: a copy of the state (49 floats)
        that builds the values on first read, instead of the dictionary (the daemon makes one per
        sample; most outputs never read it, the Rerun output converts a whole chunk at once)."""
        return AhfInternals(self._s.copy())


def _flag(name: str, value: Any) -> float:
    """A bool setting as its parameter-vector entry (1.0 or 0.0)."""
    return 1.0 if common.boolean(name, value) else 0.0
