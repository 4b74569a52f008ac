//! The statistics of `twintune model check`: one panel of controllers run
//! in closed loop on a surrogate and on a device, and how far apart the two
//! are. The surrogate's free-run error on random pulses can look good while
//! in closed loop the device's small corrective pulses move nothing (they
//! fall below the thresholds of its current state, a dead zone) and the
//! model's still move it; then controllers tuned on the model fire more and
//! cost more on the device. These figures measure that gap.
//!
//! Pure functions over run metrics and traces; the command only runs the
//! loops and prints what these return.

use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use crate::closed_loop::{RunMetrics, TraceRow};
use crate::params::{ControllerParams, ParamTable};

/// The panel: controller 0 is `start`; controller i > 0 draws each
/// parameter uniformly within +-`width` of that parameter's span in
/// `lambda` around its start value, clamped into `lambda`. The draws come
/// from one ChaCha8 stream seeded by `seed`, controller by controller in
/// the law's parameter order, so a smaller panel of the same seed is a
/// prefix of a larger one.
pub fn panel(
    start: &ControllerParams,
    lambda: &[[f64; 2]],
    width: f64,
    n: usize,
    seed: u64,
) -> Vec<ControllerParams> {
    assert_eq!(
        lambda.len(),
        start.values().len(),
        "one bound per parameter"
    );
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let p0 = start.values();
    let mut out = Vec::with_capacity(n);
    if n > 0 {
        out.push(start.clone());
    }
    for _ in 1..n {
        let p = lambda
            .iter()
            .zip(p0)
            .map(|([lo, hi], &x0)| {
                let half = width * (hi - lo);
                // a zero-width span (a fixed parameter) draws nothing random
                let x = if half > 0.0 {
                    x0 + rng.random_range(-half..=half)
                } else {
                    x0
                };
                x.clamp(*lo, *hi)
            })
            .collect();
        out.push(
            ControllerParams::new(start.law(), p)
                .expect("a draw inside Lambda is within the law's limits"),
        );
    }
    out
}

/// The firings of one run and how many of them moved nothing.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct DeadZone {
    /// Of `firings`, the ones after which the reading moved less than the
    /// resolution.
    pub dead: u64,
    /// Iterations that fired and have a reading after them (every firing
    /// but one at the run's last iteration, whose reading the trace lacks).
    pub firings: u64,
}

impl DeadZone {
    /// `dead / firings`; `None` for a run that never fired.
    pub fn share(&self) -> Option<f64> {
        (self.firings > 0).then(|| self.dead as f64 / self.firings as f64)
    }
}

impl std::ops::Add for DeadZone {
    type Output = DeadZone;
    fn add(self, o: DeadZone) -> DeadZone {
        DeadZone {
            firings: self.firings + o.firings,
            dead: self.dead + o.dead,
        }
    }
}

/// The resolution `model check` and result.json's `model.closed_loop` count
/// a dead firing at by default (um): a reading that moved less than this
/// after a firing.
pub const DEAD_ZONE_RESOLUTION_UM: f64 = 0.1;

/// The dead zone of one run's trace. Row n holds the position read before
/// the controller acted at n and the pulse it fired then; the position
/// that pulse produced is the one row n + 1 was read at. So a firing at n
/// is dead when |y(n + 1) - y(n)| < `resolution_um`; a firing at the last
/// row has no reading after it in the trace and is not counted.
pub fn dead_zone(trace: &[TraceRow], resolution_um: f64) -> DeadZone {
    let mut dz = DeadZone::default();
    for w in trace.windows(2) {
        if w[0].event {
            dz.firings += 1;
            if (w[1].position_um - w[0].position_um).abs() < resolution_um {
                dz.dead += 1;
            }
        }
    }
    dz
}

/// The median of the finite values (the mean of the middle two for an even
/// count); `None` when there is none. A ratio over a zero (a model run that
/// cost nothing) or a failed run's infinite cost is left out, not ranked.
pub fn median(values: &[f64]) -> Option<f64> {
    let v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
    (!v.is_empty()).then(|| crate::rerun::median(v))
}

/// Ranks from 1 (the smallest) with ties given the average of the ranks
/// they span: [10, 20, 20, 30] ranks [1, 2.5, 2.5, 4]. Infinities rank
/// last (after every finite value, tied with each other).
pub fn average_ranks(values: &[f64]) -> Vec<f64> {
    let mut order: Vec<usize> = (0..values.len()).collect();
    order.sort_by(|&a, &b| values[a].total_cmp(&values[b]));
    let mut ranks = vec![0.0; values.len()];
    let mut i = 0;
    while i < order.len() {
        let mut j = i;
        while j + 1 < order.len() && values[order[j + 1]] == values[order[i]] {
            j += 1;
        }
        // positions i..=j (0-based) are ranks i+1..=j+1
        let rank = (i + j) as f64 / 2.0 + 1.0;
        for &k in &order[i..=j] {
            ranks[k] = rank;
        }
        i = j + 1;
    }
    ranks
}

/// Spearman's rank correlation of `a` and `b` (paired by index): Pearson's
/// correlation of their average ranks, which is exact with ties (the
/// 1 - 6 sum d^2 / (n (n^2 - 1)) shortcut is not). Pairs with a NaN are
/// left out; `None` for fewer than two pairs or when either side is all
/// one value (no order to correlate).
pub fn spearman(a: &[f64], b: &[f64]) -> Option<f64> {
    let (a, b): (Vec<f64>, Vec<f64>) = a
        .iter()
        .zip(b)
        .filter(|(x, y)| !x.is_nan() && !y.is_nan())
        .map(|(x, y)| (*x, *y))
        .unzip();
    if a.len() < 2 {
        return None;
    }
    let (ra, rb) = (average_ranks(&a), average_ranks(&b));
    let n = ra.len() as f64;
    let (ma, mb) = (ra.iter().sum::<f64>() / n, rb.iter().sum::<f64>() / n);
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (x, y) in ra.iter().zip(&rb) {
        sab += (x - ma) * (y - mb);
        saa += (x - ma).powi(2);
        sbb += (y - mb).powi(2);
    }
    if saa == 0.0 || sbb == 0.0 {
        return None;
    }
    Some(sab / (saa * sbb).sqrt())
}

// The check's records write their fields in alphabetical order (and the
// parameters as a sorted map), as result.json, which holds them in
// `model.check`, has always written every key.

/// One closed-loop run of one controller, as the check keeps it.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct CheckRun {
    /// J of eq. 3 over the run.
    pub cost: f64,
    /// Firings that moved the reading less than the resolution.
    pub dead_zone: DeadZone,
    /// Fired pulses.
    pub events: u64,
    pub iterations: u64,
    /// Largest |r - y| at a plateau's last iteration, um.
    pub plateau_end_error_um: f64,
}

impl CheckRun {
    pub fn new(m: &RunMetrics, trace: &[TraceRow], resolution_um: f64) -> CheckRun {
        CheckRun {
            cost: m.cost,
            events: m.events,
            iterations: m.iterations,
            plateau_end_error_um: m.plateau_end_error_um,
            dead_zone: dead_zone(trace, resolution_um),
        }
    }

    /// An ensemble's prediction from its members' runs of one controller:
    /// J, events (rounded) and the plateau-end error are the members' mean,
    /// the dead zone pooled over them.
    pub fn members_mean(runs: &[CheckRun]) -> CheckRun {
        let k = runs.len().max(1) as f64;
        let mean = |f: fn(&CheckRun) -> f64| runs.iter().map(f).sum::<f64>() / k;
        CheckRun {
            cost: mean(|r| r.cost),
            dead_zone: runs
                .iter()
                .fold(DeadZone::default(), |a, r| a + r.dead_zone),
            events: mean(|r| r.events as f64).round() as u64,
            iterations: runs.first().map_or(0, |r| r.iterations),
            plateau_end_error_um: mean(|r| r.plateau_end_error_um),
        }
    }
}

/// One controller of the panel on the model and on the device.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ControllerCheck {
    /// device_cost / model_cost; `None` when the model's J is 0 or either
    /// is not finite.
    pub cost_ratio: Option<f64>,
    /// Mean J of the device runs.
    pub device_cost: f64,
    /// Share of the device's firings that moved nothing, over all its runs
    /// pooled (dead firings / firings); `None` when it never fired.
    pub device_dead_zone_share: Option<f64>,
    /// Mean events of the device runs.
    pub device_events: f64,
    /// Device runs whose every plateau ended within e_min.
    pub device_passes: u64,
    /// Mean over the device runs.
    pub device_plateau_end_error_um: f64,
    /// The device runs in the order they ran (repeat 0 first).
    pub device_runs: Vec<CheckRun>,
    /// device_events / model_events; `None` when the model never fired.
    pub event_ratio: Option<f64>,
    /// Its place in the panel (0: the centre the others are drawn around).
    pub index: usize,
    /// J on the model (one run: the model has no run noise).
    pub model_cost: f64,
    /// Share of the model's firings that moved nothing; `None` when it
    /// never fired.
    pub model_dead_zone_share: Option<f64>,
    pub model_events: u64,
    pub model_plateau_end_error_um: f64,
    pub model_run: CheckRun,
    /// Its parameters, a map by name (sorted, as result.json writes keys).
    pub params: ParamTable,
}

/// `num / den`, `None` over a zero or when not finite (a device/model
/// figure that cannot be formed).
pub fn ratio(num: f64, den: f64) -> Option<f64> {
    let r = num / den;
    (den != 0.0 && r.is_finite()).then_some(r)
}

/// What controller `index` with `params` amounted to, from its model run
/// and its device runs (at least one); a pass is a plateau-end error below
/// `e_min_um`.
pub fn controller_check(
    index: usize,
    params: ControllerParams,
    model: CheckRun,
    device: Vec<CheckRun>,
    e_min_um: f64,
) -> ControllerCheck {
    let k = device.len().max(1) as f64;
    let mean = |f: fn(&CheckRun) -> f64| device.iter().map(f).sum::<f64>() / k;
    let device_cost = mean(|r| r.cost);
    let device_events = mean(|r| r.events as f64);
    let pooled = device
        .iter()
        .fold(DeadZone::default(), |a, r| a + r.dead_zone);
    ControllerCheck {
        index,
        params: params.to_table(),
        model_cost: model.cost,
        device_cost,
        cost_ratio: ratio(device_cost, model.cost),
        model_events: model.events,
        device_events,
        event_ratio: ratio(device_events, model.events as f64),
        model_dead_zone_share: model.dead_zone.share(),
        device_dead_zone_share: pooled.share(),
        model_plateau_end_error_um: model.plateau_end_error_um,
        device_plateau_end_error_um: mean(|r| r.plateau_end_error_um),
        device_passes: device
            .iter()
            .filter(|r| r.plateau_end_error_um < e_min_um)
            .count() as u64,
        model_run: model,
        device_runs: device,
    }
}

/// The panel in a few numbers: medians over its controllers (of those with
/// the figure: see [`median`]) and the rank agreement of their costs.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct CheckSummary {
    pub controllers: usize,
    /// Spearman's rank correlation of model J and device J (mean of the
    /// repeats), ties at average ranks: 1 when the model orders the panel
    /// as the device does.
    pub cost_rank_correlation: Option<f64>,
    /// Device runs that passed (plateau-end error below e_min), all
    /// controllers together.
    pub device_passes: u64,
    /// Device runs in all (controllers x repeats).
    pub device_runs: usize,
    /// Median of device J / model J.
    pub median_cost_ratio: Option<f64>,
    pub median_device_dead_zone_share: Option<f64>,
    /// Median of device events / model events.
    pub median_event_ratio: Option<f64>,
    pub median_model_dead_zone_share: Option<f64>,
}

pub fn summarise(controllers: &[ControllerCheck]) -> CheckSummary {
    let col = |f: fn(&ControllerCheck) -> Option<f64>| -> Vec<f64> {
        controllers.iter().filter_map(f).collect()
    };
    let model: Vec<f64> = controllers.iter().map(|c| c.model_cost).collect();
    let device: Vec<f64> = controllers.iter().map(|c| c.device_cost).collect();
    CheckSummary {
        controllers: controllers.len(),
        device_runs: controllers.iter().map(|c| c.device_runs.len()).sum(),
        median_cost_ratio: median(&col(|c| c.cost_ratio)),
        median_event_ratio: median(&col(|c| c.event_ratio)),
        median_model_dead_zone_share: median(&col(|c| c.model_dead_zone_share)),
        median_device_dead_zone_share: median(&col(|c| c.device_dead_zone_share)),
        cost_rank_correlation: spearman(&model, &device),
        device_passes: controllers.iter().map(|c| c.device_passes).sum(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::LawKind;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-12
    }

    #[test]
    fn ties_share_the_average_of_their_ranks() {
        assert_eq!(
            average_ranks(&[10.0, 20.0, 20.0, 30.0]),
            vec![1.0, 2.5, 2.5, 4.0]
        );
        // by hand: sorted 1, 3, 3, 3, 7 at ranks 1, (2+3+4)/3 = 3, 3, 3, 5
        assert_eq!(
            average_ranks(&[3.0, 7.0, 3.0, 1.0, 3.0]),
            vec![3.0, 5.0, 3.0, 1.0, 3.0]
        );
        assert_eq!(
            average_ranks(&[f64::INFINITY, 1.0, f64::INFINITY]),
            vec![2.5, 1.0, 2.5]
        );
        assert!(average_ranks(&[]).is_empty());
    }

    #[test]
    fn spearman_with_ties_matches_a_hand_computed_case() {
        // ranks a = [1, 2.5, 2.5, 4], b = [1, 2, 3, 4]; centred (mean 2.5):
        // a' = [-1.5, 0, 0, 1.5], b' = [-1.5, -0.5, 0.5, 1.5];
        // sum a'b' = 4.5, sum a'^2 = 4.5, sum b'^2 = 5: rho = 4.5 / sqrt(22.5)
        let rho = spearman(&[1.0, 2.0, 2.0, 3.0], &[10.0, 20.0, 30.0, 40.0]).unwrap();
        assert!(close(rho, 4.5 / 22.5f64.sqrt()), "{rho}");
        // monotone but not linear: rank correlation 1, reversed -1
        assert!(close(
            spearman(&[1.0, 2.0, 3.0], &[1.0, 100.0, 1e4]).unwrap(),
            1.0
        ));
        assert!(close(
            spearman(&[1.0, 2.0, 3.0], &[5.0, 4.0, 0.0]).unwrap(),
            -1.0
        ));
    }

    #[test]
    fn spearman_needs_two_pairs_and_an_order_on_each_side() {
        assert_eq!(spearman(&[1.0], &[2.0]), None);
        assert_eq!(spearman(&[1.0, 1.0, 1.0], &[1.0, 2.0, 3.0]), None);
        // a NaN pair is left out: what remains is [1, 2] against [3, 4]
        let rho = spearman(&[1.0, f64::NAN, 2.0], &[3.0, 0.0, 4.0]).unwrap();
        assert!(close(rho, 1.0));
    }

    #[test]
    fn median_of_odd_and_even_counts_skips_non_finite_values() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), Some(2.0));
        assert_eq!(median(&[4.0, 1.0, 3.0, 2.0]), Some(2.5));
        assert_eq!(median(&[5.0, f64::INFINITY, 1.0, f64::NAN]), Some(3.0));
        assert_eq!(median(&[]), None);
        assert_eq!(median(&[f64::INFINITY]), None);
    }

    fn row(iteration: u64, position_um: f64, u_volts: f64) -> TraceRow {
        TraceRow {
            iteration,
            reference_um: 50.0,
            position_um,
            u_volts,
            event: u_volts != 0.0,
        }
    }

    #[test]
    fn a_firing_is_dead_when_the_next_reading_moved_less_than_the_resolution() {
        let trace = [
            row(0, 10.00, 200.0), // -> 12.00: moved
            row(1, 12.00, 50.0),  // -> 12.05: dead at 0.1
            row(2, 12.05, 0.0),   // no firing; 12.05 -> 11.00 is not counted
            row(3, 11.00, -30.0), // -> 10.95: dead (|-0.05| < 0.1)
            row(4, 10.95, -80.0), // -> 10.80: moved (0.15)
            row(5, 10.80, 90.0),  // the last row: no reading after it
        ];
        let dz = dead_zone(&trace, 0.1);
        assert_eq!(
            dz,
            DeadZone {
                firings: 4,
                dead: 2
            }
        );
        assert_eq!(dz.share(), Some(0.5));
        // a coarser resolution makes the 0.15 um move dead too
        assert_eq!(dead_zone(&trace, 0.2).dead, 3);
        assert_eq!(dead_zone(&trace[2..3], 0.1).share(), None);
        assert_eq!(dead_zone(&[], 0.1), DeadZone::default());
    }

    fn check_run(cost: f64, events: u64, end: f64, firings: u64, dead: u64) -> CheckRun {
        CheckRun {
            cost,
            events,
            iterations: 100,
            plateau_end_error_um: end,
            dead_zone: DeadZone { firings, dead },
        }
    }

    #[test]
    fn a_controller_check_averages_the_repeats_and_pools_the_dead_zone() {
        let p = ControllerParams::paper_simulated();
        let model = check_run(100.0, 10, 0.1, 10, 1);
        let device = vec![
            check_run(150.0, 20, 0.2, 20, 8),
            check_run(250.0, 40, 0.8, 40, 12),
        ];
        let c = controller_check(3, p.clone(), model, device, 0.5);
        assert_eq!((c.index, &c.params), (3, &p.to_table()));
        assert!(close(c.device_cost, 200.0));
        assert!(close(c.cost_ratio.unwrap(), 2.0));
        assert!(close(c.device_events, 30.0));
        assert!(close(c.event_ratio.unwrap(), 3.0));
        assert!(close(c.model_dead_zone_share.unwrap(), 0.1));
        // pooled: (8 + 12) / (20 + 40), not the mean of 0.4 and 0.3
        assert!(close(c.device_dead_zone_share.unwrap(), 1.0 / 3.0));
        assert!(close(c.device_plateau_end_error_um, 0.5));
        assert_eq!(c.device_passes, 1);
        assert_eq!(c.device_runs.len(), 2);
        // a model that never fired and cost nothing has no ratios
        let idle = controller_check(0, p, check_run(0.0, 0, 0.0, 0, 0), vec![model], 0.5);
        assert_eq!(
            (
                idle.cost_ratio,
                idle.event_ratio,
                idle.model_dead_zone_share
            ),
            (None, None, None)
        );
    }

    #[test]
    fn the_summary_takes_medians_over_the_panel_and_ranks_the_costs() {
        let p = ControllerParams::paper_simulated();
        let one = |i, model_cost, device_cost, dead| {
            controller_check(
                i,
                p.clone(),
                check_run(model_cost, 10, 0.1, 10, 0),
                vec![check_run(device_cost, 20, 0.1, 10, dead)],
                0.5,
            )
        };
        // device/model J: 2, 1.5, 3; the device orders the costs as the
        // model does except the last two, which swap
        let panel = [
            one(0, 100.0, 200.0, 5),
            one(1, 200.0, 300.0, 3),
            one(2, 300.0, 900.0, 4),
        ];
        let s = summarise(&panel);
        assert_eq!((s.controllers, s.device_runs, s.device_passes), (3, 3, 3));
        assert!(close(s.median_cost_ratio.unwrap(), 2.0));
        assert!(close(s.median_event_ratio.unwrap(), 2.0));
        assert_eq!(s.median_model_dead_zone_share, Some(0.0));
        assert!(close(s.median_device_dead_zone_share.unwrap(), 0.4));
        assert!(close(s.cost_rank_correlation.unwrap(), 1.0));
        let swapped = [
            one(0, 100.0, 200.0, 0),
            one(1, 200.0, 900.0, 0),
            one(2, 300.0, 300.0, 0),
        ];
        // ranks [1, 2, 3] against [1, 3, 2]: 1 - 6 * 2 / (3 * 8) = 0.5
        assert!(close(
            summarise(&swapped).cost_rank_correlation.unwrap(),
            0.5
        ));
    }

    #[test]
    fn the_panel_starts_at_the_start_and_stays_within_lambda_around_it() {
        let start = ControllerParams::paper_simulated();
        let lambda = LawKind::Paper.lambda();
        let a = panel(&start, &lambda, 0.25, 20, 7);
        assert_eq!(a.len(), 20);
        assert_eq!(a[0], start);
        let p0 = start.values();
        for p in &a[1..] {
            assert_ne!(*p, start);
            for (j, (x, &[lo, hi])) in p.values().iter().zip(&lambda).enumerate() {
                assert!(*x >= lo && *x <= hi, "{j}: {x} outside [{lo}, {hi}]");
                assert!((x - p0[j]).abs() <= 0.25 * (hi - lo) + 1e-12, "{j}: {x}");
            }
        }
        // seeded, and a smaller panel is a prefix of a larger one
        assert_eq!(panel(&start, &lambda, 0.25, 20, 7), a);
        assert_eq!(panel(&start, &lambda, 0.25, 3, 7), a[..3]);
        assert_ne!(panel(&start, &lambda, 0.25, 3, 8), a[..3]);
        // sigma_c = 0 is Lambda's lower end: clamped, never below it
        assert!(a.iter().any(|p| p.get("sigma_c") == Some(0.0)));
    }
}
