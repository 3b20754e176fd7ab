# worldfly-server on a GPU node (image: deploy/Dockerfile.cuda).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: worldfly-server
  labels:
    app.kubernetes.io/name: worldfly-server
    app.kubernetes.io/component: planner
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: worldfly-server
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 0
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: worldfly-server
        app.kubernetes.io/component: planner
    spec:
      # Longer than preStop (5 s) + WORLDFLY_SHUTDOWN_GRACE (1 s) +
      # WORLDFLY_DRAIN_TIMEOUT (30 s), so in-flight Plans finish before the
      # kubelet sends SIGKILL.
      terminationGracePeriodSeconds: 45
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: worldfly-server
          image: ghcr.io/worldfly-rs/worldfly-server:cuda
          imagePullPolicy: IfNotPresent
          ports:
            - name: grpc
              containerPort: 50051
              protocol: TCP
            - name: metrics
              containerPort: 9464
              protocol: TCP
          env:
            - name: WORLDFLY_ADDR
              value: "0.0.0.0:50051"
            - name: WORLDFLY_METRICS_ADDR
              value: "0.0.0.0:9464"
            - name: WORLDFLY_DEVICE
              value: "cuda:0"
            - name: WORLDFLY_DTYPE
              value: "f32"
            - name: WORLDFLY_DRAIN_TIMEOUT
              value: "30"
            # NOT_SERVING this long before new calls are refused.
            - name: WORLDFLY_SHUTDOWN_GRACE
              value: "1"
            - name: WORLDFLY_MAX_BATCH_SIZE
              value: "16"
            - name: WORLDFLY_LOG_FORMAT
              value: "json"
            # The CUDA driver's JIT cache under the writable /tmp (the root
            # filesystem is read-only).
            - name: CUDA_CACHE_PATH
              value: "/tmp/nv"
            # Planner calls need `authorization: Bearer <key>`; health stays
            # open for the probes below. Create the Secret with:
            #   kubectl create secret generic worldfly-api-key --from-literal=api-key="$(openssl rand -hex 32)"
            - name: WORLDFLY_API_KEY
              valueFrom:
                secretKeyRef:
                  name: worldfly-api-key
                  key: api-key
            # Another model than the bundled one: mount it (see volumes below)
            # and point WORLDFLY_MODEL at it.
            # - name: WORLDFLY_MODEL
            #   value: /models/custom
          resources:
            requests:
              cpu: "2"
              memory: 8Gi
              nvidia.com/gpu: 1
            limits:
              memory: 16Gi
              nvidia.com/gpu: 1
          # The model loads and warms up before health says SERVING; allow up
          # to 5 minutes for that before liveness starts counting.
          startupProbe:
            grpc:
              port: 50051
              service: worldfly.v1.Planner
            periodSeconds: 5
            failureThreshold: 60
          # Ready = grpc.health.v1 says SERVING for worldfly.v1.Planner: false
          # while loading and as soon as a shutdown begins, so the endpoint is
          # removed before the server stops accepting.
          readinessProbe:
            grpc:
              port: 50051
              service: worldfly.v1.Planner
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
          # Live = the gRPC server answers health at all (overall server status,
          # empty service name); a long model batch does not make it fail.
          livenessProbe:
            grpc:
              port: 50051
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 6
          lifecycle:
            # Let endpoint removal propagate to clients and load balancers
            # before SIGTERM starts the drain.
            # (`exec: sleep` rather than the newer `sleep:` action, for clusters < 1.30.)
            preStop:
              exec:
                command: ["sleep", "5"]
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: tmp
              mountPath: /tmp
            # - name: models
            #   mountPath: /models
            #   readOnly: true
      volumes:
        - name: tmp
          emptyDir: {}
        # - name: models
        #   persistentVolumeClaim:
        #     claimName: worldfly-models
      # The image's kernels target one compute capability (CUDA_COMPUTE_CAP
      # in deploy/Dockerfile.cuda, default 90); pin to matching GPUs on a
      # mixed cluster, e.g.:
      # nodeSelector:
      #   nvidia.com/gpu.product: NVIDIA-H100-80GB-HBM3
      tolerations:
        - key: nvidia.com/gpu
          operator: Exists
          effect: NoSchedule
