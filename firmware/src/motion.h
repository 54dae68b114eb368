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

/* Half period, in step-timer ticks (0.5 us), of step k (0-based) of an
 * n-step move.  Each step is STEP low for one half period, then STEP high for
 * another (the driver steps on the rising edge).
 *   rate  top speed in steps/s, 0 = the original firmware's 3 ms + 3 ms;
 *   accel steps/s^2, 0 = every step at the top speed.
 * With accel the speed of step k is sqrt(2 accel (d + 1/2)), d the distance
 * in steps to the nearer end of the move, limited to [FS_RATE_MIN, rate]:
 * a symmetric ramp up and down (a triangle when the move is too short to
 * reach the top speed). */
uint16_t fs_motion_half_period(uint16_t k, uint16_t n, uint16_t rate, uint16_t accel);

#ifdef __cplusplus
}
#endif

#endif
