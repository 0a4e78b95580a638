#!/usr/bin/env bash
# Table 1 on the rig: the eq. (25) sine at 1, 10, 50, 100 Hz, e_rms from each run's summary.
set -euo pipefail
cfg=${1:?usage: hil/table1.sh CONFIG}
settle=$(python3 -c "import yaml,sys; print(yaml.safe_load(open('$cfg'))['experiment']['settle_s'])")
for f in 1 10 50 100; do
  tmp=$(mktemp --suffix=.yaml)
  python3 - "$cfg" "$tmp" "$f" <<'PY'
import sys, yaml
c = yaml.safe_load(open(sys.argv[1]))
c["reference"].update(kind="sine", freqs_hz=[float(sys.argv[3])], offset_nm=312.5, amplitude_nm=312.5)
yaml.safe_dump(c, open(sys.argv[2], "w"))
PY
  out=$(piezo-rt run "$tmp" --duration 5 --json)
  python3 -c "import json,sys; s=json.loads(sys.argv[1]); print(f'f = $f Hz: e_rms {s[\"e_rms_nm\"]:.2f} nm ({100*s[\"e_rms_nm\"]/625:.2f} %), slew-limited {100*(s[\"slew_limited_fraction\"] or 0):.2f} %, u above 1 kHz {1e3*(s[\"u_hf_rms_v\"] or 0):.1f} mV, limit cycle {s[\"limit_cycle\"]}, late {s[\"late\"]}, trip {s[\"trip\"]}')" "$out"
  rm -f "$tmp"
done
echo "(e_rms over t >= ${settle} s of each 5 s run)"
