/* Parameter table with ranges; a refused set leaves the value unchanged. */
#include "params.h"

#include <math.h>

typedef struct {
    float def;
    float lo;
    float hi;
    bool integer;      /* rounded to the nearest integer before the range check */
    bool while_armed;  /* may change while not DISARMED */
} param_def_t;

static const param_def_t defs[P_COUNT] = {
    [P_CMD_TIMEOUT_MS]    = {250.0f, 50.0f, 1000.0f, true, true},
    [P_ACCEL]             = {3000.0f, 100.0f, 20000.0f, false, true},
    [P_DECEL]             = {5000.0f, 100.0f, 20000.0f, false, true},
    [P_FAILSAFE_DECEL]    = {6000.0f, 100.0f, 20000.0f, false, true},
    [P_WHEEL_KP]          = {0.8f, 0.0f, 100.0f, false, true},
    [P_WHEEL_KI]          = {8.0f, 0.0f, 1000.0f, false, true},
    [P_WHEEL_BASE_MM]     = {160.0f, 20.0f, 2000.0f, false, false},
    [P_TRACK_MM]          = {140.0f, 20.0f, 2000.0f, false, false},
    [P_TICKS_PER_M]       = {4000.0f, 10.0f, 1000000.0f, false, false},
    [P_DEADBAND_PERMILLE] = {60.0f, 0.0f, 500.0f, true, true},
    [P_SERVO_MIN_US]      = {1000.0f, 500.0f, 2500.0f, true, false},
    [P_SERVO_MAX_US]      = {2000.0f, 500.0f, 2500.0f, true, false},
    [P_SERVO_TRIM_US]     = {0.0f, -500.0f, 500.0f, true, true},
    [P_DRIVE_TYPE]        = {0.0f, 0.0f, 1.0f, true, false},
    [P_TELEMETRY_HZ]      = {50.0f, 1.0f, 200.0f, true, true},
    [P_MAX_SPEED_MM_S]    = {2500.0f, 50.0f, 10000.0f, true, true},
    [P_MAX_STEER_DEG]     = {30.0f, 1.0f, 60.0f, false, false},
    [P_UNDERVOLTAGE_MV]   = {0.0f, 0.0f, 60000.0f, true, true},
};

static float values[P_COUNT];

void params_reset(void)
{
    for (uint8_t i = 1; i < P_COUNT; i++) {
        values[i] = defs[i].def;
    }
    values[0] = 0.0f;
}

bool params_known(uint8_t id)
{
    return id >= 1u && id < (uint8_t)P_COUNT;
}

bool params_info(uint8_t id, float *def, float *lo, float *hi, bool *integer, bool *while_armed)
{
    if (!params_known(id)) {
        return false;
    }
    *def = defs[id].def;
    *lo = defs[id].lo;
    *hi = defs[id].hi;
    *integer = defs[id].integer;
    *while_armed = defs[id].while_armed;
    return true;
}

float params_get(uint8_t id)
{
    return params_known(id) ? values[id] : 0.0f;
}

uint8_t params_set(uint8_t id, float value, bool armed)
{
    if (!params_known(id)) {
        return PARAM_UNKNOWN_ID;
    }
    const param_def_t *d = &defs[id];
    if (!isfinite(value)) {
        return PARAM_BAD_VALUE;
    }
    if (d->integer) {
        value = floorf(value + 0.5f);
    }
    if (value == values[id]) {
        return PARAM_OK;   /* no change: accepted in every state (a re-sent configuration) */
    }
    if (armed && !d->while_armed) {
        return PARAM_ARMED;
    }
    if (value < d->lo || value > d->hi) {
        return PARAM_OUT_OF_RANGE;
    }
    /* The servo end stops must stay ordered: a pair that would cross is out of range. */
    if ((id == P_SERVO_MIN_US && value >= values[P_SERVO_MAX_US]) ||
        (id == P_SERVO_MAX_US && value <= values[P_SERVO_MIN_US])) {
        return PARAM_OUT_OF_RANGE;
    }
    values[id] = value;
    return PARAM_OK;
}
