//! The filter's noise, range and gating parameters (config section `[estimator.filter]`).

use crate::GRAVITY_MPS2;

/// What one IMU sample is, which decides how the interval before it is integrated.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImuSampling {
    /// The mean over the interval that ends at the sample (a sensor that averages or
    /// integrates internally): the interval is integrated with the sample alone.
    IntervalMean,
    /// The value at the sample's instant: the interval is integrated with the mean of its
    /// two ends (trapezoid). Integrated with the new sample alone it would lag by dt/2 —
    /// in a bound's stance, with the pitch rate changing by rad/s within 0.1 s, mrad of
    /// attitude.
    Instantaneous,
}

/// Noise and gating parameters (config section `[estimator.filter]`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FilterParams {
    /// What an IMU sample is (config `imu_samples`).
    pub imu_sampling: ImuSampling,
    /// Gyro white noise, rad/s/√Hz.
    pub gyro_noise_radps_rthz: f64,
    /// Accelerometer white noise, m/s²/√Hz.
    pub accel_noise_mps2_rthz: f64,
    /// With [`ImuSampling::Instantaneous`]: the share of a sample-to-sample change of the
    /// specific force that the interval's trapezoid may miss, taken as velocity noise along
    /// the change (0 = none). A force that steps within the interval is integrated as a ramp;
    /// a step right after a sample (a command that follows each estimate) misses half of it
    /// over the interval: 0.5.
    pub accel_step_fraction: f64,
    /// Gyro bias random walk, rad/s²/√Hz.
    pub gyro_bias_walk_radps2_rthz: f64,
    /// Accelerometer bias random walk, m/s³/√Hz.
    pub accel_bias_walk_mps3_rthz: f64,
    /// Motion-capture noise beyond the covariance each sample carries (1σ, added in
    /// quadrature; alone for a sample without one): position m, orientation rad.
    pub mocap_pos_extra_sigma_m: f64,
    pub mocap_att_extra_sigma_rad: f64,
    /// Stance-foot height and velocity noise (1σ), m and m/s.
    pub leg_height_sigma_m: f64,
    pub leg_vel_sigma_mps: f64,
    /// The stance feet as states ([`crate::aiding::feet`]): 1σ of the kinematic foot
    /// position (encoders, leg geometry), m; the prior on a landing foot's height against
    /// the floor's nominal z = 0 (0 = none), m; the stance foot's random walk, m/√s.
    pub foot_kinematics_sigma_m: f64,
    pub ground_height_sigma_m: f64,
    pub foot_walk_m_rthz: f64,
    /// The ground's speed under the feet along world x is −this (a treadmill's belt, from
    /// the configuration), m/s: a stance foot moves with it.
    pub belt_speed_mps: f64,
    /// Gravity update: base noise (1σ, m/s²) and growth per m/s² of |‖a‖ − g| and per rad/s
    /// of body rate; above `gravity_max_dev_mps2` the update is skipped.
    pub gravity_sigma_mps2: f64,
    pub gravity_sigma_per_dev: f64,
    pub gravity_sigma_per_rate: f64,
    pub gravity_max_dev_mps2: f64,
    /// Velocity uncertainty added per saturated accelerometer sample along each clipped
    /// axis, m/s² (1σ): the true specific force is unknown beyond the range; an impact can
    /// reach tens of g.
    pub saturated_accel_sigma_mps2: f64,
    /// The accelerometer's range, m/s²: a reading at its end is clipped.
    pub accel_range_mps2: f64,
    /// The gyro's range, rad/s: a reading at its end is clipped.
    pub gyro_range_radps: f64,
    /// Attitude-rate uncertainty added per sample with a clipped gyro axis, rad/s (1σ): the
    /// true rate is unknown beyond the range (a fall can spin the body past it).
    pub saturated_gyro_sigma_radps: f64,
    /// Chi-square gates at 99.9 % by the measurement's dimension: 1 (the magnetometer's
    /// heading), 3 (gravity, a stance leg, each half of a motion-capture pose) and 6 (the
    /// pose's two halves fused together).
    pub gate_chi2_1: f64,
    /// 2: a stance foot's x and z.
    pub gate_chi2_2: f64,
    pub gate_chi2_3: f64,
    pub gate_chi2_6: f64,
    /// Variance floor and ceiling applied to every diagonal element.
    pub var_floor: f64,
    pub var_ceiling: f64,
    /// Gyro scale factors estimated beside the filter ([`crate::gyro_scale`], the two-stage
    /// form) with this prior 1σ per axis, a fraction; 0 (or below 1e-6, a prior no gyro's
    /// calibration reaches and whose variance could round to zero): not estimated.
    pub gyro_scale_sigma: f64,
    /// Velocity noise per unit of linear (non-gravity) acceleration, √s: the velocity's
    /// variance grows by (k·‖R·a + g‖)²·dt more per step, so that what assumes the body
    /// does not accelerate (gravity's direction, a zero-velocity pseudo-measurement) weighs
    /// less while it does. 0: none.
    pub linear_accel_velocity_noise_rts: f64,
}

impl Default for FilterParams {
    fn default() -> Self {
        Self {
            imu_sampling: ImuSampling::IntervalMean,
            gyro_noise_radps_rthz: 0.0009,
            accel_noise_mps2_rthz: 0.002,
            accel_step_fraction: 0.5,
            gyro_bias_walk_radps2_rthz: 2e-5,
            accel_bias_walk_mps3_rthz: 2e-4,
            mocap_pos_extra_sigma_m: 0.00005,
            mocap_att_extra_sigma_rad: 0.0002,
            leg_height_sigma_m: 0.004,
            leg_vel_sigma_mps: 0.05,
            foot_kinematics_sigma_m: 0.001,
            ground_height_sigma_m: 0.004,
            foot_walk_m_rthz: 0.001,
            belt_speed_mps: 0.0,
            gravity_sigma_mps2: 0.3,
            gravity_sigma_per_dev: 4.0,
            gravity_sigma_per_rate: 2.0,
            gravity_max_dev_mps2: 1.5,
            saturated_accel_sigma_mps2: 500.0,
            accel_range_mps2: 1.7 * GRAVITY_MPS2,
            gyro_range_radps: 300.0 * core::f64::consts::PI / 180.0,
            saturated_gyro_sigma_radps: 5.0,
            gate_chi2_1: 10.83,
            gate_chi2_2: 13.82,
            gate_chi2_3: 16.27,
            gate_chi2_6: 22.46,
            var_floor: 1e-14,
            var_ceiling: 1e4,
            gyro_scale_sigma: 0.0,
            linear_accel_velocity_noise_rts: 0.0,
        }
    }
}
