/*
 * Declarations-only ECRobot interface used to check generated nxtOSEK apps
 * without an nxtOSEK tree.  Names, types and prototypes follow the public
 * ECRobot C API (ecrobot_interface.h, ecrobot_bluetooth.h, systick.h); no
 * definitions live here.  On a real build nxtOSEK's own headers are used.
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

#define NXT_PORT_A 0
#define NXT_PORT_B 1
#define NXT_PORT_C 2

#define BT_NO_INIT 0
#define BT_INITIALIZED 1
#define BT_CONNECTED 2
#define BT_STREAM 3

#define BT_MAX_RX_BUF_SIZE 128

extern S32 ecrobot_get_motor_rev(U8 port_id);
extern void ecrobot_set_motor_speed(U8 port_id, S8 speed);
extern void ecrobot_set_motor_rev(U8 port_id, S32 rev);

extern void ecrobot_init_bt_slave(const CHAR *pin);
extern SINT ecrobot_get_bt_status(void);
extern void ecrobot_term_bt_connection(void);
extern U32 ecrobot_send_bt_packet(U8 *buf, U32 bufLen);
extern U32 ecrobot_read_bt_packet(U8 *buf, U32 bufLen);

extern U32 systick_get_ms(void);
extern void systick_wait_ms(U32 ms);

#endif
