/*
 * Replay harness: the app's control and protocol logic on recorded inputs.
 * Built for the host (cc) and for ARMv4T (arm-none-eabi-gcc, rdimon specs,
 * run under qemu-arm -cpu ti925t); both must print the same lines.
 * stdin:  I t e0 e1 e2 | R t HEX | T t seq ok | K t | C t e0 e1 e2 | B t status   (as logged
 *         by the host simulation: the bytes read and the telemetry send outcomes of the
 *         communication step that the following K line closes; a background step with
 *         the Bluetooth status it saw)
 * stdout: O t p0 p1 p2 reason VARS                (after every C line)
 * Only integers and hex are parsed and printed, so no libc float conversion
 * enters the comparison.
 */
#include <stdio.h>
#include <string.h>
#include "ecrobot_interface.h"
#include "nh_app.h"

static long enc[3];
static signed char motor[3];

S32 ecrobot_get_motor_rev(U8 port_id) { return port_id < 3 ? (S32)enc[port_id] : 0; }
void ecrobot_set_motor_speed(U8 port_id, S8 speed) { if (port_id < 3) { motor[port_id] = speed; } }
static SINT bt_status = BT_STREAM;
void ecrobot_init_bt_slave(const CHAR *pin) { (void)pin; }
SINT ecrobot_get_bt_status(void) { return bt_status; }
void ecrobot_term_bt_connection(void) { }
/* the recorded communication step: its packets and its send outcomes, in order */
static unsigned char rx_q[8][256];
static unsigned int rx_len[8], rx_n, rx_k;
static int tx_ok[8];
static unsigned int tx_n, tx_k;

U32 ecrobot_send_bt(const void *buf, U32 off, U32 len)
{
    (void)buf;
    (void)off;
    return (tx_k < tx_n && tx_ok[tx_k++]) ? len : 0u;
}

U32 ecrobot_send_bt_packet(U8 *buf, U32 bufLen)
{
    return ecrobot_send_bt(buf, 0u, bufLen);
}

U32 ecrobot_read_bt(void *buf, U32 off, U32 len)
{
    unsigned int n;
    if (rx_k >= rx_n) {
        return 0;
    }
    n = rx_len[rx_k] < len ? rx_len[rx_k] : (unsigned int)len;
    memcpy((unsigned char *)buf + off, rx_q[rx_k], n);
    rx_k++;
    return n;
}

U32 ecrobot_read_bt_packet(U8 *buf, U32 bufLen)
{
    return ecrobot_read_bt(buf, 0u, bufLen);
}
U32 systick_get_ms(void) { return 0; }
void systick_wait_ms(U32 ms) { (void)ms; }

static const char *parse_long(const char *s, long *out)
{
    long v = 0;
    int neg = 0;
    while (*s == ' ') {
        s++;
    }
    if (*s == '-') {
        neg = 1;
        s++;
    }
    while (*s >= '0' && *s <= '9') {
        v = v * 10 + (*s - '0');
        s++;
    }
    *out = neg ? -v : v;
    return s;
}

static int hexval(char c)
{
    if (c >= '0' && c <= '9') { return c - '0'; }
    if (c >= 'a' && c <= 'f') { return c - 'a' + 10; }
    if (c >= 'A' && c <= 'F') { return c - 'A' + 10; }
    return -1;
}

int main(void)
{
    static char line[1024];
    unsigned char pkt[256];
    while (fgets(line, (int)sizeof line, stdin)) {
        long t, e;
        const char *s = parse_long(line + 1, &t);
        unsigned int i;
        if (line[0] == 'I' || line[0] == 'C') {
            for (i = 0; i < 3u; i++) {
                s = parse_long(s, &e);
                enc[i] = e;
            }
            if (line[0] == 'I') {
                nh_app_init((unsigned long)t);
                continue;
            }
            nh_app_control_step((unsigned long)t);
            printf("O %ld %d %d %d %u", t, (int)motor[0], (int)motor[1], (int)motor[2],
                   (unsigned int)nh_app_stop_reason());
            for (i = 0; i < NH_APP_NUM_VARS; i++) {
                float v = nh_app_var(i);
                unsigned int u;
                memcpy(&u, &v, sizeof u);
                printf(" %08x", u);
            }
            printf("\n");
        } else if (line[0] == 'B') {
            long st;
            parse_long(s, &st);
            bt_status = (SINT)st;
            nh_app_background_step((unsigned long)t);
        } else if (line[0] == 'R' && rx_n < 8u) {
            unsigned int n = 0;
            while (*s == ' ') {
                s++;
            }
            while (hexval(s[0]) >= 0 && hexval(s[1]) >= 0 && n < sizeof pkt) {
                pkt[n++] = (unsigned char)(hexval(s[0]) * 16 + hexval(s[1]));
                s += 2;
            }
            memcpy(rx_q[rx_n], pkt, n);
            rx_len[rx_n++] = n;
        } else if (line[0] == 'T' && tx_n < 8u) {
            long seq, ok;
            s = parse_long(s, &seq);
            parse_long(s, &ok);
            tx_ok[tx_n++] = ok != 0;
        } else if (line[0] == 'K') {
            nh_app_comm_step((unsigned long)t);
            rx_n = rx_k = tx_n = tx_k = 0;
        }
    }
    return 0;
}
