# Example only: prefer `kubectl create secret generic worldfly-api-key
# --from-literal=api-key="$(openssl rand -hex 32)"` over committing a key.
# Not listed in kustomization.yaml.
apiVersion: v1
kind: Secret
metadata:
  name: worldfly-api-key
type: Opaque
stringData:
  api-key: change-me
