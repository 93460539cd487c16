/* MAC serial protocol version 1 (docs/protocol.md, sections 3-5). */
#include "protocol.h"

int mac_payload_size(uint8_t type) {
    switch (type) {
    case MAC_COMMAND:
        return MAC_COMMAND_SIZE;
    case MAC_CONFIG:
        return MAC_CONFIG_SIZE;
    case MAC_PING:
        return MAC_PING_SIZE;
    case MAC_STATUS:
        return MAC_STATUS_SIZE;
    case MAC_PONG:
        return MAC_PONG_SIZE;
    default:
        return -1;
    }
}

uint16_t mac_crc16(const uint8_t *data, size_t length) {
    uint16_t crc = 0;
    for (size_t i = 0; i < length; i++) {
        crc = (uint16_t)(crc ^ ((unsigned)data[i] << 8));
        for (uint8_t bit = 0; bit < 8; bit++) {
            unsigned shifted = (unsigned)crc << 1;
            crc = (uint16_t)((crc & 0x8000u) ? (shifted ^ 0x1021u) : shifted);
        }
    }
    return crc;
}

size_t mac_cobs_encode(const uint8_t *data, size_t length, uint8_t *out) {
    size_t code_index = 0;
    size_t write = 1;
    uint8_t code = 1;
    for (size_t i = 0; i < length; i++) {
        if (data[i] == 0) {
            out[code_index] = code;
            code_index = write++;
            code = 1;
        } else {
            out[write++] = data[i];
            code++;
            if (code == 0xFF) {
                out[code_index] = code;
                code_index = write++;
                code = 1;
            }
        }
    }
    out[code_index] = code;
    return write;
}

size_t mac_encode_frame(uint8_t type, uint16_t sequence, const uint8_t *payload,
                        size_t payload_length, uint8_t *out) {
    uint8_t frame[MAC_MAX_FRAME];
    if (payload_length > MAC_MAX_PAYLOAD) {
        return 0;
    }
    frame[0] = MAC_PROTOCOL_VERSION;
    frame[1] = type;
    mac_put_u16(&frame[2], sequence);
    for (size_t i = 0; i < payload_length; i++) {
        frame[MAC_HEADER_SIZE + i] = payload[i];
    }
    size_t body = MAC_HEADER_SIZE + payload_length;
    mac_put_u16(&frame[body], mac_crc16(frame, body));
    out[0] = 0;
    size_t encoded = mac_cobs_encode(frame, body + MAC_CRC_SIZE, &out[1]);
    out[1 + encoded] = 0;
    return encoded + 2;
}

void mac_decoder_init(mac_decoder *decoder) {
    decoder->length = 0;
    decoder->overlong = 0;
    decoder->counters.frames = 0;
    decoder->counters.framing_errors = 0;
    decoder->counters.crc_errors = 0;
    decoder->counters.version_errors = 0;
    decoder->counters.type_errors = 0;
    decoder->counters.length_errors = 0;
}

/* COBS-decode a run without delimiters; returns the decoded length or -1. */
static int cobs_decode(const uint8_t *in, size_t length, uint8_t *out) {
    size_t read = 0;
    size_t write = 0;
    while (read < length) {
        uint8_t code = in[read++];
        if (code == 0 || read + (size_t)(code - 1) > length) {
            return -1;
        }
        for (uint8_t i = 1; i < code; i++) {
            out[write++] = in[read++];
        }
        if (code != 0xFF && read < length) {
            out[write++] = 0;
        }
    }
    return (int)write;
}

static int check_run(mac_decoder *decoder, mac_frame *frame) {
    uint8_t decoded[MAC_MAX_ENCODED];
    int length = cobs_decode(decoder->encoded, decoder->length, decoded);
    if (length < (int)MAC_MIN_FRAME) {
        decoder->counters.framing_errors++;
        return 0;
    }
    size_t body = (size_t)length - MAC_CRC_SIZE;
    if (mac_crc16(decoded, body) != mac_get_u16(&decoded[body])) {
        decoder->counters.crc_errors++;
        return 0;
    }
    if (decoded[0] != MAC_PROTOCOL_VERSION) {
        decoder->counters.version_errors++;
        return 0;
    }
    int expected = mac_payload_size(decoded[1]);
    if (expected < 0) {
        decoder->counters.type_errors++;
        return 0;
    }
    size_t payload_length = body - MAC_HEADER_SIZE;
    if (payload_length != (size_t)expected) {
        decoder->counters.length_errors++;
        return 0;
    }
    frame->type = decoded[1];
    frame->sequence = mac_get_u16(&decoded[2]);
    frame->payload_length = (uint8_t)payload_length;
    for (size_t i = 0; i < payload_length; i++) {
        frame->payload[i] = decoded[MAC_HEADER_SIZE + i];
    }
    decoder->counters.frames++;
    return 1;
}

int mac_decoder_push(mac_decoder *decoder, uint8_t byte, mac_frame *frame) {
    if (byte != 0) {
        if (decoder->overlong) {
            return 0;
        }
        if (decoder->length >= MAC_MAX_ENCODED) {
            decoder->overlong = 1;
            decoder->length = 0;
            return 0;
        }
        decoder->encoded[decoder->length++] = byte;
        return 0;
    }
    int accepted = 0;
    if (decoder->overlong) {
        decoder->counters.framing_errors++;
    } else if (decoder->length > 0) {
        accepted = check_run(decoder, frame);
    }
    decoder->length = 0;
    decoder->overlong = 0;
    return accepted;
}
