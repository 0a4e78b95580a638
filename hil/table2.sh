#!/usr/bin/env bash
# Table 2 on the rig: the multi-sine y_m, the config's law against the PI baseline (no feedforward, as the
# paper's) and the PI with the config's feedforward: e_rms and what it hides, from each run's summary.
set -euo pipefail
cfg=${1:?usage: hil/table2.sh CONFIG}
declare -A res
for row in smc pi pi_ff; do
  tmp=$(mktemp --suffix=.yaml)
  python3 - "$cfg" "$tmp" "$row" <<'PY'
import math, sys, yaml
c = yaml.safe_load(open(sys.argv[1]))
c["reference"].update(kind="multisine", freqs_hz=[1.0, 10.0, 50.0, 100.0], offset_nm=312.5, amplitude_nm=312.5,
                      phase_rad=1.5 * math.pi)
if c["controller"]["law"] in ("pi", "open_loop"):
    c["controller"]["law"] = "tracking_smc"
if sys.argv[3] != "smc":
    c["controller"]["law"] = "pi"
if sys.argv[3] == "pi":
    c["controller"]["feedforward"]["enabled"] = False
yaml.safe_dump(c, open(sys.argv[2], "w"))
PY
  out=$(piezo-rt run "$tmp" --duration 5 --json)
  python3 -c "import json,sys; s=json.loads(sys.argv[1]); print(f'$row ({s[\"law\"]}): e_rms {s[\"e_rms_nm\"]:.2f} nm, slew-limited {100*(s[\"slew_limited_fraction\"] or 0):.2f} %, u above 1 kHz {1e3*(s[\"u_hf_rms_v\"] or 0):.1f} mV, limit cycle {s[\"limit_cycle\"]}, late {s[\"late\"]}, trip {s[\"trip\"]}')" "$out"
  res[$row]=$(python3 -c "import json,sys; print(json.loads(sys.argv[1])['e_rms_nm'])" "$out")
  rm -f "$tmp"
done
python3 -c "s, p, f = ${res[smc]}, ${res[pi]}, ${res[pi_ff]}; print(f'ratio {s/p:.4f} against the PI baseline (paper 0.6579), {s/f:.4f} against the PI with feedforward')"
