# PLACEDB_ADMIN_TOKEN=<16+ characters> docker compose -f deploy/compose.yaml up
# (the container binds 0.0.0.0, which placedb refuses with auth off)
services:
  placedb:
    build: { context: .., dockerfile: deploy/Dockerfile }
    ports: ["50051:50051", "8080:8080"]
    volumes: ["placedb-data:/data"]
    environment:
      PLACEDB_ADMIN_TOKEN: ${PLACEDB_ADMIN_TOKEN:?set PLACEDB_ADMIN_TOKEN to an admin token of 16+ characters}
    healthcheck:
      test: ["CMD", "bash", "-c", "exec 3<>/dev/tcp/127.0.0.1/8080 && printf 'GET /healthz HTTP/1.0\\r\\n\\r\\n' >&3 && grep -q ok <&3"]
      interval: 10s
volumes:
  placedb-data: {}
