# bluevla on GPU: the SimLingo-1B backbone and a trained gate from a volume, one GPU per pod.
#   kubectl apply -f deploy/k8s/deployment-gpu.yaml   (the Service of service.yaml selects these pods too)
# Needs the NVIDIA device plugin; the image from deploy/Dockerfile with a CUDA base (docs/deploy.md, "Container").
apiVersion: apps/v1
kind: Deployment
metadata:
  name: bluevla-gpu
  labels: {app.kubernetes.io/name: bluevla, app.kubernetes.io/component: gpu}
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: bluevla, app.kubernetes.io/component: gpu}
  template:
    metadata:
      labels: {app.kubernetes.io/name: bluevla, app.kubernetes.io/component: gpu}
      annotations:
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
      tolerations:
        - {key: nvidia.com/gpu, operator: Exists, effect: NoSchedule}
      containers:
        - name: bluevla
          image: bluevla:cuda
          env:
            - {name: BLUEVLA_HOST, value: "0.0.0.0"}
            - {name: BLUEVLA_PORT, value: "8000"}
            - {name: BLUEVLA_DRAIN_TIMEOUT_S, value: "30"}  # SIGTERM: queued frames finish within this
            - {name: BLUEVLA_BACKBONE, value: /models/simlingo-1b}
            - {name: BLUEVLA_GATE, value: /models/gate.onnx}
          ports:
            - {name: http, containerPort: 8000, protocol: TCP}
          startupProbe:  # loading a 1B backbone takes longer: up to 10 min
            httpGet: {path: /healthz, port: http}
            periodSeconds: 5
            failureThreshold: 120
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
            requests: {cpu: "4", memory: 16Gi, nvidia.com/gpu: 1}
            limits: {memory: 24Gi, nvidia.com/gpu: 1}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: [ALL]}
          volumeMounts:
            - {name: models, mountPath: /models, readOnly: true}
            - {name: tmp, mountPath: /tmp}  # the only writable path (read-only root filesystem)
      volumes:
        - {name: tmp, emptyDir: {sizeLimit: 1Gi}}
        - name: models
          persistentVolumeClaim: {claimName: bluevla-models, readOnly: true}
