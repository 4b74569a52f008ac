//! The skeleton both long-lived sessions share, worker and rig agent alike:
//! refused while draining, then a loop that hands out what it can, and waits
//! for news (new work, a poll tick, a message from the peer, the stop), and
//! one end that gives back what the peer held.

use std::future::Future;
use std::time::Duration;
use tokio::sync::{Notify, mpsc};
use tokio_stream::StreamExt;
use tokio_stream::wrappers::ReceiverStream;
use tokio_util::sync::CancellationToken;
use tonic::{Response, Status, Streaming};
use twintune_proto::ServiceError;
use twintune_store::Store;

use super::{BoxStream, Coordinator};

/// What the coordinator sends a peer.
pub(super) type Outbox<T> = mpsc::Sender<Result<T, Status>>;

/// Whether a session goes on.
pub(super) enum Flow {
    Continue,
    End,
}

/// One kind of session: what it sends, what it receives, when it ends.
pub(super) trait Session: Send + 'static {
    type In: Send + 'static;
    type Out: Send + 'static;

    /// How often it wakes when nothing happens (a lost wake-up costs at
    /// most this long).
    fn poll_every(&self) -> Duration;

    /// Sends the peer what can go out now.
    fn dispatch(&mut self, out: &Outbox<Self::Out>) -> impl Future<Output = ()> + Send;

    /// One message from the peer.
    fn receive(
        &mut self,
        msg: Self::In,
        out: &Outbox<Self::Out>,
    ) -> impl Future<Output = Flow> + Send;

    /// A poll tick.
    fn tick(&mut self) -> Flow {
        Flow::Continue
    }

    /// The peer left, the session ended or the coordinator stops.
    fn end(self);
}

/// Runs `s` until its peer leaves, it ends itself or `stop` fires.
pub(super) async fn run<T: Session>(
    mut s: T,
    stop: &CancellationToken,
    work: &Notify,
    mut inbound: Streaming<T::In>,
    out: Outbox<T::Out>,
) where
    Streaming<T::In>: tokio_stream::Stream<Item = Result<T::In, Status>>,
{
    let mut poll = tokio::time::interval(s.poll_every());
    loop {
        s.dispatch(&out).await;
        let notified = work.notified();
        let flow = tokio::select! {
            _ = stop.cancelled() => Flow::End,
            _ = notified => Flow::Continue,
            _ = poll.tick() => s.tick(),
            msg = inbound.next() => match msg {
                None | Some(Err(_)) => Flow::End,
                Some(Ok(m)) => s.receive(m, &out).await,
            },
        };
        if let Flow::End = flow {
            break;
        }
    }
    s.end();
}

impl<S: Store + Clone> Coordinator<S> {
    /// Opens a session stream for a peer: refused while draining, else
    /// `body` runs on its own task with the peer's messages and the sender
    /// of the reply stream.
    pub(super) fn open_session<In, Out, F, Fut>(
        &self,
        inbound: Streaming<In>,
        body: F,
    ) -> Result<Response<BoxStream<Out>>, Status>
    where
        In: Send + 'static,
        Out: Send + 'static,
        F: FnOnce(Streaming<In>, Outbox<Out>) -> Fut,
        Fut: Future<Output = ()> + Send + 'static,
    {
        if self.core().is_draining() {
            return Err(ServiceError::Unavailable("coordinator is draining".into()).into());
        }
        let (tx, rx) = mpsc::channel(16);
        tokio::spawn(body(inbound, tx));
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }
}
