//! Test doubles shared by the unit tests: a scripted in-memory device and a
//! rig-sim on loopback.

use std::io::{self, Cursor, Read, Write};

use twintune_crystal::CrystalParams;

/// An in-memory device: replies scripted up front, every written byte kept.
/// Once the script runs out, reads time out like a silent device.
pub(crate) struct FakeStream {
    replies: Cursor<Vec<u8>>,
    written: Vec<u8>,
}

impl FakeStream {
    pub(crate) fn new(replies: &[&str]) -> FakeStream {
        let text: String = replies.iter().map(|r| format!("{r}\n")).collect();
        FakeStream {
            replies: Cursor::new(text.into_bytes()),
            written: Vec::new(),
        }
    }

    pub(crate) fn written(&self) -> &str {
        std::str::from_utf8(&self.written).unwrap()
    }
}

impl Read for FakeStream {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        match self.replies.read(buf)? {
            0 => Err(io::Error::new(io::ErrorKind::TimedOut, "no reply scripted")),
            n => Ok(n),
        }
    }
}

impl Write for FakeStream {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        self.written.extend_from_slice(buf);
        Ok(buf.len())
    }

    fn flush(&mut self) -> io::Result<()> {
        Ok(())
    }
}

/// A rig-sim on 127.0.0.1:0 in a background runtime; dropping it stops the server.
pub(crate) struct RigSim {
    pub(crate) port: u16,
    _stop: tokio::sync::oneshot::Sender<()>,
    _rt: tokio::runtime::Runtime,
}

pub(crate) fn start_rig_sim(
    params: &CrystalParams,
    seed: u64,
    mode: twintune_rig_sim::ClockMode,
) -> RigSim {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .unwrap();
    let listener = rt
        .block_on(tokio::net::TcpListener::bind("127.0.0.1:0"))
        .unwrap();
    let port = listener.local_addr().unwrap().port();
    let (stop, rx) = tokio::sync::oneshot::channel::<()>();
    rt.spawn(twintune_rig_sim::serve(
        listener,
        params.clone(),
        seed,
        mode,
        async {
            let _ = rx.await;
        },
    ));
    RigSim {
        port,
        _stop: stop,
        _rt: rt,
    }
}
