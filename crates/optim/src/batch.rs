//! The pending step shared by both optimisers: candidates out, costs in,
//! applied by id, completed in candidate-index order.

use serde::{Deserialize, Serialize};

use crate::{Candidate, CandidateId, Evaluation, Score};

/// What has come back for one candidate. A failed evaluation is its own
/// variant rather than a NaN cost because JSON has no NaN: a stored NaN would
/// come back as `null` and the candidate would look untold after a restore.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub(crate) enum Told {
    Pending,
    Cost(f64),
    Failed,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub(crate) struct Slot {
    pub params: Vec<f64>,
    pub told: Told,
    /// The told constraint violation (0: feasible, or unconstrained).
    #[serde(default, skip_serializing_if = "crate::is_zero")]
    pub violation: f64,
}

/// Counts of one `tell` call over a batch.
#[derive(Default)]
pub(crate) struct Applied {
    pub applied: usize,
    pub ignored: usize,
    pub failed: usize,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub(crate) struct Batch {
    pub step: u64,
    pub slots: Vec<Slot>,
    /// Slots still `Pending`; kept so completion is O(1) to test.
    pub open: u32,
}

impl Batch {
    pub fn new(step: u64, points: Vec<Vec<f64>>) -> Batch {
        Batch {
            step,
            open: points.len() as u32,
            slots: points
                .into_iter()
                .map(|params| Slot {
                    params,
                    told: Told::Pending,
                    violation: 0.0,
                })
                .collect(),
        }
    }

    /// The untold candidates, in index order.
    pub fn ask(&self) -> Vec<Candidate> {
        self.slots
            .iter()
            .enumerate()
            .filter(|(_, s)| s.told == Told::Pending)
            .map(|(i, s)| Candidate {
                id: CandidateId {
                    step: self.step,
                    index: i as u32,
                },
                params: s.params.clone(),
            })
            .collect()
    }

    /// Records costs for pending ids of this step; ids of another step, out
    /// of range, or already told are ignored. A non-finite cost is a failed
    /// evaluation.
    pub fn apply(&mut self, evals: &[Evaluation]) -> Applied {
        let mut out = Applied::default();
        for e in evals {
            let slot = if e.id.step == self.step {
                self.slots.get_mut(e.id.index as usize)
            } else {
                None
            };
            match slot {
                Some(slot) if slot.told == Told::Pending => {
                    if e.cost.is_finite() && e.violation.is_finite() && e.violation >= 0.0 {
                        slot.told = Told::Cost(e.cost);
                        slot.violation = e.violation;
                    } else {
                        slot.told = Told::Failed;
                        out.failed += 1;
                    }
                    self.open -= 1;
                    out.applied += 1;
                }
                _ => out.ignored += 1,
            }
        }
        out
    }

    pub fn is_complete(&self) -> bool {
        self.open == 0
    }

    /// Index and score of the best told slot ([`Score::order`]), the
    /// lowest index on ties.
    pub fn best(&self) -> Option<(usize, Score)> {
        let mut best: Option<(usize, Score)> = None;
        for (i, s) in self.slots.iter().enumerate() {
            if let Told::Cost(cost) = s.told {
                let score = Score {
                    cost,
                    violation: s.violation,
                };
                if best.is_none_or(|(_, b)| score.better_than(&b)) {
                    best = Some((i, score));
                }
            }
        }
        best
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ev(step: u64, index: u32, cost: f64) -> Evaluation {
        Evaluation::new(CandidateId { step, index }, cost)
    }

    #[test]
    fn apply_ignores_stale_unknown_and_duplicate_ids() {
        let mut b = Batch::new(3, vec![vec![0.0], vec![1.0]]);
        let out = b.apply(&[ev(2, 0, 1.0), ev(3, 5, 1.0), ev(3, 1, 2.0), ev(3, 1, 0.5)]);
        assert_eq!((out.applied, out.ignored), (1, 3));
        assert_eq!(b.slots[1].told, Told::Cost(2.0));
        assert!(!b.is_complete());
        assert_eq!(b.ask().len(), 1);
        assert_eq!(b.ask()[0].id, CandidateId { step: 3, index: 0 });
    }

    #[test]
    fn non_finite_cost_is_failed_and_never_best() {
        let mut b = Batch::new(0, vec![vec![0.0], vec![1.0], vec![2.0]]);
        let out = b.apply(&[
            ev(0, 0, f64::NAN),
            ev(0, 1, f64::NEG_INFINITY),
            ev(0, 2, 9.0),
        ]);
        assert_eq!((out.applied, out.failed), (3, 2));
        assert!(b.is_complete());
        assert_eq!(b.best().map(|(i, s)| (i, s.cost)), Some((2, 9.0)));
    }

    #[test]
    fn best_takes_lowest_index_on_ties() {
        let mut b = Batch::new(0, vec![vec![0.0], vec![1.0], vec![2.0]]);
        b.apply(&[ev(0, 2, 1.0), ev(0, 1, 1.0), ev(0, 0, 3.0)]);
        assert_eq!(b.best().map(|(i, s)| (i, s.cost)), Some((1, 1.0)));
    }

    #[test]
    fn best_is_feasible_first_then_least_violating() {
        let id = |index| CandidateId { step: 0, index };
        let mut b = Batch::new(0, vec![vec![0.0]; 4]);
        b.apply(&[
            Evaluation::constrained(id(0), 1.0, 0.5),
            Evaluation::constrained(id(1), 5.0, 0.0),
            Evaluation::constrained(id(2), 3.0, 0.0),
            Evaluation::constrained(id(3), 0.5, 0.2),
        ]);
        // the cheapest feasible, though two infeasible ones cost less
        assert_eq!(b.best().map(|(i, _)| i), Some(2));
        let mut b = Batch::new(0, vec![vec![0.0]; 2]);
        b.apply(&[
            Evaluation::constrained(id(0), 1.0, 0.5),
            Evaluation::constrained(id(1), 9.0, 0.2),
        ]);
        // none feasible: the one nearest to it
        assert_eq!(b.best().map(|(i, _)| i), Some(1));
        // a NaN or negative violation is a failed evaluation
        let mut b = Batch::new(0, vec![vec![0.0]; 2]);
        let out = b.apply(&[
            Evaluation::constrained(id(0), 1.0, f64::NAN),
            Evaluation::constrained(id(1), 1.0, -1.0),
        ]);
        assert_eq!(out.failed, 2);
        assert_eq!(b.best(), None);
    }
}
