//! The reading's thermal drift, learned by the law from its own run.
//!
//! Every pulse heats the crystal (by about V^2), the fan cools it with one
//! time constant, and thermal expansion shifts the reading (PLANT.md), so a
//! set-and-forget crystal that does not move between pulses still reads as
//! if it did. A law that acts on that reading is woken by the cooling, takes
//! a pulse's heat for a move (the threshold memory's test), and stops a move
//! where the reading, not the crystal, is inside the band.
//!
//! Between two pulses the crystal holds one position, so each stretch of
//! readings between pulses is `c + q * theta_n` plus noise, `c` the
//! stretch's position and `theta_n = d * theta_{n-1} + V_n^2` the thermal
//! load of the pulses the law itself fired. `q` (um per V^2) is fitted by
//! least squares within the stretches (one intercept each) for every decay
//! `d` of a grid of time constants. Until the best fit beats no drift by a
//! wide margin (the likelihood gain of the surrogate's drift fit) the shift
//! is taken as none; then the law acts on the smallest shift among the
//! decays the readings allow (see `refit`). Nothing here is
//! tuned to a crystal: the grid spans time constants from one iteration to
//! sixty, and everything else comes from the readings.

/// Time constants of the grid, in control iterations: 1 to about 60 in
/// steps of 1.1 (the crystals here cool in 7-12 iterations).
const TAUS: usize = 44;
const TAU_RATIO: f64 = 1.1;

/// The log-likelihood gain (`n/2 ln(SSE0/SSE)`) a fitted drift must bring
/// over none before it is used: two fitted numbers, so a wide margin above
/// chance. The law's fit and the surrogate's (`twintune_surrogate::drift`)
/// both ask it.
pub const MIN_EVIDENCE: f64 = 10.0;

/// Readings without a move between them (here: readings less the
/// stretches' intercepts; the surrogate's fit: idle rows) below which no
/// drift is fitted, by the law and by the surrogate.
pub const MIN_IDLE_READINGS: usize = 10;

/// How far below the best fit's log-likelihood another decay may fit and
/// still be one the readings allow (a likelihood ratio of e^2).
const PLAUSIBLE: f64 = 2.0;

/// A drift measured before the run, on the same rig: `reading = position +
/// um_per_v2 * theta`, `theta_n = decay * theta_{n-1} + V_n^2` over the
/// pulses fired (the convention of the surrogate's drift fit, whose fit
/// of a campaign's collection is what a campaign hands the law).
///
/// A calibration of the rig, not a tuned parameter: the thermal law takes
/// it from its first reading instead of learning the drift from its own
/// run, where a run's first plateaus pass before the readings show the
/// drift (RESULTS.md, "A measured drift in the law").
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ThermalDrift {
    /// Of the thermal load, per control iteration, in [0, 1).
    pub decay: f64,
    /// The reading's shift per unit of load (um per V^2), finite.
    pub um_per_v2: f64,
}

impl ThermalDrift {
    /// Why this drift cannot be run: the field and what is wrong with it.
    pub fn invalid(&self) -> Option<(&'static str, String)> {
        if !(self.decay.is_finite() && (0.0..1.0).contains(&self.decay)) {
            return Some((
                "drift.decay",
                format!("must be in [0, 1), got {}", self.decay),
            ));
        }
        if !self.um_per_v2.is_finite() {
            return Some((
                "drift.um_per_v2",
                format!("must be finite, got {}", self.um_per_v2),
            ));
        }
        None
    }
}

/// One lane's drift under the thermal law: learned from the run, or the
/// rig's measured one.
// One per lane, stepped every iteration: kept inline (a box would be a
// pointer chase in the closed loop's inner step for 2 KB saved per lane).
#[allow(clippy::large_enum_variant)]
#[derive(Clone, Debug)]
pub enum LaneDrift {
    Learned(LearnedDrift),
    Known { drift: ThermalDrift, theta: f64 },
}

impl LaneDrift {
    /// A fresh lane: the measured drift where there is one.
    pub fn new(measured: Option<ThermalDrift>) -> Self {
        match measured {
            Some(drift) => LaneDrift::Known { drift, theta: 0.0 },
            None => LaneDrift::Learned(LearnedDrift::default()),
        }
    }

    /// See [`LearnedDrift::observe`].
    #[inline]
    pub fn observe(&mut self, y: f64) -> f64 {
        match self {
            LaneDrift::Learned(l) => l.observe(y),
            LaneDrift::Known { drift, theta } => drift.um_per_v2 * *theta,
        }
    }

    /// See [`LearnedDrift::fired`].
    #[inline]
    pub fn fired(&mut self, volts: Option<f64>) {
        match self {
            LaneDrift::Learned(l) => l.fired(volts),
            LaneDrift::Known { drift, theta } => {
                let heat = volts.map_or(0.0, |v| v * v);
                *theta = drift.decay * *theta + heat;
            }
        }
    }

    /// The drift in use: (decay per iteration, um per V^2).
    pub fn estimate(&self) -> Option<(f64, f64)> {
        match self {
            LaneDrift::Learned(l) => l.estimate(),
            LaneDrift::Known { drift, .. } => Some((drift.decay, drift.um_per_v2)),
        }
    }
}

/// One lane's drift: the loads under every decay of the grid, and the
/// within-stretch sums of the fit.
#[derive(Clone, Debug)]
pub struct LearnedDrift {
    theta: [f64; TAUS],
    /// The current stretch: count, mean load per decay, mean reading.
    m: f64,
    mean_x: [f64; TAUS],
    mean_y: f64,
    /// Co-moments of the current stretch.
    cxx: [f64; TAUS],
    cxy: [f64; TAUS],
    cyy: f64,
    /// Co-moments of the closed stretches.
    txx: [f64; TAUS],
    txy: [f64; TAUS],
    tyy: f64,
    /// Degrees of freedom of all stretches (readings less one intercept
    /// per stretch).
    dof: f64,
    /// The fit in use: (decay index, um per V^2), none until the evidence.
    fit: Option<(usize, f64)>,
}

/// The decay per iteration of each time constant of the grid.
static DECAYS: std::sync::LazyLock<[f64; TAUS]> = std::sync::LazyLock::new(|| {
    let mut d = [0.0; TAUS];
    let mut tau = 1.0f64;
    for x in &mut d {
        *x = (-1.0 / tau).exp();
        tau *= TAU_RATIO;
    }
    d
});

impl Default for LearnedDrift {
    fn default() -> Self {
        LearnedDrift {
            theta: [0.0; TAUS],
            m: 0.0,
            mean_x: [0.0; TAUS],
            mean_y: 0.0,
            cxx: [0.0; TAUS],
            cxy: [0.0; TAUS],
            cyy: 0.0,
            txx: [0.0; TAUS],
            txy: [0.0; TAUS],
            tyy: 0.0,
            dof: 0.0,
            fit: None,
        }
    }
}

impl LearnedDrift {
    /// Takes the reading `y` of this iteration (before this iteration's
    /// pulse) into the fit and returns the shift it holds (um): the reading
    /// less this is the crystal's position as the fit sees it.
    pub fn observe(&mut self, y: f64) -> f64 {
        if !y.is_finite() {
            return self.shift();
        }
        self.m += 1.0;
        let dy = y - self.mean_y;
        self.mean_y += dy / self.m;
        self.cyy += dy * (y - self.mean_y);
        for k in 0..TAUS {
            let x = self.theta[k];
            let dx = x - self.mean_x[k];
            self.mean_x[k] += dx / self.m;
            self.cxx[k] += dx * (x - self.mean_x[k]);
            self.cxy[k] += dx * (y - self.mean_y);
        }
        self.refit();
        self.shift()
    }

    /// After this iteration: the pulse it fired (none: `None`). A pulse
    /// moves the crystal, so it closes the stretch.
    pub fn fired(&mut self, volts: Option<f64>) {
        let d = &*DECAYS;
        let heat = volts.map_or(0.0, |v| v * v);
        for k in 0..TAUS {
            self.theta[k] = d[k] * self.theta[k] + heat;
        }
        if volts.is_some() && self.m > 0.0 {
            for k in 0..TAUS {
                self.txx[k] += self.cxx[k];
                self.txy[k] += self.cxy[k];
            }
            self.tyy += self.cyy;
            self.dof += self.m - 1.0;
            self.m = 0.0;
            self.mean_x = [0.0; TAUS];
            self.mean_y = 0.0;
            self.cxx = [0.0; TAUS];
            self.cxy = [0.0; TAUS];
            self.cyy = 0.0;
        }
    }

    /// The shift of the reading at the current load (um).
    pub fn shift(&self) -> f64 {
        self.fit.map_or(0.0, |(k, q)| q * self.theta[k])
    }

    /// The fit in use: (decay per iteration, um per V^2).
    pub fn estimate(&self) -> Option<(f64, f64)> {
        self.fit.map(|(k, q)| (DECAYS[k], q))
    }

    /// The fit the law acts on: of the decays the readings do not argue
    /// against (within [`PLAUSIBLE`] of the best fit's likelihood), the one
    /// whose shift, its gain less two standard errors, is the smallest; none
    /// where they disagree on its sign. Early in a run few stretches tell a
    /// short time constant from a long one, and a long one's load (and so
    /// its shift) is the larger: acting on the best fit alone was seen to
    /// drive the crystal microns off on a wrong guess.
    fn refit(&mut self) {
        self.fit = None;
        let syy = self.tyy + self.cyy;
        let dof = self.dof + (self.m - 1.0).max(0.0);
        if dof < MIN_IDLE_READINGS as f64 || syy <= 0.0 {
            return;
        }
        let mut fits = [(f64::INFINITY, 0.0, 0.0); TAUS];
        let mut best = f64::INFINITY;
        for (k, f) in fits.iter_mut().enumerate() {
            let sxx = self.txx[k] + self.cxx[k];
            if sxx <= 0.0 {
                continue;
            }
            let sxy = self.txy[k] + self.cxy[k];
            let sse = (syy - sxy * sxy / sxx).max(1e-300);
            *f = (sse, sxy / sxx, sxx);
            best = best.min(sse);
        }
        if 0.5 * dof * (syy / best).ln() <= MIN_EVIDENCE {
            return;
        }
        // the residual variance of the best fit, two numbers fitted
        let sigma2 = best / (dof - 1.0).max(1.0);
        // within PLAUSIBLE of the best log-likelihood: 0.5 dof ln(sse / best)
        let plausible = best * (2.0 * PLAUSIBLE / dof).exp();
        let mut chosen: Option<(usize, f64, f64)> = None;
        let (mut lo, mut hi) = (0.0f64, 0.0f64);
        for (k, &(sse, q, sxx)) in fits.iter().enumerate() {
            if !sse.is_finite() || sse > plausible {
                continue;
            }
            let q = q.signum() * (q.abs() - 2.0 * (sigma2 / sxx).sqrt()).max(0.0);
            let shift = q * self.theta[k];
            lo = lo.min(shift);
            hi = hi.max(shift);
            if chosen.is_none_or(|(_, _, s)| shift.abs() < s.abs()) {
                chosen = Some((k, q, shift));
            }
        }
        if lo < 0.0 && hi > 0.0 {
            return;
        }
        self.fit = chosen.filter(|&(_, q, _)| q != 0.0).map(|(k, q, _)| (k, q));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A crystal that never moves, read with a known drift and noise.
    #[test]
    fn learns_a_drift_of_known_decay_and_gain() {
        let (d, q) = ((-1.0f64 / 7.0).exp(), -4e-6);
        let mut theta = 0.0;
        let mut learned = LearnedDrift::default();
        let mut state = 12345u64;
        let mut noise = || {
            // a small LCG, uniform in +-0.1
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((state >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * 0.2
        };
        let mut position = 50.0;
        for n in 0..600 {
            let y = position + q * theta + noise();
            learned.observe(y);
            let pulse = (n % 20 == 0).then_some(250.0);
            if pulse.is_some() {
                position += 1.0;
            }
            theta = d * theta + pulse.map_or(0.0, |v| v * v);
            learned.fired(pulse);
        }
        let (dd, qq) = learned.estimate().expect("a drift this clear is found");
        let tau = -1.0 / dd.ln();
        assert!((5.0..10.0).contains(&tau), "time constant {tau}");
        assert!((qq / q - 1.0).abs() < 0.25, "gain {qq} against {q}");
    }

    #[test]
    fn nothing_is_taken_out_before_the_readings_show_it() {
        // a clear drift, but fewer readings than the fit asks
        let (d, q) = ((-1.0f64 / 7.0).exp(), -4e-6);
        let mut learned = LearnedDrift::default();
        learned.observe(50.0);
        learned.fired(Some(300.0));
        let mut theta = 300.0 * 300.0;
        for n in 0..9 {
            let wobble = if n % 2 == 0 { 0.02 } else { -0.02 };
            assert_eq!(
                learned.observe(51.0 + q * theta + wobble),
                0.0,
                "reading {n}"
            );
            learned.fired(None);
            theta *= d;
        }
        assert!(learned.estimate().is_none());
        // a few more readings of the same stretch and it is taken out
        let mut shift = 0.0;
        for _ in 0..6 {
            shift = learned.observe(51.0 + q * theta);
            learned.fired(None);
            theta *= d;
        }
        assert!(shift < 0.0, "the heat lowers the reading: {shift}");
        assert!(
            (shift / (q * theta / d) - 1.0).abs() < 0.5,
            "{shift} against {}",
            q * theta / d
        );
    }

    #[test]
    fn no_drift_is_none() {
        let mut learned = LearnedDrift::default();
        let mut position = 50.0;
        for n in 0..600 {
            let wobble = if n % 2 == 0 { 0.05 } else { -0.05 };
            assert_eq!(learned.observe(position + wobble), 0.0, "iteration {n}");
            let pulse = (n % 20 == 0).then_some(250.0);
            if pulse.is_some() {
                position += 1.0;
            }
            learned.fired(pulse);
        }
        assert!(learned.estimate().is_none());
    }
}
