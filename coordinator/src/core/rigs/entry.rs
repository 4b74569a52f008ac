//! A rig agent as the coordinator knows it, and its state as users see it.

use twintune_campaign::RigTelemetry;
use twintune_store::RigInfo;

use super::run::Phase;
use crate::core::ConnId;
use crate::core::campaign::Campaign;

/// A rig agent known to the coordinator.
pub struct RigEntry {
    pub info: RigInfo,
    /// The live session, if connected.
    pub conn: Option<ConnId>,
    pub telemetry: Option<RigTelemetry>,
    /// (campaign, job id) of the job the rig runs.
    pub busy: Option<(String, String)>,
    /// Why the rig takes no job (an e-stop its agent holds, from its hello
    /// or telemetry, or one this coordinator sent); cleared only by a new
    /// session whose hello holds none.
    pub hold: Option<String>,
    /// An operator's e-stop not yet sent to the agent.
    pub estop_pending: Option<String>,
}

impl RigEntry {
    /// A rig the store knows and no agent of which is connected here.
    pub fn offline(info: RigInfo) -> Self {
        RigEntry {
            info,
            conn: None,
            telemetry: None,
            busy: None,
            hold: None,
            estop_pending: None,
        }
    }

    /// `campaign`: the one it is busy for, if any.
    pub fn state_label(&self, campaign: Option<&Campaign>) -> String {
        if self.conn.is_none() {
            return "offline".into();
        }
        if self.hold.is_some()
            || self.telemetry.as_ref().is_some_and(|t| t.estopped) && self.busy.is_none()
        {
            return "e-stopped".into();
        }
        let Some((cid, _)) = &self.busy else {
            return "idle".into();
        };
        let Some(run) = campaign
            .filter(|c| &c.record.id == cid)
            .and_then(|c| c.rig.as_ref())
        else {
            return "idle".into();
        };
        match run.progress.phase {
            Phase::Collect => format!(
                "collecting {}/{}",
                run.samples.len(),
                run.plan.collect.samples
            ),
            _ => format!(
                "trial {} of {}",
                run.progress.trials_started,
                run.trials_planned()
            ),
        }
    }
}
