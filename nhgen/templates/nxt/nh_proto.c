/* nhgen NXT link protocol, NXT side: CRC and byte-by-byte packing. */
#include <string.h>
#include "nh_proto.h"

/* CRC-16/CCITT-FALSE: polynomial 0x1021, initial value 0xFFFF, no reflection; four bits at a
 * time.  nh_crc_nibble[n] is the register after nibble n has been shifted through the
 * polynomial (four steps of the bitwise rule), so each byte costs two lookups instead of
 * eight conditional shifts: about 4x fewer ARM7TDMI cycles for a full frame. */
static const unsigned short nh_crc_nibble[16] = {
    0x0000u, 0x1021u, 0x2042u, 0x3063u, 0x4084u, 0x50A5u, 0x60C6u, 0x70E7u, 0x8108u, 0x9129u, 0xA14Au, 0xB16Bu, 0xC18Cu, 0xD1ADu, 0xE1CEu, 0xF1EFu
};

unsigned short nh_crc16(const unsigned char *data, unsigned int len)
{
    unsigned int crc = 0xFFFFu;
    unsigned int i;
    for (i = 0u; i < len; i++) {
        crc = ((crc << 4) & 0xFFFFu) ^ nh_crc_nibble[((crc >> 12) ^ ((unsigned int)data[i] >> 4)) & 0xFu];
        crc = ((crc << 4) & 0xFFFFu) ^ nh_crc_nibble[((crc >> 12) ^ (unsigned int)data[i]) & 0xFu];
    }
    return (unsigned short)crc;
}

void nh_put_u16(unsigned char *p, unsigned short v)
{
    p[0] = (unsigned char)(v & 0xFFu);
    p[1] = (unsigned char)((v >> 8) & 0xFFu);
}

void nh_put_u32(unsigned char *p, unsigned long v)
{
    p[0] = (unsigned char)(v & 0xFFu);
    p[1] = (unsigned char)((v >> 8) & 0xFFu);
    p[2] = (unsigned char)((v >> 16) & 0xFFu);
    p[3] = (unsigned char)((v >> 24) & 0xFFu);
}

void nh_put_f32(unsigned char *p, float v)
{
    unsigned long bits = 0u;
    unsigned int u;
    /* copy the float's bytes into a 32-bit integer of the same size */
    memcpy(&u, &v, sizeof u);
    bits = (unsigned long)u;
    nh_put_u32(p, bits);
}

unsigned short nh_get_u16(const unsigned char *p)
{
    return (unsigned short)((unsigned int)p[0] | ((unsigned int)p[1] << 8));
}

unsigned long nh_get_u32(const unsigned char *p)
{
    return (unsigned long)p[0] | ((unsigned long)p[1] << 8) | ((unsigned long)p[2] << 16) |
           ((unsigned long)p[3] << 24);
}

float nh_get_f32(const unsigned char *p)
{
    unsigned int u = (unsigned int)nh_get_u32(p);
    float v;
    memcpy(&v, &u, sizeof v);
    return v;
}

unsigned int nh_proto_finish(unsigned char *buf, unsigned char type, unsigned long seq, unsigned int body_len)
{
    unsigned int n = NH_PROTO_HEADER + body_len;
    buf[0] = (unsigned char)NH_PROTO_VERSION;
    buf[1] = type;
    nh_put_u32(buf + 2, seq);
    nh_put_u16(buf + n, nh_crc16(buf, n));
    return n + 2u;
}

int nh_proto_check(const unsigned char *buf, unsigned int len)
{
    if (len < NH_PROTO_OVERHEAD || len > NH_PROTO_MAX_TX) {
        return 1;
    }
    if (nh_crc16(buf, len - 2u) != nh_get_u16(buf + len - 2u)) {
        return 1;
    }
    if (buf[0] != (unsigned char)NH_PROTO_VERSION) {
        return 2;
    }
    return 0;
}
