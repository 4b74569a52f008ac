//! The event-based asymmetric PI controller (paper eq. 1 and 2), vectorised
//! over a batch of candidates (struct of arrays, one lane per candidate).
//!
//! # The discrete form implemented
//!
//! At control iteration n, with reference r_n and measured position y_n:
//!
//! 0. **Reference step**: when r_n differs from r_{n-1} by at least e_min,
//!    a new move starts and the integral restarts at zero (under the
//!    default `integral_restart = "bisect"`, see 3).
//!
//! 1. e_n = r_n - y_n.
//! 2. **Set-and-forget deadband**: if |e_n| < e_min (0.5 um) nothing is fired
//!    and the last applied action is cleared (u_k = 0): the crystal holds its
//!    position without energy. The integral is frozen, neither grown nor
//!    cleared, so the pulse that last moved the crystal is remembered.
//!
//!    With `settle_band = "half"` (an option; the default `none` is the
//!    paper's reading) the deadband has hysteresis: a controller woken by
//!    |e_n| >= e_min keeps acting until |e_n| < e_min / 2, and only then
//!    holds. Stopping at the first reading inside the band leaves the crystal
//!    near its edge, where sensor noise and the thermal drift take the
//!    reading out again; half the band leaves the same margin on both sides
//!    of the settled error. It is not the default because the measurements
//!    disagree (RESULTS.md, "Settle band"): more runs pass when the crystal is
//!    the one tuned on, but under plant mismatch (a fresh crystal running
//!    parameters refined on an aged one) settling into the narrower band
//!    costs events (a median of 216 per run against 149).
//! 3. **Integral**: the paper writes the integral term as `Ki * e_{n-1}`. We
//!    read `e_{n-1}` as the integrated error *up to the previous iteration*,
//!    S_{n-1} = dt * sum e_j over the iterations outside the deadband since
//!    the integral last restarted, with dt = `integral_dt_s`. It restarts
//!    when the error's sign is opposite to the integral's: a pulsed
//!    set-and-forget actuator holds whatever it reached, so the integral only
//!    has to grow the pulse until it moves the crystal in the wanted
//!    direction, and one wound up in the other direction would only fire
//!    pulses the wrong way.
//!
//!    Where it restarts (`integral_restart`). Under `bisect`, the default,
//!    the integral each direction had when the controller last left that
//!    direction is remembered; on a reversal the integral resumes at half of
//!    the new direction's memory, and on a reference step (0) it restarts at
//!    zero, the memory kept. The remembered integral fired the pulse that
//!    carried the crystal past the reference, and zero fires one that moves
//!    nothing (the switching thresholds are tens to hundreds of volts above
//!    Kp e), so the threshold lies between the two and the midpoint is the
//!    bisection step. A full resume repeats the overshoot and the loop
//!    cycles; from zero (`zero`, the older law: zero on a reversal, nothing
//!    on a reference step), every reversal ramps up through pulses that do
//!    nothing, an event each. The integral is about holding the previous
//!    set point, so a step starts from the proportional term alone; carried
//!    into a large step it adds to a pulse that is already large, and with
//!    the resumed memory it was seen to drive a limit cycle between the ends
//!    of the stroke. Measured on seven simulated crystals (RESULTS.md,
//!    "Reversals and reference steps"): about half the events, a J lower
//!    than under either older law and more plateaus ending in the band.
//!
//!    Why frozen and not cleared in the deadband (`deadband_integral`,
//!    `clear` restores the older behaviour): pulses below the crystal's
//!    switching thresholds move nothing. When thermal drift or noise takes the
//!    error out of the deadband again in the same direction, a cleared
//!    integral would have to ramp up from zero through pulses that do nothing
//!    (an event each) and the error would sit just outside the deadband for
//!    tens of iterations. Measured on the simulated crystal (tuned on the
//!    true crystal, then 12 fresh noise seeds, five crystal files): 100 of
//!    180 runs ended every plateau within 0.5 um with at most 25 % events
//!    when frozen, 8 of 180 when cleared, both under `integral_restart =
//!    "zero"`; transients got worse, which the bisect restart undid (see
//!    RESULTS.md, "Plateau ends").
//! 4. **Asymmetric PI** (eq. 2): u_C = Kp_C e_n + Ki_C S_{n-1} and
//!    u_E = Kp_E e_n + Ki_E S_{n-1}. Eq. 2 picks the gains by the sign of
//!    u_n itself; we take the self-consistent branch: u_n = u_C if u_C > 0,
//!    else u_n = u_E if u_E <= 0, else (neither branch consistent) u_n = 0.
//!    u_n is clamped to [-vmax, vmax]; the integral is not grown while the
//!    action is saturated in the direction of the error (anti-windup).
//! 5. **Event law** (eq. 1), m = C if u_n > 0 else E: an event fires, applying
//!    u_{k+1} = u_n, when |u_k - u_n| > sigma_m |u_n| + eps_m and u_n != 0;
//!    otherwise no pulse is fired and u_k is kept.
//! 6. S_n = S_{n-1} + dt * e_n (unless saturated, see 4).
//! 7. **Overshoot bracket** (`overshoot = "bisect"`, the default; `none`
//!    restores the older law): within one move (between reference steps)
//!    each direction keeps a bracket [lo, hi] of pulse magnitudes: hi the
//!    smallest pulse whose overshoot left a larger error than the one it
//!    was fired at (the next reading on the other side, outside the
//!    deadband: a swing that grows, so the loop diverges), lo the largest
//!    that fell short of the reference. A small overshoot moves neither:
//!    the integral's bisection (3) settles it. Once a direction has
//!    overshot so, its pulses are capped at (lo + hi) / 2, a bisection in
//!    volts; when the bracket is narrower than the event law can resolve
//!    (half of it within sigma |u| + eps) it is forgotten and the PI action
//!    applies again, so a capped lane can never stall outside the deadband.
//!
//!    Why: a large proportional gain turns a big overshoot into a full
//!    pulse the other way, which on a crystal whose full pulse crosses the
//!    stroke overshoots again: a limit cycle between the ends of the stroke
//!    at +-vmax for the rest of the plateau (seen on random-plateau checks
//!    of tuned controllers, plateau ends 37-88 um off; RESULTS.md, "What
//!    the law can do with a perfect model, and the overshoot bracket").
//!    The integral's bisection (3) cannot stop it: the proportional term
//!    alone saturates.

//! 8. **Threshold memory** (`law = "threshold"`; `law = "paper"` leaves
//!    it out): a pulse's effect on a set-and-forget crystal depends on
//!    whether it exceeds the thresholds of the crystal's current state, not
//!    on how often it is repeated (PLANT.md). Each lane and direction keeps,
//!    judged by the reading after each fired pulse (moved at least
//!    `still_um` that way or not):
//!    - a floor: the largest pulse that moved nothing since the crystal
//!      last moved the other way. Moving one way cannot make a smaller
//!      pulse of that way move the crystal (it only fills what that pulse
//!      could move), so the floor survives reference steps, the deadband
//!      and thermal drift; a move the other way frees domains for it and
//!      forgets it;
//!    - a mover: the smallest pulse seen to move the crystal that way.
//!      Moves the other way only make it move more; it is dropped when it
//!      (or a larger pulse) is seen to move nothing (that way is full).
//!
//!    The direction's threshold lies in (floor, mover]. A pulse below the
//!    middle of that bracket (or, without a mover, not told apart from the
//!    floor by the event law: u - floor <= sigma u + eps) is never fired:
//!    it is raised to that middle, or just past the floor by the integral's
//!    own step (Ki dt |e|), within the overshoot bracket's cap (7) and
//!    vmax; and the integral is lifted to the raised pulse, so the PI grows
//!    on from where the crystal can move instead of ramping up again
//!    through pulses that do nothing (an event each). The bracket is a
//!    bisection in volts of the threshold; nothing here is tuned, the
//!    eight parameters are the paper's.
//!
//!    Measured with a perfect model (RESULTS.md, "A law that remembers
//!    what moved nothing"): on seven crystals, tuned on each crystal
//!    itself, more re-runs pass on the pulse train and on random plateaus,
//!    with fewer events and a lower J, than under the paper's law.
//!
//! 9. **The reading's thermal drift** (`law = "thermal"`: the threshold law
//!    of 8 acting on the crystal's position instead of its reading). Every
//!    pulse heats the crystal and the fan cools it, so the reading moves
//!    between pulses while the crystal holds still (PLANT.md). On the
//!    reading, the cooling after a move wakes the controller, a pulse's heat
//!    passes for a move in the threshold memory's test, and a move stops
//!    where the warm reading, not the crystal, is inside the band. The law
//!    learns the drift from its own run ([`crate::thermal`]): the readings
//!    between two pulses are one position plus `q * theta`, `theta` the
//!    thermal load of the pulses it fired, fitted over a grid of time
//!    constants; it takes the reading less that shift as the position, and
//!    nothing until the readings show a drift beyond their noise. Given the
//!    rig's measured drift (`drift`: a campaign hands it the one its model
//!    fitted on the collection's rests), it takes that from the first
//!    reading instead, so a run's first plateaus, which pass before its
//!    own readings show the drift, act on the position too.
//!
//!    Measured with a perfect model (RESULTS.md, "The reading's drift in
//!    the law"): on seven crystals, more re-runs pass with fewer events and
//!    a lower J than under the threshold law, and the tunings of crystal-b
//!    and c5, the crystals that heat the most per pulse and cool the
//!    slowest, meet their constraints (violation at most 0.01, against
//!    0.10-0.27).

use crate::params::{ControllerParams, PiEvent};
use crate::thermal::{LaneDrift, ThermalDrift};

/// Settings of the control law that are not tuned (the tuned ones are a
/// [`ControllerParams`] of the parameters the law declares).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ControlLaw {
    /// Set-and-forget deadband on |r - y| (um); the paper's 0.5 um.
    pub e_min_um: f64,
    /// Largest |pulse| the controller commands (V); the paper's +-400 V.
    pub vmax_volts: f64,
    /// Integration step of the integral term (s).
    pub integral_dt_s: f64,
    /// What the integral does while the error is inside the deadband.
    pub deadband_integral: DeadbandIntegral,
    /// Where the integral restarts on a reversal and on a reference step.
    pub integral_restart: IntegralRestart,
    /// Where a woken controller stops acting.
    pub settle_band: SettleBand,
    /// Whether pulses are bisected between an overshoot and an undershoot.
    pub overshoot: Overshoot,
    /// Which law: the paper's event PI, or with the threshold memory
    /// (step 8). TOML and JSON: `law`.
    #[serde(rename = "law")]
    pub kind: LawKind,
    /// A fired pulse after which the reading moved less than this (um) in
    /// its direction moved nothing (the threshold memory's test; unused by
    /// the paper's law). The dead-zone resolution of `model check`.
    pub still_um: f64,
    /// The rig's measured drift, which the thermal law takes instead of
    /// learning it (step 9; unused by the other laws). TOML and JSON:
    /// `drift = { decay, um_per_v2 }`, absent for none.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub drift: Option<ThermalDrift>,
}

/// The event law a controller runs (see the module documentation, step 8).
/// Read and written through [`LawKind::name`] and its [`FromStr`](std::str::FromStr), so
/// TOML, JSON and the wire spell a law one way, and an unknown name is
/// refused with the error that names the law and the choices.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(try_from = "String", into = "&'static str")]
pub enum LawKind {
    /// The paper's event-based asymmetric PI (eq. 1 and 2), with this
    /// project's refinements of steps 0-7 (the default).
    #[default]
    Paper,
    /// The paper's law with a per-direction threshold memory: never fires
    /// a pulse the crystal's history already showed cannot move it.
    Threshold,
    /// The threshold law on the reading less its thermal drift, which the
    /// law learns from its own run (step 9).
    Thermal,
}

impl LawKind {
    /// Every law, in the order documentation lists them.
    pub const ALL: [LawKind; 3] = [LawKind::Paper, LawKind::Threshold, LawKind::Thermal];

    /// The name in TOML, JSON, on the wire and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            LawKind::Paper => "paper",
            LawKind::Threshold => "threshold",
            LawKind::Thermal => "thermal",
        }
    }
}

impl std::fmt::Display for LawKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// A law name that is not one of [`LawKind::ALL`].
#[derive(Debug, thiserror::Error, PartialEq)]
#[error("unknown law {0:?} (expected one of: paper, threshold, thermal)")]
pub struct UnknownLaw(pub String);

impl From<LawKind> for &'static str {
    fn from(k: LawKind) -> Self {
        k.name()
    }
}

impl TryFrom<String> for LawKind {
    type Error = UnknownLaw;

    fn try_from(s: String) -> Result<Self, Self::Error> {
        s.parse()
    }
}

impl std::str::FromStr for LawKind {
    type Err = UnknownLaw;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        LawKind::ALL
            .into_iter()
            .find(|k| k.name() == s)
            .ok_or_else(|| UnknownLaw(s.to_string()))
    }
}

/// What the controller does with the pulses of a direction that overshot
/// (see the module documentation, step 7).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Overshoot {
    /// Capped at the middle of the bracket [largest pulse short of the
    /// reference, smallest one past it] until the next reference step (the
    /// default).
    #[default]
    Bisect,
    /// Nothing: the PI action alone (this project's law until 2026-12-17;
    /// kept to reproduce earlier results).
    None,
}

/// Where a controller that the error woke stops acting (see the module
/// documentation, step 2).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SettleBand {
    /// As soon as the error is inside the deadband (the paper's reading, the
    /// default).
    #[default]
    None,
    /// Inside half the deadband.
    Half,
}

impl SettleBand {
    /// The fraction of e_min below which a woken controller holds.
    fn fraction(self) -> f64 {
        match self {
            SettleBand::Half => 0.5,
            SettleBand::None => 1.0,
        }
    }
}

/// The integral term's behaviour inside the set-and-forget deadband (see the
/// module documentation, step 2).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DeadbandIntegral {
    /// Kept as it was, so a correction in the same direction resumes from the
    /// pulse that last moved the crystal (the default).
    #[default]
    Freeze,
    /// Restarted from zero on entering the deadband (this project's reading
    /// before 2026-12-13; kept to reproduce earlier results).
    Clear,
}

/// Where the integral restarts when the error's sign turns against it and
/// when the reference steps (see the module documentation, steps 0 and 3).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum IntegralRestart {
    /// On a reversal at half the integral the new direction had when it was
    /// last left (between the pulse that moved nothing and the one that
    /// overshot); on a reference step at zero (the default).
    #[default]
    Bisect,
    /// At zero on a reversal, kept on a reference step (this project's law
    /// until 2026-12-13; kept to reproduce earlier results).
    Zero,
}

impl Default for ControlLaw {
    fn default() -> Self {
        ControlLaw {
            e_min_um: 0.5,
            vmax_volts: 400.0,
            // The scale in which the paper's gains (Ki ~ 1e1..1e2) grow the pulse
            // by volts per iteration per micrometre of error.
            integral_dt_s: 0.01,
            deadband_integral: DeadbandIntegral::Freeze,
            integral_restart: IntegralRestart::Bisect,
            settle_band: SettleBand::None,
            overshoot: Overshoot::Bisect,
            kind: LawKind::Paper,
            still_um: crate::check::DEAD_ZONE_RESOLUTION_UM,
            drift: None,
        }
    }
}

/// Per-candidate controller state, struct of arrays so the per-iteration
/// update is a straight loop over lanes.
#[derive(Clone, Debug)]
pub struct BatchController {
    params: Vec<PiEvent>,
    law: ControlLaw,
    integral: Vec<f64>,
    last_applied: Vec<f64>,
    /// The integral each lane had when it last left contraction ([0], >= 0)
    /// and expansion ([1], <= 0).
    left_at: Vec<[f64; 2]>,
    /// The reference of the previous update, to see steps.
    last_reference: Option<f64>,
    /// Lanes woken by the error and not yet settled.
    active: Vec<bool>,
    /// Per lane and direction ([0] contraction, [1] expansion) the bracket
    /// [lo, hi] of pulse magnitudes of the current move (step 7).
    bracket: Vec<[[f64; 2]; 2]>,
    /// The pulse each lane fired on the previous update, to judge by the
    /// reading it produced: (direction, |volts|, |error| it was fired at).
    fired: Vec<Option<(usize, f64, f64)>>,
    /// Per lane and direction the largest |pulse| that moved nothing since
    /// the crystal last moved the other way (step 8; 0: none known).
    floor: Vec<[f64; 2]>,
    /// Per lane the position (r - e) of the previous update.
    last_position: Vec<f64>,
    /// Per lane and direction the smallest |pulse| seen to move the crystal
    /// that way and not since seen to move nothing (step 8).
    mover: Vec<[Option<f64>; 2]>,
    /// Per lane the reading's drift, measured or learned (step 9; empty
    /// under the other laws).
    drift: Vec<LaneDrift>,
}

/// A bracket that knows nothing: no pulse capped.
const OPEN: [f64; 2] = [0.0, f64::INFINITY];

/// Index into `left_at` of the direction a signed value points to.
fn direction(x: f64) -> usize {
    if x > 0.0 { 0 } else { 1 }
}

impl BatchController {
    pub fn new(params: &[ControllerParams], law: ControlLaw) -> Self {
        let b = params.len();
        BatchController {
            params: params.iter().map(PiEvent::of).collect(),
            law,
            integral: vec![0.0; b],
            last_applied: vec![0.0; b],
            left_at: vec![[0.0; 2]; b],
            last_reference: None,
            active: vec![false; b],
            bracket: vec![[OPEN; 2]; b],
            fired: vec![None; b],
            floor: vec![[0.0; 2]; b],
            last_position: vec![f64::NAN; b],
            mover: vec![[None; 2]; b],
            drift: if law.kind == LawKind::Thermal {
                vec![LaneDrift::new(law.drift); b]
            } else {
                Vec::new()
            },
        }
    }

    pub fn batch_size(&self) -> usize {
        self.params.len()
    }

    /// Lane `b`'s drift (step 9): (decay per iteration, um per V^2), the
    /// measured one or the learned one; none before the evidence or under
    /// another law.
    pub fn lane_drift(&self, b: usize) -> Option<(f64, f64)> {
        self.drift.get(b).and_then(LaneDrift::estimate)
    }

    /// One iteration for every lane: `reference_um` = r, shared by all lanes,
    /// and `errors[b]` = r - y of lane b; writes the pulse to fire (or
    /// `None`) into `out`.
    pub fn update(&mut self, reference_um: f64, errors: &[f64], out: &mut [Option<f64>]) {
        let law = self.law;
        let step = self
            .last_reference
            .is_some_and(|r| (reference_um - r).abs() >= law.e_min_um);
        self.last_reference = Some(reference_um);
        if step && law.integral_restart == IntegralRestart::Bisect {
            // a new move: the memory of each direction is kept
            self.integral.fill(0.0);
        }
        if step {
            // what overshot the last level says nothing about this one
            self.bracket.fill([OPEN; 2]);
        }
        let settle_um = law.settle_band.fraction() * law.e_min_um;
        let threshold = matches!(law.kind, LawKind::Threshold | LawKind::Thermal);
        for b in 0..self.params.len() {
            let mut e = errors[b];
            if let Some(l) = self.drift.get_mut(b) {
                // the reading less its shift is the crystal's position
                e += l.observe(reference_um - errors[b]);
            }
            let p = &self.params[b];
            let position = reference_um - e;
            let fired = self.fired[b].take();
            if threshold
                && let Some((d, v, _)) = fired
                && position.is_finite()
                && self.last_position[b].is_finite()
            {
                // contraction (0) raises the reading, expansion lowers it
                let moved = position - self.last_position[b];
                let along = if d == 0 { moved } else { -moved };
                if along >= law.still_um {
                    // the other direction has domains to move again
                    self.floor[b][1 - d] = 0.0;
                    if self.mover[b][d].is_none_or(|mv| v <= mv) {
                        self.mover[b][d] = Some(v);
                    }
                } else {
                    self.floor[b][d] = self.floor[b][d].max(v);
                    if self.mover[b][d].is_some_and(|mv| v >= mv) {
                        // what moved it no longer does: that way is full
                        self.mover[b][d] = None;
                    }
                }
            }
            self.last_position[b] = position;
            if let Some((d, v, before)) = fired
                && law.overshoot == Overshoot::Bisect
                && !step
                && e.is_finite()
            {
                // the reading this pulse produced: past the reference by
                // more than the error it was fired against (a swing that
                // grows: the loop diverges), short of it, or neither (a
                // small overshoot, which the integral's bisection handles)
                let other_side = direction(e) != d && e.abs() >= law.e_min_um;
                let br = &mut self.bracket[b][d];
                if other_side && e.abs() >= before {
                    br[1] = br[1].min(v);
                } else if !other_side && v < br[1] {
                    br[0] = br[0].max(v);
                }
            }
            if e.abs() >= law.e_min_um {
                self.active[b] = true;
            } else if e.abs() < settle_um {
                self.active[b] = false;
            }
            if !self.active[b] || !e.is_finite() {
                // set and forget: nothing fired
                self.last_applied[b] = 0.0;
                if law.deadband_integral == DeadbandIntegral::Clear {
                    self.integral[b] = 0.0;
                }
                out[b] = None;
                continue;
            }
            if self.integral[b] != 0.0 && e.signum() != self.integral[b].signum() {
                let left = self.integral[b];
                self.left_at[b][direction(left)] = left;
                self.integral[b] = match law.integral_restart {
                    IntegralRestart::Bisect => 0.5 * self.left_at[b][direction(e)],
                    IntegralRestart::Zero => 0.0,
                };
            }
            let s = self.integral[b];
            let u_c = p.kp_c * e + p.ki_c * s;
            let u_e = p.kp_e * e + p.ki_e * s;
            let raw = if u_c > 0.0 {
                u_c
            } else if u_e <= 0.0 {
                u_e
            } else {
                0.0
            };
            let mut u = raw.clamp(-law.vmax_volts, law.vmax_volts);
            let saturated_along_error = raw.abs() >= law.vmax_volts && raw.signum() == e.signum();
            if !saturated_along_error {
                self.integral[b] = s + law.integral_dt_s * e;
            }
            let (sigma, eps) = if u > 0.0 {
                (p.sigma_c, p.eps_c)
            } else {
                (p.sigma_e, p.eps_e)
            };
            if law.overshoot == Overshoot::Bisect && u != 0.0 {
                let br = &mut self.bracket[b][direction(u)];
                if br[1].is_finite() {
                    let cap = 0.5 * (br[0] + br[1]);
                    if 0.5 * (br[1] - br[0]) <= sigma * cap + eps {
                        // narrower than the event law resolves: forget it
                        *br = OPEN;
                    } else if u.abs() > cap {
                        u = cap * u.signum();
                    }
                }
            }
            if threshold && u != 0.0 {
                let d = direction(u);
                let floor = self.floor[b][d];
                // the smallest pulse the event law tells apart from the
                // floor: u - floor > sigma u + eps (nudged past equality)
                let resolved = if sigma < 1.0 {
                    (floor + eps) / (1.0 - sigma) * (1.0 + 1e-9) + 1e-9
                } else {
                    f64::INFINITY
                };
                // the direction's threshold lies in (floor, mover]: below
                // their middle a pulse is a guess the history argues against
                let mover = self.mover[b][d].filter(|&mv| mv > floor);
                let target = match mover {
                    Some(mv) => resolved.max(0.5 * (floor + mv)),
                    None => resolved,
                };
                if (floor > 0.0 || mover.is_some()) && u.abs() < target {
                    // raised to the bracket's middle, or just past the
                    // floor by the integral's step or the event law's
                    // resolution, within the overshoot cap
                    let (kp, ki) = if d == 0 {
                        (p.kp_c, p.ki_c)
                    } else {
                        (p.kp_e, p.ki_e)
                    };
                    let past = target.max(floor + ki * law.integral_dt_s * e.abs());
                    let mut raised = past.min(law.vmax_volts);
                    let br = &mut self.bracket[b][d];
                    if law.overshoot == Overshoot::Bisect && br[1].is_finite() {
                        let cap = 0.5 * (br[0] + br[1]);
                        if cap > floor {
                            raised = raised.min(cap);
                        } else {
                            // a cap at or below what moved nothing is stale
                            *br = OPEN;
                        }
                    }
                    u = raised * u.signum();
                    if ki > 0.0 {
                        // the PI grows on from the raised pulse
                        let lifted = (u - kp * e) / ki + law.integral_dt_s * e;
                        if lifted.abs() > self.integral[b].abs() && lifted.signum() == e.signum() {
                            self.integral[b] = lifted;
                        }
                    }
                }
            }
            let uk = self.last_applied[b];
            if u != 0.0 && (uk - u).abs() > sigma * u.abs() + eps {
                self.last_applied[b] = u;
                self.fired[b] = Some((direction(u), u.abs(), e.abs()));
                out[b] = Some(u);
            } else {
                out[b] = None;
            }
        }
        for (l, u) in self.drift.iter_mut().zip(out.iter()) {
            l.fired(*u);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p(kp: f64, ki: f64, eps: f64, sigma: f64) -> ControllerParams {
        pi(PiEvent {
            kp_c: kp,
            ki_c: ki,
            kp_e: kp,
            ki_e: ki,
            eps_c: eps,
            eps_e: eps,
            sigma_c: sigma,
            sigma_e: sigma,
        })
    }

    fn pi(g: PiEvent) -> ControllerParams {
        g.params(LawKind::Paper).unwrap()
    }

    /// One update at a constant reference.
    fn one(ctrl: &mut BatchController, e: f64) -> Option<f64> {
        at(ctrl, 100.0, e)
    }

    fn at(ctrl: &mut BatchController, reference: f64, e: f64) -> Option<f64> {
        let mut out = [None];
        ctrl.update(reference, &[e], &mut out);
        out[0]
    }

    #[test]
    fn deadband_fires_nothing() {
        let mut c = BatchController::new(&[p(2.0, 100.0, 0.0, 0.0)], ControlLaw::default());
        assert_eq!(one(&mut c, 0.49), None);
        assert_eq!(one(&mut c, -0.49), None);
        assert!(one(&mut c, 0.6).is_some());
    }

    #[test]
    fn a_woken_controller_acts_until_half_the_deadband() {
        let half = ControlLaw {
            settle_band: SettleBand::Half,
            ..ControlLaw::default()
        };
        let mut c = BatchController::new(&[p(2.0, 0.0, 0.0, 0.0)], half);
        assert_eq!(one(&mut c, 0.4), None); // not woken: inside the band
        assert_eq!(one(&mut c, 0.6), Some(1.2)); // woken
        // still acting inside the band, until below 0.25
        assert_eq!(one(&mut c, 0.4), Some(0.8));
        assert_eq!(one(&mut c, 0.2), None);
        assert_eq!(one(&mut c, 0.4), None); // settled: holds inside the band
        // the default stops at the band's edge
        let mut c = BatchController::new(&[p(2.0, 0.0, 0.0, 0.0)], ControlLaw::default());
        assert_eq!(one(&mut c, 0.6), Some(1.2));
        assert_eq!(one(&mut c, 0.4), None);
    }

    #[test]
    fn first_action_is_proportional_then_integral_grows_it() {
        let law = ControlLaw::default();
        let mut c = BatchController::new(&[p(2.0, 100.0, 0.0, 0.0)], law);
        assert_eq!(one(&mut c, 10.0), Some(20.0));
        // S_1 = dt * 10 = 0.1, u = 2*10 + 100*0.1 = 30
        let u = one(&mut c, 10.0).unwrap();
        assert!((u - 30.0).abs() < 1e-9, "{u}");
    }

    #[test]
    fn asymmetric_gains_follow_the_sign_of_the_action() {
        let params = pi(PiEvent {
            kp_c: 1.0,
            ki_c: 0.0,
            kp_e: 3.0,
            ki_e: 0.0,
            eps_c: 0.0,
            eps_e: 0.0,
            sigma_c: 0.0,
            sigma_e: 0.0,
        });
        let mut c = BatchController::new(&[params], ControlLaw::default());
        assert_eq!(one(&mut c, 10.0), Some(10.0));
        assert_eq!(one(&mut c, -10.0), Some(-30.0));
    }

    #[test]
    fn event_law_suppresses_small_changes_per_mode() {
        // eps_c = 5: a change of 4 V in contraction is not an event
        let params = pi(PiEvent {
            kp_c: 1.0,
            ki_c: 0.0,
            kp_e: 1.0,
            ki_e: 0.0,
            eps_c: 5.0,
            eps_e: 0.0,
            sigma_c: 0.0,
            sigma_e: 0.0,
        });
        let mut c = BatchController::new(&[params], ControlLaw::default());
        assert_eq!(one(&mut c, 10.0), Some(10.0));
        assert_eq!(one(&mut c, 14.0), None);
        assert_eq!(one(&mut c, 16.0), Some(16.0));
        // expansion side has eps_e = 0: any change fires
        assert_eq!(one(&mut c, -10.0), Some(-10.0));
        assert_eq!(one(&mut c, -10.5), Some(-10.5));
    }

    #[test]
    fn sigma_scales_the_threshold_with_the_action() {
        let mut c = BatchController::new(&[p(1.0, 0.0, 0.0, 0.5)], ControlLaw::default());
        assert_eq!(one(&mut c, 100.0), Some(100.0));
        // |100 - 140| = 40 <= 0.5*140 = 70: no event
        assert_eq!(one(&mut c, 140.0), None);
        // |100 - 250| = 150 > 125: event
        assert_eq!(one(&mut c, 250.0), Some(250.0));
    }

    #[test]
    fn action_is_clamped_to_vmax() {
        let mut c = BatchController::new(&[p(100.0, 0.0, 0.0, 0.0)], ControlLaw::default());
        assert_eq!(one(&mut c, 50.0), Some(400.0));
        assert_eq!(one(&mut c, -50.0), Some(-400.0));
    }

    #[test]
    fn integral_is_frozen_in_the_deadband() {
        let mut c = BatchController::new(&[p(2.0, 100.0, 0.0, 0.0)], ControlLaw::default());
        assert_eq!(one(&mut c, 10.0), Some(20.0)); // S = 0.1 after this
        assert_eq!(one(&mut c, 0.2), None);
        assert_eq!(one(&mut c, -0.3), None); // a sign change inside the band clears nothing
        // out again in the same direction: the pulse resumes from the kept
        // integral (2*10 + 100*0.1 = 30), not from the proportional 20
        let u = one(&mut c, 10.0).unwrap();
        assert!((u - 30.0).abs() < 1e-9, "{u}");
    }

    #[test]
    fn clear_mode_restarts_the_integral_in_the_deadband() {
        let law = ControlLaw {
            deadband_integral: DeadbandIntegral::Clear,
            ..ControlLaw::default()
        };
        let mut c = BatchController::new(&[p(2.0, 100.0, 0.0, 0.0)], law);
        assert_eq!(one(&mut c, 10.0), Some(20.0));
        assert_eq!(one(&mut c, 0.2), None);
        assert_eq!(one(&mut c, 10.0), Some(20.0)); // proportional only: S was cleared
    }

    #[test]
    fn a_reversal_resumes_at_half_the_integral_that_direction_was_left_with() {
        // the integral's law alone: every reversal here overshoots, which
        // the bracket (tested below) would cap
        let law = ControlLaw {
            overshoot: Overshoot::None,
            ..ControlLaw::default()
        };
        let mut c = BatchController::new(&[p(0.0, 1000.0, 0.0, 0.0)], law);
        one(&mut c, 10.0); // S = 0.1
        one(&mut c, 10.0); // S = 0.2, contraction left with it below
        // first expansion ever: nothing remembered, S restarts from 0
        // (u = 0, no event) and grows to -0.1
        assert_eq!(one(&mut c, -10.0), None);
        let u = one(&mut c, -10.0).unwrap(); // 1000 * -0.1
        assert!((u + 100.0).abs() < 1e-9, "{u}");
        // back to contraction: S resumes at 0.2 / 2 = 0.1 (u = 100 V)
        let u = one(&mut c, 10.0).unwrap();
        assert!((u - 100.0).abs() < 1e-9, "{u}");
        // and expansion again at half of the -0.2 it was left with
        let u = one(&mut c, -10.0).unwrap();
        assert!((u + 100.0).abs() < 1e-9, "{u}");
    }

    #[test]
    fn a_reference_step_restarts_the_integral_and_keeps_the_memory() {
        let mut c = BatchController::new(&[p(0.0, 1000.0, 0.0, 0.0)], ControlLaw::default());
        at(&mut c, 40.0, 10.0); // S = 0.1
        at(&mut c, 40.0, 10.0); // S = 0.2
        at(&mut c, 40.0, -10.0); // reversal: contraction left with 0.2, S = -0.1
        // a step of less than e_min is not a new move: S = -0.1 carries on
        let u = at(&mut c, 40.3, -10.0).unwrap();
        assert!((u + 100.0).abs() < 1e-9, "{u}");
        // a step: S restarts at 0, so u = 0 and nothing fires
        assert_eq!(at(&mut c, 100.0, -10.0), None);
        // the contraction memory survived the step: the reversal resumes at
        // 0.2 / 2
        let u = at(&mut c, 100.0, 10.0).unwrap();
        assert!((u - 100.0).abs() < 1e-9, "{u}");
    }

    #[test]
    fn zero_mode_restarts_the_integral_on_sign_change_and_keeps_it_on_a_step() {
        let law = ControlLaw {
            integral_restart: IntegralRestart::Zero,
            ..ControlLaw::default()
        };
        let mut c = BatchController::new(&[p(0.0, 1000.0, 0.0, 0.0)], law);
        one(&mut c, 10.0);
        one(&mut c, -10.0);
        // contraction again: S restarts at 0, not at the remembered 0.1
        assert_eq!(one(&mut c, 10.0), None);
        // S = 0.1 now, and a reference step keeps it
        let u = at(&mut c, 40.0, 10.0).unwrap();
        assert!((u - 100.0).abs() < 1e-9, "{u}");
    }

    #[test]
    fn integral_restarts_on_sign_change() {
        let mut c = BatchController::new(&[p(0.0, 1000.0, 0.0, 0.0)], ControlLaw::default());
        one(&mut c, 10.0); // S = 0.1
        let u = one(&mut c, 10.0).unwrap(); // 1000 * 0.1
        assert!((u - 100.0).abs() < 1e-9);
        // sign change: S restarts from 0, u_C = 0 not > 0, u_E = 0 <= 0 -> u = 0 -> no event
        assert_eq!(one(&mut c, -10.0), None);
    }

    #[test]
    fn after_an_overshoot_a_direction_is_bisected_until_the_next_step() {
        let mut c = BatchController::new(&[p(5.0, 0.0, 0.0, 0.0)], ControlLaw::default());
        assert_eq!(one(&mut c, 40.0), Some(200.0));
        // 200 V carried the crystal 40 um past: the expansion is still open
        assert_eq!(one(&mut c, -40.0), Some(-200.0));
        // ... and so was -200 V: contraction is capped at (0 + 200) / 2
        assert_eq!(one(&mut c, 40.0), Some(100.0));
        // 100 V fell short (lo = 100): the cap is now (100 + 200) / 2
        assert_eq!(one(&mut c, 39.0), Some(150.0));
        // expansion: capped at (0 + 200) / 2 after its overshoot
        assert_eq!(one(&mut c, -30.0), Some(-100.0));
        // a reference step forgets both brackets
        assert_eq!(at(&mut c, 40.0, 60.0), Some(300.0));
    }

    #[test]
    fn a_bracket_the_event_law_cannot_resolve_is_forgotten() {
        // sigma 0.2: the event law tells pulses apart by 20 % of them
        let mut c = BatchController::new(&[p(5.0, 0.0, 0.0, 0.2)], ControlLaw::default());
        assert_eq!(one(&mut c, 40.0), Some(200.0));
        assert_eq!(one(&mut c, -40.0), Some(-200.0));
        assert_eq!(one(&mut c, 40.0), Some(100.0)); // capped: [0, 200]
        assert_eq!(one(&mut c, 30.0), Some(150.0)); // [100, 200]: 150
        // [150, 200]: half of it (25) is within 0.2 * 175, so it is
        // forgotten and the PI pulse applies, not a cap of 175
        assert_eq!(one(&mut c, 40.0), Some(200.0));
    }

    #[test]
    fn without_the_bracket_a_big_overshoot_fires_the_full_pi_pulse() {
        let law = ControlLaw {
            overshoot: Overshoot::None,
            ..ControlLaw::default()
        };
        let mut c = BatchController::new(&[p(5.0, 0.0, 0.0, 0.0)], law);
        assert_eq!(one(&mut c, 40.0), Some(200.0));
        assert_eq!(one(&mut c, -40.0), Some(-200.0));
        assert_eq!(one(&mut c, 40.0), Some(200.0));
    }

    fn threshold() -> ControlLaw {
        ControlLaw {
            kind: LawKind::Threshold,
            ..ControlLaw::default()
        }
    }

    /// One update at reference 100 with the crystal at `y`.
    fn read(ctrl: &mut BatchController, y: f64) -> Option<f64> {
        one(ctrl, 100.0 - y)
    }

    /// Three pulses of a ramp that move nothing (y stays 90), then a
    /// reference step of 1 um, which restarts the integral.
    fn ramp_then_step(law: ControlLaw) -> Vec<Option<f64>> {
        let mut c = BatchController::new(&[p(2.0, 100.0, 0.5, 0.0)], law);
        let mut out = vec![];
        for _ in 0..3 {
            out.push(at(&mut c, 100.0, 10.0)); // 20, 30, 40 V
        }
        out.push(at(&mut c, 99.0, 9.0));
        out.push(at(&mut c, 99.0, 9.0));
        out
    }

    #[test]
    fn a_pulse_that_moved_nothing_is_not_repeated() {
        let u = ramp_then_step(threshold());
        assert_eq!(&u[..3], &[Some(20.0), Some(30.0), Some(40.0)]);
        // the step restarts the integral: the PI asks 2 * 9 = 18 V, but
        // 40 V moved nothing, so 40 V plus the integral's step (9 V)
        let v = u[3].unwrap();
        assert!((v - 49.0).abs() < 1e-6, "{v}");
        // and the integral was lifted to it: the PI grows on from 49 V
        let v = u[4].unwrap();
        assert!((v - 58.0).abs() < 1e-6, "{v}");
    }

    #[test]
    fn the_paper_law_fires_what_moved_nothing() {
        let u = ramp_then_step(ControlLaw::default());
        assert_eq!(&u[..3], &[Some(20.0), Some(30.0), Some(40.0)]);
        assert_eq!(u[3], Some(18.0));
    }

    #[test]
    fn the_floor_survives_the_deadband_and_a_reference_step() {
        let mut c = BatchController::new(&[p(2.0, 0.0, 0.5, 0.0)], threshold());
        assert_eq!(at(&mut c, 100.0, 30.0), Some(60.0)); // y = 70
        // 60 V moved nothing; the deadband, then a step to 80: 2 * 10 =
        // 20 V would be fired by the paper's law, but 60 V did not move
        // the crystal, so nothing at or below it will
        assert_eq!(at(&mut c, 70.2, 0.2), None);
        let u = at(&mut c, 80.0, 10.0).unwrap();
        assert!(u > 60.0, "{u}");
        // no integral (Ki 0): past the floor by the event law's resolution
        assert!((u - 60.5).abs() < 1e-6, "{u}");
    }

    #[test]
    fn a_move_the_other_way_forgets_the_floor() {
        let law = ControlLaw {
            overshoot: Overshoot::None,
            ..threshold()
        };
        let mut c = BatchController::new(&[p(2.0, 0.0, 0.5, 0.0)], law);
        assert_eq!(read(&mut c, 90.0), Some(20.0));
        assert_eq!(read(&mut c, 110.0), Some(-20.0)); // 20 V moved it 20 um up
        // -20 V moved it 15 um down; 10 V is half the contraction mover
        assert_eq!(read(&mut c, 95.0), Some(10.0));
        // 10 V moved nothing: contraction's threshold is in (10, 20], and
        // the 10 V asked again is raised to the middle
        assert_eq!(read(&mut c, 95.0), Some(15.0));
        // 15 V moved it up 9 um; -8 V asked, raised to half the expansion
        // mover (20 V)
        assert_eq!(read(&mut c, 104.0), Some(-10.0));
        // -10 V moved it down 6 um, which frees contraction's domains: the
        // floor (15 V) is forgotten, so 4 V asked is raised only to half
        // the mover (15 V), not past the floor
        assert_eq!(read(&mut c, 98.0), Some(7.5));
    }

    #[test]
    fn a_mover_seen_to_move_nothing_is_dropped() {
        let law = ControlLaw {
            overshoot: Overshoot::None,
            ..threshold()
        };
        let mut c = BatchController::new(&[p(2.0, 0.0, 0.5, 0.0)], law);
        assert_eq!(read(&mut c, 90.0), Some(20.0));
        // after 20 V the reading fell 10 um: a contraction pulse that
        // lowered the reading moved nothing its way
        assert_eq!(read(&mut c, 80.0), Some(40.0));
        assert_eq!(c.mover[0][0], None);
        assert_eq!(c.floor[0][0], 20.0);
        let mut c = BatchController::new(&[p(2.0, 0.0, 0.5, 0.0)], law);
        assert_eq!(read(&mut c, 90.0), Some(20.0));
        assert_eq!(read(&mut c, 95.0), Some(10.0)); // 20 V moved it 5 um up
        assert_eq!(c.mover[0][0], Some(20.0));
        assert_eq!(read(&mut c, 80.0), Some(40.0)); // 10 V: nothing (drift down)
        assert_eq!(c.mover[0][0], Some(20.0), "10 V is below the mover");
        // 40 V, above the mover, moved nothing: that way is full
        let u = read(&mut c, 80.0).unwrap();
        assert!((u - 40.5).abs() < 1e-6, "{u}");
        assert_eq!(c.mover[0][0], None);
        assert_eq!(c.floor[0][0], 40.0);
    }

    #[test]
    fn a_raised_pulse_stays_within_the_safety_limit() {
        let mut c = BatchController::new(&[p(100.0, 0.0, 0.5, 0.0)], threshold());
        assert_eq!(read(&mut c, 90.0), Some(400.0)); // clamped
        // 400 V moved nothing: nothing above the limit is fired
        assert_eq!(read(&mut c, 90.0), None);
        let mut out = [None; 1];
        for _ in 0..20 {
            c.update(100.0, &[10.0], &mut out);
            assert!(out[0].is_none_or(|u: f64| u.abs() <= 400.0), "{out:?}");
        }
    }

    /// A toy crystal: pulses beyond 100 V move it 0.05 um per volt past
    /// that, and each pulse's heat shifts the reading by `q * theta`, the
    /// load decaying by 0.9 an iteration. Runs `law` over plateaus of 60
    /// iterations; returns the controller, the events and the plateau ends'
    /// errors of the crystal's position (not the reading).
    fn warm_toy(law: ControlLaw) -> (BatchController, usize, Vec<f64>) {
        let (q, d) = (-1e-5, 0.9);
        let mut c = BatchController::new(&[p(3.0, 50.0, 0.5, 0.0)], law);
        let (mut position, mut theta) = (50.0, 0.0);
        let (mut events, mut ends) = (0, vec![]);
        let mut out = [None];
        for (k, r) in [60.0, 45.0, 70.0, 52.0, 64.0, 40.0, 58.0, 66.0, 48.0, 55.0]
            .into_iter()
            .enumerate()
        {
            for n in 0..60 {
                // a deterministic wobble of the sensor, +-0.05 um
                let noise = 0.05 * ((7 * (60 * k + n)) % 5) as f64 / 2.0 - 0.05;
                c.update(r, &[r - (position + q * theta + noise)], &mut out);
                let v = out[0].unwrap_or(0.0);
                if v != 0.0 {
                    events += 1;
                }
                position += 0.05 * v.signum() * (v.abs() - 100.0).max(0.0);
                theta = d * theta + v * v;
            }
            ends.push(r - position);
        }
        (c, events, ends)
    }

    #[test]
    fn the_thermal_law_learns_the_drift_and_holds_the_crystal_not_the_reading() {
        let thermal = ControlLaw {
            kind: LawKind::Thermal,
            ..ControlLaw::default()
        };
        let (c, events, ends) = warm_toy(thermal);
        let (decay, q) = c.lane_drift(0).expect("the drift is learned");
        assert!((0.85..0.94).contains(&decay), "decay {decay}");
        assert!((q / -1e-5 - 1.0).abs() < 0.3, "gain {q}");
        let (t, t_events, t_ends) = warm_toy(threshold());
        assert_eq!(t.lane_drift(0), None, "the threshold law learns nothing");
        // the crystal, not its reading, ends the later plateaus in the band
        let in_band = |e: &[f64]| e[3..].iter().filter(|e| e.abs() < 0.5).count();
        assert!(
            in_band(&ends) > in_band(&t_ends),
            "thermal {ends:?} against threshold {t_ends:?}"
        );
        assert!(events <= t_events, "events {events} against {t_events}");
    }

    #[test]
    fn a_measured_drift_is_taken_from_the_first_reading() {
        let measured = ControlLaw {
            kind: LawKind::Thermal,
            drift: Some(ThermalDrift {
                decay: 0.9,
                um_per_v2: -1e-5,
            }),
            ..ControlLaw::default()
        };
        let (c, events, ends) = warm_toy(measured);
        assert_eq!(c.lane_drift(0), Some((0.9, -1e-5)), "kept as measured");
        let (_, l_events, l_ends) = warm_toy(ControlLaw {
            kind: LawKind::Thermal,
            ..ControlLaw::default()
        });
        // every plateau, the first ones too, ends with the crystal in the band
        assert!(ends.iter().all(|e| e.abs() < 0.5), "{ends:?}");
        let in_band = |e: &[f64]| e.iter().filter(|e| e.abs() < 0.5).count();
        assert!(
            in_band(&ends) >= in_band(&l_ends),
            "{ends:?} against {l_ends:?}"
        );
        assert!(events <= l_events + 2, "events {events} against {l_events}");
        // the other laws ignore it
        let (t, _, _) = warm_toy(ControlLaw {
            kind: LawKind::Threshold,
            ..measured
        });
        assert_eq!(t.lane_drift(0), None);
    }

    #[test]
    fn a_measured_drift_out_of_range_is_refused_naming_its_field() {
        let mut cfg = crate::LoopConfig::default();
        cfg.law.drift = Some(ThermalDrift {
            decay: 0.5,
            um_per_v2: -1e-6,
        });
        let e = cfg.validate().unwrap_err();
        assert_eq!(e.field, "drift", "under the paper's law: {e}");
        cfg.law.kind = LawKind::Thermal;
        assert_eq!(cfg.validate(), Ok(()));
        cfg.law.drift = Some(ThermalDrift {
            decay: 1.0,
            um_per_v2: -1e-6,
        });
        let e = cfg.validate().unwrap_err();
        assert_eq!(e.field, "drift.decay", "{e}");
        cfg.law.drift = Some(ThermalDrift {
            decay: 0.5,
            um_per_v2: f64::NAN,
        });
        assert_eq!(cfg.validate().unwrap_err().field, "drift.um_per_v2");
        // it reads as stored records spell it, an unknown key is refused,
        // and a law without one reads as none
        let law: ControlLaw = serde_json::from_str(
            r#"{"law": "thermal", "drift": {"decay": 0.86, "um_per_v2": -3.8e-6}}"#,
        )
        .unwrap();
        assert_eq!(law.drift.map(|d| d.decay), Some(0.86));
        let bad = r#"{"drift": {"decay": 0.86, "gain": 1.0}}"#;
        assert!(serde_json::from_str::<ControlLaw>(bad).is_err());
        let none: ControlLaw = serde_json::from_str(r#"{"law": "thermal"}"#).unwrap();
        assert_eq!(none.drift, None);
        assert!(!serde_json::to_string(&none).unwrap().contains("drift"));
    }

    #[test]
    fn law_names_round_trip() {
        for k in LawKind::ALL {
            assert_eq!(k.name().parse::<LawKind>(), Ok(k));
            let json = serde_json::to_string(&k).unwrap();
            assert_eq!(json, format!("\"{}\"", k.name()));
            assert_eq!(serde_json::from_str::<LawKind>(&json).unwrap(), k);
        }
        let err = "pid".parse::<LawKind>().unwrap_err().to_string();
        assert!(
            err.contains("\"pid\"") && err.contains("threshold"),
            "{err}"
        );
    }
}
