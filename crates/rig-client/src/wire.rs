//! A rig over the line protocol as a plant: [`DevicePlant`] sends a pulse
//! only after [`Safety`] allowed it, and maps the device's refusals.

use std::io::{Read, Write};
use std::time::{Duration, Instant};

use tracing::{debug, warn};
use twintune_control::{BatchPlant, PlantError};
use twintune_crystal::CrystalError;
use twintune_line_protocol::ErrorCode;

use crate::safety::refused;
use crate::{DeviceInfo, DeviceLimits, DriverError, LineDriver, Safety, SafetyError, SafetyLimits};

/// A rig over the line protocol as a [`BatchPlant`] of one candidate.
///
/// `measure()` is `POS?`; `step(Some(v))` checks [`Safety`] then sends
/// `FIRE v` (the position is the one in `FIRED`); `step(None)` is `POS?`.
/// After each step the plant sleeps `cooling` (the paper's 2.5 s; zero for a
/// simulated device on a virtual clock).
pub struct DevicePlant<S> {
    driver: LineDriver<S>,
    safety: Safety,
    info: DeviceInfo,
    device_limits: DeviceLimits,
    cooling: Duration,
    /// The code of the device's refusal of the last pulse, if it refused it.
    device_refusal: Option<ErrorCode>,
}

#[derive(Debug, thiserror::Error)]
pub enum OpenError {
    #[error(transparent)]
    Driver(#[from] DriverError),
    #[error(transparent)]
    Safety(#[from] SafetyError),
    #[error(transparent)]
    Crystal(#[from] CrystalError),
}

impl<S: Read + Write> DevicePlant<S> {
    /// Opens the session (`HELLO 1`, `LIMITS?`) and sets up the safety limits.
    pub fn open(
        mut driver: LineDriver<S>,
        agent: SafetyLimits,
        cooling: Duration,
    ) -> Result<Self, OpenError> {
        let info = driver.hello()?;
        let device_limits = driver.limits()?;
        let safety = Safety::new(agent, device_limits)?;
        debug!(device = %info.device_id, firmware = %info.firmware, ?device_limits, limits = ?safety.limits(), "device session opened");
        Ok(DevicePlant {
            driver,
            safety,
            info,
            device_limits,
            cooling,
            device_refusal: None,
        })
    }

    pub fn info(&self) -> &DeviceInfo {
        &self.info
    }

    pub fn device_limits(&self) -> DeviceLimits {
        self.device_limits
    }

    pub fn safety(&self) -> &Safety {
        &self.safety
    }

    /// Why the device itself refused the last pulse (`ERR LIMIT`, `BUSY` or
    /// `ESTOP`), when it did; `None` after any other step.
    pub fn device_refusal(&self) -> Option<ErrorCode> {
        self.device_refusal
    }

    /// Starts a new trial's pulse budget.
    pub fn start_trial(&mut self) {
        self.safety.start_trial();
    }

    /// The driver, for `TEMP?` and friends.
    pub fn driver(&mut self) -> &mut LineDriver<S> {
        &mut self.driver
    }

    /// E-stops locally first (so nothing more is sent even if the wire fails), then on the device.
    pub fn estop(&mut self) -> Result<(), DriverError> {
        self.safety.set_estopped(true);
        self.driver.estop()
    }

    /// Clears the device's e-stop, then the local one.
    pub fn reset(&mut self) -> Result<(), DriverError> {
        self.driver.reset()?;
        self.safety.set_estopped(false);
        Ok(())
    }

    /// Ends the session.
    pub fn close(mut self) -> Result<(), DriverError> {
        self.driver.bye()
    }

    fn check_len(got: usize) -> Result<(), PlantError> {
        if got != 1 {
            return Err(PlantError::BatchMismatch { plant: 1, got });
        }
        Ok(())
    }
}

fn device_error(e: DriverError) -> PlantError {
    PlantError::Device(e.to_string())
}

impl<S: Read + Write> BatchPlant for DevicePlant<S> {
    fn batch_size(&self) -> usize {
        1
    }

    fn measure(&mut self, positions_um: &mut [f64]) -> Result<(), PlantError> {
        Self::check_len(positions_um.len())?;
        positions_um[0] = self.driver.position().map_err(device_error)?.position_um;
        Ok(())
    }

    fn step(&mut self, volts: &[Option<f64>], positions_um: &mut [f64]) -> Result<(), PlantError> {
        Self::check_len(volts.len())?;
        Self::check_len(positions_um.len())?;
        self.device_refusal = None;
        let reading = match volts[0] {
            Some(v) => {
                let now = Instant::now();
                self.safety.check(v, now).map_err(|r| refused(v, r))?;
                self.safety.record_fire(now);
                match self.driver.fire(v) {
                    Ok(reading) => reading,
                    // The device's own limits held: nothing fired.
                    Err(
                        e @ DriverError::Device {
                            code: code @ (ErrorCode::Limit | ErrorCode::Busy | ErrorCode::Estop),
                            ..
                        },
                    ) => {
                        warn!(volts = v, error = %e, "device refused a pulse the agent allowed");
                        self.device_refusal = Some(code);
                        return Err(refused(v, e));
                    }
                    Err(e) => return Err(device_error(e)),
                }
            }
            None => self.driver.position().map_err(device_error)?,
        };
        positions_um[0] = reading.position_um;
        if !self.cooling.is_zero() {
            std::thread::sleep(self.cooling);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{FakeStream, start_rig_sim};
    use twintune_crystal::CrystalParams;

    const AGENT: SafetyLimits = SafetyLimits {
        vmax_volts: 350.0,
        min_interval: Duration::ZERO,
        max_pulses_per_trial: 1000,
    };

    fn fake_plant(replies: &[&str]) -> DevicePlant<FakeStream> {
        let mut script = vec!["HELLO 1 rig-7 fw-2", "LIMITS 400 0"];
        script.extend_from_slice(replies);
        DevicePlant::open(
            LineDriver::new(FakeStream::new(&script)),
            AGENT,
            Duration::ZERO,
        )
        .unwrap()
    }

    fn written(plant: &DevicePlant<FakeStream>) -> String {
        plant.driver.get_ref().written().to_string()
    }

    #[test]
    fn open_says_hello_and_reads_the_limits() {
        let plant = fake_plant(&[]);
        assert_eq!(written(&plant), "HELLO 1\nLIMITS?\n");
        assert_eq!(
            plant.info(),
            &DeviceInfo {
                device_id: "rig-7".into(),
                firmware: "fw-2".into()
            }
        );
        assert_eq!(
            plant.device_limits(),
            DeviceLimits {
                vmax_volts: 400.0,
                min_interval: Duration::ZERO
            }
        );
        assert_eq!(
            plant.safety().limits().vmax_volts,
            350.0,
            "the agent's vmax is the tighter"
        );
    }

    #[test]
    fn over_limit_and_non_finite_pulses_are_refused_without_touching_the_wire() {
        let mut plant = fake_plant(&[]);
        let before = written(&plant);
        let mut y = [0.0];
        for v in [
            350.5,
            -351.0,
            400.0,
            f64::NAN,
            f64::INFINITY,
            f64::NEG_INFINITY,
        ] {
            match plant.step(&[Some(v)], &mut y) {
                Err(PlantError::Refused { .. }) => {}
                other => panic!("{v}: {other:?}"),
            }
        }
        assert_eq!(written(&plant), before, "nothing was sent");
        assert_eq!(plant.safety().pulses_this_trial(), 0);
    }

    #[test]
    fn allowed_pulse_is_sent_and_its_fired_position_returned() {
        let mut plant = fake_plant(&["FIRED 71.25 3000", "POS 71.5 6000"]);
        let mut y = [0.0];
        plant.step(&[Some(-350.0)], &mut y).unwrap();
        assert_eq!(y, [71.25]);
        plant.step(&[None], &mut y).unwrap();
        assert_eq!(y, [71.5]);
        assert!(
            written(&plant).ends_with("FIRE -350\nPOS?\n"),
            "{}",
            written(&plant)
        );
        assert_eq!(plant.safety().pulses_this_trial(), 1);
    }

    #[test]
    fn device_refusals_map_to_typed_errors() {
        let mut driver = LineDriver::new(FakeStream::new(&[
            "ERR BUSY 10 ms since the last pulse",
            "ERR ESTOP stopped",
        ]));
        let e = driver.fire(10.0).unwrap_err();
        assert_eq!(e.device_code(), Some(ErrorCode::Busy));
        assert_eq!(
            e.to_string(),
            "device answered FIRE 10: ERR BUSY 10 ms since the last pulse"
        );
        assert_eq!(
            driver.fire(10.0).unwrap_err().device_code(),
            Some(ErrorCode::Estop)
        );

        let mut plant = fake_plant(&["ERR LIMIT over vmax"]);
        let mut y = [0.0];
        assert!(matches!(
            plant.step(&[Some(100.0)], &mut y),
            Err(PlantError::Refused { volts: 100.0, .. })
        ));
    }

    #[test]
    fn estop_stops_pulses_locally_before_the_device_answers() {
        let mut plant = fake_plant(&[]);
        // The device never answers the ESTOP: the local e-stop holds anyway.
        assert!(plant.estop().is_err());
        let sent = written(&plant);
        let mut y = [0.0];
        assert!(matches!(
            plant.step(&[Some(10.0)], &mut y),
            Err(PlantError::Refused { .. })
        ));
        assert_eq!(written(&plant), sent);
    }

    #[test]
    fn batch_size_mismatch_is_an_error() {
        let mut plant = fake_plant(&[]);
        let mut y = [0.0; 2];
        assert!(matches!(
            plant.measure(&mut y),
            Err(PlantError::BatchMismatch { plant: 1, got: 2 })
        ));
    }

    #[test]
    fn realtime_device_min_interval_is_enforced_before_the_wire() {
        let params = CrystalParams::default_crystal();
        let mode = twintune_rig_sim::ClockMode::Realtime {
            settle: Duration::from_millis(5),
        };
        let sim = start_rig_sim(&params, 1, mode);
        let agent = SafetyLimits {
            vmax_volts: 400.0,
            min_interval: Duration::ZERO,
            max_pulses_per_trial: 10,
        };
        let driver =
            LineDriver::connect_tcp("127.0.0.1", sim.port, Duration::from_secs(5)).unwrap();
        let mut plant = DevicePlant::open(driver, agent, Duration::ZERO).unwrap();
        assert_eq!(
            plant.safety().limits().min_interval,
            Duration::from_millis(500),
            "the device's interval is the tighter"
        );
        let mut y = [0.0];
        plant.step(&[Some(200.0)], &mut y).unwrap();
        match plant.step(&[Some(200.0)], &mut y) {
            Err(PlantError::Refused { reason, .. }) => {
                assert!(reason.contains("minimum interval"), "{reason}")
            }
            other => panic!("expected a local refusal, got {other:?}"),
        }
        assert_eq!(
            plant.safety().pulses_this_trial(),
            1,
            "the refused pulse was not counted"
        );
        plant.close().unwrap();
    }
}
