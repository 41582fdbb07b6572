/*
 * Declarations-only TOPPERS/ATK OSEK API (the subset generated apps use),
 * for checking apps without an nxtOSEK tree.  Follows the OSEK/VDX OS 2.2
 * API names and TOPPERS/OSEK's types and macros (include/osek.h, include/kernel.h,
 * kernel/osek_kernel.h of nxtOSEK's toppers_osek).
 */
#ifndef NH_STUB_KERNEL_H
#define NH_STUB_KERNEL_H

typedef unsigned char UINT8;
typedef unsigned short UINT16;
typedef unsigned long UINT32;
typedef int BOOL;
typedef void *VP;
typedef void (*FP)(void);
typedef unsigned char IPL;

typedef unsigned char StatusType;
typedef unsigned char TaskType;
typedef unsigned char TaskStateType;
typedef unsigned long EventMaskType;
typedef unsigned long TickType;
typedef UINT8 AppModeType;
typedef unsigned char OSServiceIdType;
typedef unsigned char IsrType;
typedef unsigned char CounterType;
typedef unsigned char AlarmType;
typedef unsigned char ResourceType;
typedef UINT8 Priority;

#define E_OK ((StatusType)0)

#define DeclareTask(TaskName) extern const TaskType TaskName
#define DeclareResource(ResourceName) extern const ResourceType ResourceName
#define DeclareEvent(EventName)
#define DeclareAlarm(AlarmName) extern const AlarmType AlarmName
#define DeclareCounter(CounterName) extern const CounterType CounterName

#define TASKNAME(TaskName) TaskMain##TaskName
#define TASK(TaskName) void TaskMain##TaskName(void)

extern StatusType ActivateTask(TaskType tskid);
extern StatusType TerminateTask(void);
extern StatusType ChainTask(TaskType tskid);
extern StatusType Schedule(void);
extern StatusType GetResource(ResourceType resid);
extern StatusType ReleaseResource(ResourceType resid);
extern StatusType SignalCounter(CounterType cntid);
extern void StartOS(AppModeType mode);
extern void ShutdownOS(StatusType ercd);

#endif
