//! The gRPC listener's connections, capped: at most
//! [`ListenerLimits::max_connections`] are open at once, the rest wait in
//! the kernel's accept queue until one closes (a flood of idle or slow
//! clients holds memory for at most that many). Each open connection holds
//! one permit for as long as it lives.

use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};

use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::TcpStream;
use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use tokio_stream::{Stream, StreamExt};
use tonic::transport::server::{Connected, TcpConnectInfo, TcpIncoming};

/// Caps on the gRPC listener (`--max-connections`, `--max-streams`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ListenerLimits {
    /// Connections open at once.
    pub max_connections: usize,
    /// Concurrent HTTP/2 streams (calls) per connection.
    pub max_streams: u32,
}

impl Default for ListenerLimits {
    fn default() -> Self {
        ListenerLimits {
            max_connections: 1024,
            max_streams: 256,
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
        Ok(())
    }
}

/// A connection and its permit.
pub struct Capped {
    io: TcpStream,
    _permit: OwnedSemaphorePermit,
}

/// The listener's connections, at most `max` at once.
pub fn capped(
    incoming: TcpIncoming,
    max: usize,
) -> impl Stream<Item = Result<Capped, std::io::Error>> + Send + 'static {
    let permits = Arc::new(Semaphore::new(max.max(1)));
    futures::stream::unfold(
        (Box::pin(incoming), permits),
        |(mut incoming, permits)| async move {
            let permit = permits.clone().acquire_owned().await.ok()?;
            let next = incoming.next().await?;
            let item = next.map(|io| Capped {
                io,
                _permit: permit,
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
        Pin::new(&mut self.io).poll_read(cx, buf)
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
        let mut conns = Box::pin(capped(TcpIncoming::from(l), 2));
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
}
