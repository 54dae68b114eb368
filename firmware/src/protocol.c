/* FabScan100 byte protocol: parser and dispatcher (see protocol.h). */
#include "protocol.h"

int fs_opcode_arg_bytes(uint8_t opcode)
{
    switch (opcode) {
    case FS_LASER_OFF:
    case FS_LASER_ON:
    case FS_DIRECTION_CW:
    case FS_DIRECTION_CCW:
    case FS_STEPPER_ON:
    case FS_STEPPER_OFF:
    case FS_LIGHT_OFF:
    case FS_ROTATE_LASER:
    case FS_PING:
    case FS_VERSION:
        return 0;
    case FS_STEP:
    case FS_LIGHT_ON:
    case FS_SELECT_STEPPER:
    case FS_SET_ACK:
        return 1;
    case FS_STEP16:
    case FS_SET_RATE:
    case FS_SET_ACCEL:
        return 2;
    default:
        return -1;
    }
}

void fs_parser_init(fs_parser *p)
{
    fs_parser_reset(p);
}

void fs_parser_reset(fs_parser *p)
{
    p->opcode = 0;
    p->missing = 0;
    p->arg = 0;
}

bool fs_parser_pending(const fs_parser *p)
{
    return p->opcode != 0;
}

bool fs_parser_feed(fs_parser *p, uint8_t byte, fs_command *out)
{
    if (p->opcode == 0) {
        int n = fs_opcode_arg_bytes(byte);
        if (n < 0)
            return false; /* junk between commands is ignored */
        if (n == 0) {
            out->opcode = byte;
            out->arg = 0;
            return true;
        }
        p->opcode = byte;
        p->missing = (uint8_t)n;
        p->arg = 0;
        return false;
    }
    p->arg = (uint16_t)((p->arg << 8) | byte);
    if (--p->missing != 0)
        return false;
    out->opcode = p->opcode;
    out->arg = p->arg;
    fs_parser_reset(p);
    return true;
}

void fs_device_init(fs_device *d)
{
    d->selected = FS_TURNTABLE_STEPPER; /* as the original */
    d->ack = false;
    d->rate = 0;
    d->accel = 0;
}

static bool known_stepper(uint8_t id)
{
    return id == FS_TURNTABLE_STEPPER || id == FS_LASER_STEPPER;
}

static void move(fs_device *d, uint16_t steps)
{
    if (known_stepper(d->selected) && steps > 0)
        fs_hw_move(d->selected, steps, d->rate, d->accel);
    if (d->ack)
        fs_hw_send(FS_REPLY_DONE);
}

static uint16_t clamp_rate(uint16_t rate)
{
    if (rate == 0)
        return 0;
    if (rate < FS_RATE_MIN)
        return FS_RATE_MIN;
    if (rate > FS_RATE_MAX)
        return FS_RATE_MAX;
    return rate;
}

void fs_device_execute(fs_device *d, const fs_command *c)
{
    bool stepper = known_stepper(d->selected);

    switch (c->opcode) {
    case FS_LASER_OFF:
        fs_hw_laser(false);
        break;
    case FS_LASER_ON:
        fs_hw_laser(true);
        break;
    case FS_STEP:
    case FS_STEP16:
        move(d, c->arg);
        break;
    case FS_DIRECTION_CW:
    case FS_DIRECTION_CCW:
        if (stepper)
            fs_hw_direction(d->selected, c->opcode == FS_DIRECTION_CW);
        break;
    case FS_STEPPER_ON:
    case FS_STEPPER_OFF:
        if (stepper)
            fs_hw_enable(d->selected, c->opcode == FS_STEPPER_ON);
        break;
    case FS_LIGHT_ON:
        fs_hw_light((uint8_t)c->arg);
        break;
    case FS_LIGHT_OFF:
        fs_hw_light(0);
        break;
    case FS_ROTATE_LASER:
        fs_hw_send(FS_REPLY_UNKNOWN);
        break;
    case FS_PING:
        fs_hw_send(FS_PONG);
        break;
    case FS_SELECT_STEPPER:
        d->selected = (uint8_t)c->arg;
        fs_hw_send((uint8_t)c->arg);
        break;
    case FS_VERSION:
        fs_hw_send(FS_VERSION);
        fs_hw_send(FS_VERSION_MAJOR);
        fs_hw_send(FS_VERSION_MINOR);
        fs_hw_send(FS_CAPS);
        break;
    case FS_SET_ACK:
        d->ack = c->arg != 0;
        break;
    case FS_SET_RATE:
        d->rate = clamp_rate(c->arg);
        break;
    case FS_SET_ACCEL:
        d->accel = c->arg;
        break;
    default:
        break;
    }
}
