# bluevla on CPU: the tiny backbone + default gate (the image's embedded default), two replicas.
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
      securityContext: {runAsNonRoot: true, runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001}
      terminationGracePeriodSeconds: 30  # the server drains for up to 10 s on SIGTERM
      containers:
        - name: bluevla
          image: bluevla:cpu  # docker build -f deploy/Dockerfile -t bluevla:cpu .
          env:
            - {name: BLUEVLA_HOST, value: "0.0.0.0"}
            - {name: BLUEVLA_PORT, value: "8000"}
            - {name: BLUEVLA_BACKBONE, value: tiny}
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
          securityContext: {allowPrivilegeEscalation: false}
