#!/usr/bin/env bash
# The rig phase under the peer protocol (../shared/peers/README.md), per crystal:
#   1. `twintune rig-sim` on a free port (the crystal file, --seed S);
#   2. `twintune tune --device tcp://...` against it (wall time recorded);
#   3. "continue": refine_peer.py on the SAME device, in the state the tuning left
#      (every simulate under the law the tuning ran, through a wrapper);
#   4. "fresh": refine_peer.py on a second, freshly started rig-sim (same crystal, seed);
# then scripts/rig_compare.py summarises everything (markdown to stdout,
# OUT/summary.json and OUT/summary.md).
#
# It builds nothing. The binary (--twintune PATH or TWINTUNE=PATH, default
# target/release/twintune) is waited for (polled every 30 s) and copied to
# target/rig-compare/bin/twintune-<ts> (RIGCMP_BASE to change), and the copy is used, so a rebuild of the
# original cannot change it mid-run.
#
# usage: scripts/rig_compare.sh [--crystals "A.toml B.toml" | A.toml,B.toml]
#          [--config TUNE.toml] [--out DIR] [--repeat N] [--trials N] [--width W]
#          [--seed S] [--peer refine_peer.py] [--twintune BIN] [--no-wait] [--quick]
#   --quick: repeat 3, crystals examples/crystal.toml examples/crystal-b.toml
#            (explicit --repeat/--crystals still win)
# Relative paths (crystals, --config, --out, TWINTUNE) are relative to the repo root.
# Summary of an existing (even partial) run: python3 scripts/rig_compare.py DIR
set -uo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"

ts=$(date +%Y%m%d-%H%M%S)
crystals="" config="" out="" repeat="" trials=20 width=0.1 seed=1 quick=0 wait=1
peer="$root/../shared/peers/refine_peer.py"
bin="${TWINTUNE:-$root/target/release/twintune}"
base="${RIGCMP_BASE:-$root/target/rig-compare}"

die() { echo "rig_compare: $*" >&2; exit 2; }
while [ $# -gt 0 ]; do
  case "$1" in
    --crystals) crystals=${2:?}; shift 2 ;;
    --config) config=${2:?}; shift 2 ;;
    --out) out=${2:?}; shift 2 ;;
    --repeat) repeat=${2:?}; shift 2 ;;
    --trials) trials=${2:?}; shift 2 ;;
    --width) width=${2:?}; shift 2 ;;
    --seed) seed=${2:?}; shift 2 ;;
    --peer) peer=${2:?}; shift 2 ;;
    --twintune) bin=${2:?}; shift 2 ;;
    --no-wait) wait=0; shift ;;
    --quick) quick=1; shift ;;
    -h|--help) sed -n '2,21p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
    *) die "unknown option $1 (see --help)" ;;
  esac
done
if [ -z "$crystals" ]; then
  if [ $quick = 1 ]; then crystals="examples/crystal.toml examples/crystal-b.toml"
  else crystals="examples/crystal.toml examples/crystal-b.toml examples/heldout/c1.toml examples/heldout/c4.toml"; fi
fi
crystals=${crystals//,/ }
[ -n "$repeat" ] || { [ $quick = 1 ] && repeat=3 || repeat=10; }
[ -n "$out" ] || out="$base/run-$ts"
for c in $crystals; do [ -f "$c" ] || die "crystal file $c not found"; done
[ -z "$config" ] || [ -f "$config" ] || die "config $config not found"
[ -f "$peer" ] || die "peer script $peer not found"
[ -n "$config" ] && config=$(cd "$(dirname "$config")" && pwd)/$(basename "$config")
peer=$(cd "$(dirname "$peer")" && pwd)/$(basename "$peer")

if ! python3 -c 'import optuna, cmaes' 2>/dev/null; then
  echo "rig_compare: Python needs optuna and cmaes (Optuna's CMA-ES sampler):" >&2
  echo "    pip install optuna cmaes" >&2
  exit 2
fi

# The binary: wait until it exists and runs, then copy it.
while ! { [ -x "$bin" ] && "$bin" --help >/dev/null 2>&1; }; do
  [ $wait = 1 ] || die "binary $bin missing or not runnable"
  echo "$(date +%T) waiting for $bin (polling every 30 s)" >&2
  sleep 30
done
mkdir -p "$base/bin" "$out"
tt="$base/bin/twintune-$(date +%Y%m%d-%H%M%S)"
[ -e "$tt" ] && tt="$tt-$$"
cp "$bin" "$tt" && chmod +x "$tt"
out=$(cd "$out" && pwd)
sha=$(sha256sum "$tt" | cut -c1-16)
# refine method: the config's [rig.refine] method, else the built-in config's (compiled in)
if [ -n "$config" ]; then
  method=$(awk '/^\[rig.refine\]/{f=1;next} /^\[/{f=0} f && /^method/' "$config" | sed 's/.*= *"\(.*\)".*/\1/')
  [ -n "$method" ] || method="(config has none: the binary's default)"
else
  # the embedded examples/tune.toml's own line, not the first such text in
  # the binary (doc strings and messages quote other methods)
  method=$(grep -a -o '^method = "[a-z_]*"' "$tt" | head -1 | sed 's/.*"\(.*\)"/\1/')
  [ -n "$method" ] || method="random_walk (no method field in the built-in config)"
fi
git_rev=$(git -C "$root" rev-parse --short HEAD 2>/dev/null || echo unknown)
git_dirty=$(git -C "$root" status --porcelain 2>/dev/null | grep -c . || true)

python3 - "$out/meta.json" <<PY
import json, sys
json.dump({"started": "$ts", "source_binary": "$bin", "binary": "$tt", "binary_sha256_16": "$sha",
           "git_rev": "$git_rev", "git_dirty_files": int("$git_dirty" or 0),
           "binary_mtime": "$(date -r "$bin" +%FT%T 2>/dev/null)",
           "config": "$config" or None, "crystals": "$crystals".split(), "repeat": $repeat,
           "trials": $trials, "width": $width, "seed": $seed, "peer": "$peer",
           "quick": bool($quick), "refine_method": "$method"}, open(sys.argv[1], "w"), indent=1)
PY
echo "rig_compare: out $out, binary $tt (sha256 $sha, from $bin), repeat $repeat, trials $trials, refine method $method"

pids=()
cleanup() { for p in "${pids[@]:-}"; do [ -n "$p" ] && kill "$p" 2>/dev/null; done; }
trap cleanup EXIT
trap 'exit 130' INT TERM

now() { date +%s.%N; }
since() { awk -v a="$1" -v b="$(now)" 'BEGIN { printf "%.2f", b - a }'; }
# step NAME CRYSTAL SECONDS RC: one line of steps.jsonl
step() { printf '{"crystal": "%s", "step": "%s", "seconds": %.2f, "rc": %s}\n' "$2" "$1" "$3" "$4" >> "$out/steps.jsonl"
         printf '%s  %-10s %-9s %8.1f s  rc %s\n' "$(date +%T)" "$2" "$1" "$3" "$4"; }

# start_sim CRYSTAL LOG: starts a rig-sim on a free port; sets sim_pid, sim_port
start_sim() {
  "$tt" rig-sim --listen 127.0.0.1:0 --crystal "$1" --seed "$seed" > "$2" 2>&1 &
  sim_pid=$!; pids+=("$sim_pid"); sim_port=""
  for _ in $(seq 100); do
    sim_port=$(sed -n 's/.*listening on 127\.0\.0\.1:\([0-9]*\).*/\1/p' "$2" | head -1)
    [ -n "$sim_port" ] && (exec 3<>"/dev/tcp/127.0.0.1/$sim_port") 2>/dev/null && return 0
    kill -0 "$sim_pid" 2>/dev/null || break
    sleep 0.1
  done
  echo "rig_compare: rig-sim for $1 did not come up:" >&2; cat "$2" >&2
  return 1
}
stop_sim() { kill "$1" 2>/dev/null; wait "$1" 2>/dev/null; }

# peer COND CRYSTAL_NAME PORT DIR
# The peer script runs `twintune simulate --params` with no law, which is
# the paper's: its trials and re-runs go through a wrapper that adds the law
# the controller was tuned under (result.json optimize.law) and the rig's
# drift the campaign ran it with (optimize.drift, as a loop config), so every
# controller is judged, and the samplers search, under that one loop.
peer() {
  local t0 rc law wrap loop; t0=$(now)
  law=$(python3 -c 'import json, sys; print(json.load(open(sys.argv[1]))["optimize"]["law"])' "$4/tune/result.json") || return 1
  loop="$4/loop.toml"
  python3 - "$4/tune/result.json" "$loop" <<'PY' || return 1
import json, sys
o = json.load(open(sys.argv[1]))["optimize"]
d = o.get("drift")
with open(sys.argv[2], "w") as f:
    f.write(f'law = "{o["law"]}"\n')
    if d:
        f.write(f'drift = {{ decay = {d["decay"]!r}, um_per_v2 = {d["um_per_v2"]!r} }}\n')
PY
  wrap="$4/twintune-$law"
  cat > "$wrap" <<SH
#!/bin/sh
if [ "\$1" = simulate ]; then exec "$tt" "\$@" --law "$law" --config "$loop"; fi
exec "$tt" "\$@"
SH
  chmod +x "$wrap"
  python3 "$peer" "$wrap" "tcp://127.0.0.1:$3" "$4/tune/result.json" "$trials" "$width" "$repeat" \
    > "$4/$1.jsonl" 2> "$4/$1.err"
  rc=$?
  step "$1" "$2" "$(since "$t0")" $rc
}

for c in $crystals; do
  name=$(echo "${c%.toml}" | sed 's#^examples/##; s#/#-#g')
  d="$out/$name"; mkdir -p "$d/tune"
  start_sim "$c" "$d/rig-sim-tune.log" || { step rig-sim "$name" 0 1; continue; }
  echo "$(date +%T)  $name: rig-sim on port $sim_port, tuning"
  t0=$(now)
  "$tt" tune --device "tcp://127.0.0.1:$sim_port" --out "$d/tune" ${config:+--config "$config"} \
    > "$d/tune.log" 2>&1 < /dev/null
  rc=$?
  step tune "$name" "$(since "$t0")" $rc
  if [ $rc != 0 ] || [ ! -f "$d/tune/result.json" ]; then
    tail -5 "$d/tune.log"; stop_sim "$sim_pid"; continue
  fi
  grep -E '^(model|optimize|rig|final|rig time) ' "$d/tune.log" | sed 's/^/    /'
  peer continue "$name" "$sim_port" "$d"
  stop_sim "$sim_pid"
  start_sim "$c" "$d/rig-sim-fresh.log" || { step rig-sim "$name" 0 1; continue; }
  peer fresh "$name" "$sim_port" "$d"
  stop_sim "$sim_pid"
  python3 "$root/scripts/rig_compare.py" "$out" --quiet || true
done

python3 "$root/scripts/rig_compare.py" "$out"
