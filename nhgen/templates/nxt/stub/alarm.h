/* Declarations-only stand-in for TOPPERS/OSEK's kernel/alarm.h. */
#ifndef NH_STUB_ALARM_H
#define NH_STUB_ALARM_H
extern const UINT8 tnum_counter;
extern const UINT8 tnum_alarm;
extern const TickType cntinib_maxval[];
extern const TickType cntinib_maxval2[];
extern const TickType cntinib_tickbase[];
extern const TickType cntinib_mincyc[];
extern TickType cntcb_curval[];
extern AlarmType cntcb_almque[];
extern const CounterType alminib_cntid[];
extern const FP alminib_cback[];
extern const AppModeType alminib_autosta[];
extern const TickType alminib_almval[];
extern const TickType alminib_cycle[];
extern AlarmType almcb_next[];
extern AlarmType almcb_prev[];
extern TickType almcb_almval[];
extern TickType almcb_cycle[];
extern void alarm_initialize(void);
#endif
