//! Position references: the paper's pulse train, steps, seeded random
//! plateaus (Fig. 13) and a CSV file.

use std::path::PathBuf;
use std::str::FromStr;

use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

/// How to build a reference; `iterations` comes separately so one spec serves
/// runs of any length.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum ReferenceSpec {
    /// Square wave: `period / 2` iterations at `low_um`, then at `high_um`.
    PulseTrain {
        low_um: f64,
        high_um: f64,
        period: usize,
    },
    /// Each level held `hold` iterations in turn, the last one to the end.
    Steps { levels_um: Vec<f64>, hold: usize },
    /// Plateaus at uniform random levels in [low, high], each held a uniform
    /// random number of iterations in [min_hold, max_hold]; the last one runs
    /// to the end and holds at least `min_hold` (unless the whole run is
    /// shorter), so every plateau gives the controller time to settle. With
    /// `small_step_share` > 0 that share of the level changes are small
    /// steps of 0.5-5 um from the previous level (reflected into the range),
    /// where a controller's integral has to do the work.
    RandomPlateaus {
        low_um: f64,
        high_um: f64,
        min_hold: usize,
        max_hold: usize,
        seed: u64,
        #[serde(default)]
        small_step_share: f64,
    },
    /// One column `reference_um`, one row per iteration.
    Csv { path: PathBuf },
}

impl ReferenceSpec {
    /// The paper's reference: a pulse train between 40 and 100 um.
    pub fn paper() -> Self {
        ReferenceSpec::PulseTrain {
            low_um: 40.0,
            high_um: 100.0,
            period: 200,
        }
    }
}

impl Default for ReferenceSpec {
    fn default() -> Self {
        Self::paper()
    }
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ReferenceError {
    #[error("reference: {0}")]
    Invalid(String),
    #[error("reference file {path} line {line}: {message}")]
    File {
        path: String,
        line: usize,
        message: String,
    },
    #[error(
        "reference value {value} um at iteration {iteration} is outside the stroke [{lo}, {hi}] um"
    )]
    OutsideStroke {
        iteration: usize,
        value: f64,
        lo: f64,
        hi: f64,
    },
}

/// Parses the CLI form: `pulse:LOW,HIGH,PERIOD`, `steps:HOLD:L1,L2,...`,
/// `random:LOW,HIGH,MIN_HOLD,MAX_HOLD,SEED[,SMALL_STEP_SHARE]`, `csv:PATH`.
impl FromStr for ReferenceSpec {
    type Err = ReferenceError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let bad = |m: String| ReferenceError::Invalid(m);
        let (kind, rest) = s.split_once(':').ok_or_else(|| {
            bad(format!(
                "{s:?}: expected KIND:ARGS (pulse:, steps:, random:, csv:)"
            ))
        })?;
        let nums = |text: &str, n: usize, what: &str| -> Result<Vec<f64>, ReferenceError> {
            let v: Result<Vec<f64>, _> = text.split(',').map(|t| t.trim().parse::<f64>()).collect();
            let v = v.map_err(|_| bad(format!("{s:?}: {what} must be numbers")))?;
            if n > 0 && v.len() != n {
                return Err(bad(format!("{s:?}: expected {n} values ({what})")));
            }
            Ok(v)
        };
        let count = |v: f64, field: &str| -> Result<usize, ReferenceError> {
            if v.is_finite() && v >= 1.0 && v.fract() == 0.0 {
                Ok(v as usize)
            } else {
                Err(bad(format!("{s:?}: {field} must be a positive integer")))
            }
        };
        let spec = match kind {
            "pulse" => {
                let v = nums(rest, 3, "low,high,period")?;
                ReferenceSpec::PulseTrain {
                    low_um: v[0],
                    high_um: v[1],
                    period: count(v[2], "period")?,
                }
            }
            "steps" => {
                let (hold, levels) = rest
                    .split_once(':')
                    .ok_or_else(|| bad(format!("{s:?}: expected steps:HOLD:L1,L2,...")))?;
                let hold = count(nums(hold, 1, "hold")?[0], "hold")?;
                ReferenceSpec::Steps {
                    levels_um: nums(levels, 0, "levels")?,
                    hold,
                }
            }
            "random" => {
                // an optional sixth value: the share of small steps
                let (rest, small_step_share) = if rest.split(',').count() == 6 {
                    let (head, share) = rest.rsplit_once(',').expect("six values");
                    let share = share.trim().parse::<f64>().map_err(|_| {
                        bad(format!(
                            "{s:?}: small-step share must be a number in [0, 1]"
                        ))
                    })?;
                    (head, share)
                } else {
                    (rest, 0.0)
                };
                let (head, seed) = rest.rsplit_once(',').ok_or_else(|| {
                    bad(format!(
                        "{s:?}: expected random:LOW,HIGH,MIN_HOLD,MAX_HOLD,SEED[,SMALL_STEP_SHARE]"
                    ))
                })?;
                let v = nums(head, 4, "low,high,min_hold,max_hold")?;
                let seed = seed
                    .trim()
                    .parse::<u64>()
                    .map_err(|_| bad(format!("{s:?}: seed must be a non-negative integer")))?;
                ReferenceSpec::RandomPlateaus {
                    low_um: v[0],
                    high_um: v[1],
                    min_hold: count(v[2], "min_hold")?,
                    max_hold: count(v[3], "max_hold")?,
                    seed,
                    small_step_share,
                }
            }
            "csv" => ReferenceSpec::Csv {
                path: PathBuf::from(rest),
            },
            other => {
                return Err(bad(format!(
                    "unknown reference kind {other:?} (pulse, steps, random, csv)"
                )));
            }
        };
        spec.validate()?;
        Ok(spec)
    }
}

/// The CLI's form (`pulse:LOW,HIGH,PERIOD`, ...), which [`FromStr`] reads
/// back; a random reference without small steps leaves the share out.
impl std::fmt::Display for ReferenceSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ReferenceSpec::PulseTrain {
                low_um,
                high_um,
                period,
            } => write!(f, "pulse:{low_um},{high_um},{period}"),
            ReferenceSpec::Steps { levels_um, hold } => {
                let levels: Vec<String> = levels_um.iter().map(f64::to_string).collect();
                write!(f, "steps:{hold}:{}", levels.join(","))
            }
            ReferenceSpec::RandomPlateaus {
                low_um,
                high_um,
                min_hold,
                max_hold,
                seed,
                small_step_share,
            } => {
                write!(f, "random:{low_um},{high_um},{min_hold},{max_hold},{seed}")?;
                if *small_step_share > 0.0 {
                    write!(f, ",{small_step_share}")?;
                }
                Ok(())
            }
            ReferenceSpec::Csv { path } => write!(f, "csv:{}", path.display()),
        }
    }
}

impl ReferenceSpec {
    pub fn validate(&self) -> Result<(), ReferenceError> {
        let bad = |m: &str| Err(ReferenceError::Invalid(m.to_string()));
        let finite = |v: f64| v.is_finite();
        match self {
            ReferenceSpec::PulseTrain {
                low_um,
                high_um,
                period,
            } => {
                if !finite(*low_um) || !finite(*high_um) {
                    return bad("pulse_train low_um and high_um must be finite");
                }
                if *period < 2 {
                    return bad("pulse_train period must be at least 2 iterations");
                }
            }
            ReferenceSpec::Steps { levels_um, hold } => {
                if levels_um.is_empty() {
                    return bad("steps levels_um must not be empty");
                }
                if levels_um.iter().any(|v| !finite(*v)) {
                    return bad("steps levels_um must be finite");
                }
                if *hold == 0 {
                    return bad("steps hold must be at least 1 iteration");
                }
            }
            ReferenceSpec::RandomPlateaus {
                low_um,
                high_um,
                min_hold,
                max_hold,
                small_step_share,
                ..
            } => {
                if !finite(*low_um) || !finite(*high_um) || low_um > high_um {
                    return bad("random_plateaus needs finite low_um <= high_um");
                }
                if !(0.0..=1.0).contains(small_step_share) {
                    return bad("random_plateaus small_step_share must be in [0, 1]");
                }
                if *min_hold == 0 || min_hold > max_hold {
                    return bad("random_plateaus needs 1 <= min_hold <= max_hold");
                }
            }
            ReferenceSpec::Csv { .. } => {}
        }
        Ok(())
    }
}

/// `x` folded back into [lo, hi] (once, then clamped: steps are far smaller
/// than any range they are drawn in).
fn reflect(x: f64, lo: f64, hi: f64) -> f64 {
    let y = if x < lo {
        2.0 * lo - x
    } else if x > hi {
        2.0 * hi - x
    } else {
        x
    };
    y.clamp(lo, hi)
}

/// A reference sampled at every control iteration.
#[derive(Clone, Debug, PartialEq)]
pub struct Reference {
    values_um: Vec<f64>,
}

impl Reference {
    pub fn from_values(values_um: Vec<f64>) -> Result<Self, ReferenceError> {
        if values_um.is_empty() {
            return Err(ReferenceError::Invalid(
                "reference has no iterations".into(),
            ));
        }
        if let Some((i, v)) = values_um.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(ReferenceError::Invalid(format!(
                "value {v} at iteration {i} is not finite"
            )));
        }
        Ok(Reference { values_um })
    }

    pub fn build(spec: &ReferenceSpec, iterations: usize) -> Result<Self, ReferenceError> {
        spec.validate()?;
        if iterations == 0 {
            return Err(ReferenceError::Invalid(
                "iterations must be at least 1".into(),
            ));
        }
        let values = match spec {
            ReferenceSpec::PulseTrain {
                low_um,
                high_um,
                period,
            } => (0..iterations)
                .map(|n| {
                    if (n % period) < period / 2 {
                        *low_um
                    } else {
                        *high_um
                    }
                })
                .collect(),
            ReferenceSpec::Steps { levels_um, hold } => (0..iterations)
                .map(|n| levels_um[(n / hold).min(levels_um.len() - 1)])
                .collect(),
            ReferenceSpec::RandomPlateaus {
                low_um,
                high_um,
                min_hold,
                max_hold,
                seed,
                small_step_share,
            } => {
                let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(*seed);
                let mut v: Vec<f64> = Vec::with_capacity(iterations);
                while v.len() < iterations {
                    // The coin is drawn only when small steps are asked for,
                    // so references without them keep their stream.
                    let small = *small_step_share > 0.0
                        && !v.is_empty()
                        && rng.random::<f64>() < *small_step_share;
                    let level = if small {
                        let prev = *v.last().expect("not empty");
                        let step = rng.random_range(0.5..=5.0);
                        let up = rng.random::<bool>();
                        reflect(prev + if up { step } else { -step }, *low_um, *high_um)
                    } else {
                        rng.random_range(*low_um..=*high_um)
                    };
                    let hold = rng.random_range(*min_hold..=*max_hold);
                    // A plateau that would leave less than `min_hold` to the
                    // run's end takes the rest: a last plateau cut to a few
                    // iterations is no plateau, and its "end" error would
                    // score the run's end, not how the controller settles.
                    let rest = iterations - v.len();
                    let hold = if rest < hold + min_hold { rest } else { hold };
                    v.extend(std::iter::repeat_n(level, hold));
                }
                v
            }
            ReferenceSpec::Csv { path } => {
                let all = read_reference_csv(path)?;
                if all.len() < iterations {
                    return Err(ReferenceError::File {
                        path: path.display().to_string(),
                        line: all.len() + 1,
                        message: format!(
                            "file has {} rows, {iterations} iterations asked",
                            all.len()
                        ),
                    });
                }
                all[..iterations].to_vec()
            }
        };
        Self::from_values(values)
    }

    pub fn values_um(&self) -> &[f64] {
        &self.values_um
    }

    pub fn len(&self) -> usize {
        self.values_um.len()
    }

    pub fn is_empty(&self) -> bool {
        self.values_um.is_empty()
    }

    /// Indices of the last iteration of every plateau (where the next value
    /// differs, and the final iteration).
    pub fn plateau_ends(&self) -> Vec<usize> {
        let v = &self.values_um;
        let mut ends: Vec<usize> = (0..v.len().saturating_sub(1))
            .filter(|&i| v[i] != v[i + 1])
            .collect();
        ends.push(v.len() - 1);
        ends
    }

    /// Refuses references the actuator cannot reach.
    pub fn check_within(&self, lo: f64, hi: f64) -> Result<(), ReferenceError> {
        match self
            .values_um
            .iter()
            .enumerate()
            .find(|(_, v)| **v < lo || **v > hi)
        {
            Some((iteration, &value)) => Err(ReferenceError::OutsideStroke {
                iteration,
                value,
                lo,
                hi,
            }),
            None => Ok(()),
        }
    }
}

fn read_reference_csv(path: &std::path::Path) -> Result<Vec<f64>, ReferenceError> {
    let p = path.display().to_string();
    let err = |line: usize, message: String| ReferenceError::File {
        path: p.clone(),
        line,
        message,
    };
    let text = std::fs::read_to_string(path).map_err(|e| err(0, e.to_string()))?;
    let mut lines = text.lines();
    match lines.next().map(str::trim) {
        Some("reference_um") => {}
        other => {
            return Err(err(
                1,
                format!("header must be reference_um, found {other:?}"),
            ));
        }
    }
    let mut out = Vec::new();
    for (i, line) in lines.enumerate() {
        let line_no = i + 2;
        let t = line.trim();
        if t.is_empty() {
            continue;
        }
        let v: f64 = t
            .parse()
            .map_err(|_| err(line_no, format!("not a number: {t:?}")))?;
        if !v.is_finite() {
            return Err(err(line_no, format!("not finite: {t:?}")));
        }
        out.push(v);
    }
    if out.is_empty() {
        return Err(err(2, "no rows".into()));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cli_form_reads_back_as_the_same_reference() {
        for text in [
            "pulse:40,100,200",
            "steps:50:40,60.5,100",
            "random:30,110,20,80,7",
            "random:30,110,20,80,7,0.5",
            "csv:refs/r.csv",
        ] {
            let spec: ReferenceSpec = text.parse().unwrap();
            assert_eq!(spec.to_string(), text);
            assert_eq!(spec.to_string().parse::<ReferenceSpec>().unwrap(), spec);
        }
    }

    #[test]
    fn pulse_train_alternates_low_then_high() {
        let r = Reference::build(&ReferenceSpec::paper(), 400).unwrap();
        assert_eq!(r.values_um()[0], 40.0);
        assert_eq!(r.values_um()[99], 40.0);
        assert_eq!(r.values_um()[100], 100.0);
        assert_eq!(r.values_um()[200], 40.0);
        assert_eq!(r.plateau_ends(), vec![99, 199, 299, 399]);
    }

    #[test]
    fn cli_forms_parse_and_bad_ones_are_named() {
        assert_eq!(
            "pulse:40,100,200".parse::<ReferenceSpec>().unwrap(),
            ReferenceSpec::paper()
        );
        let steps: ReferenceSpec = "steps:10:40,80".parse().unwrap();
        let r = Reference::build(&steps, 30).unwrap();
        assert_eq!(r.values_um()[9], 40.0);
        assert_eq!(r.values_um()[29], 80.0);
        assert!(
            "pulse:40,100"
                .parse::<ReferenceSpec>()
                .unwrap_err()
                .to_string()
                .contains("expected 3")
        );
        assert!(
            "sine:1"
                .parse::<ReferenceSpec>()
                .unwrap_err()
                .to_string()
                .contains("unknown reference kind")
        );
        assert!("pulse:40,nan,200".parse::<ReferenceSpec>().is_err());
    }

    #[test]
    fn random_plateaus_are_seeded() {
        let spec: ReferenceSpec = "random:40,100,20,60,7".parse().unwrap();
        let a = Reference::build(&spec, 500).unwrap();
        let b = Reference::build(&spec, 500).unwrap();
        assert_eq!(a, b);
        assert!(a.values_um().iter().all(|v| (40.0..=100.0).contains(v)));
        assert!(a.plateau_ends().len() > 5);
        let other: ReferenceSpec = "random:40,100,20,60,8".parse().unwrap();
        assert_ne!(Reference::build(&other, 500).unwrap(), a);
    }

    #[test]
    fn every_random_plateau_holds_at_least_min_hold_the_last_one_too() {
        for seed in 0..200u64 {
            for iterations in [137usize, 500, 1000] {
                let spec = ReferenceSpec::RandomPlateaus {
                    low_um: 40.0,
                    high_um: 100.0,
                    min_hold: 20,
                    max_hold: 60,
                    seed,
                    small_step_share: 0.5,
                };
                let r = Reference::build(&spec, iterations).unwrap();
                assert_eq!(r.len(), iterations);
                let mut start = 0;
                for end in r.plateau_ends() {
                    let len = end + 1 - start;
                    assert!(
                        len >= 20,
                        "seed {seed}, {iterations} iterations: plateau {start}..={end} holds {len}"
                    );
                    start = end + 1;
                }
                assert_eq!(start, iterations, "the plateaus cover the run");
            }
        }
        // a run shorter than min_hold is one plateau
        let spec: ReferenceSpec = "random:40,100,50,60,3".parse().unwrap();
        assert_eq!(
            Reference::build(&spec, 30).unwrap().plateau_ends(),
            vec![29]
        );
    }

    #[test]
    fn a_small_step_share_keeps_steps_small_and_no_share_keeps_the_old_stream() {
        let plain: ReferenceSpec = "random:40,100,20,60,7".parse().unwrap();
        let zero: ReferenceSpec = "random:40,100,20,60,7,0".parse().unwrap();
        assert_eq!(plain, zero);
        let all: ReferenceSpec = "random:40,100,20,60,7,1".parse().unwrap();
        let r = Reference::build(&all, 2000).unwrap();
        let steps: Vec<f64> = r
            .values_um()
            .windows(2)
            .map(|w| (w[1] - w[0]).abs())
            .filter(|d| *d > 0.0)
            .collect();
        assert!(steps.len() > 20);
        // every change a small step (a reflection at the range's edge can
        // only shorten one)
        assert!(steps.iter().all(|d| *d <= 5.0 + 1e-9), "{steps:?}");
        assert!(r.values_um().iter().all(|v| (40.0..=100.0).contains(v)));
        for bad in ["random:40,100,20,60,7,1.5", "random:40,100,20,60,7,x"] {
            assert!(bad.parse::<ReferenceSpec>().is_err(), "{bad}");
        }
    }

    #[test]
    fn csv_reference_reads_rows_and_names_bad_lines() {
        let dir = tempdir();
        let good = dir.join("r.csv");
        std::fs::write(&good, "reference_um\n40\n41\n42\n").unwrap();
        let r = Reference::build(&ReferenceSpec::Csv { path: good.clone() }, 3).unwrap();
        assert_eq!(r.values_um(), &[40.0, 41.0, 42.0]);
        let short = Reference::build(&ReferenceSpec::Csv { path: good }, 4).unwrap_err();
        assert!(short.to_string().contains("3 rows"), "{short}");
        let bad = dir.join("bad.csv");
        std::fs::write(&bad, "reference_um\n40\nx\n").unwrap();
        let e = Reference::build(&ReferenceSpec::Csv { path: bad }, 2)
            .unwrap_err()
            .to_string();
        assert!(e.contains("line 3"), "{e}");
    }

    #[test]
    fn outside_stroke_names_the_iteration() {
        let r = Reference::build(&"steps:5:40,200".parse().unwrap(), 10).unwrap();
        let e = r.check_within(0.0, 150.0).unwrap_err().to_string();
        assert!(e.contains("iteration 5") && e.contains("200"), "{e}");
    }

    fn tempdir() -> PathBuf {
        let d = std::env::temp_dir().join(format!(
            "twintune-ref-{}-{:?}",
            std::process::id(),
            std::thread::current().id()
        ));
        std::fs::create_dir_all(&d).unwrap();
        d
    }
}
