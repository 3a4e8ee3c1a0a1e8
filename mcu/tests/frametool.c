/* Frame tool for the tests and the bench, built over protocol.c alone:
 *   frametool vectors FILE        check every vector (fresh decoder each, then all concatenated)
 *   frametool encode TYPE SEQ HEX print the wire bytes of one frame as hex
 *   frametool bench MEGABYTES     decode a long stream of valid frames, print MB/s */
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "../protocol.h"

#define MAX_VECTORS 4096
#define LINE_MAX_LEN 4096

static const char *verdict_name(proto_verdict_t v)
{
    switch (v) {
    case PROTO_OK:          return "ok";
    case PROTO_CRC:         return "crc";
    case PROTO_LENGTH:      return "length";
    case PROTO_COBS:        return "cobs";
    case PROTO_VERSION_ERR: return "version";
    case PROTO_UNKNOWN:     return "unknown";
    default:                return "none";
    }
}

static int hexval(char c)
{
    if (c >= '0' && c <= '9') return c - '0';
    if (c >= 'a' && c <= 'f') return c - 'a' + 10;
    if (c >= 'A' && c <= 'F') return c - 'A' + 10;
    return -1;
}

/* Parse hex into out (cap bytes); returns length or -1. "-" is empty. */
static long parse_hex(const char *s, uint8_t *out, size_t cap)
{
    if (strcmp(s, "-") == 0) return 0;
    size_t n = strlen(s);
    if (n % 2u != 0u || n / 2u > cap) return -1;
    for (size_t i = 0; i < n / 2u; i++) {
        int hi = hexval(s[2 * i]);
        int lo = hexval(s[2 * i + 1]);
        if (hi < 0 || lo < 0) return -1;
        out[i] = (uint8_t)(hi << 4 | lo);
    }
    return (long)(n / 2u);
}

static void frame_text(proto_verdict_t v, const proto_frame_t *f, char *buf, size_t cap)
{
    if (v != PROTO_OK && v != PROTO_UNKNOWN) {
        snprintf(buf, cap, "%s - - -", verdict_name(v));
        return;
    }
    int off = snprintf(buf, cap, "%s 0x%02x %u ", verdict_name(v), f->type, (unsigned)f->seq);
    if (f->len == 0u) {
        snprintf(buf + off, cap - (size_t)off, "-");
    }
    for (uint8_t i = 0; i < f->len && (size_t)off + 3u < cap; i++) {
        off += snprintf(buf + off, cap - (size_t)off, "%02x", f->payload[i]);
    }
}

static int cmd_vectors(const char *path)
{
    FILE *fp = fopen(path, "r");
    if (!fp) {
        perror(path);
        return 2;
    }
    static char line[LINE_MAX_LEN];
    static uint8_t stream[MAX_VECTORS * 80];
    static char expect[MAX_VECTORS][16];
    size_t stream_len = 0;
    int nvec = 0;
    int bad = 0;
    while (fgets(line, sizeof line, fp)) {
        line[strcspn(line, "\r\n")] = '\0';
        if (line[0] == '#' || line[0] == '\0') continue;
        char verdict[16], type[16], seq[16], payload[300], wire[LINE_MAX_LEN];
        if (sscanf(line, "%15s %15s %15s %299s %4095s", verdict, type, seq, payload, wire) != 5) {
            printf("MALFORMED %s\n", line);
            bad++;
            continue;
        }
        uint8_t bytes[LINE_MAX_LEN / 2];
        long n = parse_hex(wire, bytes, sizeof bytes);
        if (n <= 0 || nvec >= MAX_VECTORS || stream_len + (size_t)n > sizeof stream) {
            printf("MALFORMED %s\n", line);
            bad++;
            continue;
        }
        proto_decoder_t d;
        proto_decoder_reset(&d);
        proto_frame_t f;
        proto_verdict_t v = PROTO_NONE;
        int verdicts = 0;
        for (long i = 0; i < n; i++) {
            proto_verdict_t r = proto_decode_byte(&d, bytes[i], &f);
            if (r != PROTO_NONE) {
                v = r;
                verdicts++;
            }
        }
        char got[400], want[400];
        frame_text(v, &f, got, sizeof got);
        if (strcmp(verdict, "ok") == 0 || strcmp(verdict, "unknown") == 0) {
            /* normalise the expected type spelling (0xNN, lower case) */
            snprintf(want, sizeof want, "%s 0x%02lx %s %s", verdict, strtol(type, NULL, 16), seq, payload);
        } else {
            snprintf(want, sizeof want, "%s - - -", verdict);
        }
        if (verdicts != 1 || strcmp(got, want) != 0) {
            printf("MISMATCH line=\"%s\" got=\"%s\" verdicts=%d\n", line, got, verdicts);
            bad++;
        }
        snprintf(expect[nvec], sizeof expect[nvec], "%s", verdict);
        nvec++;
        memcpy(stream + stream_len, bytes, (size_t)n);
        stream_len += (size_t)n;
    }
    fclose(fp);

    proto_decoder_t d;
    proto_decoder_reset(&d);
    proto_frame_t f;
    int k = 0;
    for (size_t i = 0; i < stream_len; i++) {
        proto_verdict_t r = proto_decode_byte(&d, stream[i], &f);
        if (r == PROTO_NONE) continue;
        if (k >= nvec || strcmp(verdict_name(r), expect[k]) != 0) {
            printf("RESYNC verdict %d: got %s want %s\n", k, verdict_name(r), k < nvec ? expect[k] : "(none)");
            bad++;
        }
        k++;
    }
    if (k != nvec) {
        printf("RESYNC count: got %d verdicts for %d vectors\n", k, nvec);
        bad++;
    }
    printf("vectors %d mismatches %d\n", nvec, bad);
    return bad ? 1 : 0;
}

static int cmd_encode(const char *type_s, const char *seq_s, const char *hex)
{
    uint8_t payload[PROTO_MAX_PAYLOAD + 1];
    long n = parse_hex(hex, payload, sizeof payload);
    if (n < 0 || n > (long)PROTO_MAX_PAYLOAD) {
        fprintf(stderr, "bad payload\n");
        return 2;
    }
    uint8_t wire[PROTO_MAX_WIRE];
    size_t w = proto_build(wire, sizeof wire, (uint8_t)strtol(type_s, NULL, 0),
                           (uint16_t)strtol(seq_s, NULL, 0), payload, (size_t)n);
    for (size_t i = 0; i < w; i++) printf("%02x", wire[i]);
    printf("\n");
    return w ? 0 : 1;
}

static double now_s(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + (double)ts.tv_nsec * 1e-9;
}

static int cmd_bench(const char *mb_s)
{
    double mb = atof(mb_s);
    size_t target = (size_t)(mb * 1e6);
    /* One block of mixed valid frames (SETPOINTs, PARAM_SETs, TELEMETRY-sized), repeated. */
    static uint8_t block[1 << 16];
    size_t blen = 0;
    uint16_t seq = 0;
    while (blen + 3u * PROTO_MAX_WIRE < sizeof block) {
        uint8_t p[44];
        for (size_t i = 0; i < sizeof p; i++) p[i] = (uint8_t)(seq * 7u + i);
        blen += proto_build(block + blen, sizeof block - blen, 0x01, seq++, p, 4);
        blen += proto_build(block + blen, sizeof block - blen, 0x06, seq++, p, 5);
        blen += proto_build(block + blen, sizeof block - blen, 0x82, seq++, p, 44);
    }
    proto_decoder_t d;
    proto_decoder_reset(&d);
    proto_frame_t f;
    size_t done = 0;
    unsigned long ok = 0;
    double t0 = now_s();
    while (done < target) {
        for (size_t i = 0; i < blen; i++) {
            if (proto_decode_byte(&d, block[i], &f) == PROTO_OK) ok++;
        }
        done += blen;
    }
    double dt = now_s() - t0;
    printf("bytes %zu frames %lu seconds %.6f mb_s %.3f\n", done, ok, dt, (double)done / 1e6 / dt);
    return 0;
}

int main(int argc, char **argv)
{
    if (argc == 3 && strcmp(argv[1], "vectors") == 0) return cmd_vectors(argv[2]);
    if (argc == 5 && strcmp(argv[1], "encode") == 0) return cmd_encode(argv[2], argv[3], argv[4]);
    if (argc == 3 && strcmp(argv[1], "bench") == 0) return cmd_bench(argv[2]);
    fprintf(stderr, "usage: frametool vectors FILE | encode TYPE SEQ HEX | bench MEGABYTES\n");
    return 2;
}
