# N placedb nodes on one PostgreSQL, behind nginx (gRPC on :50051, REST on :8080).
#   PLACEDB_ADMIN_TOKEN=<16+ characters> docker compose -f deploy/compose-cluster.yaml up --scale placedb=3
# Every node keeps its own in-memory indices and follows the others through the database
# (README, "Several nodes on one database"); any node answers any request.
services:
  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: placedb
      POSTGRES_PASSWORD: ${PLACEDB_PG_PASSWORD:-placedb}
      POSTGRES_DB: placedb
    volumes: ["pg-data:/var/lib/postgresql/data"]
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "placedb"]
      interval: 5s
  placedb:
    build: { context: .., dockerfile: deploy/Dockerfile }
    depends_on: { postgres: { condition: service_healthy } }
    environment:
      PLACEDB_ADMIN_TOKEN: ${PLACEDB_ADMIN_TOKEN:?set PLACEDB_ADMIN_TOKEN to an admin token of 16+ characters}
      # pool_size: connections per node (keep nodes x pool_size under max_connections);
      # options: libpq's, here a statement timeout so a stuck query cannot hold a node.
      PLACEDB_STORE: "postgres://placedb:${PLACEDB_PG_PASSWORD:-placedb}@postgres:5432/placedb?pool_size=16&options=-c%20statement_timeout%3D30000"
    healthcheck:
      test: ["CMD", "bash", "-c", "exec 3<>/dev/tcp/127.0.0.1/8080 && printf 'GET /healthz HTTP/1.0\\r\\n\\r\\n' >&3 && grep -q ok <&3"]
      interval: 10s
  lb:
    image: nginx:1.27
    depends_on: [placedb]
    ports: ["50051:50051", "8080:8080"]
    volumes: ["./nginx-cluster.conf:/etc/nginx/nginx.conf:ro"]
volumes:
  pg-data: {}
