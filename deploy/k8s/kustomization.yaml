# kubectl apply -k deploy/k8s   (CPU Deployment + Service + NetworkPolicy; the GPU variant and the ServiceMonitor are opt-in)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - deployment.yaml
  - service.yaml
  - networkpolicy.yaml
