/* Declarations-only stand-in for TOPPERS/OSEK's kernel/interrupt.h. */
#ifndef NH_STUB_INTERRUPT_H
#define NH_STUB_INTERRUPT_H
extern const UINT8 tnum_isr2;
extern const IPL ipl_maxisr2;
extern const Priority isrinib_intpri[];
extern ResourceType isrcb_lastres[];
extern void interrupt_initialize(void);
#endif
