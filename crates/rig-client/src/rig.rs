//! Any rig a [`DeviceUrl`] names as one plant type: [`RigPlant`] opens the
//! URL and forwards to the wire device or the in-process crystal behind it.

use std::io::{Read, Write};
use std::time::Duration;

use twintune_control::{BatchPlant, PlantError};
use twintune_line_protocol::ErrorCode;

use crate::{
    DeviceInfo, DevicePlant, DeviceUrl, DriverError, LineDriver, OpenError, Reading, Safety,
    SafetyLimits, SimPlant,
};

/// How to open a rig from its [`DeviceUrl`].
#[derive(Clone, Copy, Debug)]
pub struct RigConfig {
    pub limits: SafetyLimits,
    /// Wall-time sleep after each control iteration, on a wire device and
    /// on `sim:` alike.
    pub cooling: Duration,
    /// Connect, read and write timeout of a wire device.
    pub timeout: Duration,
    /// Run noise seed of an in-process crystal (`sim:`).
    pub sim_seed: u64,
}

/// A byte stream a wire device can sit behind.
pub trait Transport: Read + Write + Send {}
impl<T: Read + Write + Send> Transport for T {}

/// Any rig a [`DeviceUrl`] names, as one plant type.
pub enum RigPlant {
    Wire(DevicePlant<Box<dyn Transport>>),
    Sim(SimPlant),
}

impl RigPlant {
    pub fn open(url: &DeviceUrl, config: &RigConfig) -> Result<RigPlant, OpenError> {
        let wire = |driver: LineDriver<Box<dyn Transport>>| -> Result<RigPlant, OpenError> {
            Ok(RigPlant::Wire(DevicePlant::open(
                driver,
                config.limits,
                config.cooling,
            )?))
        };
        match url {
            DeviceUrl::Tcp { host, port } => {
                let d = LineDriver::connect_tcp(host, *port, config.timeout)?;
                wire(LineDriver::new(
                    Box::new(d.into_inner()) as Box<dyn Transport>
                ))
            }
            DeviceUrl::Serial { path, baud } => {
                let d = LineDriver::open_serial(path, *baud, config.timeout)?;
                wire(LineDriver::new(
                    Box::new(d.into_inner()) as Box<dyn Transport>
                ))
            }
            DeviceUrl::Sim { crystal } => Ok(RigPlant::Sim(
                SimPlant::open(crystal, config.sim_seed, config.limits)?
                    .with_cooling(config.cooling),
            )),
        }
    }

    /// Who the device is: its `HELLO` for a wire device; for `sim:` the
    /// crystal's device id and firmware `sim`.
    pub fn info(&self) -> DeviceInfo {
        match self {
            RigPlant::Wire(p) => p.info().clone(),
            RigPlant::Sim(p) => DeviceInfo {
                device_id: p.batch().crystal(0).device_id(),
                firmware: "sim".into(),
            },
        }
    }

    /// See [`DevicePlant::device_refusal`]; an in-process crystal never refuses on its own.
    pub fn device_refusal(&self) -> Option<ErrorCode> {
        match self {
            RigPlant::Wire(p) => p.device_refusal(),
            RigPlant::Sim(_) => None,
        }
    }

    /// The in-process crystal of `sim:`, to read its temperature without a
    /// measurement (which would advance its virtual clock); `None` for a wire
    /// device (ask it with `TEMP?`).
    pub fn sim_crystal(&self) -> Option<&twintune_crystal::Crystal> {
        match self {
            RigPlant::Wire(_) => None,
            RigPlant::Sim(p) => Some(p.batch().crystal(0)),
        }
    }

    /// `POS?` and `TEMP?` on a wire device, for telemetry between jobs;
    /// `None` for a device on its own clock (one that reports no minimum
    /// interval, a simulator): there every `POS?` is a control iteration of
    /// the crystal's time, so reading it between jobs would move the crystal
    /// on by as many iterations as the wall clock happened to allow, and no
    /// run would repeat. Such a device is read within jobs only.
    pub fn read_telemetry(&mut self) -> Result<Option<(Reading, f64)>, DriverError> {
        match self {
            RigPlant::Wire(p) if p.device_limits().min_interval.is_zero() => Ok(None),
            RigPlant::Wire(p) => {
                let reading = p.driver().position()?;
                let celsius = p.driver().temperature()?;
                Ok(Some((reading, celsius)))
            }
            RigPlant::Sim(_) => Ok(None),
        }
    }

    /// `BYE` on a wire device.
    pub fn close(self) -> Result<(), DriverError> {
        match self {
            RigPlant::Wire(p) => p.close(),
            RigPlant::Sim(_) => Ok(()),
        }
    }

    pub fn safety(&self) -> &Safety {
        match self {
            RigPlant::Wire(p) => p.safety(),
            RigPlant::Sim(p) => p.safety(),
        }
    }

    pub fn start_trial(&mut self) {
        match self {
            RigPlant::Wire(p) => p.start_trial(),
            RigPlant::Sim(p) => p.start_trial(),
        }
    }

    pub fn estop(&mut self) -> Result<(), DriverError> {
        match self {
            RigPlant::Wire(p) => p.estop(),
            RigPlant::Sim(p) => {
                p.estop();
                Ok(())
            }
        }
    }

    pub fn reset(&mut self) -> Result<(), DriverError> {
        match self {
            RigPlant::Wire(p) => p.reset(),
            RigPlant::Sim(p) => {
                p.reset();
                Ok(())
            }
        }
    }
}

impl BatchPlant for RigPlant {
    fn batch_size(&self) -> usize {
        1
    }

    fn measure(&mut self, positions_um: &mut [f64]) -> Result<(), PlantError> {
        match self {
            RigPlant::Wire(p) => p.measure(positions_um),
            RigPlant::Sim(p) => p.measure(positions_um),
        }
    }

    fn step(&mut self, volts: &[Option<f64>], positions_um: &mut [f64]) -> Result<(), PlantError> {
        match self {
            RigPlant::Wire(p) => p.step(volts, positions_um),
            RigPlant::Sim(p) => p.step(volts, positions_um),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::start_rig_sim;
    use twintune_crystal::{CrystalBatch, CrystalParams};

    /// A fixed command sequence: contractions, expansions, idle steps, small
    /// sub-threshold pulses and odd voltages that need every digit on the wire.
    fn commands() -> Vec<Option<f64>> {
        (0..120)
            .map(|k| match k % 7 {
                0 | 4 => None,
                1 => Some(180.0 + 1.7 * k as f64),
                2 => Some(-(250.0 + 0.1 * k as f64)),
                3 => Some(330.123456789),
                5 => Some(-399.9999999999),
                _ => Some(std::f64::consts::PI * 20.0),
            })
            .collect()
    }

    fn run(plant: &mut dyn BatchPlant, commands: &[Option<f64>]) -> Vec<u64> {
        let mut y = [0.0];
        plant.measure(&mut y).unwrap();
        let mut out = vec![y[0].to_bits()];
        for &c in commands {
            plant.step(&[c], &mut y).unwrap();
            out.push(y[0].to_bits());
        }
        out
    }

    #[test]
    fn same_seed_gives_bit_identical_positions_in_process_and_over_tcp() {
        let params = CrystalParams::default_crystal();
        let seed = 20240917;
        let commands = commands();
        let agent = SafetyLimits {
            vmax_volts: 400.0,
            min_interval: Duration::ZERO,
            max_pulses_per_trial: 1000,
        };

        let in_process = run(&mut CrystalBatch::new(&params, seed, 1), &commands);

        let sim = start_rig_sim(&params, seed, twintune_rig_sim::ClockMode::default());
        let config = RigConfig {
            limits: agent,
            cooling: Duration::ZERO,
            timeout: Duration::from_secs(5),
            sim_seed: 0,
        };
        let url = DeviceUrl::Tcp {
            host: "127.0.0.1".into(),
            port: sim.port,
        };
        let mut wire = RigPlant::open(&url, &config).unwrap();
        let over_tcp = run(&mut wire, &commands);

        let mut sim_plant = SimPlant::new(&params, seed, agent).unwrap();
        let sim_in_process = run(&mut sim_plant, &commands);

        let positions: Vec<f64> = in_process.iter().map(|&b| f64::from_bits(b)).collect();
        let spread = positions.iter().cloned().fold(f64::MIN, f64::max)
            - positions.iter().cloned().fold(f64::MAX, f64::min);
        assert!(
            spread > 10.0,
            "the sequence moves the crystal: spread {spread} um"
        );
        assert_eq!(
            over_tcp, in_process,
            "rig-sim over TCP diverged from the in-process crystal"
        );
        assert_eq!(sim_in_process, in_process);
    }

    #[test]
    fn a_device_on_its_own_clock_is_not_read_between_jobs() {
        let params = CrystalParams::default_crystal();
        let config = RigConfig {
            limits: SafetyLimits {
                vmax_volts: 400.0,
                min_interval: Duration::ZERO,
                max_pulses_per_trial: 10,
            },
            cooling: Duration::ZERO,
            timeout: Duration::from_secs(5),
            sim_seed: 0,
        };
        let open = |mode| {
            let sim = start_rig_sim(&params, 1, mode);
            let url = DeviceUrl::Tcp {
                host: "127.0.0.1".into(),
                port: sim.port,
            };
            (RigPlant::open(&url, &config).unwrap(), sim)
        };
        // virtual clock: a POS? would be a control iteration of its time
        let (mut plant, _sim) = open(twintune_rig_sim::ClockMode::default());
        assert!(plant.read_telemetry().unwrap().is_none());
        // on the wall clock reading is only looking
        let (mut plant, _sim) = open(twintune_rig_sim::ClockMode::Realtime {
            settle: Duration::from_millis(1),
        });
        let (reading, celsius) = plant.read_telemetry().unwrap().expect("a reading");
        assert!(reading.position_um.is_finite() && celsius.is_finite());
    }

    #[test]
    fn sim_url_opens_the_crystal_file_in_process() {
        let params = CrystalParams::default_crystal();
        let path =
            std::env::temp_dir().join(format!("twintune-driver-test-{}.toml", std::process::id()));
        std::fs::write(&path, params.to_toml_string()).unwrap();
        let limits = SafetyLimits {
            vmax_volts: 300.0,
            min_interval: Duration::ZERO,
            max_pulses_per_trial: 10,
        };
        let config = RigConfig {
            limits,
            cooling: Duration::ZERO,
            timeout: Duration::from_secs(1),
            sim_seed: 3,
        };
        let mut plant = RigPlant::open(
            &DeviceUrl::Sim {
                crystal: path.clone(),
            },
            &config,
        )
        .unwrap();
        std::fs::remove_file(&path).unwrap();
        let mut y = [0.0];
        plant.step(&[Some(250.0)], &mut y).unwrap();
        assert!(matches!(
            plant.step(&[Some(301.0)], &mut y),
            Err(PlantError::Refused { .. })
        ));
        assert_eq!(plant.safety().pulses_this_trial(), 1);

        let missing = DeviceUrl::Sim {
            crystal: "/nonexistent/crystal.toml".into(),
        };
        let e = RigPlant::open(&missing, &config).err().unwrap().to_string();
        assert!(e.contains("/nonexistent/crystal.toml"), "{e}");
    }
}
