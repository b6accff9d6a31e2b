# A single PostgreSQL 15 for placedb (for trying it out; production: a managed or
# replicated PostgreSQL, with its backups and point-in-time recovery).
#   kubectl create secret generic placedb-pg --from-literal=password=<password>
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: postgres
spec:
  serviceName: postgres
  replicas: 1
  selector: { matchLabels: { app: postgres } }
  template:
    metadata:
      labels: { app: postgres }
    spec:
      containers:
        - name: postgres
          image: postgres:15
          env:
            - { name: POSTGRES_USER, value: placedb }
            - { name: POSTGRES_DB, value: placedb }
            - { name: POSTGRES_PASSWORD, valueFrom: { secretKeyRef: { name: placedb-pg, key: password } } }
          ports: [{ containerPort: 5432 }]
          readinessProbe:
            exec: { command: ["pg_isready", "-U", "placedb"] }
          volumeMounts: [{ name: data, mountPath: /var/lib/postgresql/data }]
  volumeClaimTemplates:
    - metadata: { name: data }
      spec:
        accessModes: ["ReadWriteOnce"]
        resources: { requests: { storage: 50Gi } }
---
apiVersion: v1
kind: Service
metadata:
  name: postgres
spec:
  selector: { app: postgres }
  ports: [{ port: 5432 }]
