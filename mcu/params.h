/* MCU parameters: ids, ranges, defaults and refusal codes (docs/protocol.md "Parameters"). */
#ifndef AINS_PARAMS_H
#define AINS_PARAMS_H

#include <stdbool.h>
#include <stdint.h>

enum {
    P_CMD_TIMEOUT_MS = 1,
    P_ACCEL,
    P_DECEL,
    P_FAILSAFE_DECEL,
    P_WHEEL_KP,
    P_WHEEL_KI,
    P_WHEEL_BASE_MM,
    P_TRACK_MM,
    P_TICKS_PER_M,
    P_DEADBAND_PERMILLE,
    P_SERVO_MIN_US,
    P_SERVO_MAX_US,
    P_SERVO_TRIM_US,
    P_DRIVE_TYPE,
    P_TELEMETRY_HZ,
    P_MAX_SPEED_MM_S,
    P_MAX_STEER_DEG,
    P_UNDERVOLTAGE_MV,
    P_COUNT               /* one past the last id */
};

/* PARAM_ACK status */
#define PARAM_OK           0u
#define PARAM_UNKNOWN_ID   1u
#define PARAM_OUT_OF_RANGE 2u
#define PARAM_ARMED        3u
#define PARAM_BAD_VALUE    4u

#define DRIVE_DIFFERENTIAL 0u
#define DRIVE_ACKERMANN    1u

/* Restore every parameter to its default. */
void params_reset(void);
/* Current value of a parameter (id must be valid; 0 for an unknown id). */
float params_get(uint8_t id);
/* True if id names a parameter. */
bool params_known(uint8_t id);
/* The table row of a parameter (false for an unknown id); tests compare it with firmware/protocol/params.py. */
bool params_info(uint8_t id, float *def, float *lo, float *hi, bool *integer, bool *while_armed);
/* Validate and store; returns a PARAM_* status. armed: the outputs are live (ARMED or STOPPING),
 * so parameters not settable while armed are refused unless the value stays the same. */
uint8_t params_set(uint8_t id, float value, bool armed);

#endif
