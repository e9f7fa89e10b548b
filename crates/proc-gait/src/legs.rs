//! The leg interface of the simulated robot: the leg sensors read from the plant's joints
//! (`quadstate_sim::leg_sensor_model`) and the contact the controller detects from them
//! (`quadstate_gait::contact`). The live gait process and the offline scenarios read their
//! legs through this one type, so both see the same signals from the same seed.

use quadstate_config::Config;
use quadstate_gait::{ContactDetector, LegOutput, LegReading};
use quadstate_messages::SimTruth;
use quadstate_sim::leg_sensor_model::LegSensors;

/// Leg sensors plus contact detection, both pairs.
#[derive(Debug, Clone)]
pub struct LegInterface {
    sensors: LegSensors,
    detector: ContactDetector,
}

impl LegInterface {
    pub fn new(config: &Config) -> Self {
        Self {
            sensors: LegSensors::new(
                config.sim.legs,
                config.gait.encoder_noise_rad,
                config.scenario.seed,
            ),
            detector: ContactDetector::new(config.gait.contact, config.sim.plant.leg_free_length_m),
        }
    }

    /// This cycle's readings of the plant's joints in `truth`, with the detected contact.
    pub fn read(&mut self, truth: &SimTruth) -> [LegReading; 2] {
        let sensed = self.sensors.read(truth);
        let t_s = truth.header.stamp_ns as f64 * 1e-9;
        let contact = self.detector.detect(
            t_s,
            sensed.map(|s| s.length_m),
            truth.contact.map(|c| c != 0),
        );
        [0, 1].map(|i| LegReading {
            contact: contact[i],
            angle_body_rad: sensed[i].angle_body_rad,
            angle_rate_body_radps: sensed[i].angle_rate_body_radps,
            length_m: sensed[i].length_m,
            length_rate_mps: sensed[i].length_rate_mps,
        })
    }

    /// The controller's outputs of this cycle (the detector models the thrust actuator).
    pub fn commanded(&mut self, out: &[LegOutput; 2]) {
        self.detector.commanded(out.map(|o| o.rest_length_offset_m));
    }
}
