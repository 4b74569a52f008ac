# The coordinator: campaigns, optimiser state and leases, all persisted in
# Redis, so the pod itself holds nothing that a restart loses. Two replicas:
# one holds the coordinator lease in Redis and serves (ready), the other is
# a standby (health NOT_SERVING, so not ready and out of the Service) that
# takes over within about 6 s of the active one's death (--leader-lease-ms
# 5000, renewed every second); a coordinator whose lease was taken is
# fenced out of Redis and exits, and comes back as the standby.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: twintune-coordinator
  labels:
    app.kubernetes.io/name: twintune
    app.kubernetes.io/component: coordinator
    app.kubernetes.io/part-of: twintune
spec:
  replicas: 2
  # Safe to overlap: a new pod waits as the standby until the lease is free.
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 0
      maxSurge: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: twintune
      app.kubernetes.io/component: coordinator
  template:
    metadata:
      labels:
        app.kubernetes.io/name: twintune
        app.kubernetes.io/component: coordinator
        app.kubernetes.io/part-of: twintune
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9090"
        prometheus.io/path: /metrics
    spec:
      # Service links would add TWINTUNE_COORDINATOR_PORT=tcp://... and the
      # like, which look like twintune's own settings but are not.
      enableServiceLinks: false
      automountServiceAccountToken: false
      # On SIGTERM the coordinator drains: health NOT_SERVING, no new leases,
      # in-flight results applied and persisted.
      terminationGracePeriodSeconds: 60
      # The standby on another node where there is one.
      affinity:
        podAntiAffinity:
          preferredDuringSchedulingIgnoredDuringExecution:
            - weight: 100
              podAffinityTerm:
                topologyKey: kubernetes.io/hostname
                labelSelector:
                  matchLabels:
                    app.kubernetes.io/name: twintune
                    app.kubernetes.io/component: coordinator
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: coordinator
          image: twintune:0.1.0
          imagePullPolicy: IfNotPresent
          args:
            - coordinator
            - --listen
            - 0.0.0.0:50051
            - --metrics
            - 0.0.0.0:9090
          env:
            - name: TWINTUNE_REDIS
              valueFrom:
                secretKeyRef:
                  name: twintune-redis
                  key: url
            # One bearer token per role (Secret twintune-tokens, from tokens.env).
            - name: TWINTUNE_OPERATOR_TOKEN
              valueFrom:
                secretKeyRef:
                  name: twintune-tokens
                  key: operator
            - name: TWINTUNE_WORKER_TOKEN
              valueFrom:
                secretKeyRef:
                  name: twintune-tokens
                  key: worker
            - name: TWINTUNE_RIG_TOKEN
              valueFrom:
                secretKeyRef:
                  name: twintune-tokens
                  key: rig
            - name: OTEL_EXPORTER_OTLP_ENDPOINT
              value: http://twintune-otel-collector:4317
            - name: OTEL_SERVICE_NAME
              value: twintune-coordinator
            - name: RUST_LOG
              value: info
          ports:
            - name: grpc
              containerPort: 50051
            - name: metrics
              containerPort: 9090
          # Ready = SERVING on grpc.health.v1: only the lease holder. Alive
          # = listening: a standby is NOT_SERVING and must not be restarted
          # for it.
          startupProbe:
            tcpSocket:
              port: 50051
            periodSeconds: 2
            failureThreshold: 60
          readinessProbe:
            grpc:
              port: 50051
            periodSeconds: 2
            failureThreshold: 2
          livenessProbe:
            tcpSocket:
              port: 50051
            periodSeconds: 10
            failureThreshold: 6
          resources:
            requests:
              cpu: 250m
              memory: 256Mi
            limits:
              memory: 1Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: [ALL]
---
apiVersion: v1
kind: Service
metadata:
  name: twintune-coordinator
  labels:
    app.kubernetes.io/name: twintune
    app.kubernetes.io/component: coordinator
    app.kubernetes.io/part-of: twintune
spec:
  selector:
    app.kubernetes.io/name: twintune
    app.kubernetes.io/component: coordinator
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      appProtocol: kubernetes.io/h2c
    - name: metrics
      port: 9090
      targetPort: metrics
