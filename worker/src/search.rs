//! The search half of a sim-to-real round: random-walk chains on the model
//! just trained (on the rig's closed-loop traces too), in a box around the
//! rig's incumbent. Every chain's step is evaluated in one batched closed
//! loop, so a round costs `budget` batches of `chains` runs; a run stops
//! once it can no longer beat its chain's incumbent (the same walk).

use twintune_control::{
    Constraints, ControllerParams, LoopConfig, Reference, ReferenceSpec, RobustConfig, Scenario,
    evaluate,
};
use twintune_optim::{Bounds, Evaluation, RandomWalk, RandomWalkConfig, Shrink};
use twintune_proto::pb;

use crate::eval::PlantSource;

/// Each chain's best on `model` (scored as the simulated phase scores, by
/// `twintune_control::evaluate`), cheapest first.
pub fn search(
    model: &PlantSource,
    s: &pb::RefineSearch,
) -> Result<Vec<pb::SearchCandidate>, String> {
    if s.chains == 0 || s.budget == 0 {
        return Err("search needs at least one chain and one evaluation".into());
    }
    let spec: ReferenceSpec = s
        .reference
        .clone()
        .ok_or("search has no reference")?
        .try_into()
        .map_err(|e: twintune_campaign::SpecError| e.to_string())?;
    let reference = Reference::build(&spec, s.iterations as usize).map_err(|e| e.to_string())?;
    let cfg: LoopConfig = s
        .r#loop
        .clone()
        .ok_or("search has no loop config")?
        .try_into()
        .map_err(|e: twintune_campaign::SpecError| e.to_string())?;
    // the box is over the parameters of the law the search runs
    let law = cfg.law.kind;
    let bounds = Bounds::new(s.lower.clone(), s.upper.clone(), &law.param_names())
        .map_err(|e| format!("search box: {e}"))?;
    let center: Vec<f64> = s
        .center
        .iter()
        .enumerate()
        .map(|(i, x)| bounds.clip(i, *x))
        .collect();
    let rw = RandomWalkConfig {
        budget: s.budget,
        step_scale: s.step_scale,
        patience: None,
        shrink: Some(Shrink {
            after: (s.budget / 10).max(5),
            factor: 0.5,
            min_scale: (s.step_scale / 16.0).max(1e-6),
        }),
        proposals_per_step: 1,
        prune: true,
    };
    // the reference alone: one scenario from the model's start state
    let single = [Scenario {
        reference,
        plant_seed: 0,
        preamble_volts: Vec::new(),
    }];
    let mut chains = RandomWalk::chains(&rw, &bounds, Some(center), s.seed, s.chains)
        .map_err(|e| format!("search chains: {e}"))?;
    loop {
        let asks: Vec<(usize, twintune_optim::Candidate)> = chains
            .iter_mut()
            .enumerate()
            .filter(|(_, c)| !c.is_done())
            .flat_map(|(i, c)| c.ask().into_iter().map(move |a| (i, a)))
            .collect();
        if asks.is_empty() {
            break;
        }
        let params = asks
            .iter()
            .map(|(_, a)| ControllerParams::new(law, a.params.clone()).map_err(|e| e.to_string()))
            .collect::<Result<Vec<_>, _>>()?;
        // a fresh plant per step (every run starts from the model's start
        // state), on one thread: the worker runs a search per job
        let limits: Vec<_> = asks.iter().map(|(i, _)| chains[*i].prune_bound()).collect();
        // unconstrained: the chains rank by cost alone
        let metrics = evaluate(
            model,
            &params,
            &limits,
            &single,
            &RobustConfig::single(),
            &cfg,
            &Constraints::none(),
            1,
        )
        .map_err(|e| e.to_string())?;
        for ((i, a), (m, _)) in asks.iter().zip(metrics) {
            chains[*i].tell(&[Evaluation::new(a.id, m.cost)]);
        }
    }
    let mut out: Vec<pb::SearchCandidate> = chains
        .iter()
        .filter_map(|c| c.best())
        .filter(|(_, cost)| cost.is_finite())
        .map(|(params, cost)| pb::SearchCandidate { params, cost })
        .collect();
    out.sort_by(|a, b| a.cost.total_cmp(&b.cost));
    Ok(out)
}
