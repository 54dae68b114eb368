/* FabScan100 byte protocol: command bytes, the parser, and the command
 * dispatcher.  Pure C99 with no AVR headers, so the same code runs on the
 * ATmega328P and in the host unit tests (firmware/test/).
 *
 * The parser turns a stream of bytes into complete commands.  The
 * dispatcher (fs_device_*) applies a command to the scanner through the
 * fs_hw_* functions, which the firmware (src/main.c) and the tests each
 * implement.
 */
#ifndef FABSCAN_PROTOCOL_H
#define FABSCAN_PROTOCOL_H

#include <stdbool.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

/* Firmware version, reported by FS_VERSION. */
#define FS_VERSION_MAJOR 1
#define FS_VERSION_MINOR 0

/* Host -> device: the original FabScan100 commands. */
#define FS_LASER_OFF        200
#define FS_LASER_ON         201
#define FS_STEP             202 /* + N (0..255): N steps on the selected stepper */
#define FS_DIRECTION_CW     203
#define FS_DIRECTION_CCW    204
#define FS_STEPPER_ON       205
#define FS_STEPPER_OFF      206
#define FS_LIGHT_ON         207 /* + V (0..255): light at intensity V */
#define FS_LIGHT_OFF        208
#define FS_ROTATE_LASER     209 /* never implemented by the original: answered FS_REPLY_UNKNOWN */
#define FS_PING             210
#define FS_PONG             211 /* device -> host, also sent once at boot */
#define FS_SELECT_STEPPER   212 /* + ID: select a stepper, the ID is echoed */

/* Stepper ids (the argument of FS_SELECT_STEPPER). */
#define FS_TURNTABLE_STEPPER 10
#define FS_LASER_STEPPER     11

/* Host -> device: extensions of this firmware.  213 and 214 are left
 * unassigned (other hosts use them for a second laser). */
#define FS_VERSION          220 /* reply: 220 MAJOR MINOR CAPS */
#define FS_SET_ACK          221 /* + M: M != 0 sends FS_REPLY_DONE after every move */
#define FS_STEP16           222 /* + HI LO: HI*256+LO steps on the selected stepper */
#define FS_SET_RATE         223 /* + HI LO: top step rate in steps/s (clamped to FS_RATE_MIN..FS_RATE_MAX) */
#define FS_SET_ACCEL        224 /* + HI LO: acceleration in steps/s^2, 0 = none */

/* Device -> host replies of the extensions. */
#define FS_REPLY_DONE       225 /* a move finished (only while FS_SET_ACK is on) */
#define FS_REPLY_UNKNOWN    254 /* the reply to FS_ROTATE_LASER */

/* Capability bits in the FS_VERSION reply. */
#define FS_CAP_ACK    0x01
#define FS_CAP_STEP16 0x02
#define FS_CAP_RATE   0x04
#define FS_CAP_ACCEL  0x08
#define FS_CAPS (FS_CAP_ACK | FS_CAP_STEP16 | FS_CAP_RATE | FS_CAP_ACCEL)

/* Step rate limits and the default, which is the original firmware's
 * 3 ms low + 3 ms high per step (166.7 steps/s, given as a half period). */
#define FS_RATE_MIN 16u
#define FS_RATE_MAX 10000u
#define FS_DEFAULT_HALF_PERIOD_US 3000u

/* A partial command (an opcode still waiting for its argument bytes) is
 * dropped when no byte arrives for this long. */
#define FS_PARSE_TIMEOUT_MS 250u

typedef struct {
    uint8_t opcode; /* one of the host -> device bytes above */
    uint16_t arg;   /* the argument: one byte, or HI*256+LO; 0 if none */
} fs_command;

typedef struct {
    uint8_t opcode;  /* opcode waiting for arguments, 0 when idle */
    uint8_t missing; /* argument bytes still to come */
    uint16_t arg;
} fs_parser;

void fs_parser_init(fs_parser *p);
/* Feed one byte.  Returns true and fills *out when a command is complete.
 * In the idle state a byte that is no known opcode is ignored; an argument
 * byte is any byte (202 210 is "step 210 times"). */
bool fs_parser_feed(fs_parser *p, uint8_t byte, fs_command *out);
/* True while an opcode waits for its argument bytes. */
bool fs_parser_pending(const fs_parser *p);
/* Drop a partial command (called on FS_PARSE_TIMEOUT_MS of silence). */
void fs_parser_reset(fs_parser *p);
/* Number of argument bytes that follow an opcode, or -1 if the byte is no
 * opcode (and is ignored). */
int fs_opcode_arg_bytes(uint8_t opcode);

/* ---- the dispatcher ---- */

typedef struct {
    uint8_t selected;   /* id of the selected stepper */
    bool ack;           /* FS_REPLY_DONE after moves */
    uint16_t rate;      /* top step rate, steps/s; 0 = the default timing */
    uint16_t accel;     /* steps/s^2; 0 = none */
} fs_device;

void fs_device_init(fs_device *d);
/* Apply one complete command. */
void fs_device_execute(fs_device *d, const fs_command *c);

/* Hardware interface, implemented by the firmware and by the tests.
 * stepper is FS_TURNTABLE_STEPPER or FS_LASER_STEPPER; the dispatcher never
 * calls them with another id. */
void fs_hw_laser(bool on);
void fs_hw_light(uint8_t intensity); /* 0 = off, 255 = fully on */
void fs_hw_enable(uint8_t stepper, bool on);
void fs_hw_direction(uint8_t stepper, bool cw);
/* Make `steps` steps and return when the last one is done.  rate 0 means
 * the default timing; accel 0 means no ramp. */
void fs_hw_move(uint8_t stepper, uint16_t steps, uint16_t rate, uint16_t accel);
void fs_hw_send(uint8_t byte);

#ifdef __cplusplus
}
#endif

#endif
