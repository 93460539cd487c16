/* The board's state machine (docs/protocol.md, section 6). */
#include "controller.h"

void mac_config_defaults(mac_config *config) {
    config->steering_min_us = 1000;
    config->steering_neutral_us = 1500;
    config->steering_max_us = 2000;
    config->throttle_min_us = 1000;
    config->throttle_neutral_us = 1500;
    config->throttle_max_us = 2000;
    config->frame_rate_centihz = 6000;
    config->watchdog_ms = 100;
    config->status_period_ms = 20;
    config->flags = 0;
}

uint32_t mac_config_period_us(const mac_config *config) {
    return 100000000UL / config->frame_rate_centihz;
}

static int channel_valid(uint16_t min_us, uint16_t neutral_us, uint16_t max_us) {
    return min_us >= 500 && min_us <= neutral_us && neutral_us <= max_us && max_us <= 2500 &&
           min_us < max_us;
}

int mac_config_valid(const mac_config *config) {
    if (!channel_valid(config->steering_min_us, config->steering_neutral_us,
                       config->steering_max_us) ||
        !channel_valid(config->throttle_min_us, config->throttle_neutral_us,
                       config->throttle_max_us)) {
        return 0;
    }
    if (config->frame_rate_centihz < 4000 || config->frame_rate_centihz > 40000) {
        return 0;
    }
    uint32_t period_us = mac_config_period_us(config);
    if (config->steering_max_us >= period_us || config->throttle_max_us >= period_us) {
        return 0;
    }
    return config->watchdog_ms >= 20 && config->watchdog_ms <= 1000 &&
           config->status_period_ms >= 10 && config->status_period_ms <= 1000;
}

static void go_neutral(mac_controller *controller, uint8_t reason) {
    controller->armed = 0;
    controller->failsafe_reason = reason;
    controller->steering_us = controller->config.steering_neutral_us;
    controller->throttle_us = controller->config.throttle_neutral_us;
}

static void advance_time(mac_controller *controller, uint32_t now_us) {
    uint32_t elapsed = now_us - controller->last_time_us;
    controller->last_time_us = now_us;
    controller->uptime_remainder_us += elapsed;
    /* Subtraction, not division: the board calls this every few microseconds, and a 32-bit
     * division costs the ATmega328P hundreds of cycles. */
    while (controller->uptime_remainder_us >= 1000u) {
        controller->uptime_remainder_us -= 1000u;
        controller->uptime_ms++;
    }
}

static void queue_frame(mac_controller *controller, uint8_t type, const uint8_t *payload,
                        uint8_t payload_length) {
    uint8_t wire[MAC_MAX_WIRE];
    size_t length = mac_encode_frame(type, controller->tx_sequence, payload, payload_length, wire);
    if (length > (size_t)(MAC_TX_BUFFER - controller->tx_count)) {
        controller->tx_dropped++; /* the host is not reading: drop whole frames */
        return;
    }
    controller->tx_sequence++;
    for (size_t i = 0; i < length; i++) {
        uint8_t tail = (uint8_t)(((unsigned)controller->tx_head + controller->tx_count) % MAC_TX_BUFFER);
        controller->tx[tail] = wire[i];
        controller->tx_count++;
    }
}

int mac_controller_next_tx(mac_controller *controller, uint8_t *byte) {
    if (controller->tx_count == 0) {
        return 0;
    }
    *byte = controller->tx[controller->tx_head];
    controller->tx_head = (uint8_t)((controller->tx_head + 1u) % MAC_TX_BUFFER);
    controller->tx_count--;
    return 1;
}

void mac_controller_init(mac_controller *controller, uint32_t now_us, uint8_t watchdog_reset) {
    mac_decoder_init(&controller->decoder);
    mac_config_defaults(&controller->config);
    controller->configured = 0;
    controller->estop_input = 0;
    controller->watchdog_reset = watchdog_reset ? 1u : 0u;
    controller->have_sequence = 0;
    controller->last_sequence = 0;
    controller->tx_sequence = 0;
    controller->boot_us = now_us;
    controller->last_command_us = now_us;
    controller->next_status_us = now_us;
    controller->last_time_us = now_us;
    controller->uptime_ms = 0;
    controller->uptime_remainder_us = 0;
    controller->good_frames = 0;
    controller->sequence_gaps = 0;
    controller->rejected_frames = 0;
    controller->tx_dropped = 0;
    controller->tx_head = 0;
    controller->tx_count = 0;
    go_neutral(controller, MAC_FAILSAFE_BOOT);
}

static uint16_t clamp(uint16_t value, uint16_t low, uint16_t high) {
    return value < low ? low : (value > high ? high : value);
}

static void apply_config(mac_controller *controller, const mac_frame *frame) {
    const uint8_t *p = frame->payload;
    mac_config config;
    config.steering_min_us = mac_get_u16(&p[0]);
    config.steering_neutral_us = mac_get_u16(&p[2]);
    config.steering_max_us = mac_get_u16(&p[4]);
    config.throttle_min_us = mac_get_u16(&p[6]);
    config.throttle_neutral_us = mac_get_u16(&p[8]);
    config.throttle_max_us = mac_get_u16(&p[10]);
    config.frame_rate_centihz = mac_get_u16(&p[12]);
    config.watchdog_ms = mac_get_u16(&p[14]);
    config.status_period_ms = mac_get_u16(&p[16]);
    config.flags = p[18];
    if (!mac_config_valid(&config)) {
        controller->rejected_frames++;
        return;
    }
    controller->config = config;
    controller->configured = 1;
    controller->have_sequence = 1;
    controller->last_sequence = frame->sequence;
    controller->good_frames++;
    go_neutral(controller, MAC_FAILSAFE_CONFIG);
}

static void apply_command(mac_controller *controller, const mac_frame *frame, uint32_t now_us) {
    const uint8_t *p = frame->payload;
    uint8_t flags = p[4];
    controller->last_command_us = now_us;
    if ((flags & MAC_COMMAND_ARMED) && !(flags & MAC_COMMAND_ESTOP) && !controller->estop_input) {
        const mac_config *config = &controller->config;
        controller->armed = 1;
        controller->failsafe_reason = MAC_FAILSAFE_NONE;
        controller->steering_us =
            clamp(mac_get_u16(&p[0]), config->steering_min_us, config->steering_max_us);
        controller->throttle_us =
            clamp(mac_get_u16(&p[2]), config->throttle_min_us, config->throttle_max_us);
    } else {
        go_neutral(controller,
                   controller->estop_input ? MAC_FAILSAFE_ESTOP_INPUT : MAC_FAILSAFE_NONE);
    }
}

static void handle_frame(mac_controller *controller, const mac_frame *frame, uint32_t now_us) {
    if (frame->type == MAC_CONFIG) {
        apply_config(controller, frame);
        return;
    }
    if (frame->type != MAC_COMMAND && frame->type != MAC_PING) {
        controller->rejected_frames++; /* a board-to-host type: not for us */
        return;
    }
    if (controller->have_sequence) {
        uint16_t ahead = (uint16_t)(frame->sequence - controller->last_sequence);
        if (ahead == 0 || ahead >= 0x8000u) {
            controller->rejected_frames++; /* duplicate or delayed */
            return;
        }
        controller->sequence_gaps += (uint32_t)(ahead - 1u);
    }
    controller->have_sequence = 1;
    controller->last_sequence = frame->sequence;
    controller->good_frames++;
    if (frame->type == MAC_COMMAND) {
        apply_command(controller, frame, now_us);
    } else {
        uint8_t payload[MAC_PONG_SIZE];
        for (uint8_t i = 0; i < 4; i++) {
            payload[i] = frame->payload[i];
        }
        mac_put_u32(&payload[4], now_us - controller->boot_us);
        queue_frame(controller, MAC_PONG, payload, MAC_PONG_SIZE);
    }
}

void mac_controller_receive(mac_controller *controller, uint8_t byte, uint32_t now_us) {
    mac_frame frame;
    advance_time(controller, now_us);
    mac_decoder_counters before = controller->decoder.counters;
    if (mac_decoder_push(&controller->decoder, byte, &frame)) {
        handle_frame(controller, &frame, now_us);
        return;
    }
    const mac_decoder_counters *after = &controller->decoder.counters;
    controller->rejected_frames += (after->framing_errors - before.framing_errors) +
                                   (after->version_errors - before.version_errors) +
                                   (after->type_errors - before.type_errors) +
                                   (after->length_errors - before.length_errors);
}

void mac_controller_set_estop(mac_controller *controller, uint8_t pressed, uint32_t now_us) {
    advance_time(controller, now_us);
    controller->estop_input = pressed ? 1u : 0u;
    if (controller->estop_input) {
        go_neutral(controller, MAC_FAILSAFE_ESTOP_INPUT);
    }
}

static void queue_status(mac_controller *controller) {
    uint8_t payload[MAC_STATUS_SIZE];
    uint8_t flags = 0;
    if (controller->failsafe_reason != MAC_FAILSAFE_NONE) {
        flags |= MAC_STATUS_FAILSAFE;
    }
    if (controller->armed) {
        flags |= MAC_STATUS_ARMED;
    }
    if (controller->estop_input) {
        flags |= MAC_STATUS_ESTOP_INPUT;
    }
    if (controller->configured) {
        flags |= MAC_STATUS_CONFIGURED;
    }
    if (controller->watchdog_reset) {
        flags |= MAC_STATUS_WATCHDOG_RESET;
    }
    mac_put_u16(&payload[0], controller->steering_us);
    mac_put_u16(&payload[2], controller->throttle_us);
    payload[4] = flags;
    payload[5] = controller->failsafe_reason;
    mac_put_u32(&payload[6], controller->good_frames);
    mac_put_u32(&payload[10], controller->decoder.counters.crc_errors);
    mac_put_u32(&payload[14], controller->sequence_gaps);
    mac_put_u32(&payload[18], controller->rejected_frames);
    mac_put_u16(&payload[22], controller->last_sequence);
    mac_put_u32(&payload[24], controller->uptime_ms);
    payload[28] = MAC_FIRMWARE_MAJOR;
    payload[29] = MAC_FIRMWARE_MINOR;
    payload[30] = MAC_FIRMWARE_PATCH;
    queue_frame(controller, MAC_STATUS, payload, MAC_STATUS_SIZE);
}

void mac_controller_tick(mac_controller *controller, uint32_t now_us) {
    advance_time(controller, now_us);
    uint32_t timeout_us = (uint32_t)controller->config.watchdog_ms * 1000u;
    if (controller->armed && now_us - controller->last_command_us >= timeout_us) {
        go_neutral(controller, MAC_FAILSAFE_TIMEOUT);
    }
    if ((int32_t)(now_us - controller->next_status_us) >= 0) {
        uint32_t period_us = (uint32_t)controller->config.status_period_ms * 1000u;
        queue_status(controller);
        controller->next_status_us += period_us;
        if ((int32_t)(now_us - controller->next_status_us) >= 0) {
            controller->next_status_us = now_us + period_us; /* late: no burst to catch up */
        }
    }
}
