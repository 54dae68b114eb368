/* fabscan-sim: runs the real firmware ELF in simavr, with UART0 on a
 * pseudo-terminal and the FabScan shield's pins recorded.
 *
 *   fabscan-sim [options] build/fabscan.elf
 *     --speed X       simulated time runs at most X times real time (default 1;
 *                     0 = as fast as the host can)
 *     --trace FILE    write every watched pin change as "cycle pin value"
 *     --exit-on-eof   exit when standard input closes (so a dead parent
 *                     never leaves a simulator running)
 *     --mcu NAME, --freq HZ   (default atmega328p, 16000000)
 *
 * Standard output, one line per event, each "word key=value ...":
 *   ready pty=/dev/pts/N mcu=atmega328p freq=16000000 pid=P   (first line)
 *   status cycle=... (reply to "status" on stdin, to SIGUSR1, and at exit)
 * Standard input takes one command per line:
 *   status    print a status line now
 *   mark      restart the step-period statistics (tt_min_period_us, ...)
 *   reset     reset the MCU, as the DTR pulse of a real Uno does on open
 *   quit      exit (as SIGTERM and SIGINT do)
 *
 * Status keys, per stepper prefix tt_ (turntable) and ls_ (laser stepper):
 *   steps            rising edges of STEP so far
 *   pos              signed position: +1 per step with DIR high (CW), -1 with DIR low
 *   steps_disabled   steps made while ENABLE was high (the driver's outputs off)
 *   dir, enable      current pin levels (enable is active low: 0 = motor on)
 *   first_us, last_us  simulated time of the first and last step since "mark"
 *   min_period_us, max_period_us  between consecutive steps since "mark"
 * and laser, light, ms (pin levels), light_high_us (total time the light pin
 * was high), light_edges, rx, tx (UART bytes), sim_us, cycle.
 */
#define _GNU_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <poll.h>
#include <signal.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include <sim_avr.h>
#include <sim_elf.h>
#include <sim_io.h>
#include <sim_irq.h>
#include <avr_ioport.h>
#include <avr_uart.h>

enum { P_TT_ENABLE, P_TT_STEP, P_TT_DIR, P_LS_ENABLE, P_LS_STEP, P_LS_DIR, P_LIGHT, P_LASER, P_MS, P_COUNT };

static const struct {
    const char *name;
    char port;
    int bit;
} pins[P_COUNT] = {
    {"tt_enable", 'D', 2}, {"tt_step", 'D', 3}, {"tt_dir", 'D', 4},
    {"ls_enable", 'D', 5}, {"ls_step", 'D', 6}, {"ls_dir", 'D', 7},
    {"light", 'C', 3},     {"laser", 'C', 4},   {"ms", 'C', 5},
};

typedef struct {
    int step_pin, dir_pin, enable_pin;
    uint64_t steps, steps_disabled;
    int64_t pos;
    avr_cycle_count_t first, last, min_period, max_period;
    uint64_t since_mark;
} stepper_t;

static avr_t *avr;
static uint8_t level[P_COUNT];
static stepper_t steppers[2] = {
    {P_TT_STEP, P_TT_DIR, P_TT_ENABLE, 0, 0, 0, 0, 0, 0, 0, 0},
    {P_LS_STEP, P_LS_DIR, P_LS_ENABLE, 0, 0, 0, 0, 0, 0, 0, 0},
};
static const char *stepper_prefix[2] = {"tt", "ls"};
static avr_cycle_count_t light_high_cycles, light_rise_cycle;
static uint64_t light_edges, rx_count, tx_count;
static FILE *trace;
static int master_fd = -1;
static volatile sig_atomic_t stop_requested, status_requested;

static void on_signal(int sig)
{
    if (sig == SIGUSR1)
        status_requested = 1;
    else
        stop_requested = 1;
}

static double cycles_to_us(avr_cycle_count_t c)
{
    return (double)c * 1e6 / (double)avr->frequency;
}

static void on_step(stepper_t *s, avr_cycle_count_t now)
{
    s->steps++;
    s->pos += level[s->dir_pin] ? 1 : -1;
    if (level[s->enable_pin])
        s->steps_disabled++;
    if (s->since_mark > 0) {
        avr_cycle_count_t period = now - s->last;
        if (s->since_mark == 1 || period < s->min_period)
            s->min_period = period;
        if (s->since_mark == 1 || period > s->max_period)
            s->max_period = period;
    } else {
        s->first = now;
    }
    s->since_mark++;
    s->last = now;
}

static void pin_changed(avr_irq_t *irq, uint32_t value, void *param)
{
    int p = (int)(intptr_t)param;
    uint8_t v = value ? 1 : 0;
    avr_cycle_count_t now = avr->cycle;
    (void)irq;

    if (v == level[p])
        return;
    level[p] = v;
    if (trace)
        fprintf(trace, "%llu %s %u\n", (unsigned long long)now, pins[p].name, v);
    if (p == P_TT_STEP && v)
        on_step(&steppers[0], now);
    else if (p == P_LS_STEP && v)
        on_step(&steppers[1], now);
    else if (p == P_LIGHT) {
        light_edges++;
        if (v)
            light_rise_cycle = now;
        else
            light_high_cycles += now - light_rise_cycle;
    }
}

static void uart_output(avr_irq_t *irq, uint32_t value, void *param)
{
    uint8_t b = (uint8_t)value;
    (void)irq;
    (void)param;
    tx_count++;
    /* A host that does not read loses bytes once the pty buffer is full. */
    if (write(master_fd, &b, 1) < 0 && errno != EAGAIN)
        perror("fabscan-sim: pty write");
}

static void print_status(const char *word)
{
    avr_cycle_count_t light_high = light_high_cycles;
    if (level[P_LIGHT])
        light_high += avr->cycle - light_rise_cycle;
    printf("%s cycle=%llu sim_us=%.0f", word, (unsigned long long)avr->cycle, cycles_to_us(avr->cycle));
    for (int i = 0; i < 2; i++) {
        const stepper_t *s = &steppers[i];
        const char *n = stepper_prefix[i];
        printf(" %s_steps=%llu %s_pos=%lld %s_steps_disabled=%llu %s_dir=%u %s_enable=%u", n,
               (unsigned long long)s->steps, n, (long long)s->pos, n, (unsigned long long)s->steps_disabled, n,
               level[s->dir_pin], n, level[s->enable_pin]);
        printf(" %s_first_us=%.1f %s_last_us=%.1f %s_min_period_us=%.1f %s_max_period_us=%.1f", n,
               s->since_mark ? cycles_to_us(s->first) : -1.0, n, s->since_mark ? cycles_to_us(s->last) : -1.0, n,
               s->since_mark > 1 ? cycles_to_us(s->min_period) : -1.0, n,
               s->since_mark > 1 ? cycles_to_us(s->max_period) : -1.0);
    }
    printf(" laser=%u light=%u ms=%u light_high_us=%.1f light_edges=%llu rx=%llu tx=%llu\n", level[P_LASER],
           level[P_LIGHT], level[P_MS], cycles_to_us(light_high), (unsigned long long)light_edges,
           (unsigned long long)rx_count, (unsigned long long)tx_count);
    fflush(stdout);
}

static int open_pty(char *slave_name, size_t len, int *slave_fd)
{
    struct termios tio;
    int fd = posix_openpt(O_RDWR | O_NOCTTY);
    if (fd < 0 || grantpt(fd) < 0 || unlockpt(fd) < 0 || ptsname_r(fd, slave_name, len) != 0)
        return -1;
    /* Keeping the slave open ourselves means a host may close and reopen it
     * without the master seeing a hangup. */
    *slave_fd = open(slave_name, O_RDWR | O_NOCTTY);
    if (*slave_fd < 0)
        return -1;
    if (tcgetattr(*slave_fd, &tio) == 0) {
        cfmakeraw(&tio);
        cfsetspeed(&tio, B9600);
        tcsetattr(*slave_fd, TCSANOW, &tio);
    }
    fcntl(fd, F_SETFL, fcntl(fd, F_GETFL) | O_NONBLOCK);
    return fd;
}

static void usage(void)
{
    fprintf(stderr, "usage: fabscan-sim [--speed X] [--trace FILE] [--exit-on-eof] [--mcu NAME] [--freq HZ] firmware.elf\n");
    exit(2);
}

static double now_s(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + (double)ts.tv_nsec * 1e-9;
}

int main(int argc, char **argv)
{
    const char *elf_path = NULL, *trace_path = NULL, *mcu = "atmega328p";
    double speed = 1.0;
    unsigned long freq = 16000000UL;
    int exit_on_eof = 0, stdin_open = 1;
    elf_firmware_t fw;
    char slave_name[128], line[256];
    size_t line_len = 0;
    uint8_t rx_buf[4096];
    size_t rx_len = 0, rx_pos = 0;
    avr_cycle_count_t next_rx_cycle = 0, cycles_per_byte;
    int slave_fd;
    double wall_start;

    for (int i = 1; i < argc; i++) {
        if (!strcmp(argv[i], "--speed") && i + 1 < argc)
            speed = atof(argv[++i]);
        else if (!strcmp(argv[i], "--trace") && i + 1 < argc)
            trace_path = argv[++i];
        else if (!strcmp(argv[i], "--exit-on-eof"))
            exit_on_eof = 1;
        else if (!strcmp(argv[i], "--mcu") && i + 1 < argc)
            mcu = argv[++i];
        else if (!strcmp(argv[i], "--freq") && i + 1 < argc)
            freq = strtoul(argv[++i], NULL, 10);
        else if (argv[i][0] == '-' || elf_path)
            usage();
        else
            elf_path = argv[i];
    }
    if (!elf_path)
        usage();

    /* simavr prints loader chatter on stdout: keep stdout for our lines. */
    int saved_stdout = dup(1);
    dup2(2, 1);
    memset(&fw, 0, sizeof fw);
    if (elf_read_firmware(elf_path, &fw) != 0) {
        fprintf(stderr, "fabscan-sim: cannot read firmware %s\n", elf_path);
        return 1;
    }
    if (fw.mmcu[0])
        mcu = fw.mmcu;
    if (!fw.frequency)
        fw.frequency = (uint32_t)freq;
    avr = avr_make_mcu_by_name(mcu);
    if (!avr) {
        fprintf(stderr, "fabscan-sim: unknown mcu %s\n", mcu);
        return 1;
    }
    avr_init(avr);
    avr->log = LOG_ERROR;
    avr_load_firmware(avr, &fw);
    fflush(stdout);
    dup2(saved_stdout, 1);
    close(saved_stdout);

    /* The UART's poll sleep would slow a polling firmware a hundredfold. */
    uint32_t flags = 0;
    avr_ioctl(avr, AVR_IOCTL_UART_GET_FLAGS('0'), &flags);
    flags &= ~(uint32_t)(AVR_UART_FLAG_POLL_SLEEP | AVR_UART_FLAG_STDIO);
    avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &flags);

    master_fd = open_pty(slave_name, sizeof slave_name, &slave_fd);
    if (master_fd < 0) {
        perror("fabscan-sim: pty");
        return 1;
    }
    if (trace_path && !(trace = fopen(trace_path, "w"))) {
        perror(trace_path);
        return 1;
    }

    for (int p = 0; p < P_COUNT; p++)
        avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(pins[p].port), pins[p].bit), pin_changed,
                                (void *)(intptr_t)p);
    avr_irq_t *uart_irq = avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), 0);
    avr_irq_register_notify(uart_irq + UART_IRQ_OUTPUT, uart_output, NULL);

    signal(SIGTERM, on_signal);
    signal(SIGINT, on_signal);
    signal(SIGUSR1, on_signal);
    signal(SIGPIPE, SIG_IGN);

    printf("ready pty=%s mcu=%s freq=%u pid=%d\n", slave_name, mcu, avr->frequency, (int)getpid());
    fflush(stdout);

    /* Host bytes reach the UART no faster than the line: 10 bits at 9600 baud. */
    cycles_per_byte = (avr_cycle_count_t)(avr->frequency * 10ULL / 9600ULL);
    wall_start = now_s();

    while (!stop_requested) {
        for (int i = 0; i < 2000; i++) {
            int state = avr_run(avr);
            if (state == cpu_Done || state == cpu_Crashed) {
                fprintf(stderr, "fabscan-sim: firmware stopped (state %d)\n", state);
                stop_requested = 1;
                break;
            }
        }

        struct pollfd fds[2] = {{master_fd, POLLIN, 0}, {stdin_open ? 0 : -1, POLLIN, 0}};
        if (poll(fds, 2, 0) > 0) {
            if ((fds[0].revents & POLLIN) && rx_pos == rx_len) {
                ssize_t n = read(master_fd, rx_buf, sizeof rx_buf);
                if (n > 0) {
                    rx_len = (size_t)n;
                    rx_pos = 0;
                }
            }
            if (fds[1].revents & (POLLIN | POLLHUP)) {
                ssize_t n = read(0, line + line_len, sizeof line - 1 - line_len);
                if (n <= 0) {
                    stdin_open = 0;
                    if (exit_on_eof)
                        stop_requested = 1;
                } else {
                    line_len += (size_t)n;
                    char *nl;
                    while ((nl = memchr(line, '\n', line_len))) {
                        *nl = 0;
                        if (!strcmp(line, "status"))
                            print_status("status");
                        else if (!strcmp(line, "mark"))
                            for (int s = 0; s < 2; s++)
                                steppers[s].since_mark = 0;
                        else if (!strcmp(line, "reset"))
                            avr_reset(avr);
                        else if (!strcmp(line, "quit"))
                            stop_requested = 1;
                        else if (line[0]) {
                            printf("error unknown-command=%s\n", line);
                            fflush(stdout);
                        }
                        line_len -= (size_t)(nl + 1 - line);
                        memmove(line, nl + 1, line_len);
                    }
                    if (line_len == sizeof line - 1)
                        line_len = 0; /* an overlong line is dropped */
                }
            }
        }
        if (rx_pos < rx_len && avr->cycle >= next_rx_cycle) {
            avr_raise_irq(uart_irq + UART_IRQ_INPUT, rx_buf[rx_pos++]);
            rx_count++;
            next_rx_cycle = avr->cycle + cycles_per_byte;
        }
        if (status_requested) {
            status_requested = 0;
            print_status("status");
        }
        if (speed > 0) {
            double ahead = (double)avr->cycle / avr->frequency / speed - (now_s() - wall_start);
            if (ahead > 0.002) {
                struct timespec ts = {0, (long)((ahead > 0.1 ? 0.1 : ahead) * 1e9)};
                nanosleep(&ts, NULL);
            } else if (ahead < -0.05) {
                wall_start += -0.05 - ahead; /* after a stall, no burst to catch up */
            }
        }
    }
    print_status("exit");
    if (trace)
        fclose(trace);
    /* Exit without uart/pty teardown: the kernel closes the pty. */
    _exit(0);
}
