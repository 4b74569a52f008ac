#!/usr/bin/env bash
# The whole test suite, as README.md and .ci/run call it. The cross-process
# tests start their own redis-server on a free port and spawn the real
# `twintune` binary, so both must exist first.
set -euo pipefail
cd "$(dirname "$0")/.."

if ! command -v redis-server >/dev/null 2>&1; then
    echo "redis-server missing: installing the Debian package redis-server" >&2
    if [ "$(id -u)" = 0 ]; then
        apt-get update -qq && apt-get install -y -qq redis-server
    else
        sudo apt-get update -qq && sudo apt-get install -y -qq redis-server
    fi
fi

cargo build --locked -p twintune
cargo test --locked --workspace "$@"
