# piezo_rt — the simulated rig with the product's controller (the default config).
# The controller was made as a lab makes it on a new rig (docs/tuning.md, "The whole procedure"):
#   piezo-rt identify configs/sim.yaml --out model.yaml
#       resonance 699.2 Hz, ζ 0.0533, static gain 10005 nm/V,
#       fit 0.23 dB rms (truth: 700 Hz, 0.05, 10000 nm/V)
#   piezo-rt tune configs/sim.yaml --stage model.yaml --keep-stage --out configs/sim.yaml
#       tracking_smc: gain margin 9.2 dB, phase margin 72.8 deg, crossover 202 Hz on the model;
#       worst multi-sine e_rms over the family 124.5 nm (gain x0.5); steps and full-stroke triangle
#       passed on every member; 86 s on 2 cores
#   piezo-rt tune pi configs/sim.yaml --stage model.yaml --keep-stage --fixed-filters --out configs/sim.yaml
#       the PI baseline: gain margin 11.3 dB, phase margin 81.5 deg, crossover 92 Hz on the model;
#       worst multi-sine e_rms over the family 317.2 nm (gain x0.5); 42 s on 2 cores
# so the stage: section below is the simulated truth, and the controller knows only the identified model.
# Units are in the key names; each value says where it comes from:
#   paper     = Yeh, Pan & Shen, Machines 2023, 11, 152
#   datasheet = PI / NI product conventions (docs/background.md#the-rig)
#   assumed   = a plausible value where no source gives one
#   tuned     = found by `piezo-rt tune` on the identified model (docs/tuning.md)
#   identified = from `piezo-rt identify` (docs/identify.md)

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
  law: tracking_smc             # tracking_smc (eq. 27 + feedforward + integral: the product) | boundary_layer (eq. 27) | sgn (eq. 20) | pi
  time_unit_s: 0.0007849494395232124  # s, time unit τ of λ, δ, μ, ξ, α, ε (tuned; paper: not stated, docs/background.md#time-unit)
  r: 4                          # relative degree (paper)
  lambdas: [12.0, 48.0, 64.0]   # λ2, λ1, λ0 in 1/τ^k: (s+4)^3 (paper)
  rho1: 0.0                     # V per nm/τ^3 (paper: 0)
  rho2: 2.0                     # V: the feedback's authority (the feedforward and the integral carry the stroke)
  eps: 28212088.810423966       # nm/τ^3, boundary layer ε (tuned as the law's gain ρ2/ε; paper 10): the law is linear inside
  ki_v_per_nm_s: 0.12284019548917402  # V/(nm·s), integral action outside the saturating law (tuned)
  bump_time_s: 0.01             # s, an output step from a parameter change fades with this time constant
  resume_time_s: 0.003          # s, after missed samples the command blends from its held value (no ringing)
  feedforward:                  # equivalent control from the identified model (piezo-rt tune copies it)
    enabled: true
    gain_nm_per_v: 10005.239920991864  # sensor nm per AO volt, the identified static gain
    preview_s: 0.00028022145310278  # s, the reference ahead by the stage's and the notch's delay
    linear_weight: 0.39353115253768084  # the identified hysteresis, normalised (Σ weights = 1), thresholds in AO volts
    thresholds_v: [0.005193818699694695, 0.05449987789546823, 0.13955937848763553, 0.22332676521496317, 0.5718791629741609, 0.9151368037381689, 1.464427144365026, 2.3434166917918895, 3.75, 5.625]
    weights: [0.15461798581532293, 0.09148186633395208, 0.0009986600014532535, 0.058160160671805655, 0.08364989234578996, 0.04068865965678125, 0.051385961912157066, 0.0849329309314727, 0.03932294982296305, 0.0012297799706213475]
  learning:                     # a learned feedforward for periodic references (docs/learning.md; off)
    enabled: false
    gain: 0.5                   # learning gain α of L = α G⁻¹
    cutoff_hz: 1500.0           # Hz, -3 dB of the zero-phase Q filter
    periods: 1                  # periods of error averaged into one update
    bound_fraction: 0.1         # the table's bound: fraction of u_max_v - u_min_v
  pi:                           # PI baseline (Table 2), tuned by the same robust rule: `piezo-rt tune pi --fixed-filters`
    kp_v_per_nm: 9.999999999999996e-11  # V/nm (tuned; paper 2.7 in unstated units)
    ki_v_per_nm_s: 0.05681298150661348  # V/(nm·s) (tuned; paper 0.42 in unstated units)

filters:                        # notch on the command at the identified resonance (tuned width)
  notch_hz: [699.23268641502]   # Hz
  notch_depth_db: [20.0]        # dB
  notch_width_hz: [370.9826007135388]  # Hz

observer:
  delta: 1.0                    # 1/τ, δ of eq. 17 (paper)
  mu: 1.0                       # μ of eq. 17 (paper)
  xi: 36548.158701842454         # ξ of eq. 17 (tuned; paper 1e7)
  alpha: 0.5561025997525075     # (nm/τ^4)/V, α·u term of eq. 16 (tuned; paper: model-free, not stated)
  method: bilinear              # discretisation, chosen by measurement (tests/test_observer.py, docs/background.md#discretisation)

reference:                      # eq. 25: y_r = 312.5 + 312.5 sin(2π f t + 1.5π)
  kind: sine                    # sine | multisine | step | triangle | file | move | raster (docs/motion.md)
  offset_nm: 312.5              # nm (paper)
  amplitude_nm: 312.5           # nm (paper)
  freqs_hz: [1.0]               # Hz (paper: 1, 10, 50, 100)
  phase_rad: 4.71238898038469   # rad, 1.5π (paper)
  step_time_s: 0.0              # s (kind step)
  step_slewed: false            # kind step: move at slew_nm_s instead of jumping
  file: ""                      # samples file (kind file), one value per line, × amplitude_nm
  file_rate_hz: 0.0             # Hz (kind file)
  slew_nm_s: 1.0e6              # nm/s: amplitude/offset changes applied at this rate (bumpless)
  raster_shape: triangle        # kind raster: triangle | sawtooth lines
  raster_lines: 0               # kind raster: lines, then a hold (0: continuous)
  raster_usable: 0.8            # kind raster: fraction of a line at constant speed (telemetry flag line)

motion:                         # piezo-rt move, Client.move (docs/motion.md)
  max_speed_nm_s: 2.0e5         # nm/s, top speed of a move (assumed; <= the slew limits)
  max_accel_nm_s2: 5.0e8        # nm/s², acceleration bound of moves and raster turnarounds (assumed)
  on_target_nm: 10.0            # nm, on target: |e| at most this (assumed: 5 x the 2 nm rms sensor noise)
  settle_s: 0.01                # s, ... for this long (PI's settle window; assumed)

safety:
  u_min_v: -1.0                 # V, lowest amplifier input (datasheet: E-503 accepts -2 V)
  u_max_v: 10.0                 # V, highest amplifier input (E-503 gain 10: 100 V at the piezo)
  slew_v_per_s: 5000.0          # V/s at the amplifier input (assumed: 0.25 V per sample at 20 kHz; a 40 µm, 100 Hz sine needs 2500)
  sensor_min_v: -1.0            # V, trip below (E-509 0-10 V over the travel)
  sensor_max_v: 9.99            # V, trip above (the AI clips at 10 V)
  max_late_in_row: 2000         # clock edges missed in a row before a trip: 100 ms at 20 kHz, the most a preset allows
                                #   (sized for a desktop PC, which stalls a loop for tens of ms; a PREEMPT_RT rig keeps
                                #   ~10: hil/rig.yaml)
  max_late_per_s: 18000         # edges missed within one second before a trip: 90 % (a busy 2-core PC misses 35-83 %;
                                #   status warns above 1 %); the rig keeps 200
  ramp_down_s: 0.05             # s, every exit ramps the output to 0 V over this time
  max_error_nm: 10000.0         # nm, following-error trip: |e| above this ... (10 % of the stroke)
  max_error_s: 0.005            # s, ... for this long (servo off on motion error)
  max_u_hf_rms_v: 0.1           # V, oscillation trip: the command's rms above 1 kHz (10 x the tuning's quiet bound)
  u_hf_window_s: 0.02           # s, window of that rms
  max_e_hf_rms_nm: 500.0        # nm, oscillation trip: the error's rms above 100 Hz the reference does not explain
  max_chatter_s: 0.0            # s, chatter trip: command above 1 kHz over half max_u_hf_rms_v this long (0: off)

stage:                          # the simulated rig (sim backend and the fake NI-DAQmx driver)
  substeps: 2                   # integration steps per sample
  seed: 1                       # noise seed
  extra_delay_samples: 0        # samples of AO delay beyond HWTSP's one (the tuning's family adds one)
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

verify:                         # piezo-rt verify: a multi-sine on the reference of the running loop (docs/verify.md)
  offset_nm: 5000.0             # nm, operating point held during the measurement
  amplitude_nm: 20.0            # nm rms of the multi-sine (small: the loop's small-signal margins)
  f_min_hz: 10.0                # Hz, lowest line and line spacing
  f_max_fraction: 0.45          # highest line / sample rate
  lines: 120                    # log-spaced lines
  periods: 12                   # measured periods (one more, faded in, discarded)
  ramp_s: 0.2                   # s, raised-cosine ramp to the operating point
  settle_s: 0.5                 # s, hold before the multi-sine

identify:                       # piezo-rt identify: open loop around an operating point (safe defaults)
  operating_point_v: 2.0        # V at the amplifier input (20 µm on this stage)
  amplitude_v: 0.05             # V rms of the multi-sine
  f_min_hz: 5.0                 # Hz, lowest line and line spacing
  f_max_fraction: 0.45          # highest line / sample rate
  lines: 100                    # log-spaced lines (at least 50 distinct after rounding)
  periods: 8                    # measured periods (one more discarded)
  triangle_hz: 1.0              # Hz, hysteresis triangles (paper: 1 Hz)
  minor_span_nm: 625.0          # nm, span of the minor loop (paper: 625 nm)
  large_min_v: 0.5              # V, bottom of the large loop
  large_max_v: 8.0              # V, top of the large loop (lowered to stay inside the sensor's range)
  creep_s: 2.0                  # s, hold at the operating point for the creep
