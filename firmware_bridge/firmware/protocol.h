/* MAC serial protocol version 1: framing, CRC, messages (docs/protocol.md).
 *
 * Plain C99 with no hardware access: the board and the host-side tests build the same file.
 * Every multi-byte field is little-endian and is assembled byte by byte.
 */
#ifndef MAC_PROTOCOL_H
#define MAC_PROTOCOL_H

#include <stddef.h>
#include <stdint.h>

#define MAC_PROTOCOL_VERSION 1u

#define MAC_HEADER_SIZE 4u       /* version, type, sequence u16 */
#define MAC_CRC_SIZE 2u
#define MAC_MIN_FRAME (MAC_HEADER_SIZE + MAC_CRC_SIZE)
#define MAC_MAX_FRAME 64u
#define MAC_MAX_PAYLOAD (MAC_MAX_FRAME - MAC_MIN_FRAME)
#define MAC_MAX_ENCODED (MAC_MAX_FRAME + 1u) /* COBS adds 1 byte per 254 */
#define MAC_MAX_WIRE (MAC_MAX_ENCODED + 2u)  /* plus the two 0x00 delimiters */

enum mac_message_type {
    MAC_COMMAND = 0x01,
    MAC_CONFIG = 0x02,
    MAC_PING = 0x03,
    MAC_STATUS = 0x81,
    MAC_PONG = 0x82
};

#define MAC_COMMAND_SIZE 5u
#define MAC_CONFIG_SIZE 19u
#define MAC_PING_SIZE 4u
#define MAC_STATUS_SIZE 31u
#define MAC_PONG_SIZE 8u

/* COMMAND flags */
#define MAC_COMMAND_ARMED 0x01u
#define MAC_COMMAND_ESTOP 0x02u
/* CONFIG flags */
#define MAC_CONFIG_ESTOP_ACTIVE_HIGH 0x01u
/* STATUS flags */
#define MAC_STATUS_FAILSAFE 0x01u
#define MAC_STATUS_ARMED 0x02u
#define MAC_STATUS_ESTOP_INPUT 0x04u
#define MAC_STATUS_CONFIGURED 0x08u
#define MAC_STATUS_WATCHDOG_RESET 0x10u

/* Payload length of a known type, or -1. */
int mac_payload_size(uint8_t type);

/* CRC-16/XMODEM: poly 0x1021, init 0, check value 0x31C3 over "123456789". */
uint16_t mac_crc16(const uint8_t *data, size_t length);

/* COBS-encode `length` bytes (length <= MAC_MAX_FRAME); returns the encoded size. */
size_t mac_cobs_encode(const uint8_t *data, size_t length, uint8_t *out);

/* Encode one frame for the wire: 0x00, COBS(frame), 0x00. `out` holds MAC_MAX_WIRE bytes.
 * Returns the number of bytes written, or 0 if the payload is too long. */
size_t mac_encode_frame(uint8_t type, uint16_t sequence, const uint8_t *payload,
                        size_t payload_length, uint8_t *out);

typedef struct {
    uint8_t type;
    uint16_t sequence;
    uint8_t payload_length;
    uint8_t payload[MAC_MAX_PAYLOAD];
} mac_frame;

typedef struct {
    uint32_t frames;
    uint32_t framing_errors;
    uint32_t crc_errors;
    uint32_t version_errors;
    uint32_t type_errors;
    uint32_t length_errors;
} mac_decoder_counters;

typedef struct {
    uint8_t encoded[MAC_MAX_ENCODED];
    uint8_t length;
    uint8_t overlong; /* this run passed MAC_MAX_ENCODED: discard until the next 0x00 */
    mac_decoder_counters counters;
} mac_decoder;

void mac_decoder_init(mac_decoder *decoder);

/* Feed one byte. Returns 1 and fills `frame` when the byte completes a decoded frame
 * (CRC, version, type and length all check out), else 0. Never fails. */
int mac_decoder_push(mac_decoder *decoder, uint8_t byte, mac_frame *frame);

/* Little-endian field access. */
static inline uint16_t mac_get_u16(const uint8_t *p) {
    return (uint16_t)((uint16_t)p[0] | ((uint16_t)p[1] << 8));
}
static inline uint32_t mac_get_u32(const uint8_t *p) {
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) |
           ((uint32_t)p[3] << 24);
}
static inline void mac_put_u16(uint8_t *p, uint16_t value) {
    p[0] = (uint8_t)(value & 0xFFu);
    p[1] = (uint8_t)(value >> 8);
}
static inline void mac_put_u32(uint8_t *p, uint32_t value) {
    p[0] = (uint8_t)(value & 0xFFu);
    p[1] = (uint8_t)((value >> 8) & 0xFFu);
    p[2] = (uint8_t)((value >> 16) & 0xFFu);
    p[3] = (uint8_t)(value >> 24);
}

#endif
