/*
 * nhgen NXT link protocol, NXT side (see docs/nxt.md for the byte layout).
 *
 * A message is carried in one ECRobot Bluetooth packet (2-byte little-endian
 * length, then the payload; at most 126 payload bytes towards the NXT):
 *
 *   off  size  field
 *   0    1     version (NH_PROTO_VERSION)
 *   1    1     type
 *   2    4     sequence number, u32 little-endian
 *   6    n     body
 *   6+n  2     CRC-16/CCITT-FALSE over bytes 0 .. 5+n, little-endian
 *
 * Every multi-byte field is packed and unpacked byte by byte (floats through
 * memcpy of a local), never through a cast of a byte pointer: the ARM7TDMI
 * silently rotates unaligned word loads.
 */
#ifndef NH_PROTO_H
#define NH_PROTO_H

#define NH_PROTO_VERSION 2u
#define NH_PROTO_HEADER 6u
#define NH_PROTO_OVERHEAD 8u
#define NH_PROTO_MAX_RX 126u
#define NH_PROTO_MAX_TX 254u

/* host -> NXT */
#define NH_MSG_HELLO 0x01u
#define NH_MSG_HEARTBEAT 0x02u
#define NH_MSG_COMMAND 0x10u
#define NH_MSG_STOP 0x11u
#define NH_MSG_PARAM_SET 0x20u
/* NXT -> host */
#define NH_MSG_TELEMETRY 0x81u

/* why the motors are stopped (telemetry byte "stop_reason") */
#define NH_STOP_NONE 0u
#define NH_STOP_NOT_STARTED 1u
#define NH_STOP_LINK_TIMEOUT 2u
#define NH_STOP_CORRUPT 3u
#define NH_STOP_OUT_OF_ORDER 4u
#define NH_STOP_HOST 5u
#define NH_STOP_BAD_MESSAGE 6u
#define NH_STOP_LAW_NONFINITE 7u

/* why a PARAM_SET was refused (telemetry byte "param_refusal"); nothing of it is applied */
#define NH_PAR_OK 0u
#define NH_PAR_MALFORMED 1u
#define NH_PAR_INDEX 2u
#define NH_PAR_NONFINITE 3u
#define NH_PAR_BOUNDS 4u

unsigned short nh_crc16(const unsigned char *data, unsigned int len);

void nh_put_u16(unsigned char *p, unsigned short v);
void nh_put_u32(unsigned char *p, unsigned long v);
void nh_put_f32(unsigned char *p, float v);
unsigned short nh_get_u16(const unsigned char *p);
unsigned long nh_get_u32(const unsigned char *p);
float nh_get_f32(const unsigned char *p);

/* Finish a message in buf (type, seq, body already at buf+6, body_len bytes):
 * writes the version, type, seq and CRC; returns the payload length. */
unsigned int nh_proto_finish(unsigned char *buf, unsigned char type, unsigned long seq, unsigned int body_len);

/* Check a received payload: returns 0 if well formed (length, CRC, version),
 * 1 if too short or the CRC fails, 2 if the version is unknown. */
int nh_proto_check(const unsigned char *buf, unsigned int len);

#endif
