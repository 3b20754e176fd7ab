# ClusterIP service for the planner. gRPC is HTTP/2: kube-proxy balances
# *connections*, not requests, so one client with one channel talks to one pod.
# See README.md for spreading sim-client evaluation over replicas; the headless
# service below gives clients every pod address (DNS A records) for client-side
# balancing.
apiVersion: v1
kind: Service
metadata:
  name: worldfly-server
  labels:
    app.kubernetes.io/name: worldfly-server
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: worldfly-server
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: kubernetes.io/h2c
    - name: metrics
      port: 9464
      targetPort: metrics
      protocol: TCP
---
apiVersion: v1
kind: Service
metadata:
  name: worldfly-server-headless
  labels:
    app.kubernetes.io/name: worldfly-server
spec:
  clusterIP: None
  # Ready pods only (readiness = SERVING), so a draining pod leaves DNS first.
  publishNotReadyAddresses: false
  selector:
    app.kubernetes.io/name: worldfly-server
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: kubernetes.io/h2c
