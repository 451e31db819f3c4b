/*
 * FMI 2.0 Co-Simulation interface of the AquaDrone model.
 *
 * The headers come from the FMI 2.0 standard as shipped by FMPy (fmpy/c-code);
 * they are not part of this repository.  Every bad call or value is answered
 * with fmi2Error and a log message that names the function, the variable and
 * the fix; nothing here aborts the host process.
 */
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <string.h>

#include "fmi2Functions.h"
#include "aq_model.h"

typedef enum { ST_INSTANTIATED, ST_INIT, ST_STEP, ST_TERMINATED, ST_ERROR } AqState;

typedef struct {
    AqModel model; /* first: the FMU state is a copy of it */
    fmi2CallbackFunctions cb;
    char name[128];
    AqState state;
    int logging;
    double time;
    int started; /* setupExperiment called */
} Instance;

/* Logs a message; '%' in the text is escaped so loggers without varargs see it verbatim. */
static void log_msg(Instance *c, fmi2Status status, const char *category, const char *fmt, ...) {
    if (!c || !c->cb.logger) return;
    if (status == fmi2OK && !c->logging) return;
    char text[768], escaped[1536];
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(text, sizeof text, fmt, ap);
    va_end(ap);
    size_t j = 0;
    for (size_t i = 0; text[i] && j + 2 < sizeof escaped; ++i) {
        if (text[i] == '%') escaped[j++] = '%';
        escaped[j++] = text[i];
    }
    escaped[j] = '\0';
    c->cb.logger(c->cb.componentEnvironment, c->name, status, category, escaped);
}

static fmi2Status error_state(Instance *c, const char *fn, const char *allowed) {
    log_msg(c, fmi2Error, "logStatusError", "%s: not allowed in the current state; call it %s", fn, allowed);
    return fmi2Error;
}

#define CHECK_INSTANCE(c) \
    if (!(c)) return fmi2Error

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component c_, fmi2Boolean loggingOn, size_t nCategories,
                               const fmi2String categories[]) {
    Instance *c = (Instance *)c_;
    CHECK_INSTANCE(c);
    (void)nCategories;
    (void)categories;
    c->logging = loggingOn ? 1 : 0;
    return fmi2OK;
}

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation, const fmi2CallbackFunctions *functions,
                              fmi2Boolean visible, fmi2Boolean loggingOn) {
    (void)fmuResourceLocation;
    (void)visible;
    if (!functions || !functions->allocateMemory || !functions->freeMemory) return NULL;
    Instance tmp;
    memset(&tmp, 0, sizeof tmp);
    tmp.cb = *functions;
    snprintf(tmp.name, sizeof tmp.name, "%s", instanceName ? instanceName : "AquaDrone");
    if (fmuType != fmi2CoSimulation) {
        log_msg(&tmp, fmi2Error, "logStatusError",
                "fmi2Instantiate: this FMU supports Co-Simulation only; instantiate it as fmi2CoSimulation");
        return NULL;
    }
    if (!fmuGUID || strcmp(fmuGUID, AQ_GUID) != 0) {
        log_msg(&tmp, fmi2Error, "logStatusError",
                "fmi2Instantiate: GUID %s does not match this binary (%s); rebuild the FMU or use its "
                "modelDescription.xml", fmuGUID ? fmuGUID : "(null)", AQ_GUID);
        return NULL;
    }
    Instance *c = (Instance *)functions->allocateMemory(1, sizeof(Instance));
    if (!c) return NULL;
    *c = tmp;
    c->logging = loggingOn ? 1 : 0;
    aq_set_defaults(&c->model);
    c->state = ST_INSTANTIATED;
    return c;
}

void fmi2FreeInstance(fmi2Component c_) {
    Instance *c = (Instance *)c_;
    if (!c) return;
    fmi2CallbackFreeMemory freeMemory = c->cb.freeMemory;
    freeMemory(c);
}

fmi2Status fmi2SetupExperiment(fmi2Component c_, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                               fmi2Real startTime, fmi2Boolean stopTimeDefined, fmi2Real stopTime) {
    Instance *c = (Instance *)c_;
    CHECK_INSTANCE(c);
    (void)toleranceDefined;
    (void)tolerance;
    (void)stopTimeDefined;
    (void)stopTime;
    if (c->state != ST_INSTANTIATED) return error_state(c, "fmi2SetupExperiment", "right after fmi2Instantiate");
    if (!isfinite(startTime)) {
        log_msg(c, fmi2Error, "logStatusError", "fmi2SetupExperiment: startTime = %g is not finite", startTime);
        return fmi2Error;
    }
    c->time = startTime;
    c->started = 1;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c_) {
    Instance *c = (Instance *)c_;
    CHECK_INSTANCE(c);
    if (c->state != ST_INSTANTIATED)
        return error_state(c, "fmi2EnterInitializationMode", "after fmi2SetupExperiment");
    c->state = ST_INIT;
    return fmi2OK;
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c_) {
    Instance *c = (Instance *)c_;
    CHECK_INSTANCE(c);
    if (c->state != ST_INIT) return error_state(c, "fmi2ExitInitializationMode", "after fmi2EnterInitializationMode");
    AqMessage msg;
    if (aq_initialize(&c->model, &msg) != 0) {
        log_msg(c, fmi2Error, "logStatusError", "fmi2ExitInitializationMode: %s", msg.text);
        c->state = ST_ERROR;
        return fmi2Error;
    }
    aq_reset_all(&c->model, c->time);
    c->state = ST_STEP;
    return fmi2OK;
}

fmi2Status fmi2Terminate(fmi2Component c_) {
    Instance *c = (Instance *)c_;
    CHECK_INSTANCE(c);
    if (c->state != ST_STEP && c->state != ST_INIT) return error_state(c, "fmi2Terminate", "while stepping");
    c->state = ST_TERMINATED;
    return fmi2OK;
}

fmi2Status fmi2Reset(fmi2Component c_) {
    Instance *c = (Instance *)c_;
    CHECK_INSTANCE(c);
    aq_set_defaults(&c->model);
    c->state = ST_INSTANTIATED;
    c->time = 0.0;
    c->started = 0;
    return fmi2OK;
}

/* ------------------------------------------------------------- get and set */

static int real_index(fmi2ValueReference vr, size_t *index) {
    if (vr >= AQ_N_REAL) return 0;
    *index = vr;
    return 1;
}

static int int_index(fmi2ValueReference vr, size_t *index) {
    if (vr < AQ_INT_VR_BASE || vr >= AQ_INT_VR_BASE + AQ_N_INT) return 0;
    *index = vr - AQ_INT_VR_BASE;
    return 1;
}

fmi2Status fmi2GetReal(fmi2Component c_, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[]) {
    Instance *c = (Instance *)c_;
    CHECK_INSTANCE(c);
    if (nvr > 0 && (!vr || !value)) return fmi2Error;
    const double *data = c->model.real;
    for (size_t i = 0; i < nvr; ++i) {
        if (vr[i] >= AQ_N_REAL) {
            log_msg(c, fmi2Error, "logStatusError",
                    "fmi2GetReal: value reference %u is not a Real variable of this FMU (0..%u)",
                    (unsigned)vr[i], (unsigned)(AQ_N_REAL - 1));
            return fmi2Error;
        }
        value[i] = data[vr[i]];
    }
    return fmi2OK;
}

fmi2Status fmi2GetInteger(fmi2Component c_, const fmi2ValueReference vr[], size_t nvr, fmi2Integer value[]) {
    Instance *c = (Instance *)c_;
    CHECK_INSTANCE(c);
    if (nvr > 0 && (!vr || !value)) return fmi2Error;
    for (size_t i = 0; i < nvr; ++i) {
        size_t idx;
        if (!int_index(vr[i], &idx)) {
            log_msg(c, fmi2Error, "logStatusError",
                    "fmi2GetInteger: value reference %u is not an Integer variable of this FMU", (unsigned)vr[i]);
            return fmi2Error;
        }
        value[i] = c->model.integer[idx];
    }
    return fmi2OK;
}

fmi2Status fmi2GetBoolean(fmi2Component c_, const fmi2ValueReference vr[], size_t nvr, fmi2Boolean value[]) {
    Instance *c = (Instance *)c_;
    CHECK_INSTANCE(c);
    (void)vr;
    (void)value;
    if (nvr == 0) return fmi2OK;
    log_msg(c, fmi2Error, "logStatusError", "fmi2GetBoolean: this FMU has no Boolean variables");
    return fmi2Error;
}

fmi2Status fmi2GetString(fmi2Component c_, const fmi2ValueReference vr[], size_t nvr, fmi2String value[]) {
    Instance *c = (Instance *)c_;
    CHECK_INSTANCE(c);
    (void)vr;
    (void)value;
    if (nvr == 0) return fmi2OK;
    log_msg(c, fmi2Error, "logStatusError", "fmi2GetString: this FMU has no String variables");
    return fmi2Error;
}

/* Whether a variable with this Real index may be set in the current state. */
static int settable_real(const Instance *c, size_t idx) {
    if (idx < AQ_N_GLOBAL_REAL) return c->state == ST_INSTANTIATED || c->state == ST_INIT;
    const size_t f = (idx - AQ_BOAT_REAL_BASE) % AQ_BOAT_REAL_STRIDE;
    return f < AQ_BOAT_N_INPUT_REAL && c->state != ST_TERMINATED && c->state != ST_ERROR;
}

static const char *real_name(size_t idx, char *buf, size_t n) {
    if (idx < AQ_N_GLOBAL_REAL) return aq_global_real_names[idx];
    const size_t k = (idx - AQ_BOAT_REAL_BASE) / AQ_BOAT_REAL_STRIDE;
    const size_t f = (idx - AQ_BOAT_REAL_BASE) % AQ_BOAT_REAL_STRIDE;
    snprintf(buf, n, "boat[%zu].%s", k, aq_boat_real_names[f]);
    return buf;
}

fmi2Status fmi2SetReal(fmi2Component c_, const fmi2ValueReference vr[], size_t nvr, const fmi2Real value[]) {
    Instance *c = (Instance *)c_;
    CHECK_INSTANCE(c);
    if (nvr > 0 && (!vr || !value)) return fmi2Error;
    /* Validate the whole call first, so a rejected call changes nothing. */
    for (size_t i = 0; i < nvr; ++i) {
        size_t idx;
        char buf[96];
        if (!real_index(vr[i], &idx)) {
            log_msg(c, fmi2Error, "logStatusError",
                    "fmi2SetReal: value reference %u is not a Real variable of this FMU", (unsigned)vr[i]);
            return fmi2Error;
        }
        if (!settable_real(c, idx)) {
            log_msg(c, fmi2Error, "logStatusError",
                    "fmi2SetReal: %s cannot be set now (parameters only before initialization, "
                    "outputs never)", real_name(idx, buf, sizeof buf));
            return fmi2Error;
        }
        if (idx < AQ_N_GLOBAL_REAL) {
            if (!isfinite(value[i])) {
                log_msg(c, fmi2Error, "logStatusError",
                        "fmi2SetReal: parameter %s = %g is not a finite number; give it a finite value",
                        aq_global_real_names[idx], value[i]);
                return fmi2Error;
            }
        } else {
            AqMessage msg;
            if (aq_check_real_input(&c->model, idx, value[i], &msg) != 0) {
                log_msg(c, fmi2Error, "logStatusError", "fmi2SetReal: %s", msg.text);
                return fmi2Error;
            }
        }
    }
    for (size_t i = 0; i < nvr; ++i) c->model.real[vr[i]] = value[i];
    return fmi2OK;
}

fmi2Status fmi2SetInteger(fmi2Component c_, const fmi2ValueReference vr[], size_t nvr, const fmi2Integer value[]) {
    Instance *c = (Instance *)c_;
    CHECK_INSTANCE(c);
    if (nvr > 0 && (!vr || !value)) return fmi2Error;
    for (size_t i = 0; i < nvr; ++i) {
        size_t idx;
        if (!int_index(vr[i], &idx)) {
            log_msg(c, fmi2Error, "logStatusError",
                    "fmi2SetInteger: value reference %u is not an Integer variable of this FMU", (unsigned)vr[i]);
            return fmi2Error;
        }
        if (idx < AQ_N_GLOBAL_INT && c->state != ST_INSTANTIATED && c->state != ST_INIT) {
            log_msg(c, fmi2Error, "logStatusError",
                    "fmi2SetInteger: parameter %s can only be set before initialization", aq_global_int_names[idx]);
            return fmi2Error;
        }
        if (idx >= AQ_N_GLOBAL_INT) {
            const size_t f = (idx - AQ_BOAT_INT_BASE) % AQ_BOAT_INT_STRIDE;
            if (f == BI_RESET_SEED && value[i] < 0) {
                log_msg(c, fmi2Error, "logStatusError",
                        "fmi2SetInteger: boat[%zu].resetSeed = %d is negative; use a seed in [0, 2^31-1]",
                        (idx - AQ_BOAT_INT_BASE) / AQ_BOAT_INT_STRIDE, (int)value[i]);
                return fmi2Error;
            }
        }
    }
    for (size_t i = 0; i < nvr; ++i) c->model.integer[vr[i] - AQ_INT_VR_BASE] = value[i];
    return fmi2OK;
}

fmi2Status fmi2SetBoolean(fmi2Component c_, const fmi2ValueReference vr[], size_t nvr, const fmi2Boolean value[]) {
    return fmi2GetBoolean(c_, vr, nvr, (fmi2Boolean *)value);
}

fmi2Status fmi2SetString(fmi2Component c_, const fmi2ValueReference vr[], size_t nvr, const fmi2String value[]) {
    return fmi2GetString(c_, vr, nvr, (fmi2String *)value);
}

/* --------------------------------------------------------------- FMU state */

fmi2Status fmi2GetFMUstate(fmi2Component c_, fmi2FMUstate *FMUstate) {
    Instance *c = (Instance *)c_;
    CHECK_INSTANCE(c);
    if (!FMUstate) return fmi2Error;
    Instance *s = (Instance *)*FMUstate;
    if (!s) {
        s = (Instance *)c->cb.allocateMemory(1, sizeof(Instance));
        if (!s) return fmi2Error;
    }
    *s = *c;
    *FMUstate = s;
    return fmi2OK;
}

fmi2Status fmi2SetFMUstate(fmi2Component c_, fmi2FMUstate FMUstate) {
    Instance *c = (Instance *)c_;
    CHECK_INSTANCE(c);
    const Instance *s = (const Instance *)FMUstate;
    if (!s) return fmi2Error;
    c->model = s->model;
    c->state = s->state;
    c->time = s->time;
    c->started = s->started;
    return fmi2OK;
}

fmi2Status fmi2FreeFMUstate(fmi2Component c_, fmi2FMUstate *FMUstate) {
    Instance *c = (Instance *)c_;
    CHECK_INSTANCE(c);
    if (FMUstate && *FMUstate) {
        c->cb.freeMemory(*FMUstate);
        *FMUstate = NULL;
    }
    return fmi2OK;
}

typedef struct {
    char magic[8];
    AqModel model;
    int state;
    double time;
} Serialized;

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c_, fmi2FMUstate FMUstate, size_t *size) {
    (void)FMUstate;
    CHECK_INSTANCE(c_);
    *size = sizeof(Serialized);
    return fmi2OK;
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c_, fmi2FMUstate FMUstate, fmi2Byte serializedState[], size_t size) {
    Instance *c = (Instance *)c_;
    CHECK_INSTANCE(c);
    const Instance *s = (const Instance *)FMUstate;
    if (!s || size < sizeof(Serialized)) {
        log_msg(c, fmi2Error, "logStatusError", "fmi2SerializeFMUstate: buffer of %zu bytes is too small (%zu)",
                size, sizeof(Serialized));
        return fmi2Error;
    }
    Serialized out;
    memset(&out, 0, sizeof out);
    memcpy(out.magic, AQ_STATE_MAGIC, 8);
    out.model = s->model;
    out.state = (int)s->state;
    out.time = s->time;
    memcpy(serializedState, &out, sizeof out);
    return fmi2OK;
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c_, const fmi2Byte serializedState[], size_t size,
                                   fmi2FMUstate *FMUstate) {
    Instance *c = (Instance *)c_;
    CHECK_INSTANCE(c);
    Serialized in;
    if (size != sizeof(Serialized)) {
        log_msg(c, fmi2Error, "logStatusError",
                "fmi2DeSerializeFMUstate: %zu bytes given, this build expects %zu; the state comes from "
                "another build of the FMU", size, sizeof(Serialized));
        return fmi2Error;
    }
    memcpy(&in, serializedState, sizeof in);
    if (memcmp(in.magic, AQ_STATE_MAGIC, 8) != 0) {
        log_msg(c, fmi2Error, "logStatusError",
                "fmi2DeSerializeFMUstate: the data is not a state of this FMU build");
        return fmi2Error;
    }
    Instance *s = (Instance *)*FMUstate;
    if (!s) {
        s = (Instance *)c->cb.allocateMemory(1, sizeof(Instance));
        if (!s) return fmi2Error;
    }
    *s = *c;
    s->model = in.model;
    s->state = (AqState)in.state;
    s->time = in.time;
    *FMUstate = s;
    return fmi2OK;
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c_, const fmi2ValueReference vUnknown_ref[],
                                        size_t nUnknown, const fmi2ValueReference vKnown_ref[], size_t nKnown,
                                        const fmi2Real dvKnown[], fmi2Real dvUnknown[]) {
    (void)vUnknown_ref; (void)nUnknown; (void)vKnown_ref; (void)nKnown; (void)dvKnown; (void)dvUnknown;
    log_msg((Instance *)c_, fmi2Error, "logStatusError",
            "fmi2GetDirectionalDerivative: not provided (providesDirectionalDerivative=false)");
    return fmi2Error;
}

/* ------------------------------------------------------------ co-simulation */

fmi2Status fmi2SetRealInputDerivatives(fmi2Component c_, const fmi2ValueReference vr[], size_t nvr,
                                       const fmi2Integer order[], const fmi2Real value[]) {
    (void)vr; (void)nvr; (void)order; (void)value;
    log_msg((Instance *)c_, fmi2Error, "logStatusError",
            "fmi2SetRealInputDerivatives: not supported (canInterpolateInputs=false)");
    return fmi2Error;
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c_, const fmi2ValueReference vr[], size_t nvr,
                                        const fmi2Integer order[], fmi2Real value[]) {
    (void)vr; (void)nvr; (void)order; (void)value;
    log_msg((Instance *)c_, fmi2Error, "logStatusError",
            "fmi2GetRealOutputDerivatives: not supported (maxOutputDerivativeOrder=0)");
    return fmi2Error;
}

fmi2Status fmi2DoStep(fmi2Component c_, fmi2Real currentCommunicationPoint, fmi2Real communicationStepSize,
                      fmi2Boolean noSetFMUStatePriorToCurrentPoint) {
    Instance *c = (Instance *)c_;
    CHECK_INSTANCE(c);
    (void)noSetFMUStatePriorToCurrentPoint;
    if (c->state != ST_STEP) return error_state(c, "fmi2DoStep", "after fmi2ExitInitializationMode");
    if (!(communicationStepSize > 0.0) || !isfinite(communicationStepSize)) {
        log_msg(c, fmi2Error, "logStatusError",
                "fmi2DoStep: communicationStepSize = %g must be a positive number", communicationStepSize);
        return fmi2Error;
    }
    if (!isfinite(currentCommunicationPoint)) {
        log_msg(c, fmi2Error, "logStatusError", "fmi2DoStep: currentCommunicationPoint = %g is not finite",
                currentCommunicationPoint);
        return fmi2Error;
    }
    AqMessage msg;
    if (aq_do_step(&c->model, currentCommunicationPoint, communicationStepSize, &msg) != 0) {
        log_msg(c, fmi2Error, "logStatusError", "fmi2DoStep: %s", msg.text);
        return fmi2Error;
    }
    c->time = currentCommunicationPoint + communicationStepSize;
    return fmi2OK;
}

fmi2Status fmi2CancelStep(fmi2Component c_) {
    log_msg((Instance *)c_, fmi2Error, "logStatusError", "fmi2CancelStep: steps are synchronous, nothing to cancel");
    return fmi2Error;
}

fmi2Status fmi2GetStatus(fmi2Component c_, const fmi2StatusKind s, fmi2Status *value) {
    (void)s;
    CHECK_INSTANCE(c_);
    *value = fmi2OK;
    return fmi2OK;
}

fmi2Status fmi2GetRealStatus(fmi2Component c_, const fmi2StatusKind s, fmi2Real *value) {
    Instance *c = (Instance *)c_;
    CHECK_INSTANCE(c);
    if (s == fmi2LastSuccessfulTime) {
        *value = c->time;
        return fmi2OK;
    }
    return fmi2Discard;
}

fmi2Status fmi2GetIntegerStatus(fmi2Component c_, const fmi2StatusKind s, fmi2Integer *value) {
    (void)c_; (void)s; (void)value;
    return fmi2Discard;
}

fmi2Status fmi2GetBooleanStatus(fmi2Component c_, const fmi2StatusKind s, fmi2Boolean *value) {
    Instance *c = (Instance *)c_;
    CHECK_INSTANCE(c);
    if (s == fmi2Terminated) {
        *value = fmi2False;
        return fmi2OK;
    }
    return fmi2Discard;
}

fmi2Status fmi2GetStringStatus(fmi2Component c_, const fmi2StatusKind s, fmi2String *value) {
    (void)c_; (void)s; (void)value;
    return fmi2Discard;
}
