//! placedb: a place-recognition database service. See ARCHITECTURE.md at the repo root
//! for the map of modules and their invariants.

pub mod api;
pub mod auth;
pub mod config;
pub mod encode;
pub mod engine;
pub mod heap;
pub mod index;
pub mod metrics;
pub mod model;
pub mod net;
pub mod store;
pub mod sync;
pub mod tls;

use config::Config;
use engine::{Engine, EngineConfig};
use std::net::SocketAddr;
use std::sync::Arc;
use tokio::net::TcpListener;

/// How long a shutdown waits for connections that are still open after every stream of
/// ours has ended.
pub const SHUTDOWN_GRACE: std::time::Duration = std::time::Duration::from_secs(10);

/// Why the server could not start or stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("cannot open data directory {dir}: {source}")]
    Open { dir: String, source: engine::Error },
    #[error("cannot listen on {addr}: {source}")]
    Bind { addr: SocketAddr, source: std::io::Error },
    #[error("{0}")]
    Runtime(String),
}

/// Opens the data directory, binds both listeners and serves until `shutdown` resolves,
/// then stops accepting, ends open streams with UNAVAILABLE, lets in-flight requests
/// finish and returns. `on_bound` is
/// called with the bound gRPC and HTTP addresses before serving starts.
pub async fn serve(
    config: Config,
    on_bound: impl FnOnce(SocketAddr, SocketAddr),
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> Result<(), ServeError> {
    let dir = config.data_dir.display().to_string();
    // Counted on the wire, before a request is decoded (`placedb_proto::codec`).
    placedb_proto::codec::set_batch_limits(config.limits.max_batch_places, config.limits.max_delete_ids);
    let engine = tokio::task::spawn_blocking({
        let config = config.clone();
        move || -> Result<Engine, engine::Error> {
            std::fs::create_dir_all(&config.data_dir)
                .map_err(|e| engine::Error::Internal(format!("cannot create directory: {e}")))?;
            let mut store = store::open(&config.store, &config.data_dir, config.store_cache_mb << 20)?;
            tracing::info!(store = ?config.store, dir = %config.data_dir.display(), "store opened");
            if let Some(o) = &config.objects {
                store = Box::new(store::objects::ObjectsStore::open(store, o)?);
                tracing::info!(objects = %o.url, endpoint = ?o.endpoint, cache_bytes = o.cache_bytes, "local features in object storage");
            }
            Engine::open(
                Arc::from(store),
                EngineConfig {
                    limits: config.limits.clone(),
                    query_threads: config.query_threads,
                    exclude_recent_window_ns: (config.exclude_recent_s * 1e9) as i64,
                    query_timeout: std::time::Duration::from_secs_f64(config.query_timeout_s),
                    retention: engine::Retention {
                        events: config.retain_events,
                        max_age_s: (config.retain_days * 86_400.0) as u64,
                    },
                    spool_dir: Some(config.data_dir.join("import-spool")),
                    max_snapshot_bytes: config.max_snapshot_bytes,
                    quarantine_corrupt: config.quarantine_corrupt,
                    encode: encode::EncodeConfig {
                        model_dir: config.model_dir.clone().unwrap_or_else(|| config.data_dir.join("models")),
                        threads: config.encode_threads,
                        intra_threads: config.encode_intra_threads,
                        max_queued: config.encode_queue,
                    },
                },
            )
        }
    })
    .await
    .map_err(|e| ServeError::Runtime(e.to_string()))?
    .map_err(|source| ServeError::Open { dir, source })?;

    if config.admin_token.is_none() {
        tracing::warn!(
            "auth is OFF: any client may read and write every map. Set auth.admin_token (or PLACEDB_ADMIN_TOKEN) before exposing this server"
        );
    }
    let engine = Arc::new(engine);
    if engine.store_is_shared() {
        // Other nodes write this store too: follow their changes (woken by NOTIFY, at
        // least once a second).
        let follower = engine.clone();
        std::thread::Builder::new()
            .name("placedb-follow".into())
            .spawn(move || follower.follow(std::time::Duration::from_secs(1)))
            .map_err(|e| ServeError::Runtime(format!("cannot start the follower thread: {e}")))?;
        tracing::info!("shared store: following other nodes' changes");
    }
    // Once a minute: age-based log retention (count-based runs with the writes), then
    // freed heap goes back to the kernel (`heap::trim`); unreferenced objects less often.
    let trimmer = {
        let engine = engine.clone();
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(std::time::Duration::from_secs(60));
            for round in 0u64.. {
                tick.tick().await;
                let engine = engine.clone();
                let _ = tokio::task::spawn_blocking(move || {
                    // At start, then every ten minutes: it lists the whole bucket.
                    if round % 10 == 0 {
                        engine.collect_garbage();
                    }
                    engine.trim_logs();
                    engine.trim_batch_keys();
                    heap::trim();
                })
                .await;
            }
        })
    };
    // One shutdown signal, fanned out to both servers, the open streams and the health
    // service.
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let shared = api::Shared {
        engine: engine.clone(),
        metrics: Arc::new(metrics::Metrics::default()),
        admin_hash: config.admin_token.as_ref().map(|t| auth::hash(t.expose().as_bytes())),
        shutdown: stop_rx.clone(),
        watch_streams: Arc::new(tokio::sync::Semaphore::new(config.max_watch_streams)),
        max_watch_streams: config.max_watch_streams,
        gate: api::admission::Gate::new(
            config.max_concurrent_requests,
            std::time::Duration::from_millis(config.queue_wait_ms),
        ),
        localize_streams: Arc::new(tokio::sync::Semaphore::new(config.max_watch_streams)),
        export_streams: Arc::new(tokio::sync::Semaphore::new(api::MAX_EXPORTS)),
    };
    // Read before binding, so a bad file stops the start with its name and nothing listens.
    let tls = config.tls.as_ref().map(tls::load).transpose().map_err(ServeError::Runtime)?;
    if tls.is_none() && config.admin_token.is_some() {
        let exposed = [config.grpc_addr, config.http_addr].into_iter().find(|a| !a.ip().is_loopback());
        if let Some(addr) = exposed {
            tracing::warn!(%addr, "TLS is off on a non-loopback address: tokens cross the network in clear text. Set --tls-cert and --tls-key (or terminate TLS in front of placedb)");
        }
    }
    let grpc_listener = TcpListener::bind(config.grpc_addr)
        .await
        .map_err(|source| ServeError::Bind { addr: config.grpc_addr, source })?;
    let http_listener = TcpListener::bind(config.http_addr)
        .await
        .map_err(|source| ServeError::Bind { addr: config.http_addr, source })?;
    let grpc_addr = grpc_listener.local_addr().map_err(|e| ServeError::Runtime(e.to_string()))?;
    let http_addr = http_listener.local_addr().map_err(|e| ServeError::Runtime(e.to_string()))?;
    on_bound(grpc_addr, http_addr);

    tokio::spawn(async move {
        shutdown.await;
        let _ = stop_tx.send(true);
    });
    let stopped = |mut rx: tokio::sync::watch::Receiver<bool>| async move {
        let _ = rx.wait_for(|v| *v).await;
    };

    // grpc.health.v1.Health: SERVING for "" and placedb.v1.PlaceDb until shutdown starts.
    let (health, health_service) = tonic_health::server::health_reporter();
    // On a shared store: NOT_SERVING until the follower caught up with what other nodes
    // wrote while this one loaded (the task below flips it).
    let ready = engine.store_reachable();
    let initially = if ready { tonic_health::ServingStatus::Serving } else { tonic_health::ServingStatus::NotServing };
    health.set_service_status("placedb.v1.PlaceDb", initially).await;
    health.set_service_status("", initially).await;
    tokio::spawn({
        let stop = stopped(stop_rx.clone());
        let (engine, health) = (engine.clone(), health.clone());
        async move {
            // On a shared store, NOT_SERVING while the database is unreachable (the
            // follower finds out within a second), SERVING again once it caught up.
            let mut tick = tokio::time::interval(std::time::Duration::from_millis(250));
            // What health says now (read once: the follower may flip the flag meanwhile).
            let mut serving = ready;
            let watch = async {
                loop {
                    tick.tick().await;
                    let ok = engine.store_reachable();
                    if ok != serving {
                        serving = ok;
                        let status = if ok {
                            tonic_health::ServingStatus::Serving
                        } else {
                            tonic_health::ServingStatus::NotServing
                        };
                        tracing::warn!(serving = ok, "health follows the shared store");
                        health.set_service_status("placedb.v1.PlaceDb", status).await;
                        health.set_service_status("", status).await;
                    }
                }
            };
            tokio::select! { _ = stop => {}, _ = watch => {} }
            health.set_not_serving::<api::grpc::Server>().await;
            health.set_service_status("", tonic_health::ServingStatus::NotServing).await;
        }
    });
    // Server reflection, v1 and v1alpha, so `grpcurl list` works without the .proto.
    let reflection = || {
        tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(placedb_proto::v1::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
    };
    let reflection_v1 = reflection().build_v1().map_err(|e| ServeError::Runtime(format!("reflection: {e}")))?;
    let reflection_v1alpha =
        reflection().build_v1alpha().map_err(|e| ServeError::Runtime(format!("reflection: {e}")))?;

    let grpc = tonic::transport::Server::builder()
        .max_concurrent_streams(Some(api::MAX_STREAMS_PER_CONNECTION))
        .layer(tower::util::MapResponseLayer::new(api::grpc::oversize_to_resource_exhausted))
        .layer(api::admission::Layer { gate: shared.gate.clone(), refuse: api::admission::refuse_grpc })
        .add_service(api::grpc::service(shared.clone(), config.max_request_bytes))
        .add_service(health_service)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha);
    let http_router = api::http::router(shared.clone(), config.max_request_bytes)
        .layer(api::admission::Layer { gate: shared.gate.clone(), refuse: api::admission::refuse_http });
    let (stop_g, stop_h) = (stopped(stop_rx.clone()), stopped(stop_rx.clone()));
    let limits = net::ConnLimits {
        max_connections: config.max_connections,
        first_byte: std::time::Duration::from_secs_f64(config.request_head_timeout_s),
    };
    let (grpc_tls, http_tls) = match tls {
        Some(t) => {
            tracing::info!(mutual = t.mutual, "TLS on both listeners");
            (Some(t.grpc), Some(t.http))
        }
        None => (None, None),
    };
    let grpc_in = net::incoming(net::accept(grpc_listener, grpc_tls, limits));
    let http_in = net::accept(http_listener, http_tls, limits);
    let grpc = async move { grpc.serve_with_incoming_shutdown(grpc_in, stop_g).await.map_err(|e| e.to_string()) };
    let http = async move {
        net::serve_http(http_in, http_router, limits, stop_h).await;
        Ok::<(), String>(())
    };
    // Our own streams end at once on shutdown (UNAVAILABLE); anything else still open
    // (a health Watch, a client not reading an export) gets SHUTDOWN_GRACE, then the
    // process stops without it. Requests running on the blocking pool still finish.
    let grace = async move {
        stopped(stop_rx).await;
        tokio::time::sleep(SHUTDOWN_GRACE).await;
    };
    let (g, h) = tokio::select! {
        done = async { tokio::join!(grpc, http) } => done,
        _ = grace => {
            tracing::warn!("connections still open {} s after shutdown started; closing them", SHUTDOWN_GRACE.as_secs());
            (Ok(()), Ok(()))
        }
    };
    trimmer.abort();
    g.map_err(|e| ServeError::Runtime(format!("gRPC server: {e}")))?;
    h.map_err(|e| ServeError::Runtime(format!("HTTP server: {e}")))?;
    tracing::info!("stopped");
    Ok(())
}
