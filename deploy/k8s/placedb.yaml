# placedb nodes on Kubernetes over one PostgreSQL (k8s/postgres.yaml, or your managed
# database: put its URL in the secret). Any number of replicas; each keeps its own
# indices and follows the others through the database.
#   kubectl create secret generic placedb \
#     --from-literal=admin-token=<16+ characters> \
#     --from-literal=store='postgres://placedb:PASSWORD@postgres:5432/placedb?pool_size=16&options=-c%20statement_timeout%3D30000'
#   (TLS to the database: add &sslmode=require, or &ssl_ca=/etc/placedb/pg-ca.pem from a mounted secret
#   to check its certificate too)
#   kubectl apply -f deploy/k8s/
apiVersion: apps/v1
kind: Deployment
metadata:
  name: placedb
  labels: { app: placedb }
spec:
  replicas: 3
  selector: { matchLabels: { app: placedb } }
  template:
    metadata:
      labels: { app: placedb }
    spec:
      terminationGracePeriodSeconds: 30   # SIGTERM ends streams with UNAVAILABLE, then exits 0
      containers:
        - name: placedb
          image: placedb:latest           # docker build -f deploy/Dockerfile -t placedb .
          ports:
            - { name: grpc, containerPort: 50051 }
            - { name: http, containerPort: 8080 }
          env:
            - { name: PLACEDB_STORE, valueFrom: { secretKeyRef: { name: placedb, key: store } } }
            - { name: PLACEDB_ADMIN_TOKEN, valueFrom: { secretKeyRef: { name: placedb, key: admin-token } } }
            - { name: PLACEDB_MAX_CONCURRENT_REQUESTS, value: "64" }
          # gRPC health: SERVING once the node has loaded every map, NOT_SERVING while it stops.
          readinessProbe:
            grpc: { port: 50051, service: placedb.v1.PlaceDb }
            periodSeconds: 5
          livenessProbe:
            httpGet: { path: /healthz, port: http }
            periodSeconds: 10
          resources:
            # Memory: ~2 KB per place (metadata + global vectors) plus the caches.
            requests: { cpu: "1", memory: 1Gi }
            limits: { memory: 4Gi }
---
apiVersion: v1
kind: Service
metadata:
  name: placedb
spec:
  selector: { app: placedb }
  ports:
    - { name: grpc, port: 50051, targetPort: grpc, appProtocol: kubernetes.io/h2c }
    - { name: http, port: 8080, targetPort: http }
