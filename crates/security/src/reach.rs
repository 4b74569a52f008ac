//! How a client keeps reaching the coordinator: the coordinators it may
//! talk to (an active one and standbys, tried in turn) and the delay before
//! the next try.

use std::time::Duration;

use crate::SecurityError;

/// Delays for reconnects and retries: doubling from `min` to `max`, each
/// plus a random jitter of up to its own length, so that many clients cut
/// off at once do not come back in lockstep.
#[derive(Debug)]
pub struct Backoff {
    min: Duration,
    max: Duration,
    delays: backon::ExponentialBackoff,
}

impl Backoff {
    pub fn new(min: Duration, max: Duration) -> Backoff {
        Backoff {
            min,
            max,
            delays: Self::build(min, max),
        }
    }

    fn build(min: Duration, max: Duration) -> backon::ExponentialBackoff {
        use backon::BackoffBuilder;
        backon::ExponentialBuilder::new()
            .with_min_delay(min)
            .with_max_delay(max)
            .with_jitter()
            .without_max_times()
            .build()
    }

    /// The delay before the next try.
    pub fn next_delay(&mut self) -> Duration {
        // Never exhausted without a max count; `max` is a safe fallback.
        self.delays.next().unwrap_or(self.max)
    }

    /// Back to the shortest delay (after a try that got through).
    pub fn reset(&mut self) {
        self.delays = Self::build(self.min, self.max);
    }
}

/// The coordinator URLs a client may use, from a comma-separated list
/// (`http://a:50051,http://b:50051`): the active coordinator serves, a
/// standby answers UNAVAILABLE, so a client moves on to the next one.
#[derive(Clone, Debug)]
pub struct Coordinators {
    urls: Vec<String>,
    next: usize,
}

impl Coordinators {
    pub fn parse(list: &str) -> Result<Coordinators, SecurityError> {
        let urls: Vec<String> = list
            .split(',')
            .map(str::trim)
            .filter(|u| !u.is_empty())
            .map(str::to_string)
            .collect();
        if urls.is_empty() {
            return Err(SecurityError::Url {
                url: list.to_string(),
                message: "no coordinator address given".into(),
            });
        }
        Ok(Coordinators { urls, next: 0 })
    }

    pub fn urls(&self) -> &[String] {
        &self.urls
    }

    /// The URL to try now; each call moves on to the next one, round the
    /// list.
    pub fn next_url(&mut self) -> &str {
        let i = self.next % self.urls.len();
        self.next = i + 1;
        &self.urls[i]
    }

    /// The URL the last [`Self::next_url`] gave, to try it again first (it
    /// served until the connection dropped).
    pub fn stay(&mut self) {
        self.next = self.next.saturating_sub(1);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn delays_double_with_jitter_within_their_bounds_and_reset() {
        let min = Duration::from_millis(50);
        let max = Duration::from_secs(2);
        let mut b = Backoff::new(min, max);
        let first: Vec<Duration> = (0..12).map(|_| b.next_delay()).collect();
        for (i, d) in first.iter().enumerate() {
            let base = (min * 2u32.pow(i as u32)).min(max);
            // jitter adds up to the base delay itself
            assert!(
                *d >= base && *d <= base * 2,
                "try {i}: {d:?} outside [{base:?}, 2x]"
            );
        }
        b.reset();
        let d = b.next_delay();
        assert!(d >= min && d <= min * 2, "{d:?}");
        // Two clients cut off together do not retry in lockstep.
        let mut other = Backoff::new(min, max);
        let theirs: Vec<Duration> = (0..12).map(|_| other.next_delay()).collect();
        assert_ne!(first, theirs, "no jitter");
    }

    #[test]
    fn coordinators_are_tried_in_turn_and_a_serving_one_again_first() {
        let mut c = Coordinators::parse("http://a:1, http://b:2,").unwrap();
        assert_eq!(c.urls(), ["http://a:1", "http://b:2"]);
        assert_eq!(c.next_url(), "http://a:1");
        assert_eq!(c.next_url(), "http://b:2");
        c.stay();
        assert_eq!(c.next_url(), "http://b:2");
        assert_eq!(c.next_url(), "http://a:1");
        let e = Coordinators::parse(" , ").unwrap_err().to_string();
        assert!(e.contains("no coordinator address"), "{e}");
    }
}
