# The coordinator: campaigns, optimiser state and leases, all persisted in
# Redis, so the pod itself holds nothing that a restart loses.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: twintune-coordinator
  labels:
    app.kubernetes.io/name: twintune
    app.kubernetes.io/component: coordinator
    app.kubernetes.io/part-of: twintune
spec:
  replicas: 1
  # Two coordinators on one Redis would both resume the same campaigns: the
  # old pod is gone (drained) before the new one starts.
  strategy:
    type: Recreate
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
          # The coordinator serves grpc.health.v1 on its gRPC port.
          startupProbe:
            grpc:
              port: 50051
            periodSeconds: 2
            failureThreshold: 60
          readinessProbe:
            grpc:
              port: 50051
            periodSeconds: 5
            failureThreshold: 2
          livenessProbe:
            grpc:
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
