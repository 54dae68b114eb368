/* Step timing (see motion.h). */
#include <math.h>

#include "motion.h"
#include "protocol.h"

#define DEFAULT_HALF_TICKS ((uint16_t)(FS_DEFAULT_HALF_PERIOD_US * (FS_TICKS_PER_S / 1000000UL)))

static uint16_t half_ticks(float steps_per_s)
{
    float t = (float)(FS_TICKS_PER_S / 2) / steps_per_s;
    if (t > 65535.0f)
        return 65535;
    return (uint16_t)(t + 0.5f);
}

uint16_t fs_motion_half_period(uint16_t k, uint16_t n, uint16_t rate, uint16_t accel)
{
    float top = rate ? (float)rate : (float)(FS_TICKS_PER_S / 2) / (float)DEFAULT_HALF_TICKS;
    uint16_t to_end, d;
    float v;

    if (accel == 0)
        return rate ? half_ticks(top) : DEFAULT_HALF_TICKS;
    to_end = (k < n) ? (uint16_t)(n - 1u - k) : 0;
    d = k < to_end ? k : to_end;
    v = sqrtf(2.0f * (float)accel * ((float)d + 0.5f));
    if (v < (float)FS_RATE_MIN)
        v = (float)FS_RATE_MIN;
    if (v >= top)
        return rate ? half_ticks(top) : DEFAULT_HALF_TICKS;
    return half_ticks(v);
}
