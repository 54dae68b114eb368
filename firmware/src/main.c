/* FabScan firmware for the Arduino Uno (ATmega328P, 16 MHz) on the Watterott
 * FabScan shield: the hardware side of protocol.h.
 *
 * Timers: Timer0 counts milliseconds (the parse timeout), Timer1 makes the
 * STEP pulses (CTC at 2 MHz, edges in its ISR), Timer2 drives the light's software PWM
 * (A3 has no hardware PWM).  USART0 receives into a ring buffer by interrupt,
 * so bytes sent during a move are kept and executed after it.
 */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/wdt.h>

#include "motion.h"
#include "protocol.h"

#ifndef F_CPU
#define F_CPU 16000000UL
#endif
#define BAUD 9600UL

/* Pins of the FabScan shield.  Stepper 1 (turntable): ENABLE/STEP/DIR = D2/D3/D4,
 * stepper 2 (laser): D5/D6/D7, all on PORTD.  Laser A4, light A3, A5 high
 * selects 1/16 microstepping, all on PORTC.  ENABLE is active low. */
#define TT_ENABLE PD2
#define TT_STEP   PD3
#define TT_DIR    PD4
#define LS_ENABLE PD5
#define LS_STEP   PD6
#define LS_DIR    PD7
#define LIGHT_PIN PC3
#define LASER_PIN PC4
#define MS_PIN    PC5
/* Steppers 3 and 4 of shield V1.1 (unused): ENABLE on D11 (PB3) and A0 (PC0). */
#define S3_ENABLE PB3
#define S4_ENABLE PC0

#define RX_SIZE 128 /* power of two */
static volatile uint8_t rx_buf[RX_SIZE];
static volatile uint8_t rx_head, rx_tail;
static volatile uint16_t ms_now;
static volatile uint8_t light_on_pwm; /* the PWM ISRs drive the light */

ISR(USART_RX_vect)
{
    uint8_t b = UDR0;
    uint8_t next = (uint8_t)((rx_head + 1) & (RX_SIZE - 1));
    if (next != rx_tail) { /* when full the byte is lost, as on any UART */
        rx_buf[rx_head] = b;
        rx_head = next;
    }
}

ISR(TIMER0_COMPA_vect)
{
    ms_now++;
}

ISR(TIMER2_OVF_vect)
{
    if (light_on_pwm)
        PORTC |= _BV(LIGHT_PIN);
}

ISR(TIMER2_COMPA_vect)
{
    PORTC &= (uint8_t)~_BV(LIGHT_PIN);
}

static bool rx_get(uint8_t *b)
{
    if (rx_head == rx_tail)
        return false;
    *b = rx_buf[rx_tail];
    rx_tail = (uint8_t)((rx_tail + 1) & (RX_SIZE - 1));
    return true;
}

static uint16_t millis(void)
{
    uint16_t t;
    cli();
    t = ms_now;
    sei();
    return t;
}

void fs_hw_send(uint8_t byte)
{
    while (!(UCSR0A & _BV(UDRE0)))
        ;
    UDR0 = byte;
}

void fs_hw_laser(bool on)
{
    if (on)
        PORTC |= _BV(LASER_PIN);
    else
        PORTC &= (uint8_t)~_BV(LASER_PIN);
}

void fs_hw_light(uint8_t intensity)
{
    /* 0 off, 255 steadily on, else a 976 Hz PWM with duty intensity/256 (at least 3/256). */
    TIMSK2 = 0;
    light_on_pwm = 0;
    if (intensity == 0) {
        PORTC &= (uint8_t)~_BV(LIGHT_PIN);
    } else if (intensity == 255) {
        PORTC |= _BV(LIGHT_PIN);
    } else {
        /* The fall stays >= 2 timer ticks after the rise, so the two ISRs
         * never fire together (COMPA would run first and leave it high). */
        OCR2A = intensity < 3 ? 2 : (uint8_t)(intensity - 1);
        TCNT2 = 0;
        TIFR2 = _BV(TOV2) | _BV(OCF2A);
        PORTC |= _BV(LIGHT_PIN);
        light_on_pwm = 1;
        TIMSK2 = _BV(TOIE2) | _BV(OCIE2A);
    }
}

void fs_hw_enable(uint8_t stepper, bool on)
{
    uint8_t bit = stepper == FS_TURNTABLE_STEPPER ? _BV(TT_ENABLE) : _BV(LS_ENABLE);
    if (on)
        PORTD &= (uint8_t)~bit;
    else
        PORTD |= bit;
}

void fs_hw_direction(uint8_t stepper, bool cw)
{
    uint8_t bit = stepper == FS_TURNTABLE_STEPPER ? _BV(TT_DIR) : _BV(LS_DIR);
    if (cw)
        PORTD |= bit;
    else
        PORTD &= (uint8_t)~bit;
}

/* The move in progress, shared with the Timer1 ISR that makes the edges. */
static volatile uint8_t move_bit;        /* STEP pin of the moving stepper */
static volatile uint8_t move_high;       /* STEP is high: the second half of a step */
static volatile uint16_t move_left;      /* steps not yet finished */
static volatile uint16_t move_next_half; /* half period of the step that starts next */
static volatile uint8_t move_started;    /* a step began: compute the one after it */
static volatile uint8_t move_done;

ISR(TIMER1_COMPA_vect)
{
    /* CTC: the timer restarted by itself at this match, so edges keep exact
     * time however long the main loop takes to compute the next period. */
    if (!move_high) {
        PORTD |= move_bit; /* the step */
        move_high = 1;
        return;
    }
    if (--move_left == 0) {
        TCCR1B = 0;
        move_done = 1;
        return;
    }
    PORTD &= (uint8_t)~move_bit;
    move_high = 0;
    OCR1A = (uint16_t)(move_next_half - 1u); /* TCNT1 is a few ticks: far below it */
    move_started = 1;
}

void fs_hw_move(uint8_t stepper, uint16_t steps, uint16_t rate, uint16_t accel)
{
    fs_ramp ramp;
    uint16_t k, half;

    fs_ramp_init(&ramp, steps, rate, accel);
    half = fs_ramp_half_period(&ramp, 0);
    move_bit = stepper == FS_TURNTABLE_STEPPER ? _BV(TT_STEP) : _BV(LS_STEP);
    move_high = 0;
    move_left = steps;
    move_next_half = fs_ramp_half_period(&ramp, 1);
    move_started = 0;
    move_done = 0;

    /* The millisecond tick only times the parser, which is idle during a
     * move; stopping it takes its jitter off the STEP edges. */
    TIMSK0 = 0;
    PORTD &= (uint8_t)~move_bit;
    TCCR1A = 0;
    TCNT1 = 0;
    OCR1A = (uint16_t)(half - 1u);
    TIFR1 = _BV(OCF1A);
    TIMSK1 = _BV(OCIE1A);
    TCCR1B = _BV(WGM12) | _BV(CS11);

    /* Each step gives a whole period to compute the next one.  When late,
     * the ISR repeats the previous period rather than stretch an edge, and
     * the index below, taken from the ISR's count, keeps the ramp in step. */
    while (!move_done) {
        if (move_started) {
            uint16_t left, next;
            cli();
            move_started = 0;
            left = move_left;
            sei();
            k = (uint16_t)(steps - left + 1u); /* the step after the one running */
            next = k < steps ? fs_ramp_half_period(&ramp, k) : half;
            cli();
            move_next_half = next;
            sei();
        }
    }
    TIMSK1 = 0;
    TIMSK0 = _BV(OCIE0A);
}

static void init_hardware(void)
{
    /* Some bootloaders leave the watchdog running after a watchdog reset. */
    MCUSR = 0;
    wdt_disable();

    /* Steppers disabled (ENABLE high), STEP low, DIR low (CCW). */
    PORTD = _BV(TT_ENABLE) | _BV(LS_ENABLE);
    DDRD = _BV(TT_ENABLE) | _BV(TT_STEP) | _BV(TT_DIR) | _BV(LS_ENABLE) | _BV(LS_STEP) | _BV(LS_DIR);
    PORTB = _BV(S3_ENABLE);
    DDRB = _BV(PB3) | _BV(PB4) | _BV(PB5);
    /* Microstepping on, laser and light off. */
    PORTC = _BV(MS_PIN) | _BV(S4_ENABLE);
    DDRC = _BV(MS_PIN) | _BV(LASER_PIN) | _BV(LIGHT_PIN) | _BV(PC0) | _BV(PC1) | _BV(PC2);

    /* USART0 9600 8N1, double speed (0.2 % error at 16 MHz, as the Arduino core). */
    UCSR0A = _BV(U2X0);
    UBRR0 = (uint16_t)(F_CPU / (8UL * BAUD) - 1UL);
    UCSR0C = _BV(UCSZ01) | _BV(UCSZ00);
    UCSR0B = _BV(RXEN0) | _BV(TXEN0) | _BV(RXCIE0);

    /* Timer0: 1 kHz tick (CTC, /64, 250 counts). */
    TCCR0A = _BV(WGM01);
    OCR0A = 249;
    TIMSK0 = _BV(OCIE0A);
    TCCR0B = _BV(CS01) | _BV(CS00);

    /* Timer2: free-running /64 (976 Hz overflow) for the light PWM. */
    TCCR2A = 0;
    TCCR2B = _BV(CS22);
}

int main(void)
{
    fs_parser parser;
    fs_device device;
    fs_command command;
    uint16_t last_byte_ms = 0;

    init_hardware();
    fs_parser_init(&parser);
    fs_device_init(&device);
    sei();
    fs_hw_send(FS_PONG); /* tells the host the firmware is up, as the original */

    for (;;) {
        uint8_t b;
        if (rx_get(&b)) {
            last_byte_ms = millis();
            if (fs_parser_feed(&parser, b, &command))
                fs_device_execute(&device, &command);
        } else if (fs_parser_pending(&parser) &&
                   (uint16_t)(millis() - last_byte_ms) >= FS_PARSE_TIMEOUT_MS) {
            fs_parser_reset(&parser);
        }
    }
}
