/*
 * Declarations-only ECRobot interface used to check generated nxtOSEK apps
 * without an nxtOSEK tree.  Names, types and prototypes follow the public
 * ECRobot C API (ecrobot_interface.h, ecrobot_bluetooth.h, ecrobot_types.h, mytypes.h,
 * systick.h of nxtOSEK 3.02 / daniel-contrib); tests/test_nxt_app.py compares every
 * declaration the generated code uses with the real ones.  No definitions live here.
 * On a real build nxtOSEK's own headers are used.
 */
#ifndef NH_STUB_ECROBOT_INTERFACE_H
#define NH_STUB_ECROBOT_INTERFACE_H

typedef unsigned char U8;
typedef signed char S8;
typedef unsigned short U16;
typedef signed short S16;
typedef unsigned long U32;
typedef signed long S32;
typedef float F32;
typedef double F64;
typedef char CHAR;
typedef int SINT;
typedef unsigned int UINT;

typedef enum {
    NXT_PORT_A,
    NXT_PORT_B,
    NXT_PORT_C
} MOTOR_PORT_T;

/* ecrobot_interface.h: the system states are one enum, the Bluetooth ones 4 to 7 */
typedef enum {
    EXECUTED_FROM_FLASH,
    EXECUTED_FROM_SRAM,
    DEVICE_NO_INIT,
    DEVICE_INITIALIZED,
    BT_NO_INIT,
    BT_INITIALIZED,
    BT_CONNECTED,
    BT_STREAM
} SYSTEM_T;

#define BT_MAX_RX_BUF_SIZE (128)

extern S32 ecrobot_get_motor_rev(U8 port_id);
extern void ecrobot_set_motor_speed(U8 port_id, S8 speed);

/* ecrobot_bluetooth.h */
extern void ecrobot_init_bt_slave(const CHAR *pin);
extern void ecrobot_term_bt_connection(void);
extern SINT ecrobot_get_bt_status(void);
/* NOT RECOMMENDED TO USE in the real header (kept there for backward compatibility) */
extern U32 ecrobot_send_bt_packet(U8 *buf, U32 bufLen);
extern U32 ecrobot_read_bt_packet(U8 *buf, U32 bufLen);
/* the current API: a byte stream */
extern U32 ecrobot_send_bt(const void *buf, U32 off, U32 len);
extern U32 ecrobot_read_bt(void *buf, U32 off, U32 len);

extern U32 systick_get_ms(void);
extern void systick_wait_ms(U32 ms);

#endif
