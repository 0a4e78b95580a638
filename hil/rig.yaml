# piezo_rt — the real rig (NI 6346 + E-503 + E-509): copy and edit before the first power-up (hil/README.md).
# An overlay: `base: sim` is the packaged sim preset, and this file states only what differs from it (a test
# checks that every key here does). Everything else is the preset's: the controller, filters and observer (made
# for the simulated stage), the sample rate, the device and channels (Dev1, Dev1/ai0, Dev1/ao0), the ranges...
# To change one of those, state it here;
#   piezo-rt check /etc/piezo-rt/piezo-rt.yaml --show
# prints the whole config as it runs. On the rig, identify the stage and tune on it before tracking (hil/README.md,
# "Identify, tune, check, track"); `tune --out` of this file writes an overlay over the same base:
#   piezo-rt identify /etc/piezo-rt/piezo-rt.yaml --out model.yaml --plot identify-plots
#   piezo-rt tune /etc/piezo-rt/piezo-rt.yaml --stage model.yaml --out tuned.yaml
#   piezo-rt tune pi tuned.yaml --fixed-filters --out tuned.yaml
#   piezo-rt experiment robustness --config tuned.yaml; then run it at low amplitude first

base: sim                       # the packaged preset (a path relative to this file would do too)

daq:
  backend: daqmx                # the NI-DAQmx driver and the real device (the preset: the simulated stage)

reference:
  offset_nm: 50.0               # nm (paper: 312.5)
  amplitude_nm: 20.0            # nm: first power-up at low amplitude (paper: 312.5)

safety:                         # a PREEMPT_RT rig keeps tight late-sample limits (the preset's suit a desktop PC)
  max_late_in_row: 10           # clock edges missed in a row before a trip: 0.5 ms at 20 kHz
  max_late_per_s: 200           # edges missed within one second before a trip: 1 %

daemon:
  socket_path: /run/piezo-rt/control.sock   # control socket (systemd RuntimeDirectory)
  lock_dir: /run/piezo-rt                   # per-device lock
  telemetry_dir: /var/lib/piezo-rt          # telemetry files (systemd StateDirectory)
  rt_priority: 40               # SCHED_FIFO priority of the loop thread, 1-49 (below the IRQ threads at 50)
  allowed_users: [piezo-rt]     # the service's account: operators' piezo-rt believes its replies
  allowed_groups: [piezo-rt]    # operators (usermod -aG piezo-rt) may use the socket: its group
