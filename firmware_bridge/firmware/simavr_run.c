/* Run the real firmware image (build/mac_bridge.elf) in simavr, an ATmega328P simulator, and
 * report what its pins and UART do, for tests/test_firmware_simavr.py.
 *
 *   mac_simavr ELF DURATION_MS < schedule
 *
 * Schedule lines, in time order:  "<ms> uart <hex bytes>"  or  "<ms> estop <0|1>"
 * (estop 1 pulls D2 low: the button pressed). Output lines:
 *   pin <ns> <name> <level>     D9 (PB1, steering) and D10 (PB2, throttle) edges
 *   tx <ns> <hex byte>          each byte the firmware transmits
 * Host only; needs libsimavr (Debian: simavr libsimavr-dev). */
#include <inttypes.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include <avr_ioport.h>
#include <avr_timer.h>
#include <avr_uart.h>
#include <sim_avr.h>
#include <sim_elf.h>

typedef struct {
    uint64_t at_cycle;
    int is_uart;
    size_t length;
    uint8_t bytes[256];
} scheduled;

static avr_t *avr;

static uint64_t nanoseconds(void) { return (uint64_t)avr->cycle * 1000000000ull / avr->frequency; }

static void on_pin(struct avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq;
    printf("pin %" PRIu64 " %s %u\n", nanoseconds(), (const char *)param, value ? 1u : 0u);
}

static void on_compare(struct avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq;
    printf("ocr %" PRIu64 " %s %u\n", nanoseconds(), (const char *)param, value);
}

static void on_tx(struct avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq;
    (void)param;
    printf("tx %" PRIu64 " %02x\n", nanoseconds(), value & 0xFFu);
}

static int read_schedule(scheduled **out, size_t *count) {
    char line[2048];
    size_t capacity = 16;
    *count = 0;
    *out = calloc(capacity, sizeof **out);
    while (*out != NULL && fgets(line, sizeof line, stdin) != NULL) {
        double at_ms;
        char kind[16];
        int offset;
        if (sscanf(line, "%lf %15s %n", &at_ms, kind, &offset) < 2) {
            continue;
        }
        if (*count == capacity) {
            capacity *= 2;
            *out = realloc(*out, capacity * sizeof **out);
            if (*out == NULL) {
                return -1;
            }
        }
        scheduled *event = &(*out)[(*count)++];
        memset(event, 0, sizeof *event);
        event->at_cycle = (uint64_t)(at_ms * 16000.0);
        event->is_uart = strcmp(kind, "uart") == 0;
        const char *cursor = line + offset;
        unsigned byte;
        int used;
        while (event->length < sizeof event->bytes && sscanf(cursor, "%2x%n", &byte, &used) == 1) {
            event->bytes[event->length++] = (uint8_t)byte;
            cursor += used;
        }
    }
    return *out == NULL ? -1 : 0;
}

int main(int argc, char **argv) {
    if (argc != 3) {
        fprintf(stderr, "usage: %s ELF DURATION_MS < schedule\n", argv[0]);
        return 2;
    }
    elf_firmware_t firmware;
    memset(&firmware, 0, sizeof firmware);
    if (elf_read_firmware(argv[1], &firmware) != 0) {
        fprintf(stderr, "cannot read %s\n", argv[1]);
        return 2;
    }
    avr = avr_make_mcu_by_name("atmega328p");
    if (avr == NULL) {
        return 2;
    }
    avr_init(avr);
    avr->frequency = 16000000;
    avr_load_firmware(avr, &firmware);
    avr->log = 0;

    uint32_t flags = 0;
    avr_ioctl(avr, AVR_IOCTL_UART_GET_FLAGS('0'), &flags);
    flags &= ~(uint32_t)AVR_UART_FLAG_STDIO;
    avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &flags);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT),
                            on_tx, NULL);
    avr_irq_t *uart_in = avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('B'), IOPORT_IRQ_PIN1),
                            on_pin, "D9");
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('B'), IOPORT_IRQ_PIN2),
                            on_pin, "D10");
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_TIMER_GETIRQ('1'), TIMER_IRQ_OUT_PWM0),
                            on_compare, "OCR1A");
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_TIMER_GETIRQ('1'), TIMER_IRQ_OUT_PWM1),
                            on_compare, "OCR1B");
    avr_irq_t *estop_pin = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('D'), IOPORT_IRQ_PIN2);
    avr_raise_irq(estop_pin, 1); /* released: the pull-up holds it high */

    scheduled *events;
    size_t event_count;
    if (read_schedule(&events, &event_count) != 0) {
        return 2;
    }
    uint64_t end_cycle = (uint64_t)strtoull(argv[2], NULL, 10) * 16000ull;
    size_t next = 0;
    while ((uint64_t)avr->cycle < end_cycle) {
        while (next < event_count && (uint64_t)avr->cycle >= events[next].at_cycle) {
            scheduled *event = &events[next++];
            if (event->is_uart) {
                for (size_t i = 0; i < event->length; i++) {
                    avr_raise_irq(uart_in, event->bytes[i]);
                }
            } else {
                avr_raise_irq(estop_pin, event->length > 0 && event->bytes[0] ? 0u : 1u);
            }
        }
        int state = avr_run(avr);
        if (state == cpu_Done || state == cpu_Crashed) {
            fprintf(stderr, "simulated cpu stopped (state %d)\n", state);
            return 1;
        }
    }
    fflush(stdout);
    return 0;
}
