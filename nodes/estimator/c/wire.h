/* wire.h: the soc-hil wire protocol (README "Wire protocol", docs/protocol.md) for a C peer.
 *
 * Decoders accept any valid msgpack encoding of a message map, with the rules of the Python
 * decoder (codec/messages.py): schema version v = 1, the expected type tag, every field present
 * (level defaults to "pack"), numbers finite and in range, integers unsigned 64-bit, strings
 * printable ASCII of at most 128 characters, unknown keys ignored, nothing after the map, at
 * most 1024 bytes. The encoder writes the canonical form (numbers at fixed offsets).
 */
#ifndef SOC_HIL_WIRE_H
#define SOC_HIL_WIRE_H

#include <stddef.h>
#include <stdint.h>

#define WIRE_MAX_PAYLOAD 1024
#define WIRE_MAX_STR 128

typedef struct {
    uint64_t seq;
    double time_s;
    double current_A; /* + = discharge */
    double voltage_V;
    double temperature_C;
} wire_measurement;

typedef struct {
    uint64_t seq;
    char event[WIRE_MAX_STR + 1]; /* "start" | "end" */
    char run_id[WIRE_MAX_STR + 1];
    char dataset[WIRE_MAX_STR + 1];
    uint64_t samples;
    double sample_period_s;
    double initial_soc;
    char level[WIRE_MAX_STR + 1]; /* "pack" | "cell" */
} wire_run;

/* 0 on success; else -1 and a message naming the bad field in err (err_len bytes). */
int wire_decode_measurement(const uint8_t *data, size_t len, wire_measurement *out,
                            char *err, size_t err_len);
int wire_decode_run(const uint8_t *data, size_t len, wire_run *out, char *err, size_t err_len);

/* The canonical estimate message into out (at least WIRE_MAX_PAYLOAD bytes): its length, or 0
 * when a field is out of range (model empty, not printable ASCII or longer than 128). */
size_t wire_encode_estimate(uint64_t seq, double time_s, double soc, const char *model,
                            double compute_us, uint8_t *out);

#endif /* SOC_HIL_WIRE_H */
