//! `twintune optimize`: the paper's simulation-based optimisation in one
//! process, every chain's candidates gathered into one batch per round and
//! simulated on all cores through the batched closed loop.

use std::path::{Path, PathBuf};

use anyhow::Context;
use serde::{Deserialize, Serialize};
use twintune_campaign::{BoundsTable, ParamBounds};
use twintune_control::{
    Constraints, ControllerParams, LoopConfig, ParamTable, Reference, RobustConfig, Scenario,
    evaluate,
};
use twintune_optim::{
    Candidate, Evaluation, Ga, GaConfig, Optimizer, RandomWalk, RandomWalkConfig, Score,
};

use crate::exit::{InputContext, input_error};
use crate::local::build_reference;
use crate::plant::{PlantArgs, PlantSource};

#[derive(clap::Args)]
pub struct OptimizeArgs {
    #[command(flatten)]
    pub plant: PlantArgs,
    /// rw (Monte Carlo random walk, eq. 4) or ga (BLX-alpha genetic algorithm).
    #[arg(long, value_parser = ["rw", "ga"])]
    pub algo: String,
    /// Independent random-walk chains, or GA populations.
    #[arg(long)]
    pub chains: Option<u32>,
    /// Evaluations per chain or population.
    #[arg(long)]
    pub budget: Option<u64>,
    /// Optimisation settings (TOML, see examples/optimize.toml).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Worker threads for the simulations [default: all cores].
    #[arg(long)]
    pub threads: Option<usize>,
    #[arg(long)]
    pub json: bool,
    /// Per-evaluation history: evaluation,chain,cost,best_cost,pruned,<params>
    /// (Fig. 7, Fig. 8); a pruned run's cost is partial.
    #[arg(long, value_name = "FILE.csv")]
    pub history: Option<PathBuf>,
}

/// The optimisation settings; every field has the paper's default, and
/// P[0] and Lambda the law's.
#[derive(Clone, Debug, Serialize)]
pub struct OptimizeConfig {
    pub iterations: usize,
    pub reference: String,
    pub chains: u32,
    /// The manual P[0]: chain 0 starts here, the others spread over Lambda.
    pub start: ControllerParams,
    /// Lambda: [min, max] per parameter of the law.
    pub bounds: ParamBounds,
    #[serde(rename = "loop")]
    pub loop_config: LoopConfig,
    pub random_walk: RandomWalkConfig,
    pub ga: GaConfig,
}

/// [`OptimizeConfig`] as written: P[0] and Lambda are tables by name,
/// checked against the law of `[loop]`.
#[derive(Deserialize)]
#[serde(default, deny_unknown_fields)]
struct OptimizeFile {
    iterations: usize,
    reference: String,
    chains: u32,
    start: Option<ParamTable>,
    bounds: Option<BoundsTable>,
    #[serde(rename = "loop")]
    loop_config: LoopConfig,
    random_walk: RandomWalkConfig,
    ga: GaConfig,
}

impl Default for OptimizeFile {
    fn default() -> Self {
        OptimizeFile {
            iterations: 1000,
            reference: "pulse:40,100,200".into(),
            chains: 4,
            start: None,
            bounds: None,
            loop_config: LoopConfig::default(),
            random_walk: RandomWalkConfig::default(),
            ga: GaConfig::default(),
        }
    }
}

impl OptimizeFile {
    fn resolve(self) -> Result<OptimizeConfig, twintune_campaign::SpecError> {
        let law = self.loop_config.law.kind;
        Ok(OptimizeConfig {
            iterations: self.iterations,
            reference: self.reference,
            chains: self.chains,
            start: match &self.start {
                Some(t) => twintune_campaign::start_of(law, t)?,
                None => law.start(),
            },
            bounds: match &self.bounds {
                Some(t) => ParamBounds::from_table(law, t)?,
                None => ParamBounds::default_for(law),
            },
            loop_config: self.loop_config,
            random_walk: self.random_walk,
            ga: self.ga,
        })
    }
}

impl Default for OptimizeConfig {
    fn default() -> Self {
        OptimizeFile::default()
            .resolve()
            .expect("the law's own P[0] and Lambda")
    }
}

pub fn read_config(path: Option<&Path>) -> anyhow::Result<OptimizeConfig> {
    let Some(path) = path else {
        return Ok(OptimizeConfig::default());
    };
    let what = || format!("optimize config {}", path.display());
    let text = std::fs::read_to_string(path).input(what())?;
    let file: OptimizeFile = toml::from_str(&text).input(what())?;
    file.resolve().input(what())
}

#[derive(Serialize)]
struct ChainResult {
    chain: u32,
    best_cost: f64,
    evaluations: u64,
    failed_evaluations: u64,
    /// Runs stopped once they could no longer beat the chain's incumbent.
    pruned_evaluations: u64,
    best_params: Option<ControllerParams>,
}

#[derive(Serialize)]
struct OptimizeOutput {
    algo: String,
    plant: String,
    best_cost: f64,
    best_params: ControllerParams,
    initial_cost: f64,
    evaluations: u64,
    failed_evaluations: u64,
    pruned_evaluations: u64,
    seconds: f64,
    chains: Vec<ChainResult>,
}

/// Simulates every candidate in `cands` on up to `threads` threads, each a
/// batched plant of its share (`twintune_control::evaluate`, the workers'
/// evaluation too). Candidate `i` stops once it can no longer rank before
/// `limits[i]` (an empty `limits`: none stops); its cost is then partial and
/// it comes back marked `true`.
pub fn evaluate_batch(
    source: &PlantSource,
    cands: &[ControllerParams],
    limits: &[Option<Score>],
    reference: &Reference,
    cfg: &LoopConfig,
    seed: u64,
    threads: usize,
) -> anyhow::Result<Vec<(f64, bool)>> {
    // The reference alone, from the plant's start: one scenario, which on
    // any plant is the plain closed loop.
    let single = [Scenario {
        reference: reference.clone(),
        plant_seed: seed,
        preamble_volts: Vec::new(),
    }];
    let m = evaluate(
        source,
        cands,
        limits,
        &single,
        &RobustConfig::single(),
        cfg,
        &Constraints::none(),
        threads,
    )?;
    Ok(m.iter().map(|(m, pruned)| (m.cost, *pruned)).collect())
}

pub fn optimize(args: OptimizeArgs) -> anyhow::Result<i32> {
    let mut cfg = read_config(args.config.as_deref())?;
    if let Some(n) = args.chains {
        cfg.chains = n;
    }
    if let Some(b) = args.budget {
        cfg.random_walk.budget = b;
        cfg.ga.budget = b;
    }
    if cfg.chains == 0 {
        return Err(input_error("chains must be at least 1"));
    }
    cfg.loop_config.validate().input("optimize config [loop]")?;
    cfg.bounds.validate().input("optimize config")?;
    let bounds = cfg.bounds.to_bounds().input("optimize config")?;
    let law = cfg.loop_config.law.kind;
    let source = args.plant.resolve()?;
    let reference = build_reference(&cfg.reference, cfg.iterations, &source)?;
    let threads = args
        .threads
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    let start = cfg.start.values().to_vec();
    let mut opts: Vec<Optimizer> = (0..cfg.chains)
        .map(|c| -> anyhow::Result<Optimizer> {
            Ok(match args.algo.as_str() {
                "rw" => {
                    // chain 0 from the manual P[0], the others spread over Lambda
                    let s = (c == 0).then(|| start.clone());
                    Optimizer::RandomWalk(RandomWalk::new(
                        cfg.random_walk.clone(),
                        bounds.clone(),
                        s,
                        args.seed,
                        c,
                    )?)
                }
                _ => Optimizer::Ga(Ga::new(
                    cfg.ga.clone(),
                    bounds.clone(),
                    Some(start.clone()),
                    args.seed,
                    c,
                )?),
            })
        })
        .collect::<anyhow::Result<_>>()
        .input("optimize config")?;

    let started = std::time::Instant::now();
    let initial_cost = evaluate_batch(
        &source,
        std::slice::from_ref(&cfg.start),
        &[],
        &reference,
        &cfg.loop_config,
        args.seed,
        1,
    )?[0]
        .0;
    let total: u64 = opts.iter().map(|o| o.budget()).sum();
    let bar = indicatif::ProgressBar::new(total).with_style(
        indicatif::ProgressStyle::with_template(
            "optimize {bar:40} {pos}/{len} evals {per_sec} best J {msg} eta {eta}",
        )
        .expect("valid template"),
    );
    if args.json {
        bar.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    let mut history = String::new();
    if args.history.is_some() {
        history.push_str("evaluation,chain,cost,best_cost,pruned");
        for n in law.param_names() {
            history.push(',');
            history.push_str(n);
        }
        history.push('\n');
    }
    let mut evaluation = 0u64;
    let mut pruned_count = vec![0u64; opts.len()];
    let mut best_overall = f64::INFINITY;
    loop {
        let asked: Vec<(usize, Vec<Candidate>)> = opts
            .iter_mut()
            .enumerate()
            .filter(|(_, o)| !o.is_done())
            .map(|(i, o)| (i, o.ask()))
            .collect();
        let flat: Vec<(usize, &Candidate)> = asked
            .iter()
            .flat_map(|(i, c)| c.iter().map(move |c| (*i, c)))
            .collect();
        if flat.is_empty() {
            break;
        }
        let params: Vec<ControllerParams> = flat
            .iter()
            .map(|(_, c)| ControllerParams::new(law, c.params.clone()))
            .collect::<Result<_, _>>()
            .context("an optimiser proposed parameters outside the law's limits")?;
        // a walk's proposal that reaches its incumbent's cost is rejected
        // whatever it goes on to cost (these chains rank by cost alone)
        let limits: Vec<Option<Score>> = flat.iter().map(|(i, _)| opts[*i].prune_bound()).collect();
        let costs = evaluate_batch(
            &source,
            &params,
            &limits,
            &reference,
            &cfg.loop_config,
            args.seed,
            threads,
        )
        .context("simulating a batch of candidates")?;
        for ((i, cand), (cost, pruned)) in flat.iter().zip(&costs) {
            opts[*i].tell(&[Evaluation::new(cand.id, *cost)]);
            evaluation += 1;
            pruned_count[*i] += *pruned as u64;
            if cost.is_finite() && *cost < best_overall {
                best_overall = *cost;
            }
            if args.history.is_some() {
                let chain_best = opts[*i].best().map_or(f64::INFINITY, |b| b.1);
                let pruned = *pruned as u8;
                history.push_str(&format!("{evaluation},{i},{cost},{chain_best},{pruned}"));
                for p in &cand.params {
                    history.push_str(&format!(",{p}"));
                }
                history.push('\n');
            }
        }
        bar.inc(costs.len() as u64);
        bar.set_message(format!("{best_overall:.0}"));
    }
    bar.finish_and_clear();
    if let Some(path) = &args.history {
        twintune_control::write_atomic(path, history.as_bytes())
            .with_context(|| format!("writing history {}", path.display()))?;
    }
    let chains: Vec<ChainResult> = opts
        .iter()
        .enumerate()
        .map(|(c, o)| {
            let best = o.best();
            ChainResult {
                chain: c as u32,
                best_cost: best.as_ref().map_or(f64::INFINITY, |b| b.1),
                evaluations: o.evaluations(),
                failed_evaluations: o.failed_evaluations(),
                pruned_evaluations: pruned_count[c],
                best_params: best.and_then(|b| ControllerParams::new(law, b.0).ok()),
            }
        })
        .collect();
    let best = chains
        .iter()
        .filter(|c| c.best_params.is_some())
        .min_by(|a, b| a.best_cost.total_cmp(&b.best_cost))
        .ok_or_else(|| anyhow::anyhow!("no chain produced a finite cost"))?;
    let out = OptimizeOutput {
        algo: args.algo.clone(),
        plant: source.describe(),
        best_cost: best.best_cost,
        best_params: best.best_params.clone().expect("filtered"),
        initial_cost,
        evaluations: chains.iter().map(|c| c.evaluations).sum(),
        failed_evaluations: chains.iter().map(|c| c.failed_evaluations).sum(),
        pruned_evaluations: chains.iter().map(|c| c.pruned_evaluations).sum(),
        seconds: started.elapsed().as_secs_f64(),
        chains,
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        println!("algorithm      {}", out.algo);
        println!("initial J      {:.1} (P[0])", out.initial_cost);
        println!("best J         {:.1}", out.best_cost);
        println!(
            "evaluations    {} ({} failed, {} stopped early) in {:.1} s",
            out.evaluations, out.failed_evaluations, out.pruned_evaluations, out.seconds
        );
        println!(
            "best params    {}",
            toml::to_string(&out.best_params)?.replace('\n', " ")
        );
    }
    Ok(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn example() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../examples/optimize.toml")
    }

    #[test]
    fn the_example_config_holds_the_defaults() {
        let read = read_config(Some(&example())).expect("examples/optimize.toml reads");
        assert_eq!(
            serde_json::to_value(&read).unwrap(),
            serde_json::to_value(OptimizeConfig::default()).unwrap(),
            "examples/optimize.toml says it holds every default"
        );
    }

    #[test]
    fn an_unknown_field_is_refused_naming_the_file_and_the_field() {
        let path = std::env::temp_dir().join(format!(
            "twintune-optimize-unknown-{}.toml",
            std::process::id()
        ));
        std::fs::write(&path, "iterations = 10\nchainz = 3\n").unwrap();
        let err = read_config(Some(&path)).expect_err("an unknown field is refused");
        std::fs::remove_file(&path).ok();
        let msg = format!("{err:#}");
        assert!(msg.contains(&path.display().to_string()), "{msg}");
        assert!(msg.contains("chainz"), "{msg}");
    }
}
