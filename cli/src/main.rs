//! `twintune`: the one binary. `main` parses, sets up tracing and dispatches;
//! every command's work lives in its module or in the role crates.

mod auth;
mod check;
mod cluster;
mod exit;
mod local;
mod model;
mod optimize;
mod params_file;
mod plant;
mod report;
mod rig;
mod tune;

use clap::{Parser, Subcommand};

use exit::report_and_exit;

#[derive(Parser)]
#[command(
    name = "twintune",
    version,
    about = "Tune event-based controllers of FSMA actuators by numerical optimisation"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// The whole procedure in one process: collect, train, optimise, validate, refine, report.
    Tune(tune::TuneArgs),
    /// Run one closed loop on a crystal, a surrogate model or a device.
    Simulate(local::SimulateArgs),
    /// Serve the simulated crystal as a device speaking the rig line protocol v1.
    RigSim(local::RigSimArgs),
    /// Measured actuator data.
    Dataset {
        #[command(subcommand)]
        command: local::DatasetCommand,
    },
    /// Run the coordinator: campaigns, chains and populations, leases to workers, state in Redis.
    Coordinator(cluster::CoordinatorArgs),
    /// Run a stateless worker that evaluates batches for a coordinator.
    Worker(cluster::WorkerArgs),
    /// Attach an actuator to a coordinator: runs its collections and trials within the rig's limits.
    RigAgent(rig::RigAgentArgs),
    /// Rigs attached to a coordinator.
    Rig(rig::RigArgs),
    /// Submit, watch and inspect tuning campaigns on a coordinator.
    Campaign(cluster::CampaignArgs),
    /// Optimise the controller parameters in simulation (random walk or GA).
    Optimize(optimize::OptimizeArgs),
    /// The burn surrogate of the actuator.
    Model {
        #[command(subcommand)]
        command: ModelCommand,
    },
}

impl Command {
    /// The subcommand as typed: `twintune-NAME` is the default service name
    /// of its traces.
    fn name(&self) -> &'static str {
        match self {
            Command::Tune(_) => "tune",
            Command::Simulate(_) => "simulate",
            Command::RigSim(_) => "rig-sim",
            Command::Dataset { .. } => "dataset",
            Command::Coordinator(_) => "coordinator",
            Command::Worker(_) => "worker",
            Command::RigAgent(_) => "rig-agent",
            Command::Rig(_) => "rig",
            Command::Campaign(_) => "campaign",
            Command::Optimize(_) => "optimize",
            Command::Model { .. } => "model",
        }
    }
}

#[derive(Subcommand)]
enum ModelCommand {
    /// Train a surrogate on measured data and write one model file.
    Train(model::TrainArgs),
    /// Join model files trained on the same data (other seeds) into one
    /// ensemble file, scored by the mean over its members.
    Ensemble(model::EnsembleArgs),
    /// Teacher-forced and free-run errors of a model on held-out data (Table 1).
    Eval(model::EvalArgs),
    /// Upload a model file to a coordinator (stored by its content hash).
    Upload(model::UploadArgs),
    /// Models stored on a coordinator.
    List(model::ListArgs),
    /// Closed-loop check against a device: a panel of controllers on the model and on the device, J, events and dead zones side by side.
    Check(check::CheckArgs),
}

fn main() {
    let cli = Cli::parse();
    // Dropped (spans flushed) before report_and_exit, which runs no destructors.
    let telemetry = twintune_telemetry::init(&format!("twintune-{}", cli.command.name()));
    let result = match cli.command {
        Command::Tune(args) => tune::tune(args),
        Command::Simulate(args) => local::simulate(args),
        Command::RigSim(args) => local::rig_sim(args),
        Command::Dataset { command } => local::dataset(command),
        Command::Optimize(args) => optimize::optimize(args),
        Command::Model {
            command: ModelCommand::Train(args),
        } => model::train(args),
        Command::Model {
            command: ModelCommand::Ensemble(args),
        } => model::ensemble(args),
        Command::Model {
            command: ModelCommand::Eval(args),
        } => model::eval(args),
        Command::Model {
            command: ModelCommand::Upload(args),
        } => block_on(model::upload(args)),
        Command::Model {
            command: ModelCommand::List(args),
        } => block_on(model::list(args)),
        Command::Model {
            command: ModelCommand::Check(args),
        } => check::check(args),
        Command::Coordinator(args) => block_on(cluster::coordinator(args)),
        Command::Worker(args) => block_on(cluster::worker(args)),
        Command::RigAgent(args) => block_on(rig::rig_agent(args)),
        Command::Rig(args) => block_on(rig::rig(args)),
        Command::Campaign(args) => block_on(cluster::campaign(args)),
    };
    drop(telemetry);
    report_and_exit(result)
}

/// Runs an async command on a multi-threaded runtime.
fn block_on(fut: impl std::future::Future<Output = anyhow::Result<i32>>) -> anyhow::Result<i32> {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?
        .block_on(fut)
}
