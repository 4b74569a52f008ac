#!/usr/bin/env bash
# The whole test suite, as README.md and .ci/run call it. The cross-process
# tests start their own redis-server on a free port and spawn the real
# `twintune` binary, so both must exist first; the dashboard tests drive
# Debian's headless Chromium through its chromedriver.
set -euo pipefail
cd "$(dirname "$0")/.."

missing=()
command -v redis-server >/dev/null 2>&1 || missing+=(redis-server)
command -v chromium >/dev/null 2>&1 || missing+=(chromium)
command -v chromedriver >/dev/null 2>&1 || missing+=(chromium-driver)
if [ "${#missing[@]}" -gt 0 ]; then
    echo "installing the Debian packages the tests need: ${missing[*]}" >&2
    sudo=""
    [ "$(id -u)" = 0 ] || sudo=sudo
    $sudo apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends "${missing[@]}"
fi

# grpcio's own reflection client, for the reflection test (a client nobody
# here wrote)
if ! python3 -c "import grpc_reflection.v1alpha.reflection_pb2_grpc" >/dev/null 2>&1; then
    echo "installing the Python packages the tests need: grpcio grpcio-reflection" >&2
    pkgs=("grpcio==1.86.1" "grpcio-reflection==1.85.5")
    # (a distribution's own Python marks itself externally managed)
    python3 -m pip install --quiet --disable-pip-version-check "${pkgs[@]}" ||
        python3 -m pip install --quiet --disable-pip-version-check --break-system-packages "${pkgs[@]}"
fi

cargo build --locked -p twintune
cargo test --locked --workspace "$@"
