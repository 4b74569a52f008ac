#!/usr/bin/env bash
# The paper's comparison (section 5) on this project's own surrogate: random
# walk with 5000 evaluations against the BLX-alpha GA with 18,000 evaluations,
# several populations, alphas and seeds. Writes results/ (JSON per run,
# histories) and prints a summary table. Usage: scripts/compare.sh [quick]
set -euo pipefail
cd "$(dirname "$0")/.."
[ -n "${SKIP_BUILD:-}" ] || cargo build --release -p twintune
T=target/release/twintune
out=results; mkdir -p $out
quick=${1:-}
if [ "$quick" = quick ]; then pops="100 200"; alphas="0.3 0.5"; seeds="1"; ga_budget=2000; rw_budget=1000; chains=4
else pops="1000 2000 3000 5000"; alphas="0.1 0.3 0.5"; seeds="1 2 3"; ga_budget=18000; rw_budget=5000; chains=1; fi
[ -f $out/train.csv ] || $T dataset collect --crystal examples/crystal.toml --samples 13000 --seed 11 --out $out/train.csv
[ -f $out/crystal.model ] || $T model train --data $out/train.csv --preset compact --seed 11 --out $out/crystal.model > $out/train.json
for s in $seeds; do
  $T optimize --model $out/crystal.model --algo rw --chains $chains --budget $rw_budget --seed $s --json \
     --history $out/rw-s$s.csv > $out/rw-s$s.json
  for p in $pops; do for a in $alphas; do
    cfg=$out/ga-p$p-a$a.toml
    printf '[ga]\npopulation_size = %s\nblx_alpha = %s\ngenerations = 1000000\nbudget = %s\n' $p $a $ga_budget > $cfg
    $T optimize --model $out/crystal.model --algo ga --chains 1 --config $cfg --seed $s --json \
       --history $out/ga-p$p-a$a-s$s.csv > $out/ga-p$p-a$a-s$s.json
  done; done
done
python3 - "$out" <<'PY'
import json, glob, sys, statistics, os
out = sys.argv[1]
rows = {}
for f in sorted(glob.glob(f"{out}/*-s*.json")):
    key = os.path.basename(f).rsplit("-s", 1)[0]
    d = json.load(open(f))
    rows.setdefault(key, []).append((d["best_cost"], d["evaluations"]))
print(f"{'run':<16} {'seeds':>5} {'evals':>7} {'median J':>12} {'min J':>12} {'max J':>12}")
for k, v in rows.items():
    js = [c for c, _ in v]
    print(f"{k:<16} {len(v):>5} {v[0][1]:>7} {statistics.median(js):>12.0f} {min(js):>12.0f} {max(js):>12.0f}")
PY
