//! The campaign spec: what to tune (reference, loop, P[0], Lambda), how
//! (chains, populations, budgets) and on which plant. Read from TOML by the CLI
//! (see `examples/campaign.toml`), carried as `pb::CampaignSpec`, validated in
//! full by the coordinator before anything is stored.

use crate::SpecError;
use crate::bounds::{BoundsTable, ParamBounds};
use crate::rig::{MIN_COLLECTION, RigPlan};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use twintune_control::{
    Constraints, ControllerParams, LawKind, LoopConfig, ParamTable, ParamsError, Reference,
    ReferenceSpec, RobustConfig,
};
use twintune_optim::{Ga, GaConfig, OptimError, Optimizer, RandomWalk, RandomWalkConfig};

/// The plant candidates are evaluated on.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PlantSpec {
    /// A surrogate uploaded with `twintune model upload`, by content id.
    Model { id: String },
    /// The text of a crystal file; workers simulate that crystal.
    Crystal { toml: String },
    /// The surrogate of the campaign's rig crystal (`[rig]`): a fresh one is
    /// reused, otherwise the campaign collects data and trains one.
    FromRig,
}

/// Stored and sent as JSON with P[0] and Lambda as tables by name; read
/// back through [`SpecRecord`], which checks those tables against the law of
/// `loop_config` (a spec written before laws had parameters of their own
/// names no law, so it reads as the paper's).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "SpecRecord")]
pub struct CampaignSpec {
    pub name: String,
    pub reference: ReferenceSpec,
    /// Control iterations per evaluation run.
    pub iterations: usize,
    pub loop_config: LoopConfig,
    /// P[0], parameters of the law of `loop_config`: chain 0 and every GA
    /// population start from it.
    pub start: ControllerParams,
    /// Lambda, over the parameters of the law of `loop_config`.
    pub bounds: ParamBounds,
    pub chains: u32,
    pub populations: u32,
    /// Per chain.
    pub random_walk: RandomWalkConfig,
    /// Per population.
    pub ga: GaConfig,
    pub plant: PlantSpec,
    /// Seeds the optimisers and the simulated plant.
    pub seed: u64,
    /// The scenarios every candidate is scored over.
    #[serde(default)]
    pub robust: RobustConfig,
    /// Outcomes the optimisers treat as constraints.
    #[serde(default)]
    pub constraints: Constraints,
    /// The hardware phases; `None` for a simulation-only campaign.
    #[serde(default)]
    pub rig: Option<RigPlan>,
}

/// [`CampaignSpec`] as stored, with P[0] and Lambda not yet checked
/// against the law.
#[derive(Deserialize)]
struct SpecRecord {
    name: String,
    reference: ReferenceSpec,
    iterations: usize,
    loop_config: LoopConfig,
    start: ParamTable,
    bounds: BoundsTable,
    chains: u32,
    populations: u32,
    random_walk: RandomWalkConfig,
    ga: GaConfig,
    plant: PlantSpec,
    seed: u64,
    #[serde(default)]
    robust: RobustConfig,
    #[serde(default)]
    constraints: Constraints,
    #[serde(default)]
    rig: Option<RigPlan>,
}

impl TryFrom<SpecRecord> for CampaignSpec {
    type Error = SpecError;

    fn try_from(r: SpecRecord) -> Result<Self, SpecError> {
        let law = r.loop_config.law.kind;
        Ok(CampaignSpec {
            name: r.name,
            reference: r.reference,
            iterations: r.iterations,
            loop_config: r.loop_config,
            start: start_of(law, &r.start)?,
            bounds: ParamBounds::from_table(law, &r.bounds)?,
            chains: r.chains,
            populations: r.populations,
            random_walk: r.random_walk,
            ga: r.ga,
            plant: r.plant,
            seed: r.seed,
            robust: r.robust,
            constraints: r.constraints,
            rig: r.rig,
        })
    }
}

/// P[0] from a table, errors naming `start.<parameter>`.
pub fn start_of(law: LawKind, table: &ParamTable) -> Result<ControllerParams, SpecError> {
    ControllerParams::from_table(law, table).map_err(|e| start_error(&e))
}

/// A bad P[0], naming `start.<parameter>` where it is about one.
pub fn start_error(e: &ParamsError) -> SpecError {
    match e.param() {
        Some(name) => SpecError::new(format!("start.{name}"), e.to_string()),
        None => SpecError::new("start", e.to_string()),
    }
}

/// The TOML file as written by a user; [`CampaignSpec::from_toml_file`] turns
/// it into a spec (reading the crystal file and a CSV reference).
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct CampaignFile {
    name: String,
    #[serde(default)]
    reference: ReferenceSpec,
    #[serde(default = "default_iterations")]
    iterations: usize,
    #[serde(default, rename = "loop")]
    loop_config: LoopConfig,
    /// Default: the law's P[0].
    start: Option<ParamTable>,
    /// Default: the law's Lambda.
    bounds: Option<BoundsTable>,
    #[serde(default = "default_chains")]
    chains: u32,
    #[serde(default)]
    populations: u32,
    #[serde(default)]
    random_walk: RandomWalkConfig,
    #[serde(default)]
    ga: GaConfig,
    #[serde(default)]
    seed: u64,
    #[serde(default)]
    robust: RobustConfig,
    #[serde(default)]
    constraints: Constraints,
    model: Option<String>,
    crystal: Option<PathBuf>,
    rig: Option<RigPlan>,
}

fn default_iterations() -> usize {
    1000
}

fn default_chains() -> u32 {
    8
}

fn optim_field(prefix: &str, e: OptimError) -> SpecError {
    match e {
        OptimError::Config { field, reason } => SpecError::new(format!("{prefix}.{field}"), reason),
        other => SpecError::new(prefix, other.to_string()),
    }
}

impl CampaignSpec {
    /// Reads a campaign file; `crystal = PATH` and a `csv` reference path are
    /// resolved relative to the file's directory. Does not validate.
    pub fn from_toml_file(path: &Path) -> Result<CampaignSpec, SpecError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| SpecError::new("file", format!("reading {}: {e}", path.display())))?;
        let base = path.parent().unwrap_or(Path::new("."));
        Self::from_toml_str(&text, &path.display().to_string(), base)
    }

    /// As [`Self::from_toml_file`] with the text given; `origin` names it in
    /// errors and `base` resolves relative paths.
    pub fn from_toml_str(text: &str, origin: &str, base: &Path) -> Result<CampaignSpec, SpecError> {
        let f: CampaignFile = toml::from_str(text).map_err(|e| {
            SpecError::new("file", format!("{origin}: {}", e.to_string().trim_end()))
        })?;
        let plant = match (f.model, f.crystal) {
            (None, None) if f.rig.is_some() => PlantSpec::FromRig,
            (_, Some(_)) if f.rig.is_some() => {
                return Err(SpecError::new(
                    "crystal",
                    "a rig campaign optimises on a model of the rig's crystal; drop crystal (or give a model)",
                ));
            }
            (Some(_), Some(_)) => {
                return Err(SpecError::new(
                    "model",
                    "give either model or crystal, not both",
                ));
            }
            (None, None) => {
                return Err(SpecError::new(
                    "model",
                    "give the plant: model = \"<id>\", crystal = \"file.toml\" or a [rig] section",
                ));
            }
            (Some(id), None) => PlantSpec::Model { id },
            (None, Some(p)) => {
                let p = base.join(p);
                let toml = std::fs::read_to_string(&p).map_err(|e| {
                    SpecError::new("crystal", format!("reading {}: {e}", p.display()))
                })?;
                PlantSpec::Crystal { toml }
            }
        };
        // A CSV reference becomes the equivalent one-iteration steps, so the
        // wire and the workers never need the file.
        let reference = match f.reference {
            ReferenceSpec::Csv { path } => {
                let path = base.join(path);
                let r = Reference::build(&ReferenceSpec::Csv { path }, f.iterations)
                    .map_err(|e| SpecError::new("reference", e.to_string()))?;
                ReferenceSpec::Steps {
                    levels_um: r.values_um().to_vec(),
                    hold: 1,
                }
            }
            other => other,
        };
        let law = f.loop_config.law.kind;
        let start = match &f.start {
            Some(t) => start_of(law, t)?,
            None => law.start(),
        };
        let bounds = match &f.bounds {
            Some(t) => ParamBounds::from_table(law, t)?,
            None => ParamBounds::default_for(law),
        };
        Ok(CampaignSpec {
            name: f.name,
            reference,
            iterations: f.iterations,
            loop_config: f.loop_config,
            start,
            bounds,
            chains: f.chains,
            populations: f.populations,
            random_walk: f.random_walk,
            ga: f.ga,
            plant,
            seed: f.seed,
            robust: f.robust,
            constraints: f.constraints,
            rig: f.rig,
        }
        .with_rig_budget())
    }

    /// Applies `rig.max_iterations`: `rig.collect.samples` is lowered to
    /// the pulses the planned trials leave of the bound, where those are at
    /// least the collection's minimum of 100 ([`Self::validate`] names the
    /// bound when they are not). Idempotent; parsing applies it, and the
    /// coordinator to a spec from the wire.
    pub fn apply_rig_budget(&mut self) {
        let (whole, short) = (self.iterations as u64, self.refine_iterations() as u64);
        // only on fields in range: the arithmetic cannot overflow, and a
        // bad field is left for validate to name
        if self.iterations <= 1_000_000
            && let Some(rig) = self.rig.as_mut()
            && rig.validate().is_ok()
            && let Some(left) = rig.collection_budget(whole, short)
            && left >= MIN_COLLECTION
        {
            rig.collect.samples = rig.collect.samples.min(left);
        }
    }

    fn with_rig_budget(mut self) -> Self {
        self.apply_rig_budget();
        self
    }

    /// Every check that does not need the plant's content (the coordinator
    /// parses the crystal and looks the model up).
    pub fn validate(&self) -> Result<(), SpecError> {
        if self.name.trim().is_empty() {
            return Err(SpecError::new("name", "must not be empty"));
        }
        if self.name.len() > 200 {
            return Err(SpecError::new("name", "must be at most 200 bytes"));
        }
        if self.iterations == 0 || self.iterations > 1_000_000 {
            return Err(SpecError::new(
                "iterations",
                format!("must be in 1..=1000000, got {}", self.iterations),
            ));
        }
        if matches!(self.reference, ReferenceSpec::Csv { .. }) {
            return Err(SpecError::new(
                "reference.kind",
                "csv references are read by the CLI; send their values as steps",
            ));
        }
        Reference::build(&self.reference, self.iterations)
            .map_err(|e| SpecError::new("reference", e.to_string()))?;
        self.loop_config
            .validate()
            .map_err(|e| SpecError::new(format!("loop.{}", e.field), e.message))?;
        self.robust
            .validate()
            .map_err(|(field, m)| SpecError::new(field, m))?;
        self.constraints
            .validate()
            .map_err(|(field, m)| SpecError::new(field, m))?;
        let law = self.loop_config.law.kind;
        // P[0] and Lambda are the loop's law's (a spec built in code that
        // changes the law converts them: `ControllerParams::under`)
        for (field, of) in [("start", self.start.law()), ("bounds", self.bounds.law())] {
            if of != law {
                return Err(SpecError::new(
                    field,
                    format!("{field} of the {of} law, the loop runs the {law} law"),
                ));
            }
        }
        self.bounds.validate()?;
        let bounds = self.bounds.to_bounds()?;
        for ((name, v), [lo, hi]) in self.start.iter().zip(self.bounds.as_slice()) {
            if v < *lo || v > *hi {
                return Err(SpecError::new(
                    format!("start.{name}"),
                    format!("{v} is outside its bounds [{lo}, {hi}]"),
                ));
            }
        }
        bounds
            .validate()
            .map_err(|e| SpecError::new("bounds", e.to_string()))?;
        if self.chains == 0 && self.populations == 0 {
            return Err(SpecError::new(
                "chains",
                "need at least one chain or one population",
            ));
        }
        if self.chains > 10_000 || self.populations > 1_000 {
            return Err(SpecError::new(
                "chains",
                "at most 10000 chains and 1000 populations",
            ));
        }
        if self.chains > 0 {
            self.random_walk
                .validate()
                .map_err(|e| optim_field("random_walk", e))?;
        }
        if self.populations > 0 {
            self.ga.validate().map_err(|e| optim_field("ga", e))?;
        }
        match &self.plant {
            PlantSpec::Model { id } => {
                if id.is_empty()
                    || !id
                        .chars()
                        .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
                {
                    return Err(SpecError::new("model", format!("{id:?} is not a model id")));
                }
            }
            PlantSpec::Crystal { toml } => {
                if toml.trim().is_empty() {
                    return Err(SpecError::new("crystal", "crystal file is empty"));
                }
                if self.rig.is_some() {
                    return Err(SpecError::new(
                        "crystal",
                        "a rig campaign optimises on a model of the rig's crystal",
                    ));
                }
            }
            PlantSpec::FromRig => {
                if self.rig.is_none() {
                    return Err(SpecError::new(
                        "model",
                        "no plant: give a model, a crystal or a [rig] section",
                    ));
                }
            }
        }
        if let Some(rig) = &self.rig {
            rig.validate()?;
            if rig.collect.vmax_volts > self.loop_config.law.vmax_volts * 10.0 {
                // Not a safety check (the agent has its own); a likely typo.
                return Err(SpecError::new(
                    "rig.collect.vmax_volts",
                    format!(
                        "{} V is far above the controller's vmax of {} V",
                        rig.collect.vmax_volts, self.loop_config.law.vmax_volts
                    ),
                ));
            }
            if let Some(n) = rig.refine.iterations
                && (n == 0 || n as usize > self.iterations)
            {
                return Err(SpecError::new(
                    "rig.refine.iterations",
                    format!(
                        "must be in 1..={} (the campaign's iterations), got {n}",
                        self.iterations
                    ),
                ));
            }
            let (whole, short) = (self.iterations as u64, self.refine_iterations() as u64);
            if let (Some(max), Some(left)) =
                (rig.max_iterations, rig.collection_budget(whole, short))
            {
                let trials = rig.trial_iterations_planned(whole, short);
                if left < MIN_COLLECTION {
                    return Err(SpecError::new(
                        "rig.max_iterations",
                        format!(
                            "{max} leaves {left} collection pulses after the {trials} iterations the trials plan at most ({} trials); the collection needs at least {MIN_COLLECTION}",
                            rig.trials_planned()
                        ),
                    ));
                }
                if rig.collect.samples > left {
                    return Err(SpecError::new(
                        "rig.collect.samples",
                        format!(
                            "{} pulses and the trials' {trials} iterations at most are above rig.max_iterations = {max} (apply_rig_budget lowers it to {left})",
                            rig.collect.samples
                        ),
                    ));
                }
            }
        }
        Ok(())
    }

    /// Iterations of a refinement trial: `rig.refine.iterations`, or by
    /// default two periods of a pulse-train reference (the first carries
    /// the transient from wherever the crystal was, the second is one whole
    /// steady contraction and expansion), the whole run for any other
    /// reference. Shorter trials are scored scaled to the whole run's
    /// length; RESULTS.md measures that they rank candidates alike.
    pub fn refine_iterations(&self) -> usize {
        let whole = self.iterations;
        match (
            self.rig.as_ref().and_then(|r| r.refine.iterations),
            &self.reference,
        ) {
            (Some(n), _) => (n as usize).min(whole),
            (None, ReferenceSpec::PulseTrain { period, .. }) => (2 * period).clamp(1, whole),
            (None, _) => whole,
        }
    }

    /// The campaign's optimisers: chains first (`chain-0` starts at P[0],
    /// the others spread over Lambda), then GA populations seeded with P[0].
    pub fn optimizers(&self) -> Result<Vec<Optimizer>, SpecError> {
        let bounds = self.bounds.to_bounds()?;
        let start = self.start.values().to_vec();
        let mut out: Vec<Optimizer> = Vec::new();
        if self.chains > 0 {
            let chains = RandomWalk::chains(
                &self.random_walk,
                &bounds,
                Some(start.clone()),
                self.seed,
                self.chains,
            )
            .map_err(|e| optim_field("random_walk", e))?;
            out.extend(chains.into_iter().map(Optimizer::from));
        }
        for p in 0..self.populations {
            let ga = Ga::new(
                self.ga.clone(),
                bounds.clone(),
                Some(start.clone()),
                self.seed,
                p,
            )
            .map_err(|e| optim_field("ga", e))?;
            out.push(ga.into());
        }
        Ok(out)
    }

    /// The names of the parameters the campaign tunes, in the order of its
    /// parameter vectors (its law's).
    pub fn param_names(&self) -> Vec<String> {
        let names = self.loop_config.law.kind.param_names();
        names.into_iter().map(str::to_string).collect()
    }

    /// Name of optimiser `index` as [`Self::optimizers`] orders them.
    pub fn optimizer_name(&self, index: usize) -> String {
        if index < self.chains as usize {
            format!("chain-{index}")
        } else {
            format!("population-{}", index - self.chains as usize)
        }
    }
}

#[cfg(any(test, feature = "test-support"))]
impl CampaignSpec {
    /// The one spec literal tests and benches start from: a small valid
    /// simulated campaign (three chains and one GA population on a crystal
    /// stub, a short pulse train); override fields with
    /// `..CampaignSpec::example()`.
    pub fn example() -> CampaignSpec {
        CampaignSpec {
            name: "t".into(),
            reference: ReferenceSpec::PulseTrain {
                low_um: 40.0,
                high_um: 100.0,
                period: 20,
            },
            iterations: 50,
            loop_config: LoopConfig::default(),
            start: ControllerParams::paper_simulated(),
            bounds: ParamBounds::default(),
            chains: 3,
            populations: 1,
            random_walk: RandomWalkConfig {
                budget: 10,
                ..RandomWalkConfig::default()
            },
            ga: GaConfig {
                population_size: 4,
                generations: 2,
                budget: 8,
                tournament_size: 2,
                elitism: 1,
                ..GaConfig::default()
            },
            plant: PlantSpec::Crystal {
                toml: "x = 1".into(),
            },
            seed: 7,
            // one scenario and no constraints: tests compare against the
            // campaign's plain run
            robust: RobustConfig::single(),
            constraints: Constraints::none(),
            rig: None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rig_section_makes_the_plant_the_rigs_model() {
        let dir = tempfile::tempdir().unwrap();
        let text = "name = \"r\"\n[rig]\nid = \"rig-a\"\n[rig.collect]\nsamples = 500\n";
        let s = CampaignSpec::from_toml_str(text, "r.toml", dir.path()).unwrap();
        assert_eq!(s.plant, PlantSpec::FromRig);
        let rig = s.rig.as_ref().unwrap();
        assert_eq!(rig.id, "rig-a");
        assert_eq!(rig.collect.samples, 500);
        assert_eq!(rig.refine.trials, 20);
        s.validate().unwrap();
        // Through the wire and back: twintune-proto's
        // `rig_plan_round_trips_through_the_wire`.
        let mut bad = s.clone();
        bad.rig.as_mut().unwrap().id = String::new();
        assert_eq!(field_of(&bad), "rig.id");
        let mut bad = s.clone();
        bad.rig = None;
        assert_eq!(field_of(&bad), "model");
        std::fs::write(dir.path().join("c.toml"), "").unwrap();
        let e = CampaignSpec::from_toml_str(
            &format!("crystal = \"c.toml\"\n{text}"),
            "r.toml",
            dir.path(),
        )
        .unwrap_err();
        assert_eq!(e.field, "crystal");
    }

    fn field_of(s: &CampaignSpec) -> String {
        s.validate().unwrap_err().field
    }

    /// A campaign on model `m` with `extra` TOML after its name.
    fn parse_model_campaign(extra: &str) -> Result<CampaignSpec, SpecError> {
        let text = format!("name = \"x\"\nmodel = \"m\"\n{extra}");
        CampaignSpec::from_toml_str(&text, "a.toml", Path::new("."))
    }

    #[test]
    fn a_rig_iteration_bound_caps_the_collection_at_what_the_trials_leave() {
        let dir = tempfile::tempdir().unwrap();
        let text = |max: u64, collect: &str| {
            format!(
                "name = \"r\"\niterations = 1000\n[reference]\nkind = \"pulse_train\"\nlow_um = 40.0\nhigh_um = 100.0\nperiod = 200\n[rig]\nid = \"rig-a\"\nmax_iterations = {max}\n[rig.collect]\n{collect}"
            )
        };
        let parse = |t: &str| CampaignSpec::from_toml_str(t, "r.toml", dir.path());
        // P[0] and 20 refinements of 400, the validation, 2 x 3
        // confirmations and the check of 1000
        let trials = 21 * 400 + 8 * 1000;
        let s = parse(&text(18_000, "samples = 13000\n")).unwrap();
        s.validate().unwrap();
        let rig = s.rig.as_ref().unwrap();
        assert_eq!(rig.trial_iterations_planned(1000, 400), trials);
        assert_eq!(
            rig.collect.samples,
            18_000 - trials,
            "the cap is what the trials leave"
        );
        assert_eq!(rig.collect.chunk(), 1000);
        // applied again (the coordinator does, to a spec from the wire):
        // the same
        let mut again = s.clone();
        again.apply_rig_budget();
        assert_eq!(again, s);
        // a bound above what the collection wants changes nothing
        let s = parse(&text(100_000, "samples = 4000\n")).unwrap();
        assert_eq!(s.rig.as_ref().unwrap().collect.samples, 4000);
        s.validate().unwrap();
        // a bound the trials alone (nearly) use up is named, with the count
        let e = parse(&text(trials + 99, "samples = 13000\n"))
            .unwrap()
            .validate()
            .unwrap_err();
        assert_eq!(e.field, "rig.max_iterations");
        assert!(
            e.to_string().contains(&format!("{trials} iterations")),
            "{e}"
        );
        parse(&text(trials + 100, "samples = 13000\n"))
            .unwrap()
            .validate()
            .unwrap();
        // an explicit chunk above the lowered cap
        let e = parse(&text(18_000, "samples = 13000\nchunk = 2000\n"))
            .unwrap()
            .validate()
            .unwrap_err();
        assert_eq!(e.field, "rig.collect.chunk");
        assert!(e.to_string().contains("rig.max_iterations"), "{e}");
        // a spec that skipped the lowering (built by hand, not parsed)
        let mut hand = parse(&text(100_000, "samples = 13000\n")).unwrap();
        hand.rig.as_mut().unwrap().max_iterations = Some(18_000);
        assert_eq!(field_of(&hand), "rig.collect.samples");
        hand.apply_rig_budget();
        hand.validate().unwrap();
    }

    #[test]
    fn robust_and_constraints_sections_default_on_and_bad_ones_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let crystal = dir.path().join("c.toml");
        std::fs::write(&crystal, "x = 1").unwrap();
        let base = "name = \"r\"\ncrystal = \"c.toml\"\n";
        let s = CampaignSpec::from_toml_str(base, "r.toml", dir.path()).unwrap();
        // on by default, from the method's constants
        assert_eq!(s.robust, RobustConfig::default());
        assert_eq!(s.constraints, Constraints::default());
        assert_eq!(s.constraints.plateau_limit(s.loop_config.law.e_min_um), 0.5);
        s.validate().unwrap();
        let read = |extra: &str| {
            CampaignSpec::from_toml_str(&format!("{base}{extra}"), "r.toml", dir.path())
        };
        let s = read("[robust]\nscenarios = 8\naggregate = \"cvar\"\ncvar_alpha = 0.5\n[constraints]\nmax_event_ratio = 0.2\nmax_plateau_end_error_um = 1.0\n").unwrap();
        assert_eq!(s.robust.scenarios, 8);
        assert_eq!(s.robust.aggregate, twintune_control::Aggregate::Cvar);
        assert_eq!(s.constraints.plateau_limit(0.5), 1.0);
        s.validate().unwrap();
        for (extra, field) in [
            ("[robust]\nscenarios = 0\n", "robust.scenarios"),
            ("[robust]\ncvar_alpha = 0.0\n", "robust.cvar_alpha"),
            ("[robust]\ncvar_alpha = 1.5\n", "robust.cvar_alpha"),
            (
                "[constraints]\nmax_event_ratio = 1.5\n",
                "constraints.max_event_ratio",
            ),
            (
                "[constraints]\nmax_event_ratio = -0.1\n",
                "constraints.max_event_ratio",
            ),
            (
                "[constraints]\nmax_event_ratio = nan\n",
                "constraints.max_event_ratio",
            ),
            (
                "[constraints]\nmax_plateau_end_error_um = -1.0\n",
                "constraints.max_plateau_end_error_um",
            ),
        ] {
            let e = read(extra).unwrap().validate().unwrap_err();
            assert_eq!(e.field, field, "{extra}");
        }
        // an unknown aggregate is refused on parse, naming it
        let e = read("[robust]\naggregate = \"median\"\n").unwrap_err();
        assert!(
            e.to_string().contains("median") && e.to_string().contains("aggregate"),
            "{e}"
        );
    }

    #[test]
    fn valid_spec_passes_and_builds_every_optimizer() {
        let s = CampaignSpec::example();
        s.validate().unwrap();
        let opts = s.optimizers().unwrap();
        assert_eq!(opts.len(), 4);
        assert_eq!(opts[0].kind(), "random_walk");
        assert_eq!(opts[3].kind(), "ga");
        assert_eq!(s.optimizer_name(2), "chain-2");
        assert_eq!(s.optimizer_name(3), "population-0");
    }

    #[test]
    fn invalid_fields_are_named() {
        let mut s = CampaignSpec::example();
        s.bounds["ki_e"] = [5.0, 1.0];
        assert_eq!(field_of(&s), "bounds.ki_e");
        let mut s = CampaignSpec::example();
        s.start = s.start.with("kp_c", 50.0).unwrap();
        assert_eq!(field_of(&s), "start.kp_c");
        // P[0] and Lambda of another law than the loop's
        let mut s = CampaignSpec::example();
        s.loop_config.law.kind = twintune_control::LawKind::Threshold;
        assert_eq!(field_of(&s), "start");
        s.start = s.start.under(twintune_control::LawKind::Threshold).unwrap();
        assert_eq!(field_of(&s), "bounds");
        let mut s = CampaignSpec::example();
        s.random_walk.budget = 0;
        assert_eq!(field_of(&s), "random_walk.budget");
        let mut s = CampaignSpec::example();
        s.ga.population_size = 1;
        assert_eq!(field_of(&s), "ga.population_size");
        let mut s = CampaignSpec::example();
        s.iterations = 0;
        assert_eq!(field_of(&s), "iterations");
        let mut s = CampaignSpec::example();
        s.loop_config.weights.ke = -1.0;
        assert_eq!(field_of(&s), "loop.weights.ke");
        let mut s = CampaignSpec::example();
        s.chains = 0;
        s.populations = 0;
        assert_eq!(field_of(&s), "chains");
        let mut s = CampaignSpec::example();
        s.plant = PlantSpec::Model { id: "a b".into() };
        assert_eq!(field_of(&s), "model");
        let mut s = CampaignSpec::example();
        s.reference = ReferenceSpec::Steps {
            levels_um: vec![],
            hold: 3,
        };
        assert_eq!(field_of(&s), "reference");
    }

    #[test]
    fn toml_file_reads_the_crystal_beside_it() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("c.toml"), "stroke = 1\n").unwrap();
        let text = r#"
name = "demo"
iterations = 100
chains = 2
crystal = "c.toml"
[reference]
kind = "pulse_train"
low_um = 40.0
high_um = 100.0
period = 50
[random_walk]
budget = 20
"#;
        let s = CampaignSpec::from_toml_str(text, "demo.toml", dir.path()).unwrap();
        assert_eq!(
            s.plant,
            PlantSpec::Crystal {
                toml: "stroke = 1\n".into()
            }
        );
        assert_eq!(s.random_walk.budget, 20);
        assert_eq!(s.start, ControllerParams::paper_simulated());
        assert_eq!(s.chains, 2);
    }

    #[test]
    fn toml_without_plant_or_with_unknown_field_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let e = CampaignSpec::from_toml_str("name = \"x\"\n", "a.toml", dir.path()).unwrap_err();
        assert_eq!(e.field, "model");
        let e = CampaignSpec::from_toml_str(
            "name = \"x\"\nmodel = \"m\"\nchainz = 3\n",
            "a.toml",
            dir.path(),
        )
        .unwrap_err();
        assert!(e.message.contains("chainz"), "{e}");
        assert!(e.message.contains("a.toml"), "{e}");
    }

    #[test]
    fn the_law_is_the_papers_unless_loop_names_another() {
        let parse = parse_model_campaign;
        let s = parse("").unwrap();
        assert_eq!(s.loop_config.law.kind, twintune_control::LawKind::Paper);
        let s = parse("[loop]\nlaw = \"threshold\"\n").unwrap();
        assert_eq!(s.loop_config.law.kind, twintune_control::LawKind::Threshold);
        // a stored spec from before laws (JSON without `law`) reads as the
        // paper's
        let mut v = serde_json::to_value(&s).unwrap();
        let lc = v["loop_config"].as_object_mut().unwrap();
        assert!(lc.remove("law").is_some() && lc.remove("still_um").is_some());
        let old: CampaignSpec = serde_json::from_value(v).unwrap();
        assert_eq!(old.loop_config.law.kind, twintune_control::LawKind::Paper);
        assert_eq!(old.loop_config.law.still_um, 0.1);
        let e = parse("[loop]\nlaw = \"pid\"\n").unwrap_err();
        assert!(
            e.message.contains("law") && e.message.contains("pid"),
            "{e}"
        );
        let e = parse("[loop]\nstill_um = 0.0\n")
            .and_then(|s| s.validate())
            .unwrap_err();
        assert!(e.to_string().contains("still_um"), "{e}");
    }

    /// What must hold: a spec pins the thermal law's drift as `[loop.drift]`,
    /// a drift under another law or with an unknown key is refused naming
    /// it, and a spec without one has none (the campaign's model gives it).
    #[test]
    fn a_spec_pins_the_thermal_laws_drift_in_loop_drift() {
        let parse = parse_model_campaign;
        let s = parse("[loop]\nlaw = \"thermal\"\n[loop.drift]\ndecay = 0.86\num_per_v2 = -4e-6\n")
            .unwrap();
        s.validate().unwrap();
        let d = s.loop_config.law.drift.expect("the pinned drift");
        assert_eq!((d.decay, d.um_per_v2), (0.86, -4e-6));
        assert_eq!(
            parse("[loop]\nlaw = \"thermal\"\n")
                .unwrap()
                .loop_config
                .law
                .drift,
            None
        );
        let e =
            parse("[loop]\nlaw = \"threshold\"\n[loop.drift]\ndecay = 0.86\num_per_v2 = -4e-6\n")
                .and_then(|s| s.validate())
                .unwrap_err();
        assert!(e.to_string().contains("drift"), "{e}");
        let e = parse("[loop]\nlaw = \"thermal\"\n[loop.drift]\ndecay = 0.86\ngain = 1.0\n")
            .unwrap_err();
        assert!(e.message.contains("gain"), "{e}");
    }

    #[test]
    fn start_and_bounds_are_the_laws_parameters() {
        let parse = parse_model_campaign;
        // no [start] or [bounds]: the law's P[0] and Lambda
        let s = parse("[loop]\nlaw = \"threshold\"\n").unwrap();
        assert_eq!(s.start, LawKind::Threshold.start());
        assert_eq!(s.bounds, ParamBounds::default_for(LawKind::Threshold));
        s.validate().unwrap();
        // a table names every parameter of the law and no other
        let start: String = LawKind::Paper
            .start()
            .iter()
            .map(|(n, v)| format!("{n} = {v}\n"))
            .collect();
        let s = parse(&format!("[start]\n{start}")).unwrap();
        assert_eq!(s.start, ControllerParams::paper_simulated());
        let e = parse(&format!("[start]\n{start}gain = 1.0\n")).unwrap_err();
        assert_eq!(e.field, "start.gain");
        assert!(e.message.contains("paper law has no parameter"), "{e}");
        let e = parse(&format!("[start]\n{}", start.replace("kp_e = 2.075\n", ""))).unwrap_err();
        assert_eq!(e.field, "start.kp_e");
        assert!(e.message.contains("missing"), "{e}");
        let e = parse(&format!("[start]\n{}", start.replace("1.8", "-1.0"))).unwrap_err();
        assert_eq!(e.field, "start.kp_c");
        let e = parse("[bounds]\nkp_c = [0.0, 1.0]\n").unwrap_err();
        assert_eq!(e.field, "bounds.ki_c");
        assert!(e.message.contains("missing"), "{e}");
        let e = parse("[start]\nkp_c = \"fast\"\n").unwrap_err();
        assert!(
            e.message.contains("kp_c") || e.message.contains("invalid type"),
            "{e}"
        );
    }

    #[test]
    fn a_stored_spec_round_trips_and_its_tables_are_checked_against_the_law() {
        let mut s = CampaignSpec::example();
        s.loop_config.law.kind = LawKind::Threshold;
        s.start = s.start.under(LawKind::Threshold).unwrap();
        s.bounds = ParamBounds::default_for(LawKind::Threshold);
        let json = serde_json::to_value(&s).unwrap();
        // tables by name, as before laws declared them
        assert_eq!(json["start"]["ki_c"], 266.78);
        assert_eq!(json["bounds"]["ki_e"][1], 400.0);
        let back: CampaignSpec = serde_json::from_value(json.clone()).unwrap();
        assert_eq!(back, s);
        let mut bad = json;
        bad["start"]["gain"] = 1.0.into();
        let e = serde_json::from_value::<CampaignSpec>(bad).unwrap_err();
        assert!(e.to_string().contains("start.gain"), "{e}");
    }

    #[test]
    fn example_campaign_file_is_valid() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../examples/campaign.toml");
        let s = CampaignSpec::from_toml_file(&path).unwrap();
        s.validate().unwrap();
        assert_eq!(s.iterations, 1000);
        assert_eq!(s.loop_config.weights.ke, 20.0);
        assert!(matches!(s.plant, PlantSpec::Crystal { .. }));
    }
}
