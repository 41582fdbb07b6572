/* Declarations-only stand-in for TOPPERS/OSEK's kernel/resource.h. */
#ifndef NH_STUB_RESOURCE_H
#define NH_STUB_RESOURCE_H
extern const UINT8 tnum_resource;
extern const Priority resinib_ceilpri[];
extern Priority rescb_prevpri[];
extern ResourceType rescb_prevres[];
extern void resource_initialize(void);
#endif
