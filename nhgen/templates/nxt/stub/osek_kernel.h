/* Declarations-only stand-in for TOPPERS/OSEK's osek_kernel.h (types used by kernel_cfg.c). */
#ifndef NH_STUB_OSEK_KERNEL_H
#define NH_STUB_OSEK_KERNEL_H
#include "kernel.h"
#ifndef NULL
#define NULL ((void *)0)
#endif
#define TNUM_PRIORITY ((Priority)16)
#define TPRI_MINTASK ((Priority)0)
#define TPRI_MAXTASK ((Priority)(TNUM_PRIORITY - 1))
/* cpu_config.h: one saved context per task (declarations only here) */
#define DEFINE_CTXB(tnum) extern int nh_stub_ctxb[(tnum)]
extern void object_initialize(void);
#endif
