# For the Prometheus Operator (needs its CRDs): scrape every bluevla pod behind the Service every 5 s.
#   kubectl apply -f deploy/k8s/servicemonitor.yaml
apiVersion: monitoring.coreos.com/v1
kind: ServiceMonitor
metadata:
  name: bluevla
  labels: {app.kubernetes.io/name: bluevla}
spec:
  selector:
    matchLabels: {app.kubernetes.io/name: bluevla}
  endpoints:
    - port: http
      path: /metrics
      interval: 5s
