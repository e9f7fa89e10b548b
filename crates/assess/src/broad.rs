//! BROAD trials (Laidig et al., 2021), in the CSV layout of `shared/data/broad/README.md`.

use std::path::{Path, PathBuf};

use nalgebra::{Quaternion, UnitQuaternion, Vector3};

/// The columns a trial must have, in this order.
pub const COLUMNS: [&str; 18] = [
    "t_s", "gyr_x", "gyr_y", "gyr_z", "acc_x", "acc_y", "acc_z", "mag_x", "mag_y", "mag_z",
    "ref_qw", "ref_qx", "ref_qy", "ref_qz", "ref_px", "ref_py", "ref_pz", "movement",
];

#[derive(Debug, thiserror::Error)]
#[error("{file}:{line}: {problem}")]
pub struct ReadError {
    pub file: PathBuf,
    /// 1-based line number (0 when the problem is the file as a whole).
    pub line: usize,
    pub problem: String,
}

/// One trial in memory.
#[derive(Debug, Clone, Default)]
pub struct Trial {
    pub name: String,
    pub t_s: Vec<f64>,
    pub gyro_radps: Vec<Vector3<f64>>,
    pub accel_mps2: Vec<Vector3<f64>>,
    pub mag_ut: Vec<Vector3<f64>>,
    /// world(ENU)_from_imu; `None` where the cameras lost the markers.
    pub reference: Vec<Option<UnitQuaternion<f64>>>,
    pub movement: Vec<bool>,
    /// Reference position of the marker body, m; `None` where lost.
    pub ref_pos_m: Vec<Option<Vector3<f64>>>,
}

impl Trial {
    pub fn len(&self) -> usize {
        self.t_s.len()
    }

    pub fn is_empty(&self) -> bool {
        self.t_s.is_empty()
    }

    /// Mean sample period, s.
    pub fn period_s(&self) -> f64 {
        if self.len() < 2 {
            return 0.0;
        }
        (self.t_s[self.len() - 1] - self.t_s[0]) / (self.len() - 1) as f64
    }
}

/// Reads a trial; `.gz` files are decompressed.
pub fn read(path: &Path) -> Result<Trial, ReadError> {
    // The IMU and magnetometer columns must be finite; the reference may be NaN (lost).
    let rows = crate::logs::rows(path, &COLUMNS, 10)?;
    let mut trial = Trial {
        name: path
            .file_name()
            .map(|n| n.to_string_lossy().to_string())
            .unwrap_or_default(),
        ..Trial::default()
    };
    for f in &rows {
        trial.t_s.push(f[0]);
        trial.gyro_radps.push(Vector3::new(f[1], f[2], f[3]));
        trial.accel_mps2.push(Vector3::new(f[4], f[5], f[6]));
        trial.mag_ut.push(Vector3::new(f[7], f[8], f[9]));
        let q = Quaternion::new(f[10], f[11], f[12], f[13]);
        trial.reference.push(
            q.coords
                .iter()
                .all(|v| v.is_finite())
                .then(|| UnitQuaternion::from_quaternion(q)),
        );
        trial.movement.push(f[17] != 0.0);
        let p = Vector3::new(f[14], f[15], f[16]);
        trial
            .ref_pos_m
            .push(p.iter().all(|v| v.is_finite()).then_some(p));
    }
    Ok(trial)
}

/// The benchmark's errors, degrees.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scores {
    pub inclination_rmse_deg: f64,
    pub heading_rmse_deg: f64,
    pub total_rmse_deg: f64,
    pub samples: usize,
}

/// Errors of one estimate against one reference (both world_from_imu), degrees:
/// (total, heading, inclination) of `q_err = q_est ⊗ q_ref⁻¹`.
pub fn errors_deg(est: &UnitQuaternion<f64>, reference: &UnitQuaternion<f64>) -> (f64, f64, f64) {
    let e = est * reference.inverse();
    let (w, z) = (e.w, e.k);
    let total = 2.0 * w.abs().min(1.0).acos();
    let heading = 2.0 * (z / w).abs().atan();
    let inclination = 2.0 * (w * w + z * z).sqrt().min(1.0).acos();
    (
        total.to_degrees(),
        heading.to_degrees(),
        inclination.to_degrees(),
    )
}

/// Scores `estimates` (one per sample) against the trial's reference.
pub fn score(trial: &Trial, estimates: &[UnitQuaternion<f64>]) -> Scores {
    let (mut t, mut h, mut i, mut n) = (0.0, 0.0, 0.0, 0usize);
    for (k, est) in estimates.iter().enumerate().take(trial.len()) {
        let (Some(r), true) = (trial.reference[k], trial.movement[k]) else {
            continue;
        };
        let (et, eh, ei) = errors_deg(est, &r);
        t += et * et;
        h += eh * eh;
        i += ei * ei;
        n += 1;
    }
    let rms = |s: f64| (s / n.max(1) as f64).sqrt();
    Scores {
        inclination_rmse_deg: rms(i),
        heading_rmse_deg: rms(h),
        total_rmse_deg: rms(t),
        samples: n,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;

    fn header() -> String {
        format!("# test\n{}\n", COLUMNS.join(","))
    }

    fn row(t: f64) -> String {
        format!("{t},0,0,0,0,0,9.81,20,0,-40,1,0,0,0,0,0,0,1\n")
    }

    fn write(name: &str, text: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("qs-broad-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        p
    }

    #[test]
    fn a_well_formed_file_is_read() {
        let p = write("ok.csv", &(header() + &row(0.0) + &row(0.0035)));
        let t = read(&p).unwrap();
        assert_eq!(t.len(), 2);
        assert!(t.reference[0].is_some());
    }

    #[test]
    fn errors_name_the_file_the_line_and_the_problem() {
        let cases = [
            (
                "missing.csv",
                header().replace(",movement", "") + &row(0.0),
                2,
                "movement",
            ),
            (
                "nonmono.csv",
                header() + &row(1.0) + &row(0.5),
                4,
                "does not increase",
            ),
            (
                "nan.csv",
                header() + &row(0.0).replacen(",0,0,0,", ",nan,0,0,", 1),
                3,
                "not finite",
            ),
            (
                "text.csv",
                header() + &row(0.0).replace("9.81", "x"),
                3,
                "not a number",
            ),
            ("empty.csv", String::new(), 0, "empty"),
        ];
        for (name, text, line, problem) in cases {
            let p = write(name, &text);
            let e = read(&p).unwrap_err();
            assert_eq!(e.line, line, "{name}: {e}");
            assert!(e.problem.contains(problem), "{name}: {e}");
            assert!(e.to_string().contains(name));
        }
    }

    #[test]
    fn a_truncated_gzip_is_an_error_not_a_short_trial() {
        let mut gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::default());
        let mut text = header();
        for k in 0..2000 {
            text += &row(k as f64 * 0.0035);
        }
        gz.write_all(text.as_bytes()).unwrap();
        let bytes = gz.finish().unwrap();
        let dir = std::env::temp_dir().join(format!("qs-broad-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("cut.csv.gz");
        std::fs::write(&p, &bytes[..bytes.len() / 2]).unwrap();
        let e = read(&p).unwrap_err();
        assert!(e.problem.contains("truncated"), "{e}");
    }

    #[test]
    fn the_metric_separates_heading_from_inclination() {
        let r = UnitQuaternion::identity();
        let yawed = UnitQuaternion::from_euler_angles(0.0, 0.0, 0.1);
        let (t, h, i) = errors_deg(&yawed, &r);
        assert!(i < 1e-9 && (h - 0.1f64.to_degrees()).abs() < 1e-9 && (t - h).abs() < 1e-9);
        let tilted = UnitQuaternion::from_euler_angles(0.05, 0.0, 0.0);
        let (_, h, i) = errors_deg(&tilted, &r);
        assert!(h < 1e-9 && (i - 0.05f64.to_degrees()).abs() < 1e-9);
    }
}

/// Heading noise of the magnetometer update for 9D runs (1σ): loose, since indoor fields are
/// disturbed; chosen by leave-one-trial-out cross-validation over the eight BROAD trials.
pub const MAGNETOMETER_HEADING_SIGMA_RAD: f64 = 0.5;

/// Settings of the 6D orientation estimate on recorded data (one set for every trial).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OrientationOptions {
    pub filter: quadstate_ekf::FilterParams,
    /// A hand-held or table-top IMU does not travel: zero velocity with this 1σ, m/s.
    pub zero_velocity_sigma_mps: f64,
    /// The zero-velocity pseudo-measurement on one sample in this many, its σ divided by
    /// √n so the information per second stays the same (4: the scores agree with every
    /// sample's to 1e-4°, at a third of the update cost).
    pub zero_velocity_every: usize,
    /// Rest = gyro below this and |‖a‖ − g| below `rest_accel_dev_mps2` for `rest_s`.
    pub rest_gyro_radps: f64,
    pub rest_accel_dev_mps2: f64,
    pub rest_s: f64,
    /// Gravity update noise at rest, m/s² (1σ).
    pub rest_gravity_sigma_mps2: f64,
    /// Initial 1σ of the accelerometer bias, m/s².
    pub accel_bias_sigma_mps2: f64,
    /// Longest initial rest used for the alignment and the gyro bias, s.
    pub init_max_s: f64,
    /// 9D: heading from the magnetometer with this noise (1σ, rad); `None` = 6D.
    pub magnetometer_heading_sigma_rad: Option<f64>,
    /// Gyro scale factors estimated beside the filter, with this prior 1σ per axis
    /// (fraction); `None` = not estimated. See [`GyroScale`].
    pub gyro_scale_sigma: Option<f64>,
    /// The magnetometer's reading lags the gyro's by this much, s: each reading is turned by
    /// the attitude change since (from the filter's own recent attitudes) before it is fused.
    pub magnetometer_delay_s: f64,
    /// A reading equal to the one before is not fused again (a magnetometer slower than the
    /// IMU repeats its last value).
    pub magnetometer_skip_repeated: bool,
    /// Magnetic disturbance rejection for the heading update (9D), seeded with the field of
    /// the initial rest; `None`: every reading is used.
    pub mag_disturbance: Option<quadstate_ekf::aiding::magnetic_disturbance::MagDisturbanceParams>,
    /// Velocity noise per unit of linear (non-gravity) acceleration, √s: the velocity's
    /// variance grows by (k·‖R·a + g‖)²·dt more per step, so that a translation's
    /// accelerations, which the zero-velocity pseudo-measurement would read as tilt, weigh less.
    pub linear_accel_velocity_noise_rts: f64,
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
            filter: quadstate_ekf::FilterParams {
                gyro_noise_radps_rthz: 0.003,
                accel_noise_mps2_rthz: 0.006,
                // BROAD's IMU reads rates past the ADIS16354's 300 °/s (unclipped), which the
                // filter's default would treat as clipped: ±2000 °/s, a consumer IMU's range.
                gyro_range_radps: 2000f64.to_radians(),
                ..quadstate_ekf::FilterParams::default()
            },
            zero_velocity_sigma_mps: 2.0,
            zero_velocity_every: 4,
            rest_gyro_radps: 0.05,
            rest_accel_dev_mps2: 0.3,
            rest_s: 0.2,
            rest_gravity_sigma_mps2: 0.03,
            accel_bias_sigma_mps2: 0.01,
            init_max_s: 1.0,
            magnetometer_heading_sigma_rad: None,
            // 0.5 %: a MEMS gyro's scale-factor error after calibration, as a prior.
            gyro_scale_sigma: Some(0.005),
            magnetometer_delay_s: 0.0,
            magnetometer_skip_repeated: false,
            mag_disturbance: None,
            // Both chosen by leave-one-trial-out cross-validation over the eight BROAD
            // trials (docs/results.md, "BROAD, the eight trials").
            linear_accel_velocity_noise_rts: 0.005,
            gyro_scale_max_linear_accel_mps2: 2.0,
        }
    }
}

impl OrientationOptions {
    /// The 9D settings: heading from the magnetometer (`MAGNETOMETER_HEADING_SIGMA_RAD`), and
    /// no gyro scale stage (it improves the inclination but worsens trial 04's heading, and
    /// heading is what 9D is for: on the eight trials the cross-validation below chose it off).
    /// The magnetometer's settings were chosen by leave-one-trial-out cross-validation over
    /// the eight BROAD trials (docs/results.md, "BROAD, the eight trials"): of the lags
    /// tried (0, 3, 4, 5 samples) 4 (14 ms) scores best; the about one reading in three
    /// that repeats the one before scores a little better fused again than skipped (each is
    /// turned by the same 4 samples, though a repeat is older).
    pub fn nine_d() -> Self {
        use quadstate_ekf::aiding::magnetic_disturbance::MagDisturbanceParams;
        Self {
            magnetometer_heading_sigma_rad: Some(MAGNETOMETER_HEADING_SIGMA_RAD),
            gyro_scale_sigma: None,
            magnetometer_delay_s: 0.014,
            magnetometer_skip_repeated: false,
            mag_disturbance: Some(MagDisturbanceParams {
                norm_rel_threshold: 0.2,
                ..MagDisturbanceParams::default()
            }),
            ..Self::default()
        }
    }
}

/// A measured rate with the scale factors `scale` taken out (to first order).
fn unscaled(gyro_radps: &Vector3<f64>, scale: &Vector3<f64>) -> Vector3<f64> {
    gyro_radps - gyro_radps.component_mul(scale)
}

/// Gyro scale factors s (ω_measured ≈ (1 + s)·ω + b), estimated beside the 15-state filter
/// as the second stage of a two-stage filter (Friedland's separate-bias form): the filter
/// runs on the rates corrected by the current ŝ; `sens` is the sensitivity of its error
/// state to the remaining scale error (propagated with the filter's Φ, driven by the rate,
/// and passed through (I − KH) at each update); each update's innovation, which the filter
/// takes as its own, also updates ŝ through H·sens, and the state moves by sens·Δŝ. For a
/// constant s this is the augmented 18-state filter split in two, so the filter's own states
/// and code stay as they are.
#[derive(Debug, Clone)]
struct GyroScale {
    scale: Vector3<f64>,
    cov: nalgebra::Matrix3<f64>,
    sens: nalgebra::SMatrix<f64, 15, 3>,
}

impl GyroScale {
    fn new(sigma: f64) -> Self {
        Self {
            scale: Vector3::zeros(),
            cov: nalgebra::Matrix3::identity() * (sigma * sigma),
            sens: nalgebra::SMatrix::zeros(),
        }
    }

    /// The sensitivity through one prediction with transition `phi` and measured rate.
    fn predict(&mut self, phi: &quadstate_ekf::Mat15, gyro_radps: &Vector3<f64>, dt_s: f64) {
        self.sens = phi * self.sens;
        // δθ̇ = … − diag(ω_m)·δs: the scale error enters the attitude as the bias does, ×ω.
        for i in 0..3 {
            self.sens[(i, i)] -= gyro_radps[i] * dt_s;
        }
    }

    /// The sensitivity through an update the filter applied (Jacobian `h`, noise `rn`, its
    /// covariance before the update `p`): sens ← (I − KH)·sens. Returns the update's S and
    /// H·sens from before it, or `None` when S is singular (the filter then applied nothing).
    fn pass<const M: usize>(
        &mut self,
        p: &quadstate_ekf::Mat15,
        h: &nalgebra::SMatrix<f64, M, 15>,
        rn: &nalgebra::SMatrix<f64, M, M>,
    ) -> Option<(nalgebra::SMatrix<f64, M, M>, nalgebra::SMatrix<f64, M, 3>)> {
        let g = p * h.transpose();
        let s = h * g + rn;
        let hs = h * self.sens;
        self.sens -= g * s.try_inverse()? * hs;
        Some((s, hs))
    }

    /// One update the filter `f` applied, with its residual `r` (see [`GyroScale::pass`] for
    /// the rest): its innovation also updates ŝ, and the state moves by sens·Δŝ.
    fn update<const M: usize>(
        &mut self,
        f: &mut quadstate_ekf::Eskf,
        p: &quadstate_ekf::Mat15,
        r: &nalgebra::SVector<f64, M>,
        h: &nalgebra::SMatrix<f64, M, 15>,
        rn: &nalgebra::SMatrix<f64, M, M>,
    ) {
        let Some((s, hs)) = self.pass(p, h, rn) else {
            return;
        };
        let Some(ss_inv) = (hs * self.cov * hs.transpose() + s).try_inverse() else {
            return;
        };
        let ks = self.cov * hs.transpose() * ss_inv;
        let ds = ks * r;
        let ikh = nalgebra::Matrix3::identity() - ks * hs;
        self.cov = ikh * self.cov * ikh.transpose() + ks * s * ks.transpose();
        self.cov = (self.cov + self.cov.transpose()) * 0.5;
        self.scale += ds;
        f.x = quadstate_ekf::smoothing::apply_error(&f.x, &(self.sens * ds));
    }
}

/// Orientation estimate of a trial with the project's EKF (6D: gyro and accelerometer).
/// The accelerometer enters twice: through a loose zero-velocity pseudo-measurement (tilt
/// errors integrate into velocity, short translational accelerations average out) and as
/// gravity direction at detected rest. The first samples at rest (up to `init_max_s`) give
/// the initial tilt and gyro bias; heading starts at zero (inclination does not depend on it).
pub fn estimate(trial: &Trial, o: &OrientationOptions) -> Vec<UnitQuaternion<f64>> {
    let mut out = Vec::with_capacity(trial.len());
    run_filter(trial, o, None, |_, f| out.push(f.x.world_from_body));
    out
}

/// One step of the forward pass as the RTS smoother needs it.
struct Step {
    x_prior: quadstate_ekf::NominalState,
    p_prior: quadstate_ekf::Mat15,
    x_post: quadstate_ekf::NominalState,
    p_post: quadstate_ekf::Mat15,
}

/// The Rauch–Tung–Striebel smoothed orientation of a trial (offline: every sample's estimate
/// uses the whole recording): the forward pass of [`estimate`], then the backward pass over
/// its priors and posteriors (`quadstate_ekf::smoothing`). Memory ≈ 3.7 KB per sample.
pub fn smooth(trial: &Trial, o: &OrientationOptions) -> Vec<UnitQuaternion<f64>> {
    use quadstate_ekf::smoothing::{backward_step, transition};
    // With the scale estimated, a first pass gives its value at the end of the recording, and
    // the smoothed pass runs on the rates corrected by it: the smoother then works on the
    // 15-state filter it is exact for.
    let scale = o
        .gyro_scale_sigma
        .and_then(|_| run_filter(trial, o, None, |_, _| {}));
    let mut steps: Vec<Step> = Vec::with_capacity(trial.len());
    let scale = scale.unwrap_or_else(Vector3::zeros);
    run_filter(trial, o, Some(scale), |prior, f| {
        let (x_prior, p_prior) = prior.unwrap_or((f.x, f.p));
        steps.push(Step {
            x_prior,
            p_prior,
            x_post: f.x,
            p_post: f.p,
        });
    });
    let n = steps.len();
    let mut smoothed: Vec<quadstate_ekf::NominalState> = steps.iter().map(|s| s.x_post).collect();
    for k in (0..n.saturating_sub(1)).rev() {
        let (post, next) = (&steps[k], &steps[k + 1]);
        let w = unscaled(&trial.gyro_radps[k + 1], &scale) - post.x_post.gyro_bias_radps;
        let a = trial.accel_mps2[k + 1] - post.x_post.accel_bias_mps2;
        let r = post
            .x_post
            .world_from_body
            .to_rotation_matrix()
            .into_inner();
        let dt = trial.t_s[k + 1] - trial.t_s[k];
        let phi = transition(&w, &a, &r, dt);
        if let Some(x) = backward_step(
            &post.x_post,
            &post.p_post,
            &phi,
            &next.x_prior,
            &next.p_prior,
            &smoothed[k + 1],
        ) {
            smoothed[k] = x;
        }
    }
    smoothed.iter().map(|x| x.world_from_body).collect()
}

/// The 6D/9D forward pass; `each(prior, filter)` sees every sample's prior (state and
/// covariance after the prediction; `None` at the first sample) and its posterior.
fn run_filter(
    trial: &Trial,
    o: &OrientationOptions,
    fixed_gyro_scale: Option<Vector3<f64>>,
    mut each: impl FnMut(
        Option<(quadstate_ekf::NominalState, quadstate_ekf::Mat15)>,
        &quadstate_ekf::Eskf,
    ),
) -> Option<Vector3<f64>> {
    use quadstate_ekf::{align_from_accel, ErrorSigma, Eskf, NominalState, GRAVITY_MPS2};
    let dt = trial.period_s();
    let max_init = ((o.init_max_s / dt.max(1e-6)) as usize).clamp(1, trial.len());
    let mut n = 0usize;
    let (mut a_sum, mut g_sum) = (Vector3::zeros(), Vector3::zeros());
    while n < max_init && trial.gyro_radps[n].norm() < o.rest_gyro_radps {
        a_sum += trial.accel_mps2[n];
        g_sum += trial.gyro_radps[n];
        n += 1;
    }
    let (a0, bias) = if n == 0 {
        (trial.accel_mps2[0], Vector3::zeros())
    } else {
        (a_sum / n as f64, g_sum / n as f64)
    };
    // 9D: start with the heading that points the field's horizontal part north (the field
    // averaged over the initial rest).
    let tilt = align_from_accel(&a0, 0.0);
    let mag0 = trial.mag_ut[..n.max(1)].iter().sum::<Vector3<f64>>() / n.max(1) as f64;
    let yaw0 = if o.magnetometer_heading_sigma_rad.is_some() {
        let h = tilt * mag0;
        h.x.atan2(h.y)
    } else {
        0.0
    };
    let mut disturbance = o.mag_disturbance.map(|p| {
        use quadstate_ekf::aiding::magnetic_disturbance::{FieldShape, MagDisturbance};
        let mut d = MagDisturbance::new(p);
        if let (true, Some(shape)) = (n > 0, FieldShape::of(&(tilt * mag0))) {
            d.seed(shape);
        }
        d
    });
    // The magnetometer's lag in samples, and the gyro's own attitude (integrated from the
    // bias-corrected rate, never corrected by an update) over the last that many samples:
    // the turn since a reading was taken is the gyro's, not the filter's corrections.
    let mag_lag = (o.magnetometer_delay_s / dt.max(1e-6)).round().max(0.0) as usize;
    let mut recent: std::collections::VecDeque<UnitQuaternion<f64>> =
        std::collections::VecDeque::with_capacity(mag_lag + 1);
    let mut gyro_attitude = UnitQuaternion::identity();
    let x = NominalState {
        world_from_body: UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw0) * tilt,
        pos_world_m: Vector3::zeros(),
        vel_world_mps: Vector3::zeros(),
        gyro_bias_radps: bias,
        accel_bias_mps2: Vector3::zeros(),
    };
    let sigma = ErrorSigma {
        att_rad: 0.02,
        pos_m: 1.0,
        vel_mps: 0.1,
        gyro_bias_radps: if n > 0 { 0.002 } else { 0.02 },
        accel_bias_mps2: o.accel_bias_sigma_mps2,
    };
    let mut f = Eskf::new(o.filter, x, &sigma.into());
    // A given scale is applied as it is; otherwise one is estimated when configured.
    let mut scale = match fixed_gyro_scale {
        Some(_) => None,
        None => o.gyro_scale_sigma.map(GyroScale::new),
    };
    let rest_samples = (o.rest_s / dt.max(1e-6)) as usize;
    let mut linear_lp_mps2 = 0.0f64;
    let mut rest_run = 0usize;
    for k in 0..trial.len() {
        let mut prior = None;
        if k > 0 {
            let dt_k = trial.t_s[k] - trial.t_s[k - 1];
            let gyro_m = trial.gyro_radps[k];
            let gyro = scale
                .as_ref()
                .map(|s| s.scale)
                .or(fixed_gyro_scale)
                .map_or(gyro_m, |s| unscaled(&gyro_m, &s));
            if let Some(s) = scale.as_mut() {
                let w = gyro - f.x.gyro_bias_radps;
                let a = trial.accel_mps2[k] - f.x.accel_bias_mps2;
                let r = f.x.world_from_body.to_rotation_matrix().into_inner();
                s.predict(
                    &quadstate_ekf::smoothing::transition(&w, &a, &r, dt_k),
                    &gyro_m,
                    dt_k,
                );
            }
            if mag_lag > 0 {
                gyro_attitude = UnitQuaternion::new_normalize(
                    *(gyro_attitude
                        * UnitQuaternion::from_scaled_axis((gyro - f.x.gyro_bias_radps) * dt_k))
                    .quaternion(),
                );
            }
            f.predict(&gyro, &trial.accel_mps2[k], dt_k);
            let linear_mps2 = (f.x.world_from_body * (trial.accel_mps2[k] - f.x.accel_bias_mps2)
                - Vector3::z() * GRAVITY_MPS2)
                .norm();
            linear_lp_mps2 += (linear_mps2 - linear_lp_mps2) * dt_k / (0.5 + dt_k);
            if o.linear_accel_velocity_noise_rts > 0.0 {
                let q = (o.linear_accel_velocity_noise_rts * linear_mps2).powi(2) * dt_k;
                for i in 0..3 {
                    f.p[(quadstate_ekf::idx::VEL + i, quadstate_ekf::idx::VEL + i)] += q;
                }
            }
            prior = Some((f.x, f.p));
            let every = o.zero_velocity_every.max(1);
            if k % every == 0 {
                let sigma = o.zero_velocity_sigma_mps / (every as f64).sqrt();
                let p_before = f.p;
                let r = -f.x.vel_world_mps;
                if f.update_velocity(&Vector3::zeros(), sigma).is_ok() {
                    if let Some(s) = scale.as_mut() {
                        let mut h = nalgebra::SMatrix::<f64, 3, 15>::zeros();
                        for i in 0..3 {
                            h[(i, quadstate_ekf::idx::VEL + i)] = 1.0;
                        }
                        let rn = nalgebra::Matrix3::identity() * (sigma * sigma);
                        if linear_lp_mps2 < o.gyro_scale_max_linear_accel_mps2 {
                            s.update(&mut f, &p_before, &r, &h, &rn);
                        } else {
                            let _ = s.pass(&p_before, &h, &rn);
                        }
                    }
                }
            }
            // Position is not observable here; keep it from growing without bound.
            f.x.pos_world_m = Vector3::zeros();
            let at_rest = trial.gyro_radps[k].norm() < o.rest_gyro_radps
                && (trial.accel_mps2[k].norm() - GRAVITY_MPS2).abs() < o.rest_accel_dev_mps2;
            rest_run = if at_rest { rest_run + 1 } else { 0 };
            if rest_run >= rest_samples {
                let (predicted, h) = f.gravity_model();
                let r = trial.accel_mps2[k] - predicted;
                let p_before = f.p;
                let sigma = o.rest_gravity_sigma_mps2;
                if f.update_gravity_with_sigma(&trial.accel_mps2[k], sigma)
                    .is_ok()
                {
                    if let Some(s) = scale.as_mut() {
                        let rn = nalgebra::Matrix3::identity() * (sigma * sigma);
                        s.update(&mut f, &p_before, &r, &h, &rn);
                    }
                }
            }
            if recent.len() > mag_lag {
                recent.pop_front();
            }
            recent.push_back(gyro_attitude);
            let repeated = o.magnetometer_skip_repeated && trial.mag_ut[k] == trial.mag_ut[k - 1];
            if let (Some(sigma), false) = (o.magnetometer_heading_sigma_rad, repeated) {
                use quadstate_ekf::aiding::magnetic_disturbance::MagVerdict;
                // The reading is the field at the body's attitude `mag_lag` samples ago.
                let mag = match recent.front() {
                    Some(then) if mag_lag > 0 => (gyro_attitude.inverse() * then) * trial.mag_ut[k],
                    _ => trial.mag_ut[k],
                };
                let verdict = match disturbance.as_mut() {
                    Some(d) => d.step(
                        &(f.x.world_from_body * mag),
                        (gyro - f.x.gyro_bias_radps).norm(),
                        dt_k,
                    ),
                    None => MagVerdict::Use { sigma_factor: 1.0 },
                };
                let sigma = match verdict {
                    MagVerdict::Use { sigma_factor } => Some(sigma * sigma_factor),
                    MagVerdict::Reject => None,
                };
                let measured = f.magnetic_heading_measurement(&mag);
                let p_before = f.p;
                let fused = sigma.filter(|s| f.update_heading_from_magnetometer(&mag, *s).is_ok());
                if let Some(sigma) = fused {
                    // A disturbed indoor field would teach the scale a wrong z: its
                    // innovation corrects the heading only.
                    if let (Some(s), Some((_, h))) = (scale.as_mut(), measured) {
                        let rn = nalgebra::SMatrix::<f64, 1, 1>::new(sigma * sigma);
                        let _ = s.pass(&p_before, &h, &rn);
                    }
                }
            }
        }
        each(prior, &f);
    }
    scale.map(|s| s.scale)
}

#[cfg(test)]
mod trial_tests {
    use super::*;

    /// Documented bound for the offline estimate of BROAD trial 02, kept for its 60 s excerpt
    /// in the repository (measured 0.33° over its 5 694 scored samples, 2026-12-16; the whole
    /// trial 0.36°, VQF 0.43° there).
    const TRIAL_02_INCLINATION_BOUND_DEG: f64 = 0.5;

    #[test]
    fn the_zero_velocity_update_on_every_fourth_sample_scores_as_on_every_sample() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../tests/data/broad/04_undisturbed_slow_rotation_with_breaks_A_60s.csv.gz");
        let trial = read(&path).unwrap();
        let every = OrientationOptions {
            zero_velocity_every: 1,
            ..OrientationOptions::default()
        };
        let fourth = OrientationOptions {
            zero_velocity_every: 4,
            ..OrientationOptions::default()
        };
        let (a, b) = (
            score(&trial, &estimate(&trial, &every)),
            score(&trial, &estimate(&trial, &fourth)),
        );
        assert!(
            (a.inclination_rmse_deg - b.inclination_rmse_deg).abs() < 0.002,
            "{a:?} vs {b:?}"
        );
        // Not the same run twice: the estimates differ sample by sample.
        assert!(a.inclination_rmse_deg != b.inclination_rmse_deg);
    }

    #[test]
    fn the_rts_smoothed_orientation_of_broad_trial_02_beats_the_one_pass() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../tests/data/broad/02_undisturbed_slow_rotation_B_60s.csv.gz");
        let trial = read(&path).unwrap();
        let o = OrientationOptions::default();
        let one = score(&trial, &estimate(&trial, &o));
        let rts = score(&trial, &smooth(&trial, &o));
        assert_eq!(one.samples, rts.samples);
        assert!(
            rts.inclination_rmse_deg < one.inclination_rmse_deg,
            "{rts:?} vs {one:?}"
        );
    }

    #[test]
    fn the_offline_estimate_of_broad_trial_02_stays_under_its_bound() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../tests/data/broad/02_undisturbed_slow_rotation_B_60s.csv.gz");
        let trial = read(&path).unwrap();
        let est = estimate(&trial, &OrientationOptions::default());
        let s = score(&trial, &est);
        // The excerpt's scored samples (movement = 1), all of them.
        assert_eq!(s.samples, 5_694);
        assert!(
            s.inclination_rmse_deg < TRIAL_02_INCLINATION_BOUND_DEG,
            "{s:?}"
        );
    }
}

#[cfg(test)]
mod gyro_scale_tests {
    use super::*;

    /// Uniform noise in ±σ from a seeded linear congruential generator (reproducible).
    fn uniform_noise(mut seed: u64) -> impl FnMut(f64) -> f64 {
        move |sigma: f64| {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((seed >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * 2.0 * sigma
        }
    }

    /// A synthetic trial: rests and 1.5 rad/s turns about the body axes and their diagonals
    /// (no translation, the IMU at the centre of rotation), the gyro scaled by `1 + scale`
    /// per axis, both sensors with a little deterministic noise; the reference is the truth.
    fn turning_trial(scale: Vector3<f64>) -> Trial {
        let rate_hz = 200.0;
        let dt = 1.0 / rate_hz;
        let mut noise = uniform_noise(3);
        let axes = [
            Vector3::x(),
            Vector3::y(),
            Vector3::new(1.0, 1.0, 0.0).normalize(),
            Vector3::new(0.0, 1.0, -1.0).normalize(),
            Vector3::new(1.0, 0.0, 1.0).normalize(),
            -Vector3::y(),
        ];
        // (rate, seconds): 1.5 s of rest first (the alignment), then turn, rest, turn…
        let mut segments = vec![(Vector3::zeros(), 1.5)];
        for _ in 0..4 {
            for a in &axes {
                segments.push((a * 1.5, 2.0));
                segments.push((Vector3::zeros(), 1.0));
            }
        }
        let g_world = Vector3::new(0.0, 0.0, quadstate_ekf::GRAVITY_MPS2);
        let mut q = UnitQuaternion::identity();
        let mut t = Trial {
            name: "turning".into(),
            t_s: Vec::new(),
            gyro_radps: Vec::new(),
            accel_mps2: Vec::new(),
            mag_ut: Vec::new(),
            reference: Vec::new(),
            movement: Vec::new(),
            ref_pos_m: Vec::new(),
        };
        let mut time = 0.0;
        for (w, seconds) in segments {
            for _ in 0..(seconds * rate_hz) as usize {
                // The sample is the rate over the interval that ends at its time.
                q *= UnitQuaternion::from_scaled_axis(w * dt);
                time += dt;
                let gyro = w + w.component_mul(&scale);
                t.t_s.push(time);
                t.gyro_radps
                    .push(gyro + Vector3::new(noise(0.003), noise(0.003), noise(0.003)));
                let f = q.inverse() * g_world;
                t.accel_mps2
                    .push(f + Vector3::new(noise(0.02), noise(0.02), noise(0.02)));
                t.mag_ut.push(Vector3::zeros());
                t.reference.push(Some(q));
                t.movement.push(true);
                t.ref_pos_m.push(None);
            }
        }
        t
    }

    /// The trial's scores with the default options (the stage on) and with the stage off,
    /// and the scale the stage ends with.
    fn with_and_without_the_stage(trial: &Trial) -> (Scores, Scores, Vector3<f64>) {
        let on = OrientationOptions::default();
        assert!(on.gyro_scale_sigma.is_some());
        let off = OrientationOptions {
            gyro_scale_sigma: None,
            ..on
        };
        let with = score(trial, &estimate(trial, &on));
        let without = score(trial, &estimate(trial, &off));
        let learned = run_filter(trial, &on, None, |_, _| {}).unwrap();
        eprintln!("with {with:?}\nwithout {without:?}\nlearned {learned:?}");
        (with, without, learned)
    }

    #[test]
    fn the_scale_stage_learns_a_gyro_scale_error_and_removes_most_of_its_tilt_error() {
        let truth = Vector3::new(0.004, 0.008, -0.005);
        let (with, without, learned) = with_and_without_the_stage(&turning_trial(truth));
        assert!(
            with.inclination_rmse_deg < 0.5 * without.inclination_rmse_deg,
            "{with:?} vs {without:?}"
        );
        for i in 0..3 {
            assert!(
                (learned[i] - truth[i]).abs() < 0.25 * truth[i].abs(),
                "axis {i}: learned {learned:?}, true {truth:?}"
            );
        }
    }

    #[test]
    fn without_a_scale_error_the_scale_stage_learns_almost_none_and_the_tilt_stays_small() {
        let (with, without, learned) = with_and_without_the_stage(&turning_trial(Vector3::zeros()));
        assert!(learned.amax() < 0.001, "{learned:?}");
        // Three more unknowns are not free: on this ideal gyro the tilt error was 0.030° without
        // the stage and 0.055° with it (the estimate wanders by ~3e-4 before it settles), far
        // below what a real gyro's scale error costs (the test above: 0.54° → 0.18°).
        assert!(with.inclination_rmse_deg < 0.1, "{with:?} vs {without:?}");
    }

    /// A spinning sensor with a magnetometer: 1.5 s at rest, then 30 s turning about the
    /// vertical at 3 rad/s, sampled at 285.7 Hz (BROAD's rate). The magnetometer reads the
    /// field `lag` samples late; from `magnet_s.0` to `magnet_s.1` a magnet adds a field of
    /// its own (30 µT, fixed in the world) to it.
    fn spinning_trial(lag: usize, magnet_s: (f64, f64)) -> Trial {
        let rate_hz = 2000.0 / 7.0;
        let dt = 1.0 / rate_hz;
        let mut noise = uniform_noise(7);
        let g_world = Vector3::new(0.0, 0.0, quadstate_ekf::GRAVITY_MPS2);
        let earth_ut = Vector3::new(0.0, 20.0, -40.0);
        let magnet_ut = Vector3::new(30.0, 0.0, 10.0);
        let mut t = Trial {
            name: "spinning".into(),
            ..Trial::default()
        };
        let mut attitudes: Vec<UnitQuaternion<f64>> = Vec::new();
        let mut q = UnitQuaternion::identity();
        let n = ((1.5 + 30.0) * rate_hz) as usize;
        for k in 0..n {
            let time = (k + 1) as f64 * dt;
            let w = if time < 1.5 {
                Vector3::zeros()
            } else {
                Vector3::new(0.0, 0.0, 3.0)
            };
            q *= UnitQuaternion::from_scaled_axis(w * dt);
            attitudes.push(q);
            t.t_s.push(time);
            t.gyro_radps
                .push(w + Vector3::new(noise(0.003), noise(0.003), noise(0.003)));
            t.accel_mps2
                .push(q.inverse() * g_world + Vector3::new(noise(0.02), noise(0.02), noise(0.02)));
            let seen = attitudes[k.saturating_sub(lag)];
            let magnet = if (magnet_s.0..magnet_s.1).contains(&time) {
                magnet_ut
            } else {
                Vector3::zeros()
            };
            t.mag_ut.push(
                seen.inverse() * (earth_ut + magnet)
                    + Vector3::new(noise(0.3), noise(0.3), noise(0.3)),
            );
            t.reference.push(Some(q));
            t.movement.push(time >= 1.5);
            t.ref_pos_m.push(None);
        }
        t
    }

    #[test]
    fn a_late_magnetometer_turned_by_the_attitude_change_since_gives_the_heading_without_lag() {
        // 4 samples late at 3 rad/s: the field is 2.4° behind.
        let trial = spinning_trial(4, (0.0, 0.0));
        let heading = |delay_s: f64| {
            let o = OrientationOptions {
                magnetometer_delay_s: delay_s,
                mag_disturbance: None,
                ..OrientationOptions::nine_d()
            };
            score(&trial, &estimate(&trial, &o)).heading_rmse_deg
        };
        let (late, compensated) = (heading(0.0), heading(4.0 * 0.0035));
        eprintln!(
            "heading RMSE, 4 samples late: {late:.3}° uncompensated, {compensated:.3}° compensated"
        );
        assert!(late > 1.5, "uncompensated {late}°");
        assert!(
            compensated < 0.3 && compensated < late / 5.0,
            "compensated {compensated}° against {late}°"
        );
    }

    #[test]
    fn a_magnet_near_the_path_is_rejected_and_the_heading_holds_on_the_gyro() {
        // 10 s of the 30 s beside a magnet as strong as half the earth's field.
        let trial = spinning_trial(0, (10.0, 20.0));
        let run = |rejection: bool| {
            let o = OrientationOptions {
                magnetometer_delay_s: 0.0,
                mag_disturbance: rejection.then(Default::default),
                ..OrientationOptions::nine_d()
            };
            score(&trial, &estimate(&trial, &o)).heading_rmse_deg
        };
        let (trusted, rejected) = (run(false), run(true));
        eprintln!("heading RMSE beside a magnet: {trusted:.3}° trusted, {rejected:.3}° rejected");
        assert!(trusted > 5.0, "heading with the magnet trusted {trusted}°");
        assert!(
            rejected < 1.0 && rejected < trusted / 5.0,
            "heading with the disturbance rejected {rejected}° against {trusted}°"
        );
    }
}
