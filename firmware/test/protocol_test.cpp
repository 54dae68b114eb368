// Host unit tests of the protocol parser, the dispatcher and the step timing.
#include <gtest/gtest.h>

#include <cmath>
#include <string>
#include <vector>

extern "C" {
#include "motion.h"
#include "protocol.h"
}

namespace {

// What the dispatcher asked of the hardware, one readable line per call.
std::vector<std::string> calls;

std::string str(const char *name, int a = -1, int b = -1, int c = -1, int d = -1)
{
    std::string s = name;
    for (int v : {a, b, c, d})
        if (v >= 0)
            s += " " + std::to_string(v);
    return s;
}

}  // namespace

extern "C" {
void fs_hw_laser(bool on) { calls.push_back(str("laser", on)); }
void fs_hw_light(uint8_t intensity) { calls.push_back(str("light", intensity)); }
void fs_hw_enable(uint8_t stepper, bool on) { calls.push_back(str("enable", stepper, on)); }
void fs_hw_direction(uint8_t stepper, bool cw) { calls.push_back(str("dir", stepper, cw)); }
void fs_hw_move(uint8_t stepper, uint16_t steps, uint16_t rate, uint16_t accel)
{
    calls.push_back(str("move", stepper, steps, rate, accel));
}
void fs_hw_send(uint8_t byte) { calls.push_back(str("send", byte)); }
}

class Protocol : public ::testing::Test {
protected:
    fs_parser parser;
    fs_device device;

    void SetUp() override
    {
        calls.clear();
        fs_parser_init(&parser);
        fs_device_init(&device);
    }

    std::vector<std::string> run(std::vector<int> bytes)
    {
        calls.clear();
        for (int b : bytes) {
            fs_command c;
            if (fs_parser_feed(&parser, (uint8_t)b, &c))
                fs_device_execute(&device, &c);
        }
        return calls;
    }
};

using V = std::vector<std::string>;

TEST_F(Protocol, SingleByteCommands)
{
    EXPECT_EQ(run({FS_LASER_ON}), V{"laser 1"});
    EXPECT_EQ(run({FS_LASER_OFF}), V{"laser 0"});
    EXPECT_EQ(run({FS_PING}), V{"send 211"});
    EXPECT_EQ(run({FS_LIGHT_OFF}), V{"light 0"});
    EXPECT_EQ(run({FS_DIRECTION_CW, FS_DIRECTION_CCW}), (V{"dir 10 1", "dir 10 0"}));
    EXPECT_EQ(run({FS_STEPPER_ON, FS_STEPPER_OFF}), (V{"enable 10 1", "enable 10 0"}));
}

TEST_F(Protocol, StepUsesSelectedStepperAndDefaultTiming)
{
    EXPECT_EQ(run({FS_STEP, 17}), V{"move 10 17 0 0"});
    EXPECT_EQ(run({FS_SELECT_STEPPER, FS_LASER_STEPPER}), V{"send 11"});
    EXPECT_EQ(run({FS_DIRECTION_CW, FS_STEPPER_ON, FS_STEP, 255}),
              (V{"dir 11 1", "enable 11 1", "move 11 255 0 0"}));
    EXPECT_EQ(run({FS_STEP, 0}), V{});  // no move, no reply without ack
}

TEST_F(Protocol, ArgumentByteMayBeAnyByte)
{
    // 210 after 202 is a step count, not a ping; 212 after 207 an intensity.
    EXPECT_EQ(run({FS_STEP, FS_PING}), V{"move 10 210 0 0"});
    EXPECT_EQ(run({FS_LIGHT_ON, FS_SELECT_STEPPER}), V{"light 212"});
    EXPECT_EQ(run({FS_SELECT_STEPPER, FS_STEP}), V{"send 202"});
}

TEST_F(Protocol, UnknownSelectedStepperMovesNothingButEchoes)
{
    EXPECT_EQ(run({FS_SELECT_STEPPER, 42}), V{"send 42"});
    EXPECT_EQ(run({FS_STEP, 10, FS_DIRECTION_CW, FS_STEPPER_ON, FS_LASER_ON}), V{"laser 1"});
    EXPECT_EQ(run({FS_SELECT_STEPPER, 10, FS_STEP, 3}), (V{"send 10", "move 10 3 0 0"}));
}

TEST_F(Protocol, RotateLaserIsAnsweredUnknownAndDoesNotHang)
{
    EXPECT_EQ(run({FS_ROTATE_LASER, FS_PING}), (V{"send 254", "send 211"}));
}

TEST_F(Protocol, JunkBetweenCommandsIsIgnored)
{
    std::vector<int> junk;
    for (int b = 0; b < 256; b++)
        if (fs_opcode_arg_bytes((uint8_t)b) < 0)
            junk.push_back(b);
    // 0..199, 211 (pong), 213..219 and 225..255 are no opcodes.
    EXPECT_EQ(junk.size(), 200u + 1u + 7u + 31u);
    junk.push_back(FS_PING);
    EXPECT_EQ(run(junk), V{"send 211"});
    EXPECT_FALSE(fs_parser_pending(&parser));
}

TEST_F(Protocol, ResetDropsPartialCommand)
{
    EXPECT_EQ(run({FS_STEP16, 1}), V{});
    EXPECT_TRUE(fs_parser_pending(&parser));
    fs_parser_reset(&parser);  // what the firmware does after FS_PARSE_TIMEOUT_MS of silence
    EXPECT_FALSE(fs_parser_pending(&parser));
    EXPECT_EQ(run({FS_PING}), V{"send 211"});
}

TEST_F(Protocol, VersionReportsCapabilities)
{
    EXPECT_EQ(run({FS_VERSION}), (V{"send 220", "send 1", "send 0", "send 15"}));
}

TEST_F(Protocol, AckAfterEveryMoveOnlyWhenEnabled)
{
    EXPECT_EQ(run({FS_STEP, 5}), V{"move 10 5 0 0"});
    EXPECT_EQ(run({FS_SET_ACK, 1, FS_STEP, 5, FS_STEP, 0}),
              (V{"move 10 5 0 0", "send 225", "send 225"}));
    EXPECT_EQ(run({FS_SET_ACK, 0, FS_STEP, 5}), V{"move 10 5 0 0"});
}

TEST_F(Protocol, Step16RateAndAccel)
{
    EXPECT_EQ(run({FS_STEP16, 0x0c, 0x80}), V{"move 10 3200 0 0"});
    EXPECT_EQ(run({FS_SET_RATE, 0x07, 0xd0, FS_SET_ACCEL, 0x27, 0x10, FS_STEP16, 0xff, 0xff}),
              V{"move 10 65535 2000 10000"});
    EXPECT_EQ(run({FS_SET_RATE, 0, 1, FS_STEP, 1}), V{"move 10 1 16 10000"});        // clamped up
    EXPECT_EQ(run({FS_SET_RATE, 0xff, 0xff, FS_STEP, 1}), V{"move 10 1 10000 10000"});  // clamped down
    EXPECT_EQ(run({FS_SET_RATE, 0, 0, FS_SET_ACCEL, 0, 0, FS_STEP, 1}), V{"move 10 1 0 0"});
}

TEST(Motion, DefaultIsTheOriginalThreeMilliseconds)
{
    for (uint16_t k = 0; k < 10; k++)
        EXPECT_EQ(fs_motion_half_period(k, 10, 0, 0), 6000);
}

TEST(Motion, ConstantRate)
{
    EXPECT_EQ(fs_motion_half_period(0, 1, 1000, 0), 1000);  // 1 ms per step
    EXPECT_EQ(fs_motion_half_period(5, 9, 10000, 0), 100);
    EXPECT_EQ(fs_motion_half_period(5, 9, 16, 0), 62500);
}

TEST(Motion, TrapezoidIsSymmetricAndReachesTopSpeed)
{
    const uint16_t n = 400, rate = 2000, accel = 20000;
    double t = 0;
    for (uint16_t k = 0; k < n; k++) {
        uint16_t h = fs_motion_half_period(k, n, rate, accel);
        EXPECT_EQ(h, fs_motion_half_period((uint16_t)(n - 1 - k), n, rate, accel));
        EXPECT_GE(h, 500);  // never faster than the top speed
        if (k > 0 && k <= n / 2) {
            EXPECT_LE(h, fs_motion_half_period((uint16_t)(k - 1), n, rate, accel));
        }
        t += 2.0 * h / FS_TICKS_PER_S;
    }
    EXPECT_EQ(fs_motion_half_period(n / 2, n, rate, accel), 500);
    // Ramp of v/a = 0.1 s each way covering 100 steps: 0.2 s ramps + 200 steps at 2000/s.
    EXPECT_NEAR(t, 0.2 + 0.1, 0.01);
}

TEST(Motion, ShortMoveIsATriangle)
{
    const uint16_t n = 10, rate = 5000, accel = 1000;
    uint16_t peak = fs_motion_half_period(4, n, rate, accel);
    EXPECT_EQ(peak, fs_motion_half_period(5, n, rate, accel));
    EXPECT_GT(peak, 1000000 / rate);  // top speed not reached
    double v = FS_TICKS_PER_S / 2.0 / peak;
    EXPECT_NEAR(v, std::sqrt(2.0 * accel * 4.5), 0.5);
}

TEST(Motion, SlowestSpeedIsTheMinimumRate)
{
    EXPECT_EQ(fs_motion_half_period(0, 100, 1000, 1), 62500);
}

TEST(Motion, RampKeptAcrossStepsMatchesOneShot)
{
    fs_ramp r;
    fs_ramp_init(&r, 1000, 8000, 30000);
    for (uint16_t k = 0; k < 1000; k += 7)
        EXPECT_EQ(fs_ramp_half_period(&r, k), fs_motion_half_period(k, 1000, 8000, 30000));
}
