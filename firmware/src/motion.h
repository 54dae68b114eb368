/* Step timing: the trapezoidal speed profile of a move.  Pure C, shared by
 * the firmware and the host unit tests. */
#ifndef FABSCAN_MOTION_H
#define FABSCAN_MOTION_H

#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

/* Timer ticks per second of the step timer (16 MHz / 8). */
#define FS_TICKS_PER_S 2000000UL

/* A move of n steps.  Each step is STEP low for one half period, then STEP
 * high for another (the driver steps on the rising edge).
 *   rate  top speed in steps/s, 0 = the original firmware's 3 ms + 3 ms;
 *   accel steps/s^2, 0 = every step at the top speed.
 * With accel the speed of step k is sqrt(2 accel (d + 1/2)), d the distance
 * in steps to the nearer end of the move, limited to [FS_RATE_MIN, rate]:
 * a symmetric ramp up and down (a triangle when the move is too short to
 * reach the top speed). */
typedef struct {
    uint16_t n;
    uint16_t top_half; /* half period at the top speed, ticks */
    float two_accel;   /* 2 accel */
    float top_squared; /* top speed squared */
} fs_ramp;

void fs_ramp_init(fs_ramp *r, uint16_t n, uint16_t rate, uint16_t accel);
/* Half period, in step-timer ticks (0.5 us), of step k (0-based).  On the
 * cruise part it costs one multiplication; on the ramps a square root and a
 * division (about 1000 cycles on the AVR). */
uint16_t fs_ramp_half_period(const fs_ramp *r, uint16_t k);

/* The same for one step, without keeping the ramp (for tests and tools). */
uint16_t fs_motion_half_period(uint16_t k, uint16_t n, uint16_t rate, uint16_t accel);

#ifdef __cplusplus
}
#endif

#endif
