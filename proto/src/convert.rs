//! Wire <-> domain conversions. Decoding names the field at fault, as
//! `SpecError`, so the coordinator answers INVALID_ARGUMENT with it.

use crate::pb;
use twintune_campaign::{
    ArtifactInfo, ArtifactKind, BoundsTable, CampaignSpec, CampaignState, CollectedSample,
    ParamBounds, PlantSpec, SpecError,
};
use twintune_control::closed_loop::CostWeights;
use twintune_control::controller::{
    ControlLaw, DeadbandIntegral, IntegralRestart, LawKind, Overshoot, SettleBand,
};
use twintune_control::{
    Constraints, ControllerParams, LoopConfig, ReferenceSpec, RobustConfig, RunMetrics,
    ThermalDrift,
};

/// A drift as the wire carries it (a `LoopConfig`'s, a `TrainResult`'s): a
/// gain of 0 is none.
pub fn drift_from_pb(decay: f64, um_per_v2: f64) -> Option<ThermalDrift> {
    (um_per_v2 != 0.0).then_some(ThermalDrift { decay, um_per_v2 })
}

fn usize_field(field: &str, v: u64) -> Result<usize, SpecError> {
    usize::try_from(v).map_err(|_| SpecError::new(field, format!("{v} is too large")))
}

impl TryFrom<&ReferenceSpec> for pb::ReferenceSpec {
    type Error = SpecError;

    fn try_from(r: &ReferenceSpec) -> Result<Self, SpecError> {
        use pb::reference_spec::Kind;
        let kind = match r {
            ReferenceSpec::PulseTrain {
                low_um,
                high_um,
                period,
            } => Kind::PulseTrain(pb::PulseTrain {
                low_um: *low_um,
                high_um: *high_um,
                period: *period as u64,
            }),
            ReferenceSpec::Steps { levels_um, hold } => Kind::Steps(pb::Steps {
                levels_um: levels_um.clone(),
                hold: *hold as u64,
            }),
            ReferenceSpec::RandomPlateaus {
                low_um,
                high_um,
                min_hold,
                max_hold,
                seed,
                small_step_share,
            } => Kind::RandomPlateaus(pb::RandomPlateaus {
                low_um: *low_um,
                high_um: *high_um,
                min_hold: *min_hold as u64,
                max_hold: *max_hold as u64,
                seed: *seed,
                small_step_share: *small_step_share,
            }),
            ReferenceSpec::Csv { .. } => {
                return Err(SpecError::new(
                    "reference.kind",
                    "csv references travel as their values (steps); read the file first",
                ));
            }
        };
        Ok(pb::ReferenceSpec { kind: Some(kind) })
    }
}

impl TryFrom<pb::ReferenceSpec> for ReferenceSpec {
    type Error = SpecError;

    fn try_from(r: pb::ReferenceSpec) -> Result<Self, SpecError> {
        use pb::reference_spec::Kind;
        Ok(match r.kind {
            None => return Err(SpecError::new("reference", "missing")),
            Some(Kind::PulseTrain(p)) => ReferenceSpec::PulseTrain {
                low_um: p.low_um,
                high_um: p.high_um,
                period: usize_field("reference.period", p.period)?,
            },
            Some(Kind::Steps(s)) => ReferenceSpec::Steps {
                levels_um: s.levels_um,
                hold: usize_field("reference.hold", s.hold)?,
            },
            Some(Kind::RandomPlateaus(p)) => ReferenceSpec::RandomPlateaus {
                low_um: p.low_um,
                high_um: p.high_um,
                min_hold: usize_field("reference.min_hold", p.min_hold)?,
                max_hold: usize_field("reference.max_hold", p.max_hold)?,
                seed: p.seed,
                small_step_share: p.small_step_share,
            },
        })
    }
}

impl From<&LoopConfig> for pb::LoopConfig {
    fn from(c: &LoopConfig) -> Self {
        pb::LoopConfig {
            e_min_um: c.law.e_min_um,
            vmax_volts: c.law.vmax_volts,
            integral_dt_s: c.law.integral_dt_s,
            ke: c.weights.ke,
            ku: c.weights.ku,
            kn: c.weights.kn,
            clear_integral_in_deadband: c.law.deadband_integral == DeadbandIntegral::Clear,
            restart_integral_from_zero: c.law.integral_restart == IntegralRestart::Zero,
            settle_in_half_band: c.law.settle_band == SettleBand::Half,
            no_overshoot_bracket: c.law.overshoot == Overshoot::None,
            law: c.law.kind.name().to_string(),
            still_um: c.law.still_um,
            drift_decay: c.law.drift.map_or(0.0, |d| d.decay),
            drift_um_per_v2: c.law.drift.map_or(0.0, |d| d.um_per_v2),
        }
    }
}

/// A message from a sender that predates laws (no `law`, no `still_um`)
/// reads as the paper's law with the default resolution.
impl TryFrom<pb::LoopConfig> for LoopConfig {
    type Error = SpecError;

    fn try_from(c: pb::LoopConfig) -> Result<Self, SpecError> {
        let kind = if c.law.is_empty() {
            LawKind::Paper
        } else {
            c.law.parse().map_err(|e: twintune_control::UnknownLaw| {
                SpecError::new("loop.law", e.to_string())
            })?
        };
        let defaults = ControlLaw::default();
        Ok(LoopConfig {
            law: ControlLaw {
                kind,
                still_um: if c.still_um == 0.0 {
                    defaults.still_um
                } else {
                    c.still_um
                },
                e_min_um: c.e_min_um,
                vmax_volts: c.vmax_volts,
                integral_dt_s: c.integral_dt_s,
                deadband_integral: if c.clear_integral_in_deadband {
                    DeadbandIntegral::Clear
                } else {
                    DeadbandIntegral::Freeze
                },
                integral_restart: if c.restart_integral_from_zero {
                    IntegralRestart::Zero
                } else {
                    IntegralRestart::Bisect
                },
                settle_band: if c.settle_in_half_band {
                    SettleBand::Half
                } else {
                    SettleBand::None
                },
                overshoot: if c.no_overshoot_bracket {
                    Overshoot::None
                } else {
                    Overshoot::Bisect
                },
                drift: drift_from_pb(c.drift_decay, c.drift_um_per_v2),
            },
            weights: CostWeights {
                ke: c.ke,
                ku: c.ku,
                kn: c.kn,
            },
        })
    }
}

impl From<&PlantSpec> for pb::PlantSpec {
    fn from(p: &PlantSpec) -> Self {
        use pb::plant_spec::Plant;
        pb::PlantSpec {
            plant: Some(match p {
                PlantSpec::Model { id } => Plant::ModelId(id.clone()),
                PlantSpec::Crystal { toml } => Plant::CrystalToml(toml.clone()),
                PlantSpec::FromRig => Plant::FromRig(true),
            }),
        }
    }
}

impl TryFrom<pb::PlantSpec> for PlantSpec {
    type Error = SpecError;

    fn try_from(p: pb::PlantSpec) -> Result<Self, SpecError> {
        use pb::plant_spec::Plant;
        match p.plant {
            Some(Plant::ModelId(id)) => Ok(PlantSpec::Model { id }),
            Some(Plant::CrystalToml(toml)) => Ok(PlantSpec::Crystal { toml }),
            Some(Plant::FromRig(true)) => Ok(PlantSpec::FromRig),
            Some(Plant::FromRig(false)) | None => Err(SpecError::new(
                "model",
                "missing plant: model id or crystal",
            )),
        }
    }
}

impl TryFrom<&CampaignSpec> for pb::CampaignSpec {
    type Error = SpecError;

    fn try_from(s: &CampaignSpec) -> Result<Self, SpecError> {
        Ok(pb::CampaignSpec {
            name: s.name.clone(),
            reference: Some((&s.reference).try_into()?),
            iterations: s.iterations as u64,
            r#loop: Some((&s.loop_config).into()),
            start: s.start.values().to_vec(),
            bounds: s
                .bounds
                .iter()
                .map(|(name, [low, high])| pb::Bound {
                    name: name.to_string(),
                    low,
                    high,
                })
                .collect(),
            chains: s.chains,
            populations: s.populations,
            random_walk_json: serde_json::to_string(&s.random_walk).expect("config serialises"),
            ga_json: serde_json::to_string(&s.ga).expect("config serialises"),
            plant: Some((&s.plant).into()),
            seed: s.seed,
            rig_json: match &s.rig {
                Some(r) => serde_json::to_string(r).expect("rig plan serialises"),
                None => String::new(),
            },
            robust_json: serde_json::to_string(&s.robust).expect("config serialises"),
            constraints_json: serde_json::to_string(&s.constraints).expect("config serialises"),
        })
    }
}

/// A JSON-carried section; empty (a client that predates it) is its
/// default. A macro: this crate names serde only through serde_json.
macro_rules! json_or_default {
    ($field:expr, $json:expr) => {
        if $json.is_empty() {
            Ok(Default::default())
        } else {
            serde_json::from_str($json).map_err(|e| SpecError::new($field, e.to_string()))
        }
    };
}

impl TryFrom<pb::CampaignSpec> for CampaignSpec {
    type Error = SpecError;

    fn try_from(s: pb::CampaignSpec) -> Result<Self, SpecError> {
        let loop_config: LoopConfig = s
            .r#loop
            .ok_or_else(|| SpecError::new("loop", "missing"))?
            .try_into()?;
        // P[0] in the order of the law's parameters, Lambda by name
        let law = loop_config.law.kind;
        let start =
            ControllerParams::new(law, s.start).map_err(|e| twintune_campaign::start_error(&e))?;
        let mut table = BoundsTable::new();
        for b in &s.bounds {
            if table.insert(b.name.clone(), [b.low, b.high]).is_some() {
                return Err(SpecError::new(format!("bounds.{}", b.name), "given twice"));
            }
        }
        let bounds = ParamBounds::from_table(law, &table)?;
        Ok(CampaignSpec {
            name: s.name,
            reference: s
                .reference
                .ok_or_else(|| SpecError::new("reference", "missing"))?
                .try_into()?,
            iterations: usize_field("iterations", s.iterations)?,
            loop_config,
            start,
            bounds,
            chains: s.chains,
            populations: s.populations,
            random_walk: serde_json::from_str(&s.random_walk_json)
                .map_err(|e| SpecError::new("random_walk", e.to_string()))?,
            ga: serde_json::from_str(&s.ga_json)
                .map_err(|e| SpecError::new("ga", e.to_string()))?,
            plant: s
                .plant
                .ok_or_else(|| SpecError::new("model", "missing plant"))?
                .try_into()?,
            seed: s.seed,
            robust: json_or_default!("robust", &s.robust_json)?,
            constraints: json_or_default!("constraints", &s.constraints_json)?,
            rig: if s.rig_json.is_empty() {
                None
            } else {
                Some(
                    serde_json::from_str(&s.rig_json)
                        .map_err(|e| SpecError::new("rig", e.to_string()))?,
                )
            },
        })
    }
}

impl From<&pb::Sample> for CollectedSample {
    fn from(s: &pb::Sample) -> Self {
        CollectedSample {
            voltage_v: s.voltage_v,
            position_um: s.position_um,
            t_ms: s.t_ms,
        }
    }
}

impl From<CampaignState> for pb::CampaignState {
    fn from(s: CampaignState) -> Self {
        match s {
            CampaignState::Running => pb::CampaignState::Running,
            CampaignState::Done => pb::CampaignState::Done,
            CampaignState::Cancelled => pb::CampaignState::Cancelled,
            CampaignState::Failed => pb::CampaignState::Failed,
        }
    }
}

impl pb::CampaignState {
    /// Lowercase name for people and JSON output.
    pub fn label(self) -> &'static str {
        match self {
            pb::CampaignState::Unspecified => "unspecified",
            pb::CampaignState::Running => "running",
            pb::CampaignState::Done => "done",
            pb::CampaignState::Cancelled => "cancelled",
            pb::CampaignState::Failed => "failed",
        }
    }

    pub fn is_terminal(self) -> bool {
        matches!(
            self,
            pb::CampaignState::Done | pb::CampaignState::Cancelled | pb::CampaignState::Failed
        )
    }
}

impl From<ArtifactKind> for pb::ArtifactKind {
    fn from(k: ArtifactKind) -> Self {
        match k {
            ArtifactKind::Model => pb::ArtifactKind::Model,
            ArtifactKind::Dataset => pb::ArtifactKind::Dataset,
        }
    }
}

impl TryFrom<pb::ArtifactKind> for ArtifactKind {
    type Error = SpecError;

    fn try_from(k: pb::ArtifactKind) -> Result<Self, SpecError> {
        match k {
            pb::ArtifactKind::Model => Ok(ArtifactKind::Model),
            pb::ArtifactKind::Dataset => Ok(ArtifactKind::Dataset),
            pb::ArtifactKind::Unspecified => {
                Err(SpecError::new("kind", "artifact kind unspecified"))
            }
        }
    }
}

impl From<&ArtifactInfo> for pb::ArtifactInfo {
    fn from(a: &ArtifactInfo) -> Self {
        pb::ArtifactInfo {
            kind: pb::ArtifactKind::from(a.kind) as i32,
            id: a.id.clone(),
            size: a.size,
            name: a.name.clone(),
            created_unix_ms: a.created_unix_ms,
            labels: a.labels.clone().into_iter().collect(),
        }
    }
}

/// The scenarios of an evaluation context. Empty JSON comes from a
/// coordinator that predates them: the campaign's run alone, as then.
/// The law a campaign's status names; a coordinator that predates laws
/// sends none, and its campaigns ran the paper's.
pub fn campaign_law(s: &pb::CampaignStatus) -> &str {
    if s.law.is_empty() {
        LawKind::Paper.name()
    } else {
        &s.law
    }
}

pub fn context_robust(ctx: &pb::EvalContext) -> Result<RobustConfig, String> {
    let r: RobustConfig = if ctx.robust_json.is_empty() {
        RobustConfig::single()
    } else {
        serde_json::from_str(&ctx.robust_json).map_err(|e| format!("context robust_json: {e}"))?
    };
    r.validate()
        .map_err(|(field, m)| format!("context {field}: {m}"))?;
    Ok(r)
}

impl From<twintune_optim::Score> for pb::PruneBound {
    fn from(s: twintune_optim::Score) -> Self {
        pb::PruneBound {
            cost: s.cost,
            violation: s.violation,
        }
    }
}

impl From<pb::PruneBound> for twintune_optim::Score {
    fn from(b: pb::PruneBound) -> Self {
        twintune_optim::Score {
            cost: b.cost,
            violation: b.violation,
        }
    }
}

/// The constraints a context's stopped runs are judged by; none when the
/// context names none.
pub fn context_constraints(ctx: &pb::EvalContext) -> Result<Constraints, String> {
    if ctx.constraints_json.is_empty() {
        return Ok(Constraints::none());
    }
    let c: Constraints = serde_json::from_str(&ctx.constraints_json)
        .map_err(|e| format!("context constraints_json: {e}"))?;
    c.validate()
        .map_err(|(field, m)| format!("context {field}: {m}"))?;
    Ok(c)
}

/// The wire form of a context's scenarios (see [`context_robust`]).
pub fn robust_json(r: &RobustConfig) -> String {
    serde_json::to_string(r).expect("config serialises")
}

pub fn metrics_to_pb(m: &RunMetrics) -> pb::CandidateMetrics {
    pb::CandidateMetrics {
        events: m.events,
        iterations: m.iterations,
        mean_abs_error_um: m.mean_abs_error_um,
        plateau_end_error_um: m.plateau_end_error_um,
        sum_abs_u: m.sum_abs_u,
    }
}

pub fn metrics_from_pb(cost: f64, m: &pb::CandidateMetrics) -> RunMetrics {
    RunMetrics {
        cost,
        events: m.events,
        iterations: m.iterations,
        mean_abs_error_um: m.mean_abs_error_um,
        plateau_end_error_um: m.plateau_end_error_um,
        sum_abs_u: m.sum_abs_u,
    }
}

/// A confirmation re-run on the wire: `None` (failed or aborted) as
/// `finished = false`.
pub fn rerun_to_pb(r: Option<&twintune_control::Rerun>) -> pb::ConfirmRun {
    match r {
        Some(r) => pb::ConfirmRun {
            finished: true,
            cost: r.cost,
            events: r.events,
            iterations: r.iterations,
            plateau_end_error_um: r.plateau_end_error_um,
        },
        None => pb::ConfirmRun::default(),
    }
}

/// The re-run a [`pb::ConfirmRun`] stands for, when it finished.
pub fn rerun_from_pb(r: &pb::ConfirmRun) -> Option<twintune_control::Rerun> {
    r.finished.then_some(twintune_control::Rerun {
        cost: r.cost,
        events: r.events,
        iterations: r.iterations,
        plateau_end_error_um: r.plateau_end_error_um,
    })
}

pub fn learning_point_to_pb(l: &twintune_campaign::LearningPoint) -> pb::LearningPoint {
    pb::LearningPoint {
        samples: l.samples,
        free_run_error_pct: l.free_run_error_pct,
        free_run_error_se_pct: l.free_run_error_se_pct,
        gain_pct: l.gain_pct,
        gain_se_pct: l.gain_se_pct,
        kept_earlier: l.kept_earlier,
    }
}

pub fn learning_point_from_pb(l: &pb::LearningPoint) -> twintune_campaign::LearningPoint {
    twintune_campaign::LearningPoint {
        samples: l.samples,
        free_run_error_pct: l.free_run_error_pct,
        free_run_error_se_pct: l.free_run_error_se_pct,
        gain_pct: l.gain_pct,
        gain_se_pct: l.gain_se_pct,
        kept_earlier: l.kept_earlier,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn campaign_spec_round_trips_through_the_wire() {
        let s = CampaignSpec::example();
        let wire: pb::CampaignSpec = (&s).try_into().unwrap();
        let back: CampaignSpec = wire.try_into().unwrap();
        assert_eq!(back, s);
    }

    #[test]
    fn rig_plan_round_trips_through_the_wire() {
        let dir = tempfile::tempdir().unwrap();
        let text = "name = \"r\"\n[rig]\nid = \"rig-a\"\n[rig.collect]\nsamples = 500\n";
        let s = CampaignSpec::from_toml_str(text, "r.toml", dir.path()).unwrap();
        let wire = pb::CampaignSpec::try_from(&s).unwrap();
        assert_eq!(CampaignSpec::try_from(wire).unwrap(), s);
    }

    #[test]
    fn every_law_setting_round_trips_through_the_wire() {
        let defaults = LoopConfig::default();
        let others = LoopConfig {
            law: ControlLaw {
                deadband_integral: DeadbandIntegral::Clear,
                integral_restart: IntegralRestart::Zero,
                settle_band: SettleBand::Half,
                overshoot: Overshoot::None,
                kind: LawKind::Threshold,
                still_um: 0.25,
                ..ControlLaw::default()
            },
            ..LoopConfig::default()
        };
        let measured = LoopConfig {
            law: ControlLaw {
                kind: LawKind::Thermal,
                drift: Some(ThermalDrift {
                    decay: 0.856,
                    um_per_v2: -3.84e-6,
                }),
                ..ControlLaw::default()
            },
            ..LoopConfig::default()
        };
        for c in [defaults, others, measured] {
            let wire = pb::LoopConfig::from(&c);
            assert_eq!(LoopConfig::try_from(wire).unwrap(), c);
        }
        // a sender that predates a setting leaves it false: the default law
        let old = pb::LoopConfig::from(&defaults);
        assert!(!old.clear_integral_in_deadband);
        assert!(!old.restart_integral_from_zero);
        assert!(!old.settle_in_half_band);
        // one that predates laws sends no law and no resolution: the paper's
        let mut old = pb::LoopConfig::from(&defaults);
        old.law.clear();
        old.still_um = 0.0;
        assert_eq!(LoopConfig::try_from(old.clone()).unwrap(), defaults);
        // an unknown law is refused naming the field
        old.law = "pid".into();
        let err = LoopConfig::try_from(old).unwrap_err();
        assert_eq!(err.field, "loop.law");
        assert!(err.message.contains("pid"), "{}", err.message);
    }

    #[test]
    fn wire_spec_with_missing_bound_names_it() {
        let mut wire: pb::CampaignSpec = (&CampaignSpec::example()).try_into().unwrap();
        wire.bounds.retain(|b| b.name != "sigma_e");
        let e = CampaignSpec::try_from(wire.clone()).unwrap_err();
        assert_eq!(e.field, "bounds.sigma_e");
        wire.bounds.push(pb::Bound {
            name: "gain".into(),
            low: 0.0,
            high: 1.0,
        });
        let e = CampaignSpec::try_from(wire).unwrap_err();
        assert_eq!(e.field, "bounds.gain");
        assert!(e.message.contains("paper law has no parameter"), "{e}");
    }

    #[test]
    fn a_spec_of_another_law_round_trips_its_parameters() {
        let mut s = CampaignSpec::example();
        s.loop_config.law.kind = LawKind::Threshold;
        s.start = LawKind::Threshold.start().with("ki_e", 30.0).unwrap();
        s.bounds = twintune_campaign::ParamBounds::default_for(LawKind::Threshold);
        s.bounds["kp_c"] = [0.5, 4.0];
        let wire = pb::CampaignSpec::try_from(&s).unwrap();
        assert_eq!(wire.start, s.start.values());
        let back = CampaignSpec::try_from(wire).unwrap();
        assert_eq!(back, s);
        assert_eq!(back.start.law(), LawKind::Threshold);
    }

    #[test]
    fn wire_spec_with_short_start_or_no_reference_is_refused() {
        let mut wire: pb::CampaignSpec = (&CampaignSpec::example()).try_into().unwrap();
        wire.start.pop();
        assert_eq!(CampaignSpec::try_from(wire).unwrap_err().field, "start");
        let mut wire: pb::CampaignSpec = (&CampaignSpec::example()).try_into().unwrap();
        wire.reference = None;
        assert_eq!(CampaignSpec::try_from(wire).unwrap_err().field, "reference");
    }
}
