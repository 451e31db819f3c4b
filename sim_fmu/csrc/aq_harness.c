/*
 * C-only stepping harness: the same model, stepped through its own FMI 2.0
 * functions with no Python, as the reference for `aquashield bench sim`.
 *
 * usage: aq_harness PARAMS_FILE STEPS FIELDS_FILE
 *   PARAMS_FILE  lines "r VR VALUE" or "i VR VALUE" (parameters to set) and
 *                "p NORTH EAST" (start positions boats are reset to after a collision)
 *   FIELDS_FILE  one Real value reference per line: the outputs read each step
 * Each step sets both motor commands of every boat (one fmi2SetReal), calls
 * fmi2DoStep and reads the listed outputs (one fmi2GetReal), like the Python
 * fast path; a boat that collided is reset to the next start position (like
 * the vector environment's autoreset).  Prints "boat_steps_per_s VALUE" and a checksum.
 */
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "fmi2Functions.h"
#include "aq_layout.h"

static void logger(fmi2ComponentEnvironment env, fmi2String name, fmi2Status status, fmi2String cat,
                   fmi2String msg, ...) {
    (void)env; (void)name; (void)cat;
    fprintf(stderr, "[%d] %s\n", (int)status, msg);
}

static double now_s(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return ts.tv_sec + 1e-9 * ts.tv_nsec;
}

int main(int argc, char **argv) {
    if (argc != 4) {
        fprintf(stderr, "usage: %s PARAMS_FILE STEPS FIELDS_FILE\n", argv[0]);
        return 2;
    }
    const long steps = atol(argv[2]);
    fmi2CallbackFunctions cb = {logger, calloc, free, NULL, NULL};
    fmi2Component c = fmi2Instantiate("harness", fmi2CoSimulation, AQ_GUID, "", &cb, fmi2False, fmi2False);
    if (!c) return 1;
    if (fmi2SetupExperiment(c, fmi2False, 0.0, 0.0, fmi2False, 0.0) != fmi2OK) return 1;
    if (fmi2EnterInitializationMode(c) != fmi2OK) return 1;
    FILE *f = fopen(argv[1], "r");
    if (!f) { perror(argv[1]); return 2; }
    char kind;
    unsigned vr;
    double value, starts[256][2];
    int n_starts = 0;
    while (fscanf(f, " %c", &kind) == 1) {
        fmi2Status st;
        if (kind == 'p') {
            if (n_starts < 256 && fscanf(f, "%lf %lf", &starts[n_starts][0], &starts[n_starts][1]) == 2) ++n_starts;
            continue;
        }
        if (fscanf(f, "%u %lf", &vr, &value) != 2) return 2;
        if (kind == 'r') {
            st = fmi2SetReal(c, &vr, 1, &value);
        } else {
            fmi2Integer iv = (fmi2Integer)value;
            st = fmi2SetInteger(c, &vr, 1, &iv);
        }
        if (st != fmi2OK) return 1;
    }
    fclose(f);
    if (fmi2ExitInitializationMode(c) != fmi2OK) return 1;

    f = fopen(argv[3], "r");
    if (!f) { perror(argv[3]); return 2; }
    size_t n_out = 0, cap = 1024;
    fmi2ValueReference *out_vr = malloc(cap * sizeof *out_vr);
    while (fscanf(f, "%u", &vr) == 1) {
        if (n_out == cap) out_vr = realloc(out_vr, (cap *= 2) * sizeof *out_vr);
        out_vr[n_out++] = vr;
    }
    fclose(f);
    double *out = malloc(n_out * sizeof *out);
    fmi2ValueReference in_vr[2 * AQ_N_BOATS];
    double in[2 * AQ_N_BOATS];
    for (int k = 0; k < AQ_N_BOATS; ++k) {
        in_vr[2 * k] = AQ_BOAT_REAL_BASE + k * AQ_BOAT_REAL_STRIDE + B_LEFT_POWER;
        in_vr[2 * k + 1] = AQ_BOAT_REAL_BASE + k * AQ_BOAT_REAL_STRIDE + B_RIGHT_POWER;
    }
    uint64_t rng = 12345;
    double checksum = 0.0;
    int next_start = 0;
    const double t0 = now_s();
    for (long s = 0; s < steps; ++s) {
        for (int i = 0; i < 2 * AQ_N_BOATS; ++i) {
            rng = rng * 6364136223846793005ULL + 1442695040888963407ULL;
            in[i] = 0.4 + 0.6 * (double)(rng >> 11) * 0x1.0p-53;
        }
        if (fmi2SetReal(c, in_vr, 2 * AQ_N_BOATS, in) != fmi2OK) return 1;
        if (fmi2DoStep(c, s * 0.1, 0.1, fmi2True) != fmi2OK) return 1;
        if (fmi2GetReal(c, out_vr, n_out, out) != fmi2OK) return 1;
        checksum += out[0];
        for (int k = 0; k < AQ_N_BOATS && n_starts > 0; ++k) {
            const fmi2ValueReference base = AQ_BOAT_REAL_BASE + k * AQ_BOAT_REAL_STRIDE;
            fmi2ValueReference cvr = base + B_CLEARANCE;
            double clear;
            fmi2GetReal(c, &cvr, 1, &clear);
            if (clear > 0.0) continue;
            fmi2ValueReference rvr[2] = {base + B_RESET_N, base + B_RESET_E};
            fmi2SetReal(c, rvr, 2, starts[next_start++ % n_starts]);
            fmi2ValueReference evr = AQ_INT_VR_BASE + AQ_BOAT_INT_BASE + k * AQ_BOAT_INT_STRIDE + BI_EPISODE;
            fmi2Integer ep;
            fmi2GetInteger(c, &evr, 1, &ep);
            ++ep;
            fmi2SetInteger(c, &evr, 1, &ep);
        }
    }
    const double dt = now_s() - t0;
    printf("boat_steps_per_s %.1f\nchecksum %.17g\n", steps * (double)AQ_N_BOATS / dt, checksum);
    fmi2Terminate(c);
    fmi2FreeInstance(c);
    free(out);
    free(out_vr);
    return 0;
}
