//! Rig commands: `rig-agent` (attach a device to a coordinator) and
//! `rig list`. Each handler returns the process exit code: 0 success, 1
//! failure, 2 bad input.

use std::time::{Duration, SystemTime, UNIX_EPOCH};

use clap::{Args, Subcommand};
use serde::Serialize;
use twintune_control::Label;
use twintune_proto::pb::rig_service_client::RigServiceClient;
use twintune_proto::{MAX_MESSAGE_BYTES, pb};
use twintune_rig_agent::AgentConfig;
use twintune_rig_client::{DeviceUrl, SafetyLimits};

use crate::cluster::{CoordinatorAddr, DEFAULT_COORDINATOR};
use crate::exit::{InputContext, input_error};

#[derive(Args, Debug)]
pub struct RigAgentArgs {
    /// Coordinator URL.
    #[arg(long, env = "TWINTUNE_COORDINATOR", default_value = DEFAULT_COORDINATOR)]
    pub coordinator: String,
    #[command(flatten)]
    pub auth: crate::auth::ClientAuthArgs,
    /// Name of this rig in the cluster (1-64 of letters, digits, '-', '_', '.').
    #[arg(long)]
    pub rig_id: String,
    /// The actuator: tcp://HOST:PORT, serial:PATH[?baud=N] or sim:CRYSTAL.toml.
    #[arg(long, value_name = "URL")]
    pub device: String,
    /// Label of the mounted crystal [default: the crystal file's name for sim:, else the device id].
    #[arg(long, value_name = "LABEL")]
    pub crystal: Option<String>,
    /// Largest |volts| of one pulse; the device's own limit may be tighter.
    #[arg(long, value_name = "V", default_value_t = 400.0)]
    pub vmax: f64,
    /// Shortest time between two pulses; the device's own may be longer.
    #[arg(long, value_name = "MS", default_value_t = 500)]
    pub min_interval_ms: u64,
    /// Cooling: the pause after each control iteration (the paper: 2.5 s).
    #[arg(
        long,
        visible_alias = "sleep-ms",
        value_name = "MS",
        default_value_t = 2500
    )]
    pub cooling_ms: u64,
    /// Divides --min-interval-ms and --cooling-ms, for a simulated or fast device.
    #[arg(long, value_name = "X", default_value_t = 1.0)]
    pub time_scale: f64,
    /// Most pulses in one job (a collection or a trial).
    #[arg(long, value_name = "N", default_value_t = 20_000)]
    pub max_pulses: u64,
    /// Run noise seed of a sim: crystal.
    #[arg(long, value_name = "S", default_value_t = 0)]
    pub seed: u64,
    /// Longest wait for a device reply.
    #[arg(long, value_name = "MS", default_value_t = 10_000)]
    pub device_timeout_ms: u64,
    /// Send RESET when opening the device, clearing an e-stop an earlier session left.
    #[arg(long)]
    pub reset_estop: bool,
}

impl RigAgentArgs {
    fn config(&self) -> anyhow::Result<AgentConfig> {
        let rig_id: Label = self
            .rig_id
            .parse()
            .map_err(|e| input_error(format!("--rig-id {e}")))?;
        let device: DeviceUrl = self.device.parse().input("--device")?;
        let crystal: Option<Label> = self
            .crystal
            .as_deref()
            .map(str::parse)
            .transpose()
            .map_err(|e| input_error(format!("--crystal {e}")))?;
        if !(self.vmax.is_finite() && self.vmax > 0.0) {
            return Err(input_error(format!(
                "--vmax must be finite and > 0, got {}",
                self.vmax
            )));
        }
        if !(self.time_scale.is_finite() && self.time_scale > 0.0) {
            return Err(input_error(format!(
                "--time-scale must be finite and > 0, got {}",
                self.time_scale
            )));
        }
        if self.max_pulses == 0 {
            return Err(input_error("--max-pulses must be at least 1"));
        }
        if self.device_timeout_ms == 0 {
            return Err(input_error("--device-timeout-ms must be at least 1"));
        }
        let scaled = |ms: u64| Duration::from_secs_f64(ms as f64 / 1000.0 / self.time_scale);
        let mut config = AgentConfig::new(&self.coordinator, rig_id, device);
        config.crystal = crystal.map(String::from);
        config.limits = SafetyLimits {
            vmax_volts: self.vmax,
            min_interval: scaled(self.min_interval_ms),
            max_pulses_per_trial: self.max_pulses,
        };
        config.cooling = scaled(self.cooling_ms);
        config.device_timeout = Duration::from_millis(self.device_timeout_ms);
        config.sim_seed = self.seed;
        config.reset_estop = self.reset_estop;
        config.security = self.auth.security()?;
        Ok(config)
    }
}

pub async fn rig_agent(args: RigAgentArgs) -> anyhow::Result<i32> {
    let config = args.config()?;
    twintune_rig_agent::run(config, crate::local::shutdown_signal()).await?;
    Ok(0)
}

#[derive(Args, Debug)]
pub struct RigArgs {
    #[command(flatten)]
    pub addr: CoordinatorAddr,
    #[command(subcommand)]
    pub command: RigCommand,
}

#[derive(Subcommand, Debug)]
pub enum RigCommand {
    /// Rigs the coordinator knows: id, device, crystal, state, limits, last seen.
    List {
        #[arg(long)]
        json: bool,
    },
}

/// `RigStatus` for `--json`.
#[derive(Serialize)]
struct RigJson<'a> {
    rig_id: &'a str,
    device_id: &'a str,
    firmware: &'a str,
    crystal: &'a str,
    state: &'a str,
    /// Why the rig takes no job (an e-stop it holds); empty when it takes jobs.
    hold: &'a str,
    online: bool,
    campaign_id: &'a str,
    last_seen_unix_ms: u64,
    limits: Option<LimitsJson>,
    telemetry: Option<TelemetryJson<'a>>,
}

#[derive(Serialize)]
struct LimitsJson {
    vmax_volts: f64,
    min_interval_ms: u64,
    max_pulses_per_trial: u64,
}

#[derive(Serialize)]
struct TelemetryJson<'a> {
    position_um: f64,
    temperature_c: Option<f64>,
    pulses_fired: u64,
    estopped: bool,
    job_id: &'a str,
    job_done: u64,
    job_total: u64,
}

impl<'a> From<&'a pb::RigStatus> for RigJson<'a> {
    fn from(r: &'a pb::RigStatus) -> Self {
        RigJson {
            rig_id: &r.rig_id,
            device_id: &r.device_id,
            firmware: &r.firmware,
            crystal: &r.crystal,
            state: &r.state,
            hold: &r.hold,
            online: r.online,
            campaign_id: &r.campaign_id,
            last_seen_unix_ms: r.last_seen_unix_ms,
            limits: r.limits.as_ref().map(|l| LimitsJson {
                vmax_volts: l.vmax_volts,
                min_interval_ms: l.min_interval_ms,
                max_pulses_per_trial: l.max_pulses_per_trial,
            }),
            telemetry: r.telemetry.as_ref().map(|t| TelemetryJson {
                position_um: t.position_um,
                temperature_c: t.temperature_c,
                pulses_fired: t.pulses_fired,
                estopped: t.estopped,
                job_id: &t.job_id,
                job_done: t.job_done,
                job_total: t.job_total,
            }),
        }
    }
}

/// "3 s ago", "12 min ago"; "-" when never seen.
fn ago(unix_ms: u64, now_ms: u64) -> String {
    if unix_ms == 0 {
        return "-".into();
    }
    let s = now_ms.saturating_sub(unix_ms) / 1000;
    match s {
        0..120 => format!("{s} s ago"),
        120..7200 => format!("{} min ago", s / 60),
        _ => format!("{} h ago", s / 3600),
    }
}

fn table(rigs: &[pb::RigStatus], now_ms: u64) -> String {
    let mut rows = vec![[
        "RIG".to_string(),
        "DEVICE".into(),
        "CRYSTAL".into(),
        "STATE".into(),
        "VMAX".into(),
        "LAST SEEN".into(),
    ]];
    for r in rigs {
        rows.push([
            r.rig_id.clone(),
            r.device_id.clone(),
            r.crystal.clone(),
            r.state.clone(),
            r.limits
                .as_ref()
                .map_or("-".into(), |l| format!("{} V", l.vmax_volts)),
            ago(r.last_seen_unix_ms, now_ms),
        ]);
    }
    let widths: Vec<usize> = (0..6)
        .map(|c| rows.iter().map(|r| r[c].len()).max().unwrap_or(0))
        .collect();
    rows.iter()
        .map(|r| {
            let cells: Vec<String> = r
                .iter()
                .zip(&widths)
                .map(|(cell, w)| format!("{cell:<w$}"))
                .collect();
            format!("{}\n", cells.join("  ").trim_end())
        })
        .collect()
}

pub async fn rig(args: RigArgs) -> anyhow::Result<i32> {
    match args.command {
        RigCommand::List { json } => {
            let channel = args.addr.channel().await?;
            let rigs = RigServiceClient::new(channel)
                .max_decoding_message_size(MAX_MESSAGE_BYTES)
                .list(pb::ListRigsRequest {})
                .await
                .map_err(|s| anyhow::anyhow!("listing rigs: {} ({:?})", s.message(), s.code()))?
                .into_inner()
                .rigs;
            if json {
                let v: Vec<RigJson> = rigs.iter().map(RigJson::from).collect();
                println!("{}", serde_json::to_string_pretty(&v)?);
            } else {
                let now_ms = SystemTime::now()
                    .duration_since(UNIX_EPOCH)
                    .map_or(0, |d| d.as_millis() as u64);
                print!("{}", table(&rigs, now_ms));
            }
            Ok(0)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        args: RigAgentArgs,
    }

    fn config(extra: &[&str]) -> anyhow::Result<AgentConfig> {
        let mut argv = vec!["t", "--rig-id", "rig-1", "--device", "tcp://127.0.0.1:7878"];
        argv.extend_from_slice(extra);
        Cli::try_parse_from(argv).unwrap().args.config()
    }

    fn is_input_error(r: anyhow::Result<AgentConfig>) -> String {
        let e = r.expect_err("refused");
        assert!(
            e.chain().any(|c| c.is::<crate::exit::InputError>()),
            "exit 2: {e:#}"
        );
        format!("{e:#}")
    }

    #[test]
    fn defaults_are_the_real_rigs_and_time_scale_divides_both_waits() {
        let c = config(&[]).unwrap();
        assert_eq!(c.limits.vmax_volts, 400.0);
        assert_eq!(c.limits.min_interval, Duration::from_millis(500));
        assert_eq!(c.cooling, Duration::from_millis(2500));
        assert_eq!(c.limits.max_pulses_per_trial, 20_000);
        let c = config(&["--time-scale", "10", "--vmax", "150"]).unwrap();
        assert_eq!(c.limits.min_interval, Duration::from_millis(50));
        assert_eq!(c.cooling, Duration::from_millis(250));
        assert_eq!(c.limits.vmax_volts, 150.0);
    }

    #[test]
    fn cooling_ms_keeps_its_old_name_sleep_ms() {
        assert_eq!(
            config(&["--cooling-ms", "100"]).unwrap().cooling,
            Duration::from_millis(100)
        );
        assert_eq!(
            config(&["--sleep-ms", "100"]).unwrap().cooling,
            Duration::from_millis(100)
        );
    }

    #[test]
    fn bad_input_is_an_input_error_naming_the_flag() {
        assert!(is_input_error(config(&["--time-scale", "0"])).starts_with("--time-scale"));
        assert!(is_input_error(config(&["--vmax", "NaN"])).starts_with("--vmax"));
        assert!(is_input_error(config(&["--crystal", "a b"])).starts_with("--crystal"));
        assert!(is_input_error(config(&["--max-pulses", "0"])).starts_with("--max-pulses"));
        let e = Cli::try_parse_from(["t", "--rig-id", "r/1", "--device", "sim:x.toml"])
            .unwrap()
            .args
            .config();
        assert!(is_input_error(e).starts_with("--rig-id \"r/1\""));
        let e = Cli::try_parse_from(["t", "--rig-id", "r1", "--device", "http://x:1"])
            .unwrap()
            .args
            .config();
        assert!(is_input_error(e).starts_with("--device: device url \"http://x:1\""));
    }

    #[test]
    fn table_lists_every_rig_with_its_state_and_last_seen() {
        let rig = |id: &str, state: &str, seen: u64| pb::RigStatus {
            rig_id: id.into(),
            device_id: format!("dev-{id}"),
            crystal: "default".into(),
            state: state.into(),
            limits: Some(pb::RigLimits {
                vmax_volts: 400.0,
                min_interval_ms: 500,
                max_pulses_per_trial: 10,
            }),
            last_seen_unix_ms: seen,
            ..Default::default()
        };
        let out = table(
            &[rig("a", "idle", 99_000), rig("bb", "offline", 0)],
            100_500,
        );
        assert_eq!(
            out,
            "RIG  DEVICE  CRYSTAL  STATE    VMAX   LAST SEEN\n\
             a    dev-a   default  idle     400 V  1 s ago\n\
             bb   dev-bb  default  offline  400 V  -\n"
        );
        assert_eq!(ago(1, 3 * 3600 * 1000), "2 h ago");
        assert_eq!(ago(1, 300_001), "5 min ago");
    }
}
