//! The simulated evaluations: candidates gathered across campaigns into
//! batches, leases with deadlines, and each result applied exactly once.

use std::collections::{BTreeMap, HashMap, HashSet};
use std::time::Instant;
use twintune_campaign::{EvalBatch, EvalContext, EvalResult, EvalTask, Measured};
use twintune_control::Aggregate;
use twintune_optim::{CandidateId, Evaluation, Score};
use twintune_store::{CampaignCommit, CampaignState, Commit, HistoryEntry};

use super::campaign::Campaign;
use super::{Applied, BatchEntry, ConnId, Core, Task, now_ms};

impl Core {
    pub fn insert(&mut self, c: Campaign) {
        self.campaigns.insert(c.record.id.clone(), c);
    }

    /// Number of batches leased and not yet answered.
    pub fn leased(&self) -> usize {
        self.batches.values().filter(|b| b.lease.is_some()).count()
    }

    /// A batch for connection `conn`, or None when there is no work (or the
    /// coordinator is draining).
    pub fn lease(&mut self, conn: ConnId, now: Instant) -> Option<EvalBatch> {
        if self.draining {
            return None;
        }
        while let Some(id) = self.requeued.pop_front() {
            let Some(entry) = self.batches.get_mut(&id) else {
                continue;
            };
            if entry.lease.is_some() {
                continue;
            }
            let campaigns = &self.campaigns;
            entry
                .tasks
                .retain(|t| campaigns.get(&t.campaign).is_some_and(|c| c.simulating()));
            if entry.tasks.is_empty() {
                self.batches.remove(&id);
                continue;
            }
            entry.lease = Some((conn, now + self.lease));
            return Some(self.wire(&id));
        }
        let mut tasks: Vec<Task> = Vec::new();
        let ids: Vec<String> = self.campaigns.keys().cloned().collect();
        if ids.is_empty() {
            return None;
        }
        let start = self.cursor % ids.len();
        self.cursor = self.cursor.wrapping_add(1);
        'outer: for k in 0..ids.len() {
            let c = self
                .campaigns
                .get_mut(&ids[(start + k) % ids.len()])
                .expect("listed");
            if !c.simulating() {
                continue;
            }
            for (oi, o) in c.optimizers.iter_mut().enumerate() {
                if o.is_done() {
                    continue;
                }
                for cand in o.ask() {
                    if tasks.len() >= self.batch_size {
                        break 'outer;
                    }
                    if c.inflight.insert((oi, cand.id)) {
                        tasks.push(Task {
                            campaign: c.record.id.clone(),
                            optimizer: oi,
                            candidate: cand,
                        });
                    }
                }
            }
        }
        if tasks.is_empty() {
            return None;
        }
        let id = format!("{}-{}", self.epoch, self.next_batch);
        self.next_batch += 1;
        self.batches.insert(
            id.clone(),
            BatchEntry {
                tasks,
                lease: Some((conn, now + self.lease)),
            },
        );
        Some(self.wire(&id))
    }

    fn wire(&self, id: &str) -> EvalBatch {
        let entry = &self.batches[id];
        let mut contexts: Vec<EvalContext> = Vec::new();
        let mut index: HashMap<&str, u32> = HashMap::new();
        let mut trace_context = BTreeMap::new();
        let tasks = entry
            .tasks
            .iter()
            .enumerate()
            .map(|(i, t)| {
                let ctx = *index.entry(t.campaign.as_str()).or_insert_with(|| {
                    let c = &self.campaigns[&t.campaign];
                    if trace_context.is_empty() {
                        trace_context = c.record.trace_context.clone();
                    }
                    contexts.push(c.context.clone());
                    (contexts.len() - 1) as u32
                });
                // A walk's proposal that can no longer rank before its
                // incumbent is rejected whatever it goes on to do: the worker
                // may stop it there (most of a walk's proposals).
                let prune = self.campaigns[&t.campaign].optimizers[t.optimizer].prune_bound();
                EvalTask {
                    context: ctx,
                    task: i as u64,
                    params: t.candidate.params.clone(),
                    prune,
                }
            })
            .collect();
        let deadline = entry
            .lease
            .map(|(_, d)| d.saturating_duration_since(Instant::now()))
            .unwrap_or_default();
        EvalBatch {
            id: id.to_string(),
            deadline_unix_ms: now_ms() + deadline.as_millis() as u64,
            contexts,
            tasks,
            trace_context,
        }
    }

    /// Requeues every batch whose lease is past its deadline; returns their ids.
    pub fn expire(&mut self, now: Instant) -> Vec<String> {
        let mut out = Vec::new();
        for (id, b) in self.batches.iter_mut() {
            if b.lease.is_some_and(|(_, d)| d <= now) {
                b.lease = None;
                out.push(id.clone());
            }
        }
        out.sort();
        self.requeued.extend(out.iter().cloned());
        out
    }

    /// Requeues the batches leased to a connection that went away.
    pub fn release(&mut self, conn: ConnId) -> Vec<String> {
        let mut out = Vec::new();
        for (id, b) in self.batches.iter_mut() {
            if b.lease.is_some_and(|(c, _)| c == conn) {
                b.lease = None;
                out.push(id.clone());
            }
        }
        out.sort();
        // In front: these were handed out first.
        for id in out.iter().rev() {
            self.requeued.push_front(id.clone());
        }
        out
    }

    /// Applies the results of batch `id`, exactly once: an unknown batch id (a
    /// duplicate, or a late answer to a batch that was already answered by
    /// another worker) changes nothing, and so does a candidate its optimiser
    /// no longer waits for.
    pub fn complete(&mut self, id: &str, results: &[EvalResult]) -> Applied {
        let mut out = Applied::default();
        let Some(entry) = self.batches.remove(id) else {
            out.ignored = results.len();
            return out;
        };
        for t in &entry.tasks {
            if let Some(c) = self.campaigns.get_mut(&t.campaign) {
                c.inflight.remove(&(t.optimizer, t.candidate.id));
            }
        }
        // (campaign, optimizer) -> evaluations, in task order.
        let mut groups: BTreeMap<(String, usize), Vec<(&Task, Outcome)>> = BTreeMap::new();
        let mut seen: HashSet<u64> = HashSet::new();
        for r in results {
            let Some(t) = entry.tasks.get(r.task as usize) else {
                out.ignored += 1;
                continue;
            };
            if !seen.insert(r.task) {
                out.ignored += 1;
                continue;
            }
            let judged = match (self.campaigns.get(&t.campaign), &r.outcome) {
                (Some(c), Ok(m)) if plausible_cost(m, &c.spec) => {
                    Some(outcome(m, &c.spec)).filter(|o| plausible_prune(o, c, t.optimizer))
                }
                _ => None,
            };
            let score = match judged {
                Some(o) => o,
                None => Outcome {
                    cost: f64::NAN,
                    violation: 0.0,
                    event_ratio: f64::NAN,
                    plateau_end_error_um: f64::NAN,
                    pruned: false,
                },
            };
            groups
                .entry((t.campaign.clone(), t.optimizer))
                .or_default()
                .push((t, score));
        }
        let mut commits: BTreeMap<String, CampaignCommit> = BTreeMap::new();
        for ((cid, oi), evals) in groups {
            let Some(c) = self.campaigns.get_mut(&cid) else {
                out.ignored += evals.len();
                continue;
            };
            if !c.running() {
                out.ignored += evals.len();
                continue;
            }
            let name = c.spec.optimizer_name(oi);
            let o = &mut c.optimizers[oi];
            let pending: HashSet<CandidateId> = o.ask().into_iter().map(|p| p.id).collect();
            // the optimiser's best as it ranks them (feasible first)
            let mut best = o.best_score().map_or(
                Score {
                    cost: f64::INFINITY,
                    violation: f64::INFINITY,
                },
                |b| b.1,
            );
            let mut history = Vec::new();
            let mut wire = Vec::new();
            for (t, r) in &evals {
                if !pending.contains(&t.candidate.id)
                    || wire.iter().any(|e: &Evaluation| e.id == t.candidate.id)
                {
                    out.ignored += 1;
                    continue;
                }
                let score = Score {
                    cost: r.cost,
                    violation: r.violation,
                };
                if r.cost.is_finite() && r.violation.is_finite() && score.better_than(&best) {
                    best = score;
                }
                wire.push(Evaluation::constrained(t.candidate.id, r.cost, r.violation));
                history.push((name.clone(), *r, best.cost, t.candidate.params.clone()));
            }
            let outcome = o.tell(&wire);
            out.applied += outcome.applied;
            out.ignored += outcome.ignored;
            let state = o.to_json();
            let cc = commits
                .entry(cid.clone())
                .or_insert_with(|| CampaignCommit {
                    id: cid.clone(),
                    record: None,
                    optimizers: vec![],
                    applied: 0,
                    failed: 0,
                    history: vec![],
                    trials: vec![],
                    samples: vec![],
                    drop_samples: false,
                });
            cc.optimizers.push((oi, state));
            for (optimizer, r, best_cost, params) in history {
                // a NaN violation fails the evaluation in the optimiser too
                let failed = !(r.cost.is_finite() && r.violation.is_finite());
                let cost = if failed { f64::NAN } else { r.cost };
                cc.history.push(HistoryEntry {
                    evaluation: c.applied,
                    optimizer,
                    cost,
                    best_cost,
                    params,
                    failed,
                    violation: if failed { 0.0 } else { r.violation },
                    event_ratio: r.event_ratio,
                    plateau_end_error_um: r.plateau_end_error_um,
                    pruned: r.pruned && !failed,
                });
                c.applied += 1;
                if failed {
                    c.failed += 1;
                }
            }
            cc.applied = c.applied;
            cc.failed = c.failed;
        }
        for (cid, mut cc) in commits {
            let all_done = self.campaigns[&cid].optimizers.iter().all(|o| o.is_done());
            if all_done {
                if !self.optimizers_done(&cid) {
                    let c = self.campaigns.get_mut(&cid).expect("exists");
                    c.record.state = CampaignState::Done;
                }
                let c = self.campaigns.get_mut(&cid).expect("exists");
                c.record.updated_unix_ms = now_ms();
                cc.record = Some(c.record.clone());
            }
            out.touched.push(cid);
            out.commit.campaigns.push(cc);
        }
        out
    }

    /// Marks a running campaign failed with `message` (the store refused
    /// its progress); like a cancel, leased candidates coming back are
    /// ignored. The record is not returned for the store: it is the store
    /// that refused.
    pub fn fail(&mut self, id: &str, message: String) {
        let Some(c) = self.campaigns.get_mut(id) else {
            return;
        };
        if c.record.state.is_terminal() {
            return;
        }
        tracing::warn!(campaign = %id, %message, "campaign failed");
        c.record.state = CampaignState::Failed;
        c.record.message = message;
        c.record.updated_unix_ms = now_ms();
    }

    /// Marks a campaign cancelled; its leased candidates are ignored when they
    /// come back.
    pub fn cancel(&mut self, id: &str) -> Option<Commit> {
        let c = self.campaigns.get_mut(id)?;
        if c.record.state.is_terminal() {
            return Some(Commit::default());
        }
        c.record.state = CampaignState::Cancelled;
        c.record.message = "cancelled by request".into();
        c.record.updated_unix_ms = now_ms();
        Some(Commit {
            campaigns: vec![CampaignCommit {
                id: id.to_string(),
                record: Some(c.record.clone()),
                optimizers: vec![],
                applied: c.applied,
                failed: c.failed,
                history: vec![],
                trials: vec![],
                samples: vec![],
                drop_samples: false,
            }],
            ..Default::default()
        })
    }
}

/// A worker's cost is finite, at least 0 and, when it sends metrics, eq. 3
/// of them (J = Ke sum|e| + Ku sum|u| + Kn events); anything else counts as
/// a failed evaluation, so a broken or hostile worker cannot make a bogus
/// point the best one (and the one the rig trials start from).
/// Whether a worker's cost agrees with its own metrics. Over S scenarios
/// (on each of an ensemble's K members) the metrics pool every run, so their
/// J is the sum of the S x K costs: the mean aggregate is that over S x K,
/// and the worst or a CVaR lies between the mean and the sum.
fn plausible_cost(r: &Measured, spec: &twintune_campaign::CampaignSpec) -> bool {
    if !(r.cost.is_finite() && r.cost >= 0.0) {
        return false;
    }
    let Some(m) = &r.metrics else { return true };
    let w = spec.loop_config.weights;
    let sum = w.ke * m.mean_abs_error_um * m.iterations as f64
        + w.ku * m.sum_abs_u
        + w.kn * m.events as f64;
    if !sum.is_finite() {
        return false;
    }
    if r.members > twintune_campaign::MAX_MEMBERS {
        return false;
    }
    let s = (spec.robust.scenarios.max(1) * r.members.max(1)) as f64;
    let tol = |x: f64| 1e-6 * x.abs().max(r.cost.abs()) + 1e-6;
    let mean = sum / s;
    match spec.robust.aggregate {
        _ if s == 1.0 => (sum - r.cost).abs() <= tol(sum),
        Aggregate::Mean => (mean - r.cost).abs() <= tol(mean),
        Aggregate::Worst | Aggregate::Cvar => {
            r.cost >= mean - tol(mean) && r.cost <= sum + tol(sum)
        }
    }
}

/// A run stopped early ranks no better than its optimiser's prune bound
/// (what it was stopped against); one that does, or had no bound to stop
/// at, is a broken worker's, and its partial score must not become an
/// incumbent.
fn plausible_prune(o: &Outcome, c: &Campaign, optimizer: usize) -> bool {
    let bound = c.optimizers.get(optimizer).and_then(|o| o.prune_bound());
    let partial = Score {
        cost: o.cost,
        violation: o.violation,
    };
    !o.pruned || bound.is_some_and(|b| !partial.better_than(&b))
}

/// One result as the campaign judges it.
#[derive(Clone, Copy)]
struct Outcome {
    cost: f64,
    /// How far it breaks the campaign's `[constraints]` (0: feasible).
    violation: f64,
    event_ratio: f64,
    plateau_end_error_um: f64,
    /// Stopped at its prune bound: cost and outcome are partial.
    pruned: bool,
}

fn outcome(r: &Measured, spec: &twintune_campaign::CampaignSpec) -> Outcome {
    let Some(m) = &r.metrics else {
        // nothing to judge the constraints by (a worker that sends only
        // costs): ranked by cost alone
        return Outcome {
            cost: r.cost,
            violation: 0.0,
            event_ratio: f64::NAN,
            plateau_end_error_um: f64::NAN,
            pruned: r.pruned,
        };
    };
    Outcome {
        cost: r.cost,
        violation: spec.constraints.violation(m, spec.loop_config.law.e_min_um),
        event_ratio: if m.iterations > 0 {
            m.events as f64 / m.iterations as f64
        } else {
            f64::NAN
        },
        plateau_end_error_um: m.plateau_end_error_um,
        pruned: r.pruned,
    }
}

#[cfg(test)]
pub(crate) mod tests;
