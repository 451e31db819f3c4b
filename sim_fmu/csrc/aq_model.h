/*
 * AquaDrone: batched 3-DOF surface-vessel model with waves, current, obstacles
 * and sensors.  Plain C99; no FMI types here (see aq_fmi2.c for the interface).
 *
 * The model keeps all of its data in one flat struct without pointers, so an
 * FMU state is a plain copy of it.
 */
#ifndef AQ_MODEL_H
#define AQ_MODEL_H

#include <stddef.h>
#include <stdint.h>

#include "aq_layout.h"

/* Index of each entry of a boat's state vector x = [eta; nu_r; n]. */
enum { X_N = 0, X_E, X_PSI, X_U, X_V, X_R, X_NL, X_NR, NX };

/* Hull, hydrodynamic and propulsion constants, derived from the parameters. */
typedef struct {
    double m, xg, Iz;             /* mass (kg), CG ahead of CO (m), yaw inertia about CO (kg m^2) */
    double Xudot, Yvdot, Nrdot;   /* added mass (kg, kg m^2), Fossen's sign convention (< 0) */
    double Minv[3][3];            /* inverse of M = M_RB + M_A */
    double Xu, Xuu, Yv, Yvv, Nr, Nrr; /* linear and quadratic damping (< 0) */
    double k_pos, k_neg;          /* propeller thrust coefficients, T = k n|n| (N s^2) */
    double n_max, n_min;          /* propeller speed limits (rad/s), n_min < 0 */
    double T_n;                   /* propeller time constant (s) */
    double y_prop;                /* lateral arm of each propeller (m) */
    double L, B, draft;           /* hull length, beam and draft (m) */
    double bound_radius;          /* radius of the hull's bounding circle (m) */
} AqHull;

/* One boat's realisation of the spectral sea (Hs = 1 amplitudes; scaled at run time). */
typedef struct {
    int n;                              /* number of components */
    double amp[AQ_MAX_WAVE_COMPONENTS]; /* amplitude for Hs = 1 m (m) */
    double omega[AQ_MAX_WAVE_COMPONENTS];
    double k[AQ_MAX_WAVE_COMPONENTS];   /* deep-water wave number omega^2/g (rad/m) */
    double eps[AQ_MAX_WAVE_COMPONENTS]; /* random phase (rad) */
    double att[AQ_MAX_WAVE_COMPONENTS]; /* hull-length averaging factor sinc(kL/2) */
    double drift[AQ_MAX_WAVE_COMPONENTS]; /* mean drift coefficient 1/2 rho g R^2 (N/m^3) */
    double dcos[AQ_MAX_WAVE_COMPONENTS]; /* direction relative to the mean: cos, sin */
    double dsin[AQ_MAX_WAVE_COMPONENTS];
    /* run-time values refreshed once per communication step */
    double a[AQ_MAX_WAVE_COMPONENTS];   /* amplitude at the current Hs (m) */
    double cx[AQ_MAX_WAVE_COMPONENTS];  /* propagation direction, North component */
    double cy[AQ_MAX_WAVE_COMPONENTS];  /* propagation direction, East component */
} AqSea;

typedef struct {
    uint64_t s[4];
    double spare;   /* cached second Box-Muller deviate */
    int has_spare;
} AqRng;

typedef struct {
    double x[NX];
    double tau_wave[3];    /* wave load held over the next internal step (N, N, N m) */
    double eta_wave;       /* surface elevation at the boat (m) */
    double t_reset;        /* communication time of the last reset (s) */
    double hs, dir_dev;    /* drifting significant height (m), direction deviation (rad) */
    double vc_n, vc_e;     /* this boat's current, drawn at its reset (m/s, North and East) */
    int64_t gps_k;         /* index of the next GPS fix */
    int collided;
    int32_t episode_seen;
    uint32_t circle_mask, box_mask; /* obstacles present for this boat, bit i = obstacle i */
    AqRng rng_sea, rng_sensor;
    AqSea sea;
} AqBoat;

typedef struct {
    double n, e, cphi, sphi, hl, hw, radius; /* box: centre, axis, half extents, bounding radius */
} AqBox;

typedef struct {
    double real[AQ_N_REAL];
    int32_t integer[AQ_N_INT];
    AqHull hull;
    AqBox boxes[AQ_MAX_BOXES];
    double ray_cos[AQ_N_RAYS], ray_sin[AQ_N_RAYS];
    double ref_n, ref_e;   /* arena centre: the wave phases' reference point (m) */
    AqBoat boats[AQ_N_BOATS];
} AqModel;

/* Error reporting: the model writes a message naming the bad value. */
typedef struct {
    char text[512];
} AqMessage;

/* Sets every variable to its start value. */
void aq_set_defaults(AqModel *m);

/* Validates all parameters and derives constants.  Returns 0 or -1 with msg. */
int aq_initialize(AqModel *m, AqMessage *msg);

/* Validates an input value before it is stored; returns 0 or -1 with msg. */
int aq_check_real_input(const AqModel *m, size_t index, double value, AqMessage *msg);

/* Brings all boats to their reset pose at communication time t (end of initialization). */
void aq_reset_all(AqModel *m, double t);

/* Advances every boat from communication point t by h (> 0). Returns 0 or -1 with msg. */
int aq_do_step(AqModel *m, double t, double h, AqMessage *msg);

#endif
