/* libFuzzer target over the frame decoder and the command handler (the whole core, test board).
 *
 * The input is a little program so the fuzzer reaches deep into the handler, not only the CRC
 * check: each step starts with an op byte.
 *   op % 4 == 0  raw:   len:u8, then len bytes fed to the decoder as received link bytes
 *   op % 4 == 1  frame: type:u8, seq:u16, len:u8 (mod 65), payload - sent as a valid frame
 *   op % 4 == 2  ticks: n:u8 - run n+1 control ticks (1 ms each)
 *   op % 4 == 3  plant: enc_a:i16 delta, enc_b:i16 delta, battery:u16
 * The first byte picks the drive type and the IWDG-reset flag. After every step the safety
 * invariants are checked; a violation aborts (a crash to the fuzzer). */
#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>
#include <stdlib.h>

#include "../motor_ctrl.h"
#include "../protocol.h"

void tb_reset(void);
void tb_set_encoders(int32_t a, int32_t b);
void tb_set_battery(uint16_t mv);
void tb_set_iwdg_boot(bool v);
void tb_run_ms(uint32_t ms);
size_t tb_rx_push(const uint8_t *data, size_t len);
size_t tb_tx_take(uint8_t *buf, size_t cap);
int16_t tb_out(int i);
uint8_t tb_out_config(void);
int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size);

static void check_invariants(void)
{
    uint8_t st = mc_state();
    int16_t a;
    int16_t b;
    mc_outputs(&a, &b);
    if (st > ST_ESTOP) {
        abort();
    }
    if (st != ST_ARMED && st != ST_STOPPING && (a != 0 || b != 0)) {
        abort();                       /* only a driving state may drive */
    }
    if (a != tb_out(0) || b != tb_out(1)) {
        abort();                       /* what the core reports is what the board got */
    }
    if (st == ST_ARMED && mc_faults() != 0u) {
        abort();                       /* a latched fault never coexists with ARMED */
    }
    if (st == ST_ESTOP && !(mc_faults() & FAULT_ESTOP)) {
        abort();
    }
    if (tb_out_config() == 0u && (a > 1000 || a < -1000 || b > 1000 || b < -1000)) {
        abort();
    }
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
    static uint8_t sink[65536];
    if (size == 0) {
        return 0;
    }
    tb_reset();
    tb_set_iwdg_boot((data[0] & 2u) != 0u);
    mc_init(0, data[0] & 1u);
    size_t i = 1;
    int32_t ea = 0;
    int32_t eb = 0;
    while (i < size) {
        uint8_t op = data[i++];
        switch (op % 4u) {
        case 0: {
            size_t n = i < size ? data[i++] : 0u;
            if (n > size - i) {
                n = size - i;
            }
            mc_rx(&data[i], n);
            i += n;
            break;
        }
        case 1: {
            if (size - i < 4u) {
                i = size;
                break;
            }
            uint8_t type = data[i];
            uint16_t seq = (uint16_t)(data[i + 1] | (data[i + 2] << 8));
            size_t n = data[i + 3] % (PROTO_MAX_PAYLOAD + 1u);
            i += 4;
            if (n > size - i) {
                n = size - i;
            }
            uint8_t wire[PROTO_MAX_WIRE];
            size_t w = proto_build(wire, sizeof wire, type, seq, &data[i], n);
            i += n;
            tb_rx_push(wire, w);
            break;
        }
        case 2:
            tb_run_ms(i < size ? (uint32_t)data[i++] + 1u : 1u);
            break;
        default:
            if (size - i < 6u) {
                i = size;
                break;
            }
            ea += (int16_t)(data[i] | (data[i + 1] << 8));
            eb += (int16_t)(data[i + 2] | (data[i + 3] << 8));
            tb_set_encoders(ea, eb);
            tb_set_battery((uint16_t)(data[i + 4] | (data[i + 5] << 8)));
            i += 6;
            break;
        }
        check_invariants();
        while (tb_tx_take(sink, sizeof sink) > 0u) {
        }
    }
    tb_run_ms(1);
    check_invariants();
    return 0;
}
