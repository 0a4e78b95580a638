/* fake_codes.h - the status codes the fake NI-DAQmx driver returns (fake_nidaqmx.c, fake_messages.c). */
#ifndef FAKE_CODES_H
#define FAKE_CODES_H

/* ---- codes (names as in nidaqmx.error_codes / NIDAQmx.h) ---------------- */
#define E_READ_NOT_COMPLETE   (-209800)
#define E_WRITE_NOT_COMPLETE  (-209801)
#define E_MISSED_SAMP_CLK     (-209802)
#define E_MISSED_3_SAMP_CLKS  (-209803)
#define W_MISSED_SAMP_CLK     (209802)
#define E_SAMPLES_NO_LONGER   (-200279)
#define E_DEVICE_REMOVED      (-200045)
#define E_TIMED_OUT           (-200474)
#define E_PHYS_CHAN_NOT_EXIST (-200170)
#define E_INVALID_DEVICE_ID   (-200220)
#define E_INVALID_ATTR_VALUE  (-200077)
#define E_INVALID_TASK        (-200088)
#define E_ATTR_NOT_SUPPORTED  (-200452)
#define E_BUF_TOO_SMALL_STR   (-200228)
#define E_TASK_RUNNING        (-200479)
#define E_DUPLICATE_TASK      (-200089)

#endif
