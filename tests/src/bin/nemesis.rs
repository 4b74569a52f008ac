//! `nemesis`: seeded schedules of overlapping faults over a whole twintune
//! cluster, and a checker that reads the history they left
//! (RELIABILITY.md, "Faults at random"). Run through `scripts/nemesis.sh`.

use clap::Parser;
use std::path::PathBuf;
use std::process::ExitCode;
use twintune_tests::nemesis::{self, Mutant, Options, schedule::FaultKind};

#[derive(Parser)]
#[command(
    about = "Seeded schedules of overlapping faults over a twintune cluster, checked by history"
)]
struct Args {
    /// Seed of the first schedule (schedule i runs with seed + i) [default: drawn from the clock].
    #[arg(long)]
    seed: Option<u64>,
    /// Schedules to run, each on a fresh cluster.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..))]
    schedules: u32,
    /// Start no schedule after this many minutes.
    #[arg(long, value_parser = minutes, allow_hyphen_values = true)]
    minutes: Option<f64>,
    /// Fault kinds to draw from, comma-separated [default: all].
    #[arg(long, value_delimiter = ',', value_parser = fault)]
    faults: Vec<FaultKind>,
    /// Faults land within this many seconds of the submission.
    #[arg(long, default_value_t = 25, value_parser = clap::value_parser!(u64).range(1..))]
    window_s: u64,
    /// At least this many faults per schedule.
    #[arg(long, default_value_t = 8, value_parser = clap::value_parser!(u64).range(1..))]
    min_faults: u64,
    /// Where schedules' logs go (a failed schedule's stay).
    #[arg(long, default_value = "target/nemesis")]
    out: PathBuf,
    /// Keep every schedule's logs.
    #[arg(long)]
    keep: bool,
    /// A deliberate break the checker must catch: apply-twice, lose-evaluation, fire-after-estop, fire-beyond-limit.
    #[arg(long, value_parser = mutant)]
    mutant: Option<Mutant>,
}

fn minutes(s: &str) -> Result<f64, String> {
    let m: f64 = s
        .parse()
        .map_err(|_| format!("\"{s}\" is not a number of minutes"))?;
    if !(m.is_finite() && m > 0.0) {
        return Err(format!("must be finite and > 0, got {s}"));
    }
    Ok(m)
}

fn fault(s: &str) -> Result<FaultKind, String> {
    s.parse()
}

fn mutant(s: &str) -> Result<Mutant, String> {
    s.parse()
}

fn main() -> ExitCode {
    let args = Args::parse();
    let seed = args.seed.unwrap_or_else(|| {
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos() as u64 % 1_000_000_007)
            .unwrap_or(1)
    });
    let kinds = if args.faults.is_empty() {
        FaultKind::ALL.to_vec()
    } else {
        args.faults.clone()
    };
    let opts = Options {
        seed,
        schedules: args.schedules,
        minutes: args.minutes,
        kinds,
        window_ms: args.window_s * 1000,
        min_faults: args.min_faults as usize,
        out: args.out.clone(),
        keep: args.keep,
        mutant: args.mutant,
    };
    eprintln!(
        "nemesis: {} schedules from seed {seed}, logs under {}",
        opts.schedules,
        opts.out.display()
    );
    match nemesis::run(&opts, |l| eprintln!("{l}")) {
        Ok(summary) => {
            println!("{}", summary.line());
            let [collect, trial, other] = summary.agent_kills;
            eprintln!(
                "agent kills: {collect} mid-collection, {trial} mid-trial, {other} elsewhere; operator resets of a held rig: {}",
                summary.operator_resets
            );
            match summary.failed.first() {
                None => ExitCode::SUCCESS,
                Some((s, what)) => {
                    eprintln!(
                        "schedule {s} failed: {what}; its logs are in {}; rerun it with --seed {s} --schedules 1",
                        opts.out.join(format!("schedule-{s}")).display()
                    );
                    ExitCode::from(1)
                }
            }
        }
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(1)
        }
    }
}
