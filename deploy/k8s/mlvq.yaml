# mlvq serve on Kubernetes: a Deployment (one device per pod), a Service balancing HTTP and
# gRPC, probes on the v2 health routes, Prometheus scrape annotations.
#   kubectl apply -f deploy/k8s/mlvq.yaml
# For GPUs use the mlvq:nvidia image and uncomment the nvidia.com/gpu limit.
apiVersion: v1
kind: Secret
metadata:
  name: mlvq-token
type: Opaque
stringData:
  token: change-me
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: mlvq
  labels: {app: mlvq}
spec:
  replicas: 2
  selector:
    matchLabels: {app: mlvq}
  template:
    metadata:
      labels: {app: mlvq}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8000"
        prometheus.io/path: /metrics
    spec:
      containers:
        - name: mlvq
          image: mlvq:pocl
          args: []                      # e.g. ["--material", "/materials/wool.mlvq"]
          ports:
            - {name: http, containerPort: 8000}
            - {name: grpc, containerPort: 8001}
          env:
            - {name: MLVQ_HOST, value: "0.0.0.0"}
            - {name: MLVQ_LOG_FORMAT, value: json}
            - {name: MLVQ_MAX_QUEUE, value: "256"}
            - name: MLVQ_TOKEN
              valueFrom: {secretKeyRef: {name: mlvq-token, key: token}}
          readinessProbe:
            httpGet: {path: /v2/health/ready, port: http}
            periodSeconds: 5
          livenessProbe:
            httpGet: {path: /v2/health/live, port: http}
            periodSeconds: 10
            failureThreshold: 3
          resources:
            requests: {cpu: "2", memory: 2Gi}
            limits: {memory: 8Gi}       # , nvidia.com/gpu: 1
      terminationGracePeriodSeconds: 30
---
apiVersion: v1
kind: Service
metadata:
  name: mlvq
spec:
  selector: {app: mlvq}
  ports:
    - {name: http, port: 8000, targetPort: http}
    - {name: grpc, port: 8001, targetPort: grpc, appProtocol: kubernetes.io/h2c}
