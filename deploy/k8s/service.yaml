# One Service over every bluevla pod (CPU and GPU variants); only ready pods (/readyz 200) get traffic.
apiVersion: v1
kind: Service
metadata:
  name: bluevla
  labels: {app.kubernetes.io/name: bluevla}
  annotations:
    prometheus.io/scrape: "true"
    prometheus.io/port: "8000"
    prometheus.io/path: /metrics
spec:
  selector: {app.kubernetes.io/name: bluevla}
  ports:
    - {name: http, port: 8000, targetPort: http, protocol: TCP}
