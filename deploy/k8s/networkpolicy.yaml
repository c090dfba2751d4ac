# Only the service port is reachable, and the pods open no connection of their own: the model and gate ship in the
# image (or a read-only volume), so a bluevla pod needs no egress at all, not even DNS. Narrow `from` to the
# namespaces of your simulators and Prometheus where the cluster allows it.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: bluevla
  labels: {app.kubernetes.io/name: bluevla}
spec:
  podSelector:
    matchLabels: {app.kubernetes.io/name: bluevla}
  policyTypes: [Ingress, Egress]
  ingress:
    - ports:
        - {port: 8000, protocol: TCP}
  egress: []
