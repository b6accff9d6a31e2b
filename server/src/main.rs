//! `placedb`: the server binary.

use clap::{Parser, Subcommand};
use placedb_server::config::{Config, Overrides};
use std::path::PathBuf;
use std::process::ExitCode;

/// placedb — a place-recognition database for robot fleets.
///
/// Stores keyframe descriptors (global vectors, vision and LiDAR local features,
/// Super-features) in persistent maps shared by many robots, and answers "have I, or
/// another robot, been here before?" over gRPC (SLAM frontends) and REST (operators).
#[derive(Parser)]
#[command(name = "placedb", version, propagate_version = true)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the server (gRPC + REST admin) on an embedded database directory.
    ///
    /// Settings come from built-in defaults, then the TOML file given with --config,
    /// then PLACEDB_* environment variables, then these flags. With port 0 the server
    /// picks free ports and prints the bound addresses on stdout, one line each:
    /// "grpc listening on ADDR" and "http listening on ADDR". SIGTERM or Ctrl-C stops
    /// it gracefully (in-flight requests finish, open streams end with UNAVAILABLE; every
    /// acknowledged write is on disk).
    /// PLACEDB_LOG sets the log filter (e.g. debug); PLACEDB_PORTABLE=1 turns off the
    /// AVX-512 re-ranking and AVX2 distance kernels (the start-up log names those in use).
    Serve {
        /// TOML configuration file (see deploy/placedb.toml).
        #[arg(long, env = "PLACEDB_CONFIG")]
        config: Option<PathBuf>,
        /// Log line format on stderr: `text` (colours only when stderr is a terminal) or
        /// `json` (one JSON object per line).
        #[arg(long, env = "PLACEDB_LOG_FORMAT", value_enum, default_value_t = LogFormat::Text)]
        log_format: LogFormat,
        #[command(flatten)]
        overrides: Overrides,
    },
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
enum LogFormat {
    Text,
    Json,
}

/// Logs to stderr, filtered by `PLACEDB_LOG` (default `info`); ANSI colours only on a terminal.
fn init_logging(format: LogFormat) {
    let filter = tracing_subscriber::EnvFilter::try_from_env("PLACEDB_LOG").unwrap_or_else(|_| "info".into());
    let builder = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr);
    match format {
        LogFormat::Text => builder.with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr())).init(),
        LogFormat::Json => builder.json().with_ansi(false).init(),
    }
}

async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! { _ = ctrl_c => {}, _ = term => {} }
    tracing::info!("shutdown requested; ending open streams, finishing in-flight requests");
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match cli.command {
        Command::Serve { config, log_format, overrides } => {
            init_logging(log_format);
            let config = match Config::load(config.as_deref(), &overrides) {
                Ok(c) => c,
                Err(e) => {
                    eprintln!("placedb: {e}");
                    return ExitCode::from(2);
                }
            };
            let rt = match tokio::runtime::Builder::new_multi_thread().enable_all().build() {
                Ok(rt) => rt,
                Err(e) => {
                    eprintln!("placedb: cannot start the async runtime: {e}");
                    return ExitCode::FAILURE;
                }
            };
            tracing::info!(data_dir = %config.data_dir.display(), "starting placedb {}", env!("CARGO_PKG_VERSION"));
            let result = rt.block_on(placedb_server::serve(
                config,
                |grpc, http| {
                    tracing::info!(%grpc, %http, "serving");
                    println!("grpc listening on {grpc}");
                    println!("http listening on {http}");
                },
                shutdown_signal(),
            ));
            match result {
                Ok(()) => ExitCode::SUCCESS,
                Err(e) => {
                    eprintln!("placedb: {e}");
                    ExitCode::FAILURE
                }
            }
        }
    }
}
