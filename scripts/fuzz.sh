#!/usr/bin/env bash
# Runs every cargo-fuzz target (fuzz/) for SECONDS each, one after another, on
# a scratch copy of its seed corpus (fuzz/corpus-run/, ignored) so the
# committed seeds stay small. Exits non-zero if any target crashes; the
# crashing input is in fuzz/artifacts/<target>/.
# Usage: scripts/fuzz.sh [SECONDS] [TARGET...]   (default 60 s, all targets)
set -euo pipefail
cd "$(dirname "$0")/../fuzz"
secs=${1:-60}
shift || true
targets=("$@")
[ ${#targets[@]} -gt 0 ] || targets=(line_request line_reply line_framer campaign_spec crystal_file)

command -v cargo-fuzz >/dev/null || cargo install cargo-fuzz --locked
# -a: debug assertions and overflow checks, which the workspace's tests also run with
cargo +nightly fuzz build -a

failed=()
mkdir -p corpus-run
summary=corpus-run/summary.txt
printf '%-14s %8s %12s %8s %8s\n' target seconds execs corpus crashes > "$summary"
for t in "${targets[@]}"; do
  rm -rf "corpus-run/$t"
  cp -r "corpus/$t" "corpus-run/$t"
  log="corpus-run/$t.log"
  echo "== $t: ${secs}s"
  # keywords and edge numbers (fuzz/dict/) let the mutator reach deep fields soon
  case $t in line_*) dict=dict/line.dict ;; *) dict=dict/$t.dict ;; esac
  rc=0
  cargo +nightly fuzz run -a "$t" "corpus-run/$t" -- -dict="$dict" \
    -max_total_time="$secs" -timeout=30 -print_final_stats=1 >"$log" 2>&1 || rc=$?
  execs=$(sed -n 's/^stat::number_of_executed_units: *//p' "$log" | tail -1)
  took=$(sed -n 's/^Done [0-9]* runs in \([0-9]*\) second.*/\1/p' "$log" | tail -1)
  corpus=$(ls "corpus-run/$t" | wc -l)
  crashes=0
  if [ "$rc" -ne 0 ]; then
    crashes=1
    failed+=("$t")
    grep -E "panicked at|^Error|SUMMARY|Test unit written" "$log" | head -8 || tail -20 "$log"
  fi
  printf '%-14s %8s %12s %8s %8s\n' "$t" "${took:-?}" "${execs:-?}" "$corpus" "$crashes" | tee -a "$summary"
done
echo
cat "$summary"
if [ ${#failed[@]} -gt 0 ]; then
  echo "crashed: ${failed[*]} (inputs in fuzz/artifacts/, logs in fuzz/corpus-run/)" >&2
  exit 1
fi
