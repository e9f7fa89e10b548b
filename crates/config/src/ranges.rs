//! The allowed range of every numeric key (`RANGES`), and the check of a whole configuration
//! against it: every number of the effective configuration (the file over the defaults) is
//! looked up by its dotted key; a key without a range is a bug of this table (the test
//! `every_numeric_key_has_a_range_and_each_is_enforced` walks the config structs and fails
//! on it). Non-finite values are outside every range.

use core::f64::consts::PI;

/// A closed or half-open interval of allowed values (always finite).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Range {
    pub min: f64,
    /// The minimum itself is not allowed (a positive quantity).
    pub min_open: bool,
    pub max: f64,
}

impl Range {
    pub fn contains(&self, v: f64) -> bool {
        v.is_finite()
            && v <= self.max
            && if self.min_open {
                v > self.min
            } else {
                v >= self.min
            }
    }
}

impl core::fmt::Display for Range {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        let open = if self.min_open { "(" } else { "[" };
        write!(f, "{open}{}, {}]", self.min, self.max)
    }
}

/// (0, max]: a positive quantity.
const fn pos(max: f64) -> Range {
    Range {
        min: 0.0,
        min_open: true,
        max,
    }
}

/// [0, max].
const fn nonneg(max: f64) -> Range {
    Range {
        min: 0.0,
        min_open: false,
        max,
    }
}

/// [min, max].
const fn between(min: f64, max: f64) -> Range {
    Range {
        min,
        min_open: false,
        max,
    }
}

/// Above `min`, to `max`.
const fn above(min: f64, max: f64) -> Range {
    Range {
        min,
        min_open: true,
        max,
    }
}

const U32: f64 = u32::MAX as f64;
const U64: f64 = u64::MAX as f64;

/// Every numeric key and its range (array keys: each element). The bounds are what the
/// quantity can physically or sensibly be, wide enough for any robot of this kind; the
/// cross-key rules (rates that must divide, priorities that must order) are in
/// `Config::validate`.
pub const RANGES: &[(&str, Range)] = &[
    ("scenario.seed", nonneg(U64)),
    ("sim.rate_hz", between(1.0, 100_000.0)),
    ("sim.command_timeout_ms", pos(10_000.0)),
    ("sim.plant.mass_kg", pos(10_000.0)),
    ("sim.plant.inertia_kgm2", pos(10_000.0)),
    ("sim.plant.leg_stiffness_npm", pos(1e8)),
    ("sim.plant.leg_damping_nspm", nonneg(1e6)),
    ("sim.plant.leg_free_length_m", pos(10.0)),
    ("sim.plant.hip_separation_m", pos(10.0)),
    ("sim.plant.leg_servo_tau_s", pos(10.0)),
    ("sim.plant.thrust_rate_mps", pos(100.0)),
    ("sim.plant.step_s", pos(0.01)),
    ("sim.plant.lateral_amplitude_m", nonneg(1.0)),
    ("sim.plant.roll_amplitude_rad", nonneg(PI)),
    ("sim.plant.yaw_amplitude_rad", nonneg(PI)),
    ("sim.plant.ground_stiffness_npm", pos(1e9)),
    ("sim.plant.ground_damping_nspm", pos(1e7)),
    ("sim.plant.friction_coefficient", pos(10.0)),
    ("sim.plant.slip_damping_nspm", pos(1e7)),
    ("sim.plant.terrain_undulation_m", nonneg(1.0)),
    ("sim.plant.terrain_step_m", nonneg(1.0)),
    ("sim.plant.terrain_step_spacing_m", between(0.01, 1000.0)),
    ("sim.imu.gyro_noise_radps_rthz", nonneg(1.0)),
    ("sim.imu.accel_noise_mps2_rthz", nonneg(10.0)),
    ("sim.imu.gyro_bias_sigma_radps", nonneg(1.0)),
    ("sim.imu.accel_bias_sigma_mps2", nonneg(10.0)),
    ("sim.imu.gyro_bias_walk_radps2_rthz", nonneg(1.0)),
    ("sim.imu.accel_bias_walk_mps3_rthz", nonneg(10.0)),
    ("sim.imu.scale_error_sigma", nonneg(0.5)),
    ("sim.imu.misalignment_sigma_rad", nonneg(0.5)),
    ("sim.imu.gyro_range_dps", pos(10_000.0)),
    ("sim.imu.gyro_lsb_dps", pos(100.0)),
    ("sim.imu.accel_range_g", pos(1000.0)),
    ("sim.imu.accel_lsb_mg", pos(1000.0)),
    ("sim.imu.jitter_sigma_s", nonneg(0.01)),
    ("sim.imu.warmup_rise_c", nonneg(100.0)),
    ("sim.imu.warmup_time_constant_s", pos(1e6)),
    ("sim.imu.gyro_bias_per_c_sigma_radps", nonneg(1.0)),
    ("sim.imu.accel_bias_per_c_sigma_mps2", nonneg(10.0)),
    (
        "sim.imu.gyro_g_sensitivity_sigma_radps_per_mps2",
        nonneg(1.0),
    ),
    ("sim.imu.nonlinearity_fraction_of_range", nonneg(0.5)),
    ("sim.mocap.marker_noise_m", nonneg(1.0)),
    ("sim.mocap.occlusion_probability", between(0.0, 1.0)),
    ("sim.mocap.frame_drop_probability", between(0.0, 1.0)),
    ("sim.mocap.latency_s", nonneg(1.0)),
    ("sim.mocap.latency_jitter_s", nonneg(0.1)),
    ("sim.mocap.calibration_error_m", nonneg(1.0)),
    ("sim.mocap.calibration_error_rad", nonneg(0.5)),
    ("sim.legs.angle_resolution_rad", nonneg(0.1)),
    ("sim.legs.length_noise_m", nonneg(0.1)),
    ("sim.legs.length_resolution_m", nonneg(0.1)),
    ("sim.legs.length_offset_m", between(-0.1, 0.1)),
    ("sim.legs.rate_filter_time_constant_s", nonneg(1.0)),
    ("imu.rate_hz", between(1.0, 10_000.0)),
    ("imu.spi_speed_hz", between(1_000.0, 10_000_000.0)),
    ("imu.spi_retries", nonneg(100.0)),
    ("imu.gyro_range_dps", pos(300.0)),
    ("imu.filter_taps_log2", nonneg(7.0)),
    ("imu.gyro_lsb_dps", pos(100.0)),
    ("imu.accel_lsb_mg", pos(1000.0)),
    ("imu.stuck_after_ms", pos(10_000.0)),
    ("mocap.rate_hz", between(1.0, 10_000.0)),
    ("mocap.rigid_body_id", nonneg(U32)),
    ("mocap.latency_s", nonneg(1.0)),
    ("mocap.markers_body_m", between(-10.0, 10.0)),
    (
        "mocap.world_from_camera_rpy_rad",
        between(-2.0 * PI, 2.0 * PI),
    ),
    ("mocap.camera_origin_world_m", between(-1000.0, 1000.0)),
    ("mocap.max_fit_rms_m", pos(1.0)),
    ("mocap.marker_sigma_m", pos(1.0)),
    ("estimator.core", nonneg(1023.0)),
    ("estimator.wake_guard_us", nonneg(100_000.0)),
    ("estimator.fifo_priority", nonneg(99.0)),
    ("estimator.imu_deadline_periods", above(1.0, 1000.0)),
    ("estimator.compute_budget_us", pos(1e6)),
    ("estimator.mocap_stale_ms", pos(1e5)),
    ("estimator.legs_stale_ms", pos(1e5)),
    ("estimator.invalid_after_ms", pos(1e5)),
    ("estimator.seq_gap_tolerance", nonneg(1e6)),
    ("estimator.imu_gyro_limit_radps", pos(1000.0)),
    ("estimator.imu_accel_limit_mps2", pos(10_000.0)),
    ("estimator.init_samples", between(1.0, 1e6)),
    ("estimator.max_consecutive_misses", nonneg(1e9)),
    ("estimator.max_consecutive_overruns", nonneg(1e9)),
    ("estimator.fixed_lag_ms", nonneg(60.0)),
    ("estimator.fixed_lag_every_ms", pos(1e5)),
    ("estimator.updates_every_cycles", between(1.0, 1000.0)),
    ("estimator.hip_separation_m", pos(10.0)),
    ("estimator.leg_free_length_m", pos(10.0)),
    ("estimator.mocap_tilt_prior_sigma_rad", between(0.0, 0.1)),
    ("estimator.foothold_sigma_m", pos(1.0)),
    ("estimator.foothold_patch_m", pos(100.0)),
    ("estimator.rest_velocity_sigma_mps", between(0.0, 10.0)),
    ("estimator.rest_zero_rate_sigma_radps", between(0.0, 1.0)),
    ("estimator.rest_gyro_radps", pos(1.0)),
    ("estimator.rest_accel_dev_mps2", pos(10.0)),
    ("estimator.rest_s", pos(60.0)),
    ("estimator.imu_delay_s", nonneg(0.1)),
    ("estimator.filter.gyro_noise_radps_rthz", pos(1.0)),
    ("estimator.filter.accel_noise_mps2_rthz", pos(10.0)),
    ("estimator.filter.accel_step_fraction", between(0.0, 1.0)),
    ("estimator.filter.gyro_bias_walk_radps2_rthz", nonneg(1.0)),
    ("estimator.filter.accel_bias_walk_mps3_rthz", nonneg(10.0)),
    ("estimator.filter.mocap_pos_extra_sigma_m", pos(1.0)),
    ("estimator.filter.mocap_att_extra_sigma_rad", pos(1.0)),
    ("estimator.filter.leg_height_sigma_m", pos(1.0)),
    ("estimator.filter.leg_vel_sigma_mps", pos(10.0)),
    ("estimator.filter.foot_kinematics_sigma_m", pos(1.0)),
    ("estimator.filter.ground_height_sigma_m", nonneg(10.0)),
    ("estimator.filter.foot_walk_m_rthz", nonneg(10.0)),
    ("estimator.filter.belt_speed_mps", between(-10.0, 10.0)),
    ("sim.plant.belt_speed_mps", between(-10.0, 10.0)),
    ("gait.controller.belt_speed_mps", between(-10.0, 10.0)),
    ("estimator.filter.gravity_sigma_mps2", pos(100.0)),
    ("estimator.filter.gravity_max_dev_mps2", pos(100.0)),
    // Its prior well inside the plausibility bound `Eskf::check` holds the stage to (±0.2).
    ("estimator.filter.gyro_scale_sigma", between(0.0, 0.05)),
    (
        "estimator.filter.linear_accel_velocity_noise_rts",
        nonneg(1.0),
    ),
    ("estimator.planar.mass_kg", pos(10_000.0)),
    ("estimator.planar.inertia_kgm2", pos(10_000.0)),
    ("estimator.planar.leg_stiffness_npm", pos(1e8)),
    ("estimator.planar.leg_damping_nspm", nonneg(1e6)),
    ("estimator.planar.accel_noise_mps2_rthz", pos(1000.0)),
    (
        "estimator.planar.angular_accel_noise_radps2_rthz",
        pos(1000.0),
    ),
    ("estimator.planar.gyro_sigma_radps", pos(10.0)),
    ("estimator.planar.mocap_pos_sigma_m", pos(1.0)),
    ("estimator.planar.mocap_pitch_sigma_rad", pos(1.0)),
    ("gait.rate_hz", between(1.0, 10_000.0)),
    ("gait.wake_guard_us", nonneg(100_000.0)),
    ("gait.estimate_stale_ms", pos(10_000.0)),
    ("gait.encoder_noise_rad", nonneg(1.0)),
    ("gait.contact.touchdown_compression_m", pos(0.2)),
    ("gait.contact.liftoff_compression_m", nonneg(0.2)),
    ("gait.contact.confirm_s", nonneg(0.1)),
    ("gait.contact.actuator_rate_mps", pos(100.0)),
    ("gait.controller.forward_speed_mps", between(-10.0, 10.0)),
    ("gait.controller.hop_height_m", pos(5.0)),
    ("gait.controller.stand_time_s", nonneg(3600.0)),
    ("gait.controller.speed_gain_s", nonneg(10.0)),
    ("gait.controller.speed_integral_gain", nonneg(100.0)),
    ("gait.controller.foot_offset_max_m", nonneg(1.0)),
    ("gait.controller.height_gain", nonneg(10.0)),
    ("gait.controller.thrust_max_m", nonneg(1.0)),
    ("gait.controller.retract_m", nonneg(1.0)),
    (
        "gait.controller.pitch_thrust_gain_m_per_rad",
        between(-10.0, 10.0),
    ),
    ("gait.controller.pitch_mean_tau_s", pos(100.0)),
    ("gait.controller.pitch_kp_nm_per_rad", nonneg(1e5)),
    ("gait.controller.pitch_kd_nms_per_rad", nonneg(1e5)),
    ("gait.controller.apex_lead_m", between(-1.0, 1.0)),
    ("gait.controller.pitch_rate_limit_radps", pos(100.0)),
    ("gait.controller.pronk_pitch_rate_limit_radps", pos(100.0)),
    ("gait.controller.attitude_kp_nm_per_rad", nonneg(1e5)),
    ("gait.controller.attitude_kd_nms_per_rad", nonneg(1e5)),
    ("gait.controller.launch_thrust_m", nonneg(1.0)),
    ("gait.controller.brake_band_m", nonneg(1.0)),
    ("gait.controller.brake_m", nonneg(1.0)),
    ("gait.controller.speed_torque_gain_nms_per_m", nonneg(1e5)),
    ("gait.controller.hip_half_separation_m", pos(5.0)),
    ("gait.controller.fall_pitch_rad", pos(PI)),
    ("gait.controller.fall_height_m", nonneg(10.0)),
    ("gait.controller.torque_limit_nm", pos(1e5)),
    ("gait.controller.resume_within_s", nonneg(3600.0)),
    ("gait.controller.stand_kp_nm_per_rad", nonneg(1e5)),
    ("gait.controller.stand_kd_nms_per_rad", nonneg(1e5)),
    ("health.rate_hz", between(0.1, 1000.0)),
    ("fault_injection.stall_ms", nonneg(1e5)),
    ("fault_injection.stall_cycles", nonneg(1e6)),
    ("fault_injection.imu_stuck_miso_after_ms", nonneg(1e7)),
    ("fault_injection.imu_stuck_miso_word", nonneg(65_535.0)),
    (
        "fault_injection.imu_bad_sample_probability",
        between(0.0, 1.0),
    ),
    ("realtime.sim_fifo_priority", nonneg(99.0)),
    ("realtime.imu_fifo_priority", nonneg(99.0)),
    ("realtime.gait_fifo_priority", nonneg(99.0)),
    ("realtime.timer_slack_ns", nonneg(1e9)),
    ("record.rotate_mb", between(1.0, 1e6)),
    ("record.rotate_s", between(1.0, 86_400.0 * 7.0)),
    ("record.flush_ms", between(10.0, 1000.0)),
    ("record.queue_samples", between(16.0, 1e7)),
    ("view.queue_messages", between(16.0, 1e7)),
    ("bridge.queue_messages", between(16.0, 1e7)),
    ("bridge.drain_ms", between(0.1, 1000.0)),
    // A stop waits for one blocked put at most: below the unit's TimeoutStopSec (5 s).
    ("bridge.stalled_peer_close_ms", between(10.0, 4000.0)),
];

/// The range of a key.
pub fn range_of(key: &str) -> Option<Range> {
    RANGES.iter().find(|(k, _)| *k == key).map(|(_, r)| *r)
}

/// Every numeric leaf of a TOML value: (dotted key, value); array elements share their key.
pub fn numeric_leaves(prefix: &str, v: &toml::Value, out: &mut Vec<(String, f64)>) {
    match v {
        toml::Value::Table(t) => {
            for (k, x) in t {
                let key = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}.{k}")
                };
                numeric_leaves(&key, x, out);
            }
        }
        toml::Value::Array(a) => {
            for x in a {
                numeric_leaves(prefix, x, out);
            }
        }
        toml::Value::Integer(i) => out.push((prefix.to_string(), *i as f64)),
        toml::Value::Float(f) => out.push((prefix.to_string(), *f)),
        _ => {}
    }
}

/// Line and column (1-based) of `key = …` in TOML text, when it is written there as
/// `key = …` under its `[section]` header (the usual layout).
pub fn locate(text: &str, dotted: &str) -> Option<(usize, usize)> {
    let (section, key) = dotted.rsplit_once('.').unwrap_or(("", dotted));
    let mut in_section = section.is_empty();
    for (i, line) in text.lines().enumerate() {
        let t = line.trim_start();
        if t.starts_with('[') {
            let name = t
                .trim_end()
                .trim_start_matches('[')
                .split(']')
                .next()
                .unwrap_or("");
            in_section = name.trim() == section;
            continue;
        }
        if in_section {
            if let Some((k, _)) = t.split_once('=') {
                if k.trim() == key {
                    return Some((i + 1, line.len() - t.len() + 1));
                }
            }
        }
    }
    None
}
