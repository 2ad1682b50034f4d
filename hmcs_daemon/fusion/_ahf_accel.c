/*
 * Compiled twin of the Adaptive Hybrid Filter step in hmcs_daemon/fusion/ahf.py.
 *
 * The pure-Python function ahf._step is the reference: this file performs the same arithmetic in the
 * same order on the same flat parameter and state vectors (layouts: the P_* and S_* constants of
 * ahf.py, mirrored below), so both backends agree to rounding. Build with floating-point contraction
 * off (setup.py passes -ffp-contract=off) so no fused multiply-add changes the rounding.
 *
 *   step(params, state, gyr, acc, mag, dt)        one sample; state updated in place; returns None
 *   batch(params, state, gyr, acc, mag, dt, out[, states])  N samples over (N,3) float64 arrays; out (N,4);
 *                                                 states (N, N_STATE) or None: the state after each sample
 *
 * Units: rad/s, m/s^2, microtesla, seconds. Quaternions [w, x, y, z], body to ENU earth.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <string.h>
#ifdef HMCS_NUMPY
/* Built with numpy's headers (setup.py, when numpy is installed): a per-sample call reads its (3,)
 * float64 arrays and returns the orientation through numpy's C API, not the buffer protocol (whose
 * export costs more than the step itself). Without them the buffer and sequence paths do the same. */
#define NPY_NO_DEPRECATED_API NPY_1_7_API_VERSION
#include <numpy/arrayobject.h>
#endif

#define LAYOUT_VERSION 45

enum {
    P_RATE, P_RHO_A, P_RHO_M, P_LAM_MAX, P_LAM_MIN, P_LAM_GAIN, P_LAM_SMOOTH, P_GAIN,
    P_LIMIT_STEP, P_DECOUPLE, P_DAMPING, P_BIAS_MODE, P_ZETA, P_BIAS_GAIN, P_BIAS_MAX,
    P_REST_GYR, P_REST_ACC, P_REST_RATE, P_REST_TIME, P_REST_TAU, P_BIAS_REST_TAU,
    P_REJECT, P_GRAVITY, P_ACC_TOL, P_MAG_NORM_TOL, P_MAG_DIP_TOL, P_RECOVERY, P_REINIT_ANGLE,
    P_MAG_REF_TAU, P_MAG_REF_FIXED, P_MAX_DT, P_GYR_RANGE, P_ACC_RANGE, P_MAG_RANGE,
    P_PREDICT_FIRST, P_LAM_SOURCE, P_ACC_TAU, P_REST_BIAS_RATE, P_GYR_AVERAGE, P_ACC_CONE,
    P_CONTINUOUS, P_RECOVERY_GAIN, P_MAG_TAU, P_BIAS_MOTION_RATE, P_MAG_CONSIST, P_RECOVERY_TAU,
    P_RECOVERY_ANGLE, P_INCL_TAU, P_MAG_TAU_CLEAN, P_GYR_CLIP_RATE, P_RECOVERY_HOLD, P_BIAS_FIRST_REST,
    P_MAG_INCONS, P_MAG_TIMING, P_MAG_TAU_MAX, P_MAG_NORM_SCALE, P_START_MEAN, P_INCL_STAGE, P_BIAS_CLEAN,
    P_ACC_CONE_CONT,  /* the raw reading's agreement cone in continuous mode, rad (derived) */
    P_DIP_REST,       /* continuous mode: eq. 21's reference error counts the dip once a rest is seen */
    P_MAG_NEW_TIME = 61,  /* continuous mode: persistence time of a field off a rest-confirmed reference, s */
    P_GYR_G_SENS = 62,    /* (derived) g-sensitivity over the drift a measured bias allows, 1/(m/s^2) */
    P_BIAS_KALMAN = 63,   /* continuous mode: the bias at rest as a random-walk Kalman filter (flag) */
    P_HDG_DRIFT = 64,     /* continuous mode: the heading's drift rate from its innovation's trend (flag) */
    P_HDG_FLOOR2 = 65,    /* (derived) the squared drift rate below which the heading cap stops growing */
    P_HDG_RATE_MAX = 66,  /* continuous mode: the scale of the heading rates the drift estimate takes in, rad/s */
    P_CLIP_RECOVERY = 67, /* continuous mode: after a clipped gyroscope, the heading as the mean of the fields since (flag) */
    P_RECOVERY_SPLIT = 68,  /* continuous mode: the inclination's own recovery level, the field's part by the rate (flag) */
    P_ACC_MEAN_TIME = 69,   /* continuous mode: the accelerometer read as its gyro-compensated mean over this time, s */
    P_RECOVERY_TILT = 70,   /* continuous mode: the field's recovery thresholds widened by tan(dip) times the accelerometer-made tilt (flag) */
    P_MAG_WEIGHT_ANGLE = 71, /* continuous mode: the Cauchy weight's blend measures the inconsistency against the norm tolerance's angle (flag) */
    P_HDG_FIELD_TIME = 72,  /* continuous mode: the heading's lengthened time constant at most its base plus the time of field readings since a rest (flag) */
    P_CLIP_MIX = 73,        /* continuous mode (clip_recovery): the heading's step after a clip the two hypotheses' steps mixed (flag) */
    P_BIAS_MOTION_KALMAN = 74, /* continuous mode: the motion bias learning as a second measurement of the rest bias's Kalman filter (flag) */
    P_REST_GATE = 75,  /* continuous mode: the rest bias's update weighed by its innovation against the rest's noise, in standard deviations (0 = off) */
    P_MAG_REF_FOLLOW = 76,  /* continuous mode: the field reference learned from the readings at the correction's weight (flag) */
    P_OFS_TAU = 77,     /* continuous mode (mag_offset_track): the body-fixed field offset's forgetting time, s (0 = off) */
    P_OFS_PAIR = 78,    /* (derived) the offset estimate's baseline in samples, less half a sample */
    P_OFS_NOISE2 = 79,  /* (derived) twice the magnetometer's noise variance per axis, uT^2 */
    P_BIAS_MOTION_MEAN = 80,  /* continuous mode: before a rest, the motion learning's rate factor from the mean rate over its own time (flag) */
    P_GAIT_TIME = 81,  /* continuous mode: while the accelerometer shows a gait, the inclination time constant at least this, s (0 = off) */
    P_OFS_FRAME2 = 82,  /* (mag_offset_track, derived) the squared frame error of the field against the gyroscope's rotation, relative (0 = none) */
    P_HDG_FIELD_SPREAD = 83,  /* continuous mode: heading_field_time's bound by the share of the field's deviation since a rest that scatters (flag) */
    P_GAIT_LEVER = 84,  /* continuous mode (gait_incl_time): the gait's norm deviation less what a rotation on a lever this long makes, m (0 = off) */
    P_INCL_DRIFT = 85,  /* (incl_drift, derived) incl_stage_angle over mag_tau_max: the inclination's drift term is its correction's measured mean rate over this rate, rad/s (0 = off) */
    P_HDG_SCALE = 86,  /* continuous mode (heading_drift): the gyroscope's scale error the drift stage learns, relative, one sigma (0 = off) */
    N_PARAMS
};

enum {
    S_Q = 0, S_BIAS = 4, S_ERR_LP = 7, S_LAMBDA, S_ACC_ERR, S_MAG_ERR, S_REF_NORM, S_REF_UP, S_INIT,
    S_ACC_T, S_MAG_T, S_STUCK_T, S_REST_T, S_GYR_LP = 18, S_ACC_LP = 21, S_FLAGS = 24, S_LP_INIT,
    S_AE = 26, S_AE_INIT = 29, S_REST_SEEN = 30, S_AE2 = 31,
    S_GPREV = 34, S_GPREV_INIT = 37,
    S_ERR_LP_A = 38, S_LAMBDA_A, S_BOOST, S_MAG_DIST, S_ACC_W, S_MAG_W, S_REST_W, S_MAG_E = 45,
    S_MAG_E_INIT = 48, S_CLIP = 49, S_GYR_MAX = 52, S_MAG_INCONS = 53, S_RATE2_LP,
    S_START_T = 55, S_START_W = 56, S_START_E = 57, S_STAGE2_LP = 58, S_INCL_RATE2_LP,
    S_LIN2_LP = 60,  /* low-pass of the squared deviation of the accelerometer norm from g */
    S_BIAS_REST_T = 61,  /* the rest bias's information: the time of resting gyroscope it is worth, s */
    S_HDG_LP = 62,        /* the heading innovation low-passed over mag_tau, in the estimate's frame, rad */
    S_HDG_RATE = 63,      /* the heading's drift rate measured from that low-pass's trend, rad/s */
    S_HDG_RATE_VAR = 64,  /* the spread (mean square about it) of the rates it is the mean of */
    S_CLIP_U = 65,        /* the clip's share of the recovery level (0..1) */
    S_CLIP_T = 66,        /* the field readings since the clip that measure the heading, s */
    S_CLIP_H = 67,        /* S_CLIP_U times the accelerometer's agreement with the predicted vertical */
    S_BOOST_INCL = 68,    /* (recovery_split) the inclination's recovery level, 0..1 */
    S_ACC_MEAN = 69,      /* 69..71 (acc_mean_time) the accelerometer's gyro-compensated mean, body frame */
    S_ACC_ROT = 72,       /* (recovery_tilt) the inclination correction's rotation about north, leaky sum over recovery_tau, rad */
    S_ACC_ROT_SLOW = 73,  /* (recovery_tilt) the same over mag_tau_max: the gyroscope's steady drift about north, rad */
    S_HDG_FIELD_T = 74,   /* (heading_field_time) the time of field readings since a rest, weighted by the field's weight, s */
    S_REST_NOISE = 75,    /* (rest_gate_sigma) the resting gyroscope's mean squared deviation from its low-pass, three axes summed, (rad/s)^2 */
    /* (mag_offset_track) the body-fixed field offset's estimate from pairs of readings mag_offset_baseline apart */
    S_OFS_M = 76,  /* 76..78 the raw field reading at the pair's start, body frame, uT (0: no pair yet) */
    S_OFS_Q = 79,  /* 79..81 the gyroscope's rotation since then, vector part (scalar part >= 0) */
    S_OFS_N = 82,  /* samples since the pair's start */
    S_OFS_I = 83,  /* 83..88 the estimate's information (1/uT^2): xx, xy, xz, yy, yz, zz */
    S_OFS_O = 89,  /* 89..91 the offset estimate, body frame, uT */
    S_GYR_MEAN = 92,      /* 92..94 (bias_motion_mean) the bias-corrected rate's mean over 1 / bias_motion_gain until a rest, body frame, rad/s */
    S_GYR_MEAN_T = 95,    /* (bias_motion_mean) the time that mean has averaged since the start, s */
    S_OFS_MREF = 96,  /* 96..98 (mag_offset_track) the raw field reading the reference was learned from, body frame, uT (0: none yet) */
    S_OFS_MD = 100,   /* 100..102 (mag_offset_track) the pair's start reading's rate of change from the rotation, w x m, uT/s */
    S_OFS_LLR = 99,    /* (mag_offset_track) evidence that the offset was there when the reference was learned (log-likelihood ratio, -36..36) */
    S_SPREAD_T = 103,    /* (heading_field_spread) the time away from rest since the last rest, s */
    S_SPREAD_MEAN = 104, /* (heading_field_spread) the mean of |m| / ref - 1 over that time */
    S_SPREAD_VAR = 105,  /* (heading_field_spread) its mean square about that mean over that time */
    S_GAIT_W4 = 106,  /* (gait_lever) low-pass of the gyroscope's |w|^4 over recovery_time, (rad/s)^4 */
    S_INCL_DRIFT = 107,  /* 107..108 (incl_drift) the inclination correction's rotation about earth east, north: leaky sums over mag_tau_max, rad */
    S_INCL_DRIFT_T = 109,  /* (incl_drift) the time those sums hold, s */
    S_HS_WLP = 110,   /* (heading_scale) the bias-corrected rate about earth Up, low-passed over mag_tau, rad/s */
    S_HS_MEAN = 111,  /* 111..112 the means of that low-pass and of its rate of change over mag_tau_max */
    S_HS_VAR = 113,   /* 113..115 their variances and covariance about the means: (w, w), (w, dw), (dw, dw) */
    S_HS_COV = 116,   /* 116..117 the drift rate's residual's covariance with each */
    N_STATE = 118
};

enum {
    ACC_INVALID = 1, MAG_INVALID = 2, MAG_MISSING = 4, GYR_INVALID = 8, ACC_REJECTED = 16,
    MAG_REJECTED = 32, ACC_RECOVERY = 64, MAG_RECOVERY = 128, DT_REPLACED = 256, REST = 512,
    REINIT = 1024, MAG_REF_SET = 2048, GYR_SATURATED = 4096, ACC_SATURATED = 8192
};

#define SATURATION_FRACTION 0.98
#define TINY2 1e-24
#define TINY 1e-12

static inline double dmin(double a, double b) { return b < a ? b : a; }  /* Python min(a, b) */
static inline double dmax(double a, double b) { return b > a ? b : a; }  /* Python max(a, b) */
static inline double clip(double x, double lo, double hi) { return dmax(lo, dmin(hi, x)); }

/* ---- small maths, each the twin of a function in ahf.py ------------------------------------------ */

static void from_rows(double m00, double m01, double m02, double m10, double m11, double m12,
                      double m20, double m21, double m22, double *q)
{
    double t = m00 + m11 + m22, s, w, x, y, z, n;
    if (t > 0) {
        s = 2.0 * sqrt(1.0 + t);
        w = 0.25 * s; x = (m21 - m12) / s; y = (m02 - m20) / s; z = (m10 - m01) / s;
    } else if (m00 > m11 && m00 > m22) {
        s = 2.0 * sqrt(1.0 + m00 - m11 - m22);
        w = (m21 - m12) / s; x = 0.25 * s; y = (m01 + m10) / s; z = (m02 + m20) / s;
    } else if (m11 > m22) {
        s = 2.0 * sqrt(1.0 + m11 - m00 - m22);
        w = (m02 - m20) / s; x = (m01 + m10) / s; y = 0.25 * s; z = (m12 + m21) / s;
    } else {
        s = 2.0 * sqrt(1.0 + m22 - m00 - m11);
        w = (m10 - m01) / s; x = (m02 + m20) / s; y = (m12 + m21) / s; z = 0.25 * s;
    }
    n = sqrt(w * w + x * x + y * y + z * z);
    w = w / n; x = x / n; y = y / n; z = z / n;
    if (w < 0) { w = -w; x = -x; y = -y; z = -z; }
    q[0] = w; q[1] = x; q[2] = y; q[3] = z;
}

/* up (ax, ay, az) unit; mag may be NULL */
static void from_acc_mag(double ax, double ay, double az, const double *mag, double *q)
{
    if (mag) {
        double mx = mag[0], my = mag[1], mz = mag[2];
        double ex = my * az - mz * ay, ey = mz * ax - mx * az, ez = mx * ay - my * ax;
        double n = sqrt(ex * ex + ey * ey + ez * ez);
        if (n > 1e-9) {
            double nx, ny, nz;
            ex /= n; ey /= n; ez /= n;
            nx = ay * ez - az * ey; ny = az * ex - ax * ez; nz = ax * ey - ay * ex;
            from_rows(ex, ey, ez, nx, ny, nz, ax, ay, az, q);
            return;
        }
    }
    {
        double s = sqrt(ay * ay + ax * ax), half, k;
        if (s < 1e-12) {
            if (az > 0) { q[0] = 1.0; q[1] = 0.0; } else { q[0] = 0.0; q[1] = 1.0; }
            q[2] = 0.0; q[3] = 0.0;
            return;
        }
        half = 0.5 * atan2(s, az);
        k = sin(half) / s;
        q[0] = cos(half); q[1] = ay * k; q[2] = -ax * k; q[3] = 0.0;
    }
}

static const double UP[3] = {0.0, 0.0, 1.0};  /* gravity reference of eq. 6: earth Up */

static void predict(const double *q, const double *r, double *f)
{
    double w = q[0], x = q[1], y = q[2], z = q[3], r0 = r[0], r1 = r[1], r2 = r[2];
    f[0] = (w * w + x * x - y * y - z * z) * r0 + 2.0 * (x * y + w * z) * r1 + 2.0 * (x * z - w * y) * r2;
    f[1] = 2.0 * (x * y - w * z) * r0 + (w * w - x * x + y * y - z * z) * r1 + 2.0 * (y * z + w * x) * r2;
    f[2] = 2.0 * (x * z + w * y) * r0 + 2.0 * (y * z - w * x) * r1 + (w * w - x * x - y * y + z * z) * r2;
}

/* predict(q, UP, f), the same values (ahf._stage_inclination writes it out alike): with q finite and its
   squares' sum far from overflow, each component is its third term plus zeros, itself unless that is 0 */
static inline void predict_up(const double *q, double *f)
{
    double w = q[0], x = q[1], y = q[2], z = q[3], ww = w * w, xx = x * x, yy = y * y, zz = z * z;
    double f0 = 2.0 * (x * z - w * y), f1 = 2.0 * (y * z + w * x), f2 = ww - xx - yy + zz;
    if (f0 != 0.0 && f1 != 0.0 && f2 != 0.0 && ww + xx + yy + zz < 1e300) { f[0] = f0; f[1] = f1; f[2] = f2; }
    else predict(q, UP, f);
}

static void jacobian(const double *q, const double *r, double J[3][4])
{
    double w = q[0], x = q[1], y = q[2], z = q[3], r0 = r[0], r1 = r[1], r2 = r[2];
    J[0][0] = 2 * (w * r0 + z * r1 - y * r2);  J[0][1] = 2 * (x * r0 + y * r1 + z * r2);
    J[0][2] = 2 * (-y * r0 + x * r1 - w * r2); J[0][3] = 2 * (-z * r0 + w * r1 + x * r2);
    J[1][0] = 2 * (-z * r0 + w * r1 + x * r2); J[1][1] = 2 * (y * r0 - x * r1 + w * r2);
    J[1][2] = 2 * (x * r0 + y * r1 + z * r2);  J[1][3] = 2 * (-w * r0 - z * r1 + y * r2);
    J[2][0] = 2 * (y * r0 - x * r1 + w * r2);  J[2][1] = 2 * (z * r0 - w * r1 - x * r2);
    J[2][2] = 2 * (w * r0 + z * r1 - y * r2);  J[2][3] = 2 * (x * r0 + y * r1 + z * r2);
}

/* the rows of one reference r into the normal equations; fp is predict(q, r) when the caller has it (else NULL) */
static void accumulate(double *A, double *b, const double *q, const double *r, const double *fp, const double *meas,
                       double rho)
{
    double f[3], J[3][4], rr = rho * rho, e0, e1, e2, w = q[0], x = q[1], y = q[2], z = q[3];
    int i, j;
    if (fp) { f[0] = fp[0]; f[1] = fp[1]; f[2] = fp[2]; }
    else predict(q, r, f);
    if (r == UP && w != 0.0 && x != 0.0 && y != 0.0 && z != 0.0 && w * w + x * x + y * y + z * z < HUGE_VAL) {
        /* the Jacobian at Up, the same values (ahf._direction_one): with q finite the products by Up's
           zeros are zeros, and each entry's one nonzero component plus or minus zeros is itself */
        double tw = 2.0 * w, tx = 2.0 * x, ty = 2.0 * y, tz = 2.0 * z;
        J[0][0] = -ty; J[0][1] = tz; J[0][2] = -tw; J[0][3] = tx;
        J[1][0] = tx;  J[1][1] = tw; J[1][2] = tz;  J[1][3] = ty;
        J[2][0] = tw;  J[2][1] = -tx; J[2][2] = -ty; J[2][3] = tz;
    } else {
        jacobian(q, r, J);
    }
    e0 = f[0] - meas[0]; e1 = f[1] - meas[1]; e2 = f[2] - meas[2];
    for (i = 0; i < 4; i++) {
        double ji0 = J[0][i], ji1 = J[1][i], ji2 = J[2][i];
        b[i] += rr * (ji0 * e0 + ji1 * e1 + ji2 * e2);
        for (j = 0; j <= i; j++)  /* lower triangle: all that solve4 reads */
            A[4 * i + j] += rr * (ji0 * J[0][j] + ji1 * J[1][j] + ji2 * J[2][j]);
    }
}

/* Cholesky solve of A x = b (lower triangle of A read), written out in the order of ahf._solve4 */
static int solve4(const double *A, const double *b, double *x)
{
    double s, l00, l10, l11, l20, l21, l22, l30, l31, l32, l33, y0, y1, y2, y3;
    s = A[0];
    if (!(s > 0.0)) return 0;
    l00 = sqrt(s);
    l10 = A[4] / l00;
    s = A[5] - l10 * l10;
    if (!(s > 0.0)) return 0;
    l11 = sqrt(s);
    l20 = A[8] / l00;
    l21 = (A[9] - l20 * l10) / l11;
    s = A[10] - l20 * l20 - l21 * l21;
    if (!(s > 0.0)) return 0;
    l22 = sqrt(s);
    l30 = A[12] / l00;
    l31 = (A[13] - l30 * l10) / l11;
    l32 = (A[14] - l30 * l20 - l31 * l21) / l22;
    s = A[15] - l30 * l30 - l31 * l31 - l32 * l32;
    if (!(s > 0.0)) return 0;
    l33 = sqrt(s);
    y0 = b[0] / l00;
    y1 = (b[1] - l10 * y0) / l11;
    y2 = (b[2] - l20 * y0 - l21 * y1) / l22;
    y3 = (b[3] - l30 * y0 - l31 * y1 - l32 * y2) / l33;
    x[3] = y3 / l33;
    x[2] = (y2 - l32 * x[3]) / l22;
    x[1] = (y1 - l21 * x[2] - l31 * x[3]) / l11;
    x[0] = (y0 - l10 * x[1] - l20 * x[2] - l30 * x[3]) / l00;
    return 1;
}

static double cross_l1(const double *u, const double *v)
{
    return (fabs(u[1] * v[2] - u[2] * v[1]) + fabs(u[2] * v[0] - u[0] * v[2])) + fabs(u[0] * v[1] - u[1] * v[0]);
}

/* |u x v| and u . v: the angle between u and v is atan2(*s, *c) */
static inline void cross_dot(const double *u, const double *v, double *s, double *c)
{
    double cx = u[1] * v[2] - u[2] * v[1], cy = u[2] * v[0] - u[0] * v[2], cz = u[0] * v[1] - u[1] * v[0];
    *s = sqrt(cx * cx + cy * cy + cz * cz);
    *c = u[0] * v[0] + u[1] * v[1] + u[2] * v[2];
}

static double angle(const double *u, const double *v)
{
    double s, c;
    cross_dot(u, v, &s, &c);
    return atan2(s, c);
}

static void rotate(const double *q, const double *v, double *o)
{
    double w = q[0], x = q[1], y = q[2], z = q[3];
    double tx = 2.0 * (y * v[2] - z * v[1]), ty = 2.0 * (z * v[0] - x * v[2]), tz = 2.0 * (x * v[1] - y * v[0]);
    o[0] = v[0] + w * tx + (y * tz - z * ty);
    o[1] = v[1] + w * ty + (z * tx - x * tz);
    o[2] = v[2] + w * tz + (x * ty - y * tx);
}

static void tilt_fix(double *q, const double *ah)
{
    static const double up[3] = {0.0, 0.0, 1.0};
    double f[3], cx, cy, cz, s, c, half, k, rw, rx, ry, rz, w, x, y, z;
    predict(q, up, f);
    cx = ah[1] * f[2] - ah[2] * f[1]; cy = ah[2] * f[0] - ah[0] * f[2]; cz = ah[0] * f[1] - ah[1] * f[0];
    s = sqrt(cx * cx + cy * cy + cz * cz);
    c = ah[0] * f[0] + ah[1] * f[1] + ah[2] * f[2];
    if (s < 1e-12) return;
    half = 0.5 * atan2(s, c);
    k = sin(half) / s;
    rw = cos(half); rx = cx * k; ry = cy * k; rz = cz * k;
    w = q[0]; x = q[1]; y = q[2]; z = q[3];
    q[0] = w * rw - x * rx - y * ry - z * rz;
    q[1] = w * rx + x * rw + y * rz - z * ry;
    q[2] = w * ry - x * rz + y * rw + z * rx;
    q[3] = w * rz + x * ry - y * rx + z * rw;
}

/* smoothstep: 0 below lo, 1 above hi, a C1 cubic between (twin of ahf._smooth) */
static double smooth(double x, double lo, double hi)
{
    double t;
    if (!(x > lo)) return 0.0;
    if (!(x < hi)) return 1.0;
    t = (x - lo) / (hi - lo);
    return t * t * (3.0 - 2.0 * t);
}

/* an angle atan2(s, c) (s >= 0) certainly not above lo, without the atan2: atan(s / c) < s / c, so
   s < c lo (1 - 1e-6) (c > 0, rounded) puts the computed angle below lo by far more than atan2's error
   (under one ulp); smooth() of it, from lo, is then 0, the same double as with the atan2 */
static inline int angle_below(double s, double c, double lo)
{
    return c > 0.0 && s < c * (lo * (1.0 - 1e-6));
}

/* smooth(angle(u, v), lo, hi), the atan2 skipped where angle_below() shows the result is 0 */
static double smooth_angle(const double *u, const double *v, double lo, double hi)
{
    double s, c;
    cross_dot(u, v, &s, &c);
    if (angle_below(s, c, lo)) return 0.0;
    return smooth(atan2(s, c), lo, hi);
}

/* eqs. 24-25 (twin of ahf._bias_step): add gk times the rate 2 q^-1 * d (vector part) of direction d
   to the bias, each component bounded by bmax */
static void bias_step(double *S, double qw, double qx, double qy, double qz, double dw, double dx, double dy,
                      double dz, double gk, double bmax)
{
    double e[3];
    int i;
    e[0] = 2.0 * (qw * dx - qx * dw - qy * dz + qz * dy);
    e[1] = 2.0 * (qw * dy + qx * dz - qy * dw - qz * dx);
    e[2] = 2.0 * (qw * dz - qx * dy + qy * dx - qz * dw);
    for (i = 0; i < 3; i++) {
        double b = S[S_BIAS + i] + gk * e[i];
        S[S_BIAS + i] = dmax(-bmax, dmin(bmax, b));
    }
}

/* ---- the step (twin of ahf._step): one function per stage, in the order of docs/ahf.md ---------- */


/* what one step's stages hand on to the later ones (twin of ahf._StepValues; this sample's locals,
   the state is S). Each stage sets the fields listed under it on every path it takes. */
struct step_values {
    /* the sample (step_values_init): readings (NULL when unusable), dt resolved, mode switches */
    const double *gyr, *acc, *mag;
    double dt, g0;
    int gyr_saturated, flags, cont, fixed_ref, reject;
    double an, ah[3], mn, mh[3];  /* norms and unit vectors of acc and mag (0 without the reading) */
    /* disturbance */
    int acc_dist, have_ref, dip_ok, acc_use, mag_use;
    double w_raw, m_up, norm_dev, dip_dev, w_mag;
    /* rest */
    int rest;
    double w_rest;
    /* clipping */
    double w_clip;
    /* predict */
    double q[4], wx, wy, wz, dw, dx, dy, dz;
    /* inclination reading (ag valid when have_ag, lpv when have_lpv; fa_ah -1 when not computed, 0.0
       when certainly below acc_cone_cont / 2 and recovery_angle / 3: only smoothed from there) */
    int have_ag, lp_on, have_lpv;
    double ag[3], lp_norm, fa[3], w_acc, lpv[3], w_lp, fa_ah;
    /* errors and weights (z_m valid with a field and a reference) */
    int have_mlp;
    double heading_err, h_lp_w, dev_m, z_m[3], lam;  /* h_lp_w: smooth(|h_lp|, lo, hi) of the recovery level */
    /* Gauss-Newton direction (valid when have_nabla) */
    int have_nabla;
    double nabla[4];
    /* recovery level (boost_incl: the inclination's, boost with recovery_split off) */
    double boost, boost_incl;
    /* correction (continuous: hw..hz its heading part, off the field's norm blend) */
    double cw, cx, cy, cz, gn, k, hw, hx, hy, hz, off;
};

static inline void step_values_init(struct step_values *x, const double *P, const double *gyr,
                                    const double *acc, const double *mag, double dt, int mag_missing,
                                    int gyr_saturated, int acc_saturated)
{
    int flags = 0, i;
    /* the vectors a stage may leave unset start at zero, as the norms do without their reading */
    x->an = x->mn = 0.0;
    x->w_clip = 0.0;
    x->fa_ah = -1.0;  /* angle between the predicted and the measured up (-1: not computed) */
    for (i = 0; i < 3; i++) x->ah[i] = x->mh[i] = x->ag[i] = x->lpv[i] = x->z_m[i] = 0.0;
    for (i = 0; i < 4; i++) x->nabla[i] = 0.0;
    if (!acc) flags |= ACC_INVALID;
    if (!mag) flags |= mag_missing ? MAG_MISSING : MAG_INVALID;
    if (!gyr) flags |= GYR_INVALID;
    else if (gyr_saturated) flags |= GYR_SATURATED;
    if (acc && acc_saturated) flags |= ACC_SATURATED;
    x->gyr = gyr; x->acc = acc; x->mag = mag; x->dt = dt; x->gyr_saturated = gyr_saturated;
    x->flags = flags;
    x->cont = P[P_CONTINUOUS] != 0.0;
    x->fixed_ref = P[P_MAG_REF_FIXED] != 0.0;
    x->reject = P[P_REJECT] != 0.0;
    x->g0 = P[P_GRAVITY];
    if (acc) {
        x->an = sqrt(acc[0] * acc[0] + acc[1] * acc[1] + acc[2] * acc[2]);
        x->ah[0] = acc[0] / x->an; x->ah[1] = acc[1] / x->an; x->ah[2] = acc[2] / x->an;
    }
    if (mag) {
        x->mn = sqrt(mag[0] * mag[0] + mag[1] * mag[1] + mag[2] * mag[2]);
        x->mh[0] = mag[0] / x->mn; x->mh[1] = mag[1] / x->mn; x->mh[2] = mag[2] / x->mn;
    }
}

/* initialisation: orientation and field reference from the first accelerometer (+ field) sample */
static inline void stage_initialise(const double *P, double *S, struct step_values *x)
{
    const double *ah = x->ah, *mh = x->mh;
    if (!x->acc) return;
    from_acc_mag(ah[0], ah[1], ah[2], x->mag, S + S_Q);
    if (x->mag && !x->fixed_ref) {
        S[S_REF_NORM] = x->mn;
        S[S_REF_UP] = ah[0] * mh[0] + ah[1] * mh[1] + ah[2] * mh[2];
        x->flags |= MAG_REF_SET;
    }
    S[S_INIT] = 1.0;
    S[S_ERR_LP] = 0.0;
    S[S_LAMBDA] = P[P_LAM_MAX];
    S[S_ERR_LP_A] = 0.0;
    S[S_LAMBDA_A] = P[P_LAM_MAX];
    S[S_BOOST] = S[S_BOOST_INCL] = x->cont ? 1.0 : 0.0;
    x->flags |= REINIT;
}

/* disturbance, both modes: accelerometer norm vs g, field norm and dip vs the reference */
static inline void stage_disturbance(const double *P, double *S, struct step_values *x)
{
    const double *acc = x->acc, *mag = x->mag, *ah = x->ah, *mh = x->mh;
    double g0 = x->g0;
    x->acc_dist = 0;
    x->w_raw = 0.0;
    if (acc) {
        x->acc_dist = fabs(x->an - g0) > P[P_ACC_TOL] * g0;
        if (x->cont)
            x->w_raw = x->reject ? 1.0 - smooth(fabs(x->an / g0 - 1.0), 0.5 * P[P_ACC_TOL], P[P_ACC_TOL]) : 1.0;
    }
    if (mag && S[S_REF_NORM] == 0.0 && acc && !x->acc_dist) {
        S[S_REF_NORM] = x->mn;
        S[S_REF_UP] = ah[0] * mh[0] + ah[1] * mh[1] + ah[2] * mh[2];
        from_acc_mag(ah[0], ah[1], ah[2], mag, S + S_Q);
        x->flags |= MAG_REF_SET | REINIT;
    }
    x->have_ref = S[S_REF_NORM] > 0.0;
    x->dip_ok = acc && (x->cont || !x->acc_dist);
    x->m_up = 0.0;
    if (x->dip_ok && mag) x->m_up = ah[0] * mh[0] + ah[1] * mh[1] + ah[2] * mh[2];
    x->norm_dev = 0.0;
    x->dip_dev = 0.0;
    if (mag && x->have_ref) {
        x->norm_dev = fabs(x->mn / S[S_REF_NORM] - 1.0);
        if (x->dip_ok)
            x->dip_dev = fabs(asin(clip(x->m_up, -1.0, 1.0)) - asin(clip(S[S_REF_UP], -1.0, 1.0)));
    }
    x->acc_use = acc != NULL;
    x->mag_use = mag && x->have_ref;
    x->w_mag = x->mag_use ? 1.0 : 0.0;
}

/* disturbance, continuous mode: the field's smooth weight, its persistence off the reference, the
   reference learned or moved to a field that stayed off it */
static inline void stage_disturbance_continuous(const double *P, double *S, struct step_values *x)
{
    double w_raw = x->w_raw, dt = x->dt, w_mag = x->w_mag;
    if (P[P_MAG_NEW_TIME] > 0.0 && x->acc) {
        /* the linear acceleration the gyroscope endures, as far as the accelerometer's norm shows it */
        double e = x->an - x->g0, k = dmin(1.0, dt / P[P_RECOVERY]);
        S[S_LIN2_LP] += k * (e * e - S[S_LIN2_LP]);
        if (P[P_GAIT_LEVER] > 0.0 && x->gyr) {
            /* (gait_lever) the rotation's share of it: |w|^2 r on a lever r; |w|^4 low-passed alike */
            const double *g = x->gyr;
            double w2 = g[0] * g[0] + g[1] * g[1] + g[2] * g[2];
            S[S_GAIT_W4] += k * (w2 * w2 - S[S_GAIT_W4]);
        }
    }
    if (x->mag_use && x->reject) {
        double w_dip = 1.0 - w_raw * smooth(x->dip_dev, 0.5 * P[P_MAG_DIP_TOL], P[P_MAG_DIP_TOL]);
        w_mag = (1.0 - smooth(x->norm_dev, 0.5 * P[P_MAG_NORM_TOL], P[P_MAG_NORM_TOL])) * w_dip;
        x->w_mag = w_mag;
        if (P[P_MAG_NORM_SCALE] > 0.0 && P[P_MAG_INCONS] > 0.0) {
            /* the correction's weight: towards a Cauchy weight in the norm's excess over half the
               tolerance as far as the field agrees with the rotation and that test has power */
            double e = dmax(0.0, x->norm_dev - 0.5 * P[P_MAG_NORM_TOL]) / P[P_MAG_NORM_SCALE];
            double c2 = P[P_MAG_INCONS] * P[P_MAG_INCONS];
            double n = S[S_MAG_INCONS];
            /* mag_weight_angle: the direction error it shows in units of the norm tolerance's (a
               field mag_norm_tol off its norm is off in direction by up to mag_norm_tol rad) */
            if (P[P_MAG_WEIGHT_ANGLE] != 0.0) n = n * c2 / (P[P_MAG_NORM_TOL] * P[P_MAG_NORM_TOL]);
            x->w_mag = w_mag + (w_dip / (1.0 + e * e) - w_mag) / (1.0 + n)
                       * c2 / (c2 + S[S_RATE2_LP] * P[P_MAG_TIMING] * P[P_MAG_TIMING]) * S[S_REST_SEEN];
        }
    }
    if (w_raw < 0.5 && x->acc) x->flags |= ACC_REJECTED;
    if (x->mag_use) {
        /* persistence over recovery_time until a rest has confirmed the reference, then over
           mag_new_time shortened as the gyroscope's expected drift grows with linear acceleration */
        double tn = P[P_RECOVERY], kd;
        if (P[P_MAG_NEW_TIME] > 0.0) {
            double gs2 = P[P_GYR_G_SENS] * P[P_GYR_G_SENS] * S[S_LIN2_LP];
            tn = tn + S[S_REST_SEEN] * (P[P_MAG_NEW_TIME] - tn) / (1.0 + gs2);
        }
        kd = dmin(1.0, dt / tn);
        if (w_mag < 0.5) x->flags |= MAG_REJECTED;
        S[S_MAG_DIST] += kd * ((1.0 - w_mag) - S[S_MAG_DIST]);
        if (x->dip_ok && !x->fixed_ref) {
            double k_new = kd * smooth(S[S_MAG_DIST], 0.6, 0.8), kr;
            if (k_new > 0.5 * kd) x->flags |= MAG_RECOVERY;
            /* mag_ref_follow: the reference the mean of the field the correction takes in, at its weight */
            kr = dmin(1.0, dt / P[P_MAG_REF_TAU]) * (P[P_MAG_REF_FOLLOW] != 0.0 ? x->w_mag : w_mag) * w_raw
                 + w_raw * k_new;
            if (kr > 0.0) {
                S[S_REF_NORM] += kr * (x->mn - S[S_REF_NORM]);
                S[S_REF_UP] += kr * (x->m_up - S[S_REF_UP]);
                if (k_new > 0.5 * kd) x->flags |= MAG_REF_SET;
            }
        }
    }
}

/* disturbance, flags mode: rejection timers, a field disturbed for recovery_time becomes the reference */
static inline void stage_disturbance_flags(const double *P, double *S, struct step_values *x)
{
    double dt = x->dt;
    int reject = x->reject, mag_dist = 0;
    if (x->mag && x->have_ref) {
        mag_dist = x->norm_dev > P[P_MAG_NORM_TOL];
        if (x->dip_ok) mag_dist = mag_dist || x->dip_dev > P[P_MAG_DIP_TOL];
    }
    if (x->acc_dist && reject) {
        S[S_ACC_T] += dt;
        if (S[S_ACC_T] > P[P_RECOVERY]) {
            x->flags |= ACC_RECOVERY;
        } else {
            x->acc_use = 0;
            x->flags |= ACC_REJECTED;
        }
    } else {
        S[S_ACC_T] = 0.0;
    }
    if (mag_dist && reject) {
        S[S_MAG_T] += dt;
        if (S[S_MAG_T] > P[P_RECOVERY]) {
            x->flags |= MAG_RECOVERY;
            if (!x->fixed_ref && x->dip_ok) {
                S[S_REF_NORM] = x->mn;
                S[S_REF_UP] = x->m_up;
                S[S_MAG_T] = 0.0;
                x->flags |= MAG_REF_SET;
            }
        } else {
            x->mag_use = 0;
            x->w_mag = 0.0;
            x->flags |= MAG_REJECTED;
        }
    } else {
        S[S_MAG_T] = 0.0;
        if (x->mag && x->have_ref && x->dip_ok && !x->fixed_ref && !mag_dist) {
            double kr = dmin(1.0, dt / P[P_MAG_REF_TAU]);
            S[S_REF_NORM] += kr * (x->mn - S[S_REF_NORM]);
            S[S_REF_UP] += kr * (x->m_up - S[S_REF_UP]);
        }
    }
}

/* rest and the bias at rest */
/* the bias at rest as a random-walk Kalman filter, the update (ahf.py _rest_bias_kalman): the
   information T (s of resting gyroscope) grows by w_rest dt, the gain is w_rest dt / T */
/* rest_gate_sigma (ahf.py _rest_gate): the rest weight the update takes, divided by 1 + d^2 / (c^2 E),
   d the innovation LP(g) - b, E = v dt (1 / (2 rest_lp_tau) + 1 / T) its expected square at rest, v the
   resting gyroscope's mean squared deviation from its low-pass (averaged with the update's weights) */
static inline double rest_gate(const double *P, double *S, struct step_values *x, double w_rest)
{
    const double *g = x->gyr;
    double l0 = S[S_GYR_LP], l1 = S[S_GYR_LP + 1], l2 = S[S_GYR_LP + 2];
    double u0 = g[0] - l0, u1 = g[1] - l1, u2 = g[2] - l2, dg, d2, v, T, dt = x->dt;
    dg = u0 * u0 + u1 * u1 + u2 * u2;
    u0 = l0 - S[S_BIAS]; u1 = l1 - S[S_BIAS + 1]; u2 = l2 - S[S_BIAS + 2];
    d2 = u0 * u0 + u1 * u1 + u2 * u2;
    v = S[S_REST_NOISE];
    T = S[S_BIAS_REST_T];
    if (T > 0.0 && v > 0.0) {
        double c = P[P_REST_GATE], e = v * dt * (1.0 / (2.0 * P[P_REST_TAU]) + 1.0 / T);
        w_rest = w_rest / (1.0 + d2 / (c * c * e));
    }
    if (v > 0.0) {
        double t = T + w_rest * dt;
        if (t > 0.0) v += w_rest * dt / t * (dg - v);
    } else {
        v = dg;
    }
    S[S_REST_NOISE] = v;
    return w_rest;
}

static inline void rest_bias_kalman(const double *P, double *S, struct step_values *x, double w_rest)
{
    double dt = x->dt, bmax = P[P_BIAS_MAX], T, k;
    int i;
    if (P[P_REST_GATE] > 0.0) w_rest = rest_gate(P, S, x, w_rest);
    T = S[S_BIAS_REST_T] + w_rest * dt;
    S[S_BIAS_REST_T] = T;
    k = w_rest * dt / T;
    for (i = 0; i < 3; i++) {
        double b = S[S_BIAS + i] + k * (S[S_GYR_LP + i] - S[S_BIAS + i]);
        S[S_BIAS + i] = dmax(-bmax, dmin(bmax, b));
    }
}

/* the rest bias's Kalman prediction, every sample (ahf.py _rest_bias_forget): a random walk whose
   intensity makes bias_rest_tau the steady averaging time */
static inline void rest_bias_forget(const double *P, double *S, struct step_values *x)
{
    double tau = P[P_BIAS_REST_TAU], T = S[S_BIAS_REST_T];
    S[S_BIAS_REST_T] = T / (1.0 + x->dt * T / (tau * tau));
}

static inline void stage_rest(const double *P, double *S, struct step_values *x)
{
    const double *gyr = x->gyr, *acc = x->acc;
    double dt = x->dt, w_rest = 0.0;
    int rest = 0, i;
    if (gyr && acc) {
        double dg = 0.0, dacc = 0.0, rate = 0.0, u, rlim, gdev2, adev2;
        if (S[S_LP_INIT] == 0.0) {
            for (i = 0; i < 3; i++) { S[S_GYR_LP + i] = gyr[i]; S[S_ACC_LP + i] = acc[i]; }
            S[S_LP_INIT] = 1.0;
        } else {
            double kl = dmin(1.0, dt / P[P_REST_TAU]);
            for (i = 0; i < 3; i++) {
                S[S_GYR_LP + i] += kl * (gyr[i] - S[S_GYR_LP + i]);
                S[S_ACC_LP + i] += kl * (acc[i] - S[S_ACC_LP + i]);
            }
        }
        gdev2 = P[P_REST_GYR] * P[P_REST_GYR];
        adev2 = P[P_REST_ACC] * P[P_REST_ACC];
        if (x->cont) {
            double inst, lvl;
            for (i = 0; i < 3; i++) {
                u = gyr[i] - S[S_GYR_LP + i]; dg += u * u;
                u = acc[i] - S[S_ACC_LP + i]; dacc += u * u;
                u = S[S_GYR_LP + i] - S[S_BIAS + i]; rate += u * u;
            }
            rlim = P[P_REST_RATE] + S[S_REST_SEEN] * (P[P_REST_BIAS_RATE] - P[P_REST_RATE]);
            inst = (1.0 - smooth(dg, 0.5 * gdev2, gdev2)) * (1.0 - smooth(dacc, 0.5 * adev2, adev2))
                   * (1.0 - smooth(rate, 0.25 * rlim * rlim, rlim * rlim));
            lvl = S[S_REST_T];
            if (inst < lvl) lvl = inst;
            else lvl += (P[P_REST_TIME] > 0.0 ? dmin(1.0, 2.0 * dt / P[P_REST_TIME]) : 1.0) * (inst - lvl);
            S[S_REST_T] = lvl;
            w_rest = smooth(lvl, 0.6, 0.9);
            rest = w_rest > 0.5;
        } else {
            int seen = S[S_REST_SEEN] != 0.0;
            for (i = 0; i < 3; i++) {
                u = gyr[i] - S[S_GYR_LP + i]; dg += u * u;
                u = acc[i] - S[S_ACC_LP + i]; dacc += u * u;
                /* once the bias is known, a slow turn is not rest even when the bias hides it */
                u = seen ? S[S_GYR_LP + i] - S[S_BIAS + i] : S[S_GYR_LP + i]; rate += u * u;
            }
            rlim = seen ? P[P_REST_BIAS_RATE] : P[P_REST_RATE];
            if (dg < gdev2 && dacc < adev2 && rate < rlim * rlim)
                S[S_REST_T] += dt;
            else
                S[S_REST_T] = 0.0;
            rest = S[S_REST_T] >= P[P_REST_TIME];
            w_rest = rest ? 1.0 : 0.0;
        }
    } else {
        S[S_REST_T] = 0.0;
    }
    S[S_REST_W] = w_rest;
    if (w_rest > 0.0) {
        double ux, uy, uz, r2, lim2;
        if (rest) x->flags |= REST;
        if (P[P_BIAS_MODE] == 2.0 && x->cont && P[P_BIAS_KALMAN] != 0.0) {
            rest_bias_kalman(P, S, x, w_rest);
        } else if (P[P_BIAS_MODE] == 2.0) {
            double tau = P[P_BIAS_REST_TAU], kb, bmax = P[P_BIAS_MAX];
            /* until a rest has set the bias it is unknown: follow the resting low-pass at its own
               time constant; once set, refine it with bias_rest_tau */
            if (x->cont && P[P_BIAS_FIRST_REST] != 0.0)
                tau = P[P_REST_TAU] + S[S_REST_SEEN] * (tau - P[P_REST_TAU]);
            kb = dmin(1.0, dt / tau) * w_rest;
            for (i = 0; i < 3; i++) {
                double b = S[S_BIAS + i] + kb * (S[S_GYR_LP + i] - S[S_BIAS + i]);
                S[S_BIAS + i] = dmax(-bmax, dmin(bmax, b));
            }
        }
        ux = S[S_GYR_LP] - S[S_BIAS]; uy = S[S_GYR_LP + 1] - S[S_BIAS + 1]; uz = S[S_GYR_LP + 2] - S[S_BIAS + 2];
        r2 = ux * ux + uy * uy + uz * uz;
        lim2 = 0.25 * P[P_REST_BIAS_RATE] * P[P_REST_BIAS_RATE];
        if (x->cont) {
            /* the bias has settled on the resting rate: a level, never lowered */
            double seen = w_rest * (1.0 - smooth(r2, 0.5 * lim2, lim2));
            if (seen > S[S_REST_SEEN]) S[S_REST_SEEN] = seen;
        } else if (r2 < lim2) {
            S[S_REST_SEEN] = 1.0;
        }
    }
    if (x->cont && P[P_BIAS_KALMAN] != 0.0 && P[P_BIAS_MODE] == 2.0) rest_bias_forget(P, S, x);
    x->rest = rest;
    x->w_rest = w_rest;
}

/* clipping from the data (continuous mode): a component above gyr_clip_rate that arrived with a large
   change and is then repeated sample after sample is held at its full scale (twin of ahf.CLIP_*) */
#define CLIP_REPEAT 1e-4
#define CLIP_SLEW 0.02
#define CLIP_LEVEL 0.01
#define CLIP_HELD 6.0
static inline void stage_clipping(const double *P, double *S, struct step_values *x)
{
    const double *gyr = x->gyr;
    double lo = P[P_GYR_CLIP_RATE], w = 0.0, m = 0.0;
    int i;
    if (gyr && lo > 0.0) {
        m = dmax(dmax(dmax(S[S_GYR_MAX], fabs(gyr[0])), fabs(gyr[1])), fabs(gyr[2]));
        S[S_GYR_MAX] = m;
    }
    if (gyr && lo > 0.0 && S[S_GPREV_INIT] != 0.0) {
        for (i = 0; i < 3; i++) {
            double a = fabs(gyr[i]), r = 0.0;
            if (a > 0.5 * lo) {
                double rel = fabs(gyr[i] - S[S_GPREV + i]) / a, held = 0.0, rise = 0.0;
                if (rel < 1.4 * CLIP_REPEAT) {
                    held = 1.0 - smooth(rel, 0.7 * CLIP_REPEAT, 1.4 * CLIP_REPEAT);
                    held *= smooth(a, (1.0 - 2.0 * CLIP_LEVEL) * m, (1.0 - CLIP_LEVEL) * m);
                } else if (rel > 0.25 * CLIP_SLEW) {
                    rise = smooth(rel, 0.25 * CLIP_SLEW, CLIP_SLEW);
                }
                /* held at the extreme: one more sample of evidence if the plateau began with a rise */
                r = S[S_CLIP + i];
                r = smooth(a, 0.5 * lo, lo) * (held * (r + dmin(r, 1.0)) + (1.0 - held) * rise);
            }
            S[S_CLIP + i] = r;
            w = dmax(w, smooth(r, CLIP_HELD - 1.0, CLIP_HELD));
        }
    } else {
        S[S_CLIP] = 0.0; S[S_CLIP + 1] = 0.0; S[S_CLIP + 2] = 0.0;
    }
    if (w > 0.5) x->flags |= GYR_SATURATED;
    x->w_clip = w;
}

/* predict (eqs. 1-4): the gyroscope quaternion rate */
static inline void stage_predict(const double *P, double *S, struct step_values *x)
{
    const double *gyr = x->gyr;
    double qw = S[S_Q], qx = S[S_Q + 1], qy = S[S_Q + 2], qz = S[S_Q + 3], dt = x->dt;
    double wx = 0.0, wy = 0.0, wz = 0.0, dw, dx, dy, dz;
    if (gyr) {
        if (P[P_GYR_AVERAGE] != 0.0 && S[S_GPREV_INIT] != 0.0) {
            /* trapezoidal rule: the mean rate over the step from its two end samples */
            wx = 0.5 * (S[S_GPREV] + gyr[0]) - S[S_BIAS];
            wy = 0.5 * (S[S_GPREV + 1] + gyr[1]) - S[S_BIAS + 1];
            wz = 0.5 * (S[S_GPREV + 2] + gyr[2]) - S[S_BIAS + 2];
        } else {
            wx = gyr[0] - S[S_BIAS]; wy = gyr[1] - S[S_BIAS + 1]; wz = gyr[2] - S[S_BIAS + 2];
        }
        S[S_GPREV] = gyr[0]; S[S_GPREV + 1] = gyr[1]; S[S_GPREV + 2] = gyr[2];
        S[S_GPREV_INIT] = 1.0;
        dw = 0.5 * (-qx * wx - qy * wy - qz * wz);
        dx = 0.5 * (qw * wx + qy * wz - qz * wy);
        dy = 0.5 * (qw * wy - qx * wz + qz * wx);
        dz = 0.5 * (qw * wz + qx * wy - qy * wx);
        if (x->cont) {
            /* continuous mode: the exact rotation of the step's rate, exp(w dt / 2) (the Euler step
               turns by 2 atan(|w| dt / 2), short by |w|^3 dt^3 / 12: 0.12 deg/s at 360 deg/s and
               100 Hz); bounded at a half-angle of 1 rad a step */
            double th = 0.5 * sqrt(wx * wx + wy * wy + wz * wz) * dt;
            if (th > 0.0) {
                double kk = tan(dmin(th, 1.0)) / th;
                dw *= kk; dx *= kk; dy *= kk; dz *= kk;
            }
        }
        if (P[P_PREDICT_FIRST] != 0.0) {
            double pw = qw + dw * dt, px = qx + dx * dt, py = qy + dy * dt, pz = qz + dz * dt;
            double pn = sqrt(pw * pw + px * px + py * py + pz * pz);
            if (pn > TINY && pn < HUGE_VAL) { qw = pw / pn; qx = px / pn; qy = py / pn; qz = pz / pn; }
            dw = dx = dy = dz = 0.0;
        }
    } else {
        dw = dx = dy = dz = 0.0;
        S[S_GPREV_INIT] = 0.0;
    }
    x->q[0] = qw; x->q[1] = qx; x->q[2] = qy; x->q[3] = qz;
    x->wx = wx; x->wy = wy; x->wz = wz;
    x->dw = dw; x->dx = dx; x->dy = dy; x->dz = dz;
}

/* inclination reading: the accelerometer, or its low-pass in the estimated earth frame */
/* the inclination reading's error (the angle between the earth-frame low-pass's two stages) and the
   gyroscope's drift (the rate), squared and low-passed over acc_tau / 2; ahf._incl_error_lows */
static inline void incl_error_lows(const double *P, double *S, const struct step_values *x)
{
    double d = angle(S + S_AE, S + S_AE2), k = dmin(1.0, 2.0 * x->dt / P[P_ACC_TAU]);
    S[S_STAGE2_LP] += k * (d * d - S[S_STAGE2_LP]);
    S[S_INCL_RATE2_LP] += k * ((x->wx * x->wx + x->wy * x->wy + x->wz * x->wz) - S[S_INCL_RATE2_LP]);
}

/* gait_incl_time: how far the accelerometer shows a gait (0..1), the smoothstep of its norm's RMS
   deviation from g over recovery_time from half of acc_norm_tol g to all of it (with gait_lever, of
   the part of it a rotation on that lever cannot make); ahf._gait_weight */
static double gait_weight(const double *P, const double *S)
{
    double tl = P[P_ACC_TOL] * P[P_GRAVITY], h = 0.5 * tl, lever = P[P_GAIT_LEVER], e;
    if (lever > 0.0) {
        /* (gait_lever) the part of the deviation a rotation on that lever cannot make */
        double e2 = S[S_LIN2_LP] - lever * lever * S[S_GAIT_W4];
        if (!(e2 > h * h)) return 0.0;
        e = sqrt(e2);
    } else {
        e = sqrt(S[S_LIN2_LP]);
    }
    return e > h ? smooth(e, h, tl) : 0.0;
}

/* the inclination time constant: incl_tau, with incl_stage_angle sqrt(measurement error / drift)
   times it, between incl_tau and acc_tau; with gait_incl_time at least the gait weight times it over
   the drift term's 1 + LP(|w|^2) / bias_motion_rate^2; ahf._incl_time_constant */
static double incl_time_constant(const double *P, const double *S)
{
    double ti = P[P_INCL_TAU], tg = P[P_GAIT_TIME];
    if (P[P_INCL_STAGE] > 0.0 && P[P_ACC_TAU] > 0.0) {
        double c = P[P_INCL_STAGE], f = 1.0 + S[S_STAGE2_LP] / (c * c), w0 = P[P_BIAS_MOTION_RATE];
        double d0 = P[P_INCL_DRIFT];
        if (w0 > 0.0) {
            double r = S[S_INCL_RATE2_LP] / (w0 * w0);
            if (d0 > 0.0) {
                /* incl_drift: the drift measured (the correction's mean rate over mag_tau_max), at
                   most the rate's term */
                double t = S[S_INCL_DRIFT_T], e = S[S_INCL_DRIFT], n = S[S_INCL_DRIFT + 1];
                double m = t > 0.0 ? (e * e + n * n) / (t * t * d0 * d0) : 0.0;
                r = dmin(r, m);
            }
            f = f / (1.0 + r);
        }
        ti = dmin(dmax(ti, ti * sqrt(f)), dmax(ti, P[P_ACC_TAU]));
    }
    if (tg > 0.0) {
        double w = gait_weight(P, S), w0 = P[P_BIAS_MOTION_RATE];
        if (w > 0.0) {
            tg = w * tg;
            if (w0 > 0.0) tg = tg / (1.0 + S[S_INCL_RATE2_LP] / (w0 * w0));
            ti = dmax(ti, tg);
        }
    }
    return ti;
}

static inline void stage_inclination(const double *P, double *S, struct step_values *x)
{
    const double *acc = x->acc, *ah = x->ah, *q = x->q;
    double *ag = x->ag, g0 = x->g0, w_acc;
    int i, reject = x->reject, cont = x->cont;
    x->lp_on = P[P_ACC_TAU] > 0.0;
    x->lp_norm = 0.0;
    x->have_ag = 0;
    x->have_lpv = 0;
    x->w_lp = 0.0;
    if (x->acc_use) { ag[0] = ah[0]; ag[1] = ah[1]; ag[2] = ah[2]; x->have_ag = 1; }
    w_acc = x->acc_use ? 1.0 : 0.0;
    predict_up(q, x->fa);
    if (x->lp_on) {
        if (acc) {
            double e[3];
            rotate(q, acc, e);
            if (S[S_AE_INIT] == 0.0) {
                for (i = 0; i < 3; i++) { S[S_AE + i] = e[i]; S[S_AE2 + i] = e[i]; }
                S[S_AE_INIT] = 1.0;
                S[S_START_T] = x->dt;
            } else {
                /* two first-order stages of acc_tau / 2 each */
                double k2 = 2.0 * x->dt / P[P_ACC_TAU];
                if (cont && P[P_START_MEAN] != 0.0 && S[S_START_T] < P[P_ACC_TAU]) {
                    /* until acc_tau of readings are in it, the mean of all of them (VQF's filter start) */
                    double t = S[S_START_T] + x->dt;
                    S[S_START_T] = t;
                    k2 = dmax(k2, x->dt / t);
                }
                k2 = k2 < 1.0 ? k2 : 1.0;
                for (i = 0; i < 3; i++) S[S_AE + i] += k2 * (e[i] - S[S_AE + i]);
                for (i = 0; i < 3; i++) S[S_AE2 + i] += k2 * (S[S_AE + i] - S[S_AE2 + i]);
                if (cont && P[P_INCL_STAGE] > 0.0) incl_error_lows(P, S, x);
            }
        }
        x->have_ag = 0;
        w_acc = 0.0;
        if (S[S_AE_INIT] != 0.0) {
            double qi[4] = {q[0], -q[1], -q[2], -q[3]}, bvec[3], bn;
            rotate(qi, S + S_AE2, bvec);
            bn = sqrt(bvec[0] * bvec[0] + bvec[1] * bvec[1] + bvec[2] * bvec[2]);
            x->lp_norm = bn;
            if (cont) {
                if (bn > TINY) {
                    ag[0] = bvec[0] / bn; ag[1] = bvec[1] / bn; ag[2] = bvec[2] / bn; x->have_ag = 1;
                    x->lpv[0] = ag[0]; x->lpv[1] = ag[1]; x->lpv[2] = ag[2]; x->have_lpv = 1;
                    w_acc = reject ? 1.0 - smooth(fabs(bn / g0 - 1.0), 0.5 * P[P_ACC_TOL], P[P_ACC_TOL]) : 1.0;
                    x->w_lp = w_acc;
                }
            } else if (bn > TINY && (!reject || fabs(bn - g0) <= P[P_ACC_TOL] * g0)) {
                ag[0] = bvec[0] / bn; ag[1] = bvec[1] / bn; ag[2] = bvec[2] / bn; x->have_ag = 1;
                w_acc = 1.0;
            }
        }
        if (cont) {
            if (acc && x->w_raw > 0.0) {
                /* an undisturbed reading that agrees with the prediction, blended in smoothly */
                double wr, sm = 0.0, lo = 0.5 * P[P_ACC_CONE_CONT], sn, c;
                cross_dot(x->fa, ah, &sn, &c);
                /* fa_ah = angle(fa, ah); 0.0 stands for it where it is certainly below both lo and
                   the recovery level's lower end (every use of it is then a smoothstep's 0) */
                if (angle_below(sn, c, dmin(lo, P[P_RECOVERY_ANGLE] / 3.0))) {
                    x->fa_ah = 0.0;
                } else {
                    x->fa_ah = atan2(sn, c);
                    sm = smooth(x->fa_ah, lo, P[P_ACC_CONE_CONT]);
                }
                wr = x->w_raw * dmax(1.0 - sm, P[P_RECOVERY_SPLIT] == 0.0 ? S[S_BOOST] : S[S_BOOST_INCL]);
                if (wr > 0.0) {
                    if (!x->have_ag) {
                        ag[0] = ah[0]; ag[1] = ah[1]; ag[2] = ah[2]; x->have_ag = 1;
                    } else {
                        double vx = ag[0] + wr * (ah[0] - ag[0]), vy = ag[1] + wr * (ah[1] - ag[1]);
                        double vz = ag[2] + wr * (ah[2] - ag[2]), vn = sqrt(vx * vx + vy * vy + vz * vz);
                        if (vn > TINY) { ag[0] = vx / vn; ag[1] = vy / vn; ag[2] = vz / vn; }
                    }
                    w_acc = wr + (1.0 - wr) * w_acc;
                }
            }
        } else if (x->acc_use && angle(x->fa, ah) < P[P_ACC_CONE]) {
            /* an undisturbed reading that agrees with the prediction is used as it is */
            ag[0] = ah[0]; ag[1] = ah[1]; ag[2] = ah[2]; x->have_ag = 1;
            w_acc = 1.0;
        }
    } else if (cont && acc) {
        w_acc = x->w_raw;
    }
    S[S_ACC_W] = w_acc;
    x->w_acc = w_acc;
}

/* how far this sample's gyroscope is clipped: 1 at a known full scale, else the evidence seen from
   the data (ahf.py writes it out where it is used: `1.0 if x.gyr_saturated else x.w_clip`) */
static inline double clip_weight(const struct step_values *x)
{
    return x->gyr_saturated ? 1.0 : x->w_clip;
}

/* after a clipped gyroscope (continuous mode, clip_recovery): the clip's share of the recovery level
   (set by a clipped sample, following the level down), it times the raw accelerometer's agreement
   with the predicted vertical, and the time of field readings since the clip that measure the heading
   (ahf._stage_clip_recovery) */
static inline void stage_clip_recovery(const double *P, double *S, const struct step_values *x)
{
    double w = clip_weight(x), u, g = 0.0, t;
    if (S[S_CLIP_U] == 0.0 && w == 0.0) {  /* no clip under way: the next one starts from T = 0 */
        S[S_CLIP_T] = S[S_CLIP_H] = 0.0;
        return;
    }
    u = dmax(dmin(S[S_CLIP_U], S[S_BOOST]), w);
    S[S_CLIP_U] = u;
    if (x->fa_ah >= 0.0)
        g = x->w_raw * (1.0 - smooth(x->fa_ah, 0.5 * P[P_ACC_CONE_CONT], P[P_ACC_CONE_CONT]));
    S[S_CLIP_H] = u * g;
    t = (1.0 - w) * S[S_CLIP_T];
    if (x->mag_use) t += g * x->w_mag * x->dt;
    S[S_CLIP_T] = t;
}

/* recovery_tilt: how far the field's heading offset can be the tilt's, tan(dip) times the tilt about
   north the accelerometer's correction made over a recovery's time less the part a steady rate (the
   gyroscope's drift, over mag_tau_max) makes in that time (ahf._tilt_shift) */
static inline double tilt_shift(const double *P, const double *S)
{
    double u = S[S_REF_UP], c = 1.0 - u * u, v = S[S_ACC_ROT], t = P[P_MAG_TAU_MAX];
    c = c > 1e-6 ? c : 1e-6;
    if (t > P[P_RECOVERY_TAU]) v = v - P[P_RECOVERY_TAU] / t * S[S_ACC_ROT_SLOW];
    return fabs(v) * fabs(u) / sqrt(c);
}

/* errors (eqs. 22-23), heading error, field consistency, and lambda (eq. 21, per sensor) */
static inline void stage_errors_weights(const double *P, double *S, struct step_values *x)
{
    const double *mh = x->mh;
    double acc_err = 0.0, mag_err = 0.0, w_mag = x->w_mag, dt = x->dt;
    int i, by_estimate = P[P_LAM_SOURCE] == 0.0;
    x->heading_err = 0.0;
    x->h_lp_w = 0.0;
    x->dev_m = 0.0;
    x->have_mlp = 0;
    if (x->acc)
        acc_err = by_estimate ? cross_l1(x->fa, x->have_ag ? x->ag : x->ah)
                              : fabs((x->lp_on ? x->lp_norm : x->an) / x->g0 - 1.0);
    if (x->mag && x->have_ref) {
        double up = S[S_REF_UP], fm[3];
        x->z_m[0] = 0.0; x->z_m[1] = sqrt(dmax(0.0, 1.0 - up * up)); x->z_m[2] = up;
        if (by_estimate) {
            predict(x->q, x->z_m, fm);
            mag_err = cross_l1(fm, mh);
        } else {
            /* continuous mode (dip_after_rest): the dip counts as far as a rest has been seen */
            double dip_w = x->cont && P[P_DIP_REST] != 0.0 ? S[S_REST_SEEN] : 1.0;
            mag_err = x->norm_dev + dip_w * x->dip_dev;
        }
        if (x->mag_use) {
            double me[3];
            rotate(x->q, mh, me);
            if (me[0] * me[0] + me[1] * me[1] > 1e-12) x->heading_err = atan2(me[0], me[1]);
            if (x->cont) {
                /* the measured field direction in the estimated earth frame, low-passed over
                   recovery_tau / 3: a persistent heading error, or a field that moves */
                double km = dmin(1.0, 3.0 * dt / P[P_RECOVERY_TAU]);
                if (S[S_MAG_E_INIT] == 0.0) {
                    for (i = 0; i < 3; i++) S[S_MAG_E + i] = me[i];
                    S[S_MAG_E_INIT] = 1.0;
                } else {
                    for (i = 0; i < 3; i++) S[S_MAG_E + i] += km * (me[i] - S[S_MAG_E + i]);
                }
                x->dev_m = angle(S + S_MAG_E, me);
                if (P[P_MAG_INCONS] > 0.0) {
                    /* the field's inconsistency with the rotation: its distance from that low-pass
                       (which the gyroscope carries) over what the noise and the rotation's timing
                       (|w| mag_timing) explain, squared and low-passed alike (a normalised innovation) */
                    double c = P[P_MAG_INCONS];
                    S[S_RATE2_LP] += km * ((x->wx * x->wx + x->wy * x->wy + x->wz * x->wz) - S[S_RATE2_LP]);
                    double kc = km;
                    if (P[P_CLIP_RECOVERY] != 0.0) {  /* (clip_recovery: not what the rotation a clip lost explains) */
                        double u = dmax(clip_weight(x), S[S_CLIP_U]);
                        if (u > 0.0) kc = km * (1.0 - u);
                    }
                    S[S_MAG_INCONS] += kc * (x->dev_m * x->dev_m
                                             / (c * c + S[S_RATE2_LP] * P[P_MAG_TIMING] * P[P_MAG_TIMING])
                                             - S[S_MAG_INCONS]);
                }
                if (S[S_MAG_E] * S[S_MAG_E] + S[S_MAG_E + 1] * S[S_MAG_E + 1] > 1e-12) {
                    /* h_lp = atan2(e0, e1) only as far as the recovery level uses it: smooth(|h_lp|, lo,
                       hi), 0 without the atan2 where angle_below() shows |h_lp| below lo */
                    double e0 = S[S_MAG_E], e1 = S[S_MAG_E + 1], lo = P[P_RECOVERY_ANGLE] / 3.0;
                    double hi = P[P_RECOVERY_ANGLE];
                    if (P[P_RECOVERY_TILT] != 0.0 && !angle_below(fabs(e0), e1, lo)) {
                        /* recovery_tilt: the tilt's image in the field's heading, an independent
                           error, widens both thresholds in quadrature */
                        double t = tilt_shift(P, S);
                        lo = sqrt(lo * lo + t * t);
                        hi = sqrt(hi * hi + t * t);
                    }
                    x->h_lp_w = angle_below(fabs(e0), e1, lo) ? 0.0 : smooth(fabs(atan2(e0, e1)), lo, hi);
                    x->have_mlp = 1;
                }
                if (P[P_MAG_CONSIST] > 0.0)
                    w_mag = w_mag * (1.0 - smooth(x->dev_m, 0.5 * P[P_MAG_CONSIST], P[P_MAG_CONSIST]));
            }
        }
    }
    S[S_ACC_ERR] = acc_err;
    S[S_MAG_ERR] = mag_err;
    S[S_MAG_W] = w_mag;
    x->w_mag = w_mag;

    if (x->acc || (x->mag && x->have_ref)) {
        double used_err = acc_err + mag_err;
        double e = dt * P[P_RATE], s = e == 1.0 ? P[P_LAM_SMOOTH] : pow(P[P_LAM_SMOOTH], e);
        S[S_ERR_LP] = s * S[S_ERR_LP] + (1.0 - s) * P[P_LAM_GAIN] * used_err;
        S[S_LAMBDA] = dmax(P[P_LAM_MIN], dmin(P[P_LAM_MAX], P[P_LAM_MAX] - S[S_ERR_LP]));
        if (x->cont) {
            /* the accelerometer's own lambda: a magnetic disturbance never slows the inclination */
            S[S_ERR_LP_A] = s * S[S_ERR_LP_A] + (1.0 - s) * P[P_LAM_GAIN] * acc_err;
            S[S_LAMBDA_A] = dmax(P[P_LAM_MIN], dmin(P[P_LAM_MAX], P[P_LAM_MAX] - S[S_ERR_LP_A]));
        }
    }
    x->lam = S[S_LAMBDA];
}

/* Gauss-Newton direction (eqs. 5-12) at the estimate */
static inline void stage_direction(const double *P, double *S, struct step_values *x)
{
    double rho_a = P[P_RHO_A], rho_m = P[P_RHO_M];
    int use_a = x->have_ag && rho_a > 0.0, use_m = x->mag_use && rho_m > 0.0 && P[P_DECOUPLE] == 0.0 && !x->cont;
    (void)S;
    x->have_nabla = 0;
    if (use_a || use_m) {
        double A[16] = {0}, b[4] = {0, 0, 0, 0}, tr, d;
        if (use_a) accumulate(A, b, x->q, UP, x->fa, x->ag, rho_a);  /* (x->fa: predict(q, UP), the inclination's) */
        if (use_m) accumulate(A, b, x->q, x->z_m, NULL, x->mh, rho_m);
        tr = A[0] + A[5] + A[10] + A[15];
        if (tr > 0.0) {
            d = P[P_DAMPING] * tr * 0.25 + 1e-300;
            A[0] += d; A[5] += d; A[10] += d; A[15] += d;
            x->have_nabla = solve4(A, b, x->nabla);
        }
    }
}

/* recovery level (continuous mode): a persistent state error or a saturated gyroscope raises it */
/* start-up (continuous, start_mean): how much of the inclination is still to be taken from the mean
   of the readings; ahf._start_fraction */
static double start_fraction(const double *P, const double *S)
{
    if (P[P_START_MEAN] == 0.0 || P[P_ACC_TAU] <= 0.0 || S[S_AE_INIT] == 0.0) return 0.0;
    return 1.0 - smooth(S[S_START_T], 0.5 * P[P_ACC_TAU], P[P_ACC_TAU]);
}

/* recovery_split: the share of the gyroscope's tilt drift in a field-started recovery; ahf._rate_share */
static inline double rate_share(const double *P, const double *S)
{
    double r = S[S_INCL_RATE2_LP], w0 = P[P_BIAS_MOTION_RATE];
    r = r > 0.0 ? r / (r + w0 * w0) : 0.0;
    return dmax(r, S[S_CLIP_U]);
}

/* a recovery level's rule: it follows a rise of its measure at once (the measure is a low-pass
   already) and decays toward it with recovery_tau / 3; below 1e-15 the boost is 1 to a few ulps and
   the decay would end in subnormals, so it is 0 there (ahf._stage_recovery_level) */
static inline double follow_level(const double *P, double b, double fr, double dt)
{
    if (fr < b) b += dmin(1.0, 3.0 * dt / P[P_RECOVERY_TAU]) * (fr - b);
    else b = fr;
    return b < 1e-15 ? 0.0 : b;
}

/* recovery_split: the inclination's recovery level on its own evidence; ahf._stage_recovery_level */
static inline void recovery_level_incl(const double *P, double *S, struct step_values *x, double fi, double hold_i)
{
    double b = S[S_BOOST_INCL];
    b = follow_level(P, b, dmax(fi, b * hold_i), x->dt);
    S[S_BOOST_INCL] = b;
    x->boost_incl = 1.0 + b * (P[P_RECOVERY_GAIN] - 1.0);
}

static inline void stage_recovery_level(const double *P, double *S, struct step_values *x)
{
    double hi = P[P_RECOVERY_ANGLE], lo = hi / 3.0, b, fr = 0.0, w_raw = x->w_raw, fi, hold_i = 0.0;
    int split = P[P_RECOVERY_SPLIT] != 0.0;
    /* a state error: the low-passed measurement disagrees with the prediction while the current
       reading agrees with the low-pass (a push or a passing field does not) */
    if (x->acc && w_raw > 0.0) {
        double fa1;
        if (x->have_lpv) {
            fa1 = w_raw * x->w_lp * smooth_angle(x->fa, x->lpv, lo, hi);
            if (fa1 != 0.0) fa1 = fa1 * (1.0 - smooth_angle(x->ah, x->lpv, hi, 3.0 * hi));  /* else: skipped */
        } else
            fa1 = w_raw * smooth_angle(x->fa, x->ah, lo, hi);
        fr = dmax(fr, fa1);
    }
    fi = fr;  /* (recovery_split) the inclination's own measure */
    if (x->have_mlp) {
        double v = (x->w_mag * (1.0 - S[S_MAG_DIST]) * x->h_lp_w)
                   * (1.0 - smooth(x->dev_m, lo, hi));
        fr = dmax(fr, v);
        if (split) fi = dmax(fi, v * rate_share(P, S));
    }
    /* a saturated gyroscope: the orientation is wrong by an unknown amount */
    if (x->gyr_saturated) fr = fi = 1.0;
    /* the same, seen from the data (a reading held at its clipped value) */
    fr = dmax(fr, x->w_clip);
    fi = dmax(fi, x->w_clip);
    b = S[S_BOOST];
    if (P[P_RECOVERY_HOLD] != 0.0 && b > 0.0) {
        /* a recovery lasts while the current readings still disagree with the estimate: their
           disagreement holds the level where it is (scaled by it, so it never starts one) */
        double hold = 0.0;
        if (x->acc && w_raw > 0.0)
            hold = w_raw * (x->fa_ah >= 0.0 ? smooth(x->fa_ah, lo, hi) : smooth_angle(x->fa, x->ah, lo, hi));
        hold_i = hold;
        if (x->mag_use) {
            double v = x->w_mag * (1.0 - S[S_MAG_DIST]) * smooth(fabs(x->heading_err), lo, hi);
            hold = dmax(hold, v);
            if (split) hold_i = dmax(hold_i, v * rate_share(P, S));
        }
        fr = dmax(fr, b * hold);
    }
    b = follow_level(P, b, fr, x->dt);
    S[S_BOOST] = b;
    if (b > 0.5) x->flags |= ACC_RECOVERY;
    x->boost = x->boost_incl = 1.0 + b * (P[P_RECOVERY_GAIN] - 1.0);
    if (split) recovery_level_incl(P, S, x, fi, hold_i);
}

/* correction, continuous mode (eqs. 19-20): inclination along the direction, heading about Up */
/* heading_drift: the measured drift rate as far as its evidence goes, d^3 / (d^2 + var(d)), into *used,
   and the mean square rate it leaves, d^2 var(d) / (d^2 + var(d)), into *left (ahf._heading_drift_used) */
static inline void heading_drift_used(const double *P, const double *S, double *used, double *left)
{
    double d = S[S_HDG_RATE];
    double vd = S[S_HDG_RATE_VAR] * P[P_MAG_TAU] / (2.0 * P[P_MAG_TAU_MAX]);
    double s = d * d + vd;
    if (!(s > 0.0)) { *used = 0.0; *left = 0.0; return; }
    *used = d * d * d / s;
    *left = d * d * vd / s;
}

#define ONE_DEG 0.017453292519943295  /* math.radians(1.0) */
#define HDG_PI 3.141592653589793     /* math.pi */

/* heading_scale: the gyroscope's scale error about Up as far as its evidence goes: the drift rate's
   residual regressed on the low-passed rate about Up and on its rate of change, priors heading_scale and
   mag_timing, the posterior mean s with variance v taken as s^3 / (s^2 + v) (ahf._heading_scale_used) */
static inline double heading_scale_used(const double *P, const double *S)
{
    double n = 2.0 * P[P_MAG_TAU_MAX] / P[P_MAG_TAU];
    double f = ONE_DEG / P[P_MAG_TAU];
    double vr = S[S_HDG_RATE_VAR] + f * f;
    double sc = P[P_HDG_SCALE];
    double a11 = vr / (sc * sc) + n * S[S_HS_VAR];
    double c1 = n * S[S_HS_COV];
    double mt = 3.0 * P[P_MAG_TIMING];
    double s, v, t;
    if (mt > 0.0) {
        double a22 = vr / (mt * mt) + n * S[S_HS_VAR + 2];
        double a12 = n * S[S_HS_VAR + 1];
        double det = a11 * a22 - a12 * a12;
        if (!(det > 0.0)) return 0.0;
        s = (a22 * c1 - a12 * n * S[S_HS_COV + 1]) / det;
        v = vr * a22 / det;
    } else {
        if (!(a11 > 0.0)) return 0.0;
        s = c1 / a11;
        v = vr / a11;
    }
    t = s * s + v;
    return t > 0.0 ? s * s * s / t : 0.0;
}

/* heading_drift: the heading time constant's cap, 1 deg over the drift the compensation leaves */
static inline double heading_cap(const double *P, const double *S)
{
    double used, left;
    heading_drift_used(P, S, &used, &left);
    return ONE_DEG / sqrt(left + P[P_HDG_FLOOR2]);
}

/* clip_recovery: the heading time constant shortened toward boost S_CLIP_T (the running mean of the
   fields read since the clip) and the eq. 20 rate bound lifted toward the whole step, by S_CLIP_H
   (ahf._clip_heading) */
static inline void clip_heading(const double *P, const double *S, const struct step_values *x, double *tau,
                                double *th, double step)
{
    double u = S[S_CLIP_H], m = x->boost * S[S_CLIP_T];
    if (m < *tau) {
        if (P[P_CLIP_MIX] != 0.0) {
            /* clip_heading_mix: the share of the error taken this sample, the two hypotheses' shares
               mixed by the clip's heading weight, as the time constant that takes it */
            double bd = x->boost * x->dt;
            double kn = bd < *tau ? bd / *tau : 1.0, kc = bd < m ? bd / m : 1.0;
            *tau = bd / (kn + u * (kc - kn));
        } else {
            *tau = *tau - u * (*tau - m);
        }
    }
    if (step > *th) *th = *th + u * (step - *th);
}

static inline void stage_correction_continuous(const double *P, double *S, struct step_values *x)
{
    const double *nabla = x->nabla, *q = x->q;
    double rho_a = P[P_RHO_A], rho_m = P[P_RHO_M], wmax = dmax(rho_a, rho_m), dt = x->dt, boost = x->boost_incl;
    double cw = 0, cx = 0, cy = 0, cz = 0, gn = 0.0, k = 0.0;
    x->hw = x->hx = x->hy = x->hz = x->off = 0.0;
    if (x->have_nabla)
        gn = sqrt(nabla[0] * nabla[0] + nabla[1] * nabla[1] + nabla[2] * nabla[2] + nabla[3] * nabla[3]);
    if (gn > TINY) {
        double step = P[P_GAIN] * S[S_LAMBDA_A] * dt * boost * x->w_acc * rho_a / wmax;
        /* proportional, as the heading with mag_tau: at most the step to the measurement over incl_tau */
        /* with incl_stage_angle longer while the low-pass carries a slow linear acceleration and the
           gyroscope turns slowly (a Kalman gain) */
        if (P[P_INCL_TAU] > 0.0) {
            double u = gn * dmin(1.0, boost * dt / incl_time_constant(P, S)) * x->w_acc;
            /* clip_recovery: the rate bound lifted toward the time constant's step by the clip's share
               times the raw reading's norm weight (ahf._clip_inclination) */
            if (S[S_CLIP_U] > 0.0 && u > step) step = step + S[S_CLIP_U] * x->w_raw * (u - step);
            step = dmin(step, u);
        }
        if (P[P_LIMIT_STEP] != 0.0 && step > gn) step = gn;
        k = step / gn;
        cw = k * nabla[0]; cx = k * nabla[1]; cy = k * nabla[2]; cz = k * nabla[3];
    }
    /* recovery_tilt: the leaky sum over recovery_tau of the inclination correction's rotation about
       the estimated earth frame's north, -2 vec(c q^-1)'s north part, as far as the gyroscope had no
       error of its own: once a rest has measured the bias, and not after a clip (ahf._stage_correction_continuous) */
    if (P[P_RECOVERY_TILT] != 0.0) {
        double r = 2.0 * (cw * q[2] - q[0] * cy + cz * q[1] - cx * q[3]) * S[S_REST_SEEN]
                   * (1.0 - dmax(clip_weight(x), S[S_CLIP_U]));
        S[S_ACC_ROT] += r - dmin(1.0, dt / P[P_RECOVERY_TAU]) * S[S_ACC_ROT];
        /* the gyroscope's steady drift about north, its mean rate over mag_tau_max */
        if (P[P_MAG_TAU_MAX] > P[P_RECOVERY_TAU])
            S[S_ACC_ROT_SLOW] += r - dmin(1.0, dt / P[P_MAG_TAU_MAX]) * S[S_ACC_ROT_SLOW];
    }
    /* incl_drift: the leaky sums over mag_tau_max of the correction's rotation about earth east
       and north (-2 vec(c q^-1)'s horizontal part) and of the time (ahf._incl_drift) */
    if (P[P_INCL_DRIFT] > 0.0) {
        double re = 2.0 * (cw * q[1] - q[0] * cx + cy * q[3] - cz * q[2]);
        double rn = 2.0 * (cw * q[2] - q[0] * cy + cz * q[1] - cx * q[3]);
        double kd = dmin(1.0, dt / P[P_MAG_TAU_MAX]);
        S[S_INCL_DRIFT] += re - kd * S[S_INCL_DRIFT];
        S[S_INCL_DRIFT + 1] += rn - kd * S[S_INCL_DRIFT + 1];
        S[S_INCL_DRIFT_T] += dt - kd * S[S_INCL_DRIFT_T];
    }
    if (x->mag_use && rho_m > 0.0 && x->heading_err != 0.0) {
        double a = fabs(x->heading_err), h, tau_m, off;
        double th;
        boost = x->boost;
        th = 2.0 * P[P_GAIN] * x->lam * dt * boost * x->w_mag * rho_m / wmax;
        /* mag_tau_clean with the field's norm at its reference, mag_tau a quarter of mag_norm_tol off
           it (a slightly wrong field is averaged longer); at rest: bias_rest_tau */
        off = smooth(x->norm_dev, 0.0, 0.25 * P[P_MAG_NORM_TOL]);
        tau_m = P[P_MAG_TAU_CLEAN] + off * (P[P_MAG_TAU] - P[P_MAG_TAU_CLEAN]);
        if (P[P_MAG_INCONS] > 0.0) {
            /* a field off its reference that also moves against the rotation is averaged longer, up
               to mag_tau_max, once a rest has measured the bias (before, a bias moves it alike); so is
               one read in fast rotation, by its timing error's share of the variance ((|w| timing)^2
               over the noise's) */
            double c2 = P[P_MAG_INCONS] * P[P_MAG_INCONS];
            double lag = S[S_RATE2_LP] * P[P_MAG_TIMING] * P[P_MAG_TIMING] / c2;
            double cap = P[P_HDG_DRIFT] == 0.0 ? P[P_MAG_TAU_MAX] : heading_cap(P, S);
            double tn = dmin(tau_m * (1.0 + S[S_MAG_INCONS] + lag), cap);
            /* heading_field_time: an average is no longer than the data it holds (the field
               readings taken since a rest, which holds one position) */
            if (P[P_HDG_FIELD_TIME] != 0.0) tn = dmin(tn, tau_m + S[S_HDG_FIELD_T]);
            /* heading_field_spread: that bound as far as the field since the rest scatters about its
               mean (v / (v + mean^2)) and agrees with the rotation within the norm tolerance's angle */
            if (P[P_HDG_FIELD_SPREAD] != 0.0) {
                double mu = S[S_SPREAD_MEAN], v = S[S_SPREAD_VAR];
                double den = v + mu * mu;
                if (den > 0.0) {
                    double tol = P[P_MAG_NORM_TOL];
                    double u = dmin(tau_m + S[S_HDG_FIELD_T], tn);
                    double g = 1.0 / (1.0 + S[S_MAG_INCONS] * c2 / (tol * tol));
                    tn = tn + v / den * g * (u - tn);
                }
            }
            tn = dmax(tau_m, tn);
            tau_m = tau_m + off * S[S_REST_SEEN] * (tn - tau_m);
        }
        if (P[P_HDG_FIELD_TIME] != 0.0 || P[P_HDG_FIELD_SPREAD] != 0.0) {
            /* a rest holds one position: the time restarts by the rest weight, grows by the field's
               weight away from rest */
            double f = S[S_HDG_FIELD_T];
            S[S_HDG_FIELD_T] = f + (1.0 - x->w_rest) * x->w_mag * dt - x->w_rest * f;
        }
        if (P[P_HDG_FIELD_SPREAD] != 0.0) {
            /* the field's norm since the last rest: running mean and mean square of |m| / ref - 1 over
               the time away from rest (a rest restarts them; ahf._field_spread) */
            double wr = x->w_rest;
            double t = S[S_SPREAD_T] + (1.0 - wr) * dt - wr * S[S_SPREAD_T];
            double ref = S[S_REF_NORM];
            S[S_SPREAD_T] = t;
            if (t > 0.0 && ref > 0.0) {
                double r = x->mn / ref - 1.0;
                double k = dmin((1.0 - wr) * dt / t, 1.0);
                double mu = S[S_SPREAD_MEAN] + k * (r - S[S_SPREAD_MEAN]);
                S[S_SPREAD_MEAN] = mu;
                S[S_SPREAD_VAR] += k * ((r - mu) * (r - mu) - S[S_SPREAD_VAR]);
            }
        }
        tau_m = tau_m + x->w_rest * (P[P_BIAS_REST_TAU] - tau_m);
        if (S[S_CLIP_H] > 0.0) clip_heading(P, S, x, &tau_m, &th, a * x->w_mag);
        if (tau_m > 0.0) th = dmin(th, a * dmin(1.0, boost * dt / tau_m) * x->w_mag);
        if (P[P_LIMIT_STEP] != 0.0 && th > a) th = a;
        h = -0.5 * (x->heading_err > 0.0 ? th : -th);
        x->hw = h * -q[3]; x->hx = h * -q[2]; x->hy = h * q[1]; x->hz = h * q[0]; x->off = off;
        cw += x->hw;
        cx += x->hx;
        cy += x->hy;
        cz += x->hz;
        gn = dmax(gn, 2.0 * TINY);
    }
    x->cw = cw; x->cx = cx; x->cy = cy; x->cz = cz; x->gn = gn; x->k = k;
}

/* heading drift (continuous mode, heading_drift): the heading innovation low-passed over mag_tau in the
   estimate's frame, the rate of that low-pass softly bounded by heading_drift_rate, averaged with its
   spread over mag_tau_max once a rest has measured the bias (as far as the field agrees with the
   rotation); away from rest the heading turned by that
   rate as far as its evidence goes (ahf._stage_heading_drift) */
static inline void stage_heading_drift(const double *P, double *S, struct step_values *x)
{
    const double *q = x->q;
    double seen = S[S_REST_SEEN], g, a;
    double sc = P[P_HDG_SCALE], wu = 0.0, wl = 0.0, dl = 0.0;
    if (sc > 0.0) {
        /* (heading_scale) the bias-corrected rate about earth Up (the body rate along the predicted
           up the inclination stage computed), low-passed over mag_tau as the innovation is, and that
           low-pass's rate of change */
        double t1 = P[P_MAG_TAU];
        wu = x->fa[0] * x->wx + x->fa[1] * x->wy + x->fa[2] * x->wz;
        wl = S[S_HS_WLP];
        dl = (wu - wl) / t1;
        wl = wl + dmin(1.0, x->dt / t1) * (wu - wl);
        S[S_HS_WLP] = wl;
    }
    if (x->mag_use && x->heading_err != 0.0) {
        double e = x->heading_err - S[S_HDG_LP], t1 = P[P_MAG_TAU], u, c, ur, k, r;
        if (e > HDG_PI) e -= 2.0 * HDG_PI;
        else if (e < -HDG_PI) e += 2.0 * HDG_PI;
        u = e / t1;
        c = P[P_HDG_RATE_MAX];
        if (sc > 0.0) {  /* (heading_scale) the bound's scale in quadrature with the tolerance's drift */
            double b = 3.0 * sc * wl;
            ur = u / sqrt(1.0 + u * u / (c * c + b * b));
        }
        else
            ur = u / sqrt(1.0 + (u / c) * (u / c));
        S[S_HDG_LP] += dmin(1.0, x->dt / t1) * e;
        /* as far as the field agrees with the rotation: a magnet turning the field with the motion is
           no evidence of the gyroscope's drift */
        k = dmin(1.0, x->dt / P[P_MAG_TAU_MAX]) * seen / (1.0 + S[S_MAG_INCONS]);
        S[S_HDG_RATE] += k * (ur - S[S_HDG_RATE]);
        r = ur - S[S_HDG_RATE];
        S[S_HDG_RATE_VAR] += k * (r * r - S[S_HDG_RATE_VAR]);
        if (sc > 0.0) {
            /* (heading_scale) the residual's moments with the rate about Up and with its change */
            double m1 = S[S_HS_MEAN] + k * (wl - S[S_HS_MEAN]);
            double m2 = S[S_HS_MEAN + 1] + k * (dl - S[S_HS_MEAN + 1]);
            double d1 = wl - m1, d2 = dl - m2;
            S[S_HS_MEAN] = m1;
            S[S_HS_MEAN + 1] = m2;
            S[S_HS_VAR] += k * (d1 * d1 - S[S_HS_VAR]);
            S[S_HS_VAR + 1] += k * (d1 * d2 - S[S_HS_VAR + 1]);
            S[S_HS_VAR + 2] += k * (d2 * d2 - S[S_HS_VAR + 2]);
            S[S_HS_COV] += k * (r * d1 - S[S_HS_COV]);
            S[S_HS_COV + 1] += k * (r * d2 - S[S_HS_COV + 1]);
        }
    }
    g = seen * (1.0 - x->w_rest);
    if (g > 0.0) {
        double used, left, h;
        heading_drift_used(P, S, &used, &left);
        /* (heading_scale) and the scale error's part, at the rate about Up less its mean */
        if (sc > 0.0) used += heading_scale_used(P, S) * (wu - S[S_HS_MEAN]);
        h = -0.5 * g * used * x->dt;
        if (h != 0.0) {
            double hw = h * -q[3], hx = h * -q[2], hy = h * q[1], hz = h * q[0];
            x->cw += hw; x->cx += hx; x->cy += hy; x->cz += hz;
            x->hw += hw; x->hx += hx; x->hy += hy; x->hz += hz;
            x->gn = dmax(x->gn, 2.0 * TINY);
        }
    }
    /* the low-pass lives in the estimate's frame: turned by the heading the correction applies */
    a = S[S_HDG_LP] + 2.0 * (-x->hw * q[3] - x->hx * q[2] + x->hy * q[1] + x->hz * q[0]);
    if (a > HDG_PI) a -= 2.0 * HDG_PI;
    else if (a < -HDG_PI) a += 2.0 * HDG_PI;
    S[S_HDG_LP] = a;
}

/* correction, flags mode (eqs. 19-20): the direction at gain * lambda; decouple_heading adds the heading */
static inline void stage_correction_flags(const double *P, double *S, struct step_values *x)
{
    double *nabla = x->nabla;
    const double *q = x->q;
    double rho_a = P[P_RHO_A], rho_m = P[P_RHO_M], cw = 0, cx = 0, cy = 0, cz = 0, gn = 0.0, k = 0.0;
    (void)S;
    if (P[P_DECOUPLE] != 0.0 && x->mag_use && rho_m > 0.0) {
        double wmax = dmax(rho_a, rho_m), h;
        if (x->have_nabla) {
            double wa = rho_a / wmax;
            nabla[0] = wa * nabla[0]; nabla[1] = wa * nabla[1]; nabla[2] = wa * nabla[2]; nabla[3] = wa * nabla[3];
        } else {
            nabla[0] = nabla[1] = nabla[2] = nabla[3] = 0.0;
            x->have_nabla = 1;
        }
        h = -0.5 * x->heading_err * (rho_m / wmax);
        nabla[0] += h * -q[3];
        nabla[1] += h * -q[2];
        nabla[2] += h * q[1];
        nabla[3] += h * q[0];
    }
    if (x->have_nabla)
        gn = sqrt(nabla[0] * nabla[0] + nabla[1] * nabla[1] + nabla[2] * nabla[2] + nabla[3] * nabla[3]);
    if (gn > TINY) {
        double step = P[P_GAIN] * x->lam * x->dt;
        if (P[P_LIMIT_STEP] != 0.0 && step > gn) step = gn;
        k = step / gn;
        cw = k * nabla[0]; cx = k * nabla[1]; cy = k * nabla[2]; cz = k * nabla[3];
    }
    x->cw = cw; x->cx = cx; x->cy = cy; x->cz = cz; x->gn = gn; x->k = k;
}

/* fused update (eqs. 19-20), and the earth-frame low-passes turned with the correction */
/* start-up alignment (continuous, start_mean): an inclination off the mean vertical turned toward it
   by the start-up fraction, the heading toward the field's north at the low-pass's gain, the dip
   reference averaged against that vertical by the largest disagreement seen; ahf._stage_start_align */
/* Turn the earth-frame low-passes (gravity's two stages and, if field, the field's) by C = n q^-1, the
 * rotation that took the estimate from the unit quaternion q to n: the vectors keep their body-frame
 * directions. */
static void turn_earth_lows(double *S, double nw, double nx, double ny, double nz,
                            double qw, double qx, double qy, double qz, int field)
{
    double C[4], o[3];
    C[0] = nw * qw + nx * qx + ny * qy + nz * qz;
    C[1] = -nw * qx + nx * qw - ny * qz + nz * qy;
    C[2] = -nw * qy + nx * qz + ny * qw - nz * qx;
    C[3] = -nw * qz - nx * qy + ny * qx + nz * qw;
    rotate(C, S + S_AE, o); S[S_AE] = o[0]; S[S_AE + 1] = o[1]; S[S_AE + 2] = o[2];
    rotate(C, S + S_AE2, o); S[S_AE2] = o[0]; S[S_AE2 + 1] = o[1]; S[S_AE2 + 2] = o[2];
    if (field) {
        rotate(C, S + S_MAG_E, o); S[S_MAG_E] = o[0]; S[S_MAG_E + 1] = o[1]; S[S_MAG_E + 2] = o[2];
    }
}

static inline void stage_start_align(const double *P, double *S, struct step_values *x)
{
    double f = start_fraction(P, S), q[4], l[3], fa[3], n, cx, cy, cz, sn, a, sa, h, k, rw, rx, ry, rz;
    double qw, qx, qy, qz, nw, nx, ny, nz, hi, lo;
    const double *mh;
    if (f <= 0.0 || !x->have_lpv) return;
    l[0] = x->lpv[0]; l[1] = x->lpv[1]; l[2] = x->lpv[2];
    if (x->w_raw > 0.0 && x->fa_ah >= 0.0) {
        double wr = x->w_raw * (1.0 - smooth(x->fa_ah, 0.5 * P[P_ACC_CONE_CONT], P[P_ACC_CONE_CONT]));
        if (wr > 0.0) {
            const double *ah = x->ah;
            l[0] = l[0] + wr * (ah[0] - l[0]); l[1] = l[1] + wr * (ah[1] - l[1]); l[2] = l[2] + wr * (ah[2] - l[2]);
            n = sqrt(l[0] * l[0] + l[1] * l[1] + l[2] * l[2]);
            if (!(n > TINY)) return;
            l[0] = l[0] / n; l[1] = l[1] / n; l[2] = l[2] / n;
        }
    }
    hi = P[P_RECOVERY_ANGLE];
    lo = hi / 3.0;
    q[0] = S[S_Q]; q[1] = S[S_Q + 1]; q[2] = S[S_Q + 2]; q[3] = S[S_Q + 3];
    qw = q[0]; qx = q[1]; qy = q[2]; qz = q[3];
    nw = qw; nx = qx; ny = qy; nz = qz;
    predict(q, UP, fa);
    cx = l[1] * fa[2] - l[2] * fa[1]; cy = l[2] * fa[0] - l[0] * fa[2]; cz = l[0] * fa[1] - l[1] * fa[0];
    sn = sqrt(cx * cx + cy * cy + cz * cz);
    a = atan2(sn, l[0] * fa[0] + l[1] * fa[1] + l[2] * fa[2]);
    sa = smooth(a, lo, hi);
    if (sa > S[S_START_E]) S[S_START_E] = sa;
    mh = x->mag_use ? x->mh : NULL;
    if (mh && !x->fixed_ref) {
        double w = S[S_START_E] * f * smooth(S[S_START_T], 0.0, 0.5 * P[P_ACC_TAU]) * x->dt;
        if (w > 0.0) {
            S[S_START_W] += w;
            S[S_REF_UP] += (w / S[S_START_W]) * (l[0] * mh[0] + l[1] * mh[1] + l[2] * mh[2] - S[S_REF_UP]);
        }
    }
    if (sn > 1e-12 && sa > 0.0) {
        h = 0.5 * f * sa * a;
        k = sin(h) / sn;
        rw = cos(h); rx = cx * k; ry = cy * k; rz = cz * k;
        nw = qw * rw - qx * rx - qy * ry - qz * rz;
        nx = qw * rx + qx * rw + qy * rz - qz * ry;
        ny = qw * ry - qx * rz + qy * rw + qz * rx;
        nz = qw * rz + qx * ry - qy * rx + qz * rw;
    }
    if (mh) {
        double nq[4], e[3];
        nq[0] = nw; nq[1] = nx; nq[2] = ny; nq[3] = nz;
        rotate(nq, mh, e);
        if (e[0] * e[0] + e[1] * e[1] > 1e-12) {
            a = atan2(e[0], e[1]);
            sa = smooth(fabs(a), lo, hi);
            if (sa > 0.0) {
                double t0, t1, t2, t3;
                h = 0.5 * f * sa * dmin(1.0, dmax(2.0 * x->dt / P[P_ACC_TAU], x->dt / S[S_START_T])) * a;
                rw = cos(h); rz = sin(h);
                t0 = rw * nw - rz * nz; t1 = rw * nx - rz * ny; t2 = rw * ny + rz * nx; t3 = rw * nz + rz * nw;
                nw = t0; nx = t1; ny = t2; nz = t3;
            }
        }
    }
    if (nw == qw && nx == qx && ny == qy && nz == qz) return;
    n = sqrt(nw * nw + nx * nx + ny * ny + nz * nz);
    nw = nw / n; nx = nx / n; ny = ny / n; nz = nz / n;
    S[S_Q] = nw; S[S_Q + 1] = nx; S[S_Q + 2] = ny; S[S_Q + 3] = nz;
    turn_earth_lows(S, nw, nx, ny, nz, qw, qx, qy, qz, S[S_MAG_E_INIT] != 0.0);
}

static inline void stage_integrate(const double *P, double *S, struct step_values *x)
{
    double qw = x->q[0], qx = x->q[1], qy = x->q[2], qz = x->q[3], dt = x->dt;
    double cw = x->cw, cx = x->cx, cy = x->cy, cz = x->cz, nw, nx, ny, nz, n;
    (void)P;
    nw = qw + x->dw * dt - cw;
    nx = qx + x->dx * dt - cx;
    ny = qy + x->dy * dt - cy;
    nz = qz + x->dz * dt - cz;
    n = sqrt(nw * nw + nx * nx + ny * ny + nz * nz);
    if (n > TINY && n < HUGE_VAL) {
        S[S_Q] = nw / n; S[S_Q + 1] = nx / n; S[S_Q + 2] = ny / n; S[S_Q + 3] = nz / n;
    }
    if (x->lp_on && S[S_AE_INIT] != 0.0 && x->gn > TINY) {
        double uw = qw - cw, ux = qx - cx, uy = qy - cy, uz = qz - cz, un;
        un = sqrt(uw * uw + ux * ux + uy * uy + uz * uz);
        if (un > TINY && un < HUGE_VAL) {
            turn_earth_lows(S, uw / un, ux / un, uy / un, uz / un, qw, qx, qy, qz,
                            x->cont && S[S_MAG_E_INIT] != 0.0);
        }
    }
}

/* bias from the correction, continuous mode (eqs. 24-25) */
/* bias_motion_kalman (ahf._motion_bias_gain): the motion learning's gain as the Kalman gain of a second
   measurement of the rest bias's random-walk filter: it adds (gk tau)^2 dt to the information T and
   its gain is gk T_m / T, T_m = gk tau^2 (the information it holds alone), at most gk */
static inline double motion_bias_gain(const double *P, double *S, double gk, double dt)
{
    double tau = P[P_BIAS_REST_TAU], tm = gk * tau * tau, T = S[S_BIAS_REST_T] + tm * gk * dt;
    S[S_BIAS_REST_T] = T;
    return T > tm ? gk * tm / T : gk;
}

static inline void stage_correction_bias_continuous(const double *P, double *S, struct step_values *x)
{
    const double *q = x->q, *nabla = x->nabla;
    double gn = x->gn, bias_mode = P[P_BIAS_MODE], w_rest = x->w_rest;
    if (P[P_BIAS_MOTION_MEAN] != 0.0 && S[S_REST_SEEN] < 1.0 && x->gyr) {
        /* bias_motion_mean (ahf.py): the step's rate averaged over 1 / bias_motion_gain until a rest */
        /* the running mean of the rates so far until it holds the learning's time, then the low-pass */
        double dt = x->dt, t = S[S_GYR_MEAN_T] + dt, k;
        S[S_GYR_MEAN_T] = t;
        k = dmin(1.0, dmax(dt * P[P_BIAS_GAIN], dt / t));
        S[S_GYR_MEAN] = S[S_GYR_MEAN] + k * (x->wx - S[S_GYR_MEAN]);
        S[S_GYR_MEAN + 1] = S[S_GYR_MEAN + 1] + k * (x->wy - S[S_GYR_MEAN + 1]);
        S[S_GYR_MEAN + 2] = S[S_GYR_MEAN + 2] + k * (x->wz - S[S_GYR_MEAN + 2]);
    }
    if (gn > TINY && bias_mode == 2.0 && w_rest < 1.0) {
        double gk = P[P_BIAS_GAIN] * (1.0 - w_rest) / x->boost, u, gi;
        /* bias_motion_mean, before a rest: the inclination part's own gain (ahf.py) */
        int split = P[P_BIAS_MOTION_MEAN] != 0.0 && S[S_REST_SEEN] < 1.0;
        gi = gk;
        if (P[P_BIAS_MOTION_RATE] > 0.0) {
            double w2 = x->wx * x->wx + x->wy * x->wy + x->wz * x->wz;
            double rr = P[P_BIAS_MOTION_RATE] * P[P_BIAS_MOTION_RATE];
            if (split) {
                /* the mean rate over the learning's time, blended by rest_seen */
                double seen = S[S_REST_SEEN], m0 = S[S_GYR_MEAN], m1 = S[S_GYR_MEAN + 1], m2 = S[S_GYR_MEAN + 2];
                gi = gk / (1.0 + (w2 * seen + (1.0 - seen) * (m0 * m0 + m1 * m1 + m2 * m2)) / rr);
            }
            gk = gk / (1.0 + w2 / rr);
        }
        if (P[P_GAIT_TIME] > 0.0) {
            /* in a gait the corrections follow the accelerometer's sustained tilt as much as the drift */
            double keep = 1.0 - gait_weight(P, S);
            gk = gk * keep;
            gi = gi * keep;
        }
        if (P[P_BIAS_MOTION_KALMAN] != 0.0 && P[P_BIAS_KALMAN] != 0.0) {
            double g0 = gk;
            gk = motion_bias_gain(P, S, gk, x->dt);
            if (split && g0 != 0.0) gi = gi * (gk / g0);  /* g0 is 0 only where a gait took the learning */
        }
        u = P[P_BIAS_CLEAN] != 0.0 ? x->off : 0.0;
        /* the heading's part only as far as the field is at its reference norm (ahf: a field off it
           is off in direction by a like angle, and its corrections are its error as much as the drift) */
        if (split) {
            /* the inclination's part at its gain, the heading's at the instantaneous rate's */
            double v = (1.0 - u) * gk - gi;  /* gi (c - h) + (1 - u) gk h, written gi c + v h */
            bias_step(S, q[0], q[1], q[2], q[3], gi * x->cw + v * x->hw, gi * x->cx + v * x->hx,
                      gi * x->cy + v * x->hy, gi * x->cz + v * x->hz, 1.0, P[P_BIAS_MAX]);
        } else if (u > 0.0)
            bias_step(S, q[0], q[1], q[2], q[3], x->cw - u * x->hw, x->cx - u * x->hx, x->cy - u * x->hy,
                      x->cz - u * x->hz, gk, P[P_BIAS_MAX]);
        else
            bias_step(S, q[0], q[1], q[2], q[3], x->cw, x->cx, x->cy, x->cz, gk, P[P_BIAS_MAX]);
    } else if (gn > TINY && bias_mode == 1.0 && x->have_nabla) {
        bias_step(S, q[0], q[1], q[2], q[3], nabla[0], nabla[1], nabla[2], nabla[3], P[P_ZETA] * x->dt / gn,
                  P[P_BIAS_MAX]);
    }
}

/* bias from the correction, flags mode (eqs. 24-25) */
static inline void stage_correction_bias_flags(const double *P, double *S, struct step_values *x)
{
    const double *q = x->q, *nabla = x->nabla;
    double gn = x->gn, bias_mode = P[P_BIAS_MODE];
    if (gn > TINY && (bias_mode == 1.0 || (bias_mode == 2.0 && !x->rest))) {
        double gk;
        if (bias_mode == 1.0) gk = P[P_ZETA] * x->dt / gn;
        else gk = P[P_BIAS_GAIN] * x->k;
        bias_step(S, q[0], q[1], q[2], q[3], nabla[0], nabla[1], nabla[2], nabla[3], gk, P[P_BIAS_MAX]);
    }
}

/* re-initialisation (flags mode): undisturbed readings persistently far from the estimate */
static inline void stage_reinit(const double *P, double *S, struct step_values *x)
{
    const double *up = x->have_ag ? x->ag : x->ah;
    int far = 0;
    if (x->acc_use || x->have_ag)
        far = angle(x->fa, up) > P[P_REINIT_ANGLE] || (x->mag_use && fabs(x->heading_err) > P[P_REINIT_ANGLE]);
    if (far) {
        S[S_STUCK_T] += x->dt;
        if (S[S_STUCK_T] > P[P_RECOVERY]) {
            double qo[4] = {S[S_Q], S[S_Q + 1], S[S_Q + 2], S[S_Q + 3]};
            if (x->mag_use) from_acc_mag(up[0], up[1], up[2], x->mag, S + S_Q);
            else tilt_fix(S + S_Q, up);
            if (x->lp_on && S[S_AE_INIT] != 0.0) {
                /* the low-pass lives in the estimated earth frame: carry both stages into the new one */
                double qi[4] = {qo[0], -qo[1], -qo[2], -qo[3]}, b[3];
                rotate(qi, S + S_AE, b);
                rotate(S + S_Q, b, S + S_AE);
                rotate(qi, S + S_AE2, b);
                rotate(S + S_Q, b, S + S_AE2);
            }
            S[S_STUCK_T] = 0.0;
            S[S_ERR_LP] = 0.0;
            S[S_LAMBDA] = P[P_LAM_MAX];
            x->flags |= REINIT;
        }
    } else {
        S[S_STUCK_T] = 0.0;
    }
}

/* the accelerometer as its mean over acc_mean_time (continuous mode; ahf._stage_acc_mean): a
 * first-order low-pass in the body frame, its previous value turned with the bias-corrected gyroscope
 * first (v - dt w x v); at a sampling interval of acc_mean_time or more the reading as it is. Returns
 * the reading the step uses: acc itself or out (3). */
static const double *stage_acc_mean(const double *P, double *S, const double *gyr, const double *acc,
                                    double dt, double *out)
{
    double t = P[P_ACC_MEAN_TIME];
    double v0 = S[S_ACC_MEAN], v1 = S[S_ACC_MEAN + 1], v2 = S[S_ACC_MEAN + 2];
    double k;
    if (dt >= t || (v0 == 0.0 && v1 == 0.0 && v2 == 0.0)) {
        S[S_ACC_MEAN] = acc[0];
        S[S_ACC_MEAN + 1] = acc[1];
        S[S_ACC_MEAN + 2] = acc[2];
        return acc;
    }
    if (gyr) {
        double w0 = gyr[0] - S[S_BIAS];
        double w1 = gyr[1] - S[S_BIAS + 1];
        double w2 = gyr[2] - S[S_BIAS + 2];
        double c0 = w1 * v2 - w2 * v1;
        double c1 = w2 * v0 - w0 * v2;
        double c2 = w0 * v1 - w1 * v0;
        v0 = v0 - dt * c0;
        v1 = v1 - dt * c1;
        v2 = v2 - dt * c2;
    }
    k = dt / t;
    v0 = v0 + k * (acc[0] - v0);
    v1 = v1 + k * (acc[1] - v1);
    v2 = v2 + k * (acc[2] - v2);
    S[S_ACC_MEAN] = out[0] = v0;
    S[S_ACC_MEAN + 1] = out[1] = v1;
    S[S_ACC_MEAN + 2] = out[2] = v2;
    return out;
}

/* The symmetric 3 x 3 matrix [[a, b, c], [b, d, e], [c, e, f]]'s adjugate (its cofactors: the inverse
   times the determinant) as out[0..5] = xx, xy, xz, yy, yz, zz, and its determinant as out[6]
   (ahf._sym3_adjugate). */
static void sym3_adjugate(double a, double b, double c, double d, double e, double f, double *out)
{
    double ca = d * f - e * e, cb = c * e - b * f, cc = b * e - c * d;
    out[0] = ca; out[1] = cb; out[2] = cc;
    out[3] = a * f - c * c; out[4] = b * c - a * e; out[5] = a * d - b * b;
    out[6] = a * ca + b * cb + c * cc;
}

/* the field reading less the body-fixed offset's estimate as far as the data determine it
 * (mag_offset_track; ahf._mag_offset_removed): m - w o, w = smooth(o^T I o, 9, 36). Returns the reading
 * the step uses: mag itself or out (3). */
static const double *mag_offset_removed(const double *P, double *S, const double *mag, double *out,
                                        double *trust)
{
    double o0 = S[S_OFS_O], o1 = S[S_OFS_O + 1], o2 = S[S_OFS_O + 2];
    double a, b, c, d, e, f, u0, u1, u2, c2, w, m0, m1, m2, var;
    *trust = 1.0;
    if (S[S_OFS_MREF] == 0.0 && S[S_OFS_MREF + 1] == 0.0 && S[S_OFS_MREF + 2] == 0.0) {
        if (S[S_REF_NORM] > 0.0) {  /* the reading after the reference's */
            S[S_OFS_MREF] = mag[0];
            S[S_OFS_MREF + 1] = mag[1];
            S[S_OFS_MREF + 2] = mag[2];
        }
        return mag;
    }
    if (o0 == 0.0 && o1 == 0.0 && o2 == 0.0) return mag;
    a = S[S_OFS_I]; b = S[S_OFS_I + 1]; c = S[S_OFS_I + 2];
    d = S[S_OFS_I + 3]; e = S[S_OFS_I + 4]; f = S[S_OFS_I + 5];
    u0 = a * o0 + b * o1 + c * o2;
    u1 = b * o0 + d * o1 + e * o2;
    u2 = c * o0 + e * o1 + f * o2;
    c2 = o0 * u0 + o1 * u1 + o2 * u2;
    if (!(c2 > 9.0)) return mag;
    {
        /* the estimate's variance against the field tests' resolution (mag_norm_tol |b_ref|) */
        double ref = S[S_REF_NORM], r = P[P_MAG_NORM_TOL] * ref, r2 = r * r, eps = 1.0 / r2, adj[7];
        sym3_adjugate(a + eps, b, c, d + eps, e, f + eps, adj);
        var = (adj[0] + adj[3] + adj[5]) / adj[6];
        if (!(var < r2)) return mag;
        w = smooth(c2, 9.0, 36.0) * (1.0 - (var > 0.25 * r2 ? smooth(var, 0.25 * r2, r2) : 0.0));
    }
    {
        /* was the offset there when the reference was learned (ahf._mag_offset_removed)? */
        double n_c, nr, j0, j1, j2, ref, d_abs, d_pres, llr;
        m0 = mag[0] - o0;
        m1 = mag[1] - o1;
        m2 = mag[2] - o2;
        n_c = sqrt(m0 * m0 + m1 * m1 + m2 * m2);
        j0 = S[S_OFS_MREF]; j1 = S[S_OFS_MREF + 1]; j2 = S[S_OFS_MREF + 2];
        nr = sqrt(j0 * j0 + j1 * j1 + j2 * j2);
        j0 = j0 - o0; j1 = j1 - o1; j2 = j2 - o2;
        ref = S[S_REF_NORM];
        d_abs = n_c - ref;
        d_pres = n_c - ref * sqrt(j0 * j0 + j1 * j1 + j2 * j2) / nr;
        llr = S[S_OFS_LLR] + w * (d_abs * d_abs - d_pres * d_pres) / P[P_OFS_NOISE2];
        llr = llr < 36.0 ? llr : 36.0;
        llr = llr > -36.0 ? llr : -36.0;
        S[S_OFS_LLR] = llr;
        w = w * (1.0 - smooth(llr, -9.0, 9.0));
    }
    m0 = mag[0] - w * o0;
    m1 = mag[1] - w * o1;
    m2 = mag[2] - w * o2;
    if (!(m0 * m0 + m1 * m1 + m2 * m2 > 1e-6)) return mag;
    *trust = 1.0 / (1.0 + w * var / P[P_OFS_NOISE2]);
    out[0] = m0;
    out[1] = m1;
    out[2] = m2;
    return out;
}

/* the rotation matrix (rows) of a unit quaternion, body to earth (ahf._matrix) */
static void quat_matrix(double w, double x, double y, double z, double *r)
{
    double xx = x * x, yy = y * y, zz = z * z, xy = x * y, xz = x * z, yz = y * z;
    double wx = w * x, wy = w * y, wz = w * z;
    r[0] = 1.0 - 2.0 * (yy + zz); r[1] = 2.0 * (xy - wz); r[2] = 2.0 * (xz + wy);
    r[3] = 2.0 * (xy + wz); r[4] = 1.0 - 2.0 * (xx + zz); r[5] = 2.0 * (yz - wx);
    r[6] = 2.0 * (xz - wy); r[7] = 2.0 * (yz + wx); r[8] = 1.0 - 2.0 * (xx + yy);
}

/* the body-fixed field offset's estimate, after the step (mag_offset_track; ahf._stage_mag_offset):
 * pairs m_k - R_rel^T m_j = (I - R_rel^T) o, R_rel from the bias-corrected gyroscope, a recursive least
 * squares forgotten over mag_offset_tau. mag: the raw reading or NULL (the rotation only integrated). */
static void stage_mag_offset(const double *P, double *S, const struct step_values *x, const double *mag)
{
    double n = S[S_OFS_N] + 1.0;
    double vx = S[S_OFS_Q], vy = S[S_OFS_Q + 1], vz = S[S_OFS_Q + 2], vw, h, ax, ay, az;
    double j0, j1, j2, ref;
    int have;
    if (!x->gyr || x->gyr_saturated || x->w_clip > 0.0) {
        /* the rotation is not known: the pair is dropped */
        S[S_OFS_M] = S[S_OFS_M + 1] = S[S_OFS_M + 2] = 0.0;
        S[S_OFS_Q] = S[S_OFS_Q + 1] = S[S_OFS_Q + 2] = 0.0;
        S[S_OFS_N] = 0.0;
        return;
    }
    S[S_OFS_N] = n;
    vw = 1.0 - (vx * vx + vy * vy + vz * vz);
    vw = vw > 0.0 ? sqrt(vw) : 0.0;
    h = 0.5 * x->dt;
    ax = h * x->wx;
    ay = h * x->wy;
    az = h * x->wz;
    if (!(ax == 0.0 && ay == 0.0 && az == 0.0)) {
        double nw = vw - (vx * ax + vy * ay + vz * az);
        double nx = vx + (vw * ax + vy * az - vz * ay);
        double ny = vy + (vw * ay - vx * az + vz * ax);
        double nz = vz + (vw * az + vx * ay - vy * ax);
        double r = sqrt(nw * nw + nx * nx + ny * ny + nz * nz);
        if (nw < 0.0) r = -r;
        vw = nw / r;
        vx = nx / r;
        vy = ny / r;
        vz = nz / r;
        S[S_OFS_Q] = vx;
        S[S_OFS_Q + 1] = vy;
        S[S_OFS_Q + 2] = vz;
    }
    if (!mag) return;
    j0 = S[S_OFS_M];
    j1 = S[S_OFS_M + 1];
    j2 = S[S_OFS_M + 2];
    have = !(j0 == 0.0 && j1 == 0.0 && j2 == 0.0);
    if (have && !(n >= P[P_OFS_PAIR])) return;
    ref = S[S_REF_NORM];
    if (have && ref > 0.0) {
        double R[9], h00, h01, h02, h10, h11, h12, h20, h21, h22, o0, o1, o2, e0, e1, e2, g0, g1, g2;
        double t, rmax, u, mt, tau, lam, a, b, c, d, e, f, r, eps, adj[7];
        double m0 = mag[0], m1 = mag[1], m2 = mag[2];
        quat_matrix(vw, vx, vy, vz, R);
        h00 = 1.0 - R[0]; h01 = -R[3]; h02 = -R[6];
        h10 = -R[1]; h11 = 1.0 - R[4]; h12 = -R[7];
        h20 = -R[2]; h21 = -R[5]; h22 = 1.0 - R[8];
        o0 = S[S_OFS_O];
        o1 = S[S_OFS_O + 1];
        o2 = S[S_OFS_O + 2];
        e0 = m0 - (R[0] * j0 + R[3] * j1 + R[6] * j2) - (h00 * o0 + h01 * o1 + h02 * o2);
        e1 = m1 - (R[1] * j0 + R[4] * j1 + R[7] * j2) - (h10 * o0 + h11 * o1 + h12 * o2);
        e2 = m2 - (R[2] * j0 + R[5] * j1 + R[8] * j2) - (h20 * o0 + h21 * o1 + h22 * o2);
        t = n / P[P_RATE];
        rmax = P[P_REST_RATE];
        u = (rmax + S[S_REST_SEEN] * (P[P_REST_BIAS_RATE] - rmax)) * t;
        mt = P[P_MAG_TIMING];
        {
            /* the pair's covariance: noise and bias per axis, each reading's timing along w x m */
            double mt2 = mt * mt, s0 = P[P_OFS_NOISE2] + u * u * (j0 * j0 + j1 * j1 + j2 * j2);
            double wx = x->wx, wy = x->wy, wz = x->wz, p0, p1, p2, d0, d1, d2, b0, b1, b2;
            double sa, sb, sc, sd, se, sf, w00, w01, w02, w11, w12, w22, f0, f1, f2;
            double k00, k10, k20, k01, k11, k21, k02, k12, k22;
            if (P[P_OFS_FRAME2] > 0.0)  /* mag_offset_frame_error: the earth field turned wrong by it times the pair's chord */
                s0 += P[P_OFS_FRAME2] * 4.0 * (vx * vx + vy * vy + vz * vz) * (ref * ref);
            p0 = wy * m2 - wz * m1;
            p1 = wz * m0 - wx * m2;
            p2 = wx * m1 - wy * m0;
            d0 = S[S_OFS_MD]; d1 = S[S_OFS_MD + 1]; d2 = S[S_OFS_MD + 2];
            b0 = R[0] * d0 + R[3] * d1 + R[6] * d2;
            b1 = R[1] * d0 + R[4] * d1 + R[7] * d2;
            b2 = R[2] * d0 + R[5] * d1 + R[8] * d2;
            sa = s0 + mt2 * (p0 * p0 + b0 * b0);
            sb = mt2 * (p0 * p1 + b0 * b1);
            sc = mt2 * (p0 * p2 + b0 * b2);
            sd = s0 + mt2 * (p1 * p1 + b1 * b1);
            se = mt2 * (p1 * p2 + b1 * b2);
            sf = s0 + mt2 * (p2 * p2 + b2 * b2);
            sym3_adjugate(sa, sb, sc, sd, se, sf, adj);
            w00 = adj[0] / adj[6]; w01 = adj[1] / adj[6]; w02 = adj[2] / adj[6];
            w11 = adj[3] / adj[6]; w12 = adj[4] / adj[6]; w22 = adj[5] / adj[6];
            f0 = w00 * e0 + w01 * e1 + w02 * e2;
            f1 = w01 * e0 + w11 * e1 + w12 * e2;
            f2 = w02 * e0 + w12 * e1 + w22 * e2;
            k00 = w00 * h00 + w01 * h10 + w02 * h20;
            k10 = w01 * h00 + w11 * h10 + w12 * h20;
            k20 = w02 * h00 + w12 * h10 + w22 * h20;
            k01 = w00 * h01 + w01 * h11 + w02 * h21;
            k11 = w01 * h01 + w11 * h11 + w12 * h21;
            k21 = w02 * h01 + w12 * h11 + w22 * h21;
            k02 = w00 * h02 + w01 * h12 + w02 * h22;
            k12 = w01 * h02 + w11 * h12 + w12 * h22;
            k22 = w02 * h02 + w12 * h12 + w22 * h22;
            g0 = h00 * f0 + h10 * f1 + h20 * f2;
            g1 = h01 * f0 + h11 * f1 + h21 * f2;
            g2 = h02 * f0 + h12 * f1 + h22 * f2;
            tau = P[P_OFS_TAU];
            lam = tau / (tau + t * ((e0 * f0 + e1 * f1 + e2 * f2) / 3.0));
            a = lam * S[S_OFS_I] + (h00 * k00 + h10 * k10 + h20 * k20);
            b = lam * S[S_OFS_I + 1] + (h00 * k01 + h10 * k11 + h20 * k21);
            c = lam * S[S_OFS_I + 2] + (h00 * k02 + h10 * k12 + h20 * k22);
            d = lam * S[S_OFS_I + 3] + (h01 * k01 + h11 * k11 + h21 * k21);
            e = lam * S[S_OFS_I + 4] + (h01 * k02 + h11 * k12 + h21 * k22);
            f = lam * S[S_OFS_I + 5] + (h02 * k02 + h12 * k12 + h22 * k22);
        }
        S[S_OFS_I] = a; S[S_OFS_I + 1] = b; S[S_OFS_I + 2] = c;
        S[S_OFS_I + 3] = d; S[S_OFS_I + 4] = e; S[S_OFS_I + 5] = f;
        r = P[P_MAG_NORM_TOL] * ref;
        eps = 1.0 / (r * r);
        sym3_adjugate(a + eps, b, c, d + eps, e, f + eps, adj);
        if (adj[6] > 0.0) {
            S[S_OFS_O] = o0 + (adj[0] * g0 + adj[1] * g1 + adj[2] * g2) / adj[6];
            S[S_OFS_O + 1] = o1 + (adj[1] * g0 + adj[3] * g1 + adj[4] * g2) / adj[6];
            S[S_OFS_O + 2] = o2 + (adj[2] * g0 + adj[4] * g1 + adj[5] * g2) / adj[6];
        }
    }
    S[S_OFS_M] = mag[0];
    S[S_OFS_M + 1] = mag[1];
    S[S_OFS_M + 2] = mag[2];
    S[S_OFS_MD] = x->wy * mag[2] - x->wz * mag[1];
    S[S_OFS_MD + 1] = x->wz * mag[0] - x->wx * mag[2];
    S[S_OFS_MD + 2] = x->wx * mag[1] - x->wy * mag[0];
    S[S_OFS_Q] = S[S_OFS_Q + 1] = S[S_OFS_Q + 2] = 0.0;
    S[S_OFS_N] = 0.0;
}

/* one sample; gyr/acc/mag NULL when unusable; the caller ORs its own flags into S[S_FLAGS] */
static void ahf_step(const double *P, double *S, const double *gyr, const double *acc, const double *mag,
                     double dt, int mag_missing, int gyr_saturated, int acc_saturated)
{
    struct step_values x;
    double acc_mean[3], mag_ofs[3], trust = 1.0;
    const double *raw = mag;
    int ofs = P[P_OFS_TAU] > 0.0 && P[P_CONTINUOUS] != 0.0;
    if (acc && P[P_ACC_MEAN_TIME] > 0.0 && P[P_CONTINUOUS] != 0.0)
        acc = stage_acc_mean(P, S, gyr, acc, dt, acc_mean);
    if (ofs && mag) mag = mag_offset_removed(P, S, mag, mag_ofs, &trust);
    step_values_init(&x, P, gyr, acc, mag, dt, mag_missing, gyr_saturated, acc_saturated);
    if (S[S_INIT] == 0.0) {
        stage_initialise(P, S, &x);
        S[S_FLAGS] = (double)x.flags;
        return;
    }
    stage_disturbance(P, S, &x);
    if (x.cont) {
        stage_disturbance_continuous(P, S, &x);
        if (ofs) x.w_mag = x.w_mag * trust;
    } else {
        stage_disturbance_flags(P, S, &x);
    }
    stage_rest(P, S, &x);
    if (x.cont) stage_clipping(P, S, &x);
    stage_predict(P, S, &x);
    stage_inclination(P, S, &x);
    stage_errors_weights(P, S, &x);
    stage_direction(P, S, &x);
    if (x.cont) {
        stage_recovery_level(P, S, &x);
        if (P[P_CLIP_RECOVERY] != 0.0) stage_clip_recovery(P, S, &x);
        stage_correction_continuous(P, S, &x);
        if (P[P_HDG_DRIFT] != 0.0) stage_heading_drift(P, S, &x);
    } else {
        stage_correction_flags(P, S, &x);
    }
    stage_integrate(P, S, &x);
    if (x.cont) {
        stage_start_align(P, S, &x);
        stage_correction_bias_continuous(P, S, &x);
        if (ofs) stage_mag_offset(P, S, &x, raw);
    } else {
        stage_correction_bias_flags(P, S, &x);
        stage_reinit(P, S, &x);
    }
    S[S_FLAGS] = (double)x.flags;
}

/* common.check_vector: 1 if usable */
static int check_vec(const double *v, double limit, int allow_zero)
{
    double x = v[0], y = v[1], z = v[2], n2 = x * x + y * y + z * z, m;
    if (!(n2 < HUGE_VAL)) return 0;
    if (!allow_zero && !(n2 > TINY2)) return 0;
    m = dmax(dmax(fabs(x), fabs(y)), fabs(z));
    if (m >= SATURATION_FRACTION * limit) return 0;
    return 1;
}

/* ahf._checked_kept: *ok on entry says the reading was read; on return whether it is used; returns
   whether it is used saturated (continuous mode keeps a finite saturated reading) */
static int kept_state(const double *P, const double *v, double limit, int allow_zero, int *ok)
{
    if (!*ok) return 0;
    if (check_vec(v, limit, allow_zero)) return 0;
    *ok = P[P_CONTINUOUS] != 0.0 && check_vec(v, HUGE_VAL, allow_zero);
    return *ok;
}

/* common.resolve_dt; returns the step, sets *flag */
static double resolve_dt(const double *P, int have, double d, int *flag)
{
    *flag = 0;
    if (!have) return 1.0 / P[P_RATE];
    if (!(d > 0.0)) { *flag = 1; return 1.0 / P[P_RATE]; }
    if (d > P[P_MAX_DT]) { *flag = 1; return P[P_MAX_DT]; }
    return d;
}

/* ---- Python glue ---------------------------------------------------------------------------------- */

/* Read a 3-vector from any object; 1 on success, 0 if it is not three numbers (never raises). */
static int read_vec(PyObject *obj, double *out)
{
#ifdef HMCS_NUMPY
    if (PyArray_Check(obj)) {  /* native float64 (3,), any stride: the values the buffer path reads */
        PyArrayObject *arr = (PyArrayObject *)obj;
        if (PyArray_NDIM(arr) == 1 && PyArray_DIM(arr, 0) == 3 && PyArray_TYPE(arr) == NPY_DOUBLE
            && PyArray_ISNOTSWAPPED(arr)) {
            const char *p = PyArray_BYTES(arr);
            const npy_intp step = PyArray_STRIDE(arr, 0);
            memcpy(out, p, sizeof(double));
            memcpy(out + 1, p + step, sizeof(double));
            memcpy(out + 2, p + 2 * step, sizeof(double));
            return 1;
        }
    }
#endif
    if (PyObject_CheckBuffer(obj)) {
        Py_buffer view;
        if (PyObject_GetBuffer(obj, &view, PyBUF_ND | PyBUF_FORMAT) == 0) {
            int ok = 0;
            if (view.ndim == 1 && view.shape[0] == 3 && view.format && view.format[1] == '\0') {
                char f = view.format[0];
                if (f == 'd') { memcpy(out, view.buf, 3 * sizeof(double)); ok = 1; }
                else if (f == 'f') {
                    const float *p = (const float *)view.buf;
                    out[0] = p[0]; out[1] = p[1]; out[2] = p[2]; ok = 1;
                } else {
                    ok = -1;  /* other element types: fall back to the sequence path */
                }
            }
            PyBuffer_Release(&view);
            if (ok == 1) return 1;
            if (ok == 0) return 0;
        } else {
            PyErr_Clear();
        }
    }
    {
        PyObject *seq = PySequence_Fast(obj, "");
        Py_ssize_t i;
        if (!seq) { PyErr_Clear(); return 0; }
        if (PySequence_Fast_GET_SIZE(seq) != 3) { Py_DECREF(seq); return 0; }
        for (i = 0; i < 3; i++) {
            PyObject *item = PySequence_Fast_GET_ITEM(seq, i);
            double v;
            if (PyFloat_CheckExact(item)) v = PyFloat_AS_DOUBLE(item);
            else if (PyUnicode_Check(item) || PyBytes_Check(item) || PySequence_Check(item)) {
                Py_DECREF(seq); return 0;
            } else {
                v = PyFloat_AsDouble(item);
                if (v == -1.0 && PyErr_Occurred()) { PyErr_Clear(); Py_DECREF(seq); return 0; }
            }
            out[i] = v;
        }
        Py_DECREF(seq);
        return 1;
    }
}

static int get_params(PyObject *obj, Py_buffer *view)
{
    if (PyObject_GetBuffer(obj, view, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) return 0;
    if (!view->format || strcmp(view->format, "d") != 0 || view->len != N_PARAMS * (Py_ssize_t)sizeof(double)) {
        PyBuffer_Release(view);
        PyErr_SetString(PyExc_ValueError, "params must be a float64 vector of the AHF parameter layout");
        return 0;
    }
    return 1;
}

static int get_state(PyObject *obj, Py_buffer *view)
{
    if (PyObject_GetBuffer(obj, view, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | PyBUF_WRITABLE) < 0) return 0;
    if (!view->format || strcmp(view->format, "d") != 0 || view->len != N_STATE * (Py_ssize_t)sizeof(double)) {
        PyBuffer_Release(view);
        PyErr_SetString(PyExc_ValueError, "state must be a writable float64 vector of the AHF state layout");
        return 0;
    }
    return 1;
}

/* one sample from Python objects (gyr, acc, mag or None, dt or None); never fails */
static void step_objects(const double *P, double *S, PyObject *gyr, PyObject *acc, PyObject *mag, PyObject *dt)
{
    double g[3], a[3], m[3], d = 0.0, dtv;
    int gok, gsat, aok, asat, mok = 0, have_dt = 0, dflag, mag_missing;
    gok = read_vec(gyr, g);
    gsat = kept_state(P, g, P[P_GYR_RANGE], 1, &gok);
    aok = read_vec(acc, a);
    asat = kept_state(P, a, P[P_ACC_RANGE], 0, &aok);
    mag_missing = mag == Py_None;
    if (!mag_missing) mok = read_vec(mag, m) && check_vec(m, P[P_MAG_RANGE], 0);
    if (dt != Py_None) {
        have_dt = 1;
        if (PyFloat_CheckExact(dt)) d = PyFloat_AS_DOUBLE(dt);
        else {
            d = PyFloat_AsDouble(dt);
            if (d == -1.0 && PyErr_Occurred()) { PyErr_Clear(); d = NAN; }
        }
    }
    dtv = resolve_dt(P, have_dt, d, &dflag);
    ahf_step(P, S, gok ? g : NULL, aok ? a : NULL, mok ? m : NULL, dtv, mag_missing, gsat, asat);
    if (dflag) S[S_FLAGS] = (double)((int)S[S_FLAGS] | DT_REPLACED);
}

static PyObject *py_step(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Py_buffer pv, sv;
    (void)self;
    if (nargs != 6) {
        PyErr_SetString(PyExc_TypeError, "step(params, state, gyr, acc, mag, dt)");
        return NULL;
    }
    if (!get_params(args[0], &pv)) return NULL;
    if (!get_state(args[1], &sv)) { PyBuffer_Release(&pv); return NULL; }
    step_objects((const double *)pv.buf, (double *)sv.buf, args[2], args[3], args[4], args[5]);
    PyBuffer_Release(&sv);
    PyBuffer_Release(&pv);
    Py_RETURN_NONE;
}

/* ---- Stepper: params and state buffers held open, so a per-sample call costs only the inputs ---- */

typedef struct {
    PyObject_HEAD
    Py_buffer pv, sv;
    PyObject *result;  /* callable returning the new orientation (a copy of the state's q) */
    int open;
} Stepper;

static void stepper_dealloc(Stepper *self)
{
    if (self->open) {
        PyBuffer_Release(&self->sv);
        PyBuffer_Release(&self->pv);
    }
    Py_XDECREF(self->result);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static PyObject *stepper_new(PyTypeObject *type, PyObject *args, PyObject *kwds)
{
    PyObject *params, *state, *result;
    Stepper *self;
    if (kwds && PyDict_GET_SIZE(kwds)) {
        PyErr_SetString(PyExc_TypeError, "Stepper(params, state, result) takes no keywords");
        return NULL;
    }
    if (!PyArg_ParseTuple(args, "OOO:Stepper", &params, &state, &result)) return NULL;
    if (!PyCallable_Check(result)) {
        PyErr_SetString(PyExc_TypeError, "result must be callable");
        return NULL;
    }
    self = (Stepper *)type->tp_alloc(type, 0);
    if (!self) return NULL;
    if (!get_params(params, &self->pv)) { Py_DECREF(self); return NULL; }
    if (!get_state(state, &self->sv)) { PyBuffer_Release(&self->pv); Py_DECREF(self); return NULL; }
    self->open = 1;
    Py_INCREF(result);
    self->result = result;
    return (PyObject *)self;
}

static PyObject *stepper_update(Stepper *self, PyObject *const *args, Py_ssize_t nargs, PyObject *kwnames)
{
    static const char *names[4] = {"gyr", "acc", "mag", "dt"};
    PyObject *v[4] = {NULL, NULL, Py_None, Py_None};
    Py_ssize_t i, j, nk = kwnames ? PyTuple_GET_SIZE(kwnames) : 0;
    if (nargs > 4) {
        PyErr_SetString(PyExc_TypeError, "update(gyr, acc, mag=None, dt=None) takes at most 4 arguments");
        return NULL;
    }
    for (i = 0; i < nargs; i++) v[i] = args[i];
    for (i = 0; i < nk; i++) {
        PyObject *key = PyTuple_GET_ITEM(kwnames, i);
        for (j = 0; j < 4; j++)
            if (PyUnicode_CompareWithASCIIString(key, names[j]) == 0) break;
        if (j == 4 || j < nargs) {
            PyErr_Format(PyExc_TypeError, "update() got an unexpected or repeated argument %R", key);
            return NULL;
        }
        v[j] = args[nargs + i];
    }
    if (!v[0] || !v[1]) {
        PyErr_SetString(PyExc_TypeError, "update() needs gyr and acc");
        return NULL;
    }
    step_objects((const double *)self->pv.buf, (double *)self->sv.buf, v[0], v[1], v[2], v[3]);
#ifdef HMCS_NUMPY
    {  /* result() is a copy of the state's q: made here directly */
        npy_intp four = 4;
        PyObject *q = PyArray_SimpleNew(1, &four, NPY_DOUBLE);
        if (q) memcpy(PyArray_DATA((PyArrayObject *)q), (const double *)self->sv.buf + S_Q, 4 * sizeof(double));
        return q;
    }
#else
    return PyObject_CallNoArgs(self->result);
#endif
}

static int get_rows(PyObject *obj, Py_buffer *view, Py_ssize_t n, Py_ssize_t cols, int writable, const char *name);

/* Stepper.rows(gyrs, accs, mags, dts, out, states): N samples, item i of each list being what update()
   takes (gyr, acc, mag or None, dt or None), each stepped exactly as update() steps it, with the held
   buffers: one call per node and read pass. out (N, 4) float64 gets q after each sample, states
   (N, N_STATE) float64 or None the state after each sample. Additive: update() is unchanged. */
static PyObject *stepper_rows(Stepper *self, PyObject *const *args, Py_ssize_t nargs)
{
    Py_buffer ov, xv;
    PyObject *seq[4] = {NULL, NULL, NULL, NULL};
    Py_ssize_t n, i, k;
    int have_states;
    if (nargs != 6) {
        PyErr_SetString(PyExc_TypeError, "rows(gyrs, accs, mags, dts, out, states)");
        return NULL;
    }
    if (PyObject_GetBuffer(args[4], &ov, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | PyBUF_WRITABLE) < 0) return NULL;
    n = ov.len / (4 * (Py_ssize_t)sizeof(double));
    if (!ov.format || strcmp(ov.format, "d") != 0 || ov.len != n * 4 * (Py_ssize_t)sizeof(double)) {
        PyErr_SetString(PyExc_ValueError, "out must be a C-contiguous float64 array of N x 4");
        PyBuffer_Release(&ov);
        return NULL;
    }
    have_states = args[5] != Py_None;
    if (have_states && !get_rows(args[5], &xv, n, N_STATE, 1, "states")) { PyBuffer_Release(&ov); return NULL; }
    for (k = 0; k < 4; k++) {
        seq[k] = PySequence_Fast(args[k], "rows() takes sequences of gyr, acc, mag and dt");
        if (!seq[k] || PySequence_Fast_GET_SIZE(seq[k]) != n) {
            if (seq[k]) PyErr_Format(PyExc_ValueError, "rows(): every sequence must have out's %zd rows", n);
            goto fail;
        }
    }
    {
        const double *P = (const double *)self->pv.buf;
        double *S = (double *)self->sv.buf, *O = (double *)ov.buf, *X = have_states ? (double *)xv.buf : NULL;
        PyObject **G = PySequence_Fast_ITEMS(seq[0]), **A = PySequence_Fast_ITEMS(seq[1]);
        PyObject **M = PySequence_Fast_ITEMS(seq[2]), **D = PySequence_Fast_ITEMS(seq[3]);
        for (i = 0; i < n; i++) {
            step_objects(P, S, G[i], A[i], M[i], D[i]);
            O[4 * i] = S[S_Q]; O[4 * i + 1] = S[S_Q + 1]; O[4 * i + 2] = S[S_Q + 2]; O[4 * i + 3] = S[S_Q + 3];
            if (X) memcpy(X + N_STATE * i, S, N_STATE * sizeof(double));
        }
    }
    for (k = 0; k < 4; k++) Py_DECREF(seq[k]);
    if (have_states) PyBuffer_Release(&xv);
    PyBuffer_Release(&ov);
    Py_RETURN_NONE;
fail:
    for (k = 0; k < 4; k++) Py_XDECREF(seq[k]);
    if (have_states) PyBuffer_Release(&xv);
    PyBuffer_Release(&ov);
    return NULL;
}

/* Stepper.rows_arrays(gyr, acc, mag, has_mag, dts, out, states): rows() for samples held as arrays:
   gyr, acc, mag (N, 3) float64, has_mag N bytes (0: the sample has no magnetometer reading, as mag=None),
   dts a sequence of N floats or None; each sample stepped exactly as update() steps it. */
static PyObject *stepper_rows_arrays(Stepper *self, PyObject *const *args, Py_ssize_t nargs)
{
    Py_buffer gv, av, mv, hv, ov, xv;
    PyObject *dseq = NULL;
    Py_ssize_t n, i;
    int have_states, have_out;
    PyObject *res = NULL;
    if (nargs != 7) {
        PyErr_SetString(PyExc_TypeError, "rows_arrays(gyr, acc, mag, has_mag, dts, out, states)");
        return NULL;
    }
    have_out = args[5] != Py_None;
    if (have_out) {
        if (PyObject_GetBuffer(args[5], &ov, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | PyBUF_WRITABLE) < 0) return NULL;
        n = ov.len / (4 * (Py_ssize_t)sizeof(double));
        if (!ov.format || strcmp(ov.format, "d") != 0 || ov.len != n * 4 * (Py_ssize_t)sizeof(double)) {
            PyErr_SetString(PyExc_ValueError, "out must be a C-contiguous float64 array of N x 4");
            PyBuffer_Release(&ov);
            return NULL;
        }
    } else {
        n = PyObject_Length(args[3]);
        if (n < 0) return NULL;
        if (args[6] == Py_None) {
            PyErr_SetString(PyExc_ValueError, "rows_arrays() needs out or states");
            return NULL;
        }
    }
    if (!get_rows(args[0], &gv, n, 3, 0, "gyr")) goto f1;
    if (!get_rows(args[1], &av, n, 3, 0, "acc")) goto f2;
    if (!get_rows(args[2], &mv, n, 3, 0, "mag")) goto f3;
    if (PyObject_GetBuffer(args[3], &hv, PyBUF_C_CONTIGUOUS) < 0) goto f4;
    if (hv.len != n) { PyErr_Format(PyExc_ValueError, "has_mag must be %zd bytes", n); goto f5; }
    dseq = PySequence_Fast(args[4], "dts must be a sequence");
    if (!dseq) goto f5;
    if (PySequence_Fast_GET_SIZE(dseq) != n) { PyErr_Format(PyExc_ValueError, "dts must have %zd items", n); goto f6; }
    have_states = args[6] != Py_None;
    if (have_states && !get_rows(args[6], &xv, n, N_STATE, 1, "states")) goto f6;
    {
        const double *P = (const double *)self->pv.buf;
        double *S = (double *)self->sv.buf, *O = have_out ? (double *)ov.buf : NULL;
        double *X = have_states ? (double *)xv.buf : NULL;
        const double *G = (const double *)gv.buf, *A = (const double *)av.buf, *M = (const double *)mv.buf;
        const unsigned char *H = (const unsigned char *)hv.buf;
        PyObject **D = PySequence_Fast_ITEMS(dseq);
        for (i = 0; i < n; i++) {
            double g[3], a[3], m[3], d = 0.0, dtv;
            int gok = 1, gsat, aok = 1, asat, mok = 0, dflag, mag_missing = !H[i], have_dt = 0;
            memcpy(g, G + 3 * i, sizeof g);
            memcpy(a, A + 3 * i, sizeof a);
            gsat = kept_state(P, g, P[P_GYR_RANGE], 1, &gok);
            asat = kept_state(P, a, P[P_ACC_RANGE], 0, &aok);
            if (!mag_missing) {
                memcpy(m, M + 3 * i, sizeof m);
                mok = check_vec(m, P[P_MAG_RANGE], 0);
            }
            if (D[i] != Py_None) {  /* as step_objects reads dt */
                have_dt = 1;
                if (PyFloat_CheckExact(D[i])) d = PyFloat_AS_DOUBLE(D[i]);
                else {
                    d = PyFloat_AsDouble(D[i]);
                    if (d == -1.0 && PyErr_Occurred()) { PyErr_Clear(); d = NAN; }
                }
            }
            dtv = resolve_dt(P, have_dt, d, &dflag);
            ahf_step(P, S, gok ? g : NULL, aok ? a : NULL, mok ? m : NULL, dtv, mag_missing, gsat, asat);
            if (dflag) S[S_FLAGS] = (double)((int)S[S_FLAGS] | DT_REPLACED);
            if (O) { O[4 * i] = S[S_Q]; O[4 * i + 1] = S[S_Q + 1]; O[4 * i + 2] = S[S_Q + 2]; O[4 * i + 3] = S[S_Q + 3]; }
            if (X) memcpy(X + N_STATE * i, S, N_STATE * sizeof(double));
        }
    }
    res = Py_None;
    Py_INCREF(res);
    if (have_states) PyBuffer_Release(&xv);
f6:
    Py_DECREF(dseq);
f5:
    PyBuffer_Release(&hv);
f4:
    PyBuffer_Release(&mv);
f3:
    PyBuffer_Release(&av);
f2:
    PyBuffer_Release(&gv);
f1:
    if (have_out) PyBuffer_Release(&ov);
    return res;
}

static PyMethodDef stepper_methods[] = {
    {"update", (PyCFunction)(void (*)(void))stepper_update, METH_FASTCALL | METH_KEYWORDS,
     "update(gyr, acc, mag=None, dt=None): advance one sample and return result()."},
    {"rows_arrays", (PyCFunction)(void (*)(void))stepper_rows_arrays, METH_FASTCALL,
     "rows_arrays(gyr, acc, mag, has_mag, dts, out, states): rows() for (N, 3) arrays and N bytes of has_mag."},
    {"rows", (PyCFunction)(void (*)(void))stepper_rows, METH_FASTCALL,
     "rows(gyrs, accs, mags, dts, out, states): N samples (item i of each sequence as update() takes it), "
     "each as update() steps it; q after each into out (N, 4), the state into states (N, N_STATE) or None."},
    {NULL, NULL, 0, NULL}
};

static PyTypeObject StepperType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "hmcs_daemon.fusion._ahf_accel.Stepper",
    .tp_basicsize = sizeof(Stepper),
    .tp_dealloc = (destructor)stepper_dealloc,
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "Stepper(params, state, result): per-sample AHF steps on buffers held open.",
    .tp_methods = stepper_methods,
    .tp_new = stepper_new,
};

static int get_rows(PyObject *obj, Py_buffer *view, Py_ssize_t n, Py_ssize_t cols, int writable, const char *name)
{
#ifdef HMCS_NUMPY
    /* a numpy array the buffer protocol would give as it is (C-contiguous, aligned, native float64, of
       n x cols doubles, writable if asked): its data directly, without the protocol's format string and
       shape arrays (about 350 instructions an array, five arrays a read pass's chunk). obj NULL: the
       release does nothing; the caller's argument holds the array for the call. */
    if (PyArray_CheckExact(obj)) {
        PyArrayObject *arr = (PyArrayObject *)obj;
        if (PyArray_TYPE(arr) == NPY_DOUBLE && PyArray_ISNOTSWAPPED(arr) && PyArray_ISCARRAY_RO(arr)
            && (!writable || PyArray_ISWRITEABLE(arr))
            && PyArray_NBYTES(arr) == n * cols * (Py_ssize_t)sizeof(double)) {
            memset(view, 0, sizeof *view);
            view->buf = PyArray_DATA(arr);
            view->len = PyArray_NBYTES(arr);
            view->itemsize = sizeof(double);
            view->readonly = !PyArray_ISWRITEABLE(arr);
            return 1;
        }
    }
#endif
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, view, flags) < 0) return 0;
    if (!view->format || strcmp(view->format, "d") != 0 || view->len != n * cols * (Py_ssize_t)sizeof(double)) {
        PyBuffer_Release(view);
        PyErr_Format(PyExc_ValueError, "%s must be a C-contiguous float64 array of %zd x %zd", name, n, cols);
        return 0;
    }
    return 1;
}

static PyObject *py_batch(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Py_buffer pv, sv, gv, av, mv, dv, ov, xv;
    int have_mag, dt_mode; /* 0 None, 1 scalar, 2 array */
    int have_states;
    double dt_scalar = 0.0;
    Py_ssize_t n, i;
    (void)self;
    if (nargs != 7 && nargs != 8) {
        PyErr_SetString(PyExc_TypeError, "batch(params, state, gyr, acc, mag, dt, out[, states])");
        return NULL;
    }
    if (!get_params(args[0], &pv)) return NULL;
    if (!get_state(args[1], &sv)) { PyBuffer_Release(&pv); return NULL; }
    if (PyObject_GetBuffer(args[6], &ov, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | PyBUF_WRITABLE) < 0) goto fail2;
    n = ov.len / (4 * (Py_ssize_t)sizeof(double));
    if (!ov.format || strcmp(ov.format, "d") != 0 || ov.len != n * 4 * (Py_ssize_t)sizeof(double)) {
        PyErr_SetString(PyExc_ValueError, "out must be a C-contiguous float64 array of N x 4");
        PyBuffer_Release(&ov);
        goto fail2;
    }
    if (!get_rows(args[2], &gv, n, 3, 0, "gyr")) goto fail3;
    if (!get_rows(args[3], &av, n, 3, 0, "acc")) goto fail4;
    have_mag = args[4] != Py_None;
    if (have_mag && !get_rows(args[4], &mv, n, 3, 0, "mag")) goto fail5;
    dt_mode = 0;
    if (args[5] != Py_None) {
        if (PyFloat_Check(args[5]) || PyLong_Check(args[5])) {
            dt_scalar = PyFloat_AsDouble(args[5]);
            if (dt_scalar == -1.0 && PyErr_Occurred()) goto fail6;
            dt_mode = 1;
        } else {
            if (!get_rows(args[5], &dv, n, 1, 0, "dt")) goto fail6;
            dt_mode = 2;
        }
    }
    have_states = nargs == 8 && args[7] != Py_None;
    if (have_states && !get_rows(args[7], &xv, n, N_STATE, 1, "states")) goto fail7;
    {
        const double *P = (const double *)pv.buf, *G = (const double *)gv.buf, *A = (const double *)av.buf;
        const double *M = have_mag ? (const double *)mv.buf : NULL, *D = dt_mode == 2 ? (const double *)dv.buf : NULL;
        double *S = (double *)sv.buf, *O = (double *)ov.buf, *X = have_states ? (double *)xv.buf : NULL;
        Py_BEGIN_ALLOW_THREADS
        for (i = 0; i < n; i++) {
            const double *g = G + 3 * i, *a = A + 3 * i, *m = NULL;
            int have_dt = dt_mode != 0, dflag, mag_missing = 1, gok, gsat, aok, asat;
            double d = dt_mode == 1 ? dt_scalar : 0.0, dtv;
            if (M) {
                m = M + 3 * i;
                if (isnan(m[0]) || isnan(m[1]) || isnan(m[2])) m = NULL;
                else mag_missing = 0;
            }
            if (D) {
                d = D[i];
                if (isnan(d)) have_dt = 0;
            }
            dtv = resolve_dt(P, have_dt, d, &dflag);
            gok = aok = 1;
            gsat = kept_state(P, g, P[P_GYR_RANGE], 1, &gok);
            asat = kept_state(P, a, P[P_ACC_RANGE], 0, &aok);
            ahf_step(P, S, gok ? g : NULL, aok ? a : NULL,
                     (m && check_vec(m, P[P_MAG_RANGE], 0)) ? m : NULL, dtv, mag_missing, gsat, asat);
            if (dflag) S[S_FLAGS] = (double)((int)S[S_FLAGS] | DT_REPLACED);
            O[4 * i] = S[S_Q]; O[4 * i + 1] = S[S_Q + 1]; O[4 * i + 2] = S[S_Q + 2]; O[4 * i + 3] = S[S_Q + 3];
            if (X) memcpy(X + N_STATE * i, S, N_STATE * sizeof(double));
        }
        Py_END_ALLOW_THREADS
    }
    if (have_states) PyBuffer_Release(&xv);
    if (dt_mode == 2) PyBuffer_Release(&dv);
    if (have_mag) PyBuffer_Release(&mv);
    PyBuffer_Release(&av);
    PyBuffer_Release(&gv);
    PyBuffer_Release(&ov);
    PyBuffer_Release(&sv);
    PyBuffer_Release(&pv);
    Py_RETURN_NONE;
fail7:
    if (dt_mode == 2) PyBuffer_Release(&dv);
fail6:
    if (have_mag) PyBuffer_Release(&mv);
fail5:
    PyBuffer_Release(&av);
fail4:
    PyBuffer_Release(&gv);
fail3:
    PyBuffer_Release(&ov);
fail2:
    PyBuffer_Release(&sv);
    PyBuffer_Release(&pv);
    return NULL;
}

static PyMethodDef methods[] = {
    {"step", (PyCFunction)(void (*)(void))py_step, METH_FASTCALL,
     "step(params, state, gyr, acc, mag, dt): advance the AHF state one sample in place."},
    {"batch", (PyCFunction)(void (*)(void))py_batch, METH_FASTCALL,
     "batch(params, state, gyr, acc, mag, dt, out[, states]): run N samples; quaternions written to out (N, 4), "
     "the state after each sample to states (N, N_STATE) unless it is None."},
    {NULL, NULL, 0, NULL}
};

static struct PyModuleDef moduledef = {
    PyModuleDef_HEAD_INIT, "_ahf_accel",
    "Compiled twin of the AHF step (see hmcs_daemon/fusion/ahf.py, the reference).", -1, methods,
    NULL, NULL, NULL, NULL
};

PyMODINIT_FUNC PyInit__ahf_accel(void)
{
    PyObject *m;
#ifdef HMCS_NUMPY
    import_array();
#endif
    if (PyType_Ready(&StepperType) < 0) return NULL;
    m = PyModule_Create(&moduledef);
    if (!m) return NULL;
    Py_INCREF(&StepperType);
    if (PyModule_AddObject(m, "Stepper", (PyObject *)&StepperType) < 0) {
        Py_DECREF(&StepperType);
        Py_DECREF(m);
        return NULL;
    }
    if (PyModule_AddIntConstant(m, "LAYOUT_VERSION", LAYOUT_VERSION) < 0
        || PyModule_AddIntConstant(m, "N_PARAMS", N_PARAMS) < 0
        || PyModule_AddIntConstant(m, "N_STATE", N_STATE) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
