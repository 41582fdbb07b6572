/* Trace hooks of the host simulation (compiled with -DNH_HOST_SIM only). */
#ifndef NH_SIM_TRACE_H
#define NH_SIM_TRACE_H
void nh_sim_trace_apply(unsigned long seq, unsigned long now);
void nh_sim_trace_reject(unsigned long seq, unsigned int reason, unsigned long now);
void nh_sim_trace_stop(unsigned int reason, unsigned long now);
void nh_sim_trace_packet(unsigned int len, unsigned long now);
void nh_sim_trace_refuse(unsigned long seq, unsigned int reason, unsigned long now);
void nh_sim_trace_params(unsigned long seq, unsigned long now);
#define NH_TRACE_PACKET(len, now) nh_sim_trace_packet((len), (now))
#define NH_TRACE_APPLY(seq, now) nh_sim_trace_apply((seq), (now))
#define NH_TRACE_REJECT(seq, reason, now) nh_sim_trace_reject((seq), (reason), (now))
#define NH_TRACE_STOP(reason, now) nh_sim_trace_stop((reason), (now))
#define NH_TRACE_REFUSE(seq, reason, now) nh_sim_trace_refuse((seq), (reason), (now))
#define NH_TRACE_PARAMS(seq, now) nh_sim_trace_params((seq), (now))
#endif
