//! Orientation of a body that does not travel far, from an IMU alone (6D) or with a
//! magnetometer's heading (9D): the 15-state filter with the aiding such a body allows, one
//! sample at a time. Recorded data (`quadstate estimate` on BROAD) runs this filter.
//!
//! Contract:
//! - Per sample ([`OrientationFilter::step`]), in this order: the prediction (on the rates
//!   the gyro scale stage corrects, [`crate::gyro_scale`], with the velocity noise grown by
//!   the linear acceleration: both options of the filter itself); a loose zero-velocity
//!   pseudo-measurement on one sample in `zero_velocity_every`; the position held at zero
//!   (it is not observable); the gravity direction at detected rest, the mean specific
//!   force of `rest_gravity_every` samples (or the robot's quasi-static update on every sample,
//!   [`GravityAid`]), and at the same rest the gyro bias read as the mean rate of
//!   `rest_zero_rate_every` samples ([`crate::aiding::zero_rate`], when
//!   `rest_zero_rate_sigma_radps` is set); the
//!   magnetometer's heading (9D) on one reading in `magnetometer_every`, its reading turned
//!   by the gyro's own attitude change over its lag, a magnet travelling with the sensor
//!   taken out of it once learned ([`crate::aiding::hard_iron`], when `mag_hard_iron` is
//!   set), and rejected or down-weighted while the field is disturbed
//!   ([`crate::aiding::magnetic_disturbance`]).
//! - What is published for a sample ([`OrientationFilter::attitude`]) is the filter's
//!   attitude carried `imu_delay_s` ahead ([`crate::latency`]).
//! - The start (attitude, biases, first uncertainty, the field's reference) is the
//!   caller's: an alignment belongs to the recording ([`OrientationStart`]).
//! - No allocation, no clock, `no_std`, like the rest of the crate: the magnetometer's lag
//!   is held in a fixed ring, up to [`MAX_MAGNETOMETER_DELAY_SAMPLES`] samples of it (112 ms
//!   at BROAD's 285.7 Hz, 32 ms at the robot's 1 kHz).

use nalgebra::{UnitQuaternion, Vector3};

use crate::aiding::hard_iron::{HardIron, HardIronParams};
use crate::aiding::magnetic_disturbance::{
    FieldShape, MagDisturbance, MagDisturbanceParams, MagVerdict,
};
use crate::gyro_scale::unscaled;
use crate::{Eskf, Mat15, NominalState, Vec15, GRAVITY_MPS2};

/// The longest magnetometer lag the filter holds, in samples.
pub const MAX_MAGNETOMETER_DELAY_SAMPLES: usize = 32;

/// Heading noise of the magnetometer update for 9D runs (1σ): loose, since indoor fields are
/// disturbed and differ from place to place; chosen by leave-one-trial-out cross-validation
/// over the eight BROAD trials.
pub const MAGNETOMETER_HEADING_SIGMA_RAD: f64 = 0.7;

/// Where the orientation filter takes gravity's direction from the accelerometer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GravityAid {
    /// At detected rest only (`rest_*`), with `rest_gravity_sigma_mps2`.
    AtRest,
    /// On every sample, the robot's quasi-static update ([`Eskf::update_gravity`]): its
    /// noise grows with |‖a‖ − g| and the body rate (`filter.gravity_*`).
    QuasiStatic,
}

/// Settings of the orientation filter (one set for every recording of a kind).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OrientationOptions {
    pub filter: crate::FilterParams,
    /// A hand-held or table-top IMU does not travel: zero velocity with this 1σ, m/s.
    pub zero_velocity_sigma_mps: f64,
    /// The zero-velocity pseudo-measurement on one sample in this many, its σ divided by
    /// √n so the information per second stays the same (8: the eight BROAD trials' mean
    /// agrees with every fourth sample's to 1e-4° and every sample's within 0.002°, at an
    /// eighth of the update cost; docs/results.md, "The orientation path's cost").
    pub zero_velocity_every: usize,
    /// Rest = gyro below this and |‖a‖ − g| below `rest_accel_dev_mps2` for `rest_s`.
    pub rest_gyro_radps: f64,
    pub rest_accel_dev_mps2: f64,
    pub rest_s: f64,
    /// Where gravity's direction comes from.
    pub gravity: GravityAid,
    /// Gravity update noise at rest, m/s² (1σ).
    pub rest_gravity_sigma_mps2: f64,
    /// The gravity update at rest reads the mean specific force of this many rest samples,
    /// its σ divided by √n ([`GravityAid::AtRest`] only; 1: every sample). (Until
    /// 2026-12-25 it read one sample in n with σ/√n, claiming the information of the n it
    /// skipped: every 2nd, 4th, 8th then scored 0.583°, 0.581°, 0.586° against 0.579°.)
    pub rest_gravity_every: usize,
    /// At the same detected rest as the gravity update ([`GravityAid::AtRest`] only), the
    /// gyro reads its bias: a zero-rate update with this 1σ per sample, rad/s (0: none). The
    /// gyro's own white noise per sample is the honest value: BROAD's reads 0.0015–0.0022
    /// rad/s per axis at the trials' initial rests.
    pub rest_zero_rate_sigma_radps: f64,
    /// The zero-rate update reads the mean rate of this many rest samples, its σ divided by
    /// √n (the same information at 1/n of the updates).
    pub rest_zero_rate_every: usize,
    /// Initial 1σ of the accelerometer bias, m/s².
    pub accel_bias_sigma_mps2: f64,
    /// Longest initial rest used for the alignment and the gyro bias, s.
    pub init_max_s: f64,
    /// The IMU's output lags the motion by this much, s: the attitude published for a
    /// sample ([`OrientationFilter::attitude`]) is the filter's carried this far ahead with
    /// the sample's rate ([`crate::latency`]); the filter itself runs as the samples come.
    pub imu_delay_s: f64,
    /// 9D: heading from the magnetometer with this noise (1σ, rad); `None` = 6D.
    pub magnetometer_heading_sigma_rad: Option<f64>,
    /// The magnetometer's reading lags the gyro's by this much, s: each reading is turned by
    /// the attitude change since (from the filter's own recent attitudes) before it is fused.
    pub magnetometer_delay_s: f64,
    /// A reading equal to the one before is not fused again (a magnetometer slower than the
    /// IMU repeats its last value).
    pub magnetometer_skip_repeated: bool,
    /// The heading update on one reading in this many (of those not skipped as repeated),
    /// its σ divided by √n.
    pub magnetometer_every: usize,
    /// A magnet that travels with the sensor: its body-fixed field learned on line and taken
    /// out of each reading before the disturbance detector and the heading update see it
    /// ([`crate::aiding::hard_iron`]); `None`: readings as they come.
    pub mag_hard_iron: Option<HardIronParams>,
    /// Magnetic disturbance rejection for the heading update (9D), seeded with the field of
    /// the initial rest; `None`: every reading is used.
    pub mag_disturbance: Option<MagDisturbanceParams>,
    /// The gyro scale stage learns from a zero-velocity update only while the linear
    /// acceleration (‖R·a + g‖, low-passed over 0.5 s) is below this, m/s²: in a translation
    /// the update's innovation is the body's own velocity, not a scale error (it still
    /// passes the stage's sensitivity through the update). Infinite: always; 0: from rests
    /// only.
    pub gyro_scale_max_linear_accel_mps2: f64,
}

impl Default for OrientationOptions {
    fn default() -> Self {
        Self {
            filter: crate::FilterParams {
                gyro_noise_radps_rthz: 0.003,
                accel_noise_mps2_rthz: 0.006,
                // BROAD's IMU reads rates past the ADIS16354's 300 °/s (unclipped), which the
                // filter's default would treat as clipped: ±2000 °/s, a consumer IMU's range.
                gyro_range_radps: 2000f64.to_radians(),
                // 0.5 %: a MEMS gyro's scale-factor error after calibration, as a prior.
                gyro_scale_sigma: 0.005,
                // Chosen by leave-one-trial-out cross-validation over the eight BROAD
                // trials (docs/results.md, "BROAD, the eight trials"): a translation's
                // accelerations, which the zero-velocity pseudo-measurement would read as
                // tilt, weigh less.
                linear_accel_velocity_noise_rts: 0.005,
                ..crate::FilterParams::default()
            },
            zero_velocity_sigma_mps: 2.0,
            zero_velocity_every: 8,
            rest_gyro_radps: 0.05,
            rest_accel_dev_mps2: 0.3,
            rest_s: 0.2,
            gravity: GravityAid::AtRest,
            rest_gravity_sigma_mps2: 0.03,
            rest_gravity_every: 1,
            // 6D: off. Chosen by leave-one-trial-out cross-validation over the eight BROAD
            // trials (docs/results.md, "The gyro bias read at rest").
            rest_zero_rate_sigma_radps: 0.0,
            rest_zero_rate_every: 8,
            accel_bias_sigma_mps2: 0.01,
            init_max_s: 1.0,
            // BROAD's IMU samples lag its reference by about 0.6 samples: chosen by
            // leave-one-trial-out cross-validation over the eight trials, 6D (seven folds
            // of eight chose it; docs/results.md, "The IMU's delay"), and kept for 9D, one
            // number for one sensor.
            imu_delay_s: 0.0021,
            magnetometer_heading_sigma_rad: None,
            magnetometer_delay_s: 0.0,
            magnetometer_skip_repeated: false,
            magnetometer_every: 1,
            mag_hard_iron: None,
            mag_disturbance: None,
            // Chosen by leave-one-trial-out cross-validation over the eight BROAD trials
            // (docs/results.md, "BROAD, the eight trials").
            gyro_scale_max_linear_accel_mps2: 2.0,
        }
    }
}

impl OrientationOptions {
    /// The 9D settings: heading from the magnetometer (`MAGNETOMETER_HEADING_SIGMA_RAD`),
    /// the gyro bias read at rest, and a gyro scale stage with a tighter prior than 6D's.
    /// All chosen by leave-one-trial-out cross-validation over the eight BROAD trials
    /// (docs/results.md, "The gyro bias read at rest"): with the bias held at each rest the
    /// heading leans on the gyro more (σ 0.5 → 0.7 rad) and follows less of the field's
    /// differences from place to place; the magnetometer's lag is 3 samples (10.5 ms; 4
    /// before the bias was read at rest); the about one reading in three that repeats the
    /// one before scores a little better fused again than skipped (each is turned by the
    /// same lag, though a repeat is older). The gyro scale stage at 6D's 0.5 % prior cost
    /// trial 04's heading (1.08° → 1.85°, without the bias read at rest); at 0.1 %, with
    /// it, the stage takes trial 04's total from 1.18° to 0.85°.
    pub fn nine_d() -> Self {
        let six = Self::default();
        Self {
            filter: crate::FilterParams {
                gyro_scale_sigma: 0.001,
                ..six.filter
            },
            // BROAD's gyro reads 0.0015–0.0022 rad/s of white noise per axis at rest. The
            // cross-validation chose 0.001 of 0.001, 0.002 and 0.004, a grid floored at
            // about half that noise by judgement, not by the score: far below it the filter
            // claims to know the bias better than the readings can tell, and 3e-5 scored
            // better on 9D while it tilted the estimate (docs/results.md, "The gyro bias read
            // at rest").
            rest_zero_rate_sigma_radps: 0.001,
            magnetometer_heading_sigma_rad: Some(MAGNETOMETER_HEADING_SIGMA_RAD),
            magnetometer_delay_s: 0.0105,
            magnetometer_skip_repeated: false,
            // Every second reading: the eight trials' mean moves by 4e-4° (every fourth:
            // 5e-4°, but trial 02 by 0.03°), at half the update cost.
            magnetometer_every: 2,
            mag_disturbance: Some(MagDisturbanceParams {
                norm_rel_threshold: 0.2,
                ..MagDisturbanceParams::default()
            }),
            ..six
        }
    }
}

/// Where the filter starts: the caller's alignment.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OrientationStart {
    pub x: NominalState,
    /// The error state's first 1σ.
    pub sigma: Vec15,
    /// The field in the world frame at the start (the magnetic disturbance detector's first
    /// reference), µT; `None`: the detector learns one.
    pub field_world_ut: Option<Vector3<f64>>,
    /// The magnetometer's reading at the start's sample (a repeat of it is not fused again
    /// when `magnetometer_skip_repeated`), µT.
    pub mag_ut: Option<Vector3<f64>>,
}

/// Why a filter cannot be made.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum OrientationError {
    /// `magnetometer_delay_s` is more samples than the filter holds.
    MagnetometerDelayTooLong { samples: usize, max: usize },
    /// The sample period is not a positive finite number of seconds.
    Period { period_s: f64 },
}

impl core::fmt::Display for OrientationError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Self::MagnetometerDelayTooLong { samples, max } => write!(
                f,
                "magnetometer_delay_s is {samples} samples, more than the {max} the filter holds"
            ),
            Self::Period { period_s } => {
                write!(
                    f,
                    "sample period {period_s} s is not a positive finite number of seconds"
                )
            }
        }
    }
}

impl core::error::Error for OrientationError {}

/// The gyro's own attitude over the last samples (the magnetometer's lag): a ring.
#[derive(Debug, Clone, Copy)]
struct AttitudeRing {
    buf: [UnitQuaternion<f64>; MAX_MAGNETOMETER_DELAY_SAMPLES + 1],
    head: usize,
    len: usize,
    cap: usize,
}

impl AttitudeRing {
    fn new(cap: usize) -> Self {
        Self {
            buf: [UnitQuaternion::identity(); MAX_MAGNETOMETER_DELAY_SAMPLES + 1],
            head: 0,
            len: 0,
            cap,
        }
    }

    /// Keeps the newest `cap`.
    fn push(&mut self, q: UnitQuaternion<f64>) {
        if self.len == self.cap {
            self.head = (self.head + 1) % self.cap;
            self.len -= 1;
        }
        self.buf[(self.head + self.len) % self.cap] = q;
        self.len += 1;
    }

    fn oldest(&self) -> Option<&UnitQuaternion<f64>> {
        (self.len > 0).then(|| &self.buf[self.head])
    }
}

/// A sum of samples taken while a rest lasts, handed over as their mean every `n`.
#[derive(Debug, Clone, Copy, Default)]
struct RestMean {
    sum: Vector3<f64>,
    n: usize,
}

impl RestMean {
    /// Adds `v` while `resting` (a stretch that is not rest starts the sum over); at the
    /// `every`-th sample, the mean and how many it is of, and the sum starts over.
    fn take_mean(
        &mut self,
        resting: bool,
        v: &Vector3<f64>,
        every: usize,
    ) -> Option<(Vector3<f64>, f64)> {
        if !resting {
            *self = Self::default();
            return None;
        }
        self.sum += v;
        self.n += 1;
        if self.n < every {
            return None;
        }
        let n = self.n as f64;
        let mean = self.sum / n;
        *self = Self::default();
        Some((mean, n))
    }
}

/// The orientation filter: the 15-state filter and its aiding's state.
#[derive(Debug, Clone)]
pub struct OrientationFilter {
    /// The 15-state filter (its state and covariance are the estimate).
    pub eskf: Eskf,
    options: OrientationOptions,
    fixed_gyro_scale: Option<Vector3<f64>>,
    disturbance: Option<MagDisturbance>,
    hard_iron: Option<HardIron>,
    /// Whether the hard-iron offset has been known once (the disturbance detector then took
    /// the field learned with it as its reference).
    hard_iron_known: bool,
    /// Time since the hard-iron estimate last took a reading, s (repeats are not given it).
    hard_iron_dt_s: f64,
    mag_lag: usize,
    recent: AttitudeRing,
    gyro_attitude: UnitQuaternion<f64>,
    rest_samples: usize,
    rest_run: usize,
    /// The specific force since the last gravity update at rest.
    rest_accel: RestMean,
    /// The rates since the last zero-rate update.
    rest_rate: RestMean,
    linear_lp_mps2: f64,
    last_mag_ut: Option<Vector3<f64>>,
    /// Time since the disturbance detector last saw a reading, s (a magnetometer slower than
    /// the IMU gives none on most samples).
    mag_interval_s: f64,
    /// Readings offered to the heading update so far (`magnetometer_every` counts them).
    mag_readings: usize,
    /// The sample's index (0: the start's).
    k: usize,
    /// Each sample's prior is kept for [`OrientationFilter::prior`] (a smoother's need; a
    /// copy of the covariance per sample otherwise saved).
    keep_priors: bool,
    prior: (NominalState, Mat15),
}

impl OrientationFilter {
    /// A filter at `start`, for samples `period_s` apart. With `fixed_gyro_scale` the rates are
    /// corrected by it and no scale is estimated.
    pub fn new(
        options: &OrientationOptions,
        start: &OrientationStart,
        period_s: f64,
        fixed_gyro_scale: Option<Vector3<f64>>,
    ) -> Result<Self, OrientationError> {
        if !(period_s.is_finite() && period_s > 0.0) {
            return Err(OrientationError::Period { period_s });
        }
        let mag_lag = libm::round(options.magnetometer_delay_s / period_s).max(0.0) as usize;
        if mag_lag > MAX_MAGNETOMETER_DELAY_SAMPLES {
            return Err(OrientationError::MagnetometerDelayTooLong {
                samples: mag_lag,
                max: MAX_MAGNETOMETER_DELAY_SAMPLES,
            });
        }
        let disturbance = options.mag_disturbance.map(|p| {
            let mut d = MagDisturbance::new(p);
            if let Some(shape) = start.field_world_ut.as_ref().and_then(FieldShape::of) {
                d.seed(shape);
            }
            d
        });
        // A scale given is applied as it is; only without one is it estimated.
        let params = crate::FilterParams {
            gyro_scale_sigma: match fixed_gyro_scale {
                Some(_) => 0.0,
                None => options.filter.gyro_scale_sigma,
            },
            ..options.filter
        };
        let eskf = Eskf::new(params, start.x, &start.sigma);
        Ok(Self {
            prior: (eskf.x, eskf.p),
            eskf,
            options: *options,
            fixed_gyro_scale,
            disturbance,
            hard_iron: options.mag_hard_iron.map(HardIron::new),
            hard_iron_known: false,
            hard_iron_dt_s: 0.0,
            mag_lag,
            recent: AttitudeRing::new(mag_lag + 1),
            gyro_attitude: UnitQuaternion::identity(),
            rest_samples: (options.rest_s / period_s) as usize,
            rest_run: 0,
            rest_accel: RestMean::default(),
            rest_rate: RestMean::default(),
            linear_lp_mps2: 0.0,
            last_mag_ut: start.mag_ut,
            mag_interval_s: 0.0,
            mag_readings: 0,
            k: 0,
            keep_priors: false,
        })
    }

    /// Keeps every sample's prior from now on ([`OrientationFilter::prior`]).
    pub fn keep_priors(&mut self) {
        self.keep_priors = true;
    }

    /// The attitude at the last sample's stamp: the filter's, carried `imu_delay_s` ahead
    /// with the sample's bias-corrected rate.
    pub fn attitude(&self) -> UnitQuaternion<f64> {
        crate::latency::ahead(
            &self.eskf.x,
            &self.eskf.last_gyro_body_radps,
            self.options.imu_delay_s,
        )
        .world_from_body
    }

    /// The magnetic disturbance detector, when the options have one.
    pub fn magnetic_disturbance(&self) -> Option<&MagDisturbance> {
        self.disturbance.as_ref()
    }

    /// The gyro scale factors the stage has learned (`None`: not estimated).
    pub fn gyro_scale(&self) -> Option<Vector3<f64>> {
        self.eskf.gyro_scale()
    }

    /// The state and covariance after the last sample's prediction, before its updates (the
    /// start's own at the start); kept only after [`OrientationFilter::keep_priors`].
    pub fn prior(&self) -> &(NominalState, Mat15) {
        &self.prior
    }

    /// One sample, `dt_s` after the one before: the prediction, then every update the
    /// options turn on (the module's contract gives the order). `mag_ut`: the magnetometer's
    /// reading, if there is one.
    pub fn step(
        &mut self,
        gyro_radps: &Vector3<f64>,
        accel_mps2: &Vector3<f64>,
        mag_ut: Option<&Vector3<f64>>,
        dt_s: f64,
    ) {
        let o = self.options;
        self.k += 1;
        let k = self.k;
        let f = &mut self.eskf;
        // The rates the filter runs on (the stage corrects them inside the prediction; a
        // fixed scale is applied here).
        let gyro_in = self
            .fixed_gyro_scale
            .map_or(*gyro_radps, |s| unscaled(gyro_radps, &s));
        let gyro = f.gyro_scale().map_or(gyro_in, |s| unscaled(&gyro_in, &s));
        if self.mag_lag > 0 {
            self.gyro_attitude = UnitQuaternion::new_normalize(
                *(self.gyro_attitude
                    * UnitQuaternion::from_scaled_axis((gyro - f.x.gyro_bias_radps) * dt_s))
                .quaternion(),
            );
        }
        f.predict(&gyro_in, accel_mps2, dt_s);
        let linear_mps2 = (f.x.world_from_body * (accel_mps2 - f.x.accel_bias_mps2)
            - Vector3::z() * GRAVITY_MPS2)
            .norm();
        self.linear_lp_mps2 += (linear_mps2 - self.linear_lp_mps2) * dt_s / (0.5 + dt_s);
        if self.keep_priors {
            self.prior = (f.x, f.p);
        }
        let every = o.zero_velocity_every.max(1);
        if k % every == 0 {
            let sigma = o.zero_velocity_sigma_mps / libm::sqrt(every as f64);
            // In a translation the innovation is the body's own velocity, not a scale error.
            f.gyro_scale_learns = self.linear_lp_mps2 < o.gyro_scale_max_linear_accel_mps2;
            let _ = f.update_velocity(&Vector3::zeros(), sigma);
            f.gyro_scale_learns = true;
        }
        // Position is not observable here; keep it from growing without bound.
        f.x.pos_world_m = Vector3::zeros();
        let at_rest = gyro_radps.norm() < o.rest_gyro_radps
            && libm::fabs(accel_mps2.norm() - GRAVITY_MPS2) < o.rest_accel_dev_mps2;
        self.rest_run = if at_rest { self.rest_run + 1 } else { 0 };
        let gravity_every = o.rest_gravity_every.max(1);
        match o.gravity {
            GravityAid::AtRest => {
                // The rest's specific force and rates, each averaged over its own count of
                // samples: one update reads the mean (σ/√n), at a fraction of the cost of n.
                let at_rest = self.rest_run >= self.rest_samples;
                if let Some((accel, n)) =
                    self.rest_accel
                        .take_mean(at_rest, accel_mps2, gravity_every)
                {
                    let sigma = o.rest_gravity_sigma_mps2 / libm::sqrt(n);
                    let _ = f.update_gravity_with_sigma(&accel, sigma);
                }
                let zero_rate = o.rest_zero_rate_sigma_radps > 0.0 && at_rest;
                let every = o.rest_zero_rate_every.max(1);
                if let Some((rate, n)) = self.rest_rate.take_mean(zero_rate, &gyro_in, every) {
                    let sigma = o.rest_zero_rate_sigma_radps / libm::sqrt(n);
                    let _ = f.update_zero_rate(&rate, sigma);
                }
            }
            GravityAid::QuasiStatic => {
                let _ = f.update_gravity(accel_mps2);
            }
        }
        if self.mag_lag > 0 {
            self.recent.push(self.gyro_attitude);
        }
        self.mag_interval_s += dt_s;
        let Some(mag_ut) = mag_ut else {
            self.last_mag_ut = None;
            return;
        };
        // A magnetometer slower than the IMU repeats its last reading.
        let fresh = self.last_mag_ut != Some(*mag_ut);
        let repeated = o.magnetometer_skip_repeated && !fresh;
        self.last_mag_ut = Some(*mag_ut);
        let mag_every = o.magnetometer_every.max(1);
        let offered = o.magnetometer_heading_sigma_rad.is_some() && !repeated;
        if offered {
            self.mag_readings += 1;
        }
        if let (Some(sigma), true) = (
            o.magnetometer_heading_sigma_rad,
            offered && self.mag_readings % mag_every == 0,
        ) {
            let sigma = sigma / libm::sqrt(mag_every as f64);
            // The reading is the field at the body's attitude `mag_lag` samples ago: the
            // turn since, from the gyro's own attitudes.
            let turn = match self.recent.oldest() {
                Some(then) if self.mag_lag > 0 => Some(self.gyro_attitude.inverse() * then),
                _ => None,
            };
            let interval_s = core::mem::take(&mut self.mag_interval_s);
            // A magnet that travels with the sensor: its field out of the reading, once
            // known, learned with the attitude the reading was taken at.
            let raw = match self.hard_iron.as_mut() {
                Some(cal) => {
                    // A repeat is older than the lag says: it would pair a reading with the
                    // wrong attitude.
                    self.hard_iron_dt_s += interval_s;
                    if fresh {
                        let then = turn.map_or(f.x.world_from_body, |t| f.x.world_from_body * t);
                        cal.step(mag_ut, &then, core::mem::take(&mut self.hard_iron_dt_s));
                    }
                    match cal.offset() {
                        Some(b) => {
                            // The start's reference field had the magnet's in it: the field
                            // learned with the offset is the earth's.
                            if !self.hard_iron_known {
                                self.hard_iron_known = true;
                                let shape = FieldShape::of(&cal.field_world_ut());
                                if let (Some(d), Some(shape)) = (self.disturbance.as_mut(), shape) {
                                    d.seed(shape);
                                }
                            }
                            mag_ut - b
                        }
                        None => *mag_ut,
                    }
                }
                None => *mag_ut,
            };
            let mag = turn.map_or(raw, |t| t * raw);
            let verdict = match self.disturbance.as_mut() {
                Some(d) => d.step(
                    &(f.x.world_from_body * mag),
                    (gyro - f.x.gyro_bias_radps).norm(),
                    interval_s,
                ),
                None => MagVerdict::Use { sigma_factor: 1.0 },
            };
            if let MagVerdict::Use { sigma_factor } = verdict {
                // A disturbed indoor field would teach the scale a wrong z: its innovation
                // corrects the heading only.
                f.gyro_scale_learns = false;
                let _ = f.update_heading_from_magnetometer(&mag, sigma * sigma_factor);
                f.gyro_scale_learns = true;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::idx;
    use crate::testing::{at_rest, sigma0, uniform};

    /// Level and still, with the first 1σ of the recorded-data alignment (attitude 0.02 rad,
    /// accelerometer bias 0.01 m/s²).
    fn start() -> OrientationStart {
        let mut sigma = sigma0();
        for i in 0..3 {
            sigma[idx::ATT + i] = 0.02;
            sigma[idx::ACCEL_BIAS + i] = 0.01;
        }
        OrientationStart {
            x: NominalState {
                pos_world_m: Vector3::zeros(),
                ..at_rest()
            },
            sigma,
            field_world_ut: None,
            mag_ut: None,
        }
    }

    /// When the disturbance detector calls a still IMU's field clean again after a magnet
    /// left at 3 s, with a reading on every sample or on one in `every`, s.
    fn field_clean_again_s(every: usize) -> f64 {
        let dt = 1.0 / 285.7;
        let earth_ut = Vector3::new(0.0, 20.0, -40.0);
        let magnet_ut = Vector3::new(30.0, 0.0, 10.0);
        let still = Vector3::new(0.0, 0.0, GRAVITY_MPS2);
        let start = OrientationStart {
            field_world_ut: Some(earth_ut),
            mag_ut: Some(earth_ut),
            ..start()
        };
        let mut f =
            OrientationFilter::new(&OrientationOptions::nine_d(), &start, dt, None).unwrap();
        let mut clean_at = None;
        for k in 1..(6.0 / dt) as usize {
            let t = k as f64 * dt;
            let field = if (1.0..3.0).contains(&t) {
                earth_ut + magnet_ut
            } else {
                earth_ut
            };
            let reading = (k % every == 0).then_some(field);
            f.step(&Vector3::zeros(), &still, reading.as_ref(), dt);
            let disturbed = f.magnetic_disturbance().unwrap().is_disturbed();
            if t > 1.5 && t < 3.0 {
                assert!(
                    disturbed,
                    "the magnet was not seen at {t} s (every {every})"
                );
            }
            if t > 3.0 && !disturbed && clean_at.is_none() {
                clean_at = Some(t);
            }
        }
        clean_at.unwrap()
    }

    #[test]
    fn a_magnetometer_slower_than_the_imu_keeps_the_disturbance_detectors_clocks_in_seconds() {
        let (every_sample, every_fourth) = (field_clean_again_s(1), field_clean_again_s(4));
        eprintln!(
            "clean again at {every_sample:.3} s (every sample), {every_fourth:.3} s (every fourth)"
        );
        // The detector's hysteresis is in seconds (0.5 s): a reading on one sample in four
        // reaches it as late, within the four samples between readings.
        assert!(every_sample > 3.3, "{every_sample}");
        assert!(
            (every_fourth - every_sample).abs() < 5.0 / 285.7,
            "{every_fourth} s against {every_sample} s"
        );
    }

    /// Heading updates fused in 3 000 samples with a reading on one sample in `period`, the
    /// heading update on one reading in `every` (no disturbance rejection).
    fn heading_updates(period: usize, every: usize) -> u64 {
        let dt = 1.0 / 285.7;
        let field = Vector3::new(0.0, 20.0, -40.0);
        let o = OrientationOptions {
            magnetometer_every: every,
            mag_disturbance: None,
            ..OrientationOptions::nine_d()
        };
        let start = OrientationStart {
            field_world_ut: Some(field),
            mag_ut: Some(field),
            ..start()
        };
        let mut f = OrientationFilter::new(&o, &start, dt, None).unwrap();
        let still = Vector3::new(0.0, 0.0, GRAVITY_MPS2);
        for k in 1..=3000 {
            let reading = (k % period == 0).then_some(field);
            f.step(&Vector3::zeros(), &still, reading.as_ref(), dt);
        }
        f.eskf.status.get(crate::AidSource::Magnetometer).fused
    }

    #[test]
    fn the_heading_update_is_thinned_by_readings_not_by_samples() {
        // One reading in `every` is fused, whatever the readings' period: counting samples
        // instead would fuse all of the readings every 2nd sample at every = 2 (1500, not
        // 750) and one in 1 of those every 4th at every = 4 (750, not 187).
        assert_eq!(heading_updates(3, 1), 1000);
        assert_eq!(heading_updates(3, 2), 500);
        assert_eq!(heading_updates(1, 2), 1500);
        assert_eq!(heading_updates(2, 2), 750);
        assert_eq!(heading_updates(4, 4), 187);
    }

    /// The still IMU of the test below, tilted 2°, under other gravity settings: the tilt
    /// left after 20 s and the gravity updates fused.
    fn levelled(o: &OrientationOptions) -> (f64, u64) {
        let dt = 1.0 / 285.7;
        let truth = UnitQuaternion::from_euler_angles(2f64.to_radians(), 0.0, 0.0);
        let accel = truth.inverse() * Vector3::new(0.0, 0.0, GRAVITY_MPS2);
        let mut noise = uniform(11);
        let mut f = OrientationFilter::new(o, &start(), dt, None).unwrap();
        for _ in 0..(20.0 / dt) as usize {
            let n = Vector3::new(noise(), noise(), noise());
            f.step(&(n * 0.002), &(accel + n * 0.01), None, dt);
        }
        let up = Vector3::z();
        let up_est = f.eskf.x.world_from_body.inverse() * up;
        let tilt_deg = up_est.angle(&(truth.inverse() * up)).to_degrees();
        (tilt_deg, f.eskf.status.get(crate::AidSource::Gravity).fused)
    }

    #[test]
    fn the_gravity_update_at_rest_may_be_thinned_and_the_robots_quasi_static_one_levels_too() {
        let samples = (20.0 / (1.0 / 285.7)) as u64;
        let every = levelled(&OrientationOptions::default());
        let fourth = levelled(&OrientationOptions {
            rest_gravity_every: 4,
            ..OrientationOptions::default()
        });
        let quasi_static = levelled(&OrientationOptions {
            gravity: GravityAid::QuasiStatic,
            ..OrientationOptions::default()
        });
        eprintln!("tilt left, updates: every {every:?}, every 4th {fourth:?}, quasi-static {quasi_static:?}");
        // The rest detector needs 0.2 s (57 samples) of rest first.
        assert!(every.1 > samples - 100, "{every:?}");
        assert!(fourth.1.abs_diff(samples / 4) < 25, "{fourth:?}");
        // The robot's update runs on every sample near rest, from the first.
        assert_eq!(quasi_static.1, samples);
        for (tilt_deg, _) in [every, fourth, quasi_static] {
            assert!(tilt_deg < 0.05, "{tilt_deg}° left");
        }
    }

    #[test]
    fn the_gyro_bias_is_read_at_rest_as_the_mean_rate_of_its_samples_and_never_without_a_rest() {
        // A still, level IMU whose gyro reads 0.005 rad/s about the vertical, which the
        // start did not take out: 10 s of it.
        let dt = 1.0 / 285.7;
        let run = |gravity: GravityAid, gravity_every: usize, zero_rate_every: usize| {
            let o = OrientationOptions {
                rest_zero_rate_sigma_radps: 0.002,
                rest_zero_rate_every: zero_rate_every,
                gravity,
                rest_gravity_every: gravity_every,
                ..OrientationOptions::default()
            };
            let mut f = OrientationFilter::new(&o, &start(), dt, None).unwrap();
            let still = Vector3::new(0.0, 0.0, GRAVITY_MPS2);
            let gyro = Vector3::new(0.0, 0.0, 0.005);
            for _ in 0..(10.0 / dt) as usize {
                f.step(&gyro, &still, None, dt);
            }
            let s = &f.eskf.status;
            (
                s.get(crate::AidSource::Gravity).fused,
                s.get(crate::AidSource::ZeroRate).fused,
                f.eskf.x.gyro_bias_radps.z,
            )
        };
        // On every rest sample, the gravity update's samples.
        let (gravity, every_sample, bias) = run(GravityAid::AtRest, 1, 1);
        assert!(
            every_sample > 2700 && every_sample == gravity,
            "{every_sample} {gravity}"
        );
        assert!((bias - 0.005).abs() < 1e-4, "{bias}");
        // The mean of eight: an eighth of the updates, whatever the gravity update's cadence,
        // and the same bias learned.
        for gravity_every in [1, 4] {
            let (_, eighth, bias) = run(GravityAid::AtRest, gravity_every, 8);
            assert_eq!(eighth, every_sample / 8, "gravity every {gravity_every}");
            assert!((bias - 0.005).abs() < 1e-4, "{bias}");
        }
        // The robot's quasi-static update has no rest to read the bias at.
        let (_, none, bias) = run(GravityAid::QuasiStatic, 1, 8);
        assert_eq!(none, 0);
        assert!(bias.abs() < 1e-3, "{bias}");
    }

    #[test]
    fn the_ring_gives_the_attitude_its_capacity_less_one_samples_ago() {
        let mut ring = AttitudeRing::new(4);
        assert!(ring.oldest().is_none());
        let turn = |k: usize| UnitQuaternion::from_euler_angles(0.0, 0.0, k as f64 * 0.1);
        for k in 0..10 {
            ring.push(turn(k));
            // Until it is full the oldest is the first; then the one 3 samples before.
            let expected = turn(k.saturating_sub(3));
            assert!(ring.oldest().unwrap().angle_to(&expected) < 1e-12, "at {k}");
        }
    }

    #[test]
    fn a_magnetometer_lag_longer_than_the_ring_and_a_bad_period_are_refused_by_name() {
        let o = OrientationOptions {
            magnetometer_delay_s: 0.2,
            ..OrientationOptions::nine_d()
        };
        let e = OrientationFilter::new(&o, &start(), 0.0035, None).unwrap_err();
        assert_eq!(
            e,
            OrientationError::MagnetometerDelayTooLong {
                samples: 57,
                max: MAX_MAGNETOMETER_DELAY_SAMPLES
            }
        );
        let e = OrientationFilter::new(&o, &start(), 0.0, None).unwrap_err();
        assert_eq!(e, OrientationError::Period { period_s: 0.0 });
    }

    #[test]
    fn a_still_imu_tilted_two_degrees_from_the_start_is_levelled_at_rest_and_its_bias_learned() {
        // The start says level; the IMU is rolled 2° and its gyro reads a bias of 0.01 rad/s.
        let dt = 1.0 / 285.7;
        let truth = UnitQuaternion::from_euler_angles(2f64.to_radians(), 0.0, 0.0);
        let bias = Vector3::new(0.01, -0.005, 0.0);
        let accel = truth.inverse() * Vector3::new(0.0, 0.0, GRAVITY_MPS2);
        let mut noise = uniform(11);
        let mut f =
            OrientationFilter::new(&OrientationOptions::default(), &start(), dt, None).unwrap();
        for _ in 0..(20.0 / dt) as usize {
            let n = Vector3::new(noise(), noise(), noise());
            f.step(&(bias + n * 0.002), &(accel + n * 0.01), None, dt);
        }
        // Inclination: the angle between the true and the estimated up in the body frame
        // (heading is not observable here). At rest a tilt and a horizontal accelerometer
        // bias look alike: the priors split the 2° (1.15° against 0.01/g = 0.058°), which
        // leaves 2° · 0.058² / (1.15² + 0.058²) ≈ 0.005° to the bias.
        let up = Vector3::z();
        let up_est = f.eskf.x.world_from_body.inverse() * up;
        let tilt_deg = up_est.angle(&(truth.inverse() * up)).to_degrees();
        assert!(tilt_deg < 0.02, "{tilt_deg}° off after 20 s at rest");
        let learned = f.eskf.x.gyro_bias_radps;
        assert!(
            (learned.xy() - bias.xy()).amax() < 0.001,
            "bias {learned:?} against {bias:?}"
        );
        // The rest was detected (gravity fused on nearly every sample after the first 0.2 s)
        // and the zero-velocity update ran on every eighth.
        let samples = (20.0 / dt) as u64;
        let status = &f.eskf.status;
        assert!(status.get(crate::AidSource::Gravity).fused > samples - 100);
        assert_eq!(
            status.get(crate::AidSource::ZeroVelocity).fused,
            samples / 8
        );
    }
}
