//! Noise-aware Bayesian optimisation for a few expensive, noisy trials (the
//! rig refinement phase: about 20 sequential trials in 8 parameters from a
//! known good point).
//!
//! - Trust region: candidates lie in the box `start +- width * (hi - lo)`
//!   clipped to Lambda ([`Bo::region`]), the box stock samplers get. With
//!   20 trials in 8 dimensions nothing global can be learnt, and the start is
//!   known good, so the search stays near it. Coordinates are normalised to
//!   `[0, 1]` over that box, so one lengthscale fits every parameter.
//! - Model: a Gaussian process on `ln(cost)`. Rig costs are positive and
//!   their noise is multiplicative, so in log space the noise is additive and
//!   of one size everywhere, as a GP assumes. Constant mean (the mean of the
//!   observations), isotropic Matern-5/2 kernel (smooth, but not as
//!   over-confident as the squared exponential), Gaussian noise. The
//!   lengthscale and the noise share of the prior variance are chosen by
//!   maximising the log marginal likelihood over a fixed grid, the variance
//!   itself in closed form: no iterative optimiser, so a fit is
//!   deterministic and cannot fail to converge. Exact Cholesky in `f64`,
//!   which is why the budget is capped at [`BoConfig::MAX_BUDGET`].
//! - Step 0 is `start` itself (the caller tells its already measured cost),
//!   steps `1..=initial_points` a Latin hypercube over the region, every
//!   later step the maximiser of expected improvement over `candidates`
//!   uniform points in the region plus `ceil(candidates / 4)` Gaussian
//!   perturbations (spreads 0.2, 0.1, 0.05, 0.025 of the region) of the
//!   posterior-best point (while fewer than two results are finite, a
//!   uniform point in the region instead).
//! - Noisy EI: the improvement is measured against the lowest posterior
//!   mean over the observed points, not the lowest observed cost, which
//!   with noise is a lucky draw that EI would otherwise chase forever.
//! - [`Bo::best`] is noise-aware the same way: the observed point with the
//!   lowest posterior mean (from 3 finite observations on; before that the
//!   lowest observed cost), with `exp(posterior mean)` as its cost estimate
//!   (the median cost under log-normal noise). This is what keeps the result
//!   from being the luckiest trial. [`Bo::posterior_ranking`] lists all
//!   observed points that way, for picking the ones worth confirming.
//!
//! A failed evaluation (non-finite cost, or a finite cost `<= 0`, which has
//! no logarithm) is counted and left out of the model. Step `k`'s randomness
//! comes from the stream (seed, `Stream::Bo`, 0, k) and the initial design
//! from (seed, `Stream::Bo`, 1, 0), so the state is the observations alone
//! and a state restored from JSON continues bit-identically.

use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::error::config_err;
use crate::rng::{Stream, latin_hypercube_from, standard_normal, stream_rng};
use crate::{Bounds, Candidate, CandidateId, Evaluation, OptimError, StopReason, TellOutcome};

/// Lengthscales tried, in units of the region's width. The region's
/// diagonal is `sqrt(dim)`, so the longest ones describe a smooth bowl over
/// the whole box, the shortest detail between neighbouring trials.
const LENGTHSCALES: [f64; 6] = [0.1, 0.2, 0.4, 0.8, 1.6, 3.2];
/// Shares of the prior variance that are observation noise.
const NOISE_FRACTIONS: [f64; 4] = [0.01, 0.05, 0.2, 0.5];
/// Added to the correlation matrix's diagonal before factorising.
const JITTER: f64 = 1e-10;
/// Floor of the fitted variance (log-cost units), so identical costs still
/// give a usable model.
const MIN_VARIANCE: f64 = 1e-12;
/// From this many finite observations on, `best()` trusts the model.
const MODEL_BEST_FROM: usize = 3;

/// Settings of one Bayesian optimisation run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BoConfig {
    /// Evaluations (failed ones included), the start point's included, in
    /// `1..=`[`BoConfig::MAX_BUDGET`]. Default 21: the measured start plus 20 trials.
    pub budget: u64,
    /// Half-width of the trust region, as a fraction of each parameter's
    /// bound width, in (0, 1]. Default 0.1.
    pub width: f64,
    /// Latin-hypercube points after the start, before the model steers (at
    /// most `budget - 1` are used). Default 4.
    pub initial_points: u64,
    /// Uniform random points per step over which expected improvement is
    /// maximised, at least 1; a quarter as many local perturbations come on
    /// top. Default 2000.
    pub candidates: u32,
}

impl Default for BoConfig {
    fn default() -> Self {
        BoConfig {
            budget: 21,
            width: 0.1,
            initial_points: 4,
            candidates: 2000,
        }
    }
}

impl BoConfig {
    /// Largest `budget`: every step refits an exact GP, O(n^3) in the
    /// observations; past a few hundred trials the random walk is the tool.
    pub const MAX_BUDGET: u64 = 200;

    pub fn validate(&self) -> Result<(), OptimError> {
        if self.budget == 0 {
            return Err(config_err("budget", "must be at least 1 evaluation"));
        }
        if self.budget > Self::MAX_BUDGET {
            return Err(config_err(
                "budget",
                format!(
                    "must be at most {} (an exact GP is refitted every step), got {}",
                    Self::MAX_BUDGET,
                    self.budget
                ),
            ));
        }
        if !(self.width.is_finite() && self.width > 0.0 && self.width <= 1.0) {
            return Err(config_err(
                "width",
                format!("must be in (0, 1], got {}", self.width),
            ));
        }
        if self.candidates == 0 {
            return Err(config_err("candidates", "must be at least 1"));
        }
        Ok(())
    }
}

/// Bayesian optimisation as an ask/tell state machine, one candidate per
/// step. Its serialised form is the whole state: the model is refitted from
/// the observations and each step's random stream is derived from (seed,
/// step).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Bo {
    cfg: BoConfig,
    bounds: Bounds,
    seed: u64,
    start: Vec<f64>,
    step: u64,
    /// The current step's candidate; `None` once done.
    pending: Option<Vec<f64>>,
    /// Finite, positive results in the order they were told.
    observations: Vec<(Vec<f64>, f64)>,
    evaluations: u64,
    failed: u64,
    stop: Option<StopReason>,
}

impl Bo {
    /// A run around `start` (the known good point, evaluated as step 0).
    /// All input is checked here.
    pub fn new(
        cfg: BoConfig,
        bounds: Bounds,
        start: Vec<f64>,
        seed: u64,
    ) -> Result<Bo, OptimError> {
        cfg.validate()?;
        bounds.validate()?;
        bounds.check_point("start", &start)?;
        Ok(Bo {
            cfg,
            bounds,
            seed,
            pending: Some(start.clone()),
            start,
            step: 0,
            observations: Vec::new(),
            evaluations: 0,
            failed: 0,
            stop: None,
        })
    }

    /// The current step's candidate while it is untold (the same one again
    /// until it is); empty once done.
    pub fn ask(&mut self) -> Vec<Candidate> {
        match (&self.pending, self.stop) {
            (Some(p), None) => vec![Candidate {
                id: CandidateId {
                    step: self.step,
                    index: 0,
                },
                params: p.clone(),
            }],
            _ => Vec::new(),
        }
    }

    /// Applies the result for the pending candidate; every other result
    /// (unknown, stale or duplicate id, or any once done) is ignored and
    /// counted. A non-finite or non-positive cost is a failed evaluation.
    /// `improved`: the step changed [`Bo::best`]'s point.
    pub fn tell(&mut self, evals: &[Evaluation]) -> TellOutcome {
        let mut out = TellOutcome::default();
        let id = CandidateId {
            step: self.step,
            index: 0,
        };
        let mut cost = None;
        for e in evals {
            if self.stop.is_none() && cost.is_none() && e.id == id {
                cost = Some(e.cost);
                out.applied += 1;
            } else {
                out.ignored += 1;
            }
        }
        let Some(cost) = cost else {
            return out;
        };
        let before = self.best().map(|b| b.0);
        let params = self.pending.take().expect("a running step has a candidate");
        self.evaluations += 1;
        if cost.is_finite() && cost > 0.0 {
            self.observations.push((params, cost));
        } else {
            self.failed += 1;
            out.failed = 1;
        }
        out.improved = self.best().map(|b| b.0) != before;
        out.step_advanced = true;
        self.step += 1;
        if self.evaluations >= self.cfg.budget {
            self.stop = Some(StopReason::Budget);
        } else {
            self.pending = Some(self.propose());
        }
        out
    }

    /// The candidate of the (new) current step.
    fn propose(&self) -> Vec<f64> {
        let region = self.region();
        let n_design = self.cfg.initial_points.min(self.cfg.budget - 1);
        if (1..=n_design).contains(&self.step) {
            let mut rng = stream_rng(self.seed, Stream::Bo, 1, 0);
            let mut design = latin_hypercube_from(&mut rng, &region, n_design as usize);
            return design.swap_remove(self.step as usize - 1);
        }
        let mut rng = stream_rng(self.seed, Stream::Bo, 0, self.step);
        let dim = region.dim();
        let z = match self.fit() {
            Some(gp) => gp.maximise_ei(&mut rng, dim, self.cfg.candidates),
            // Fewer than two finite results (failures): nothing to model yet.
            None => (0..dim).map(|_| rng.random::<f64>()).collect(),
        };
        z.iter()
            .enumerate()
            .map(|(i, &u)| region.clip(i, region.lo[i] + u * region.width(i)))
            .collect()
    }

    /// The GP on the finite observations, `None` below two of them.
    fn fit(&self) -> Option<Gp> {
        if self.observations.len() < 2 {
            return None;
        }
        let region = self.region();
        let z = self
            .observations
            .iter()
            .map(|(p, _)| {
                p.iter()
                    .enumerate()
                    .map(|(i, &x)| (x - region.lo[i]) / region.width(i))
                    .collect()
            })
            .collect();
        let y: Vec<f64> = self.observations.iter().map(|o| o.1.ln()).collect();
        Some(Gp::fit(z, &y))
    }

    /// Observed points sorted by posterior mean of the log cost, lowest
    /// first (ties: told first), each with `exp(posterior mean)` as its cost
    /// estimate. Below 3 finite observations: by observed cost, with it.
    pub fn posterior_ranking(&self) -> Vec<(Vec<f64>, f64)> {
        let estimates: Vec<f64> = if self.observations.len() >= MODEL_BEST_FROM {
            let gp = self.fit().expect("enough observations to fit");
            gp.z.iter().map(|z| gp.predict(z).0.exp()).collect()
        } else {
            self.observations.iter().map(|o| o.1).collect()
        };
        let mut order: Vec<usize> = (0..estimates.len()).collect();
        // stable: ties keep telling order
        order.sort_by(|&a, &b| estimates[a].total_cmp(&estimates[b]));
        order
            .into_iter()
            .map(|i| (self.observations[i].0.clone(), estimates[i]))
            .collect()
    }

    /// The observed point with the lowest posterior mean and its estimated
    /// cost (see the module doc); not simply the lowest observed cost, which
    /// under noise is the luckiest trial. `None` before any finite result.
    pub fn best(&self) -> Option<(Vec<f64>, f64)> {
        self.posterior_ranking().into_iter().next()
    }

    /// The finite, positive results `(params, cost)` in telling order.
    pub fn observations(&self) -> &[(Vec<f64>, f64)] {
        &self.observations
    }

    /// The trust region: `start +- width * (hi - lo)`, clipped to Lambda.
    pub fn region(&self) -> Bounds {
        let (lo, hi) = (0..self.bounds.dim())
            .map(|i| {
                let h = self.cfg.width * self.bounds.width(i);
                (
                    (self.start[i] - h).max(self.bounds.lo[i]),
                    (self.start[i] + h).min(self.bounds.hi[i]),
                )
            })
            .unzip();
        Bounds::new(lo, hi, &[]).expect("a box around a point of Lambda with positive width")
    }

    pub fn is_done(&self) -> bool {
        self.stop.is_some()
    }

    /// Why the run stopped (always the budget); `None` while it runs.
    pub fn stop_reason(&self) -> Option<StopReason> {
        self.stop
    }

    pub fn evaluations(&self) -> u64 {
        self.evaluations
    }

    pub fn failed_evaluations(&self) -> u64 {
        self.failed
    }

    pub fn budget(&self) -> u64 {
        self.cfg.budget
    }

    /// The current step (0 is the start point's evaluation); equals the
    /// evaluations so far.
    pub fn step(&self) -> u64 {
        self.step
    }

    pub fn config(&self) -> &BoConfig {
        &self.cfg
    }

    pub fn bounds(&self) -> &Bounds {
        &self.bounds
    }

    /// The whole state as JSON; [`Bo::from_json`] restores every bit (this
    /// crate enables serde_json's `float_roundtrip`).
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("Bo state serialises: no maps, finite floats")
    }

    /// Restores a state written by [`Bo::to_json`], re-checking bounds,
    /// config, points and counts.
    pub fn from_json(json: &str) -> Result<Bo, OptimError> {
        let bo: Bo = serde_json::from_str(json).map_err(|e| OptimError::State(e.to_string()))?;
        bo.validate()?;
        Ok(bo)
    }

    /// Re-checks a deserialised state: config, bounds, every point inside
    /// them, and counts that agree with each other.
    pub fn validate(&self) -> Result<(), OptimError> {
        let bo = self;
        bo.cfg.validate()?;
        bo.bounds.validate()?;
        bo.bounds.check_point("start", &bo.start)?;
        if let Some(p) = &bo.pending {
            bo.bounds.check_point("pending candidate", p)?;
        }
        for (p, cost) in &bo.observations {
            bo.bounds.check_point("observation", p)?;
            if !(cost.is_finite() && *cost > 0.0) {
                return Err(OptimError::State(format!(
                    "observation cost {cost} is not finite and positive"
                )));
            }
        }
        let consistent = bo.evaluations == bo.observations.len() as u64 + bo.failed
            && bo.step == bo.evaluations
            && bo.evaluations <= bo.cfg.budget
            && (bo.stop.is_some() == bo.pending.is_none())
            && (bo.stop.is_some() == (bo.evaluations >= bo.cfg.budget));
        if !consistent {
            return Err(OptimError::State(format!(
                "inconsistent counts: step {}, {} evaluations ({} failed, {} observations), budget {}",
                bo.step,
                bo.evaluations,
                bo.failed,
                bo.observations.len(),
                bo.cfg.budget
            )));
        }
        Ok(())
    }
}

/// Matern-5/2 correlation at distance `r`, lengthscale `l`.
#[inline]
fn matern52(r: f64, l: f64) -> f64 {
    let s = 5f64.sqrt() * r / l;
    (1.0 + s + s * s / 3.0) * (-s).exp()
}

#[inline]
fn dist(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y) * (x - y))
        .sum::<f64>()
        .sqrt()
}

/// In-place lower Cholesky factor of the row-major `n x n` matrix `a` (upper
/// triangle left as is); `false` if it is not positive definite.
fn cholesky(a: &mut [f64], n: usize) -> bool {
    for j in 0..n {
        let mut d = a[j * n + j];
        for k in 0..j {
            d -= a[j * n + k] * a[j * n + k];
        }
        if d.is_nan() || d <= 0.0 {
            return false;
        }
        let d = d.sqrt();
        a[j * n + j] = d;
        for i in j + 1..n {
            let mut s = a[i * n + j];
            for k in 0..j {
                s -= a[i * n + k] * a[j * n + k];
            }
            a[i * n + j] = s / d;
        }
    }
    true
}

/// Solves `L x = b` in place (`L` lower, row-major).
fn forward(l: &[f64], n: usize, b: &mut [f64]) {
    for i in 0..n {
        let mut s = b[i];
        for k in 0..i {
            s -= l[i * n + k] * b[k];
        }
        b[i] = s / l[i * n + i];
    }
}

/// Solves `L^T x = b` in place.
fn backward(l: &[f64], n: usize, b: &mut [f64]) {
    for i in (0..n).rev() {
        let mut s = b[i];
        for k in i + 1..n {
            s -= l[k * n + i] * b[k];
        }
        b[i] = s / l[i * n + i];
    }
}

/// Complementary error function (Numerical Recipes' `erfcc`, relative error
/// below 1.2e-7: ample for ranking candidates; std has no `erf`).
fn erfc(x: f64) -> f64 {
    let z = x.abs();
    let t = 1.0 / (1.0 + 0.5 * z);
    let poly = -z * z - 1.265_512_23
        + t * (1.000_023_68
            + t * (0.374_091_96
                + t * (0.096_784_18
                    + t * (-0.186_288_06
                        + t * (0.278_868_07
                            + t * (-1.135_203_98
                                + t * (1.488_515_87 + t * (-0.822_152_23 + t * 0.170_872_77))))))));
    let r = t * poly.exp();
    if x >= 0.0 { r } else { 2.0 - r }
}

/// Expected improvement below `eta` of a normal with `mean`, `sd`.
fn expected_improvement(eta: f64, mean: f64, sd: f64) -> f64 {
    let d = eta - mean;
    if sd <= 1e-300 {
        return d.max(0.0);
    }
    let u = d / sd;
    let cdf = 0.5 * erfc(-u / std::f64::consts::SQRT_2);
    let pdf = (-0.5 * u * u).exp() / (std::f64::consts::TAU).sqrt();
    (d * cdf + sd * pdf).max(0.0)
}

/// A fitted GP on normalised inputs. The prior covariance is
/// `t * ((1 - f) R + f I)`: `R` the Matern correlation, `f` the noise share,
/// `t` the total variance (its maximum-likelihood value given `l` and `f`).
struct Gp {
    z: Vec<Vec<f64>>,
    mean: f64,
    lengthscale: f64,
    noise_fraction: f64,
    total: f64,
    /// Cholesky factor of `(1 - f) R + f I`.
    chol: Vec<f64>,
    /// `((1 - f) R + f I)^-1 (y - mean)`.
    beta: Vec<f64>,
}

impl Gp {
    /// Grid search over (lengthscale, noise share), the first best in grid
    /// order on ties. `z` has at least one point.
    fn fit(z: Vec<Vec<f64>>, y: &[f64]) -> Gp {
        let n = z.len();
        let mean = y.iter().sum::<f64>() / n as f64;
        let yc: Vec<f64> = y.iter().map(|v| v - mean).collect();
        let mut d = vec![0.0; n * n];
        for i in 0..n {
            for j in 0..i {
                let r = dist(&z[i], &z[j]);
                d[i * n + j] = r;
                d[j * n + i] = r;
            }
        }
        let mut best: Option<(f64, Gp)> = None;
        let mut a = vec![0.0; n * n];
        for &l in &LENGTHSCALES {
            for &f in &NOISE_FRACTIONS {
                for i in 0..n {
                    for j in 0..=i {
                        a[i * n + j] = if i == j {
                            1.0 + JITTER
                        } else {
                            (1.0 - f) * matern52(d[i * n + j], l)
                        };
                    }
                }
                if !cholesky(&mut a, n) {
                    continue;
                }
                let mut beta = yc.clone();
                forward(&a, n, &mut beta);
                backward(&a, n, &mut beta);
                let q: f64 = yc.iter().zip(&beta).map(|(u, v)| u * v).sum();
                let total = (q / n as f64).max(MIN_VARIANCE);
                let log_det: f64 = (0..n).map(|i| a[i * n + i].ln()).sum();
                // log marginal likelihood up to a constant, the variance
                // profiled out
                let score = -0.5 * n as f64 * total.ln() - log_det;
                if best.as_ref().is_none_or(|(s, _)| score > *s) {
                    best = Some((
                        score,
                        Gp {
                            z: Vec::new(),
                            mean,
                            lengthscale: l,
                            noise_fraction: f,
                            total,
                            chol: a.clone(),
                            beta,
                        },
                    ));
                }
            }
        }
        let mut gp = best
            .expect("with noise share >= 0.01 the matrix is positive definite")
            .1;
        gp.z = z;
        gp
    }

    /// Posterior mean and variance of the noise-free log cost at `x`.
    fn predict(&self, x: &[f64]) -> (f64, f64) {
        let n = self.z.len();
        let s = 1.0 - self.noise_fraction;
        let mut r: Vec<f64> = self
            .z
            .iter()
            .map(|zi| s * matern52(dist(x, zi), self.lengthscale))
            .collect();
        let mean = self.mean + r.iter().zip(&self.beta).map(|(u, v)| u * v).sum::<f64>();
        forward(&self.chol, n, &mut r);
        let explained: f64 = r.iter().map(|v| v * v).sum();
        (mean, (self.total * (s - explained)).max(0.0))
    }

    /// The candidate of highest expected improvement over the lowest
    /// posterior mean at the observed points; ties go to the lower
    /// posterior mean, then to the earlier candidate.
    fn maximise_ei(&self, rng: &mut impl Rng, dim: usize, uniform: u32) -> Vec<f64> {
        let (mut eta, mut centre) = (f64::INFINITY, 0);
        for (i, zi) in self.z.iter().enumerate() {
            let m = self.predict(zi).0;
            if m < eta {
                (eta, centre) = (m, i);
            }
        }
        let local = uniform.div_ceil(4);
        let mut best: Option<(f64, f64, Vec<f64>)> = None;
        let mut x = vec![0.0; dim];
        for k in 0..uniform + local {
            if k < uniform {
                x.iter_mut().for_each(|v| *v = rng.random::<f64>());
            } else {
                let spread = 0.2 * 0.5f64.powi(((k - uniform) % 4) as i32);
                for (v, c) in x.iter_mut().zip(&self.z[centre]) {
                    *v = (c + spread * standard_normal(rng)).clamp(0.0, 1.0);
                }
            }
            let (m, var) = self.predict(&x);
            let ei = expected_improvement(eta, m, var.sqrt());
            if best
                .as_ref()
                .is_none_or(|(e, bm, _)| ei > *e || (ei == *e && m < *bm))
            {
                best = Some((ei, m, x.clone()));
            }
        }
        best.expect("at least one candidate").2
    }
}

#[cfg(test)]
mod tests;
