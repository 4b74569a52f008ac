#!/bin/bash
# The sensor on the model, A/B on one network (RESULTS.md, "The sensor on
# the model"): per crystal, 4,000 `rests` pulses (seed 1), one model trained
# with its sensor (--sensor) and one without (the same weights), each
# model's GA optimum (GA seeds 0 and 1, the pulse train under
# examples/tune.toml's [loop], [start], [bounds] and [ga]) run on its own
# model and on the crystal (6 noise seeds).
#
# Other arms: --arm NAME=FLAGS (repeated; `model train` flags, e.g.
# --arm preisach="--twin preisach --sensor" --arm network= for RESULTS.md,
# "A Preisach twin"); without one, the sensor=--sensor and exact= arms.
#
# usage: scripts/sensor_compare.sh [--twintune BIN] [--out DIR] [--arm NAME=FLAGS]... CRYSTAL.toml...
set -euo pipefail
B=target/release/twintune
OUT=target/sensor-compare
ARMS=()
while [ $# -gt 0 ]; do
  case "$1" in
    --twintune) B=$2; shift 2 ;;
    --out) OUT=$2; shift 2 ;;
    --arm) ARMS+=("$2"); shift 2 ;;
    *) break ;;
  esac
done
[ $# -gt 0 ] || { echo "usage: $0 [--twintune BIN] [--out DIR] [--arm NAME=FLAGS]... CRYSTAL.toml..." >&2; exit 2; }
[ ${#ARMS[@]} -gt 0 ] || ARMS=("sensor=--sensor" "exact=")
B=$(realpath "$B")
mkdir -p "$OUT"
# optimize's config and simulate's loop config, cut from examples/tune.toml
python3 - "$OUT" <<'PY'
import re, sys
out = sys.argv[1]
opt, loop, keep, in_loop = [], [], False, False
for line in open("examples/tune.toml").read().splitlines():
    m = re.match(r"^\[([^\]]+)\]", line)
    if m:
        top = m.group(1).split(".")[0]
        keep = top in ("loop", "start", "bounds", "random_walk", "ga")
        in_loop = top == "loop"
    elif re.match(r"^(name|seed|populations)\s*=", line) and not keep:
        continue
    if keep or (not m and re.match(r"^(iterations|chains)\s*=", line)):
        opt.append(line)
    if in_loop:
        loop.append(re.sub(r"^\[loop\.?(.*)\]$", lambda g: f"[{g.group(1)}]" if g.group(1) else "", line))
open(f"{out}/optimize.toml", "w").write('reference = "pulse:40,100,200"\n' + "\n".join(opt) + "\n")
open(f"{out}/loop.toml", "w").write("\n".join(loop) + "\n")
PY
j() { python3 -c 'import json,sys; d=json.load(sys.stdin); print(round(d["cost"]), d["events"], d["plateau_end_error_um"])'; }
echo "| crystal | model | GA seed | J on its own model (events) | J on the crystal, mean of 6 (events) | passes (< 0.5 um) | crystal / model |"
echo "|---|---|---|---|---|---|---|"
for C in "$@"; do
  N=$(basename "$C" .toml); D="$OUT/$N"; mkdir -p "$D"
  "$B" dataset collect --crystal "$C" --samples 4000 --seed 1 --design rests --out "$D/d.csv" 2>/dev/null
  for arm in "${ARMS[@]}"; do
    m=${arm%%=*}
    # shellcheck disable=SC2086 # the flags split into words
    "$B" model train --data "$D/d.csv" ${arm#*=} --out "$D/$m.model" > "$D/$m.json" 2>/dev/null
  done
  for arm in "${ARMS[@]}"; do m=${arm%%=*}; for g in 0 1; do
    "$B" optimize --model "$D/$m.model" --algo ga --seed $g --config "$OUT/optimize.toml" --json > "$D/opt_${m}_$g.json" 2>/dev/null
    python3 -c "import json,sys; d=json.load(open(sys.argv[1])); open(sys.argv[2],'w').write(''.join(f'{k} = {v!r}\n' for k,v in d['best_params'].items()))" "$D/opt_${m}_$g.json" "$D/p_${m}_$g.toml"
    read -r oj oe _ < <("$B" simulate --model "$D/$m.model" --params "$D/p_${m}_$g.toml" --config "$OUT/loop.toml" --json 2>/dev/null | j)
    read -r cj ce cp < <(for s in 1 2 3 4 5 6; do "$B" simulate --crystal "$C" --seed $s --params "$D/p_${m}_$g.toml" --config "$OUT/loop.toml" --json 2>/dev/null | j; done \
      | awk '{j+=$1; e+=$2; if ($3<0.5) p++; n++} END {printf "%.0f %.1f %d/%d\n", j/n, e/n, p, n}')
    echo "| $N | $m | $g | $oj ($oe) | $cj ($ce) | $cp | $(python3 -c "print(f'{$cj/$oj:.2f}')") |"
  done; done
done
