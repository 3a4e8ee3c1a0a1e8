/* Control building blocks for the 1 kHz tick: rate limiter, mixers, wheel-speed PI, dead-band,
 * encoder speed estimate. Pure functions of their arguments (plus caller-owned state). */
#ifndef AINS_CONTROL_H
#define AINS_CONTROL_H

#include <stdint.h>

#define CTL_SPEED_WINDOW 20u   /* encoder speed estimated over this many ticks (20 ms at 1 kHz) */
#define CTL_DUTY_MAX     1000.0f
#define CTL_ESC_NEUTRAL_US 1500
#define CTL_ESC_SPAN_US    500

typedef struct {
    float integ;          /* integrator state, permille duty */
} ctl_pi_t;

typedef struct {
    int32_t hist[CTL_SPEED_WINDOW];
    uint8_t idx;
    uint8_t fill;
} ctl_speed_t;

/* Move current toward target by at most accel*dt when speeding up, decel*dt when slowing down
 * (a sign change first slows to zero at decel). Units: mm/s, mm/s^2, s. */
float ctl_ramp(float current, float target, float accel, float decel, float dt);
/* Differential mixer: left = v(1 - k*track/2), right = v(1 + k*track/2); k in 1/mm, >0 = left turn. */
void ctl_mix_diff(float v, float kappa_per_mm, float track_mm, float *left, float *right);
/* Ackermann steering angle in degrees (>0 = left): atan(k*wheelbase), clamped to +-max_steer_deg. */
float ctl_steer_deg(float kappa_per_mm, float wheel_base_mm, float max_steer_deg);
/* Servo pulse for a steering angle: centre (min+max)/2 + trim, min = full left; clamped to [min, max]. */
int16_t ctl_servo_us(float steer_deg, float max_steer_deg, float min_us, float max_us, float trim_us);
/* ESC pulse (open loop): 1500 +- 500 us * v/max_speed, plus the dead-band (permille of the span). */
int16_t ctl_esc_us(float v, float max_speed, float deadband_permille);
/* Wheel-speed PI step: returns the command (permille), limited to +-limit; the integrator stops
 * growing while the output is saturated in the direction of the error (anti-windup). */
float ctl_pi_step(ctl_pi_t *pi, float target, float measured, float kp, float ki, float dt, float limit);
/* Dead-band compensation: a non-zero command (|u| >= 0.5) gets the dead-band added, then +-1000. */
int16_t ctl_deadband(float u, float deadband_permille);
/* Forget the history (e.g. after a reset of the counts). */
void ctl_speed_reset(ctl_speed_t *s, int32_t count);
/* Push one tick's cumulative count; returns the speed in mm/s over the window (dt per tick, s). */
float ctl_speed_update(ctl_speed_t *s, int32_t count, float ticks_per_m, float dt);

#endif
