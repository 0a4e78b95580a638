# piezo_rt — the paper's settings (Yeh, Pan & Shen 2023, Section 5) on the simulated rig.
# Time unit: 1 ms (docs/background.md#time-unit: seconds put the observer at 1.3 Hz, milliseconds at 1.3 kHz).
# eq. (27) exactly: no feedforward, no integral action, no notch. Expect the paper's gains to chatter by
# micrometres here (they carry units the paper does not state): the oscillation trip ends such a run.
# Units are in the key names; each value says where it comes from:
#   paper    = Yeh, Pan & Shen, Machines 2023, 11, 152
#   datasheet = PI / NI product conventions (docs/background.md#the-rig)
#   assumed  = a plausible value where no source gives one
#   tuned    = the PI baseline's gains from configs/sim.yaml (`piezo-rt tune pi`, docs/tuning.md)

daq:
  backend: sim                  # sim | daqmx
  clock: realtime               # sim pacing: virtual (as fast as possible) | realtime (clock_nanosleep)
  sample_rate_hz: 20000         # Hz; loop rate = AI sample clock (assumed: PI E-727 servo rate; paper: not stated)
  device: Dev1                  # NI-DAQmx device name
  product_type: PCIe-6346       # datasheet (paper says PCI-6346)
  ai_channel: Dev1/ai0          # E-509 sensor monitor output
  ai_terminal: DIFF             # AI terminal configuration
  ai_min_v: -10.0               # V, AI range (datasheet: NI 6346 ±10 V)
  ai_max_v: 10.0                # V
  ai_bits: 16                   # bit (datasheet: NI 6346, 16 bit)
  ao_channel: Dev1/ao0          # E-503 amplifier input
  ao_min_v: -10.0               # V, AO range (assumed ±10 V)
  ao_max_v: 10.0                # V
  ao_bits: 16                   # bit (assumed)
  convert_late_errors_to_warnings: true  # DAQmx real-time property
  wait_mode: poll               # DAQmx WaitForNextSampClkWaitMode: poll (spin: lowest latency, one core) | wait_for_interrupt
  warmup_iterations: 100        # samples, DAQmx NumOfWarmupIters
  timeout_s: 1.0                # s, wait-for-clock timeout

sensor:                         # controller-side E-509 calibration: the one place V -> nm
  nm_per_v: 10000.0             # nm/V (assumed: 0-10 V over 100 µm)
  offset_nm: 0.0                # nm at 0 V

controller:
  law: boundary_layer           # eq. (27) exactly | tracking_smc | sgn (eq. 20) | pi
  time_unit_s: 1.0e-3           # s, time unit τ of λ, δ, μ, ξ, ε (assumed: 1 ms; paper: not stated)
  r: 4                          # relative degree (paper)
  lambdas: [12.0, 48.0, 64.0]   # λ2, λ1, λ0 in 1/τ^k: (s+4)^3 (paper)
  rho1: 0.0                     # V per nm/τ^3 (paper: 0)
  rho2: 0.7                     # V (paper)
  eps: 10.0                     # nm/τ^3, boundary layer ε (paper)
  ki_v_per_nm_s: 0.0            # V/(nm·s), tracking_smc's integral (paper: none)
  bump_time_s: 0.01             # s, an output step from a parameter change fades with this time constant
  resume_time_s: 0.003          # s, after missed samples the command blends from its held value
  feedforward:
    enabled: false              # paper: none
  learning:                     # a learned feedforward for periodic references (docs/learning.md; off)
    enabled: false
    gain: 0.5                   # learning gain α of L = α G⁻¹
    cutoff_hz: 1500.0           # Hz, -3 dB of the zero-phase Q filter
    periods: 1                  # periods of error averaged into one update
    bound_fraction: 0.1         # the table's bound: fraction of u_max_v - u_min_v
  pi:                           # PI baseline (Table 2): the gains of configs/sim.yaml, tuned there
    kp_v_per_nm: 9.999999999999996e-11  # V/nm (tuned; paper 2.7 in unstated units)
    ki_v_per_nm_s: 0.05681298150661348  # V/(nm·s) (tuned; paper 0.42 in unstated units)

filters:                        # paper: none
  notch_hz: []
  notch_depth_db: []
  notch_width_hz: []

observer:
  delta: 1.0                    # 1/τ, δ of eq. 17 (paper)
  mu: 1.0                       # μ of eq. 17 (paper)
  xi: 1.0e7                     # ξ of eq. 17 (paper)
  alpha: 0.0                    # (nm/τ^4)/V, α·u term of eq. 16 (paper: model-free, 0)
  method: bilinear              # discretisation, chosen by measurement (tests/test_observer.py, docs/background.md#discretisation)

reference:                      # eq. 25: y_r = 312.5 + 312.5 sin(2π f t + 1.5π)
  kind: sine                    # sine | multisine | step | triangle | file
  offset_nm: 312.5              # nm (paper)
  amplitude_nm: 312.5           # nm (paper)
  freqs_hz: [1.0]               # Hz (paper: 1, 10, 50, 100)
  phase_rad: 4.71238898038469   # rad, 1.5π (paper)
  step_time_s: 0.0              # s (kind step)
  file: ""                      # samples file (kind file), one value per line, × amplitude_nm
  file_rate_hz: 0.0             # Hz (kind file)
  slew_nm_s: 1.0e6              # nm/s: amplitude/offset changes applied at this rate (bumpless)

safety:
  u_min_v: -1.0                 # V, lowest amplifier input (datasheet: E-503 accepts -2 V)
  u_max_v: 10.0                 # V, highest amplifier input (E-503 gain 10: 100 V at the piezo)
  slew_v_per_s: 2000.0          # V/s at the amplifier input (assumed: 0.1 V per sample at 20 kHz)
  sensor_min_v: -1.0            # V, trip below (E-509 0-10 V over the travel)
  sensor_max_v: 9.99            # V, trip above (the AI clips at 10 V)
  max_late_in_row: 2000         # clock edges missed in a row before a trip: 100 ms at 20 kHz, the most a preset allows
                                #   (sized for a desktop PC, which stalls a loop for tens of ms; a PREEMPT_RT rig keeps
                                #   ~10: hil/rig.yaml)
  max_late_per_s: 18000         # edges missed within one second before a trip: 90 % (a busy 2-core PC misses 35-83 %;
                                #   status warns above 1 %); the rig keeps 200
  ramp_down_s: 0.05             # s, every exit ramps the output to 0 V over this time

stage:                          # the simulated rig (sim backend and the fake NI-DAQmx driver)
  substeps: 2                   # integration steps per sample
  seed: 1                       # noise seed
  amplifier:                    # PI E-503
    gain: 10.0                  # V/V (datasheet)
    output_min_v: -20.0         # V (datasheet)
    output_max_v: 120.0         # V (datasheet)
    bandwidth_hz: 3000.0        # Hz into the piezo's capacitance (assumed)
  piezo:
    nm_per_v: 1000.0            # nm per piezo volt (estimate, docs/background.md#the-rig: 100 µm at 100 V)
    hysteresis:                 # Prandtl-Ishlinskii: 5.4 % at 625 nm, 10.3 % over the stroke (`experiment ... stage`)
      model: prandtl_ishlinskii # prandtl_ishlinskii | bouc_wen | none
      linear_weight: 0.5        # weight of the threshold-0 operator (assumed)
      thresholds_v: [0.1, 0.5, 2.0, 6.0, 15.0, 30.0]   # V at the piezo (assumed)
      weights: [0.06, 0.06, 0.08, 0.1, 0.1, 0.1]       # (assumed, fitted to PI's 2 % / 10-15 %)
      rate_s_per_v: 0.0         # s/V, rate dependence r(1 + β|dv/dt|) (assumed: off)
      bw_a: 0.40648             # Bouc-Wen (Flores & Rakotondrabe 2023), used when model: bouc_wen
      bw_b: 0.00833             # 1/V
      bw_gamma: 0.00833         # 1/V
      bw_dp: 1.0773
    creep:
      gamma: 0.01               # per decade (datasheet: PI 0.01-0.02)
      time_constants_s: [0.1, 1.0, 10.0, 100.0]  # s, one lag per decade
  mechanics:
    resonance_hz: 700.0         # Hz (assumed, docs/background.md#the-rig: 0.5-1 kHz)
    damping_ratio: 0.05         # (assumed: lightly damped flexure)
    second_resonance_hz: null   # Hz, a second mode in parallel (null: none)
    second_damping_ratio: 0.05  # its damping ratio
    second_gain_fraction: 0.0   # its share of the static gain
  sensor:                       # PI E-509 as simulated (the truth)
    nm_per_v: 10000.0           # nm/V (assumed: 0-10 V over 100 µm)
    offset_v: 0.0               # V
    bandwidth_hz: 5000.0        # Hz (assumed)
    noise_nm_rms: 2.0           # nm rms at the sample rate (issue: >= 2 nm)

daemon:
  socket_path: ""               # control socket; "": $XDG_RUNTIME_DIR/piezo-rt/control.sock (root: /run/piezo-rt)
  lock_dir: ""                  # per-device lock; "": the runtime dir above
  telemetry_dir: ""             # telemetry; "": $XDG_STATE_HOME/piezo-rt/telemetry (root: /var/lib/piezo-rt/telemetry)
  telemetry: true               # record every sample
  flush_interval_s: 0.2         # s; a SIGKILL loses at most this much telemetry
  ring_seconds: 4.0             # s of samples the telemetry ring holds (status judges limit cycles over two reference periods)
  telemetry_file_mb: 256.0      # MiB; rotate telemetry files at this size (about 2 min at 20 kHz)
  telemetry_max_total_mb: 16384.0  # MiB of telemetry kept in telemetry_dir, oldest deleted first (2.3 h at 20 kHz)
  telemetry_min_free_mb: 1024.0 # MiB; stop writing telemetry below this free space (status says since when)
  metrics_window_s: 1.0         # s, window of e_rms and latency statistics
  rt_priority: 0                # SCHED_FIFO priority of the loop thread, 1-49 (0: unchanged)
  cpu: -1                       # CPU for the loop thread (-1: unchanged)
  lock_memory: true             # mlockall
  allowed_uids: []              # uids allowed on the control socket besides root and our own
  allowed_users: []             # user names, as allowed_uids (resolved at start)
  allowed_gids: []              # gids allowed on the control socket
  allowed_groups: []            # group names allowed; the first is the socket's group
  max_clients: 16               # control connections at once (streams not counted)
  max_streams: 8                # telemetry stream subscribers at once
  client_idle_timeout_s: 10.0   # s, a connection without a request in progress is closed
  request_timeout_s: 10.0       # s, a request queued behind a busy handler is answered busy
  max_requests_per_s: 50.0      # 1/s per connection
  stream_block_s: 0.02          # s, a telemetry stream subscriber gets a block this often
  stream_queue_blocks: 64       # blocks queued per subscriber; a slower one loses the oldest (and is told)
  trip_capture_s: 0.5           # s before a trip (and the ramp) kept in a file of its own; <= ring_seconds
  max_trajectory_samples: 262144  # longest trajectory loaded at run time (two banks preallocated, 16 B/sample)
  start_settle_s: 1.0           # s, piezo-rt start returns once the daemon has run this long (a trip in it: exit 4)

experiment:
  settle_s: 1.0                 # s discarded before the e_rms window
  window_s: 2.0                 # s, the steady-state window (whole periods of 1-100 Hz)
  derivatives_band_hz: 10.0     # Hz, band of the true derivatives (the low-pass differentiator's q/2π)
  derivatives_xi: 1.0e7         # ξ of that observer (paper)
  derivatives_time_unit_s: 0.3  # s, observer time unit for the derivatives experiment (docs/background.md#time-unit)
