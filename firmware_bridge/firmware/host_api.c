/* Host-side entry points for tests (ctypes): the same decoder and controller as the board,
 * behind opaque handles so the caller needs no struct layouts. Not built for the AVR. */
#include <stdlib.h>

#include "controller.h"

void *mac_host_decoder_new(void) {
    mac_decoder *decoder = malloc(sizeof *decoder);
    if (decoder != NULL) {
        mac_decoder_init(decoder);
    }
    return decoder;
}

void mac_host_free(void *handle) { free(handle); }

/* Feed bytes; write each decoded frame to `out` as type, sequence (u16 LE), payload length,
 * payload. Returns the bytes written, or -1 if `out` was too small. */
long mac_host_decoder_feed(void *handle, const uint8_t *data, size_t length, uint8_t *out,
                           size_t capacity) {
    mac_decoder *decoder = handle;
    mac_frame frame;
    size_t written = 0;
    for (size_t i = 0; i < length; i++) {
        if (mac_decoder_push(decoder, data[i], &frame)) {
            size_t record = 4u + frame.payload_length;
            if (written + record > capacity) {
                return -1;
            }
            out[written] = frame.type;
            mac_put_u16(&out[written + 1], frame.sequence);
            out[written + 3] = frame.payload_length;
            for (size_t j = 0; j < frame.payload_length; j++) {
                out[written + 4 + j] = frame.payload[j];
            }
            written += record;
        }
    }
    return (long)written;
}

/* frames, framing, crc, version, type, length */
void mac_host_decoder_counters(void *handle, uint32_t out[6]) {
    const mac_decoder_counters *counters = &((mac_decoder *)handle)->counters;
    out[0] = counters->frames;
    out[1] = counters->framing_errors;
    out[2] = counters->crc_errors;
    out[3] = counters->version_errors;
    out[4] = counters->type_errors;
    out[5] = counters->length_errors;
}

size_t mac_host_encode_frame(uint8_t type, uint16_t sequence, const uint8_t *payload,
                             size_t payload_length, uint8_t *out) {
    return mac_encode_frame(type, sequence, payload, payload_length, out);
}

uint16_t mac_host_crc16(const uint8_t *data, size_t length) { return mac_crc16(data, length); }

void *mac_host_controller_new(uint32_t now_us, uint8_t watchdog_reset) {
    mac_controller *controller = malloc(sizeof *controller);
    if (controller != NULL) {
        mac_controller_init(controller, now_us, watchdog_reset);
    }
    return controller;
}

void mac_host_controller_receive(void *handle, const uint8_t *data, size_t length,
                                 uint32_t now_us) {
    for (size_t i = 0; i < length; i++) {
        mac_controller_receive(handle, data[i], now_us);
    }
}

void mac_host_controller_tick(void *handle, uint32_t now_us) {
    mac_controller_tick(handle, now_us);
}

void mac_host_controller_set_estop(void *handle, uint8_t pressed, uint32_t now_us) {
    mac_controller_set_estop(handle, pressed, now_us);
}

/* Drain the transmit queue into `out`; returns the bytes written. */
size_t mac_host_controller_take_tx(void *handle, uint8_t *out, size_t capacity) {
    size_t written = 0;
    uint8_t byte;
    while (written < capacity && mac_controller_next_tx(handle, &byte)) {
        out[written++] = byte;
    }
    return written;
}

/* steering_us, throttle_us, armed, failsafe_reason */
void mac_host_controller_outputs(void *handle, uint16_t out[4]) {
    const mac_controller *controller = handle;
    out[0] = controller->steering_us;
    out[1] = controller->throttle_us;
    out[2] = controller->armed;
    out[3] = controller->failsafe_reason;
}
