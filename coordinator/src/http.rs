//! The coordinator's HTTP listeners (`--metrics`, `--dashboard`): one
//! accept loop for both, hyper's HTTP/1.1 under an axum router. Each
//! listener holds at most its cap of connections (the rest wait in the
//! kernel's accept queue), gives a request head and a TLS handshake
//! [`HEAD_TIMEOUT`] to arrive (a slow-loris client is dropped, not held),
//! and ends gracefully on stop.

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use axum::Router;
use tokio_util::sync::CancellationToken;

/// The token of an `Authorization: Bearer` header: `None` without the
/// header, `Some(Err(()))` for another scheme or an empty token.
pub fn bearer(headers: &axum::http::HeaderMap) -> Option<Result<&str, ()>> {
    let v = headers.get(axum::http::header::AUTHORIZATION)?;
    Some(
        v.to_str()
            .ok()
            .and_then(|s| s.strip_prefix("Bearer "))
            .map(str::trim)
            .filter(|t| !t.is_empty())
            .ok_or(()),
    )
}

/// A request head (or a TLS handshake) must arrive within this.
pub const HEAD_TIMEOUT: Duration = Duration::from_secs(10);

/// Serves `app` on `listener` until `stop`, over TLS when `tls` is given,
/// with at most `max_connections` open at once. `what` names the listener
/// in the log.
pub async fn serve(
    listener: tokio::net::TcpListener,
    tls: Option<Arc<tokio_rustls::rustls::ServerConfig>>,
    app: Router,
    max_connections: usize,
    what: &'static str,
    stop: CancellationToken,
) {
    let acceptor = tls.map(tokio_rustls::TlsAcceptor::from);
    let permits = Arc::new(tokio::sync::Semaphore::new(max_connections.max(1)));
    loop {
        let permit = tokio::select! {
            _ = stop.cancelled() => return,
            p = permits.clone().acquire_owned() => p.expect("the semaphore is never closed"),
        };
        let (sock, peer) = tokio::select! {
            _ = stop.cancelled() => return,
            r = listener.accept() => match r {
                Ok(s) => s,
                Err(e) => {
                    tracing::warn!(listener = what, error = %e, "accept failed");
                    tokio::time::sleep(Duration::from_millis(100)).await;
                    continue;
                }
            },
        };
        let _ = sock.set_nodelay(true);
        let app = app.clone();
        let acceptor = acceptor.clone();
        let stop = stop.clone();
        tokio::spawn(async move {
            let _permit = permit;
            match acceptor {
                None => connection(sock, app, peer, what, stop).await,
                Some(a) => match tokio::time::timeout(HEAD_TIMEOUT, a.accept(sock)).await {
                    Ok(Ok(s)) => connection(s, app, peer, what, stop).await,
                    Ok(Err(e)) => {
                        tracing::debug!(listener = what, %peer, error = %e, "tls handshake failed")
                    }
                    Err(_) => tracing::debug!(listener = what, %peer, "tls handshake timed out"),
                },
            }
        });
    }
}

async fn connection<IO>(
    io: IO,
    app: Router,
    peer: SocketAddr,
    what: &'static str,
    stop: CancellationToken,
) where
    IO: tokio::io::AsyncRead + tokio::io::AsyncWrite + Unpin + Send + 'static,
{
    let service = hyper_util::service::TowerToHyperService::new(app);
    let conn = hyper::server::conn::http1::Builder::new()
        .timer(hyper_util::rt::TokioTimer::new())
        .header_read_timeout(HEAD_TIMEOUT)
        .serve_connection(hyper_util::rt::TokioIo::new(io), service);
    tokio::pin!(conn);
    tokio::select! {
        r = conn.as_mut() => {
            if let Err(e) = r {
                tracing::debug!(listener = what, %peer, error = %e, "connection ended");
            }
            return;
        }
        _ = stop.cancelled() => {}
    }
    // Long responses (the dashboard's event streams) end on the same stop.
    conn.as_mut().graceful_shutdown();
    let _ = tokio::time::timeout(Duration::from_secs(2), conn).await;
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::{Read, Write};

    async fn served(max: usize) -> (u16, CancellationToken) {
        let l = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let port = l.local_addr().unwrap().port();
        let stop = CancellationToken::new();
        let app = Router::new().route("/", axum::routing::get(|| async { "hi" }));
        tokio::spawn(serve(l, None, app, max, "test", stop.clone()));
        (port, stop)
    }

    fn get(port: u16) -> std::io::Result<String> {
        let mut s = std::net::TcpStream::connect(("127.0.0.1", port))?;
        s.set_read_timeout(Some(Duration::from_secs(2)))?;
        s.write_all(b"GET / HTTP/1.1\r\nHost: t\r\nConnection: close\r\n\r\n")?;
        let mut out = String::new();
        s.read_to_string(&mut out)?;
        Ok(out)
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn connections_beyond_the_cap_wait_until_one_closes() {
        let (port, stop) = served(2).await;
        let idle: Vec<std::net::TcpStream> = (0..2)
            .map(|_| std::net::TcpStream::connect(("127.0.0.1", port)).unwrap())
            .collect();
        let waiting = tokio::task::spawn_blocking(move || get(port));
        tokio::time::sleep(Duration::from_millis(300)).await;
        assert!(
            !waiting.is_finished(),
            "a third connection was served beyond the cap of 2"
        );
        drop(idle);
        let out = waiting.await.unwrap().unwrap();
        assert!(
            out.starts_with("HTTP/1.1 200") && out.ends_with("hi"),
            "{out}"
        );
        stop.cancel();
    }
}
