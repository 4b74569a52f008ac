//! The agent's own safety limits: before anything reaches the wire, a pulse
//! that breaks the tighter of the device's and the agent's limits is refused.
//!
//! Safety is layered: [`Safety`] refuses first; the device refuses again on
//! its side. A refused pulse sends nothing.

use std::time::{Duration, Instant};

use twintune_control::PlantError;

use crate::DeviceLimits;

/// The agent's configured limits for one rig.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SafetyLimits {
    /// Largest |volts| of one pulse.
    pub vmax_volts: f64,
    /// Shortest wall time between two pulses.
    pub min_interval: Duration,
    /// Most pulses in one trial (one data collection or closed-loop run).
    pub max_pulses_per_trial: u64,
}

/// Why a pulse was refused before the wire.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum Refusal {
    #[error("{volts} V is not a finite voltage")]
    NotFinite { volts: f64 },
    #[error("|{volts}| V is above the rig's vmax of {vmax_volts} V")]
    OverVmax { volts: f64, vmax_volts: f64 },
    #[error("{since:?} since the last pulse, the rig's minimum interval is {min_interval:?}")]
    TooSoon {
        since: Duration,
        min_interval: Duration,
    },
    #[error("the trial has used its {max} pulses")]
    PulseBudget { max: u64 },
    #[error("the rig is e-stopped")]
    Estopped,
}

#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum SafetyError {
    #[error("agent limit {field} must be finite and >= 0, got {value}")]
    BadLimit { field: &'static str, value: f64 },
}

/// The limits the agent enforces, whatever the coordinator asks: the tighter of
/// the device's and its own configuration's, a pulse budget per trial and a
/// local e-stop.
#[derive(Clone, Debug)]
pub struct Safety {
    limits: SafetyLimits,
    last_fire: Option<Instant>,
    pulses_this_trial: u64,
    estopped: bool,
}

impl Safety {
    pub fn new(agent: SafetyLimits, device: DeviceLimits) -> Result<Safety, SafetyError> {
        // f64::min ignores a NaN, which would silently drop the agent's limit.
        if !agent.vmax_volts.is_finite() || agent.vmax_volts < 0.0 {
            return Err(SafetyError::BadLimit {
                field: "vmax_volts",
                value: agent.vmax_volts,
            });
        }
        let limits = SafetyLimits {
            vmax_volts: agent.vmax_volts.min(device.vmax_volts),
            min_interval: agent.min_interval.max(device.min_interval),
            max_pulses_per_trial: agent.max_pulses_per_trial,
        };
        Ok(Safety {
            limits,
            last_fire: None,
            pulses_this_trial: 0,
            estopped: false,
        })
    }

    /// The limits in force.
    pub fn limits(&self) -> SafetyLimits {
        self.limits
    }

    pub fn pulses_this_trial(&self) -> u64 {
        self.pulses_this_trial
    }

    pub fn last_fire(&self) -> Option<Instant> {
        self.last_fire
    }

    /// Starts a new pulse budget.
    pub fn start_trial(&mut self) {
        self.pulses_this_trial = 0;
    }

    pub fn set_estopped(&mut self, estopped: bool) {
        self.estopped = estopped;
    }

    pub fn is_estopped(&self) -> bool {
        self.estopped
    }

    /// Whether a pulse of `volts` may be sent at `now`.
    pub fn check(&self, volts: f64, now: Instant) -> Result<(), Refusal> {
        if self.estopped {
            return Err(Refusal::Estopped);
        }
        if !volts.is_finite() {
            return Err(Refusal::NotFinite { volts });
        }
        if volts.abs() > self.limits.vmax_volts {
            return Err(Refusal::OverVmax {
                volts,
                vmax_volts: self.limits.vmax_volts,
            });
        }
        if self.pulses_this_trial >= self.limits.max_pulses_per_trial {
            return Err(Refusal::PulseBudget {
                max: self.limits.max_pulses_per_trial,
            });
        }
        if let Some(last) = self.last_fire {
            let since = now.saturating_duration_since(last);
            if since < self.limits.min_interval {
                return Err(Refusal::TooSoon {
                    since,
                    min_interval: self.limits.min_interval,
                });
            }
        }
        Ok(())
    }

    /// Counts a pulse sent at `now`. Called before the reply arrives: a pulse
    /// whose reply was lost may still have fired.
    pub fn record_fire(&mut self, now: Instant) {
        self.last_fire = Some(now);
        self.pulses_this_trial += 1;
    }
}

pub(crate) fn refused(volts: f64, reason: impl ToString) -> PlantError {
    PlantError::Refused {
        volts,
        reason: reason.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn safety_takes_the_tighter_limits() {
        let agent = SafetyLimits {
            vmax_volts: 500.0,
            min_interval: Duration::from_millis(200),
            max_pulses_per_trial: 5,
        };
        let device = DeviceLimits {
            vmax_volts: 300.0,
            min_interval: Duration::from_millis(800),
        };
        let s = Safety::new(agent, device).unwrap();
        assert_eq!(
            s.limits(),
            SafetyLimits {
                vmax_volts: 300.0,
                min_interval: Duration::from_millis(800),
                max_pulses_per_trial: 5
            }
        );
        let nan = SafetyLimits {
            vmax_volts: f64::NAN,
            ..agent
        };
        assert!(matches!(
            Safety::new(nan, device),
            Err(SafetyError::BadLimit {
                field: "vmax_volts",
                ..
            })
        ));
    }

    /// 400 V agent limits on a 400 V device with no interval of its own.
    fn safety(min_interval: Duration, max_pulses_per_trial: u64) -> Safety {
        let agent = SafetyLimits {
            vmax_volts: 400.0,
            min_interval,
            max_pulses_per_trial,
        };
        let device = DeviceLimits {
            vmax_volts: 400.0,
            min_interval: Duration::ZERO,
        };
        Safety::new(agent, device).unwrap()
    }

    #[test]
    fn safety_enforces_min_interval_on_the_wall_clock() {
        let mut s = safety(Duration::from_millis(500), 9);
        let t0 = Instant::now();
        assert_eq!(s.check(100.0, t0), Ok(()));
        s.record_fire(t0);
        let soon = t0 + Duration::from_millis(499);
        assert!(matches!(s.check(100.0, soon), Err(Refusal::TooSoon { .. })));
        assert_eq!(s.check(100.0, t0 + Duration::from_millis(500)), Ok(()));
    }

    #[test]
    fn safety_enforces_the_pulse_budget_per_trial_and_the_estop() {
        let mut s = safety(Duration::ZERO, 2);
        let now = Instant::now();
        s.record_fire(now);
        s.record_fire(now);
        assert_eq!(s.check(1.0, now), Err(Refusal::PulseBudget { max: 2 }));
        s.start_trial();
        assert_eq!(s.check(1.0, now), Ok(()));
        s.set_estopped(true);
        assert_eq!(s.check(1.0, now), Err(Refusal::Estopped));
    }
}
