/*
 * Host simulation of an nxtOSEK app: a stub ECRobot layer over a serial fd
 * (one end of an os.openpty() pair, carrying ECRobot's Bluetooth packet
 * framing) plus a simulated plant: three NXT motors (first-order speed
 * response, whole-degree encoders) and, on ports A (right) and B (left), a
 * differential-drive robot (2.2), (2.3).
 *
 * Bluetooth is modelled as ECRobot's (ecrobot_bluetooth.c of nxtOSEK): bt_status takes
 * the real states BT_NO_INIT -> BT_INITIALIZED -> BT_CONNECTED -> BT_STREAM, one step per
 * ecrobot_init_bt_slave call, BT_CONNECTED only while a host is connected; only
 * ecrobot_term_bt_connection leaves BT_STREAM, so after a real disconnect the status stays
 * BT_STREAM while no byte flows either way until the app closes and re-inits the link.
 * ecrobot_read_bt / ecrobot_send_bt carry a byte stream; ecrobot_read_bt_packet trusts the
 * length byte as bt_receive does.  The host connects and disconnects by writing 'C' / 'D'
 * on the sim's stdin.
 *
 * Time is real time in ms (CLOCK_MONOTONIC), stepped in 1 ms ticks; the
 * communication, control and background steps run at their periods as the OSEK
 * alarms and the background loop would.  Usage:
 *   sim FD DURATION_MS LOGFILE [TX_DROP_EVERY [lockstep]]
 * With "lockstep" the host sets the time instead: each stdin line "G UNTIL RX" runs the ticks
 * up to UNTIL ms once RX bytes in all have arrived on the link (so every frame the host wrote
 * before is in), and answers "D TICK TX" on stdout, TX the bytes written to the link in all
 * (so the host knows when it has every frame sent up to TICK).  A closed stdin ends the run.
 * Log lines (sim time t in ms):
 *   I t e0 e1 e2          encoder counts at nh_app_init (ECRobot zeroes them afterwards)
 *   R t HEX               the bytes ecrobot_read_bt handed to the app
 *   P t len               a frame the app parsed (nh_app_handle_packet)
 *   C t e0 e1 e2          a control step with these encoder counts
 *   O t p0 p1 p2 r VARS   its outputs: PWM, stop reason, float bits of every app variable
 *   A t seq | J t seq reason | S t reason   applied, rejected, stopped
 *   F t seq reason        a PARAM_SET refused (NH_PAR_*); nothing of it applied
 *   M t seq               the parameters of PARAM_SET seq in use from this control step
 *   T t seq ok            a telemetry packet sent (ok=0: dropped, transmitter busy)
 *   K t                   the end of a communication step (its R and T lines come before)
 *   B t status            a background step, with the bt_status it saw
 *   Z t | N t             ecrobot_term_bt_connection called | BT_STREAM reached
 *   L t 0/1               the host disconnected / connected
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
static unsigned long rx_total, tx_total;   /* bytes read from / written to the link fd */
static int lockstep;                        /* the host sets the time over stdin */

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

static double enc_zero[3];   /* ECRobot's nxt_motor_set_count(port, 0) before StartOS */

static long enc(int i)
{
    return (long)floor((motor_angle[i] - enc_zero[i]) * 180.0 / 3.14159265358979323846);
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

/* ---- Bluetooth over the fd, ECRobot's state machine ---- */
static unsigned char rxbuf[4096];
static size_t rxlen;
static SINT bt_status = BT_NO_INIT;
static int host_connected = 1;
static int link_broken;      /* a disconnect since the last BT_STREAM: no byte flows */

void ecrobot_init_bt_slave(const CHAR *pin)
{
    (void)pin;
    if (bt_status == BT_NO_INIT) {
        bt_status = BT_INITIALIZED;        /* bt_reset */
    } else if (bt_status == BT_INITIALIZED && host_connected) {
        bt_status = BT_CONNECTED;          /* a master connected */
    }
    if (bt_status == BT_CONNECTED) {       /* open_bt_stream */
        bt_status = BT_STREAM;
        link_broken = 0;
        rxlen = 0;
        fprintf(simlog, "N %lu\n", now_ms);
    }
}

SINT ecrobot_get_bt_status(void) { return bt_status; }

void ecrobot_term_bt_connection(void)
{
    bt_status = BT_NO_INIT;
    rxlen = 0;
    fprintf(simlog, "Z %lu\n", now_ms);
}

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
            rx_total += (unsigned long)n;
            if (bt_status == BT_STREAM && !link_broken && host_connected) {
                rxlen += (size_t)n;    /* otherwise the bytes are lost on the air */
            }
            continue;
        }
        break;
    }
}

static void log_hex(const char *tag, const unsigned char *b, size_t n)
{
    size_t i;
    fprintf(simlog, "%s %lu ", tag, now_ms);
    for (i = 0; i < n; i++) {
        fprintf(simlog, "%02x", b[i]);
    }
    fprintf(simlog, "\n");
}

U32 ecrobot_read_bt(void *buf, U32 off, U32 len)
{
    size_t n = rxlen;
    if (bt_status != BT_STREAM) {
        return 0;
    }
    if (len > BT_MAX_RX_BUF_SIZE) {
        len = BT_MAX_RX_BUF_SIZE;
    }
    if (n > len) {
        n = len;
    }
    if (n == 0) {
        return 0;
    }
    memcpy((unsigned char *)buf + off, rxbuf, n);
    memmove(rxbuf, rxbuf + n, rxlen - n);
    rxlen -= n;
    log_hex("R", (unsigned char *)buf + off, n);
    return (U32)n;
}

/* One packet per call, as ECRobot's bt_receive: the length byte is trusted (plus one when the
 * second byte is 0), with no resynchronisation. */
U32 ecrobot_read_bt_packet(U8 *buf, U32 bufLen)
{
    size_t len;
    if (bt_status != BT_STREAM || rxlen < 2 || bufLen > BT_MAX_RX_BUF_SIZE - 2) {
        return 0;
    }
    len = rxbuf[0];
    if (rxlen < 2 + len) {
        return 0;
    }
    if (len > bufLen) {
        len = bufLen;
    }
    memcpy(buf, rxbuf + 2, len);
    memmove(rxbuf, rxbuf + 2 + rxbuf[0], rxlen - 2 - rxbuf[0]);
    rxlen -= 2 + (size_t)rxbuf[0];
    return (U32)len;
}

static U32 bt_out(const unsigned char *out, size_t n)
{
    size_t off = 0;
    tx_count++;
    if (tx_drop_every && tx_count % tx_drop_every == 0) {
        fprintf(simlog, "T %lu %lu 0\n", now_ms, tx_count);
        return 0;   /* transmitter busy: ECRobot drops the packet */
    }
    if (link_broken || !host_connected) {
        fprintf(simlog, "T %lu %lu 1\n", now_ms, tx_count);
        return (U32)n;   /* the UART takes it; it is lost on the air */
    }
    while (off < n) {
        ssize_t w = write(link_fd, out + off, n - off);
        if (w > 0) {
            off += (size_t)w;
            tx_total += (unsigned long)w;
        } else if (w < 0 && errno == EAGAIN) {
            fprintf(simlog, "T %lu %lu 0\n", now_ms, tx_count);
            return 0;
        } else {
            return 0;
        }
    }
    fprintf(simlog, "T %lu %lu 1\n", now_ms, tx_count);
    return (U32)n;
}

U32 ecrobot_send_bt(const void *buf, U32 off, U32 len)
{
    if (bt_status != BT_STREAM || len > 256) {
        return 0;
    }
    return bt_out((const unsigned char *)buf + off, len);
}

U32 ecrobot_send_bt_packet(U8 *buf, U32 bufLen)
{
    unsigned char out[260];
    if (bt_status != BT_STREAM || bufLen > 254) {
        return 0;
    }
    out[0] = (unsigned char)(bufLen & 0xff);
    out[1] = (unsigned char)(bufLen >> 8);
    memcpy(out + 2, buf, bufLen);
    return bt_out(out, bufLen + 2) ? bufLen : 0;
}

static void poll_host(void)
{
    char c;
    while (read(0, &c, 1) == 1) {
        if (c == 'D' && host_connected) {
            host_connected = 0;
            link_broken = 1;        /* the radio link is gone; bt_status does not change */
            fprintf(simlog, "L %lu 0\n", now_ms);
        } else if (c == 'C' && !host_connected) {
            host_connected = 1;
            fprintf(simlog, "L %lu 1\n", now_ms);
        }
    }
}

void nh_sim_trace_apply(unsigned long seq, unsigned long now) { fprintf(simlog, "A %lu %lu\n", now, seq); }
void nh_sim_trace_reject(unsigned long seq, unsigned int reason, unsigned long now)
{
    fprintf(simlog, "J %lu %lu %u\n", now, seq, reason);
}
void nh_sim_trace_stop(unsigned int reason, unsigned long now) { fprintf(simlog, "S %lu %u\n", now, reason); }
void nh_sim_trace_packet(unsigned int len, unsigned long now) { fprintf(simlog, "P %lu %u\n", now, len); }
void nh_sim_trace_refuse(unsigned long seq, unsigned int reason, unsigned long now)
{
    fprintf(simlog, "F %lu %lu %u\n", now, seq, reason);
}
void nh_sim_trace_params(unsigned long seq, unsigned long now) { fprintf(simlog, "M %lu %lu\n", now, seq); }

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

static void run_tick(unsigned long tick)
{
    now_ms = tick;
    plant_step(0.001);
    if (!lockstep) {
        poll_host();                /* C / D on stdin; in lockstep mode stdin carries the time */
    }
    pump_rx();
    if (tick % NH_APP_COMM_PERIOD_MS == 0 && bt_status == BT_STREAM) {
        nh_app_comm_step(tick);     /* the Comm task runs while BT_STREAM */
        fprintf(simlog, "K %lu\n", tick);
    }
    if (tick % NH_APP_PERIOD_MS == 0) {
        fprintf(simlog, "C %lu %ld %ld %ld\n", tick, enc(0), enc(1), enc(2));
        nh_app_control_step(tick);
        log_outputs();
    }
    if (tick % 10 == 0) {
        fprintf(simlog, "B %lu %d\n", tick, (int)bt_status);
        nh_app_background_step(tick);
    }
}

/* the host sets the time: "G UNTIL RX" lines on stdin, "D TICK TX" answers on stdout */
static int run_lockstep(unsigned long duration)
{
    char line[128];
    unsigned long tick = 0;
    struct timespec pause = {0, 200000L};
    while (fgets(line, sizeof line, stdin)) {
        unsigned long until, need, waited = 0;
        if (sscanf(line, "G %lu %lu", &until, &need) != 2) {
            fprintf(stderr, "sim: bad lockstep line\n");
            return 2;
        }
        for (pump_rx(); rx_total < need; pump_rx()) {
            if (++waited > 50000ul) {   /* 10 s: the host's bytes never came */
                fprintf(stderr, "sim: waited 10 s for %lu bytes, have %lu\n", need, rx_total);
                return 2;
            }
            nanosleep(&pause, NULL);
        }
        while (tick < until && tick < duration) {
            tick++;
            run_tick(tick);
        }
        fflush(simlog);
        printf("D %lu %lu\n", tick, tx_total);
        fflush(stdout);
    }
    return 0;
}

int main(int argc, char **argv)
{
    unsigned long duration, start, tick = 0;
    struct timespec pause = {0, 1000000L};
    if (argc < 4) {
        fprintf(stderr, "usage: %s FD DURATION_MS LOGFILE [TX_DROP_EVERY]\n", argv[0]);
        return 2;
    }
    lockstep = argc > 5 && strcmp(argv[5], "lockstep") == 0;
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
    if (!lockstep) {
        fcntl(0, F_SETFL, fcntl(0, F_GETFL) | O_NONBLOCK);
    }
    /* power-on: the motors were turned by hand, so the counters are not 0 */
    motor_angle[0] = 3.0;
    motor_angle[1] = -2.0;
    motor_angle[2] = 1.0;
    ecrobot_init_bt_slave("");            /* ecrobot_device_initialize */
    fprintf(simlog, "I 0 %ld %ld %ld\n", enc(0), enc(1), enc(2));
    nh_app_init(0);
    for (tick = 0; tick < 3; tick++) {    /* then ECRobot zeroes the counters, before StartOS */
        enc_zero[tick] = motor_angle[tick];
    }
    tick = 0;
    if (lockstep) {
        int rc = run_lockstep(duration);
        fprintf(simlog, "X %lu %.6f %.6f %.6f\n", now_ms, px, py, pth);
        fclose(simlog);
        return rc;
    }
    start = mono_ms();
    while (tick < duration) {
        unsigned long real = mono_ms() - start;
        while (tick < real && tick < duration) {
            tick++;
            run_tick(tick);
        }
        nanosleep(&pause, NULL);
    }
    fprintf(simlog, "X %lu %.6f %.6f %.6f\n", now_ms, px, py, pth);
    fclose(simlog);
    return 0;
}
