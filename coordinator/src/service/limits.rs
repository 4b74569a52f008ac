//! What one coordinator accepts, so one submitter cannot exhaust it.

use twintune_campaign::CampaignSpec;
use twintune_proto::ServiceError;

/// What one coordinator accepts, so one submitter cannot exhaust it. Checked
/// on submit, before anything is stored.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Limits {
    /// Campaigns running at once (ended ones do not count).
    pub max_running_campaigns: usize,
    pub max_chains: u32,
    pub max_populations: u32,
    /// Evaluations one campaign may ask for (all budgets together).
    pub max_evaluations: u64,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_running_campaigns: 100,
            max_chains: 1024,
            max_populations: 64,
            max_evaluations: 10_000_000,
        }
    }
}

impl Limits {
    /// The spec against the per-campaign limits; `budget` is the sum of its
    /// optimisers' budgets.
    pub fn check(&self, spec: &CampaignSpec, budget: u64) -> Result<(), ServiceError> {
        if spec.chains > self.max_chains {
            return Err(ServiceError::invalid(
                "chains",
                format!(
                    "{} is above this coordinator's limit of {} (--max-chains)",
                    spec.chains, self.max_chains
                ),
            ));
        }
        if spec.populations > self.max_populations {
            return Err(ServiceError::invalid(
                "populations",
                format!(
                    "{} is above this coordinator's limit of {} (--max-populations)",
                    spec.populations, self.max_populations
                ),
            ));
        }
        if budget > self.max_evaluations {
            return Err(ServiceError::invalid(
                "random_walk.budget",
                format!(
                    "the campaign asks for {budget} evaluations, above this coordinator's limit of {} (--max-evaluations)",
                    self.max_evaluations
                ),
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::Limits;
    use twintune_proto::ServiceError;

    #[test]
    fn limits_name_the_field_and_the_flag_that_raises_them() {
        let limits = Limits {
            max_running_campaigns: 1,
            max_chains: 4,
            max_populations: 1,
            max_evaluations: 100,
        };
        let mut spec = crate::core::tests::spec(4, 25);
        assert_eq!(limits.check(&spec, 100), Ok(()));
        let e = limits.check(&spec, 101).unwrap_err();
        assert!(
            e.to_string().contains("101 evaluations")
                && e.to_string().contains("--max-evaluations"),
            "{e}"
        );
        spec.chains = 5;
        match limits.check(&spec, 10).unwrap_err() {
            ServiceError::InvalidArgument { field, message } => {
                assert_eq!(field, "chains");
                assert!(message.contains("--max-chains"), "{message}");
            }
            other => panic!("{other:?}"),
        }
        spec.chains = 1;
        spec.populations = 2;
        assert!(matches!(
            limits.check(&spec, 10),
            Err(ServiceError::InvalidArgument { field, .. }) if field == "populations"
        ));
    }
}
