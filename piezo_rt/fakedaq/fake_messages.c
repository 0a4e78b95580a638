/*
 * fake_messages.c - the fake NI-DAQmx driver's text for each status code it returns.
 */
#include <stddef.h>
#include <stdint.h>

#include "fake_codes.h"

/* ---- messages ------------------------------------------------------------ */
struct msg { int32_t code; const char *text; };
static const struct msg MESSAGES[] = {
    {E_MISSED_SAMP_CLK, "WaitForNextSampleClock detected one or more missed sample clocks since "
        "the last call to WaitForNextSampleClock, which indicates that your program is not keeping "
        "up with the sample clock. Slow down the sample clock, make the loop faster, or set "
        "ConvLateErrorsToWarnings and handle the warning."},
    {W_MISSED_SAMP_CLK, "WaitForNextSampleClock detected one or more missed sample clocks since "
        "the last call to WaitForNextSampleClock, which indicates that your program is not keeping "
        "up with the sample clock."},
    {E_MISSED_3_SAMP_CLKS, "WaitForNextSampleClock detected 3 or more missed sample clocks since "
        "the last call to WaitForNextSampleClock, which indicates that your program is not keeping "
        "up with the sample clock."},
    {E_READ_NOT_COMPLETE, "Read did not complete before the arrival of the next sample clock, which "
        "indicates that your program is not keeping up with the hardware clock."},
    {-E_READ_NOT_COMPLETE, "Read did not complete before the arrival of the next sample clock, which "
        "indicates that your program is not keeping up with the hardware clock."},
    {E_WRITE_NOT_COMPLETE, "Write did not complete before the arrival of the next sample clock, "
        "which indicates that your program is not keeping up with the hardware clock."},
    {-E_WRITE_NOT_COMPLETE, "Write did not complete before the arrival of the next sample clock, "
        "which indicates that your program is not keeping up with the hardware clock."},
    {E_SAMPLES_NO_LONGER, "Attempted to read samples that are no longer available. The requested "
        "sample was previously available, but has since been overwritten."},
    {E_DEVICE_REMOVED, "The device has been removed from the system or is no longer accessible; "
        "the operation could not be completed. Reconnect the device and reset it."},
    {E_TIMED_OUT, "The specified operation did not complete, because the specified timeout "
        "expired."},
    {E_PHYS_CHAN_NOT_EXIST, "Physical channel specified does not exist on this device."},
    {E_INVALID_DEVICE_ID, "Device identifier is invalid."},
    {E_INVALID_ATTR_VALUE, "Requested value is not a supported value for this property."},
    {E_INVALID_TASK, "Task specified is invalid or does not exist."},
    {E_ATTR_NOT_SUPPORTED, "Specified property is not supported by the device or is not "
        "applicable to the task."},
    {E_BUF_TOO_SMALL_STR, "Buffer is too small to fit the string."},
    {E_TASK_RUNNING, "The specified operation cannot be performed while the task is running."},
    {E_DUPLICATE_TASK, "A task with this name already exists."},
    {0, NULL}};

const char *fake_lookup_message(int32_t code) {
    for (const struct msg *m = MESSAGES; m->text; ++m)
        if (m->code == code) return m->text;
    return NULL;
}
