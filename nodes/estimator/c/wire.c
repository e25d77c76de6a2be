/* wire.c: msgpack decoding of measurement and run messages, canonical estimate encoding.
 * The acceptance rules are those of codec/messages.py (see wire.h). */
#include "wire.h"

#include <math.h>
#include <stdio.h>
#include <string.h>

typedef enum { T_NIL, T_BOOL, T_UINT, T_NINT, T_FLOAT, T_STR, T_BIN, T_ARRAY, T_MAP, T_EXT } mp_type;

typedef struct {
    mp_type t;
    uint64_t u;       /* T_UINT */
    int64_t i;        /* T_NINT (negative) */
    double f;         /* T_FLOAT */
    const uint8_t *s; /* T_STR, T_BIN, T_EXT payload */
    uint32_t n;       /* length, or element count of T_ARRAY / T_MAP */
    int8_t ext_type;
} mp_obj;

typedef struct {
    const uint8_t *p, *end;
} reader;

/* deeper nesting than a 1024-byte payload allows for a valid message */
#define MAX_DEPTH 1100

static int have(const reader *r, size_t k) { return (size_t)(r->end - r->p) >= k; }

static uint64_t be(const uint8_t *p, int k)
{
    uint64_t v = 0;
    int j;
    for (j = 0; j < k; j++) v = (v << 8) | p[j];
    return v;
}

static int take(reader *r, size_t k, const uint8_t **at)
{
    if (!have(r, k)) return -1;
    *at = r->p;
    r->p += k;
    return 0;
}

/* strict UTF-8 (as Python's decoder): no overlongs, no surrogates, at most U+10FFFF */
static int utf8_ok(const uint8_t *s, uint32_t n)
{
    uint32_t i = 0;
    while (i < n) {
        uint8_t c = s[i];
        uint32_t need, cp, j;
        if (c < 0x80) { i++; continue; }
        if (c >= 0xc2 && c <= 0xdf) { need = 1; cp = c & 0x1f; }
        else if (c >= 0xe0 && c <= 0xef) { need = 2; cp = c & 0x0f; }
        else if (c >= 0xf0 && c <= 0xf4) { need = 3; cp = c & 0x07; }
        else return 0;
        if (i + need >= n) return 0; /* truncated sequence */
        for (j = 1; j <= need; j++) {
            if ((s[i + j] & 0xc0) != 0x80) return 0;
            cp = (cp << 6) | (s[i + j] & 0x3f);
        }
        if ((need == 2 && cp < 0x800) || (need == 3 && cp < 0x10000) || cp > 0x10ffff
            || (cp >= 0xd800 && cp <= 0xdfff))
            return 0;
        i += need + 1;
    }
    return 1;
}

static int read_obj(reader *r, mp_obj *o)
{
    const uint8_t *at;
    uint8_t b;
    uint32_t len = 0;
    int lenk = 0;
    if (take(r, 1, &at)) return -1;
    b = *at;
    memset(o, 0, sizeof *o);
    if (b <= 0x7f) { o->t = T_UINT; o->u = b; return 0; }
    if (b >= 0xe0) { o->t = T_NINT; o->i = (int8_t)b; return 0; }
    if ((b & 0xf0) == 0x80) { o->t = T_MAP; o->n = b & 0x0f; return 0; }
    if ((b & 0xf0) == 0x90) { o->t = T_ARRAY; o->n = b & 0x0f; return 0; }
    if ((b & 0xe0) == 0xa0) { o->t = T_STR; len = b & 0x1f; goto payload; }
    switch (b) {
    case 0xc0: o->t = T_NIL; return 0;
    case 0xc2: case 0xc3: o->t = T_BOOL; o->u = b & 1; return 0;
    case 0xc4: case 0xc5: case 0xc6:
        o->t = T_BIN; lenk = 1 << (b - 0xc4); break;
    case 0xc7: case 0xc8: case 0xc9:
        o->t = T_EXT; lenk = 1 << (b - 0xc7); break;
    case 0xca: {
        union { uint32_t u; float f; } c;
        if (take(r, 4, &at)) return -1;
        c.u = (uint32_t)be(at, 4);
        o->t = T_FLOAT; o->f = (double)c.f; return 0;
    }
    case 0xcb: {
        union { uint64_t u; double f; } c;
        if (take(r, 8, &at)) return -1;
        c.u = be(at, 8);
        o->t = T_FLOAT; o->f = c.f; return 0;
    }
    case 0xcc: case 0xcd: case 0xce: case 0xcf: {
        int k = 1 << (b - 0xcc);
        if (take(r, (size_t)k, &at)) return -1;
        o->t = T_UINT; o->u = be(at, k); return 0;
    }
    case 0xd0: case 0xd1: case 0xd2: case 0xd3: {
        int k = 1 << (b - 0xd0);
        uint64_t v;
        int64_t sv;
        if (take(r, (size_t)k, &at)) return -1;
        v = be(at, k);
        if (k < 8 && (v >> (8 * k - 1))) v |= ~((UINT64_C(1) << (8 * k)) - 1); /* sign-extend */
        memcpy(&sv, &v, sizeof sv);
        if (sv >= 0) { o->t = T_UINT; o->u = (uint64_t)sv; }
        else { o->t = T_NINT; o->i = sv; }
        return 0;
    }
    case 0xd4: case 0xd5: case 0xd6: case 0xd7: case 0xd8:
        o->t = T_EXT; len = 1u << (b - 0xd4);
        if (take(r, 1, &at)) return -1;
        o->ext_type = (int8_t)*at;
        goto payload;
    case 0xd9: case 0xda: case 0xdb:
        o->t = T_STR; lenk = 1 << (b - 0xd9); break;
    case 0xdc: case 0xdd:
        if (take(r, (size_t)(2 << (b - 0xdc)), &at)) return -1;
        o->t = T_ARRAY; o->n = (uint32_t)be(at, 2 << (b - 0xdc)); return 0;
    case 0xde: case 0xdf:
        if (take(r, (size_t)(2 << (b - 0xde)), &at)) return -1;
        o->t = T_MAP; o->n = (uint32_t)be(at, 2 << (b - 0xde)); return 0;
    default: return -1; /* 0xc1: never used */
    }
    if (take(r, (size_t)lenk, &at)) return -1;
    len = (uint32_t)be(at, lenk);
    if (o->t == T_EXT) {
        if (take(r, 1, &at)) return -1;
        o->ext_type = (int8_t)*at;
    }
payload:
    if (take(r, len, &at)) return -1;
    o->s = at;
    o->n = len;
    if (o->t == T_STR && !utf8_ok(o->s, o->n)) return -1;
    if (o->t == T_EXT && o->ext_type == -1) { /* msgpack's timestamp: 32, 64 or 96 bits */
        uint64_t ns;
        if (len == 8) ns = be(at, 8) >> 34;
        else if (len == 12) ns = be(at, 4);
        else if (len == 4) ns = 0;
        else return -1;
        if (ns > 999999999u) return -1;
    }
    return 0;
}

/* skip the contents of a container just read (its elements; map keys must be str or bin) */
static int skip_contents(reader *r, const mp_obj *o, int depth)
{
    uint32_t k;
    mp_obj e;
    if (depth > MAX_DEPTH) return -1;
    if (o->t == T_ARRAY) {
        for (k = 0; k < o->n; k++) {
            if (read_obj(r, &e)) return -1;
            if ((e.t == T_ARRAY || e.t == T_MAP) && skip_contents(r, &e, depth + 1)) return -1;
        }
    } else if (o->t == T_MAP) {
        for (k = 0; k < o->n; k++) {
            if (read_obj(r, &e) || (e.t != T_STR && e.t != T_BIN)) return -1;
            if (read_obj(r, &e)) return -1;
            if ((e.t == T_ARRAY || e.t == T_MAP) && skip_contents(r, &e, depth + 1)) return -1;
        }
    }
    return 0;
}

#define MAX_FIELDS 8

typedef struct {
    const char *name;
    mp_obj value;
    int present;
} field;

/* the top map: every field of `names` found is stored (the last one wins, as in a dict) */
static int read_map(const uint8_t *data, size_t len, field *fields, int n_fields, char *err,
                    size_t err_len)
{
    reader r = {data, data + len};
    mp_obj top, key, value;
    uint32_t k;
    int f;
    if (len > WIRE_MAX_PAYLOAD) {
        snprintf(err, err_len, "payload of %zu bytes exceeds %d", len, WIRE_MAX_PAYLOAD);
        return -1;
    }
    if (read_obj(&r, &top)) goto malformed;
    if (top.t != T_MAP) {
        if ((top.t == T_ARRAY && skip_contents(&r, &top, 1)) || r.p != r.end) goto malformed;
        snprintf(err, err_len, "expected a msgpack map");
        return -1;
    }
    for (k = 0; k < top.n; k++) {
        /* a message's own keys are str (nested maps, as msgpack's strict_map_key: str or bin) */
        if (read_obj(&r, &key) || key.t != T_STR) goto malformed;
        if (read_obj(&r, &value)) goto malformed;
        if ((value.t == T_ARRAY || value.t == T_MAP) && skip_contents(&r, &value, 2))
            goto malformed;
        for (f = 0; f < n_fields; f++) {
            if (strlen(fields[f].name) == key.n && !memcmp(fields[f].name, key.s, key.n)) {
                fields[f].value = value;
                fields[f].present = 1;
            }
        }
    }
    if (r.p != r.end) goto malformed;
    return 0;
malformed:
    snprintf(err, err_len, "malformed msgpack");
    return -1;
}

static int get_number(const field *f, double lo, double hi, double *out, char *err,
                      size_t err_len)
{
    double v;
    if (f->value.t == T_FLOAT) v = f->value.f;
    else if (f->value.t == T_UINT) v = (double)f->value.u;
    else if (f->value.t == T_NINT) v = (double)f->value.i;
    else {
        snprintf(err, err_len, "bad `%s`: expected a finite number", f->name);
        return -1;
    }
    if (!isfinite(v)) {
        snprintf(err, err_len, "bad `%s`: expected a finite number", f->name);
        return -1;
    }
    if (!(lo <= v && v <= hi)) {
        snprintf(err, err_len, "bad `%s`: %g outside [%g, %g]", f->name, v, lo, hi);
        return -1;
    }
    *out = v;
    return 0;
}

static int get_uint(const field *f, uint64_t *out, char *err, size_t err_len)
{
    if (f->value.t == T_UINT) {
        *out = f->value.u;
        return 0;
    }
    if (f->value.t == T_NINT)
        snprintf(err, err_len, "bad `%s`: outside [0, 2**64-1]", f->name);
    else
        snprintf(err, err_len, "bad `%s`: expected an unsigned integer", f->name);
    return -1;
}

/* printable ASCII, min_len..128 characters, into out (WIRE_MAX_STR + 1 bytes) */
static int get_string(const field *f, uint32_t min_len, char *out, char *err, size_t err_len)
{
    uint32_t k;
    if (f->value.t != T_STR) {
        snprintf(err, err_len, "bad `%s`: expected a string", f->name);
        return -1;
    }
    if (f->value.n < min_len || f->value.n > WIRE_MAX_STR) {
        snprintf(err, err_len, "bad `%s`: length outside [%u, %d]", f->name, min_len,
                 WIRE_MAX_STR);
        return -1;
    }
    for (k = 0; k < f->value.n; k++) {
        if (f->value.s[k] < 0x20 || f->value.s[k] > 0x7e) {
            snprintf(err, err_len, "bad `%s`: expected printable ASCII", f->name);
            return -1;
        }
    }
    memcpy(out, f->value.s, f->value.n);
    out[f->value.n] = '\0';
    return 0;
}

static int str_is(const mp_obj *o, const char *text)
{
    return o->t == T_STR && strlen(text) == o->n && !memcmp(text, o->s, o->n);
}

/* the common keys: v = 1 and type = tag */
static int check_head(const field *v, const field *type, const char *tag, char *err,
                      size_t err_len)
{
    static const char *known[] = {"measurement", "reference", "estimate", "run"};
    size_t k;
    if (!v->present) {
        snprintf(err, err_len, "missing field `v` (schema version)");
        return -1;
    }
    if (v->value.t != T_UINT || v->value.u != 1) {
        snprintf(err, err_len, "unsupported schema version `v` (supported: 1)");
        return -1;
    }
    if (!type->present) {
        snprintf(err, err_len, "missing field `type`");
        return -1;
    }
    if (str_is(&type->value, tag)) return 0;
    for (k = 0; k < sizeof known / sizeof *known; k++) {
        if (str_is(&type->value, known[k])) {
            snprintf(err, err_len, "unexpected message type '%s' on this stream (accepts %s)",
                     known[k], tag);
            return -1;
        }
    }
    snprintf(err, err_len, "unknown message type `type`");
    return -1;
}

static int require(const field *f, const char *tag, char *err, size_t err_len)
{
    if (f->present) return 0;
    snprintf(err, err_len, "missing field `%s` in %s message", f->name, tag);
    return -1;
}

int wire_decode_measurement(const uint8_t *data, size_t len, wire_measurement *out, char *err,
                            size_t err_len)
{
    field f[] = {{"v", {0}, 0},         {"type", {0}, 0},      {"seq", {0}, 0},
                 {"time_s", {0}, 0},    {"current_A", {0}, 0}, {"voltage_V", {0}, 0},
                 {"temperature_C", {0}, 0}};
    wire_measurement m;
    int k;
    if (read_map(data, len, f, 7, err, err_len)) return -1;
    if (check_head(&f[0], &f[1], "measurement", err, err_len)) return -1;
    for (k = 2; k < 7; k++)
        if (require(&f[k], "measurement", err, err_len)) return -1;
    if (get_uint(&f[2], &m.seq, err, err_len)
        || get_number(&f[3], 0.0, 1e9, &m.time_s, err, err_len)
        || get_number(&f[4], -10000.0, 10000.0, &m.current_A, err, err_len)
        || get_number(&f[5], 0.0, 1000.0, &m.voltage_V, err, err_len)
        || get_number(&f[6], -273.15, 1000.0, &m.temperature_C, err, err_len))
        return -1;
    *out = m;
    return 0;
}

int wire_decode_run(const uint8_t *data, size_t len, wire_run *out, char *err, size_t err_len)
{
    field f[] = {{"v", {0}, 0},       {"type", {0}, 0},    {"seq", {0}, 0},
                 {"event", {0}, 0},   {"run_id", {0}, 0},  {"dataset", {0}, 0},
                 {"samples", {0}, 0}, {"sample_period_s", {0}, 0}, {"initial_soc", {0}, 0},
                 {"level", {0}, 0}};
    wire_run m;
    int k;
    if (read_map(data, len, f, 10, err, err_len)) return -1;
    if (check_head(&f[0], &f[1], "run", err, err_len)) return -1;
    for (k = 2; k < 9; k++)
        if (require(&f[k], "run", err, err_len)) return -1;
    if (get_uint(&f[2], &m.seq, err, err_len) || get_string(&f[3], 1, m.event, err, err_len)
        || get_string(&f[4], 1, m.run_id, err, err_len)
        || get_string(&f[5], 0, m.dataset, err, err_len)
        || get_uint(&f[6], &m.samples, err, err_len)
        || get_number(&f[7], 1e-6, 3600.0, &m.sample_period_s, err, err_len)
        || get_number(&f[8], -0.05, 1.05, &m.initial_soc, err, err_len))
        return -1;
    if (strcmp(m.event, "start") && strcmp(m.event, "end")) {
        snprintf(err, err_len, "bad `event`: expected one of ['start', 'end']");
        return -1;
    }
    if (f[9].present) {
        if (get_string(&f[9], 1, m.level, err, err_len)) return -1;
        if (strcmp(m.level, "pack") && strcmp(m.level, "cell")) {
            snprintf(err, err_len, "bad `level`: expected one of ['pack', 'cell']");
            return -1;
        }
    } else {
        strcpy(m.level, "pack");
    }
    *out = m;
    return 0;
}

static uint8_t *put_key(uint8_t *p, const char *name)
{
    size_t n = strlen(name);
    *p++ = (uint8_t)(0xa0 | n);
    memcpy(p, name, n);
    return p + n;
}

static uint8_t *put_be(uint8_t *p, uint64_t v)
{
    int k;
    for (k = 7; k >= 0; k--) *p++ = (uint8_t)(v >> (8 * k));
    return p;
}

static uint8_t *put_double(uint8_t *p, const char *name, double x)
{
    union { double f; uint64_t u; } c;
    c.f = x;
    p = put_key(p, name);
    *p++ = 0xcb;
    return put_be(p, c.u);
}

size_t wire_encode_estimate(uint64_t seq, double time_s, double soc, const char *model,
                            double compute_us, uint8_t *out)
{
    uint8_t *p = out;
    size_t n = strlen(model), k;
    if (n < 1 || n > WIRE_MAX_STR) return 0;
    for (k = 0; k < n; k++)
        if ((uint8_t)model[k] < 0x20 || (uint8_t)model[k] > 0x7e) return 0;
    if (!(isfinite(time_s) && time_s >= 0.0 && time_s <= 1e9 && isfinite(soc) && soc >= -1.0
          && soc <= 2.0 && isfinite(compute_us) && compute_us >= 0.0 && compute_us <= 3.6e9))
        return 0;
    *p++ = 0x87; /* map of 7: v, type, seq, time_s, soc, compute_us, model */
    p = put_key(p, "v");
    *p++ = 0x01;
    p = put_key(p, "type");
    p = put_key(p, "estimate");
    p = put_key(p, "seq");
    *p++ = 0xcf;
    p = put_be(p, seq);
    p = put_double(p, "time_s", time_s);
    p = put_double(p, "soc", soc);
    p = put_double(p, "compute_us", compute_us);
    p = put_key(p, "model");
    *p++ = 0xd9;
    *p++ = (uint8_t)n;
    memcpy(p, model, n);
    return (size_t)(p + n - out);
}
