/* Declarations-only stand-in for TOPPERS/OSEK's kernel/task.h. */
#ifndef NH_STUB_TASK_H
#define NH_STUB_TASK_H
extern const UINT8 tnum_task;
extern const UINT8 tnum_exttask;
extern const Priority tinib_inipri[];
extern const Priority tinib_exepri[];
extern const UINT8 tinib_maxact[];
extern const AppModeType tinib_autoact[];
extern const FP tinib_task[];
extern const VP tinib_stk[];
extern const UINT16 tinib_stksz[];
extern TaskType tcb_next[];
extern UINT8 tcb_tstat[];
extern Priority tcb_curpri[];
extern UINT8 tcb_actcnt[];
extern EventMaskType tcb_curevt[];
extern EventMaskType tcb_waievt[];
extern ResourceType tcb_lastres[];
extern void task_initialize(void);
#endif
