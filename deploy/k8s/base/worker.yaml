# Stateless workers: each leases batches from the coordinator and evaluates
# them; a killed worker's lease expires (--lease-ms) and its batch goes to
# another. The HorizontalPodAutoscaler in worker-hpa.yaml sets the count.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: twintune-worker
  labels:
    app.kubernetes.io/name: twintune
    app.kubernetes.io/component: worker
    app.kubernetes.io/part-of: twintune
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: twintune
      app.kubernetes.io/component: worker
  template:
    metadata:
      labels:
        app.kubernetes.io/name: twintune
        app.kubernetes.io/component: worker
        app.kubernetes.io/part-of: twintune
    spec:
      enableServiceLinks: false
      automountServiceAccountToken: false
      # A worker stops at once on SIGTERM; its batch is handed out again.
      terminationGracePeriodSeconds: 10
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: worker
          image: twintune:0.1.0
          imagePullPolicy: IfNotPresent
          args:
            - worker
            - --threads
            - "2"
            # the pod name in the coordinator's worker registry
            - --id
            - $(POD_NAME)
          env:
            - name: POD_NAME
              valueFrom:
                fieldRef:
                  fieldPath: metadata.name
            - name: TWINTUNE_COORDINATOR
              value: http://twintune-coordinator:50051
            # The worker role's token: it may open worker sessions and
            # download models, nothing else.
            - name: TWINTUNE_TOKEN
              valueFrom:
                secretKeyRef:
                  name: twintune-tokens
                  key: worker
            # Surrogate evaluation runs on rayon, which would otherwise start
            # a thread per node core and be throttled by the CPU limit.
            - name: RAYON_NUM_THREADS
              valueFrom:
                resourceFieldRef:
                  resource: limits.cpu
                  divisor: "1"
            - name: OTEL_EXPORTER_OTLP_ENDPOINT
              value: http://twintune-otel-collector:4317
            - name: OTEL_SERVICE_NAME
              value: twintune-worker
            - name: RUST_LOG
              value: info
          # CPU requests are what the autoscaler's utilisation is measured against.
          resources:
            requests:
              cpu: "1"
              memory: 512Mi
            limits:
              cpu: "2"
              memory: 2Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: [ALL]
          volumeMounts:
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: tmp
          emptyDir:
            sizeLimit: 1Gi
