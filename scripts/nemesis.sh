#!/usr/bin/env bash
# The nemesis (RELIABILITY.md, "Faults at random"): seeded schedules of
# overlapping faults over a whole cluster, checked by the history they left.
#   scripts/nemesis.sh [--seed S] [--schedules N] [--minutes M] [--faults a,b] [--mutant KIND]
# Prints one line; exits non-zero naming the first failed schedule's seed,
# whose logs stay under target/nemesis/schedule-SEED (rerun: --seed SEED --schedules 1).
set -euo pipefail
cd "$(dirname "$0")/.."
command -v redis-server >/dev/null 2>&1 || {
    echo "nemesis needs redis-server (apt-get install -y redis-server)" >&2
    exit 2
}
cargo build --locked -q -p twintune
cargo build --locked -q -p twintune-tests --bin nemesis
exec target/debug/nemesis "$@"
