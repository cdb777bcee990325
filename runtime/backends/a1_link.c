/* The A1 link's 1 kHz part, in C: the sender thread, state validation and packet encoding.
 *
 * Why C. In Python the sender thread took the interpreter's lock every millisecond to drain,
 * validate and encode (~100 µs a robot), and the controller thread waited for it: the pair's
 * controller ran 2-3x slower beside its own link. Here one POSIX thread per sender group (one
 * robot, or every robot of a pair) does all of it without the interpreter; Python calls in only
 * to read the newest state, write a command, wait for a tick and read counters, each one short
 * critical section under the group's mutex.
 *
 * The policy is `a1_udp`'s module doc: the checks, the latch rules and reasons, the grid, and
 * a command sent when the controller writes it. The wire layout (offsets, motor slots) comes in from
 * Python's `a1_wire` (sc_layout), so there is one description of the packet. Times are
 * CLOCK_MONOTONIC seconds, which is Python's time.perf_counter() on Linux; the times stored
 * for Python (latched_at, fault_at, ...) are backend time, t - t0. Host byte order must be little
 * endian (checked at sc_link_new).
 */
#define _GNU_SOURCE
#include <errno.h>
#include <math.h>
#include <pthread.h>
#include <sched.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <sys/types.h>
#include <time.h>

#define SC_JOINTS 12
#define SC_FEET 4
#define SC_MAX_LINKS 8
#define SC_PACKET_MAX 2048
#define SC_CMD_MAX 1024
#define SC_REASON 320
#define SC_PERIOD_LOG 16384 /* send times kept for period statistics (16 s at 1 kHz) */
#define SC_REALTIME_PRIORITY 10
#define SC_LOWLEVEL 0xFF

typedef struct {
    int32_t cmd_size, state_size;
    int32_t cmd_motor_at, cmd_motor_stride, cmd_q, cmd_dq, cmd_tau, cmd_kp, cmd_kd; /* offsets within a motor */
    int32_t st_level, st_imu, st_gyro, st_acc; /* gyro, acc: offsets within the IMU */
    int32_t st_motor_at, st_motor_stride, st_q, st_dq, st_tau, st_q_raw, st_dq_raw, st_foot, st_tick;
    int32_t st_buttons; /* the remote's button word: wirelessRemote + 2 (unitree_joystick.h, xKeySwitchUnion) */
    int32_t joint_slot[SC_JOINTS]; /* model joint j is SDK motor slot joint_slot[j] */
    int32_t foot_slot[SC_FEET];    /* model foot i is SDK foot foot_slot[i] */
    double tau_max, kd_max;        /* what an int16 holds: 32767/256 N m, 32767/16 N m s/rad */
    double vel_stop;               /* VelStopF: dq of a motor without damping */
    double kp_max, pos_stop;       /* 32767/32 N m/rad; PosStopF: q of a motor without stiffness */
} sc_layout;

typedef struct {
    sc_layout layout;
    double t0; /* [s] perf_counter origin of backend time */
    double timeout, command_timeout, power_budget, power_window; /* [s], [s], [W], [s] */
    double joint_lower[SC_JOINTS], joint_upper[SC_JOINTS]; /* [rad] latch outside these */
    double range_lower[SC_JOINTS], range_upper[SC_JOINTS]; /* [rad] the nominal range, for messages */
    double velocity_limit;                                  /* [rad/s] */
    double torque_limit[SC_JOINTS];                         /* [N m] commands are clamped to these */
    int32_t estop_mask;                                     /* remote buttons that, all pressed, latch; 0: off */
    int32_t number;                                         /* robot number, 1-based */
    char robot[64];                                         /* "ip:port", for messages */
    char joint_names[SC_JOINTS][16];
    double kp_limit, kd_limit;                              /* [N m/rad], [N m s/rad] joint-target gains */
} sc_config;

typedef struct {
    double quaternion[4], gyroscope[3], accelerometer[3];
    double q[SC_JOINTS], dq[SC_JOINTS], tau_est[SC_JOINTS], foot_force[SC_FEET];
    uint32_t tick;
    int32_t level, buttons;
} sc_state;

typedef struct {
    int64_t received, bad_length, bad_crc, repeated_ticks, refused;
    int64_t sent, sent_commands, sent_damping, send_errors, missed_ticks, ignored_writes;
    int64_t ticks, resets, overruns, latched_at_packet, step_tick;
    int32_t latched, has_state, closed, sender_alive;
    double latched_at, fault_at, fresh_at, last_write_at, last_command_sent_at, grid_start, power_w; /* NaN: none */
    char reason[SC_REASON];
} sc_status;

struct sc_group;

typedef struct sc_link {
    struct sc_group *g;
    int fd, index;
    sc_config cfg;
    uint8_t command[SC_CMD_MAX], damping[SC_CMD_MAX]; /* the command packet (template + fields), damping */
    uint8_t buffer[SC_PACKET_MAX];
    sc_status st;
    sc_state last;
    uint32_t robot_tick;
    int has_tick;
    int64_t bad_since, repeats_since; /* since the newest fresh state */
    double fresh_at_abs;              /* [s] perf time of the newest fresh state (or the start) */
    double power_since;               /* [s] perf time power went over budget; NaN: under */
    double tau[SC_JOINTS];            /* the controller's latest command [N m], model order */
    double q_des[SC_JOINTS], dq_des[SC_JOINTS], kp[SC_JOINTS], kd[SC_JOINTS]; /* its joint targets */
    int has_cmd, joint_mode;          /* joint_mode: the command has joint targets (the motors' PD) */
    int64_t serial, encoded_serial, ticks_at_write;
    int sent_since_tick; /* the controller's write sent its command since the last sender tick */
    double cmd_at;                    /* [s] perf time it was written */
    double *sent_times, *sent_late;   /* rings of SC_PERIOD_LOG */
    double *step_times;               /* ring: when each step() returned, the loop's iterations */
    int64_t steps;
} sc_link;

typedef struct sc_group {
    pthread_mutex_t mu;
    pthread_cond_t ticked;
    pthread_t thread;
    int running, stop, want_realtime, realtime, started, shared_latch, first;
    double dt, min_spacing; /* [s], [periods] the least time between two packets */
    int n;
    sc_link *links[SC_MAX_LINKS];
} sc_group;

static double now_s(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

static struct timespec to_timespec(double t) {
    struct timespec ts;
    double s = floor(t);
    ts.tv_sec = (time_t)s;
    ts.tv_nsec = (long)((t - s) * 1e9);
    if (ts.tv_nsec >= 1000000000L) { ts.tv_sec += 1; ts.tv_nsec -= 1000000000L; }
    return ts;
}

/* ---- the wire ------------------------------------------------------------------------------ */

static uint32_t crc_table[256];
static pthread_once_t crc_once = PTHREAD_ONCE_INIT;

static void crc_init(void) {
    for (uint32_t b = 0; b < 256; ++b) {
        uint32_t c = b << 24;
        for (int k = 0; k < 8; ++k) c = (c & 0x80000000u) ? (c << 1) ^ 0x04C11DB7u : c << 1;
        crc_table[b] = c;
    }
}

/* The SDK's crc32_core over the first len/4 - 1 little-endian words, each word MSB first. */
uint32_t sc_crc32(const uint8_t *p, int32_t len) {
    pthread_once(&crc_once, crc_init);
    uint32_t crc = 0xFFFFFFFFu;
    for (int32_t w = 0; w < len / 4 - 1; ++w)
        for (int b = 3; b >= 0; --b) crc = (crc << 8) ^ crc_table[((crc >> 24) ^ p[4 * w + b]) & 0xFFu];
    return crc;
}

static float get_f32(const uint8_t *p) { float v; memcpy(&v, p, 4); return v; }
static int16_t get_i16(const uint8_t *p) { int16_t v; memcpy(&v, p, 2); return v; }
static uint32_t get_u32(const uint8_t *p) { uint32_t v; memcpy(&v, p, 4); return v; }
static void put_i16(uint8_t *p, int16_t v) { memcpy(p, &v, 2); }
static void put_f32(uint8_t *p, float v) { memcpy(p, &v, 4); }
static void put_u32(uint8_t *p, uint32_t v) { memcpy(p, &v, 4); }

/* The SDK's conversion of an in-range value: clamped, through float32, x scale, truncated. */
static int16_t to_int16(double x, double scale, double limit) {
    double c = x < -limit ? -limit : (x > limit ? limit : x);
    return (int16_t)(int32_t)((double)(float)c * scale);
}

/* A torque command into `out` (the template's bytes, then the 12 motors' tau, Kd, dq and the
 * CRC): the bytes of `a1_udp._TorqueCommand.packet`. kd NULL: pure torque (Kd 0, dq VelStopF). */
void sc_encode_command(const sc_layout *L, const uint8_t *template_, const double *tau, const double *kd,
                       uint8_t *out) {
    memcpy(out, template_, (size_t)L->cmd_size);
    for (int j = 0; j < SC_JOINTS; ++j) {
        uint8_t *m = out + L->cmd_motor_at + L->cmd_motor_stride * L->joint_slot[j];
        put_i16(m + L->cmd_tau, to_int16(tau[j], 256.0, L->tau_max));
        double gain = kd ? kd[j] : 0.0;
        put_i16(m + L->cmd_kd, to_int16(gain, 16.0, L->kd_max));
        put_f32(m + L->cmd_dq, gain == 0.0 ? (float)L->vel_stop : 0.0f);
    }
    put_u32(out + L->cmd_size - 4, sc_crc32(out, L->cmd_size));
}

/* A joint-target command: each motor applies tau + kp (q - q_motor) + kd (dq - dq_motor) on its
 * own (~10 kHz on the A1), so stiffness does not wait for the link. A zero gain sends its target
 * as the SDK's stop value (PosStopF, VelStopF), as the SDK's examples do. */
void sc_encode_joint_command(const sc_layout *L, const uint8_t *template_, const double *tau, const double *q,
                             const double *dq, const double *kp, const double *kd, uint8_t *out) {
    memcpy(out, template_, (size_t)L->cmd_size);
    for (int j = 0; j < SC_JOINTS; ++j) {
        uint8_t *m = out + L->cmd_motor_at + L->cmd_motor_stride * L->joint_slot[j];
        put_i16(m + L->cmd_tau, to_int16(tau[j], 256.0, L->tau_max));
        put_i16(m + L->cmd_kp, to_int16(kp[j], 32.0, L->kp_max));
        put_i16(m + L->cmd_kd, to_int16(kd[j], 16.0, L->kd_max));
        put_f32(m + L->cmd_q, kp[j] == 0.0 ? (float)L->pos_stop : (float)q[j]);
        put_f32(m + L->cmd_dq, kd[j] == 0.0 ? (float)L->vel_stop : (float)dq[j]);
    }
    put_u32(out + L->cmd_size - 4, sc_crc32(out, L->cmd_size));
}

/* 0: decoded into *s; 1: wrong length; 2: CRC mismatch (s untouched). */
int32_t sc_decode_state(const sc_layout *L, const uint8_t *p, int32_t len, sc_state *s) {
    if (len != L->state_size) return 1;
    if (get_u32(p + len - 4) != sc_crc32(p, len)) return 2;
    const uint8_t *imu = p + L->st_imu;
    for (int k = 0; k < 4; ++k) s->quaternion[k] = get_f32(imu + 4 * k);
    for (int k = 0; k < 3; ++k) {
        s->gyroscope[k] = get_f32(imu + L->st_gyro + 4 * k);
        s->accelerometer[k] = get_f32(imu + L->st_acc + 4 * k);
    }
    for (int j = 0; j < SC_JOINTS; ++j) {
        const uint8_t *m = p + L->st_motor_at + L->st_motor_stride * L->joint_slot[j];
        s->q[j] = get_f32(m + L->st_q);
        s->dq[j] = get_f32(m + L->st_dq);
        s->tau_est[j] = get_i16(m + L->st_tau) / 256.0;
    }
    for (int i = 0; i < SC_FEET; ++i) s->foot_force[i] = get_i16(p + L->st_foot + 2 * L->foot_slot[i]);
    s->tick = get_u32(p + L->st_tick);
    s->level = p[L->st_level];
    s->buttons = (int32_t)p[L->st_buttons] | (int32_t)p[L->st_buttons + 1] << 8;
    return 0;
}

/* The robot's side (the twin): the SDK's float -> int16, wrapping as it does (a1_wire.sdk_int16). */
static int16_t sdk_int16(double x, double scale) {
    double y = x * scale;
    return fabs(y) < 2147483648.0 ? (int16_t)(int32_t)y : 0; /* NaN, inf, outside int32: 0x80000000 -> 0 */
}

/* A LowState packet for *s into `out`: the template's bytes (a1_udp.StatePacker's constant
 * fields), then the IMU, the 12 motors' q, dq (and q_raw, dq_raw), tauEst, the foot forces
 * (rounded, clamped to int16), the tick, the level and the CRC: StatePacker.pack's bytes. */
void sc_pack_state(const sc_layout *L, const uint8_t *template_, const sc_state *s, uint8_t *out) {
    memcpy(out, template_, (size_t)L->state_size);
    uint8_t *imu = out + L->st_imu;
    for (int k = 0; k < 4; ++k) put_f32(imu + 4 * k, (float)s->quaternion[k]);
    for (int k = 0; k < 3; ++k) {
        put_f32(imu + L->st_gyro + 4 * k, (float)s->gyroscope[k]);
        put_f32(imu + L->st_acc + 4 * k, (float)s->accelerometer[k]);
    }
    for (int j = 0; j < SC_JOINTS; ++j) {
        uint8_t *m = out + L->st_motor_at + L->st_motor_stride * L->joint_slot[j];
        put_f32(m + L->st_q, (float)s->q[j]);
        put_f32(m + L->st_dq, (float)s->dq[j]);
        put_f32(m + L->st_q_raw, (float)s->q[j]);
        put_f32(m + L->st_dq_raw, (float)s->dq[j]);
        put_i16(m + L->st_tau, sdk_int16((double)(float)s->tau_est[j], 256.0));
    }
    for (int i = 0; i < SC_FEET; ++i) {
        double f = rint(s->foot_force[i]);
        put_i16(out + L->st_foot + 2 * L->foot_slot[i], (int16_t)(f < -32768.0 ? -32768.0 : (f > 32767.0 ? 32767.0 : f)));
    }
    put_u32(out + L->st_tick, s->tick);
    out[L->st_level] = (uint8_t)s->level;
    out[L->st_buttons] = (uint8_t)(s->buttons & 0xFF);
    out[L->st_buttons + 1] = (uint8_t)((s->buttons >> 8) & 0xFF);
    put_u32(out + L->state_size - 4, sc_crc32(out, L->state_size));
}

/* A LowCmd packet -> (tau, Kp, q, Kd, dq) x 12 motors, model order, into out[5][12] (the struct's
 * values: tau/256, Kp/32, Kd/16). 0: done; 1: wrong length; 2: CRC mismatch (out untouched). */
int32_t sc_unpack_command(const sc_layout *L, const uint8_t *p, int32_t len, double *out) {
    if (len != L->cmd_size) return 1;
    if (get_u32(p + len - 4) != sc_crc32(p, len)) return 2;
    for (int j = 0; j < SC_JOINTS; ++j) {
        const uint8_t *m = p + L->cmd_motor_at + L->cmd_motor_stride * L->joint_slot[j];
        out[j] = get_i16(m + L->cmd_tau) / 256.0;
        out[SC_JOINTS + j] = get_i16(m + L->cmd_kp) / 32.0;
        out[2 * SC_JOINTS + j] = get_f32(m + L->cmd_q);
        out[3 * SC_JOINTS + j] = get_i16(m + L->cmd_kd) / 16.0;
        out[4 * SC_JOINTS + j] = get_f32(m + L->cmd_dq);
    }
    return 0;
}

/* ---- validation and the latch (callers hold the group's mutex) ----------------------------- */

static void latch(sc_link *l, const char *reason, double now, double fault_at, int propagate) {
    if (l->st.latched) return;
    sc_group *g = l->g;
    double t0 = l->cfg.t0;
    l->st.latched = 1;
    snprintf(l->st.reason, SC_REASON, "%s", reason);
    l->has_cmd = 0; /* the command is dropped at the latch: a reset never re-sends it */
    l->st.latched_at = now - t0;
    l->st.latched_at_packet = l->st.sent;
    l->st.fault_at = (isnan(fault_at) ? now : fault_at) - t0;
    if (g->first < 0) g->first = l->index;
    if (propagate && g->shared_latch) {
        /* one rod: a robot going limp while another pushes drives the rod into it */
        char why[SC_REASON];
        snprintf(why, SC_REASON, "robot %d latched: %.*s", (int)l->cfg.number, SC_REASON - 40, l->st.reason);
        for (int k = 0; k < g->n; ++k)
            if (g->links[k] != l) latch(g->links[k], why, now, t0 + l->st.fault_at, 0);
    }
}

static int non_finite(const sc_link *l, const sc_state *s, char *out, int cap) {
    static const char *xyz = "xyz", *wxyz = "wxyz";
    const struct { const char *name; const double *v; int n; const char *labels; } f[] = {
        {"q", s->q, SC_JOINTS, NULL}, {"dq", s->dq, SC_JOINTS, NULL}, {"quaternion", s->quaternion, 4, wxyz},
        {"gyroscope", s->gyroscope, 3, xyz}, {"accelerometer", s->accelerometer, 3, xyz}};
    for (size_t k = 0; k < sizeof f / sizeof f[0]; ++k)
        for (int i = 0; i < f[k].n; ++i)
            if (!isfinite(f[k].v[i])) {
                if (f[k].labels)
                    snprintf(out, (size_t)cap, "%s[%c] = %g", f[k].name, f[k].labels[i], f[k].v[i]);
                else
                    snprintf(out, (size_t)cap, "%s[%s] = %g", f[k].name, l->cfg.joint_names[i], f[k].v[i]);
                return 1;
            }
    return 0;
}

static int estop_pressed(const sc_link *l, const sc_state *s) {
    return l->cfg.estop_mask && (s->buttons & l->cfg.estop_mask) == l->cfg.estop_mask;
}

static int out_of_limits(const sc_link *l, const sc_state *s, char *out, int cap) {
    const sc_config *c = &l->cfg;
    for (int j = 0; j < SC_JOINTS; ++j)
        if (s->q[j] < c->joint_lower[j] || s->q[j] > c->joint_upper[j]) {
            snprintf(out, (size_t)cap, "joint %s at %.3f rad, outside its range [%g, %g] rad by more than %g rad",
                     c->joint_names[j], s->q[j], c->range_lower[j], c->range_upper[j],
                     c->range_lower[j] - c->joint_lower[j]);
            return 1;
        }
    for (int j = 0; j < SC_JOINTS; ++j)
        if (fabs(s->dq[j]) > c->velocity_limit) {
            snprintf(out, (size_t)cap, "joint %s rate %.1f rad/s above %.1f rad/s", c->joint_names[j], s->dq[j],
                     c->velocity_limit);
            return 1;
        }
    return 0;
}

static void accept_packet(sc_link *l, const uint8_t *p, int32_t n, double now) {
    sc_state s;
    char why[SC_REASON], what[SC_REASON - 64];
    int code = sc_decode_state(&l->cfg.layout, p, n, &s);
    if (code) {
        if (code == 1) l->st.bad_length++; else l->st.bad_crc++;
        l->bad_since++;
        return;
    }
    if (s.level != SC_LOWLEVEL) {
        snprintf(why, SC_REASON, "LowState levelFlag 0x%02x, not LOWLEVEL 0xff: the robot is not in low-level mode",
                 (unsigned)s.level);
        latch(l, why, now, NAN, 1);
        return;
    }
    if (non_finite(l, &s, what, (int)sizeof what)) {
        snprintf(why, SC_REASON, "non-finite %s in a LowState (valid CRC)", what);
        latch(l, why, now, NAN, 1);
        return;
    }
    if (l->has_tick) {
        uint32_t advance = s.tick - l->robot_tick; /* mod 2^32: the wrap after 71.6 min is forward */
        if (advance == 0) {
            l->st.repeated_ticks++;
            l->repeats_since++;
            return;
        }
        if (advance >= 0x80000000u) { /* a reboot: follow the robot's clock from here */
            snprintf(why, SC_REASON, "LowState tick went backwards: %u → %u µs", l->robot_tick, s.tick);
            l->robot_tick = s.tick;
            latch(l, why, now, NAN, 1);
            return;
        }
    }
    l->robot_tick = s.tick;
    l->has_tick = 1;
    l->last = s;
    l->st.has_state = 1;
    l->fresh_at_abs = now;
    l->bad_since = l->repeats_since = 0;
    l->st.received++;
    double power = 0.0;
    for (int j = 0; j < SC_JOINTS; ++j) power += fabs(s.tau_est[j] * s.dq[j]);
    l->st.power_w = power;
    if (estop_pressed(l, &s)) {
        snprintf(why, SC_REASON, "E-stop: remote buttons 0x%04x pressed (E-stop mask 0x%04x)", (unsigned)s.buttons,
                 (unsigned)l->cfg.estop_mask);
        latch(l, why, now, NAN, 1);
        return;
    }
    if (out_of_limits(l, &s, why, SC_REASON)) {
        latch(l, why, now, NAN, 1);
        return;
    }
    if (power > l->cfg.power_budget) {
        if (isnan(l->power_since)) l->power_since = now;
        if (now - l->power_since >= l->cfg.power_window) {
            snprintf(why, SC_REASON, "power Σ|τ·q̇| = %.0f W above the %.0f W budget for %.1f ms", power,
                     l->cfg.power_budget, (now - l->power_since) * 1e3);
            latch(l, why, now, l->power_since, 1);
        }
    } else {
        l->power_since = NAN;
    }
}

static void poll_link(sc_link *l) {
    if (l->st.closed) return; /* its socket is Python's and may be closed, its number reused */
    for (;;) {
        ssize_t n = recv(l->fd, l->buffer, sizeof l->buffer, MSG_DONTWAIT);
        if (n < 0) {
            if (errno == ECONNREFUSED) { l->st.refused++; continue; } /* ICMP for an earlier send */
            return; /* EAGAIN: drained; anything else: closed */
        }
        accept_packet(l, l->buffer, (int32_t)n, now_s());
    }
}

static void check_age(sc_link *l, double now) {
    double age = now - l->fresh_at_abs;
    if (l->st.latched || age <= l->cfg.timeout) return;
    char received[128] = "", why[SC_REASON];
    if (l->bad_since)
        snprintf(received, sizeof received, "%lld with a wrong length or CRC", (long long)l->bad_since);
    if (l->repeats_since) {
        size_t at = strlen(received);
        snprintf(received + at, sizeof received - at, "%s%lld repeating tick %u µs", at ? ", " : "",
                 (long long)l->repeats_since, l->robot_tick);
    }
    if (!received[0]) snprintf(received, sizeof received, "nothing");
    if (!l->st.has_state)
        snprintf(why, SC_REASON, "no valid LowState from %s within %.0f ms of the start (received: %s)", l->cfg.robot,
                 l->cfg.timeout * 1e3, received);
    else if (l->repeats_since && !l->bad_since)
        snprintf(why, SC_REASON, "LowState tick frozen at %u µs for %.1f ms (%lld repeats)", l->robot_tick, age * 1e3,
                 (long long)l->repeats_since);
    else
        snprintf(why, SC_REASON, "no valid LowState for %.1f ms (received since the last valid one: %s)", age * 1e3,
                 received);
    latch(l, why, now, l->fresh_at_abs, 1);
}

static int send_packet(sc_link *l, const uint8_t *packet, double now, int command, double deadline) {
    if (send(l->fd, packet, (size_t)l->cfg.layout.cmd_size, MSG_DONTWAIT) < 0) {
        l->st.send_errors++; /* refused, no route, no buffer: the state's age will tell */
        return 0;
    }
    int64_t k = l->st.sent % SC_PERIOD_LOG;
    l->sent_times[k] = now;
    l->sent_late[k] = now - deadline;
    l->st.sent++;
    if (command) {
        l->st.sent_commands++;
        l->st.last_command_sent_at = now - l->cfg.t0;
    } else {
        l->st.sent_damping++;
    }
    return 1;
}

/* Drain and validate, then latch on age: what every link gets before anything is sent. */
static void check_link(sc_link *l) {
    poll_link(l);
    check_age(l, now_s());
}

/* The controller's command may go out: the sender runs, the link is not latched, there is a
 * state, and the command is fresh. Encodes it if it is new. */
static int command_ready(sc_link *l, double now) {
    int ready = l->g->running && !l->st.latched && !l->st.closed && l->has_cmd && l->st.has_state &&
                now - l->cmd_at <= l->cfg.command_timeout;
    if (ready && l->encoded_serial != l->serial) {
        if (l->joint_mode)
            sc_encode_joint_command(&l->cfg.layout, l->damping, l->tau, l->q_des, l->dq_des, l->kp, l->kd, l->command);
        else
            sc_encode_command(&l->cfg.layout, l->damping, l->tau, NULL, l->command);
        l->encoded_serial = l->serial;
    }
    return ready;
}

/* A grid point's packet: the fresh command, unless it went out at its write since the last grid
 * point; damping when there is none. */
static void send_link(sc_link *l, double deadline) {
    double now = now_s();
    int command = command_ready(l, now);
    if (!(command && l->sent_since_tick)) send_packet(l, command ? l->command : l->damping, now, command, deadline);
    l->sent_since_tick = 0;
    __atomic_store_n(&l->st.ticks, l->st.ticks + 1, __ATOMIC_RELEASE); /* sc_link_step may spin on it */
}

static void *run(void *arg) {
    sc_group *g = arg;
    struct sched_param param = {.sched_priority = SC_REALTIME_PRIORITY};
    int realtime = g->want_realtime && pthread_setschedparam(pthread_self(), SCHED_FIFO, &param) == 0;
    pthread_mutex_lock(&g->mu);
    g->realtime = realtime;
    g->started = 1;
    pthread_cond_broadcast(&g->ticked); /* sc_group_start waits for this */
    double start = now_s();
    int64_t k = 0;
    for (int i = 0; i < g->n; ++i) g->links[i]->st.grid_start = start - g->links[i]->cfg.t0;
    while (!g->stop) {
        /* the next grid point at least min_spacing periods after the last send: a late tick goes
         * out late, once; the grid points it overran are skipped (counted), never sent as a burst */
        int64_t due = (int64_t)ceil((now_s() + g->min_spacing * g->dt - start) / g->dt);
        if (due < k + 1) due = k + 1;
        for (int i = 0; i < g->n; ++i) g->links[i]->st.missed_ticks += due - k - 1;
        k = due;
        double deadline = start + (double)k * g->dt;
        struct timespec ts = to_timespec(deadline);
        pthread_mutex_unlock(&g->mu);
        while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL) == EINTR) {}
        pthread_mutex_lock(&g->mu);
        if (g->stop) break;
        /* every link is checked before any is sent to: a latch on one reaches all in this tick */
        for (int i = 0; i < g->n; ++i)
            if (!g->links[i]->st.closed) check_link(g->links[i]);
        for (int i = 0; i < g->n; ++i)
            if (!g->links[i]->st.closed) send_link(g->links[i], deadline);
        pthread_cond_broadcast(&g->ticked);
    }
    for (int i = 0; i < g->n; ++i) /* the last packet of every open link: damping */
        if (!g->links[i]->st.closed) {
            double now = now_s();
            send_packet(g->links[i], g->links[i]->damping, now, 0, now);
        }
    __atomic_store_n(&g->running, 0, __ATOMIC_RELEASE);
    pthread_cond_broadcast(&g->ticked);
    pthread_mutex_unlock(&g->mu);
    return NULL;
}

/* ---- the API Python calls (a1_udp.py) ------------------------------------------------------- */

sc_group *sc_group_new(double dt, double min_spacing, int32_t realtime, int32_t shared_latch) {
    sc_group *g = calloc(1, sizeof *g);
    if (!g) return NULL;
    pthread_condattr_t attr;
    pthread_condattr_init(&attr);
    pthread_condattr_setclock(&attr, CLOCK_MONOTONIC);
    pthread_mutex_init(&g->mu, NULL);
    pthread_cond_init(&g->ticked, &attr);
    pthread_condattr_destroy(&attr);
    g->dt = dt;
    g->min_spacing = min_spacing;
    g->want_realtime = realtime;
    g->shared_latch = shared_latch;
    g->first = -1;
    return g;
}

/* 0 or an errno. */
int32_t sc_group_start(sc_group *g) {
    pthread_mutex_lock(&g->mu);
    __atomic_store_n(&g->running, 1, __ATOMIC_RELEASE);
    int err = pthread_create(&g->thread, NULL, run, g);
    if (err)
        __atomic_store_n(&g->running, 0, __ATOMIC_RELEASE);
    else
        while (!g->started) pthread_cond_wait(&g->ticked, &g->mu); /* its priority is known from here */
    pthread_mutex_unlock(&g->mu);
    return err;
}

/* Ends the grid (its last packets are damping) and joins the thread. */
void sc_group_stop(sc_group *g) {
    pthread_mutex_lock(&g->mu);
    int running = g->running;
    g->stop = 1;
    pthread_mutex_unlock(&g->mu);
    if (running) pthread_join(g->thread, NULL);
}

void sc_group_free(sc_group *g) {
    if (!g) return;
    sc_group_stop(g);
    for (int i = 0; i < g->n; ++i) {
        free(g->links[i]->sent_times);
        free(g->links[i]->sent_late);
        free(g->links[i]->step_times);
        free(g->links[i]);
    }
    pthread_cond_destroy(&g->ticked);
    pthread_mutex_destroy(&g->mu);
    free(g);
}

int32_t sc_group_realtime(sc_group *g) {
    pthread_mutex_lock(&g->mu);
    int32_t realtime = g->realtime;
    pthread_mutex_unlock(&g->mu);
    return realtime;
}

/* The index of the first link to latch since the start or the last reset, or -1. */
int32_t sc_group_first(sc_group *g) {
    pthread_mutex_lock(&g->mu);
    int32_t first = g->first;
    pthread_mutex_unlock(&g->mu);
    return first;
}

/* Hold the sender (tests: a stall as a preemption would cause). */
void sc_group_hold(sc_group *g, double seconds) {
    pthread_mutex_lock(&g->mu);
    struct timespec ts = to_timespec(seconds);
    nanosleep(&ts, NULL);
    pthread_mutex_unlock(&g->mu);
}

static int reset_refused(sc_link *l, double now, char *msg, int cap) {
    poll_link(l);
    if (!l->st.latched) return 0;
    double age = now - l->fresh_at_abs;
    char problem[SC_REASON];
    if (!l->st.has_state || l->fresh_at_abs - l->cfg.t0 <= l->st.latched_at)
        snprintf(problem, sizeof problem, "no valid, advancing LowState since the latch");
    else if (age > l->cfg.timeout)
        snprintf(problem, sizeof problem, "the newest valid LowState is %.1f ms old, fresh means ≤ %.0f ms",
                 age * 1e3, l->cfg.timeout * 1e3);
    else if (estop_pressed(l, &l->last))
        snprintf(problem, sizeof problem, "the remote's E-stop buttons are still pressed");
    else if (out_of_limits(l, &l->last, problem, (int)sizeof problem)) {
    } else if (l->st.power_w > l->cfg.power_budget)
        snprintf(problem, sizeof problem, "power %.0f W above the %.0f W budget", l->st.power_w, l->cfg.power_budget);
    else
        return 0;
    snprintf(msg, (size_t)cap, "reset refused: %s (latched: %.*s)", problem, SC_REASON - 80, l->st.reason);
    return 1;
}

/* Leave every link's latch, only if every latched link has a fresh, valid, in-limit state since
 * its latch. 0: done; k > 0: link k - 1 refused (msg says why) and nothing changed. */
int32_t sc_group_reset(sc_group *g, char *msg, int32_t cap) {
    pthread_mutex_lock(&g->mu);
    double now = now_s();
    for (int i = 0; i < g->n; ++i)
        if (reset_refused(g->links[i], now, msg, cap)) {
            pthread_mutex_unlock(&g->mu);
            return i + 1;
        }
    for (int i = 0; i < g->n; ++i) {
        sc_link *l = g->links[i];
        if (!l->st.latched) continue;
        l->st.latched = 0;
        l->st.reason[0] = 0;
        l->st.latched_at = l->st.fault_at = NAN;
        l->st.latched_at_packet = -1;
        l->ticks_at_write = -1; /* the command went at the latch */
        l->power_since = NAN;
        l->st.resets++;
    }
    g->first = -1;
    pthread_mutex_unlock(&g->mu);
    return 0;
}

/* A link on the connect()ed socket `fd` (Python owns it); damping_packet is the template of
 * every command too. NULL if the group runs already, is full, or the host is big endian. */
sc_link *sc_link_new(sc_group *g, int32_t fd, const sc_config *cfg, const uint8_t *damping_packet) {
    const uint16_t one = 1;
    if (*(const uint8_t *)&one != 1 || cfg->layout.cmd_size > SC_CMD_MAX) return NULL;
    pthread_mutex_lock(&g->mu);
    sc_link *l = NULL;
    if (!g->running && g->n < SC_MAX_LINKS && (l = calloc(1, sizeof *l))) {
        l->sent_times = calloc(SC_PERIOD_LOG, sizeof(double));
        l->sent_late = calloc(SC_PERIOD_LOG, sizeof(double));
        l->step_times = calloc(SC_PERIOD_LOG, sizeof(double));
        if (!l->sent_times || !l->sent_late || !l->step_times) {
            free(l->sent_times);
            free(l->sent_late);
            free(l->step_times);
            free(l);
            l = NULL;
        }
    }
    if (l) {
        l->g = g;
        l->fd = fd;
        l->cfg = *cfg;
        l->index = g->n;
        memcpy(l->damping, damping_packet, (size_t)cfg->layout.cmd_size);
        l->fresh_at_abs = cfg->t0; /* before the first state, the start is the moment it is late from */
        l->power_since = NAN;
        l->ticks_at_write = l->st.step_tick = l->st.latched_at_packet = -1;
        l->st.latched_at = l->st.fault_at = l->st.last_write_at = l->st.last_command_sent_at = NAN;
        l->st.grid_start = NAN;
        g->links[g->n++] = l;
    }
    pthread_mutex_unlock(&g->mu);
    return l;
}

/* The newest fresh state and its age [s]; 1 if there is none yet. Drains the socket first. */
int32_t sc_link_read(sc_link *l, sc_state *out, double *age) {
    pthread_mutex_lock(&l->g->mu);
    poll_link(l);
    int32_t none = !l->st.has_state;
    *out = l->last;
    *age = now_s() - l->fresh_at_abs;
    pthread_mutex_unlock(&l->g->mu);
    return none;
}

static double clamp(double x, double lo, double hi) { return x < lo ? lo : (x > hi ? hi : x); }

/* The command just stored (l->tau, and the targets in joint mode) goes out at once if it may
 * (`command_ready`: after draining and checking the state's age, as a tick does); else the grid
 * sends damping. Called with the lock held, not latched. */
static void store_command(sc_link *l) {
    double now = now_s();
    l->serial++;
    l->has_cmd = 1;
    l->cmd_at = now;
    l->st.last_write_at = now - l->cfg.t0;
    check_link(l);
    now = now_s();
    if (command_ready(l, now) && send_packet(l, l->command, now, 1, now))
        l->sent_since_tick = 1; /* a state's command waits for no grid point */
}

/* Store a command (model order, [N m]), clamped to the joints' limits, and send it at once if it
 * may (store_command). 0: stored; 1: ignored, the link is latched (or closed); 2: refused, a value
 * is not finite (nothing stored). */
int32_t sc_link_write(sc_link *l, const double *tau) {
    for (int j = 0; j < SC_JOINTS; ++j)
        if (!isfinite(tau[j])) return 2;
    pthread_mutex_lock(&l->g->mu);
    int32_t ignored = l->st.latched || l->st.closed;
    if (ignored) {
        l->st.ignored_writes++;
    } else {
        for (int j = 0; j < SC_JOINTS; ++j)
            l->tau[j] = clamp(tau[j], -l->cfg.torque_limit[j], l->cfg.torque_limit[j]);
        l->joint_mode = 0;
        store_command(l);
    }
    l->ticks_at_write = l->st.ticks; /* an ignored write paces step() as well: one tick per iteration */
    pthread_mutex_unlock(&l->g->mu);
    return ignored;
}

/* Store joint targets (model order: feed-forward [N m], q [rad], dq [rad/s], kp [N m/rad], kd
 * [N m s/rad]) and send them at once if they may go out, as sc_link_write. Clamped first: gains to
 * [0, kp_limit] and [0, kd_limit], q to the joint's range, tau to its limit, and then q towards the
 * newest measured joint angle so that the torque the motor would apply at that state,
 * |tau + kp (q - q_m) + kd (dq - dq_m)|, stays within the joint's torque limit. 0: stored;
 * 1: ignored (latched, closed); 2: refused, a value is not finite or a gain negative; 3: refused,
 * no state yet (the bound needs one). */
int32_t sc_link_write_joint(sc_link *l, const double *tau, const double *q, const double *dq, const double *kp,
                            const double *kd) {
    for (int j = 0; j < SC_JOINTS; ++j)
        if (!isfinite(tau[j]) || !isfinite(q[j]) || !isfinite(dq[j]) || !(kp[j] >= 0.0 && isfinite(kp[j]))
            || !(kd[j] >= 0.0 && isfinite(kd[j])))
            return 2;
    pthread_mutex_lock(&l->g->mu);
    if (!l->st.closed) poll_link(l); /* first: a latch this poll finds must not be written over */
    int32_t result = l->st.latched || l->st.closed;
    if (result) {
        l->st.ignored_writes++;
    } else if (!l->st.has_state) {
        result = 3;
    } else {
        for (int j = 0; j < SC_JOINTS; ++j) {
            double limit = l->cfg.torque_limit[j];
            double t = clamp(tau[j], -limit, limit), p = clamp(kp[j], 0.0, l->cfg.kp_limit);
            double d = clamp(kd[j], 0.0, l->cfg.kd_limit);
            double target = clamp(q[j], l->cfg.range_lower[j], l->cfg.range_upper[j]);
            double rate = clamp(dq[j], -l->cfg.velocity_limit, l->cfg.velocity_limit);
            double room = limit - fabs(t) - d * fabs(rate - l->last.dq[j]); /* [N m] left for kp */
            if (room < 0.0) { /* the damping term alone is over: aim dq at the measured rate */
                rate = l->last.dq[j];
                room = limit - fabs(t);
            }
            if (p > 0.0) target = clamp(target, l->last.q[j] - room / p, l->last.q[j] + room / p);
            l->tau[j] = t;
            l->kp[j] = p;
            l->kd[j] = d;
            l->q_des[j] = target;
            l->dq_des[j] = rate;
        }
        l->joint_mode = 1;
        store_command(l);
    }
    if (result != 3) l->ticks_at_write = l->st.ticks;
    pthread_mutex_unlock(&l->g->mu);
    return result;
}

/* Wait for the sender's next grid point after the last write (the loop's pace: one iteration per
 * period). 0: done; 1: the link is closed; 2: the sender has stopped or not ticked within
 * `timeout` [s]. `spin`: busy-wait (the mutex released) instead of sleeping on the condition: a
 * thread that sleeps lets its CPU halt, and on a virtual machine the next tick's work then runs
 * on cold caches, measured 4-5x slower. */
int32_t sc_link_step(sc_link *l, double timeout, int32_t spin) {
    sc_group *g = l->g;
    pthread_mutex_lock(&g->mu);
    int64_t target = (l->ticks_at_write < 0 ? l->st.ticks : l->ticks_at_write) + 1;
    double give_up_at = now_s() + timeout;
    struct timespec give_up = to_timespec(give_up_at);
    int32_t result = 0;
    while (l->st.ticks < target) {
        if (l->st.closed) { result = 1; break; }
        if (!g->running) { result = 2; break; }
        if (spin) {
            pthread_mutex_unlock(&g->mu);
            while (__atomic_load_n(&l->st.ticks, __ATOMIC_ACQUIRE) < target && __atomic_load_n(&g->running, __ATOMIC_ACQUIRE)
                   && !__atomic_load_n(&l->st.closed, __ATOMIC_ACQUIRE) && now_s() < give_up_at) {}
            pthread_mutex_lock(&g->mu);
            if (l->st.ticks < target && now_s() >= give_up_at) { result = 2; break; }
        } else if (pthread_cond_timedwait(&g->ticked, &g->mu, &give_up) == ETIMEDOUT) {
            result = l->st.ticks < target ? 2 : 0;
            break;
        }
    }
    if (result == 0) {
        if (l->st.step_tick >= 0) { /* an iteration should span one tick */
            int64_t over = l->st.ticks - l->st.step_tick - 1;
            l->st.overruns += over > 0 ? over : 0;
        }
        l->ticks_at_write = -1;
        l->st.step_tick = l->st.ticks;
        l->step_times[l->steps++ % SC_PERIOD_LOG] = now_s();
    }
    pthread_mutex_unlock(&g->mu);
    return result;
}

/* Latch from outside (e.g. a controller's fault): damping from the next tick; fault_at NaN: now. */
void sc_link_latch(sc_link *l, const char *reason, double fault_at) {
    pthread_mutex_lock(&l->g->mu);
    latch(l, reason, now_s(), fault_at, 1);
    pthread_mutex_unlock(&l->g->mu);
}

/* Counters and the latch, one consistent copy. */
void sc_link_status(sc_link *l, sc_status *out) {
    pthread_mutex_lock(&l->g->mu);
    *out = l->st;
    out->fresh_at = l->st.has_state ? l->fresh_at_abs - l->cfg.t0 : NAN;
    out->sender_alive = l->g->running;
    pthread_mutex_unlock(&l->g->mu);
}

/* Copies the newest min(sent, SC_PERIOD_LOG, cap) send times [s perf] and lateness [s]; their count. */
int32_t sc_link_sent_log(sc_link *l, double *times, double *late, int32_t cap) {
    pthread_mutex_lock(&l->g->mu);
    int64_t n = l->st.sent < SC_PERIOD_LOG ? l->st.sent : SC_PERIOD_LOG;
    if (n > cap) n = cap;
    memcpy(times, l->sent_times, (size_t)n * sizeof(double));
    memcpy(late, l->sent_late, (size_t)n * sizeof(double));
    pthread_mutex_unlock(&l->g->mu);
    return (int32_t)n;
}

/* Copies the newest min(steps, SC_PERIOD_LOG, cap) times [s perf] step() returned; their count. */
int32_t sc_link_step_log(sc_link *l, double *times, int32_t cap) {
    pthread_mutex_lock(&l->g->mu);
    int64_t n = l->steps < SC_PERIOD_LOG ? l->steps : SC_PERIOD_LOG;
    if (n > cap) n = cap;
    memcpy(times, l->step_times, (size_t)n * sizeof(double));
    pthread_mutex_unlock(&l->g->mu);
    return (int32_t)n;
}

/* No more packets for this link: damping now if its sender still runs, then closed (Python
 * closes the socket after this returns). */
void sc_link_close(sc_link *l) {
    pthread_mutex_lock(&l->g->mu);
    if (!l->st.closed) {
        if (l->g->running) {
            double now = now_s();
            send_packet(l, l->damping, now, 0, now);
        }
        __atomic_store_n(&l->st.closed, 1, __ATOMIC_RELEASE);
    }
    pthread_cond_broadcast(&l->g->ticked);
    pthread_mutex_unlock(&l->g->mu);
}
