/* ATmega328P (Arduino Uno / Nano, 16 MHz) firmware: two servo channels on Timer1, the MAC
 * serial protocol on the UART, the command watchdog in controller.c, and the chip's
 * hardware watchdog in case this loop hangs. Pins and timings: docs/protocol.md, section 6.
 */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/wdt.h>
#include <stdint.h>

#include "controller.h"

#ifndef F_CPU
#error "F_CPU must be set (the Makefile passes -DF_CPU=16000000UL)"
#endif

#define BAUD_UBRR 16u /* 115200 baud in U2X mode at 16 MHz: 117647 baud, +2.1 % */
#define RX_BUFFER 64u /* powers of two */
#define TX_BUFFER 64u

static volatile uint8_t rx_buffer[RX_BUFFER];
static volatile uint8_t rx_head;
static volatile uint8_t rx_tail;
/* The UDRE interrupt sends from here, so the line runs at full speed however long one pass
 * of the main loop takes; the loop refills it from the controller's queue. */
static volatile uint8_t tx_buffer[TX_BUFFER];
static volatile uint8_t tx_head; /* written by the loop only */
static volatile uint8_t tx_tail; /* written by the interrupt only */
static volatile uint32_t timer0_overflows;

/* The reset cause survives in MCUSR; read it and stop the watchdog before anything else,
 * because after a watchdog reset it stays enabled at its shortest period. */
static uint8_t reset_flags __attribute__((section(".noinit")));
void read_reset_cause(void) __attribute__((naked, used, section(".init3")));
void read_reset_cause(void) {
    reset_flags = MCUSR;
    MCUSR = 0;
    wdt_disable();
}

ISR(USART_RX_vect) {
    uint8_t byte = UDR0;
    uint8_t next = (uint8_t)((rx_head + 1u) & (RX_BUFFER - 1u));
    if (next != rx_tail) { /* full: drop; the CRC and sequence checks catch the loss */
        rx_buffer[rx_head] = byte;
        rx_head = next;
    }
}

ISR(USART_UDRE_vect) {
    if (tx_head == tx_tail) {
        UCSR0B &= (uint8_t)~_BV(UDRIE0); /* drained: stop until the loop queues more */
        return;
    }
    UDR0 = tx_buffer[tx_tail];
    tx_tail = (uint8_t)((tx_tail + 1u) & (TX_BUFFER - 1u));
}

ISR(TIMER0_OVF_vect) { timer0_overflows++; }

/* Microseconds since boot, 4 us resolution (Timer0, prescaler 64, 256 counts). */
static uint32_t micros(void) {
    uint8_t saved = SREG;
    cli();
    uint32_t overflows = timer0_overflows;
    uint8_t count = TCNT0;
    if ((TIFR0 & _BV(TOV0)) && count < 255u) {
        overflows++; /* overflow pending but not yet serviced */
    }
    SREG = saved;
    return ((overflows << 8) | count) * 4u;
}

static int rx_pop(uint8_t *byte) {
    uint8_t saved = SREG;
    cli();
    int available = rx_head != rx_tail;
    if (available) {
        *byte = rx_buffer[rx_tail];
        rx_tail = (uint8_t)((rx_tail + 1u) & (RX_BUFFER - 1u));
    }
    SREG = saved;
    return available;
}

static void tx_refill(mac_controller *from) {
    uint8_t byte;
    uint8_t queued = 0;
    for (;;) {
        uint8_t next = (uint8_t)((tx_head + 1u) & (TX_BUFFER - 1u));
        if (next == tx_tail || !mac_controller_next_tx(from, &byte)) {
            break;
        }
        tx_buffer[tx_head] = byte;
        tx_head = next;
        queued = 1;
    }
    if (queued) {
        uint8_t saved = SREG;
        cli();
        UCSR0B |= _BV(UDRIE0);
        SREG = saved;
    }
}

static void uart_init(void) {
    UCSR0A = _BV(U2X0); /* before UBRR: simavr derives the bit time when UBRR is written */
    UBRR0H = (uint8_t)(BAUD_UBRR >> 8);
    UBRR0L = (uint8_t)(BAUD_UBRR & 0xFFu);
    UCSR0B = _BV(RXEN0) | _BV(TXEN0) | _BV(RXCIE0);
    UCSR0C = _BV(UCSZ01) | _BV(UCSZ00); /* 8N1 */
}

static void timer0_init(void) {
    TCCR0A = 0;
    TCCR0B = _BV(CS01) | _BV(CS00); /* prescaler 64: 4 us per count */
    TIMSK0 = _BV(TOIE0);
}

/* Timer1 fast PWM mode 14 (TOP = ICR1), prescaler 8: 0.5 us per count. */
static uint16_t timer1_rate_centihz;

static void pwm_set_rate(const mac_config *config) {
    if (config->frame_rate_centihz == timer1_rate_centihz) {
        return; /* the common case: no 32-bit division in the loop */
    }
    timer1_rate_centihz = config->frame_rate_centihz;
    uint16_t top = (uint16_t)(mac_config_period_us(config) * 2u - 1u);
    /* ICR1 is not double-buffered: stop, restart the count, then run again. */
    TCCR1B = _BV(WGM13) | _BV(WGM12);
    TCNT1 = 0;
    ICR1 = top;
    TCCR1B = _BV(WGM13) | _BV(WGM12) | _BV(CS11);
}

static uint16_t applied_steering_us;
static uint16_t applied_throttle_us;

static void pwm_set_pulses(uint16_t steering_us, uint16_t throttle_us) {
    /* OCR1A/B are double-buffered in PWM modes: a new width starts with the next frame.
     * Written on change only: a 16-bit register write is two bus writes. */
    if (steering_us != applied_steering_us) {
        OCR1A = (uint16_t)(steering_us * 2u);
        applied_steering_us = steering_us;
    }
    if (throttle_us != applied_throttle_us) {
        OCR1B = (uint16_t)(throttle_us * 2u);
        applied_throttle_us = throttle_us;
    }
}

static void pwm_init(const mac_controller *controller) {
    DDRB |= _BV(DDB1) | _BV(DDB2); /* D9 = OC1A steering, D10 = OC1B throttle */
    TCCR1A = _BV(COM1A1) | _BV(COM1B1) | _BV(WGM11);
    pwm_set_pulses(controller->steering_us, controller->throttle_us);
    timer1_rate_centihz = 0;
    pwm_set_rate(&controller->config);
}

static uint8_t estop_pressed(const mac_controller *controller) {
    uint8_t high = (PIND & _BV(PIND2)) ? 1u : 0u;
    uint8_t active_high = (controller->config.flags & MAC_CONFIG_ESTOP_ACTIVE_HIGH) ? 1u : 0u;
    return high == active_high;
}

static mac_controller controller;

int main(void) {
    DDRD &= (uint8_t)~_BV(DDD2); /* D2: e-stop input with pull-up */
    PORTD |= _BV(PORTD2);
    timer0_init();
    mac_controller_init(&controller, 0, (reset_flags & _BV(WDRF)) ? 1u : 0u);
    pwm_init(&controller); /* neutral from the first frame: ESCs learn neutral at power-on */
    uart_init();
    wdt_enable(WDTO_60MS);
    sei();
    for (;;) {
        wdt_reset();
        uint32_t now_us = micros();
        uint8_t byte;
        while (rx_pop(&byte)) {
            mac_controller_receive(&controller, byte, now_us);
        }
        mac_controller_set_estop(&controller, estop_pressed(&controller), now_us);
        mac_controller_tick(&controller, now_us);
        pwm_set_rate(&controller.config);
        pwm_set_pulses(controller.steering_us, controller.throttle_us);
        tx_refill(&controller);
    }
}
