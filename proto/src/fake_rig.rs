//! A stand-in coordinator for rig-agent tests (feature `test-support`): a
//! `RigService` that hands each agent session to the test as a [`Peer`],
//! which sends the agent commands and reads what the agent sends.
//!
//! Like a real coordinator it ends its half of a session once the agent ends
//! its own; `list` is not served.

use std::future::Future;
use std::net::SocketAddr;
use std::time::Duration;

use tokio::sync::mpsc;
use tokio_stream::wrappers::{ReceiverStream, TcpListenerStream};

use crate::pb;
use crate::pb::rig_message::Msg;
use crate::pb::rig_service_server::{RigService, RigServiceServer};

/// How long a [`Peer`] helper waits for the agent before it panics.
pub const WAIT: Duration = Duration::from_secs(20);

/// One agent session as the fake coordinator sees it.
pub struct Peer {
    pub to_agent: mpsc::Sender<Result<pb::RigCommand, tonic::Status>>,
    pub from_agent: mpsc::UnboundedReceiver<pb::RigMessage>,
}

/// The service: every session it accepts goes to `sessions`.
pub struct FakeRigService {
    sessions: mpsc::UnboundedSender<Peer>,
}

/// Serves a [`FakeRigService`] on a free loopback port until `shutdown`;
/// returns its address and the sessions agents open, in order.
pub async fn start(
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> (SocketAddr, mpsc::UnboundedReceiver<Peer>) {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
        .await
        .expect("binding the fake coordinator");
    let addr = listener
        .local_addr()
        .expect("the fake coordinator's address");
    let (tx, sessions) = mpsc::unbounded_channel();
    tokio::spawn(
        tonic::transport::Server::builder()
            .add_service(RigServiceServer::new(FakeRigService { sessions: tx }))
            .serve_with_incoming_shutdown(TcpListenerStream::new(listener), shutdown),
    );
    (addr, sessions)
}

#[tonic::async_trait]
impl RigService for FakeRigService {
    type SessionStream = ReceiverStream<Result<pb::RigCommand, tonic::Status>>;

    async fn session(
        &self,
        req: tonic::Request<tonic::Streaming<pb::RigMessage>>,
    ) -> Result<tonic::Response<Self::SessionStream>, tonic::Status> {
        let mut inbound = req.into_inner();
        // Room for a flood of jobs sent before the agent reads any.
        let (to_agent, mut commands) = mpsc::channel(256);
        let (response, rx) = mpsc::channel(256);
        let (tx, from_agent) = mpsc::unbounded_channel();
        tokio::spawn(async move {
            loop {
                tokio::select! {
                    m = inbound.message() => match m {
                        Ok(Some(m)) => { let _ = tx.send(m); }
                        _ => break,
                    },
                    c = commands.recv() => match c {
                        Some(c) => if response.send(c).await.is_err() { break },
                        None => break,
                    },
                }
            }
        });
        let _ = self.sessions.send(Peer {
            to_agent,
            from_agent,
        });
        Ok(tonic::Response::new(ReceiverStream::new(rx)))
    }

    async fn list(
        &self,
        _: tonic::Request<pb::ListRigsRequest>,
    ) -> Result<tonic::Response<pb::ListRigsResponse>, tonic::Status> {
        Err(tonic::Status::unimplemented("fake coordinator"))
    }
}

impl Peer {
    /// The agent's next message, within [`WAIT`].
    pub async fn recv(&mut self) -> Msg {
        tokio::time::timeout(WAIT, self.from_agent.recv())
            .await
            .expect("a message from the agent")
            .expect("the agent's stream is open")
            .msg
            .expect("a message with content")
    }

    /// Expects the hello, answers the welcome.
    pub async fn welcome(&mut self, heartbeat_ms: u64) -> pb::RigHello {
        let Msg::Hello(hello) = self.recv().await else {
            panic!("hello comes first")
        };
        self.send(pb::rig_command::Msg::Welcome(pb::RigWelcome {
            coordinator_id: "fake".into(),
            heartbeat_ms,
        }))
        .await;
        hello
    }

    pub async fn send(&self, msg: pb::rig_command::Msg) {
        self.to_agent
            .send(Ok(pb::RigCommand { msg: Some(msg) }))
            .await
            .unwrap();
    }

    /// Sends `job` as `job_id` of campaign `camp`; a trial gets a trial
    /// index of its own (an agent refuses a trial index it already ran).
    pub async fn job(&self, job_id: &str, mut job: pb::rig_job::Job) {
        static NEXT_TRIAL: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(1);
        if let pb::rig_job::Job::Trial(t) = &mut job {
            t.trial_index = NEXT_TRIAL.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        }
        self.send(pb::rig_command::Msg::Job(pb::RigJob {
            job_id: job_id.into(),
            campaign_id: "camp".into(),
            job: Some(job),
            lease_epoch: 0,
            lease_generation: String::new(),
        }))
        .await;
    }

    /// Progress chunks until the result of `job_id`.
    pub async fn until_result(
        &mut self,
        job_id: &str,
    ) -> (Vec<Vec<pb::Sample>>, Vec<Vec<pb::TraceRow>>, pb::JobResult) {
        let (mut samples, mut rows) = (Vec::new(), Vec::new());
        loop {
            match self.recv().await {
                Msg::CollectProgress(p) => {
                    assert_eq!(p.job_id, job_id);
                    samples.push(p.samples);
                }
                Msg::TrialProgress(p) => {
                    assert_eq!(p.job_id, job_id);
                    rows.push(p.rows);
                }
                Msg::Result(r) if r.job_id == job_id => return (samples, rows, r),
                Msg::Result(r) => panic!("result of another job: {r:?}"),
                Msg::Telemetry(_) => {}
                Msg::Hello(h) => panic!("hello again: {h:?}"),
            }
        }
    }

    /// The first telemetry that `pred` accepts.
    pub async fn telemetry_where(
        &mut self,
        pred: impl Fn(&pb::RigTelemetry) -> bool,
    ) -> pb::RigTelemetry {
        loop {
            if let Msg::Telemetry(t) = self.recv().await
                && pred(&t)
            {
                return t;
            }
        }
    }
}
