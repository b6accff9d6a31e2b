//! Connections for both listeners, so that no client can hold the server hostage by
//! connecting and saying nothing:
//! - at most `max_connections` open per listener; past that the listener stops accepting
//!   (new clients wait in the kernel's backlog) instead of running out of descriptors;
//! - a connection that sends no first byte (or no TLS handshake, or, after the
//!   handshake, no first request byte) within `first_byte` is closed;
//! - REST connections are served by hyper with a header-read timeout, so a request
//!   head trickled byte by byte is cut off too (axum's own `serve` sets no timer, and
//!   hyper then applies none).
//!
//! TLS, when on, is terminated here (handshakes in their own tasks), so tonic and the
//! REST server both take ready streams.

use std::future::Future;
use std::io;
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{mpsc, OwnedSemaphorePermit, Semaphore};
use tokio_rustls::server::TlsStream;
use tokio_rustls::TlsAcceptor;

/// Ready connections waiting for the server to pick them up.
const BACKLOG: usize = 128;

#[derive(Clone, Copy, Debug)]
pub struct ConnLimits {
    pub max_connections: usize,
    /// Longest wait for a connection's first byte, for its TLS handshake, and for a
    /// request head (REST).
    pub first_byte: Duration,
}

enum Io {
    Plain(TcpStream),
    Tls(Box<TlsStream<TcpStream>>),
}

/// One accepted connection: TCP or TLS, holding its place under `max_connections`.
pub struct Conn {
    io: Io,
    peer: SocketAddr,
    /// Until the first byte arrives.
    deadline: Option<Pin<Box<tokio::time::Sleep>>>,
    _permit: OwnedSemaphorePermit,
}

/// Accepts on `listener` (TLS-terminating with `tls`) and hands out ready connections.
pub fn accept(listener: TcpListener, tls: Option<TlsAcceptor>, limits: ConnLimits) -> mpsc::Receiver<Conn> {
    let (tx, rx) = mpsc::channel(BACKLOG);
    let open = Arc::new(Semaphore::new(limits.max_connections));
    tokio::spawn(async move {
        loop {
            let Ok(permit) = open.clone().acquire_owned().await else { return };
            let (tcp, peer) = match listener.accept().await {
                Ok(c) => c,
                Err(e) => {
                    // EMFILE and the like: back off instead of spinning.
                    tracing::warn!(error = %e, "accept failed");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            };
            if tx.is_closed() {
                return;
            }
            let _ = tcp.set_nodelay(true);
            let (tls, tx) = (tls.clone(), tx.clone());
            tokio::spawn(async move {
                let io = match tls {
                    None => Io::Plain(tcp),
                    Some(acceptor) => match tokio::time::timeout(limits.first_byte, acceptor.accept(tcp)).await {
                        Ok(Ok(s)) => Io::Tls(Box::new(s)),
                        Ok(Err(e)) => return tracing::debug!(%peer, error = %e, "TLS handshake failed"),
                        Err(_) => return tracing::debug!(%peer, "TLS handshake timed out"),
                    },
                };
                let deadline = Some(Box::pin(tokio::time::sleep(limits.first_byte)));
                let _ = tx.send(Conn { io, peer, deadline, _permit: permit }).await;
            });
        }
    });
    rx
}

/// The gRPC side: the connections as the `incoming` stream tonic serves.
pub fn incoming(rx: mpsc::Receiver<Conn>) -> impl tokio_stream::Stream<Item = Result<Conn, io::Error>> {
    use tokio_stream::StreamExt;
    tokio_stream::wrappers::ReceiverStream::new(rx).map(Ok)
}

/// The REST side: serves `router` on each connection (HTTP/1.1 or h2) until `stop`
/// resolves, then lets open requests finish.
pub async fn serve_http(
    mut rx: mpsc::Receiver<Conn>,
    router: axum::Router,
    limits: ConnLimits,
    stop: impl Future<Output = ()>,
) {
    use hyper_util::rt::{TokioExecutor, TokioIo, TokioTimer};
    let graceful = hyper_util::server::graceful::GracefulShutdown::new();
    tokio::pin!(stop);
    loop {
        let conn = tokio::select! {
            c = rx.recv() => match c { Some(c) => c, None => break },
            _ = &mut stop => break,
        };
        let svc = hyper_util::service::TowerToHyperService::new(router.clone());
        let watcher = graceful.watcher();
        tokio::spawn(async move {
            let mut builder = hyper_util::server::conn::auto::Builder::new(TokioExecutor::new());
            builder.http1().timer(TokioTimer::new()).header_read_timeout(limits.first_byte);
            builder.http2().timer(TokioTimer::new());
            let peer = conn.peer;
            if let Err(e) = watcher.watch(builder.serve_connection(TokioIo::new(conn), svc)).await {
                tracing::debug!(%peer, error = %e, "HTTP connection ended");
            }
        });
    }
    graceful.shutdown().await;
}

impl AsyncRead for Conn {
    fn poll_read(mut self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &mut ReadBuf<'_>) -> Poll<io::Result<()>> {
        let before = buf.filled().len();
        let polled = match &mut self.io {
            Io::Plain(s) => Pin::new(s).poll_read(cx, buf),
            Io::Tls(s) => Pin::new(s.as_mut()).poll_read(cx, buf),
        };
        match polled {
            Poll::Ready(Ok(())) if buf.filled().len() > before => {
                self.deadline = None;
                Poll::Ready(Ok(()))
            }
            Poll::Pending => {
                let expired = self.deadline.as_mut().is_some_and(|d| d.as_mut().poll(cx).is_ready());
                if expired {
                    return Poll::Ready(Err(io::Error::new(io::ErrorKind::TimedOut, "no request bytes in time")));
                }
                Poll::Pending
            }
            other => other,
        }
    }
}

impl AsyncWrite for Conn {
    fn poll_write(mut self: Pin<&mut Self>, cx: &mut Context<'_>, data: &[u8]) -> Poll<io::Result<usize>> {
        match &mut self.io {
            Io::Plain(s) => Pin::new(s).poll_write(cx, data),
            Io::Tls(s) => Pin::new(s.as_mut()).poll_write(cx, data),
        }
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        match &mut self.io {
            Io::Plain(s) => Pin::new(s).poll_flush(cx),
            Io::Tls(s) => Pin::new(s.as_mut()).poll_flush(cx),
        }
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        match &mut self.io {
            Io::Plain(s) => Pin::new(s).poll_shutdown(cx),
            Io::Tls(s) => Pin::new(s.as_mut()).poll_shutdown(cx),
        }
    }

    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        match &mut self.io {
            Io::Plain(s) => Pin::new(s).poll_write_vectored(cx, bufs),
            Io::Tls(s) => Pin::new(s.as_mut()).poll_write_vectored(cx, bufs),
        }
    }

    fn is_write_vectored(&self) -> bool {
        match &self.io {
            Io::Plain(s) => s.is_write_vectored(),
            Io::Tls(s) => s.is_write_vectored(),
        }
    }
}

impl tonic::transport::server::Connected for Conn {
    type ConnectInfo = tonic::transport::server::TcpConnectInfo;

    fn connect_info(&self) -> Self::ConnectInfo {
        let local = match &self.io {
            Io::Plain(s) => s.local_addr().ok(),
            Io::Tls(s) => s.get_ref().0.local_addr().ok(),
        };
        tonic::transport::server::TcpConnectInfo { local_addr: local, remote_addr: Some(self.peer) }
    }
}
