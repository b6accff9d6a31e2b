# Build: docker build -f deploy/Dockerfile -t placedb .
# Run:   docker run -p 50051:50051 -p 8080:8080 -v placedb-data:/data placedb
# The toolchain is the workspace's rust-version (Cargo.toml; redb 5 needs 1.90, tonic 0.14 1.88).
FROM rust:1.90-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release --locked -p placedb-server -p placedb-cli

FROM debian:bookworm-slim
RUN useradd --system --home /data placedb && mkdir /data && chown placedb /data
COPY --from=build /src/target/release/placedb /usr/local/bin/placedb
COPY --from=build /src/target/release/placedb-cli /usr/local/bin/placedb-cli
USER placedb
VOLUME /data
EXPOSE 50051 8080
ENV PLACEDB_DATA_DIR=/data PLACEDB_GRPC_ADDR=0.0.0.0:50051 PLACEDB_HTTP_ADDR=0.0.0.0:8080
ENTRYPOINT ["placedb", "serve"]
