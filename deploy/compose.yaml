# A one-machine twintune cluster: Redis (AOF), the coordinator and a standby
# on the same Redis (the standby takes over within seconds of the active
# one's death), two workers, a simulated rig (rig-sim) with its rig agent,
# and tracing (OpenTelemetry Collector -> Jaeger). From the repository root:
#   export TWINTUNE_OPERATOR_TOKEN=$(openssl rand -hex 24) \
#          TWINTUNE_WORKER_TOKEN=$(openssl rand -hex 24) TWINTUNE_RIG_TOKEN=$(openssl rand -hex 24)
#   docker compose -f deploy/compose.yaml up --build
# then, from the host (the operator token is the one campaign commands send):
#   TWINTUNE_TOKEN=$TWINTUNE_OPERATOR_TOKEN \
#     TWINTUNE_COORDINATOR=http://127.0.0.1:50051,http://127.0.0.1:50052 \
#     twintune campaign submit examples/campaign.toml --watch
# Jaeger's UI: http://127.0.0.1:16686, coordinator metrics: http://127.0.0.1:9090/metrics
name: twintune

services:
  redis:
    image: redis:7.4.2
    # AOF on, fsynced before each reply (as deploy/k8s/redis/redis.conf,
    # RELIABILITY.md); no RDB snapshots besides the AOF's base.
    # Reachable only on the compose network, so no ACL users here (the
    # Kubernetes manifests have them).
    command: [redis-server, --appendonly, "yes", --appendfsync, always, --save, ""]
    volumes:
      - redis-data:/data
    healthcheck:
      test: [CMD, redis-cli, ping]
      interval: 2s
      timeout: 2s
      retries: 30
    restart: unless-stopped

  coordinator:
    build:
      context: ..
      dockerfile: deploy/Dockerfile
    image: twintune:0.1.0
    command: [coordinator, --listen, 0.0.0.0:50051, --metrics, 0.0.0.0:9090]
    environment:
      TWINTUNE_REDIS: redis://redis:6379/0
      TWINTUNE_OPERATOR_TOKEN: ${TWINTUNE_OPERATOR_TOKEN:?export the three TWINTUNE_*_TOKEN variables first}
      TWINTUNE_WORKER_TOKEN: ${TWINTUNE_WORKER_TOKEN:?export the three TWINTUNE_*_TOKEN variables first}
      TWINTUNE_RIG_TOKEN: ${TWINTUNE_RIG_TOKEN:?export the three TWINTUNE_*_TOKEN variables first}
      OTEL_EXPORTER_OTLP_ENDPOINT: http://otel-collector:4317
      OTEL_SERVICE_NAME: twintune-coordinator
      RUST_LOG: info
    ports:
      - "50051:50051"
      - "9090:9090"
    depends_on:
      redis:
        condition: service_healthy
      otel-collector:
        condition: service_started
    # The image has no gRPC health probe; listing campaigns is a real RPC
    # (with the operator token, as any campaign call).
    healthcheck:
      test: [CMD-SHELL, "TWINTUNE_TOKEN=$$TWINTUNE_OPERATOR_TOKEN twintune campaign --coordinator http://127.0.0.1:50051 list"]
      interval: 5s
      timeout: 5s
      retries: 12
    # SIGTERM drains: no new leases, in-flight results applied and persisted.
    stop_grace_period: 60s
    restart: unless-stopped

  # The same coordinator on the same Redis. While the other holds the lease
  # it is a standby (health NOT_SERVING, every call UNAVAILABLE), so its
  # healthcheck asks only that the process lives; clients list both
  # addresses and use whichever serves. Either one, restarted after a
  # crash, comes back as the standby.
  coordinator-standby:
    build:
      context: ..
      dockerfile: deploy/Dockerfile
    image: twintune:0.1.0
    command: [coordinator, --listen, 0.0.0.0:50051, --metrics, 0.0.0.0:9090]
    environment:
      TWINTUNE_REDIS: redis://redis:6379/0
      TWINTUNE_OPERATOR_TOKEN: ${TWINTUNE_OPERATOR_TOKEN:?export the three TWINTUNE_*_TOKEN variables first}
      TWINTUNE_WORKER_TOKEN: ${TWINTUNE_WORKER_TOKEN:?export the three TWINTUNE_*_TOKEN variables first}
      TWINTUNE_RIG_TOKEN: ${TWINTUNE_RIG_TOKEN:?export the three TWINTUNE_*_TOKEN variables first}
      OTEL_EXPORTER_OTLP_ENDPOINT: http://otel-collector:4317
      OTEL_SERVICE_NAME: twintune-coordinator
      RUST_LOG: info
    ports:
      - "50052:50051"
      - "9091:9090"
    depends_on:
      # started once the first one serves, so that one takes the lease
      coordinator:
        condition: service_healthy
    healthcheck:
      test: [CMD-SHELL, "kill -0 1"]
      interval: 5s
      timeout: 5s
      retries: 12
    stop_grace_period: 60s
    restart: unless-stopped

  worker:
    build:
      context: ..
      dockerfile: deploy/Dockerfile
    image: twintune:0.1.0
    command: [worker, --threads, "2"]
    environment:
      TWINTUNE_COORDINATOR: http://coordinator:50051,http://coordinator-standby:50051
      TWINTUNE_TOKEN: ${TWINTUNE_WORKER_TOKEN:?export the three TWINTUNE_*_TOKEN variables first}
      OTEL_EXPORTER_OTLP_ENDPOINT: http://otel-collector:4317
      OTEL_SERVICE_NAME: twintune-worker
      RUST_LOG: info
    deploy:
      replicas: 2
    depends_on:
      coordinator:
        condition: service_healthy
    restart: unless-stopped

  # The simulated crystal as a device on the rig line protocol, on a virtual
  # clock: the agent's --time-scale sets the pace.
  rig-sim:
    build:
      context: ..
      dockerfile: deploy/Dockerfile
    image: twintune:0.1.0
    command: [rig-sim, --listen, 0.0.0.0:7878]
    environment:
      RUST_LOG: info
    restart: unless-stopped

  rig-agent:
    build:
      context: ..
      dockerfile: deploy/Dockerfile
    image: twintune:0.1.0
    command: [rig-agent, --rig-id, sim-1, --device, "tcp://rig-sim:7878", --time-scale, "100"]
    environment:
      TWINTUNE_COORDINATOR: http://coordinator:50051,http://coordinator-standby:50051
      TWINTUNE_TOKEN: ${TWINTUNE_RIG_TOKEN:?export the three TWINTUNE_*_TOKEN variables first}
      OTEL_EXPORTER_OTLP_ENDPOINT: http://otel-collector:4317
      OTEL_SERVICE_NAME: twintune-rig-agent
      RUST_LOG: info
    depends_on:
      coordinator:
        condition: service_healthy
      rig-sim:
        condition: service_started
    stop_grace_period: 30s
    restart: unless-stopped

  otel-collector:
    image: otel/opentelemetry-collector-contrib:0.149.0
    command: [--config=/etc/otelcol/config.yaml]
    environment:
      JAEGER_OTLP_ENDPOINT: jaeger:4317
    volumes:
      - ./k8s/base/otel-collector-config.yaml:/etc/otelcol/config.yaml:ro
    depends_on:
      - jaeger
    restart: unless-stopped

  jaeger:
    image: jaegertracing/jaeger:2.8.0
    ports:
      - "16686:16686"
    restart: unless-stopped

volumes:
  redis-data: {}
