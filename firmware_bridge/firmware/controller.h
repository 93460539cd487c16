/* The board's state machine (docs/protocol.md, section 6), free of hardware access.
 *
 * The platform feeds it received bytes and the time, and reads back the pulse widths to
 * output and the bytes to transmit. Time is a free-running u32 microsecond counter; all
 * comparisons use wrapping differences, so the 71-minute wrap is harmless.
 */
#ifndef MAC_CONTROLLER_H
#define MAC_CONTROLLER_H

#include <stdint.h>

#include "protocol.h"

#define MAC_FIRMWARE_MAJOR 1u
#define MAC_FIRMWARE_MINOR 0u
#define MAC_FIRMWARE_PATCH 0u

#define MAC_TX_BUFFER 128u

enum mac_failsafe_reason {
    MAC_FAILSAFE_NONE = 0,
    MAC_FAILSAFE_BOOT = 1,
    MAC_FAILSAFE_TIMEOUT = 2,
    MAC_FAILSAFE_ESTOP_INPUT = 3,
    MAC_FAILSAFE_CONFIG = 4
};

typedef struct {
    uint16_t steering_min_us;
    uint16_t steering_neutral_us;
    uint16_t steering_max_us;
    uint16_t throttle_min_us;
    uint16_t throttle_neutral_us;
    uint16_t throttle_max_us;
    uint16_t frame_rate_centihz;
    uint16_t watchdog_ms;
    uint16_t status_period_ms;
    uint8_t flags;
} mac_config;

typedef struct {
    mac_decoder decoder;
    mac_config config;
    uint8_t configured;
    uint8_t armed;
    uint8_t failsafe_reason;
    uint8_t estop_input;
    uint8_t watchdog_reset;
    uint8_t have_sequence;
    uint16_t last_sequence;
    uint16_t tx_sequence;
    uint16_t steering_us;
    uint16_t throttle_us;
    uint32_t boot_us;
    uint32_t last_command_us;
    uint32_t next_status_us;
    uint32_t last_time_us;
    uint32_t uptime_ms;
    uint32_t uptime_remainder_us;
    uint32_t good_frames;
    uint32_t sequence_gaps;
    uint32_t rejected_frames;
    uint32_t tx_dropped;
    uint8_t tx[MAC_TX_BUFFER];
    uint8_t tx_head;
    uint8_t tx_count;
} mac_controller;

/* Boot: neutral pulses, FAILSAFE (boot). `watchdog_reset` says the hardware watchdog reset
 * the chip. */
void mac_controller_init(mac_controller *controller, uint32_t now_us, uint8_t watchdog_reset);

/* One received byte at time now_us. */
void mac_controller_receive(mac_controller *controller, uint8_t byte, uint32_t now_us);

/* The e-stop input as read from the pin (1 = pressed, after the active-level setting). */
void mac_controller_set_estop(mac_controller *controller, uint8_t pressed, uint32_t now_us);

/* Run the command watchdog and queue STATUS when due. Call every pass of the main loop. */
void mac_controller_tick(mac_controller *controller, uint32_t now_us);

/* Next byte to transmit; returns 0 when nothing is queued. */
int mac_controller_next_tx(mac_controller *controller, uint8_t *byte);

/* 1 if the CONFIG values are valid (docs/protocol.md, CONFIG). */
int mac_config_valid(const mac_config *config);

/* Frame period in microseconds for the configured frame rate. */
uint32_t mac_config_period_us(const mac_config *config);

void mac_config_defaults(mac_config *config);

#endif
