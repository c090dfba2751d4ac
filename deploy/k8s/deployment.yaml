# bluevla on CPU: the trained `drive` backbone + its default gate (the image's embedded default), two replicas.
#   kubectl apply -k deploy/k8s            (this Deployment and the Service)
apiVersion: apps/v1
kind: Deployment
metadata:
  name: bluevla
  labels: {app.kubernetes.io/name: bluevla, app.kubernetes.io/component: cpu}
spec:
  replicas: 2
  selector:
    matchLabels: {app.kubernetes.io/name: bluevla, app.kubernetes.io/component: cpu}
  template:
    metadata:
      labels: {app.kubernetes.io/name: bluevla, app.kubernetes.io/component: cpu}
      annotations:  # annotation-based scraping (Prometheus's kubernetes_sd "prometheus.io/*" convention)
        prometheus.io/scrape: "true"
        prometheus.io/port: "8000"
        prometheus.io/path: /metrics
    spec:
      automountServiceAccountToken: false  # the server never talks to the Kubernetes API
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile: {type: RuntimeDefault}
      terminationGracePeriodSeconds: 45  # >= BLUEVLA_DRAIN_TIMEOUT_S + 10 s (uvicorn shutdown, the reply flush)
      containers:
        - name: bluevla
          image: bluevla:cpu  # docker build -f deploy/Dockerfile -t bluevla:cpu .
          env:
            - {name: BLUEVLA_HOST, value: "0.0.0.0"}
            - {name: BLUEVLA_PORT, value: "8000"}
            - {name: BLUEVLA_DRAIN_TIMEOUT_S, value: "30"}  # SIGTERM: queued frames finish within this
            - {name: BLUEVLA_BACKBONE, value: drive}  # the trained default shipped in the package
          ports:
            - {name: http, containerPort: 8000, protocol: TCP}
          # /healthz answers while the model loads; /readyz is 503 until the policy is loaded and warmed up.
          startupProbe:
            httpGet: {path: /healthz, port: http}
            periodSeconds: 2
            failureThreshold: 30
          livenessProbe:
            httpGet: {path: /healthz, port: http}
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          readinessProbe:
            httpGet: {path: /readyz, port: http}
            periodSeconds: 2
            timeoutSeconds: 3
            failureThreshold: 2
          resources:
            requests: {cpu: "2", memory: 3Gi}
            limits: {memory: 6Gi}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: [ALL]}
          volumeMounts:
            - {name: tmp, mountPath: /tmp}  # the only writable path (read-only root filesystem)
      volumes:
        - {name: tmp, emptyDir: {sizeLimit: 1Gi}}
