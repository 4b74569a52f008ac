//! The gRPC listener's connections, capped: at most
//! [`ListenerLimits::max_connections`] are open at once, the rest wait in
//! the kernel's accept queue until one closes (a flood of idle or slow
//! clients holds memory for at most that many). Each open connection holds
//! one permit for as long as it lives, and must deliver its opening (the
//! 24-byte HTTP/2 preface, or under TLS the first bytes of its handshake,
//! which tonic bounds in turn) within [`OPENING_DEADLINE`] of being
//! accepted, so a silent or slow-loris client frees its permit.

use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};

use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::TcpStream;
use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use tokio::time::Sleep;
use tokio_stream::{Stream, StreamExt};
use tonic::transport::server::{Connected, TcpConnectInfo, TcpIncoming};

/// How long an accepted connection has to deliver its opening (the
/// HTTP/2 preface; under TLS, the handshake): the HTTP listeners' request
/// head deadline, [`crate::http::HEAD_TIMEOUT`].
pub const OPENING_DEADLINE: std::time::Duration = crate::http::HEAD_TIMEOUT;

/// What a client sends first on a cleartext HTTP/2 connection (RFC 9113 3.4).
const PREFACE_BYTES: usize = 24;

/// Caps on the gRPC listener (`--max-connections`, `--max-streams`,
/// `--request-timeout-ms`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ListenerLimits {
    /// Connections open at once.
    pub max_connections: usize,
    /// Concurrent HTTP/2 streams (calls) per connection.
    pub max_streams: u32,
    /// The server's deadline for a call's handler: a unary call (its
    /// request received, handled and answered; a 256 MiB upload at
    /// 100 Mbit/s takes about 21 s) or the opening of a stream. A client's
    /// shorter `grpc-timeout` wins.
    pub request_timeout: std::time::Duration,
}

impl Default for ListenerLimits {
    fn default() -> Self {
        ListenerLimits {
            max_connections: 1024,
            max_streams: 256,
            request_timeout: std::time::Duration::from_secs(60),
        }
    }
}

impl ListenerLimits {
    pub fn validate(&self) -> Result<(), String> {
        if self.max_connections == 0 {
            return Err("--max-connections: 0 would refuse every client; use at least 1".into());
        }
        if self.max_streams == 0 {
            return Err("--max-streams: 0 would refuse every call; use at least 1".into());
        }
        if self.request_timeout < std::time::Duration::from_secs(1) {
            return Err(format!(
                "--request-timeout-ms: {} ms is below the 1000 ms minimum",
                self.request_timeout.as_millis()
            ));
        }
        Ok(())
    }
}

/// A connection and its permit; until its opening has arrived, the
/// deadline for it.
pub struct Capped {
    io: TcpStream,
    _permit: OwnedSemaphorePermit,
    opening: Option<Opening>,
}

struct Opening {
    deadline: Pin<Box<Sleep>>,
    /// Bytes read so far.
    read: usize,
}

/// The listener's connections, at most `max` at once, each closed when
/// its opening has not arrived `opening` after it was accepted.
pub fn capped(
    incoming: TcpIncoming,
    max: usize,
    opening: std::time::Duration,
) -> impl Stream<Item = Result<Capped, std::io::Error>> + Send + 'static {
    let permits = Arc::new(Semaphore::new(max.max(1)));
    futures::stream::unfold(
        (Box::pin(incoming), permits),
        move |(mut incoming, permits)| async move {
            let permit = permits.clone().acquire_owned().await.ok()?;
            let next = incoming.next().await?;
            let item = next.map(|io| Capped {
                io,
                _permit: permit,
                opening: Some(Opening {
                    deadline: Box::pin(tokio::time::sleep(opening)),
                    read: 0,
                }),
            });
            Some((item, (incoming, permits)))
        },
    )
}

impl Connected for Capped {
    type ConnectInfo = TcpConnectInfo;

    fn connect_info(&self) -> Self::ConnectInfo {
        self.io.connect_info()
    }
}

impl AsyncRead for Capped {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<std::io::Result<()>> {
        let before = buf.filled().len();
        let polled = Pin::new(&mut self.io).poll_read(cx, buf);
        let Some(opening) = self.opening.as_mut() else {
            return polled;
        };
        if let Poll::Ready(Ok(())) = &polled {
            opening.read += buf.filled().len() - before;
        }
        if opening.read >= PREFACE_BYTES {
            self.opening = None;
            return polled;
        }
        // The server always has a read pending while it waits for the
        // opening, so the deadline's wake-up lands here.
        if polled.is_pending() && opening.deadline.as_mut().poll(cx).is_ready() {
            return Poll::Ready(Err(std::io::Error::new(
                std::io::ErrorKind::TimedOut,
                "no http/2 preface before the opening deadline",
            )));
        }
        polled
    }
}

impl AsyncWrite for Capped {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<std::io::Result<usize>> {
        Pin::new(&mut self.io).poll_write(cx, buf)
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.io).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.io).poll_shutdown(cx)
    }

    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[std::io::IoSlice<'_>],
    ) -> Poll<std::io::Result<usize>> {
        Pin::new(&mut self.io).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.io.is_write_vectored()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zero_caps_are_refused_naming_the_flag() {
        assert!(ListenerLimits::default().validate().is_ok());
        let e = ListenerLimits {
            max_connections: 0,
            ..Default::default()
        }
        .validate()
        .unwrap_err();
        assert!(e.starts_with("--max-connections"), "{e}");
        let e = ListenerLimits {
            max_streams: 0,
            ..Default::default()
        }
        .validate()
        .unwrap_err();
        assert!(e.starts_with("--max-streams"), "{e}");
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn no_more_than_the_cap_is_accepted_until_one_closes() {
        let l = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = l.local_addr().unwrap();
        let mut conns = Box::pin(capped(TcpIncoming::from(l), 2, OPENING_DEADLINE));
        let _a = TcpStream::connect(addr).await.unwrap();
        let _b = TcpStream::connect(addr).await.unwrap();
        let _c = TcpStream::connect(addr).await.unwrap();
        let first = conns.next().await.unwrap().unwrap();
        let _second = conns.next().await.unwrap().unwrap();
        let third = tokio::time::timeout(std::time::Duration::from_millis(300), conns.next());
        assert!(
            third.await.is_err(),
            "a third connection beyond the cap of 2"
        );
        drop(first);
        let third = tokio::time::timeout(std::time::Duration::from_secs(5), conns.next());
        assert!(third.await.unwrap().unwrap().is_ok());
    }

    /// Reads what the server side of `conn` delivers until it ends: the
    /// bytes, or the error that ended it.
    async fn drain(mut conn: Capped) -> Result<Vec<u8>, std::io::ErrorKind> {
        use tokio::io::AsyncReadExt;
        let mut got = Vec::new();
        let mut buf = [0u8; 64];
        loop {
            match conn.read(&mut buf).await {
                Ok(0) => return Ok(got),
                Ok(n) => got.extend_from_slice(&buf[..n]),
                Err(e) => return Err(e.kind()),
            }
        }
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_connection_without_its_preface_by_the_deadline_is_ended_one_with_it_is_not() {
        use tokio::io::AsyncWriteExt;
        let opening = std::time::Duration::from_millis(300);
        let l = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = l.local_addr().unwrap();
        let mut conns = Box::pin(capped(TcpIncoming::from(l), 8, opening));
        let preface = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n";
        assert_eq!(preface.len(), PREFACE_BYTES);
        // Silent; part of the preface; all of it, in two writes; then more,
        // well after the deadline.
        let _silent = TcpStream::connect(addr).await.unwrap();
        let mut partial = TcpStream::connect(addr).await.unwrap();
        partial.write_all(&preface[..16]).await.unwrap();
        let mut whole = TcpStream::connect(addr).await.unwrap();
        whole.write_all(&preface[..10]).await.unwrap();
        whole.write_all(&preface[10..]).await.unwrap();
        let mut ends = Vec::new();
        for _ in 0..3 {
            let c = conns.next().await.unwrap().unwrap();
            ends.push(tokio::spawn(drain(c)));
        }
        let t = tokio::time::Instant::now();
        assert_eq!(
            ends.remove(0).await.unwrap(),
            Err(std::io::ErrorKind::TimedOut),
            "a silent connection"
        );
        assert_eq!(
            ends.remove(0).await.unwrap(),
            Err(std::io::ErrorKind::TimedOut),
            "16 of the preface's 24 bytes"
        );
        assert!(t.elapsed() < opening * 10, "ended late: {:?}", t.elapsed());
        tokio::time::sleep(opening * 2).await;
        whole.write_all(b"later").await.unwrap();
        drop(whole);
        let mut want = preface.to_vec();
        want.extend_from_slice(b"later");
        assert_eq!(ends.remove(0).await.unwrap(), Ok(want), "the whole preface");
    }
}
