/*
 * AquaDrone model: a batch of independent twin-hull drones, each with its own
 * sea, sharing one arena of obstacles.
 *
 * References
 *  [F21]  T. I. Fossen, Handbook of Marine Craft Hydrodynamics and Motion
 *         Control, 2nd ed., Wiley, 2021.
 *  [OTR]  T. I. Fossen, PythonVehicleSimulator, vehicles/otter.py (Otter USV,
 *         Maritime Robotics): mass, geometry, added mass, propellers.
 *  [FAL]  O. M. Faltinsen, Sea Loads on Ships and Offshore Structures,
 *         Cambridge University Press, 1990.
 *  [DNV]  DNV-RP-C205, Environmental Conditions and Environmental Loads,
 *         2010, sec. 3.5 (JONSWAP spectrum, directional spreading).
 *  [URS]  F. Ursell, "The effect of a fixed vertical barrier on surface waves
 *         in deep water", Proc. Cambridge Phil. Soc. 43, 1947.
 *
 * Equations of motion, 3 DOF (surge, sway, yaw) in the body frame, written in
 * the velocity relative to an irrotational constant current nu_r = nu - nu_c
 * ([F21], the environmental-loads chapter: models with ocean currents, where the
 * irrotational-current property lets the whole equation be written in nu_r):
 *
 *     M nu_r' + C(nu_r) nu_r + D(nu_r) nu_r = tau_thrust + tau_waves
 *     eta' = R(psi) nu_r + v_c                         ([F21] ch. 2, 3-DOF kinematics)
 *
 * with M = M_RB + M_A, C = C_RB + C_A using the linear-velocity-independent
 * parametrisation of C_RB and the added-mass Coriolis matrix C_A (the 3-DOF
 * maneuvering model of [F21] ch. 6; m2c() in [OTR]), and D(nu) = linear + quadratic damping
 * ([F21] ch. 6, hydrodynamic damping).  Propellers: T = k n|n|, asymmetric forward/reverse
 * coefficients, first-order speed lag n' = (n_c - n)/T_n [OTR].
 */
#include "aq_model.h"

#include <math.h>
#include <stdio.h>
#include <string.h>

#define AQ_PI 3.14159265358979323846
#define AQ_G 9.81            /* gravity (m/s^2) */
#define AQ_RHO 1025.0        /* sea water density (kg/m^3) */
#define WGS84_A 6378137.0    /* WGS-84 semi-major axis (m) */
#define WGS84_E2 6.69437999014e-3 /* WGS-84 first eccentricity squared */

/* --------------------------------------------------------------- small helpers */

/* ssa: smallest signed angle, maps an angle to (-pi, pi] (as gnc.ssa in [OTR]'s library). */
static double ssa(double a) {
    a = fmod(a + AQ_PI, 2.0 * AQ_PI);
    if (a <= 0.0) a += 2.0 * AQ_PI;
    return a - AQ_PI;
}

static double clampd(double v, double lo, double hi) { return v < lo ? lo : (v > hi ? hi : v); }

/* Minimum of two numbers (NaN-free inputs); inlined, unlike libm's fmin. */
static inline double minf(double a, double b) { return b < a ? b : a; }

/* xoshiro256** (Blackman & Vigna) seeded through splitmix64. */
static uint64_t rotl(uint64_t x, int k) { return (x << k) | (x >> (64 - k)); }

static uint64_t splitmix64(uint64_t *s) {
    uint64_t z = (*s += 0x9E3779B97F4A7C15ULL);
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ULL;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBULL;
    return z ^ (z >> 31);
}

static void rng_seed(AqRng *r, uint64_t seed) {
    uint64_t s = seed;
    for (int i = 0; i < 4; ++i) r->s[i] = splitmix64(&s);
    r->has_spare = 0;
    r->spare = 0.0;
}

static uint64_t rng_next(AqRng *r) {
    uint64_t *s = r->s;
    const uint64_t result = rotl(s[1] * 5, 7) * 9;
    const uint64_t t = s[1] << 17;
    s[2] ^= s[0];
    s[3] ^= s[1];
    s[1] ^= s[2];
    s[0] ^= s[3];
    s[2] ^= t;
    s[3] = rotl(s[3], 45);
    return result;
}

/* Uniform in [0, 1). */
static double rng_uniform(AqRng *r) { return (double)(rng_next(r) >> 11) * 0x1.0p-53; }

/* Standard normal deviate (Box-Muller, both values used). */
static double rng_normal(AqRng *r) {
    if (r->has_spare) {
        r->has_spare = 0;
        return r->spare;
    }
    double u1 = rng_uniform(r), u2 = rng_uniform(r);
    if (u1 < 1e-300) u1 = 1e-300;
    double rad = sqrt(-2.0 * log(u1));
    r->spare = rad * sin(2.0 * AQ_PI * u2);
    r->has_spare = 1;
    return rad * cos(2.0 * AQ_PI * u2);
}

/* ------------------------------------------------------------------ parameters */

#define RP(m, idx) ((m)->real[(idx)])
#define BR(m, k, f) ((m)->real[AQ_BOAT_REAL_BASE + (k) * AQ_BOAT_REAL_STRIDE + (f)])
#define BI(m, k, f) ((m)->integer[AQ_BOAT_INT_BASE + (k) * AQ_BOAT_INT_STRIDE + (f)])

void aq_set_defaults(AqModel *m) {
    memset(m, 0, sizeof(*m));
    for (size_t i = 0; i < AQ_N_GLOBAL_REAL; ++i) m->real[i] = aq_global_real_start[i];
    for (size_t i = 0; i < AQ_N_GLOBAL_INT; ++i) m->integer[i] = aq_global_int_start[i];
    for (int k = 0; k < AQ_N_BOATS; ++k) {
        for (size_t f = 0; f < AQ_BOAT_REAL_STRIDE; ++f) BR(m, k, f) = aq_boat_real_start[f];
        for (size_t f = 0; f < AQ_BOAT_INT_STRIDE; ++f) BI(m, k, f) = aq_boat_int_start[f];
        BI(m, k, BI_RESET_SEED) = k; /* distinct seas by default */
    }
}

static int fail(AqMessage *msg, const char *fmt, const char *name, double value, const char *fix) {
    char head[256];
    snprintf(head, sizeof head, fmt, name, value);
    snprintf(msg->text, sizeof msg->text, "%s; %s", head, fix);
    return -1;
}

int aq_check_real_input(const AqModel *m, size_t index, double value, AqMessage *msg) {
    (void)m;
    if (index < AQ_BOAT_REAL_BASE) return 0;
    const size_t f = (index - AQ_BOAT_REAL_BASE) % AQ_BOAT_REAL_STRIDE;
    const int finite = isfinite(value);
    const int is_power = f == B_LEFT_POWER || f == B_RIGHT_POWER;
    if (finite && !(is_power && (value < -1.0 || value > 1.0))) return 0;
    char name[96];
    snprintf(name, sizeof name, "boat[%zu].%s", (index - AQ_BOAT_REAL_BASE) / AQ_BOAT_REAL_STRIDE,
             aq_boat_real_names[f]);
    if (!finite)
        return fail(msg, "%s = %g is not a finite number", name, value,
                    "set a finite value (check the controller or sensor producing it)");
    return fail(msg, "%s = %g is outside [-1, 1]", name, value,
                "clip motor commands to [-1, 1] before setting them");
}

/* Derives the hull constants of the Otter USV [OTR] with the given payload. */
static void derive_hull(AqHull *h, double payload) {
    const double m_hull = 55.0, L = 2.0, B = 1.08;
    const double xg_hull = 0.2, xg_payload = 0.05;        /* [OTR] rg, rp */
    const double R66 = 0.25 * L;                          /* yaw radius of gyration [OTR] */
    const double B_pont = 0.25, Cb_pont = 0.4;            /* pontoon beam, block coefficient [OTR] */
    const double U_max = 3.0;                             /* design top speed (m/s) */
    const double T_yaw = 1.0, T_sway = 5.0;               /* time constants (s) */

    h->L = L;
    h->B = B;
    h->m = m_hull + payload;
    h->xg = (m_hull * xg_hull + payload * xg_payload) / h->m;
    h->Iz = m_hull * (R66 * R66 + xg_hull * xg_hull) + payload * xg_payload * xg_payload;
    h->draft = h->m / (AQ_RHO * 2.0 * Cb_pont * L * B_pont); /* displacement of two pontoons */
    h->bound_radius = 0.5 * sqrt(L * L + B * B);

    /* Added mass as in [OTR]: fractions of the hull's rigid-body mass and inertia. */
    h->Xudot = -0.1 * m_hull;
    h->Yvdot = -1.5 * m_hull;
    h->Nrdot = -1.7 * h->Iz;

    /* Propellers [OTR]: bollard thrust 24.4 kgf forward, 13.6 kgf reverse (both props). */
    h->k_pos = 0.02216 / 2.0;
    h->k_neg = 0.01289 / 2.0;
    h->n_max = sqrt(0.5 * 24.4 * AQ_G / h->k_pos);
    h->n_min = -sqrt(0.5 * 13.6 * AQ_G / h->k_neg);
    h->T_n = 0.1;
    h->y_prop = 0.395;

    /* Surge: full thrust balances linear + quadratic damping at U_max (30 % / 70 %). */
    const double F_max = 2.0 * h->k_pos * h->n_max * h->n_max;
    h->Xu = -0.3 * F_max / U_max;
    h->Xuu = -0.7 * F_max / (U_max * U_max);
    /* Sway: Hoerner cross-flow drag, Cd = 1.1 on both pontoons' lateral area ([F21] ch. 6; crossFlowDrag in [OTR]). */
    h->Yvv = -0.5 * AQ_RHO * 1.1 * (2.0 * L * h->draft);
    h->Yv = -(h->m - h->Yvdot) / T_sway;
    /* Yaw: time constant T_yaw and the quadratic term of [OTR] (10 x linear). */
    h->Nr = -(h->Iz - h->Nrdot) / T_yaw;
    h->Nrr = 10.0 * h->Nr;

    /* M = M_RB + M_A (3 DOF: surge, sway, yaw), inverted once. */
    const double M00 = h->m - h->Xudot;
    const double M11 = h->m - h->Yvdot, M12 = h->m * h->xg;
    const double M21 = h->m * h->xg, M22 = h->Iz - h->Nrdot;
    const double det = M11 * M22 - M12 * M21;
    memset(h->Minv, 0, sizeof h->Minv);
    h->Minv[0][0] = 1.0 / M00;
    h->Minv[1][1] = M22 / det;
    h->Minv[1][2] = -M12 / det;
    h->Minv[2][1] = -M21 / det;
    h->Minv[2][2] = M11 / det;
}

int aq_initialize(AqModel *m, AqMessage *msg) {
    /* Generic checks from the variable table: finite values and declared bounds. */
    for (size_t i = 0; i < AQ_N_GLOBAL_REAL; ++i) {
        double v = m->real[i];
        if (!isfinite(v))
            return fail(msg, "parameter %s = %g is not a finite number", aq_global_real_names[i], v,
                        "give it a finite value");
        if (!isnan(aq_global_real_min[i]) && v < aq_global_real_min[i]) {
            char fix[128];
            snprintf(fix, sizeof fix, "use a value >= %g", aq_global_real_min[i]);
            return fail(msg, "parameter %s = %g is below its minimum", aq_global_real_names[i], v, fix);
        }
        if (!isnan(aq_global_real_max[i]) && v > aq_global_real_max[i]) {
            char fix[128];
            snprintf(fix, sizeof fix, "use a value <= %g", aq_global_real_max[i]);
            return fail(msg, "parameter %s = %g is above its maximum", aq_global_real_names[i], v, fix);
        }
    }
    for (size_t i = 0; i < AQ_N_GLOBAL_INT; ++i) {
        double v = m->integer[i];
        if (v < aq_global_int_min[i] || v > aq_global_int_max[i]) {
            char fix[128];
            snprintf(fix, sizeof fix, "use a value in [%d, %d]", (int)aq_global_int_min[i],
                     (int)aq_global_int_max[i]);
            return fail(msg, "parameter %s = %g is out of range", aq_global_int_names[i], v, fix);
        }
    }
    const double nmin = RP(m, R_ARENA_NMIN), nmax = RP(m, R_ARENA_NMAX);
    const double emin = RP(m, R_ARENA_EMIN), emax = RP(m, R_ARENA_EMAX);
    if (!(nmax - nmin >= 5.0))
        return fail(msg, "parameter %s = %g leaves an arena less than 5 m long", "arena.northMax", nmax,
                    "make arena.northMax at least arena.northMin + 5");
    if (!(emax - emin >= 5.0))
        return fail(msg, "parameter %s = %g leaves an arena less than 5 m wide", "arena.eastMax", emax,
                    "make arena.eastMax at least arena.eastMin + 5");
    if (!(RP(m, R_LIDAR_MAX_RANGE) > 0.0))
        return fail(msg, "parameter %s = %g must be positive", "lidar.maxRange",
                    RP(m, R_LIDAR_MAX_RANGE), "give the sensor's range in metres, e.g. 10");
    if (!(RP(m, R_GPS_RATE) > 0.0))
        return fail(msg, "parameter %s = %g must be positive", "gps.rate", RP(m, R_GPS_RATE),
                    "give the fix rate in Hz, e.g. 5");
    if (!(RP(m, R_SOLVER_STEP) > 0.0 && RP(m, R_SOLVER_STEP) <= 1.0))
        return fail(msg, "parameter %s = %g must lie in (0, 1]", "solver.step", RP(m, R_SOLVER_STEP),
                    "use an internal step of a few hundredths of a second, e.g. 0.05");
    const double hs = RP(m, R_WAVES_HS);
    if (hs > 0.0 && !(RP(m, R_WAVES_TP) > 0.5))
        return fail(msg, "parameter %s = %g is too short for a sea", "waves.Tp", RP(m, R_WAVES_TP),
                    "use a peak period above 0.5 s");
    if (hs < RP(m, R_WAVES_HS_MIN) || hs > RP(m, R_WAVES_HS_MAX)) {
        char fix[160];
        snprintf(fix, sizeof fix, "keep waves.HsMin <= waves.Hs <= waves.HsMax (now %g .. %g)",
                 RP(m, R_WAVES_HS_MIN), RP(m, R_WAVES_HS_MAX));
        return fail(msg, "parameter %s = %g lies outside its drift bounds", "waves.Hs", hs, fix);
    }
    char name[64];
    for (int i = 0; i < m->integer[I_N_CIRCLES]; ++i) {
        const double *c = &m->real[R_CIRCLE_BASE + 3 * i];
        if (!(c[2] > 0.0)) {
            snprintf(name, sizeof name, "circle[%d].radius", i);
            return fail(msg, "parameter %s = %g must be positive", name, c[2], "give a radius in metres");
        }
        if (c[0] < nmin || c[0] > nmax || c[1] < emin || c[1] > emax) {
            snprintf(name, sizeof name, "circle[%d].north", i);
            return fail(msg, "obstacle %s = %g puts its centre outside the arena", name, c[0],
                        "move the obstacle inside arena.northMin..northMax, eastMin..eastMax");
        }
    }
    for (int i = 0; i < m->integer[I_N_BOXES]; ++i) {
        const double *b = &m->real[R_BOX_BASE + 5 * i];
        if (!(b[2] > 0.0 && b[3] > 0.0)) {
            snprintf(name, sizeof name, "box[%d].halfLength", i);
            return fail(msg, "parameter %s = %g: box half extents must be positive", name,
                        b[2] > 0.0 ? b[3] : b[2], "give positive halfLength and halfWidth");
        }
        if (b[0] < nmin || b[0] > nmax || b[1] < emin || b[1] > emax) {
            snprintf(name, sizeof name, "box[%d].north", i);
            return fail(msg, "obstacle %s = %g puts its centre outside the arena", name, b[0],
                        "move the obstacle inside arena.northMin..northMax, eastMin..eastMax");
        }
        AqBox *q = &m->boxes[i];
        q->n = b[0];
        q->e = b[1];
        q->hl = b[2];
        q->hw = b[3];
        q->cphi = cos(b[4]);
        q->sphi = sin(b[4]);
        q->radius = sqrt(b[2] * b[2] + b[3] * b[3]);
    }
    for (int k = 0; k < AQ_N_BOATS; ++k) {
        for (size_t f = 0; f < AQ_BOAT_N_INPUT_REAL; ++f) {
            if (aq_check_real_input(m, AQ_BOAT_REAL_BASE + k * AQ_BOAT_REAL_STRIDE + f, BR(m, k, f), msg))
                return -1;
        }
    }
    derive_hull(&m->hull, RP(m, R_HULL_PAYLOAD));
    m->ref_n = 0.5 * (nmin + nmax);
    m->ref_e = 0.5 * (emin + emax);
    for (int i = 0; i < AQ_N_RAYS; ++i) {
        /* Ray i at +90 deg - i*180/14 deg, positive to port; NED yaw is positive to starboard. */
        double a = -(AQ_PI / 2.0 - i * AQ_PI / (AQ_N_RAYS - 1));
        m->ray_cos[i] = cos(a);
        m->ray_sin[i] = sin(a);
    }
    return 0;
}

/* ----------------------------------------------------------------------- waves */

/* Modified Bessel functions I1, K1 (Abramowitz & Stegun 9.8.3, 9.8.4, 9.8.7, 9.8.8; |error| < 1e-7). */
static double bessel_i1(double x) {
    if (x < 3.75) {
        const double t = (x / 3.75) * (x / 3.75);
        return x * (0.5 + t * (0.87890594 + t * (0.51498869 + t * (0.15084934 + t * (0.02658733 +
                   t * (0.00301532 + t * 0.00032411))))));
    }
    const double t = 3.75 / x;
    return exp(x) / sqrt(x) * (0.39894228 + t * (-0.03988024 + t * (-0.00362018 + t * (0.00163801 +
           t * (-0.01031555 + t * (0.02282967 + t * (-0.02895312 + t * (0.01787654 - t * 0.00420059))))))));
}

static double bessel_k1(double x) {
    if (x <= 2.0) {
        const double t = (x / 2.0) * (x / 2.0);
        return (x * log(x / 2.0) * bessel_i1(x) + 1.0 + t * (0.15443144 + t * (-0.67278579 +
                t * (-0.18156897 + t * (-0.01919402 + t * (-0.00110404 - t * 0.00004686)))))) / x;
    }
    const double t = 2.0 / x;
    return exp(-x) / sqrt(x) * (1.25331414 + t * (0.23498619 + t * (-0.03655620 + t * (0.01504268 +
           t * (-0.00780353 + t * (0.00325614 - t * 0.00068245))))));
}

/* Reflection coefficient of a fixed vertical barrier of draft d in deep water [URS]:
 * R = pi I1(kd) / sqrt(pi^2 I1(kd)^2 + K1(kd)^2). */
static double barrier_reflection(double kd) {
    if (kd > 12.0) return 1.0;
    const double i1 = bessel_i1(kd), k1 = bessel_k1(kd);
    return AQ_PI * i1 / sqrt(AQ_PI * AQ_PI * i1 * i1 + k1 * k1);
}

/* JONSWAP spectral density S(omega) in m^2 s for unit Hs ([DNV] sec. 3.5, with Goda's normalising factor 1 - 0.287 ln gamma). */
static double jonswap(double w, double wp, double gamma) {
    const double sigma = w <= wp ? 0.07 : 0.09;
    const double r = exp(-(w - wp) * (w - wp) / (2.0 * sigma * sigma * wp * wp));
    const double pm = 5.0 / 16.0 * pow(wp, 4) * pow(w, -5) * exp(-1.25 * pow(wp / w, 4));
    return (1.0 - 0.287 * log(gamma)) * pm * pow(gamma, r);
}

/* Draws a boat's sea: frequencies, directions, phases (single direction per frequency). */
static void sea_init(const AqModel *m, AqBoat *b) {
    AqSea *s = &b->sea;
    AqRng *r = &b->rng_sea;
    const AqHull *h = &m->hull;
    s->n = m->integer[I_WAVES_NCOMP];
    const double tp = RP(m, R_WAVES_TP) > 0.5 ? RP(m, R_WAVES_TP) : 1.0;
    const double wp = 2.0 * AQ_PI / tp, gamma = RP(m, R_WAVES_GAMMA), spread = RP(m, R_WAVES_SPREAD);
    const double w_lo = 0.6 * wp, w_hi = 3.0 * wp, dw = (w_hi - w_lo) / s->n;
    double m0 = 0.0;
    for (int i = 0; i < s->n; ++i) {
        const double w = w_lo + (i + 0.5 + 0.8 * (rng_uniform(r) - 0.5)) * dw;
        s->omega[i] = w;
        s->amp[i] = sqrt(2.0 * jonswap(w, wp, gamma) * dw);
        m0 += 0.5 * s->amp[i] * s->amp[i];
        s->k[i] = w * w / AQ_G;
        s->eps[i] = 2.0 * AQ_PI * rng_uniform(r);
        const double x = 0.5 * s->k[i] * h->L;
        s->att[i] = sin(x) / x;
        /* Mean drift 1/2 rho g R^2 a^2 per metre of hull facing the waves ([FAL] ch. 5),
         * R from Ursell's barrier of the hull's draft [URS]. */
        const double refl = barrier_reflection(s->k[i] * h->draft);
        s->drift[i] = 0.5 * AQ_RHO * AQ_G * refl * refl;
        /* Direction from D(theta) ~ cos^(2s)(theta/2) by rejection ([DNV] sec. 3.5, directional spreading). */
        double th;
        for (;;) {
            th = AQ_PI * (2.0 * rng_uniform(r) - 1.0);
            if (rng_uniform(r) <= pow(cos(0.5 * th), 2.0 * spread)) break;
        }
        s->dcos[i] = cos(th);
        s->dsin[i] = sin(th);
    }
    /* Normalise so that the discrete sea has variance m0 = Hs^2/16 exactly. */
    const double scale = sqrt((1.0 / 16.0) / m0);
    for (int i = 0; i < s->n; ++i) s->amp[i] *= scale;
}

/* Refreshes amplitudes and directions from the boat's current sea state. */
static void sea_refresh(const AqModel *m, AqBoat *b) {
    AqSea *s = &b->sea;
    const double dir = RP(m, R_WAVES_DIR) + b->dir_dev;
    const double cm = cos(dir), sm = sin(dir);
    for (int i = 0; i < s->n; ++i) {
        s->a[i] = b->hs * s->amp[i];
        s->cx[i] = s->dcos[i] * cm - s->dsin[i] * sm;
        s->cy[i] = s->dsin[i] * cm + s->dcos[i] * sm;
    }
}

/* Advances the sea-state drift (bounded Ornstein-Uhlenbeck on Hs and direction) by dt. */
static void sea_drift(const AqModel *m, AqBoat *b, double dt) {
    const double tau = RP(m, R_WAVES_DRIFT_TIME);
    if (!(tau > 0.0)) return;
    const double hs_lo = RP(m, R_WAVES_HS_MIN), hs_hi = RP(m, R_WAVES_HS_MAX);
    const double dmax = RP(m, R_WAVES_DIR_DRIFT);
    const double a = dt / tau, q = sqrt(2.0 * a);
    if (hs_hi > hs_lo) {
        const double sd = 0.25 * (hs_hi - hs_lo);
        b->hs += (RP(m, R_WAVES_HS) - b->hs) * a + sd * q * rng_normal(&b->rng_sea);
        b->hs = clampd(b->hs, hs_lo, hs_hi);
    }
    if (dmax > 0.0) {
        b->dir_dev += -b->dir_dev * a + 0.5 * dmax * q * rng_normal(&b->rng_sea);
        b->dir_dev = clampd(b->dir_dev, -dmax, dmax);
    }
    sea_refresh(m, b);
}

/*
 * Wave load on the hull at boat time t and pose (n, e, psi).
 *  First order: long-wave (Froude-Krylov + added-mass) inertia force of the
 *  orbital acceleration, (m + A) a_fluid, averaged over the hull length
 *  ([FAL] ch. 2-3, the long-wavelength approximation); the yaw moment comes from
 *  its gradient along the hull.
 *  Second order: mean drift force 1/2 rho g R^2 a^2 per metre of hull width
 *  facing the waves, along the propagation direction, and a moment turning
 *  the hull towards beam seas ([FAL] ch. 5).
 */
static void wave_load(const AqModel *m, AqBoat *b, double t, double n, double e, double cp, double sp) {
    const AqSea *s = &b->sea;
    const AqHull *h = &m->hull;
    const double dn = n - m->ref_n, de = e - m->ref_e;
    double an = 0.0, ae = 0.0, grad = 0.0, fdn = 0.0, fde = 0.0, nd = 0.0, eta = 0.0;
    for (int i = 0; i < s->n; ++i) {
        const double cx = s->cx[i], cy = s->cy[i], a = s->a[i];
        const double ph = s->omega[i] * t - s->k[i] * (cx * dn + cy * de) + s->eps[i];
        const double sn = sin(ph), cs = cos(ph);
        const double aw2 = a * s->omega[i] * s->omega[i] * s->att[i];
        an -= aw2 * sn * cx;
        ae -= aw2 * sn * cy;
        const double cb = cx * cp + cy * sp, sb = -cx * sp + cy * cp; /* cos, sin of wave-to-bow angle */
        grad += aw2 * s->k[i] * cs * cb * sb;
        eta += a * cs;
        const double f = s->drift[i] * a * a;
        const double width = h->L * fabs(sb) + h->B * fabs(cb);
        fdn += f * width * cx;
        fde += f * width * cy;
        nd -= f * h->L * h->L * 0.125 * 2.0 * sb * cb;
    }
    const double m1 = h->m - h->Xudot, m2 = h->m - h->Yvdot;
    b->tau_wave[0] = m1 * (an * cp + ae * sp) + (fdn * cp + fde * sp);
    b->tau_wave[1] = m2 * (-an * sp + ae * cp) + (-fdn * sp + fde * cp);
    b->tau_wave[2] = m2 * h->L * h->L / 12.0 * grad + nd;
    b->eta_wave = eta;
}

/* --------------------------------------------------------------------- dynamics */

static double thrust(const AqHull *h, double n) {
    return n > 0.0 ? h->k_pos * n * n : -h->k_neg * n * n;
}

/* State derivative xdot = f(x) for commanded propeller speeds nc and held wave load. */
static void derivative(const AqHull *h, const double *x, const double *nc, const double *tau_w,
                       double vcn, double vce, double *xd) {
    const double psi = x[X_PSI], u = x[X_U], v = x[X_V], r = x[X_R];
    const double cp = cos(psi), sp = sin(psi);
    const double TL = thrust(h, x[X_NL]), TR = thrust(h, x[X_NR]);
    /* Differential-thrust allocation: port prop at y = -y_prop, starboard at +y_prop. */
    const double tau[3] = {TL + TR, 0.0, h->y_prop * (TL - TR)};
    /* C_RB(nu) nu and C_A(nu_r) nu_r ([F21] ch. 6 in 3 DOF, with Y_rdot = 0).  The Munk
     * moment (X_udot - Y_vdot) u v of C_A is left out, a choice of this model: [OTR] keeps it
     * (since 2024; earlier versions cancelled it), which makes the hull directionally unstable
     * without nonlinear damping terms that the data do not give (docs/sim_fmu.md). */
    const double crb[3] = {-h->m * r * v - h->m * h->xg * r * r, h->m * r * u, h->m * h->xg * r * u};
    const double ca[3] = {h->Yvdot * v * r, -h->Xudot * u * r, 0.0};
    /* D(nu_r) nu_r, linear plus quadratic. */
    const double d[3] = {-(h->Xu + h->Xuu * fabs(u)) * u, -(h->Yv + h->Yvv * fabs(v)) * v,
                         -(h->Nr + h->Nrr * fabs(r)) * r};
    double rhs[3];
    for (int i = 0; i < 3; ++i) rhs[i] = tau[i] + tau_w[i] - crb[i] - ca[i] - d[i];
    xd[X_N] = u * cp - v * sp + vcn;
    xd[X_E] = u * sp + v * cp + vce;
    xd[X_PSI] = r;
    xd[X_U] = h->Minv[0][0] * rhs[0];
    xd[X_V] = h->Minv[1][1] * rhs[1] + h->Minv[1][2] * rhs[2];
    xd[X_R] = h->Minv[2][1] * rhs[1] + h->Minv[2][2] * rhs[2];
    xd[X_NL] = (nc[0] - x[X_NL]) / h->T_n;
    xd[X_NR] = (nc[1] - x[X_NR]) / h->T_n;
}

static void rk4(const AqHull *h, double *x, const double *nc, const double *tw, double vcn, double vce,
                double dt) {
    double k1[NX], k2[NX], k3[NX], k4[NX], y[NX];
    derivative(h, x, nc, tw, vcn, vce, k1);
    for (int i = 0; i < NX; ++i) y[i] = x[i] + 0.5 * dt * k1[i];
    derivative(h, y, nc, tw, vcn, vce, k2);
    for (int i = 0; i < NX; ++i) y[i] = x[i] + 0.5 * dt * k2[i];
    derivative(h, y, nc, tw, vcn, vce, k3);
    for (int i = 0; i < NX; ++i) y[i] = x[i] + dt * k3[i];
    derivative(h, y, nc, tw, vcn, vce, k4);
    for (int i = 0; i < NX; ++i) x[i] += dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
}

/* -------------------------------------------------------------------- geometry */

/* Distance along a unit ray to a circle (0 inside, INFINITY if missed). */
static double aq_ray_circle(double pn, double pe, double dn, double de, double cn, double ce, double r) {
    const double fn = pn - cn, fe = pe - ce;
    const double c = fn * fn + fe * fe - r * r;
    if (c <= 0.0) return 0.0; /* sensor inside the obstacle */
    const double bq = fn * dn + fe * de;
    const double disc = bq * bq - c;
    if (bq >= 0.0 || disc < 0.0) return INFINITY;
    return -bq - sqrt(disc);
}

/* Distance along a unit ray to a rotated box (0 inside, INFINITY if missed). */
static double aq_ray_box(double pn, double pe, double dn, double de, const AqBox *b) {
    /* Slab test in the box frame (axis along the box's angle). */
    const double rn = pn - b->n, re = pe - b->e;
    const double px = rn * b->cphi + re * b->sphi, py = -rn * b->sphi + re * b->cphi;
    const double dx = dn * b->cphi + de * b->sphi, dy = -dn * b->sphi + de * b->cphi;
    double t0 = 0.0, t1 = INFINITY;
    const double p[2] = {px, py}, d[2] = {dx, dy}, hh[2] = {b->hl, b->hw};
    for (int i = 0; i < 2; ++i) {
        if (fabs(d[i]) < 1e-300) {
            if (p[i] < -hh[i] || p[i] > hh[i]) return INFINITY;
        } else {
            double ta = (-hh[i] - p[i]) / d[i], tb = (hh[i] - p[i]) / d[i];
            if (ta > tb) { const double tmp = ta; ta = tb; tb = tmp; }
            if (ta > t0) t0 = ta;
            if (tb < t1) t1 = tb;
            if (t0 > t1) return INFINITY;
        }
    }
    return t0;
}

/* Distance from the ray origin to the arena boundary along the ray (origin inside). */
static double ray_walls(const AqModel *m, double pn, double pe, double dn, double de) {
    double t = INFINITY;
    if (dn > 0.0) t = minf(t, (RP(m, R_ARENA_NMAX) - pn) / dn);
    if (dn < 0.0) t = minf(t, (RP(m, R_ARENA_NMIN) - pn) / dn);
    if (de > 0.0) t = minf(t, (RP(m, R_ARENA_EMAX) - pe) / de);
    if (de < 0.0) t = minf(t, (RP(m, R_ARENA_EMIN) - pe) / de);
    return t < 0.0 ? 0.0 : t;
}

/* Hull footprint: rectangle L x B centred on the CO, aligned with the heading. */
typedef struct {
    double n, e, c, s, hl, hw, corner_n[4], corner_e[4];
} Rect;

static Rect hull_rect(const AqHull *h, double n, double e, double cp, double sp) {
    Rect r = {n, e, cp, sp, 0.5 * h->L, 0.5 * h->B, {0}, {0}};
    const double sx[4] = {1, 1, -1, -1}, sy[4] = {1, -1, -1, 1};
    for (int i = 0; i < 4; ++i) {
        const double x = sx[i] * r.hl, y = sy[i] * r.hw;
        r.corner_n[i] = n + x * r.c - y * r.s;
        r.corner_e[i] = e + x * r.s + y * r.c;
    }
    return r;
}

/* Distance from a point to the hull rectangle (0 inside). */
static double rect_point_distance(const Rect *r, double pn, double pe) {
    const double dn = pn - r->n, de = pe - r->e;
    const double x = fabs(dn * r->c + de * r->s) - r->hl, y = fabs(-dn * r->s + de * r->c) - r->hw;
    const double ox = x > 0.0 ? x : 0.0, oy = y > 0.0 ? y : 0.0;
    return sqrt(ox * ox + oy * oy);
}

static void box_corners(const AqBox *b, double *cn, double *ce) {
    const double sx[4] = {1, 1, -1, -1}, sy[4] = {1, -1, -1, 1};
    for (int i = 0; i < 4; ++i) {
        const double x = sx[i] * b->hl, y = sy[i] * b->hw;
        cn[i] = b->n + x * b->cphi - y * b->sphi;
        ce[i] = b->e + x * b->sphi + y * b->cphi;
    }
}

/* Separating-axis test between the hull and a box. */
static int rect_box_overlap(const Rect *r, const AqBox *b) {
    const double dn = b->n - r->n, de = b->e - r->e;
    const double axes[4][2] = {{r->c, r->s}, {-r->s, r->c}, {b->cphi, b->sphi}, {-b->sphi, b->cphi}};
    for (int i = 0; i < 4; ++i) {
        const double an = axes[i][0], ae = axes[i][1];
        const double pr = r->hl * fabs(an * r->c + ae * r->s) + r->hw * fabs(-an * r->s + ae * r->c);
        const double pb = b->hl * fabs(an * b->cphi + ae * b->sphi) + b->hw * fabs(-an * b->sphi + ae * b->cphi);
        if (fabs(dn * an + de * ae) > pr + pb) return 0;
    }
    return 1;
}

static double point_segment_distance(double pn, double pe, double an, double ae, double bn, double be) {
    const double vn = bn - an, ve = be - ae, wn = pn - an, we = pe - ae;
    double t = (vn * wn + ve * we) / (vn * vn + ve * ve);
    t = clampd(t, 0.0, 1.0);
    const double qn = wn - t * vn, qe = we - t * ve;
    return sqrt(qn * qn + qe * qe);
}

/* Distance between the hull and a box: 0 if they overlap, else polygon distance. */
static double rect_box_distance(const Rect *r, const AqBox *b) {
    if (rect_box_overlap(r, b)) return 0.0;
    double bn[4], be[4], d = INFINITY;
    box_corners(b, bn, be);
    for (int i = 0; i < 4; ++i) {
        const int j = (i + 1) & 3;
        for (int k = 0; k < 4; ++k) {
            d = minf(d, point_segment_distance(r->corner_n[k], r->corner_e[k], bn[i], be[i], bn[j], be[j]));
            d = minf(d, point_segment_distance(bn[k], be[k], r->corner_n[i], r->corner_e[i],
                                               r->corner_n[j], r->corner_e[j]));
        }
    }
    return d;
}

static double rect_wall_distance(const AqModel *m, const Rect *r) {
    double d = INFINITY;
    for (int i = 0; i < 4; ++i) {
        d = minf(d, r->corner_n[i] - RP(m, R_ARENA_NMIN));
        d = minf(d, RP(m, R_ARENA_NMAX) - r->corner_n[i]);
        d = minf(d, r->corner_e[i] - RP(m, R_ARENA_EMIN));
        d = minf(d, RP(m, R_ARENA_EMAX) - r->corner_e[i]);
    }
    return d > 0.0 ? d : 0.0;
}

/* Whether obstacle i is present in the boat's layout (the masks it took at its reset). */
static int has_circle(const AqBoat *b, int i) { return (int)((b->circle_mask >> i) & 1u); }
static int has_box(const AqBoat *b, int i) { return (int)((b->box_mask >> i) & 1u); }

/* Whether the hull touches or overlaps an obstacle or leaves the arena. */
static int hull_collides(const AqModel *m, const AqBoat *boat, const Rect *r) {
    for (int i = 0; i < 4; ++i) {
        if (r->corner_n[i] <= RP(m, R_ARENA_NMIN) || r->corner_n[i] >= RP(m, R_ARENA_NMAX) ||
            r->corner_e[i] <= RP(m, R_ARENA_EMIN) || r->corner_e[i] >= RP(m, R_ARENA_EMAX))
            return 1;
    }
    const double rb = m->hull.bound_radius;
    for (int i = 0; i < m->integer[I_N_CIRCLES]; ++i) {
        if (!has_circle(boat, i)) continue;
        const double *c = &m->real[R_CIRCLE_BASE + 3 * i];
        const double dn = c[0] - r->n, de = c[1] - r->e, lim = rb + c[2];
        if (dn * dn + de * de >= lim * lim) continue;
        if (rect_point_distance(r, c[0], c[1]) <= c[2]) return 1;
    }
    for (int i = 0; i < m->integer[I_N_BOXES]; ++i) {
        if (!has_box(boat, i)) continue;
        const AqBox *b = &m->boxes[i];
        const double dn = b->n - r->n, de = b->e - r->e, lim = rb + b->radius;
        if (dn * dn + de * de >= lim * lim) continue;
        if (rect_box_overlap(r, b)) return 1;
    }
    return 0;
}

/* Clearance of the hull: distance to the nearest obstacle or wall, 0 on contact. */
static double hull_clearance(const AqModel *m, const AqBoat *boat, const Rect *r) {
    double d = rect_wall_distance(m, r);
    const double rb = m->hull.bound_radius;
    for (int i = 0; i < m->integer[I_N_CIRCLES] && d > 0.0; ++i) {
        if (!has_circle(boat, i)) continue;
        const double *c = &m->real[R_CIRCLE_BASE + 3 * i];
        const double dn = c[0] - r->n, de = c[1] - r->e, lim = d + rb + c[2];
        if (dn * dn + de * de >= lim * lim) continue; /* bounding circles farther than d */
        const double di = rect_point_distance(r, c[0], c[1]) - c[2];
        d = minf(d, di > 0.0 ? di : 0.0);
    }
    for (int i = 0; i < m->integer[I_N_BOXES] && d > 0.0; ++i) {
        if (!has_box(boat, i)) continue;
        const AqBox *b = &m->boxes[i];
        const double dn = b->n - r->n, de = b->e - r->e, lim = d + rb + b->radius;
        if (dn * dn + de * de >= lim * lim) continue;
        d = minf(d, rect_box_distance(r, b));
    }
    return d;
}

/* --------------------------------------------------------------------- sensors */

static void lidar_scan(const AqModel *m, AqBoat *b, double cp, double sp, double *out) {
    const double n = b->x[X_N], e = b->x[X_E];
    const double range = RP(m, R_LIDAR_MAX_RANGE), noise = RP(m, R_LIDAR_NOISE_STD);
    int near_c[AQ_MAX_CIRCLES], near_b[AQ_MAX_BOXES], nc = 0, nb = 0;
    for (int i = 0; i < m->integer[I_N_CIRCLES]; ++i) {
        if (!has_circle(b, i)) continue;
        const double *c = &m->real[R_CIRCLE_BASE + 3 * i];
        const double dn = c[0] - n, de = c[1] - e, lim = range + c[2];
        if (dn * dn + de * de < lim * lim) near_c[nc++] = i;
    }
    for (int i = 0; i < m->integer[I_N_BOXES]; ++i) {
        if (!has_box(b, i)) continue;
        const AqBox *q = &m->boxes[i];
        const double dn = q->n - n, de = q->e - e, lim = range + q->radius;
        if (dn * dn + de * de < lim * lim) near_b[nb++] = i;
    }
    for (int j = 0; j < AQ_N_RAYS; ++j) {
        const double dn = cp * m->ray_cos[j] - sp * m->ray_sin[j];
        const double de = sp * m->ray_cos[j] + cp * m->ray_sin[j];
        double t = minf(range, ray_walls(m, n, e, dn, de));
        for (int i = 0; i < nc; ++i) {
            const double *c = &m->real[R_CIRCLE_BASE + 3 * near_c[i]];
            t = minf(t, aq_ray_circle(n, e, dn, de, c[0], c[1], c[2]));
        }
        for (int i = 0; i < nb; ++i) t = minf(t, aq_ray_box(n, e, dn, de, &m->boxes[near_b[i]]));
        if (noise > 0.0) t = clampd(t + noise * rng_normal(&b->rng_sensor), 0.0, range);
        out[j] = t;
    }
}

/* Writes the boat's outputs at boat time t_loc (lidar, GPS, compass, clearance, ...). */
static void write_outputs(AqModel *m, int k, double t_loc) {
    AqBoat *b = &m->boats[k];
    const AqHull *h = &m->hull;
    const double psi = b->x[X_PSI], cp = cos(psi), sp = sin(psi);
    /* Velocity over ground in the body frame: nu = nu_r + R(psi)^T v_c. */
    const double vcn = b->vc_n, vce = b->vc_e;
    BR(m, k, B_NORTH) = b->x[X_N];
    BR(m, k, B_EAST) = b->x[X_E];
    BR(m, k, B_HEADING) = psi;
    BR(m, k, B_U) = b->x[X_U] + vcn * cp + vce * sp;
    BR(m, k, B_V) = b->x[X_V] - vcn * sp + vce * cp;
    BR(m, k, B_R) = b->x[X_R];
    BR(m, k, B_NL) = b->x[X_NL];
    BR(m, k, B_NR) = b->x[X_NR];
    lidar_scan(m, b, cp, sp, &BR(m, k, B_LIDAR0));
    const Rect hull = hull_rect(h, b->x[X_N], b->x[X_E], cp, sp);
    BR(m, k, B_CLEARANCE) = b->collided ? 0.0 : hull_clearance(m, b, &hull);
    BR(m, k, B_ETA_WAVE) = b->eta_wave;
    BR(m, k, B_HS) = b->hs;
    BR(m, k, B_WAVE_DIR) = ssa(RP(m, R_WAVES_DIR) + b->dir_dev);
    BR(m, k, B_ELAPSED) = t_loc;
    /* GPS: a fix at the first communication point at or after each period. */
    const double rate = RP(m, R_GPS_RATE);
    if (t_loc * rate >= (double)b->gps_k - 1e-9) {
        const double sd = RP(m, R_GPS_NOISE_STD);
        const double en = sd * rng_normal(&b->rng_sensor), ee = sd * rng_normal(&b->rng_sensor);
        /* Flat-earth NED to geodetic ([F21] ch. 2, flat-earth navigation), WGS-84 radii of curvature. */
        const double lat0 = RP(m, R_GPS_LAT0) * AQ_PI / 180.0;
        const double sl = sin(lat0), w = 1.0 - WGS84_E2 * sl * sl;
        const double RN = WGS84_A / sqrt(w), RM = WGS84_A * (1.0 - WGS84_E2) / (w * sqrt(w));
        BR(m, k, B_GPS_LAT) = RP(m, R_GPS_LAT0) + (b->x[X_N] + en) / RM * 180.0 / AQ_PI;
        BR(m, k, B_GPS_LON) = RP(m, R_GPS_LON0) + (b->x[X_E] + ee) / (RN * cos(lat0)) * 180.0 / AQ_PI;
        BR(m, k, B_GPS_TIME) = t_loc;
        b->gps_k = (int64_t)floor(t_loc * rate + 1e-9) + 1;
    }
    double hc = psi + RP(m, R_COMPASS_BIAS) + RP(m, R_COMPASS_NOISE_STD) * rng_normal(&b->rng_sensor);
    hc = fmod(hc, 2.0 * AQ_PI);
    if (hc < 0.0) hc += 2.0 * AQ_PI;
    BR(m, k, B_COMPASS) = hc;
}

/* ------------------------------------------------------------------ stepping */

/* The boat's current for its next episode: current.speed / direction, or with a spread a
 * uniform draw around them from a generator of its own (the sea's and the sensors' sequences
 * stay those of a scenario without the spread). */
static void reset_current(const AqModel *m, AqBoat *b, uint64_t seed) {
    double speed = RP(m, R_CURRENT_SPEED), dir = RP(m, R_CURRENT_DIR);
    const double ds = RP(m, R_CURRENT_SPEED_SPREAD), dd = RP(m, R_CURRENT_DIR_SPREAD);
    if (ds > 0.0 || dd > 0.0) {
        AqRng r;
        rng_seed(&r, seed ^ 0xC0224E47C0224E47ULL);
        speed += ds * (2.0 * rng_uniform(&r) - 1.0);
        if (speed < 0.0) speed = 0.0;
        dir += dd * (2.0 * rng_uniform(&r) - 1.0);
    }
    b->vc_n = speed * cos(dir);
    b->vc_e = speed * sin(dir);
}

static void reset_boat(AqModel *m, int k, double t) {
    AqBoat *b = &m->boats[k];
    const uint64_t seed = ((uint64_t)(uint32_t)m->integer[I_SEED] << 32) | (uint32_t)BI(m, k, BI_RESET_SEED);
    rng_seed(&b->rng_sea, seed ^ 0x5EA5EA5EA5EA5EA5ULL);
    rng_seed(&b->rng_sensor, seed ^ 0x5E45E45E45E45E40ULL);
    memset(b->x, 0, sizeof b->x);
    b->x[X_N] = BR(m, k, B_RESET_N);
    b->x[X_E] = BR(m, k, B_RESET_E);
    b->x[X_PSI] = ssa(BR(m, k, B_RESET_PSI));
    b->t_reset = t;
    b->hs = RP(m, R_WAVES_HS);
    b->dir_dev = 0.0;
    reset_current(m, b, seed);
    b->gps_k = 0;
    b->episode_seen = BI(m, k, BI_EPISODE);
    b->circle_mask = (uint32_t)BI(m, k, BI_CIRCLE_MASK);
    b->box_mask = (uint32_t)BI(m, k, BI_BOX_MASK);
    sea_init(m, b);
    sea_refresh(m, b);
    const double cp = cos(b->x[X_PSI]), sp = sin(b->x[X_PSI]);
    wave_load(m, b, 0.0, b->x[X_N], b->x[X_E], cp, sp);
    const Rect hull = hull_rect(&m->hull, b->x[X_N], b->x[X_E], cp, sp);
    b->collided = hull_collides(m, b, &hull);
    write_outputs(m, k, 0.0);
}

void aq_reset_all(AqModel *m, double t) {
    for (int k = 0; k < AQ_N_BOATS; ++k) reset_boat(m, k, t);
}

static double prop_command(const AqHull *h, double power) {
    return power >= 0.0 ? power * h->n_max : -power * h->n_min;
}

int aq_do_step(AqModel *m, double t, double h_comm, AqMessage *msg) {
    (void)msg;
    const AqHull *h = &m->hull;
    const int n_sub = (int)ceil(h_comm / RP(m, R_SOLVER_STEP) - 1e-9);
    const double dt = h_comm / (n_sub > 0 ? n_sub : 1);
    for (int k = 0; k < AQ_N_BOATS; ++k) {
        AqBoat *b = &m->boats[k];
        const double vcn = b->vc_n, vce = b->vc_e;
        if (BI(m, k, BI_EPISODE) != b->episode_seen) {
            reset_boat(m, k, t + h_comm);
            continue;
        }
        const double t0 = t - b->t_reset; /* boat time at the start of this step */
        if (!b->collided) {
            const double nc[2] = {prop_command(h, BR(m, k, B_LEFT_POWER)),
                                  prop_command(h, BR(m, k, B_RIGHT_POWER))};
            for (int j = 0; j < n_sub; ++j) {
                rk4(h, b->x, nc, b->tau_wave, vcn, vce, dt);
                const double cp = cos(b->x[X_PSI]), sp = sin(b->x[X_PSI]);
                const Rect hull = hull_rect(h, b->x[X_N], b->x[X_E], cp, sp);
                if (hull_collides(m, b, &hull)) {
                    b->collided = 1;
                    for (int i = X_U; i < NX; ++i) b->x[i] = 0.0;
                    break;
                }
                if (j == n_sub - 1) sea_drift(m, b, h_comm);
                wave_load(m, b, t0 + (j + 1) * dt, b->x[X_N], b->x[X_E], cp, sp);
            }
            b->x[X_PSI] = ssa(b->x[X_PSI]);
        }
        write_outputs(m, k, t0 + h_comm);
    }
    return 0;
}
