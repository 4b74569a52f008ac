//! The scheduling state machine, free of network and storage: campaigns and
//! their optimisers, batches of candidates gathered across campaigns, leases
//! with deadlines, and the application of results exactly once. The server
//! wraps it in a mutex and persists the [`Commit`]s it returns, in order.
//!
//! Children: [`campaign`] (one campaign and its commits), [`batches`] (the
//! simulated evaluations: leases, results exactly once) and [`rigs`] (the
//! hardware phases and the training job). Types flow down only: this file
//! holds [`Core`] and takes nothing from the children that implement it.

mod batches;
mod campaign;
mod rigs;

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::time::{Duration, Instant};
use twintune_optim::Candidate;
use twintune_store::{CampaignState, Commit, CrystalModel};

#[cfg(test)]
pub(crate) use batches::tests;
pub use campaign::Campaign;
pub use rigs::entry::RigEntry;
pub use rigs::phases::Next as RigNext;
pub(crate) use rigs::phases::recover;
pub use rigs::run::{Phase, RigProgress, RigRun};
pub use rigs::{EstopError, RunningTrial};

pub type ConnId = u64;

pub(crate) fn now_ms() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis() as u64)
        .unwrap_or(0)
}

struct Task {
    campaign: String,
    optimizer: usize,
    candidate: Candidate,
}

struct BatchEntry {
    tasks: Vec<Task>,
    lease: Option<(ConnId, Instant)>,
}

/// What applying one batch result did.
#[derive(Debug, Default, PartialEq)]
pub struct Applied {
    /// The commit to persist (empty when nothing changed).
    pub commit: Commit,
    /// Campaigns whose status changed.
    pub touched: Vec<String>,
    pub applied: usize,
    pub ignored: usize,
}

pub struct Core {
    campaigns: BTreeMap<String, Campaign>,
    batch_size: usize,
    lease: Duration,
    batches: HashMap<String, BatchEntry>,
    /// Batches whose lease expired or whose worker left, handed out first.
    requeued: VecDeque<String>,
    /// Prefix of batch ids, unique per coordinator start so a late result
    /// from before a restart can never match a new batch.
    epoch: String,
    next_batch: u64,
    rigs: BTreeMap<String, RigEntry>,
    /// The current model of each crystal label.
    crystal_models: HashMap<String, CrystalModel>,
    /// Round-robin start over campaigns, so one big campaign cannot starve others.
    cursor: usize,
    draining: bool,
}

impl Core {
    pub fn new(batch_size: usize, lease: Duration) -> Self {
        Core {
            campaigns: BTreeMap::new(),
            batch_size: batch_size.max(1),
            lease,
            batches: HashMap::new(),
            requeued: VecDeque::new(),
            epoch: uuid::Uuid::new_v4().simple().to_string()[..8].to_string(),
            next_batch: 0,
            rigs: BTreeMap::new(),
            crystal_models: HashMap::new(),
            cursor: 0,
            draining: false,
        }
    }
}

/// What the server reads of the state machine; the fields stay private.
impl Core {
    pub fn campaign(&self, id: &str) -> Option<&Campaign> {
        self.campaigns.get(id)
    }

    pub fn campaigns(&self) -> impl Iterator<Item = &Campaign> {
        self.campaigns.values()
    }

    /// What a running campaign whose rig holds an e-stop says: that it waits.
    pub fn waiting_message(&self, c: &Campaign) -> Option<String> {
        if c.state() != CampaignState::Running {
            return None;
        }
        let plan = &c.rig.as_ref()?.plan;
        let hold = self.rigs.get(&plan.id)?.hold.as_ref()?;
        Some(format!(
            "waiting: rig {} takes no job ({hold}); restart its agent with --reset-estop to go on",
            plan.id
        ))
    }

    /// The trial running on any rig for campaign `id`.
    pub fn running_trial_of(&self, id: &str) -> Option<RunningTrial> {
        let rig = &self.campaigns.get(id)?.rig.as_ref()?.plan.id;
        self.running_trial(rig).filter(|t| t.campaign == id)
    }

    /// Campaigns running now (ended ones do not count against the limit).
    pub fn running_campaigns(&self) -> usize {
        self.campaigns
            .values()
            .filter(|c| c.state() == CampaignState::Running)
            .count()
    }

    /// The campaign rig `e` is busy for, if any.
    fn busy_for(&self, e: &RigEntry) -> Option<&Campaign> {
        e.busy.as_ref().and_then(|(cid, _)| self.campaigns.get(cid))
    }

    /// Every known rig's state as users see it ("idle", "trial 3 of 22").
    pub fn rig_state_labels(&self) -> Vec<String> {
        self.rigs
            .values()
            .map(|e| e.state_label(self.busy_for(e)))
            .collect()
    }

    /// The campaign rig `rig` works for.
    pub fn busy_campaign(&self, rig: &str) -> Option<&Campaign> {
        self.busy_for(self.rigs.get(rig)?)
    }

    /// The rigs connected since this coordinator started, each with the
    /// campaign it is busy for.
    pub fn rig_entries(&self) -> impl Iterator<Item = (&RigEntry, Option<&Campaign>)> {
        self.rigs.values().map(|e| (e, self.busy_for(e)))
    }

    /// Whether rig `rig` is firing a collection job now.
    pub fn rig_collecting(&self, rig: &str) -> bool {
        self.rigs
            .get(rig)
            .and_then(|e| self.busy_for(e))
            .and_then(|c| c.rig.as_ref())
            .and_then(|r| r.job.as_ref())
            .is_some_and(|j| matches!(j.state, rigs::run::JobState::Collect))
    }

    /// The current model of a crystal, as stored.
    pub fn add_crystal_model(&mut self, m: CrystalModel) {
        self.crystal_models.insert(m.crystal.clone(), m);
    }

    /// From now on nothing is leased or sent to a rig.
    pub fn start_draining(&mut self) {
        self.draining = true;
    }

    pub fn is_draining(&self) -> bool {
        self.draining
    }
}
