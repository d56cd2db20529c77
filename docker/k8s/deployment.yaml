# The pose service: HTTP :8000 and gRPC :50051 from one process on one onnxruntime engine.
# Probes: startup and liveness on /healthz (the servers listen, the model is loaded), readiness on /readyz
# (warm-up done; false again while draining on SIGTERM). Threads follow the CPU limit: onnxruntime, the
# estimate workers and OpenMP (Open3D ICP) all read it, so a pod never runs more threads than its cores.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: slprnet
  labels:
    app.kubernetes.io/name: slprnet
    app.kubernetes.io/component: pose-service
    app.kubernetes.io/version: "0.1.0"
spec:
  replicas: 2
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: slprnet
      app.kubernetes.io/component: pose-service
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 1
      maxUnavailable: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: slprnet
        app.kubernetes.io/component: pose-service
        app.kubernetes.io/version: "0.1.0"
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8000"
        prometheus.io/path: /metrics
    spec:
      # preStop sleep (5 s) + SLPRNET_SHUTDOWN_GRACE_S (30 s) for requests in flight + margin.
      terminationGracePeriodSeconds: 45
      automountServiceAccountToken: false
      # Service links would inject SLPRNET_PORT, SLPRNET_SERVICE_HOST, ... for the Service named slprnet,
      # i.e. variables in the service's own SLPRNET_ settings namespace.
      enableServiceLinks: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: slprnet
              app.kubernetes.io/component: pose-service
      containers:
        - name: slprnet
          image: slprnet:0.1.0
          imagePullPolicy: IfNotPresent
          ports:
            - name: http
              containerPort: 8000
              protocol: TCP
            - name: grpc
              containerPort: 50051
              protocol: TCP
          env:
            # limits.cpu rounded up to whole cores ("2"): the container's affinity mask shows every core
            # of the node, so the service's own default would oversubscribe.
            - name: SLPRNET_INTRA_OP_THREADS
              valueFrom:
                resourceFieldRef:
                  containerName: slprnet
                  resource: limits.cpu
                  divisor: "1"
            - name: SLPRNET_MAX_CONCURRENT
              valueFrom:
                resourceFieldRef:
                  containerName: slprnet
                  resource: limits.cpu
                  divisor: "1"
            - name: OMP_NUM_THREADS
              valueFrom:
                resourceFieldRef:
                  containerName: slprnet
                  resource: limits.cpu
                  divisor: "1"
            - name: SLPRNET_INTER_OP_THREADS
              value: "1"
            # Beyond this many waiting requests a pod answers 503 / RESOURCE_EXHAUSTED at once, which is
            # what lets clients retry on another pod instead of queueing behind a busy one.
            - name: SLPRNET_MAX_QUEUE
              value: "8"
            - name: SLPRNET_REQUEST_TIMEOUT_S
              value: "30"
            - name: SLPRNET_SHUTDOWN_GRACE_S
              value: "30"
            - name: SLPRNET_ACCESS_LOG
              value: "false"
            - name: SLPRNET_API_KEY
              valueFrom:
                secretKeyRef:
                  name: slprnet-api-key
                  key: api-key
                  optional: true
            # TLS on both ports: a kubernetes.io/tls Secret mounted at /tls (see the volume below), and
            # `scheme: HTTPS` on the three probes. With SLPRNET_TLS_CLIENT_CA (mutual TLS) the kubelet has
            # no client certificate: probe with tcpSocket instead.
            # - name: SLPRNET_TLS_CERT
            #   value: /tls/tls.crt
            # - name: SLPRNET_TLS_KEY
            #   value: /tls/tls.key
          resources:
            # Requests equal limits with whole CPUs: Guaranteed QoS, and the kubelet's static CPU manager
            # (where enabled) pins the pod to two exclusive cores.
            requests:
              cpu: "2"
              memory: 2Gi
            limits:
              cpu: "2"
              memory: 2Gi
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 2
            timeoutSeconds: 2
            # Up to 120 s to import the runtime and load the model before liveness takes over.
            failureThreshold: 60
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 2
            successThreshold: 1
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          lifecycle:
            # Keep serving while the endpoint removal reaches every kube-proxy and load balancer.
            preStop:
              exec:
                command: ["sleep", "5"]
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            # Large multipart uploads spool to /tmp; the root filesystem stays read-only.
            - name: tmp
              mountPath: /tmp
            # - name: tls
            #   mountPath: /tls
            #   readOnly: true
      volumes:
        - name: tmp
          emptyDir:
            sizeLimit: 256Mi
        # - name: tls
        #   secret:
        #     secretName: slprnet-tls      # kubectl create secret tls slprnet-tls --cert=... --key=...
