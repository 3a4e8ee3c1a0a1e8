/* Control building blocks (see control.h). Float maths: the Cortex-M4F has a single-precision FPU. */
#include "control.h"

#include <math.h>

static float clampf(float x, float lo, float hi)
{
    return x < lo ? lo : (x > hi ? hi : x);
}

float ctl_ramp(float current, float target, float accel, float decel, float dt)
{
    float up = accel * dt;
    float down = decel * dt;
    if (current > 0.0f && target < current) {            /* slowing forward (or reversing) */
        float floor_v = target > 0.0f ? target : 0.0f;
        float next = current - down;
        return next < floor_v ? floor_v : next;
    }
    if (current < 0.0f && target > current) {            /* slowing in reverse */
        float ceil_v = target < 0.0f ? target : 0.0f;
        float next = current + down;
        return next > ceil_v ? ceil_v : next;
    }
    if (target > current) {                              /* speeding up forward from >= 0 */
        float next = current + up;
        return next > target ? target : next;
    }
    if (target < current) {                              /* speeding up in reverse from <= 0 */
        float next = current - up;
        return next < target ? target : next;
    }
    return current;
}

void ctl_mix_diff(float v, float kappa_per_mm, float track_mm, float *left, float *right)
{
    float k = kappa_per_mm * track_mm * 0.5f;
    *left = v * (1.0f - k);
    *right = v * (1.0f + k);
}

float ctl_steer_deg(float kappa_per_mm, float wheel_base_mm, float max_steer_deg)
{
    float deg = atanf(kappa_per_mm * wheel_base_mm) * (180.0f / 3.14159265f);
    return clampf(deg, -max_steer_deg, max_steer_deg);
}

int16_t ctl_servo_us(float steer_deg, float max_steer_deg, float min_us, float max_us, float trim_us)
{
    float centre = 0.5f * (min_us + max_us) + trim_us;
    float us = centre - (steer_deg / max_steer_deg) * 0.5f * (max_us - min_us);
    return (int16_t)lrintf(clampf(us, min_us, max_us));
}

int16_t ctl_esc_us(float v, float max_speed, float deadband_permille)
{
    float frac = clampf(v / max_speed, -1.0f, 1.0f);
    float us = (float)CTL_ESC_SPAN_US * frac;
    if (us >= 0.5f) {
        us += deadband_permille * 0.001f * (float)CTL_ESC_SPAN_US;
    } else if (us <= -0.5f) {
        us -= deadband_permille * 0.001f * (float)CTL_ESC_SPAN_US;
    } else {
        us = 0.0f;
    }
    us = clampf(us, -(float)CTL_ESC_SPAN_US, (float)CTL_ESC_SPAN_US);
    return (int16_t)lrintf((float)CTL_ESC_NEUTRAL_US + us);
}

float ctl_pi_step(ctl_pi_t *pi, float target, float measured, float kp, float ki, float dt, float limit)
{
    float err = target - measured;
    float p = kp * err;
    float integ = pi->integ + ki * err * dt;
    float u = p + integ;
    /* Conditional integration: keep the new integrator only if it does not push a saturated output
     * further into saturation; then bound the integrator itself to the output range. */
    if ((u > limit && err > 0.0f) || (u < -limit && err < 0.0f)) {
        integ = pi->integ;
        u = p + integ;
    }
    pi->integ = clampf(integ, -limit, limit);
    return clampf(u, -limit, limit);
}

int16_t ctl_deadband(float u, float deadband_permille)
{
    float out;
    if (u >= 0.5f) {
        out = u + deadband_permille;
    } else if (u <= -0.5f) {
        out = u - deadband_permille;
    } else {
        return 0;
    }
    return (int16_t)lrintf(clampf(out, -CTL_DUTY_MAX, CTL_DUTY_MAX));
}

void ctl_speed_reset(ctl_speed_t *s, int32_t count)
{
    for (uint8_t i = 0; i < CTL_SPEED_WINDOW; i++) {
        s->hist[i] = count;
    }
    s->idx = 0;
    s->fill = 0;
}

float ctl_speed_update(ctl_speed_t *s, int32_t count, float ticks_per_m, float dt)
{
    /* hist[idx] is the oldest sample once the window is full. */
    int32_t oldest = s->hist[s->idx];
    uint8_t span = s->fill < CTL_SPEED_WINDOW ? s->fill : (uint8_t)CTL_SPEED_WINDOW;
    if (s->fill == 0u) {
        oldest = count;
    } else if (s->fill < CTL_SPEED_WINDOW) {
        oldest = s->hist[0];
    }
    s->hist[s->idx] = count;
    s->idx = (uint8_t)((s->idx + 1u) % CTL_SPEED_WINDOW);
    if (s->fill < CTL_SPEED_WINDOW) {
        s->fill++;
    }
    if (span == 0u) {
        return 0.0f;
    }
    /* Unsigned difference: the 32-bit counts may wrap. */
    int32_t delta = (int32_t)((uint32_t)count - (uint32_t)oldest);
    return (float)delta * 1000.0f / (ticks_per_m * (float)span * dt);
}
