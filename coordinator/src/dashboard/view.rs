//! What the pages draw: who is looking, and a campaign as its page shows
//! it. Plain data, so the gate ([`super::auth`]), the pages and the stream
//! ([`super::live`], which loads a view) read it and none of them reads
//! another's types.

use twintune_proto::pb;
use twintune_report::HistoryBuilder;

use crate::core::RunningTrial;

/// A request that may see the pages, and the CSRF value its forms carry.
#[derive(Clone, Debug)]
pub(crate) struct Viewer {
    pub csrf: String,
    /// Tokens are on: the pages offer a logout.
    pub tokens_on: bool,
}

/// Everything a campaign's page draws.
pub(crate) struct CampaignView {
    pub status: pb::CampaignStatus,
    pub result: pb::CampaignResult,
    /// Finished and running trials, newest last, without traces.
    pub trials: Vec<pb::Trial>,
    /// The trace of the last finished trial, shown while none runs.
    pub last_trace: Option<pb::Trial>,
    pub history: HistoryBuilder,
    /// History entries read so far.
    pub history_read: u64,
    pub running: Option<RunningTrial>,
}

/// A campaign's status, for the pages.
pub(crate) fn state_label(s: &pb::CampaignStatus) -> &'static str {
    pb::CampaignState::try_from(s.state)
        .map(|st| st.label())
        .unwrap_or("unknown")
}
