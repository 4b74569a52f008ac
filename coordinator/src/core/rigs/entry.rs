//! A rig agent as the coordinator knows it, and its state as users see it.

use twintune_proto::pb;
use twintune_store::RigInfo;

use super::run::Phase;
use crate::core::ConnId;
use crate::core::campaign::Campaign;

/// A rig agent known to the coordinator.
pub struct RigEntry {
    pub info: RigInfo,
    /// The live session, if connected.
    pub conn: Option<ConnId>,
    pub telemetry: Option<pb::RigTelemetry>,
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
                run.plan.trials_planned()
            ),
        }
    }

    pub fn to_pb(&self, campaign: Option<&Campaign>) -> pb::RigStatus {
        pb::RigStatus {
            rig_id: self.info.id.clone(),
            device_id: self.info.device_id.clone(),
            firmware: self.info.firmware.clone(),
            crystal: self.info.crystal.clone(),
            limits: Some(pb::RigLimits {
                vmax_volts: self.info.vmax_volts,
                min_interval_ms: self.info.min_interval_ms,
                max_pulses_per_trial: self.info.max_pulses_per_trial,
            }),
            state: self.state_label(campaign),
            campaign_id: self.busy.as_ref().map(|b| b.0.clone()).unwrap_or_default(),
            last_seen_unix_ms: self.info.last_seen_unix_ms,
            telemetry: self.telemetry.clone(),
            online: self.conn.is_some(),
            hold: self.hold.clone().unwrap_or_default(),
        }
    }
}
