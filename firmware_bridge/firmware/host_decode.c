/* Host test driver: feed stdin through the board's decoder byte by byte. For each decoded
 * frame write type, sequence (u16 LE), payload length and payload to stdout; at the end
 * write the counters to stderr as one line. The same bytes also go through a controller
 * (87 us apart, one byte time at 115200 baud) so the sanitizers watch the whole board
 * logic. Built with ASan and UBSan by `make host-decode` for benchmarks/fuzz_protocol.py.
 * Not built for the AVR. */
#include <stdio.h>

#include "controller.h"

int main(void) {
    static uint8_t input[1 << 16];
    mac_decoder decoder;
    mac_frame frame;
    static mac_controller controller;
    uint32_t now_us = 0xFFF00000u; /* the u32 clock wraps during a long run */
    mac_decoder_init(&decoder);
    mac_controller_init(&controller, now_us, 0);
    size_t length;
    while ((length = fread(input, 1, sizeof input, stdin)) > 0) {
        for (size_t i = 0; i < length; i++) {
            uint8_t ignored;
            now_us += 87u;
            mac_controller_receive(&controller, input[i], now_us);
            mac_controller_set_estop(&controller, (uint8_t)((now_us >> 20) & 1u), now_us);
            mac_controller_tick(&controller, now_us);
            while (mac_controller_next_tx(&controller, &ignored)) {
            }
            if (mac_decoder_push(&decoder, input[i], &frame)) {
                uint8_t header[4] = {frame.type, (uint8_t)(frame.sequence & 0xFFu),
                                     (uint8_t)(frame.sequence >> 8), frame.payload_length};
                fwrite(header, 1, sizeof header, stdout);
                fwrite(frame.payload, 1, frame.payload_length, stdout);
            }
        }
    }
    const mac_decoder_counters *c = &decoder.counters;
    fprintf(stderr,
            "frames=%lu framing_errors=%lu crc_errors=%lu version_errors=%lu "
            "type_errors=%lu length_errors=%lu\n",
            (unsigned long)c->frames, (unsigned long)c->framing_errors,
            (unsigned long)c->crc_errors, (unsigned long)c->version_errors,
            (unsigned long)c->type_errors, (unsigned long)c->length_errors);
    return ferror(stdout) ? 1 : 0;
}
