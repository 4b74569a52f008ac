//! The simulated plants a candidate is scored on: the crystal in process or
//! a surrogate (a model file or an ensemble of them). One source for both
//! batch evaluations, `twintune optimize` in process and the cluster's
//! workers, so a candidate scores the same wherever it runs. Knows nothing
//! of devices, gRPC or Redis.

use std::sync::Arc;

use twintune_control::{BatchPlant, PlantError, PlantFactory};
use twintune_crystal::{CrystalBatch, CrystalParams};
use twintune_surrogate::{ModelSet, SurrogatePlant};

/// A simulated plant, ready to instantiate at any batch size.
#[derive(Clone, Debug)]
pub enum SimPlant {
    /// The simulated crystal (PLANT.md); each lane its own noise stream.
    Crystal(CrystalParams),
    /// A surrogate, loaded once: a batch opens a plant per few candidates,
    /// thousands of times.
    Model(Arc<ModelSet>),
}

impl SimPlant {
    /// A plant of `lanes` candidates; `seed` drives the crystal's run noise
    /// (the surrogate has none). Of an ensemble, its first member: one run
    /// is one model's, the score over all of them is
    /// [`twintune_control::evaluate`]'s.
    pub fn open(&self, seed: u64, lanes: usize) -> Result<Box<dyn BatchPlant>, PlantError> {
        self.open_member(0, seed, lanes)
    }
}

impl PlantFactory for SimPlant {
    fn open(&self, seed: u64, lanes: usize) -> Result<Box<dyn BatchPlant>, PlantError> {
        SimPlant::open(self, seed, lanes)
    }

    /// The surrogate needs no seed and holds a lane without a pulse, so the
    /// scenarios share one plant (see `twintune_control::evaluate`).
    fn seedless(&self) -> bool {
        matches!(self, SimPlant::Model(_))
    }

    fn members(&self) -> usize {
        match self {
            SimPlant::Model(m) => m.members().len(),
            SimPlant::Crystal(_) => 1,
        }
    }

    fn open_member(
        &self,
        member: usize,
        seed: u64,
        lanes: usize,
    ) -> Result<Box<dyn BatchPlant>, PlantError> {
        match self {
            SimPlant::Crystal(c) => Ok(Box::new(CrystalBatch::new(c, seed, lanes))),
            SimPlant::Model(m) => {
                let model = m.members().get(member).ok_or_else(|| {
                    PlantError::Model(format!(
                        "model {} has {} members, member {member} asked",
                        m.id(),
                        m.members().len()
                    ))
                })?;
                Ok(Box::new(
                    SurrogatePlant::with_seed(model, lanes, seed)
                        .map_err(|e| PlantError::Model(format!("model {}: {e}", m.id())))?,
                ))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use twintune_control::{
        ControllerParams, LoopConfig, Reference, ReferenceSpec, run_closed_loop,
    };

    fn reference() -> Reference {
        let spec = ReferenceSpec::PulseTrain {
            low_um: 40.0,
            high_um: 100.0,
            period: 20,
        };
        Reference::build(&spec, 60).unwrap()
    }

    fn cost(plant: &mut dyn BatchPlant) -> f64 {
        let p = [ControllerParams::paper_simulated()];
        run_closed_loop(plant, &p, &reference(), &LoopConfig::default()).unwrap()[0].cost
    }

    #[test]
    fn a_crystal_opens_as_the_crystal_batch_of_that_seed() {
        let c = CrystalParams::default_crystal();
        let sim = SimPlant::Crystal(c.clone());
        assert!(!sim.seedless());
        assert_eq!(PlantFactory::members(&sim), 1);
        let got = cost(sim.open(7, 1).unwrap().as_mut());
        let want = cost(&mut CrystalBatch::new(&c, 7, 1));
        assert_eq!(got, want);
    }

    #[test]
    fn an_ensemble_opens_each_member_and_refuses_one_it_lacks() {
        use twintune_surrogate::{TrainConfig, toy, train};
        let members: Vec<_> = (0..2)
            .map(|seed| {
                let cfg = TrainConfig {
                    epochs: 1,
                    batch_size: 4,
                    seq_len: 8,
                    seed,
                    ..TrainConfig::default()
                };
                train(&toy::dataset(200, 1), &cfg, |_| {}).unwrap()
            })
            .collect();
        let set = Arc::new(ModelSet::ensemble(members).unwrap());
        let sim = SimPlant::Model(set.clone());
        assert!(sim.seedless());
        assert_eq!(PlantFactory::members(&sim), 2);
        for k in 0..2 {
            let got = cost(sim.open_member(k, 0, 1).unwrap().as_mut());
            let want = cost(&mut SurrogatePlant::new(&set.members()[k], 1).unwrap());
            assert_eq!(got, want, "member {k}");
        }
        // member 0 is what a lone run opens
        assert_eq!(
            cost(sim.open(0, 1).unwrap().as_mut()),
            cost(&mut SurrogatePlant::new(set.first(), 1).unwrap())
        );
        let err = sim.open_member(2, 0, 1).err().unwrap().to_string();
        assert!(err.contains("2 members, member 2"), "{err}");
    }
}
