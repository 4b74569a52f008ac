//! Adaptive collection: how many pulses the rig fires for the surrogate.
//!
//! Every pulse is rig time (about 3 s on a real actuator), and a model's
//! held-out error stops improving long before the paper's 13,000 pulses on
//! most crystals. So the collection goes in chunks: collect `chunk` more
//! pulses, train on everything so far, and measure what the new chunk
//! bought: the worker trains the last checkpoint's model again and
//! compares both on the newest held-out tail, which neither saw, block by
//! block (a paired comparison, so the held-out data's own variation cancels).
//! The collection stops once that gain is less than twice its standard
//! error: more data of the same kind no longer makes a measurably better
//! model. `collect.samples` is the cap. When the gain is negative the
//! worker returns the earlier model: it did better on data neither saw.

pub use twintune_campaign::LearningPoint;

/// The first checkpoint: one chunk, or everything when `chunk` is 0 (off).
pub fn first_target(chunk: u64, cap: u64) -> u64 {
    if chunk == 0 { cap } else { chunk.min(cap) }
}

/// The next checkpoint after the curve so far, or `None` to stop here and
/// keep the model of the last point.
pub fn next_target(curve: &[LearningPoint], chunk: u64, cap: u64) -> Option<u64> {
    let last = curve.last()?;
    if chunk == 0 || last.samples >= cap {
        return None;
    }
    if let [.., prev, last] = curve {
        // the paired gain; without one (its comparison failed) the two
        // checkpoints' own errors, each with its own uncertainty
        let (gain, se) = match (last.gain_pct, last.gain_se_pct) {
            (Some(g), Some(se)) => (g, se),
            _ => (
                prev.free_run_error_pct - last.free_run_error_pct,
                (prev.free_run_error_se_pct.powi(2) + last.free_run_error_se_pct.powi(2)).sqrt(),
            ),
        };
        // A NaN anywhere stops too: nothing says more data would help.
        if gain.is_nan() || se.is_nan() || gain < 2.0 * se {
            return None;
        }
    }
    Some((last.samples + chunk).min(cap))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn point(samples: u64, err: f64, se: f64) -> LearningPoint {
        LearningPoint {
            samples,
            free_run_error_pct: err,
            free_run_error_se_pct: se,
            gain_pct: None,
            gain_se_pct: None,
            kept_earlier: false,
        }
    }

    /// Runs the rule on a synthetic curve err(n), se(n) to the end; returns
    /// the checkpoints it collected at.
    fn run(chunk: u64, cap: u64, err: impl Fn(u64) -> f64, se: impl Fn(u64) -> f64) -> Vec<u64> {
        let mut curve = Vec::new();
        let mut n = first_target(chunk, cap);
        loop {
            curve.push(point(n, err(n), se(n)));
            match next_target(&curve, chunk, cap) {
                Some(next) => {
                    assert!(next > n && next <= cap, "moves on and respects the cap");
                    n = next;
                }
                None => return curve.iter().map(|p| p.samples).collect(),
            }
        }
    }

    #[test]
    fn stops_once_a_chunk_no_longer_improves_the_error_beyond_its_noise() {
        // A power-law learning curve with a floor: 2 % + 6 % * (1000 / n)^1.5,
        // its standard error shrinking with the held-out data, like 1/sqrt(n).
        let err = |n: u64| 2.0 + 6.0 * (1000.0 / n as f64).powf(1.5);
        let se = |n: u64| 0.3 * (1000.0 / n as f64).sqrt();
        let at = run(1000, 13_000, err, se);
        // gains: 1000->2000 3.88 (2 se 0.73), 2000->3000 0.97 (0.55),
        // 3000->4000 0.41 (0.46: stop)
        assert_eq!(at, [1000, 2000, 3000, 4000]);
    }

    #[test]
    fn respects_the_cap_and_a_flat_start_stops_at_the_second_point() {
        // always improving a lot: collects up to the cap, never past it
        let at = run(1000, 3500, |n| 100.0 / n as f64 * 1000.0, |_| 0.0);
        assert_eq!(at, [1000, 2000, 3000, 3500]);
        // no improvement at all: one chunk more to see it, then stop
        assert_eq!(run(1000, 13_000, |_| 5.0, |_| 0.1), [1000, 2000]);
        // chunk 0: the whole cap at once, no checkpoints
        assert_eq!(run(0, 13_000, |_| 5.0, |_| 0.1), [13_000]);
        // a chunk above the cap is clamped to it
        assert_eq!(first_target(20_000, 13_000), 13_000);
    }

    #[test]
    fn the_paired_gain_decides_when_there_is_one() {
        // the two errors differ by 1.0 (noisy, unpaired: 2 se = 2.8, stop),
        // but paired on the same blocks the gain is 0.8 +- 0.1: go on
        let mut curve = vec![point(1000, 6.0, 1.0), point(2000, 5.0, 1.0)];
        assert_eq!(next_target(&curve, 1000, 13_000), None);
        curve[1].gain_pct = Some(0.8);
        curve[1].gain_se_pct = Some(0.1);
        assert_eq!(next_target(&curve, 1000, 13_000), Some(3000));
        // a paired gain within its noise stops
        curve[1].gain_pct = Some(0.15);
        assert_eq!(next_target(&curve, 1000, 13_000), None);
    }

    #[test]
    fn a_worse_or_undefined_error_stops() {
        let curve = [point(1000, 4.0, 0.1), point(2000, 4.5, 0.1)];
        assert_eq!(next_target(&curve, 1000, 13_000), None);
        let curve = [point(1000, 4.0, 0.1), point(2000, f64::NAN, 0.1)];
        assert_eq!(next_target(&curve, 1000, 13_000), None);
        assert_eq!(next_target(&[], 1000, 13_000), None);
    }
}
