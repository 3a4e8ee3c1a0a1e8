/* The MCU program (portable core): states, command watchdog, commands, 1 kHz control tick.
 * Everything here goes through hal.h; nothing touches registers or the OS. */
#include "motor_ctrl.h"

#include <math.h>
#include <string.h>

#include "can_map.h"
#include "control.h"
#include "hal.h"
#include "params.h"
#include "protocol.h"

#define TICK_S 0.001f

typedef enum { STOP_DISARM = 0, STOP_FAULT = 1 } stop_reason_t;

typedef struct {
    uint8_t board;
    uint8_t state;
    uint8_t drive;             /* drive type in use (the parameter, latched while not DISARMED) */
    uint8_t stop_reason;
    bool iwdg_boot;
    bool seq_valid;            /* a SETPOINT was accepted since ARM */
    bool fed;                  /* watchdog fed since the last telemetry */
    uint16_t faults;
    uint16_t tx_seq;
    uint16_t last_seq;
    uint32_t now_ms;
    uint32_t last_feed_ms;
    uint32_t last_tel_ms;
    float target_v;            /* mm/s, clamped */
    float target_kappa;        /* 1/mm */
    float v_cmd;               /* rate-limited speed, mm/s */
    float wheel_tgt[2];        /* differential: rate-limited wheel speed targets, mm/s */
    float meas[2];             /* measured wheel speeds, mm/s */
    ctl_pi_t pi[2];
    ctl_speed_t spd[2];
    int16_t out_a;
    int16_t out_b;
    uint16_t battery_mv;
    uint16_t uv_ticks;
    uint32_t frames_ok;
    uint32_t crc_errors;
    uint32_t length_errors;
    uint32_t unknown_types;
    uint32_t stale_seq;
    uint32_t watchdog_trips;
    uint32_t refused;
    uint32_t tx_dropped;
    proto_decoder_t dec;
} mc_t;

static mc_t mc;

/* CAN link (docs/protocol.md, "CAN mapping"): the node id, 0 = off. Set by the board before mc_init
 * and kept across it. */
static uint8_t can_node;
static uint32_t can_hb_ms;

/* The build id, as a named constant so tests can find it in an image (nm mc_build_id). */
const uint32_t mc_build_id = (uint32_t)BUILD_ID;

/* ---- outgoing frames ---------------------------------------------------------------------- */

/* The one helper that builds and sends an outgoing frame. seq: PARAM_ACK echoes the request's. */
static void send_frame(uint8_t type, uint16_t seq, const uint8_t *payload, size_t len)
{
    uint8_t wire[PROTO_MAX_WIRE];
    size_t n = proto_build(wire, sizeof wire, type, seq, payload, len);
    if (n == 0u || hal_uart_write(wire, n) != n) {
        mc.tx_dropped++;
    }
    if (can_node != 0u) {
        can_frame_t fr[CAN_MAP_MAX_FRAMES];
        size_t k = can_map_encode(can_node, type, seq, payload, len, fr);
        for (size_t i = 0; i < k; i++) {
            if (!hal_can_send(fr[i].id, fr[i].data, fr[i].len)) {
                mc.tx_dropped++;
                break;
            }
        }
    }
}

static void send_heartbeat(void)
{
    uint8_t tec;
    uint8_t rec;
    uint16_t offs;
    can_frame_t fr;
    hal_can_counters(&tec, &rec, &offs);
    can_map_heartbeat(can_node, mc.state, mc.faults, tec, rec, offs, &fr);
    if (!hal_can_send(fr.id, fr.data, fr.len)) {
        mc.tx_dropped++;
    }
}

static uint16_t next_seq(void)
{
    return mc.tx_seq++;
}

static void send_hello(void)
{
    uint8_t p[LEN_HELLO];
    p[0] = PROTO_VERSION;
    p[1] = FW_MAJOR;
    p[2] = FW_MINOR;
    p[3] = FW_PATCH;
    proto_put_u32(&p[4], *(const volatile uint32_t *)&mc_build_id); /* kept in the image */
    p[8] = mc.board;
    p[9] = (uint8_t)params_get(P_DRIVE_TYPE);
    send_frame(MSG_HELLO, next_seq(), p, sizeof p);
}

static void put_i16(uint8_t *p, float v)
{
    float c = v > 32767.0f ? 32767.0f : (v < -32768.0f ? -32768.0f : v);
    proto_put_u16(p, (uint16_t)(int16_t)lrintf(c));
}

static void send_telemetry(void)
{
    uint8_t p[LEN_TELEMETRY];
    p[0] = mc.state;
    p[1] = (uint8_t)((mc.fed ? 0x01u : 0u) | (mc.iwdg_boot ? 0x02u : 0u));
    proto_put_u16(&p[2], mc.faults);
    proto_put_u16(&p[4], mc.last_seq);
    put_i16(&p[6], mc.meas[0]);
    put_i16(&p[8], mc.meas[1]);
    proto_put_u16(&p[10], (uint16_t)mc.out_a);
    proto_put_u16(&p[12], (uint16_t)mc.out_b);
    proto_put_u16(&p[14], mc.battery_mv);
    proto_put_u32(&p[16], mc.now_ms);
    proto_put_u32(&p[20], mc.frames_ok);
    proto_put_u32(&p[24], mc.crc_errors);
    proto_put_u32(&p[28], mc.length_errors);
    proto_put_u32(&p[32], mc.unknown_types);
    proto_put_u32(&p[36], mc.stale_seq);
    proto_put_u32(&p[40], mc.watchdog_trips);
    send_frame(MSG_TELEMETRY, next_seq(), p, sizeof p);
    mc.fed = false;
}

static void send_param_ack(uint16_t seq, uint8_t id, uint8_t status)
{
    uint8_t p[LEN_PARAM_ACK];
    float v = params_get(id);
    uint32_t bits;
    memcpy(&bits, &v, sizeof bits);
    p[0] = id;
    p[1] = status;
    proto_put_u32(&p[2], bits);
    send_frame(MSG_PARAM_ACK, seq, p, sizeof p);
}

static void send_fault(uint16_t bit)
{
    uint8_t p[LEN_FAULT];
    proto_put_u16(&p[0], bit);
    proto_put_u16(&p[2], mc.faults);
    p[4] = mc.state;
    send_frame(MSG_FAULT, next_seq(), p, sizeof p);
}

/* ---- outputs and states ------------------------------------------------------------------- */

/* Forget the wheel-speed targets and the PI integrators (a wheel standing still on purpose). */
static void wheels_reset(void)
{
    mc.wheel_tgt[0] = 0.0f;
    mc.wheel_tgt[1] = 0.0f;
    mc.pi[0].integ = 0.0f;
    mc.pi[1].integ = 0.0f;
}

/* The control state every drive starts from (ARM) and every stop ends in: no target, no ramp. */
static void control_reset(void)
{
    mc.target_v = 0.0f;
    mc.target_kappa = 0.0f;
    mc.v_cmd = 0.0f;
    wheels_reset();
}

static void outputs_zero(void)
{
    control_reset();
    mc.out_a = 0;
    mc.out_b = 0;
    hal_outputs_write(0, 0);
}

/* Latch a fault bit. Driving states ramp to zero at the failsafe deceleration (STOPPING, then
 * FAULT); immediate faults and the idle states go to FAULT with zero outputs at once. */
static void raise_fault(uint16_t bit, bool immediate)
{
    mc.faults |= bit;
    if ((mc.state == ST_ARMED || mc.state == ST_STOPPING) && !immediate) {
        mc.state = ST_STOPPING;
        mc.stop_reason = STOP_FAULT;
        mc.target_v = 0.0f;
    } else if (mc.state != ST_ESTOP) {
        mc.state = ST_FAULT;
        outputs_zero();
    }
    send_fault(bit);
}

static void do_estop(void)
{
    mc.state = ST_ESTOP;
    mc.faults |= FAULT_ESTOP;
    outputs_zero();
    send_fault(FAULT_ESTOP);
}

static bool undervoltage_now(void)
{
    float lim = params_get(P_UNDERVOLTAGE_MV);
    return lim > 0.0f && (float)mc.battery_mv < lim;
}

static void clear_faults(void)
{
    if (mc.state == ST_ARMED || mc.state == ST_STOPPING) {
        return; /* nothing latched can be cleared while driving */
    }
    uint16_t keep = 0;
    if (undervoltage_now()) {
        keep |= (uint16_t)(mc.faults & FAULT_UNDERVOLTAGE);
    }
    if (hal_can_bus_off()) {
        keep |= (uint16_t)(mc.faults & FAULT_CAN_BUS_OFF);
    }
    mc.faults = keep;
    mc.iwdg_boot = false;
    mc.state = keep ? ST_FAULT : ST_DISARMED;
    outputs_zero();
}

static void do_arm(void)
{
    if (mc.state != ST_DISARMED || mc.faults != 0u) {
        mc.refused++;
        return;
    }
    mc.state = ST_ARMED;
    mc.drive = (uint8_t)params_get(P_DRIVE_TYPE);
    hal_outputs_config(mc.drive);
    mc.seq_valid = false;
    mc.last_feed_ms = mc.now_ms;
    control_reset();
}

static void do_disarm(void)
{
    if (mc.state == ST_ARMED) {
        mc.state = ST_STOPPING;
        mc.stop_reason = STOP_DISARM;
        mc.target_v = 0.0f;
    }
}

static void do_setpoint(const proto_frame_t *f)
{
    if (mc.state != ST_ARMED) {
        return; /* ignored, not counted as stale */
    }
    if (mc.seq_valid && (int16_t)(uint16_t)(f->seq - mc.last_seq) <= 0) {
        mc.stale_seq++;
        return;
    }
    mc.seq_valid = true;
    mc.last_seq = f->seq;
    mc.last_feed_ms = mc.now_ms;
    mc.fed = true;
    float vmax = params_get(P_MAX_SPEED_MM_S);
    float v = (float)(int16_t)proto_get_u16(&f->payload[0]);
    mc.target_v = v > vmax ? vmax : (v < -vmax ? -vmax : v);
    mc.target_kappa = (float)(int16_t)proto_get_u16(&f->payload[2]) * 1e-6f;
}

static void do_param(const proto_frame_t *f, bool set)
{
    uint8_t id = f->payload[0];
    uint8_t status = PARAM_OK;
    if (set) {
        uint32_t bits = proto_get_u32(&f->payload[1]);
        float v;
        memcpy(&v, &bits, sizeof v);
        /* Only the driving states lock the "not while armed" parameters: in FAULT and ESTOP the
         * outputs are zero and ARM still needs DISARMED without faults, so the computer can
         * re-configure a faulted MCU before it clears and arms again. */
        status = params_set(id, v, mc.state == ST_ARMED || mc.state == ST_STOPPING);
    } else if (!params_known(id)) {
        status = PARAM_UNKNOWN_ID;
    }
    send_param_ack(f->seq, id, status);
}

static void do_bootloader(const proto_frame_t *f)
{
    if (mc.state != ST_DISARMED || proto_get_u32(f->payload) != BOOTLOADER_MAGIC) {
        mc.refused++;
        return;
    }
    outputs_zero();
    hal_enter_bootloader();
}

/* One switch over every message type. The decoder has checked CRC, version and the exact payload
 * length of every known type; the check is repeated here so no handler can read past a payload. */
static void handle_frame(const proto_frame_t *f)
{
    int want = proto_payload_len(f->type);
    if (want >= 0 && f->len != (uint8_t)want) {
        mc.length_errors++;
        return;
    }
    switch (f->type) {
    case MSG_SETPOINT:         do_setpoint(f); break;
    case MSG_ARM:              do_arm(); break;
    case MSG_DISARM:           do_disarm(); break;
    case MSG_ESTOP:            do_estop(); break;
    case MSG_CLEAR_FAULTS:     clear_faults(); break;
    case MSG_PARAM_SET:        do_param(f, true); break;
    case MSG_PARAM_GET:        do_param(f, false); break;
    case MSG_HELLO_REQUEST:    send_hello(); break;
    case MSG_ENTER_BOOTLOADER: do_bootloader(f); break;
    default:                   mc.unknown_types++; return; /* incl. MCU->computer types */
    }
    mc.frames_ok++;
}

void mc_rx(const uint8_t *data, size_t len)
{
    proto_frame_t f;
    for (size_t i = 0; i < len; i++) {
        switch (proto_decode_byte(&mc.dec, data[i], &f)) {
        case PROTO_NONE:        break;
        case PROTO_OK:          handle_frame(&f); break;
        case PROTO_CRC:         mc.crc_errors++; break;
        case PROTO_LENGTH:
        case PROTO_COBS:        mc.length_errors++; break;
        case PROTO_VERSION_ERR:
        case PROTO_UNKNOWN:     mc.unknown_types++; break;
        default:                mc.length_errors++; break;
        }
    }
}

void mc_poll(void)
{
    uint8_t buf[64];
    size_t n;
    mc.now_ms = hal_millis();
    while ((n = hal_uart_read(buf, sizeof buf)) > 0u) {
        mc_rx(buf, n);
    }
    if (can_node != 0u) {
        uint32_t id;
        uint8_t data[8];
        uint8_t len;
        proto_frame_t f;
        while (hal_can_recv(&id, data, &len)) {
            switch (can_map_decode(can_node, id, data, len, &f)) {
            case CAN_RX_OK:      handle_frame(&f); break;
            case CAN_RX_UNKNOWN: mc.unknown_types++; break;
            case CAN_RX_LENGTH:  mc.length_errors++; break;
            default:             break; /* another node's, extended or remote frame */
            }
        }
    }
}

/* ---- control tick ------------------------------------------------------------------------- */

/* decel: the deceleration limit in force (decel, or failsafe_decel while stopping on a fault). */
static void drive_outputs(bool driving, float decel)
{
    if (!driving) {
        outputs_zero();
        return;
    }
    float db = params_get(P_DEADBAND_PERMILLE);
    if (mc.drive == DRIVE_ACKERMANN) {
        float steer = ctl_steer_deg(mc.target_kappa, params_get(P_WHEEL_BASE_MM), params_get(P_MAX_STEER_DEG));
        mc.out_a = ctl_servo_us(steer, params_get(P_MAX_STEER_DEG), params_get(P_SERVO_MIN_US),
                                params_get(P_SERVO_MAX_US), params_get(P_SERVO_TRIM_US));
        mc.out_b = ctl_esc_us(mc.v_cmd, params_get(P_MAX_SPEED_MM_S), db);
    } else {
        float tl;
        float tr;
        ctl_mix_diff(mc.v_cmd, mc.target_kappa, params_get(P_TRACK_MM), &tl, &tr);
        /* Neither wheel beyond max_speed: slow both (the curvature stays); then each wheel target
         * through the same accel/decel limits as v, so a curvature step cannot reverse the inner
         * wheel or jump the outer one within a tick. */
        float vmax = params_get(P_MAX_SPEED_MM_S);
        float big = fabsf(tl) > fabsf(tr) ? fabsf(tl) : fabsf(tr);
        if (big > vmax) {
            tl *= vmax / big;
            tr *= vmax / big;
        }
        float acc = params_get(P_ACCEL);
        mc.wheel_tgt[0] = ctl_ramp(mc.wheel_tgt[0], tl, acc, decel, TICK_S);
        mc.wheel_tgt[1] = ctl_ramp(mc.wheel_tgt[1], tr, acc, decel, TICK_S);
        tl = mc.wheel_tgt[0];
        tr = mc.wheel_tgt[1];
        float kp = params_get(P_WHEEL_KP);
        float ki = params_get(P_WHEEL_KI);
        float limit = CTL_DUTY_MAX - db;
        if (mc.v_cmd == 0.0f) {
            wheels_reset(); /* standing still on purpose: no creeping through the dead-band */
            mc.out_a = 0;
            mc.out_b = 0;
        } else {
            mc.out_a = ctl_deadband(ctl_pi_step(&mc.pi[0], tl, mc.meas[0], kp, ki, TICK_S, limit), db);
            mc.out_b = ctl_deadband(ctl_pi_step(&mc.pi[1], tr, mc.meas[1], kp, ki, TICK_S, limit), db);
        }
    }
    hal_outputs_write(mc.out_a, mc.out_b);
}

void mc_tick(void)
{
    mc.now_ms = hal_millis();

    mc.battery_mv = hal_battery_mv();
    if (undervoltage_now()) {
        if (mc.uv_ticks < UNDERVOLTAGE_TICKS) {
            mc.uv_ticks++;
        }
        if (mc.uv_ticks >= UNDERVOLTAGE_TICKS && !(mc.faults & FAULT_UNDERVOLTAGE)) {
            raise_fault(FAULT_UNDERVOLTAGE, false);
        }
    } else {
        mc.uv_ticks = 0;
    }
    if (hal_can_bus_off() && !(mc.faults & FAULT_CAN_BUS_OFF)) {
        raise_fault(FAULT_CAN_BUS_OFF, false);
    }

    int32_t ea;
    int32_t eb;
    hal_encoders_read(&ea, &eb);
    float tpm = params_get(P_TICKS_PER_M);
    mc.meas[0] = ctl_speed_update(&mc.spd[0], ea, tpm, TICK_S);
    mc.meas[1] = ctl_speed_update(&mc.spd[1], eb, tpm, TICK_S);
    if (mc.drive == DRIVE_ACKERMANN) {
        mc.meas[1] = mc.meas[0];
    }

    if (mc.state == ST_ARMED &&
        (uint32_t)(mc.now_ms - mc.last_feed_ms) >= (uint32_t)params_get(P_CMD_TIMEOUT_MS)) {
        mc.watchdog_trips++;
        raise_fault(FAULT_COMMAND_TIMEOUT, false);
    }

    bool driving = false;
    float dec = params_get(P_DECEL);
    if (mc.state == ST_ARMED) {
        mc.v_cmd = ctl_ramp(mc.v_cmd, mc.target_v, params_get(P_ACCEL), params_get(P_DECEL), TICK_S);
        driving = true;
    } else if (mc.state == ST_STOPPING) {
        dec = params_get(mc.stop_reason == STOP_FAULT ? P_FAILSAFE_DECEL : P_DECEL);
        mc.v_cmd = ctl_ramp(mc.v_cmd, 0.0f, dec, dec, TICK_S);
        if (mc.v_cmd == 0.0f) {
            mc.state = mc.stop_reason == STOP_FAULT ? ST_FAULT : ST_DISARMED;
        } else {
            driving = true;
        }
    }
    drive_outputs(driving, dec);

    hal_iwdg_kick();

    uint32_t hz = (uint32_t)params_get(P_TELEMETRY_HZ);
    uint32_t period = 1000u / (hz ? hz : 1u);
    if ((uint32_t)(mc.now_ms - mc.last_tel_ms) >= period) {
        mc.last_tel_ms = mc.now_ms;
        send_telemetry();
    }
    if (can_node != 0u && (uint32_t)(mc.now_ms - can_hb_ms) >= CAN_HEARTBEAT_MS) {
        can_hb_ms = mc.now_ms;
        send_heartbeat();
    }
}

/* ---- board entry points ------------------------------------------------------------------- */

void mc_init(uint8_t board, uint8_t drive_type)
{
    memset(&mc, 0, sizeof mc);
    params_reset();
    proto_decoder_reset(&mc.dec);
    mc.board = board;
    (void)params_set(P_DRIVE_TYPE, (float)drive_type, false);
    mc.drive = (uint8_t)params_get(P_DRIVE_TYPE);
    mc.state = ST_DISARMED;
    mc.now_ms = hal_millis();
    mc.last_tel_ms = mc.now_ms;
    can_hb_ms = mc.now_ms;
    mc.battery_mv = hal_battery_mv();
    int32_t ea;
    int32_t eb;
    hal_encoders_read(&ea, &eb);
    ctl_speed_reset(&mc.spd[0], ea);
    ctl_speed_reset(&mc.spd[1], eb);
    hal_outputs_config(mc.drive);
    outputs_zero();
    send_hello();
    if (hal_reset_was_iwdg()) {
        mc.iwdg_boot = true;
        raise_fault(FAULT_IWDG_RESET, true); /* boots in FAULT: ARM refused until CLEAR_FAULTS */
    }
}

void mc_can_enable(uint8_t node_id)
{
    can_node = node_id >= CAN_NODE_MIN && node_id <= CAN_NODE_MAX ? node_id : 0u;
}

void mc_fault_now(uint16_t fault_bit)
{
    raise_fault(fault_bit, true);
}

void mc_shutdown(void)
{
    mc.state = ST_DISARMED;
    outputs_zero();
}

uint8_t mc_state(void) { return mc.state; }
uint16_t mc_faults(void) { return mc.faults; }
float mc_speed_cmd(void) { return mc.v_cmd; }
float mc_wheel_target(uint8_t side) { return side < 2u ? mc.wheel_tgt[side] : 0.0f; }
uint32_t mc_refused(void) { return mc.refused; }
uint32_t mc_tx_dropped(void) { return mc.tx_dropped; }

void mc_outputs(int16_t *out_a, int16_t *out_b)
{
    *out_a = mc.out_a;
    *out_b = mc.out_b;
}
