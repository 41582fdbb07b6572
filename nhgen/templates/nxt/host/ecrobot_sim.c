/*
 * Host simulation of an nxtOSEK app: a stub ECRobot layer over a serial fd
 * (one end of an os.openpty() pair, carrying ECRobot's Bluetooth packet
 * framing) plus a simulated plant: three NXT motors (first-order speed
 * response, whole-degree encoders) and, on ports A (right) and B (left), a
 * differential-drive robot (2.2), (2.3).
 *
 * Time is real time in ms (CLOCK_MONOTONIC), stepped in 1 ms ticks; the
 * communication and control steps run at their periods as the OSEK alarms
 * would.  Usage:
 *   sim FD DURATION_MS LOGFILE [TX_DROP_EVERY]
 * Log lines (sim time t in ms):
 *   I t e0 e1 e2          initial encoder counts (before nh_app_init)
 *   P t HEX               a packet payload handed to the app
 *   C t e0 e1 e2          a control step with these encoder counts
 *   O t p0 p1 p2 r VARS   its outputs: PWM, stop reason, float bits of every app variable
 *   A t seq | J t seq reason | S t reason   applied, rejected, stopped
 *   T t seq ok            a telemetry packet sent (ok=0: dropped, transmitter busy)
 *   K t                   the end of a communication step (its P and T lines come before)
 *   X t x y theta         true pose of the simulated robot at the end
 */
#define _POSIX_C_SOURCE 200809L
#include <errno.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include <unistd.h>
#include <fcntl.h>
#include "ecrobot_interface.h"
#include "nh_app.h"
#include "nh_sim_trace.h"

static FILE *simlog;
static int link_fd = -1;
static unsigned long now_ms;
static unsigned long tx_drop_every;
static unsigned long tx_count;

/* ---- plant ---- */
#define MOTOR_GAIN 0.178   /* rad/s per % PWM: about 170 rpm unloaded at 100 % */
#define MOTOR_TAU 0.06     /* s */
#define WHEEL_R 0.028
#define TRACK_L 0.12
static signed char motor_pwm[3];
static double motor_w[3], motor_angle[3];
static double px, py, pth;

static void plant_step(double dt)
{
    int i;
    double v, w;
    for (i = 0; i < 3; i++) {
        motor_w[i] += dt * (MOTOR_GAIN * (double)motor_pwm[i] - motor_w[i]) / MOTOR_TAU;
        motor_angle[i] += dt * motor_w[i];
    }
    v = WHEEL_R * (motor_w[0] + motor_w[1]) / 2.0;     /* (2.3) */
    w = WHEEL_R * (motor_w[0] - motor_w[1]) / TRACK_L;
    px += dt * v * cos(pth);                            /* (2.2) */
    py += dt * v * sin(pth);
    pth += dt * w;
}

static long enc(int i)
{
    return (long)floor(motor_angle[i] * 180.0 / 3.14159265358979323846);
}

S32 ecrobot_get_motor_rev(U8 port_id)
{
    return port_id < 3 ? (S32)enc(port_id) : 0;
}

void ecrobot_set_motor_speed(U8 port_id, S8 speed)
{
    if (port_id < 3) {
        motor_pwm[port_id] = speed;
    }
}

void ecrobot_set_motor_rev(U8 port_id, S32 rev)
{
    (void)port_id;
    (void)rev;
}

/* ---- Bluetooth over the fd ---- */
static unsigned char rxbuf[4096];
static size_t rxlen;

void ecrobot_init_bt_slave(const CHAR *pin) { (void)pin; }
SINT ecrobot_get_bt_status(void) { return BT_STREAM; }
void ecrobot_term_bt_connection(void) { }
U32 systick_get_ms(void) { return (U32)now_ms; }
void systick_wait_ms(U32 ms) { (void)ms; }

static void pump_rx(void)
{
    for (;;) {
        ssize_t n;
        if (rxlen >= sizeof rxbuf) {
            rxlen = 0;  /* overflow: drop everything, the CRC/seq checks catch the rest */
        }
        n = read(link_fd, rxbuf + rxlen, sizeof rxbuf - rxlen);
        if (n > 0) {
            rxlen += (size_t)n;
            continue;
        }
        break;
    }
}

/* One packet per call, as ECRobot's bt_receive: [len, 0] then len bytes. */
U32 ecrobot_read_bt_packet(U8 *buf, U32 bufLen)
{
    while (rxlen >= 2) {
        size_t len = rxbuf[0];
        if (rxbuf[1] != 0 || len == 0 || len > 126) {
            memmove(rxbuf, rxbuf + 1, --rxlen);   /* not a header: resynchronise */
            continue;
        }
        if (rxlen < 2 + len) {
            return 0;
        }
        if (len > bufLen) {
            memmove(rxbuf, rxbuf + 2 + len, rxlen - 2 - len);
            rxlen -= 2 + len;
            continue;
        }
        memcpy(buf, rxbuf + 2, len);
        memmove(rxbuf, rxbuf + 2 + len, rxlen - 2 - len);
        rxlen -= 2 + len;
        fprintf(simlog, "P %lu ", now_ms);
        {
            size_t i;
            for (i = 0; i < len; i++) {
                fprintf(simlog, "%02x", buf[i]);
            }
        }
        fprintf(simlog, "\n");
        return (U32)len;
    }
    return 0;
}

U32 ecrobot_send_bt_packet(U8 *buf, U32 bufLen)
{
    unsigned char out[260];
    size_t off = 0;
    tx_count++;
    if (tx_drop_every && tx_count % tx_drop_every == 0) {
        fprintf(simlog, "T %lu %lu 0\n", now_ms, tx_count);
        return 0;   /* transmitter busy: ECRobot drops the packet */
    }
    if (bufLen > 254) {
        return 0;
    }
    out[0] = (unsigned char)(bufLen & 0xff);
    out[1] = (unsigned char)(bufLen >> 8);
    memcpy(out + 2, buf, bufLen);
    while (off < bufLen + 2) {
        ssize_t n = write(link_fd, out + off, bufLen + 2 - off);
        if (n > 0) {
            off += (size_t)n;
        } else if (n < 0 && errno == EAGAIN) {
            fprintf(simlog, "T %lu %lu 0\n", now_ms, tx_count);
            return 0;
        } else {
            return 0;
        }
    }
    fprintf(simlog, "T %lu %lu 1\n", now_ms, tx_count);
    return bufLen;
}

void nh_sim_trace_apply(unsigned long seq, unsigned long now) { fprintf(simlog, "A %lu %lu\n", now, seq); }
void nh_sim_trace_reject(unsigned long seq, unsigned int reason, unsigned long now)
{
    fprintf(simlog, "J %lu %lu %u\n", now, seq, reason);
}
void nh_sim_trace_stop(unsigned int reason, unsigned long now) { fprintf(simlog, "S %lu %u\n", now, reason); }

static unsigned long mono_ms(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (unsigned long)ts.tv_sec * 1000ul + (unsigned long)(ts.tv_nsec / 1000000l);
}

static void log_outputs(void)
{
    unsigned int i;
    fprintf(simlog, "O %lu %d %d %d %u", now_ms, (int)motor_pwm[0], (int)motor_pwm[1], (int)motor_pwm[2],
            (unsigned int)nh_app_stop_reason());
    for (i = 0; i < NH_APP_NUM_VARS; i++) {
        float v = nh_app_var(i);
        unsigned int u;
        memcpy(&u, &v, sizeof u);
        fprintf(simlog, " %08x", u);
    }
    fprintf(simlog, "\n");
}

int main(int argc, char **argv)
{
    unsigned long duration, start, tick = 0;
    struct timespec pause = {0, 1000000L};
    if (argc < 4) {
        fprintf(stderr, "usage: %s FD DURATION_MS LOGFILE [TX_DROP_EVERY]\n", argv[0]);
        return 2;
    }
    link_fd = atoi(argv[1]);
    duration = strtoul(argv[2], NULL, 10);
    simlog = fopen(argv[3], "w");
    if (!simlog) {
        perror(argv[3]);
        return 2;
    }
    if (argc > 4) {
        tx_drop_every = strtoul(argv[4], NULL, 10);
    }
    fcntl(link_fd, F_SETFL, fcntl(link_fd, F_GETFL) | O_NONBLOCK);
    fprintf(simlog, "I 0 %ld %ld %ld\n", enc(0), enc(1), enc(2));
    nh_app_init(0);
    start = mono_ms();
    while (tick < duration) {
        unsigned long real = mono_ms() - start;
        while (tick < real && tick < duration) {
            tick++;
            now_ms = tick;
            plant_step(0.001);
            if (tick % NH_APP_COMM_PERIOD_MS == 0) {
                pump_rx();
                nh_app_comm_step(tick);
                fprintf(simlog, "K %lu\n", tick);
            }
            if (tick % NH_APP_PERIOD_MS == 0) {
                fprintf(simlog, "C %lu %ld %ld %ld\n", tick, enc(0), enc(1), enc(2));
                nh_app_control_step(tick);
                log_outputs();
            }
        }
        nanosleep(&pause, NULL);
    }
    fprintf(simlog, "X %lu %.6f %.6f %.6f\n", now_ms, px, py, pth);
    fclose(simlog);
    return 0;
}
