//! One batch, evaluated: the candidates of each campaign run as one batched
//! closed loop on that campaign's plant.

use twintune_control::{
    ControllerParams, LoopConfig, Reference, ReferenceSpec, evaluate, scenarios,
};
use twintune_optim::Score;
use twintune_proto::{metrics_to_pb, pb};

/// The plant of one campaign (the one source `twintune optimize` scores on
/// too), ready to instantiate at any batch size.
pub use twintune_plants::SimPlant as PlantSource;

fn failed(task: u64, error: String) -> pb::CandidateResult {
    pb::CandidateResult {
        task,
        cost: f64::NAN,
        metrics: None,
        error,
        pruned: false,
        members: 0,
    }
}

/// Results for every task of `batch`; `sources[i]` is the plant of
/// `batch.contexts[i]` (or why it could not be had).
pub fn evaluate_batch(
    batch: &pb::Batch,
    sources: &[Result<PlantSource, String>],
) -> Vec<pb::CandidateResult> {
    let mut out = Vec::with_capacity(batch.tasks.len());
    for (ci, ctx) in batch.contexts.iter().enumerate() {
        let tasks: Vec<&pb::EvalTask> = batch
            .tasks
            .iter()
            .filter(|t| t.context as usize == ci)
            .collect();
        if tasks.is_empty() {
            continue;
        }
        match run_group(ctx, sources.get(ci), &tasks) {
            Ok(mut r) => out.append(&mut r),
            Err(e) => out.extend(tasks.iter().map(|t| failed(t.task, e.clone()))),
        }
    }
    // Tasks pointing at no context.
    for t in &batch.tasks {
        if t.context as usize >= batch.contexts.len() {
            out.push(failed(
                t.task,
                format!("task {} names missing context {}", t.task, t.context),
            ));
        }
    }
    out
}

fn run_group(
    ctx: &pb::EvalContext,
    source: Option<&Result<PlantSource, String>>,
    tasks: &[&pb::EvalTask],
) -> Result<Vec<pb::CandidateResult>, String> {
    let source = source
        .ok_or("no plant for context")?
        .as_ref()
        .map_err(|e| e.clone())?;
    let spec: ReferenceSpec = ctx
        .reference
        .clone()
        .ok_or("context has no reference")?
        .try_into()
        .map_err(|e: twintune_campaign::SpecError| e.to_string())?;
    let reference = Reference::build(&spec, ctx.iterations as usize).map_err(|e| e.to_string())?;
    let cfg: LoopConfig = ctx
        .r#loop
        .clone()
        .ok_or("context has no loop config")?
        .try_into()
        .map_err(|e: twintune_campaign::SpecError| e.to_string())?;
    let robust = twintune_proto::context_robust(ctx)?;
    let constraints = twintune_proto::context_constraints(ctx)?;
    // Invalid parameter vectors fail alone; the rest run together.
    let mut out = Vec::new();
    let mut good: Vec<(u64, ControllerParams, Option<Score>)> = Vec::new();
    for t in tasks {
        match ControllerParams::new(cfg.law.kind, t.params.clone()) {
            Ok(p) => good.push((t.task, p, t.prune.map(Score::from))),
            Err(e) => out.push(failed(t.task, e.to_string())),
        }
    }
    if good.is_empty() {
        return Ok(out);
    }
    let params: Vec<ControllerParams> = good.iter().map(|g| g.1.clone()).collect();
    let limits: Vec<Option<Score>> = good.iter().map(|g| g.2).collect();
    let runs = scenarios(&reference, ctx.seed, &robust, cfg.law.vmax_volts);
    // Split over the worker's cores, so it uses them even while the
    // coordinator has one batch out at a time (tune's optimise phase ran on
    // one of two cores before).
    let threads = cores();
    let metrics = evaluate(
        source,
        &params,
        &limits,
        &runs,
        &robust,
        &cfg,
        &constraints,
        threads,
    )
    .map_err(|e| e.to_string())?;
    for ((task, _, _), (m, pruned)) in good.iter().zip(metrics) {
        out.push(pb::CandidateResult {
            task: *task,
            cost: m.cost,
            metrics: Some(metrics_to_pb(&m)),
            error: String::new(),
            pruned,
            // the metrics pool every member's runs: the coordinator's
            // check of the cost against them must know how many
            members: twintune_control::PlantFactory::members(source) as u32,
        });
    }
    Ok(out)
}

/// The machine's cores, read once: `available_parallelism` reads the
/// cgroup's quota files, too slow to repeat for every batch.
fn cores() -> usize {
    static CORES: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
    *CORES.get_or_init(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;
    use twintune_control::BatchPlant;
    use twintune_control::evaluate::MIN_CHUNK;
    use twintune_control::{RobustConfig, RunMetrics, Scenario};
    use twintune_crystal::{CrystalBatch, CrystalParams};
    use twintune_surrogate::{ModelSet, SurrogatePlant};

    fn batch(params: Vec<Vec<f64>>) -> pb::Batch {
        let crystal = std::fs::read_to_string(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../examples/crystal.toml"
        ))
        .unwrap();
        pb::Batch {
            batch_id: "b".into(),
            deadline_unix_ms: 0,
            contexts: vec![pb::EvalContext {
                campaign_id: "c".into(),
                plant: Some(pb::PlantSpec {
                    plant: Some(pb::plant_spec::Plant::CrystalToml(crystal)),
                }),
                reference: Some(pb::ReferenceSpec {
                    kind: Some(pb::reference_spec::Kind::PulseTrain(pb::PulseTrain {
                        low_um: 40.0,
                        high_um: 100.0,
                        period: 20,
                    })),
                }),
                iterations: 40,
                r#loop: Some((&LoopConfig::default()).into()),
                seed: 1,
                robust_json: String::new(),
                constraints_json: String::new(),
            }],
            tasks: params
                .into_iter()
                .enumerate()
                .map(|(i, params)| pb::EvalTask {
                    context: 0,
                    task: i as u64,
                    params,
                    prune: None,
                })
                .collect(),
            trace_context: Default::default(),
            lease_epoch: 0,
        }
    }

    fn sources(b: &pb::Batch) -> Vec<Result<PlantSource, String>> {
        b.contexts
            .iter()
            .map(
                |c| match c.plant.as_ref().unwrap().plant.as_ref().unwrap() {
                    pb::plant_spec::Plant::CrystalToml(t) => Ok(PlantSource::Crystal(
                        CrystalParams::from_toml_str(t, "t").unwrap(),
                    )),
                    _ => unreachable!(),
                },
            )
            .collect()
    }

    #[test]
    fn every_task_gets_a_finite_cost_and_metrics() {
        let p = ControllerParams::paper_simulated().values().to_vec();
        let b = batch(vec![p.clone(), p]);
        let r = evaluate_batch(&b, &sources(&b));
        assert_eq!(r.len(), 2);
        for x in &r {
            assert!(x.error.is_empty(), "{}", x.error);
            assert!(x.cost.is_finite() && x.cost > 0.0);
            assert_eq!(x.metrics.unwrap().iterations, 40);
        }
    }

    #[test]
    fn bad_parameter_vector_fails_alone() {
        let p = ControllerParams::paper_simulated().values().to_vec();
        let b = batch(vec![p, vec![1.0; 3]]);
        let r = evaluate_batch(&b, &sources(&b));
        let bad = r.iter().find(|x| x.task == 1).unwrap();
        assert!(bad.error.contains("8"), "{}", bad.error);
        assert!(r.iter().find(|x| x.task == 0).unwrap().error.is_empty());
    }

    #[test]
    fn missing_plant_fails_every_task_of_its_context() {
        let p = ControllerParams::paper_simulated().values().to_vec();
        let b = batch(vec![p.clone(), p]);
        let r = evaluate_batch(&b, &[Err("model m: download: not found".into())]);
        assert_eq!(r.len(), 2);
        assert!(r.iter().all(|x| x.error.contains("not found")));
    }

    /// The crystal and the reference of `batch`'s context, to run by hand.
    fn plant_and_reference(b: &pb::Batch) -> (CrystalParams, Reference) {
        let crystal = match sources(b).remove(0).unwrap() {
            PlantSource::Crystal(c) => c,
            _ => unreachable!(),
        };
        let spec = ReferenceSpec::PulseTrain {
            low_um: 40.0,
            high_um: 100.0,
            period: 20,
        };
        (crystal, Reference::build(&spec, 40).unwrap())
    }

    fn robust(s: u32) -> RobustConfig {
        RobustConfig {
            scenarios: s,
            preamble: 5,
            ..RobustConfig::default()
        }
    }

    #[test]
    fn an_empty_robust_section_scores_the_campaign_run_alone() {
        let p = ControllerParams::paper_simulated();
        let b = batch(vec![p.values().to_vec()]);
        let r = evaluate_batch(&b, &sources(&b));
        let (crystal, reference) = plant_and_reference(&b);
        let mut plant = CrystalBatch::new(&crystal, 1, 1);
        let want =
            twintune_control::run_closed_loop(&mut plant, &[p], &reference, &LoopConfig::default())
                .unwrap();
        assert_eq!(r[0].cost, want[0].cost);
    }

    /// Each scenario by hand: its own plant, its preamble pulsed, then the
    /// closed loop for the one candidate `params`.
    fn by_hand(
        runs: &[Scenario],
        params: &ControllerParams,
        plant: &mut dyn FnMut(&Scenario) -> Box<dyn BatchPlant>,
    ) -> Vec<RunMetrics> {
        runs.iter()
            .map(|sc| {
                let mut plant = plant(sc);
                let mut y = [0.0];
                for &v in &sc.preamble_volts {
                    plant.step(&[Some(v)], &mut y).unwrap();
                }
                twintune_control::run_closed_loop(
                    plant.as_mut(),
                    std::slice::from_ref(params),
                    &sc.reference,
                    &LoopConfig::default(),
                )
                .unwrap()[0]
            })
            .collect()
    }

    #[test]
    fn a_robust_context_aggregates_its_scenarios() {
        let p = ControllerParams::paper_simulated();
        let other = ControllerParams::new(
            twintune_control::LawKind::Paper,
            vec![40.0, 40.0, 4.0, 4.0, 40.0, 40.0, 1.0, 1.0],
        )
        .unwrap();
        let mut b = batch(vec![p.values().to_vec(), other.values().to_vec()]);
        let cfg = RobustConfig {
            aggregate: twintune_control::Aggregate::Worst,
            ..robust(3)
        };
        b.contexts[0].robust_json = twintune_proto::robust_json(&cfg);
        let r = evaluate_batch(&b, &sources(&b));
        let (crystal, reference) = plant_and_reference(&b);
        // by hand: each scenario alone, one candidate at a time
        let runs = scenarios(&reference, 1, &cfg, LoopConfig::default().law.vmax_volts);
        assert_eq!(runs.len(), 3);
        for (lane, params) in [p, other].into_iter().enumerate() {
            let costs: Vec<f64> = by_hand(&runs, &params, &mut |sc| {
                Box::new(CrystalBatch::new(&crystal, sc.plant_seed, 1))
            })
            .iter()
            .map(|m| m.cost)
            .collect();
            let worst = costs.iter().cloned().fold(f64::MIN, f64::max);
            let got = r.iter().find(|x| x.task == lane as u64).unwrap();
            assert_eq!(got.cost, worst, "lane {lane}: {costs:?}");
            assert_eq!(got.metrics.unwrap().iterations, 120);
            // the scenarios differ, or robust scoring would be a no-op
            assert!(costs.iter().any(|c| *c != costs[0]), "{costs:?}");
        }
    }

    #[test]
    fn a_surrogate_runs_its_scenarios_fused_with_each_scenarios_metrics_bitwise() {
        use twintune_surrogate::{TrainConfig, toy, train};
        let cfg = TrainConfig {
            epochs: 2,
            batch_size: 4,
            seq_len: 8,
            patience: 5,
            sensor: true,
            ..TrainConfig::default()
        };
        // rests in the data: the model reads through a sensor, whose noise
        // each scenario's lanes draw from that scenario's seed
        let set = Arc::new(ModelSet::single(
            train(&toy::dataset_with_rests(300, 1, 0.06), &cfg, |_| {}).unwrap(),
        ));
        let model = set.members()[0].clone();
        assert!(model.normalisation().reading.is_some());
        // Ten candidates: more than MIN_CHUNK per thread, so the batch is
        // split over the pool (where it has more than one thread).
        let candidates: Vec<ControllerParams> = (0..10)
            .map(|k| {
                let g = 0.5 + 0.6 * k as f64;
                ControllerParams::new(
                    twintune_control::LawKind::Paper,
                    vec![g, 10.0 * g, g, 4.0, 0.2, 0.2, 0.0, 0.0],
                )
                .unwrap()
            })
            .collect();
        assert!(candidates.len() > 2 * MIN_CHUNK);
        let mut b = batch(candidates.iter().map(|p| p.values().to_vec()).collect());
        let robust = robust(4);
        b.contexts[0].robust_json = twintune_proto::robust_json(&robust);
        let r = evaluate_batch(&b, &[Ok(PlantSource::Model(set.clone()))]);
        let (_, reference) = plant_and_reference(&b);
        let runs = scenarios(&reference, 1, &robust, LoopConfig::default().law.vmax_volts);
        for (lane, params) in candidates.into_iter().enumerate() {
            // by hand: each scenario on its own plant, one candidate at a time
            let per = by_hand(&runs, &params, &mut |sc| {
                Box::new(SurrogatePlant::with_seed(&model, 1, sc.plant_seed).unwrap())
            });
            let want = twintune_control::robust::combine(&per, &robust);
            let got = r.iter().find(|x| x.task == lane as u64).unwrap();
            assert!(got.error.is_empty(), "{}", got.error);
            assert_eq!(got.cost, want.cost, "lane {lane}");
            assert_eq!(got.metrics.unwrap(), metrics_to_pb(&want), "lane {lane}");
            assert!(
                per.iter().any(|m| m.cost != per[0].cost),
                "lane {lane}: scenarios alike"
            );
            assert!(!got.pruned);
        }
        // A feasible bound on every other candidate at half its cost: those
        // stop at or above it, the rest come back as they were, bitwise.
        let whole = r.clone();
        for t in b.tasks.iter_mut().filter(|t| t.task % 2 == 0) {
            let j = whole.iter().find(|x| x.task == t.task).unwrap().cost;
            t.prune = Some(pb::PruneBound {
                cost: j / 2.0,
                violation: 0.0,
            });
        }
        let pruned = evaluate_batch(&b, &[Ok(PlantSource::Model(set.clone()))]);
        for t in &b.tasks {
            let got = pruned.iter().find(|x| x.task == t.task).unwrap();
            let want = whole.iter().find(|x| x.task == t.task).unwrap();
            match t.prune {
                Some(bound) => {
                    assert!(got.pruned, "task {}", t.task);
                    assert!(
                        got.cost >= bound.cost && got.cost <= want.cost,
                        "task {}",
                        t.task
                    );
                    let (g, w) = (got.metrics.unwrap(), want.metrics.unwrap());
                    assert!(g.iterations < w.iterations, "task {}", t.task);
                }
                None => assert_eq!(got, want, "task {}", t.task),
            }
        }
    }

    #[test]
    fn an_ensemble_scores_each_candidate_over_every_member_and_scenario() {
        use twintune_surrogate::{TrainConfig, toy, train};
        let members: Vec<_> = (0..2)
            .map(|seed| {
                let cfg = TrainConfig {
                    epochs: 2,
                    batch_size: 4,
                    seq_len: 8,
                    seed,
                    sensor: true,
                    ..TrainConfig::default()
                };
                train(&toy::dataset_with_rests(300, 1, 0.06), &cfg, |_| {}).unwrap()
            })
            .collect();
        let set = Arc::new(ModelSet::ensemble(members).unwrap());
        let candidates: Vec<ControllerParams> = (0..6)
            .map(|k| {
                let g = 0.5 + 0.8 * k as f64;
                ControllerParams::new(
                    twintune_control::LawKind::Paper,
                    vec![g, 10.0 * g, g, 4.0, 0.2, 0.2, 0.0, 0.0],
                )
                .unwrap()
            })
            .collect();
        let mut b = batch(candidates.iter().map(|p| p.values().to_vec()).collect());
        let robust = robust(2);
        b.contexts[0].robust_json = twintune_proto::robust_json(&robust);
        let r = evaluate_batch(&b, &[Ok(PlantSource::Model(set.clone()))]);
        let (_, reference) = plant_and_reference(&b);
        let runs = scenarios(&reference, 1, &robust, LoopConfig::default().law.vmax_volts);
        for (lane, params) in candidates.into_iter().enumerate() {
            // by hand: every scenario on each member, alone; the members
            // are more scenarios of one aggregate
            let per: Vec<RunMetrics> = set
                .members()
                .iter()
                .flat_map(|m| {
                    by_hand(&runs, &params, &mut |sc| {
                        Box::new(SurrogatePlant::with_seed(m, 1, sc.plant_seed).unwrap())
                    })
                })
                .collect();
            let want = twintune_control::robust::combine(&per, &robust);
            let got = r.iter().find(|x| x.task == lane as u64).unwrap();
            assert!(got.error.is_empty(), "{}", got.error);
            assert_eq!(
                got.members, 2,
                "the coordinator checks the cost over 2 x 2 runs"
            );
            assert!(
                (got.cost - want.cost).abs() <= 1e-9 * want.cost.abs().max(1.0),
                "lane {lane}: {} vs {}",
                got.cost,
                want.cost
            );
            // the members disagree, or the test could not tell them apart
            assert!(
                per[..runs.len()]
                    .iter()
                    .zip(&per[runs.len()..])
                    .any(|(a, b)| a.cost != b.cost),
                "lane {lane}: members alike"
            );
        }
    }

    #[test]
    fn a_bad_robust_section_fails_its_tasks_naming_the_field() {
        let p = ControllerParams::paper_simulated().values().to_vec();
        let mut b = batch(vec![p]);
        b.contexts[0].robust_json = twintune_proto::robust_json(&robust(0));
        let r = evaluate_batch(&b, &sources(&b));
        assert!(r[0].error.contains("robust.scenarios"), "{}", r[0].error);
    }
}
