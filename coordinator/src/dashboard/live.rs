//! What one page shows, and the event stream that keeps it current. A
//! stream wakes every [`TICK`], and does work only when the coordinator
//! reports a change ([`Coordinator::changes`]); it then renders the page's
//! fragments and sends those whose markup changed, as `swap` events
//! (`{"id": ..., "html": ...}`). The costly parts are throttled: the
//! campaign list and the cost figure to once per [`SLOW_TICK`], the trials
//! (read from the store) only when their count moved. A stream costs the
//! coordinator nothing while nothing happens, and the dispatch path only an
//! atomic increment.

use std::collections::HashMap;
use std::convert::Infallible;
use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::response::sse::{Event, KeepAlive, Sse};
use tokio_stream::wrappers::ReceiverStream;
use twintune_proto::{ServiceError, pb};
use twintune_report::HistoryBuilder;
use twintune_store::Store;

use super::pages;
use super::view::{CampaignView, Viewer};
use crate::service::Coordinator;

/// How often an open page's stream looks for changes.
pub const TICK: Duration = Duration::from_millis(250);
/// How often the heavier fragments are drawn again at most.
pub const SLOW_TICK: Duration = Duration::from_secs(1);

/// The pages that have a stream.
pub(super) enum Page {
    Index,
    Rigs,
    Campaign(String),
}

impl CampaignView {
    pub async fn load<S: Store + Clone>(
        coord: &Coordinator<S>,
        id: &str,
    ) -> Result<CampaignView, ServiceError> {
        let status = coord.status(id).await?;
        let mut view = CampaignView {
            result: coord.result(id).await?,
            status,
            trials: Vec::new(),
            last_trace: None,
            history: HistoryBuilder::default(),
            history_read: 0,
            running: coord.running_trial(id),
        };
        view.read_trials(coord, id).await?;
        view.read_history(coord, id).await?;
        Ok(view)
    }

    async fn read_trials<S: Store + Clone>(
        &mut self,
        coord: &Coordinator<S>,
        id: &str,
    ) -> Result<(), ServiceError> {
        if self.status.rig.is_none() {
            return Ok(());
        }
        let mut trials = coord.trials(id, true).await?;
        self.last_trace = trials
            .iter()
            .rev()
            .find(|t| t.state != pb::TrialState::Running as i32 && !t.trace.is_empty())
            .cloned();
        for t in &mut trials {
            t.trace.clear();
        }
        self.trials = trials;
        Ok(())
    }

    /// Reads the history entries that arrived since the last read.
    async fn read_history<S: Store + Clone>(
        &mut self,
        coord: &Coordinator<S>,
        id: &str,
    ) -> Result<(), ServiceError> {
        loop {
            let page = coord.history_page(id, self.history_read, 10_000).await?;
            if page.is_empty() {
                return Ok(());
            }
            self.history_read += page.len() as u64;
            for e in &page {
                self.history.push(&e.optimizer, e.best_cost, &e.params);
            }
        }
    }

    fn trials_done(&self) -> u64 {
        self.status.rig.as_ref().map_or(0, |r| r.trials_done)
    }
}

/// The `swap` events of one open page, until the client leaves or the
/// dashboard stops.
pub(super) fn stream<S: Store + Clone>(
    coord: Arc<Coordinator<S>>,
    page: Page,
    viewer: Viewer,
    stop: tokio_util::sync::CancellationToken,
) -> axum::response::Response {
    use axum::response::IntoResponse;
    let (tx, rx) = tokio::sync::mpsc::channel::<Result<Event, Infallible>>(16);
    tokio::spawn(async move {
        let mut sent: HashMap<&'static str, String> = HashMap::new();
        let mut seen = u64::MAX;
        // A change not yet drawn by the fast and by the slow fragments.
        let (mut fast_dirty, mut slow_dirty) = (false, false);
        let mut slow_at: Option<Instant> = None;
        let mut view: Option<CampaignView> = None;
        loop {
            let now = coord.changes();
            if now != seen {
                seen = now;
                fast_dirty = true;
                slow_dirty = true;
            }
            let slow = slow_dirty && slow_at.is_none_or(|t| t.elapsed() >= SLOW_TICK);
            if slow {
                slow_at = Some(Instant::now());
                slow_dirty = false;
            }
            let fragments = match &page {
                Page::Index if slow => match coord.list().await {
                    Ok(list) => vec![("campaigns", pages::campaigns_table(&viewer, &list))],
                    Err(e) => vec![("campaigns", pages::problem(&e.to_string()))],
                },
                Page::Rigs if fast_dirty => match coord.rigs().await {
                    Ok(rigs) => vec![("rigs", pages::rigs_table(&viewer, &rigs))],
                    Err(e) => vec![("rigs", pages::problem(&e.to_string()))],
                },
                Page::Campaign(id) if fast_dirty || slow => {
                    match refresh(&coord, id, &mut view, slow).await {
                        Ok(()) => {
                            let v = view.as_ref().expect("refreshed");
                            pages::campaign_fragments(&viewer, v, slow)
                        }
                        Err(e) => vec![("summary", pages::problem(&e.to_string()))],
                    }
                }
                _ => Vec::new(),
            };
            fast_dirty = false;
            for (id, html) in fragments {
                if sent.get(id) == Some(&html) {
                    continue;
                }
                let data = serde_json::json!({ "id": id, "html": html }).to_string();
                if tx
                    .send(Ok(Event::default().event("swap").data(data)))
                    .await
                    .is_err()
                {
                    return;
                }
                sent.insert(id, html);
            }
            tokio::select! {
                _ = tokio::time::sleep(TICK) => {}
                _ = tx.closed() => return,
                _ = stop.cancelled() => return,
            }
        }
    });
    Sse::new(ReceiverStream::new(rx))
        .keep_alive(KeepAlive::default())
        .into_response()
}

/// Brings a campaign's view up to date; the result and the history (the
/// cost figure) only when `slow`.
async fn refresh<S: Store + Clone>(
    coord: &Coordinator<S>,
    id: &str,
    view: &mut Option<CampaignView>,
    slow: bool,
) -> Result<(), ServiceError> {
    let Some(v) = view else {
        *view = Some(CampaignView::load(coord, id).await?);
        return Ok(());
    };
    let before = v.trials_done();
    v.status = coord.status(id).await?;
    v.running = coord.running_trial(id);
    let running_index = v.running.as_ref().map(|t| t.index);
    let listed_running = v
        .trials
        .last()
        .filter(|t| t.state == pb::TrialState::Running as i32)
        .map(|t| t.index);
    if v.trials_done() != before || running_index != listed_running {
        v.read_trials(coord, id).await?;
    }
    if slow {
        v.result = coord.result(id).await?;
        v.read_history(coord, id).await?;
    }
    Ok(())
}
