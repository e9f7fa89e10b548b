//! Effects of a robot that is not the filter's model, one at a time (the error budget's
//! rows): each sets its keys of the simulator's configuration to a size a real part or lab
//! has; the ideal scenarios leave them all off.
//!
//! Contract: [`Effect::apply`] changes only its own simulator keys (never the estimator's: the
//! filter is not told), and every effect is off in `config/sim.toml`. Sizes: the IMU's are
//! of the order its family's datasheets give (ADIS1635x: bias temperature coefficient
//! 0.01 °/s/°C, linear-acceleration effect 0.05 °/s/g, nonlinearity 0.1 % of the range); the
//! warm-up (10 °C with a 2-minute time constant) and the accelerometer's coefficient
//! (0.2 mg/°C) are our choice of a plausible part; the motion capture's calibration error is
//! issue 16's ~1 mm / 0.1°, its latency jitter 0.5 ms (1σ). The legs: a 14-bit angle
//! encoder (0.38 mrad steps, besides `gait.encoder_noise_rad`), a length sensor with 0.5 mm
//! noise, 0.1 mm steps and a 2 mm offset, rates differenced through a 4 ms filter; contact
//! detected from the length (`quadstate_gait::contact`'s defaults); Coulomb feet with
//! μ = 0.5 (rubber on a smooth floor is 0.5–0.8); ground with a ±1 cm undulation, level
//! steps of up to ±2 cm every 1.5 m, and a compliant surface (10⁵ N/m, 300 N·s/m under a leg pair's foot).

use quadstate_config::Config;
use quadstate_gait::ContactSource;
use quadstate_sim::leg_sensor_model::LegRates;
use quadstate_sim::plant::{Feet, Ground};

/// One effect.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Effect {
    /// The IMU warms up by 10 °C (τ = 120 s); its biases follow with their temperature
    /// coefficients.
    ImuWarmUp,
    /// The gyro reads linear acceleration.
    GyroGSensitivity,
    /// Scale-factor nonlinearity of the gyro and the accelerometer.
    ImuNonlinearity,
    /// Each motion-capture frame's latency (and so its stamp) varies.
    MocapLatencyJitter,
    /// The camera-to-world calibration is off.
    MocapCalibrationError,
    /// The leg sensors have resolution, noise and an offset, and the rates are differenced.
    LegSensors,
    /// The controller detects contact from the leg length, not the plant's flag.
    ContactDetection,
    /// The feet slide when the leg's force leaves the friction cone.
    FootSlip,
    /// The ground undulates, has level steps and gives under the feet.
    UnevenGround,
}

impl Effect {
    pub const ALL: [Effect; 9] = [
        Effect::ImuWarmUp,
        Effect::GyroGSensitivity,
        Effect::ImuNonlinearity,
        Effect::MocapLatencyJitter,
        Effect::MocapCalibrationError,
        Effect::LegSensors,
        Effect::ContactDetection,
        Effect::FootSlip,
        Effect::UnevenGround,
    ];

    /// The name `quadstate sim --effect` takes.
    pub fn name(self) -> &'static str {
        match self {
            Effect::ImuWarmUp => "imu-warm-up",
            Effect::GyroGSensitivity => "gyro-g-sensitivity",
            Effect::ImuNonlinearity => "imu-nonlinearity",
            Effect::MocapLatencyJitter => "mocap-latency-jitter",
            Effect::MocapCalibrationError => "mocap-calibration-error",
            Effect::LegSensors => "leg-sensors",
            Effect::ContactDetection => "contact-detection",
            Effect::FootSlip => "foot-slip",
            Effect::UnevenGround => "uneven-ground",
        }
    }

    pub fn from_name(name: &str) -> Option<Effect> {
        Effect::ALL.into_iter().find(|e| e.name() == name)
    }

    /// Turns the effect on in `c`: the simulator's keys, and for contact detection the gait
    /// controller's (the robot's side); never the estimator's.
    pub fn apply(self, c: &mut Config) {
        let (imu, mocap) = (&mut c.sim.imu, &mut c.sim.mocap);
        let (legs, plant) = (&mut c.sim.legs, &mut c.sim.plant);
        match self {
            Effect::ImuWarmUp => {
                imu.warmup_rise_c = 10.0;
                imu.warmup_time_constant_s = 120.0;
                imu.gyro_bias_per_c_sigma_radps = 0.01f64.to_radians();
                imu.accel_bias_per_c_sigma_mps2 = 0.2e-3 * quadstate_messages::GRAVITY_MPS2;
            }
            Effect::GyroGSensitivity => {
                imu.gyro_g_sensitivity_sigma_radps_per_mps2 =
                    0.05f64.to_radians() / quadstate_messages::GRAVITY_MPS2;
            }
            // 0.1 % of the range from the best-fit line: a quadratic's largest deviation from
            // its best-fit line over ±range is 2/3 of its value at full scale.
            Effect::ImuNonlinearity => imu.nonlinearity_fraction_of_range = 0.0015,
            Effect::MocapLatencyJitter => mocap.latency_jitter_s = 0.0005,
            Effect::MocapCalibrationError => {
                mocap.calibration_error_m = 0.001;
                mocap.calibration_error_rad = 0.1f64.to_radians();
            }
            Effect::LegSensors => {
                legs.angle_resolution_rad = core::f64::consts::TAU / 16384.0;
                legs.length_noise_m = 0.0005;
                legs.length_resolution_m = 0.0001;
                legs.length_offset_m = 0.002;
                legs.rates = LegRates::Differenced;
                legs.rate_filter_time_constant_s = 0.004;
            }
            Effect::ContactDetection => c.gait.contact.source = ContactSource::LegLength,
            Effect::FootSlip => {
                plant.feet = Feet::Coulomb;
                plant.friction_coefficient = 0.5;
            }
            Effect::UnevenGround => {
                plant.terrain_undulation_m = 0.01;
                plant.terrain_step_m = 0.02;
                plant.terrain_step_spacing_m = 1.5;
                plant.ground = Ground::Compliant;
                plant.ground_stiffness_npm = 1.0e5;
                plant.ground_damping_nspm = 300.0;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_effect_is_off_in_the_shipped_simulator_config_and_never_touches_the_estimator() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/sim.toml");
        let base = Config::load(&path).unwrap();
        for e in Effect::ALL {
            let mut c = base.clone();
            e.apply(&mut c);
            assert_ne!(c, base, "{e:?} changed nothing");
            let mut back = c.clone();
            back.sim = base.sim.clone();
            back.gait.contact = base.gait.contact;
            assert_eq!(back, base, "{e:?} changed more than the robot's side");
            assert_eq!(c.estimator, base.estimator);
            assert_eq!(Effect::from_name(e.name()), Some(e));
            // Within every key's range (the loader's own check, on the text it would read).
            let text = toml::to_string(&c).unwrap();
            Config::parse(&text, &path).unwrap_or_else(|err| panic!("{e:?}: {err}"));
        }
    }
}
