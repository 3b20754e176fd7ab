# kubectl apply -k deploy/k8s   (after creating the worldfly-api-key Secret)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - deployment.yaml
  - service.yaml
  - servicemonitor.yaml
