/* Step timing (see motion.h). */
#include <math.h>

#include "motion.h"
#include "protocol.h"

#define DEFAULT_HALF_TICKS ((uint16_t)(FS_DEFAULT_HALF_PERIOD_US * (FS_TICKS_PER_S / 1000000UL)))
#define HALF_TICKS_PER_STEP_RATE ((float)(FS_TICKS_PER_S / 2))

static uint16_t half_ticks(float steps_per_s)
{
    float t = HALF_TICKS_PER_STEP_RATE / steps_per_s;
    if (t > 65535.0f)
        return 65535;
    return (uint16_t)(t + 0.5f);
}

void fs_ramp_init(fs_ramp *r, uint16_t n, uint16_t rate, uint16_t accel)
{
    float top = rate ? (float)rate : HALF_TICKS_PER_STEP_RATE / (float)DEFAULT_HALF_TICKS;
    r->n = n;
    r->top_half = rate ? half_ticks(top) : DEFAULT_HALF_TICKS;
    r->two_accel = 2.0f * (float)accel;
    r->top_squared = top * top;
}

uint16_t fs_ramp_half_period(const fs_ramp *r, uint16_t k)
{
    uint16_t to_end, d;
    float v2;

    if (r->two_accel == 0.0f)
        return r->top_half;
    to_end = (k < r->n) ? (uint16_t)(r->n - 1u - k) : 0;
    d = k < to_end ? k : to_end;
    v2 = r->two_accel * ((float)d + 0.5f);
    if (v2 >= r->top_squared)
        return r->top_half;
    if (v2 < (float)FS_RATE_MIN * (float)FS_RATE_MIN)
        return half_ticks((float)FS_RATE_MIN);
    return half_ticks(sqrtf(v2));
}

uint16_t fs_motion_half_period(uint16_t k, uint16_t n, uint16_t rate, uint16_t accel)
{
    fs_ramp r;
    fs_ramp_init(&r, n, rate, accel);
    return fs_ramp_half_period(&r, k);
}
