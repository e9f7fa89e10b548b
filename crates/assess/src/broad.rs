//! BROAD trials (Laidig et al., 2021), in the CSV layout of `shared/data/broad/README.md`.

use std::path::{Path, PathBuf};

use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use quadstate_ekf::gyro_scale::unscaled;
use quadstate_ekf::orientation::{
    OrientationError, OrientationFilter, OrientationOptions, OrientationStart,
};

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

/// Orientation estimate of a trial with the project's EKF (6D: gyro and accelerometer).
/// The accelerometer enters twice: through a loose zero-velocity pseudo-measurement (tilt
/// errors integrate into velocity, short translational accelerations average out) and as
/// gravity direction at detected rest. The first samples at rest (up to `init_max_s`) give
/// the initial tilt and gyro bias; heading starts at zero (inclination does not depend on it).
pub fn estimate(
    trial: &Trial,
    o: &OrientationOptions,
) -> Result<Vec<UnitQuaternion<f64>>, EstimateError> {
    let mut out = Vec::with_capacity(trial.len());
    run_filter(trial, o, None, false, |f| out.push(f.attitude()))?;
    Ok(out)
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
pub fn smooth(
    trial: &Trial,
    o: &OrientationOptions,
) -> Result<Vec<UnitQuaternion<f64>>, EstimateError> {
    use quadstate_ekf::smoothing::{backward_step, transition};
    // With the scale estimated, a first pass gives its value at the end of the recording, and
    // the smoothed pass runs on the rates corrected by it: the smoother then works on the
    // 15-state filter it is exact for.
    let scale = if o.filter.gyro_scale_sigma > 0.0 {
        run_filter(trial, o, None, false, |_| {})?
    } else {
        None
    };
    let mut steps: Vec<Step> = Vec::with_capacity(trial.len());
    let scale = scale.unwrap_or_else(Vector3::zeros);
    run_filter(trial, o, Some(scale), true, |f| {
        let (x_prior, p_prior) = *f.prior();
        steps.push(Step {
            x_prior,
            p_prior,
            x_post: f.eskf.x,
            p_post: f.eskf.p,
        });
    })?;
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
    // Published as the one pass is: carried past the IMU's delay with each sample's rate.
    Ok(smoothed
        .iter()
        .enumerate()
        .map(|(k, x)| {
            let rate = unscaled(&trial.gyro_radps[k], &scale) - x.gyro_bias_radps;
            quadstate_ekf::latency::ahead(x, &rate, o.imu_delay_s).world_from_body
        })
        .collect())
}

/// Why a trial cannot be estimated.
pub type EstimateError = OrientationError;

/// The start of a trial's filter: the first samples at rest (up to `init_max_s`) give the
/// tilt and the gyro bias (their mean); 9D starts with the heading that points the field's
/// horizontal part north, and the disturbance detector's reference is that field.
fn align(trial: &Trial, o: &OrientationOptions) -> OrientationStart {
    use quadstate_ekf::align_from_accel;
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
    let tilt = align_from_accel(&a0, 0.0);
    let mag0 = trial.mag_ut[..n.max(1)].iter().sum::<Vector3<f64>>() / n.max(1) as f64;
    let yaw0 = if o.magnetometer_heading_sigma_rad.is_some() {
        let h = tilt * mag0;
        h.x.atan2(h.y)
    } else {
        0.0
    };
    let sigma = quadstate_ekf::ErrorSigma {
        att_rad: 0.02,
        pos_m: 1.0,
        vel_mps: 0.1,
        gyro_bias_radps: if n > 0 { 0.002 } else { 0.02 },
        accel_bias_mps2: o.accel_bias_sigma_mps2,
    };
    OrientationStart {
        x: quadstate_ekf::NominalState {
            world_from_body: UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw0) * tilt,
            pos_world_m: Vector3::zeros(),
            vel_world_mps: Vector3::zeros(),
            gyro_bias_radps: bias,
            accel_bias_mps2: Vector3::zeros(),
        },
        sigma: sigma.into(),
        field_world_ut: (n > 0).then(|| tilt * mag0),
        mag_ut: trial.mag_ut.first().copied(),
    }
}

/// The 6D/9D forward pass of the estimator's orientation filter
/// ([`quadstate_ekf::orientation`]) over a trial; `each(filter)` sees the filter after every
/// sample (with its prior, the state and covariance after the prediction, when `keep_priors`).
/// Returns the gyro scale the stage ends with, when it ran.
fn run_filter(
    trial: &Trial,
    o: &OrientationOptions,
    fixed_gyro_scale: Option<Vector3<f64>>,
    keep_priors: bool,
    mut each: impl FnMut(&OrientationFilter),
) -> Result<Option<Vector3<f64>>, EstimateError> {
    if trial.is_empty() {
        return Ok(None);
    }
    let start = align(trial, o);
    // A trial of one sample has no period, and no step follows its start.
    let period_s = if trial.len() < 2 {
        1.0
    } else {
        trial.period_s()
    };
    let mut filter = OrientationFilter::new(o, &start, period_s, fixed_gyro_scale)?;
    if keep_priors {
        filter.keep_priors();
    }
    each(&filter);
    for k in 1..trial.len() {
        filter.step(
            &trial.gyro_radps[k],
            &trial.accel_mps2[k],
            Some(&trial.mag_ut[k]),
            trial.t_s[k] - trial.t_s[k - 1],
        );
        each(&filter);
    }
    Ok(filter.gyro_scale())
}

#[cfg(test)]
mod trial_tests {
    use super::*;

    /// Documented bound for the offline estimate of BROAD trial 02, kept for its 60 s excerpt
    /// in the repository (measured 0.33° over its 5 694 scored samples, 2026-12-16; the whole
    /// trial 0.36°, VQF 0.43° there).
    const TRIAL_02_INCLINATION_BOUND_DEG: f64 = 0.5;

    /// The largest ratio of the 9D heading RMSE on trial 04's excerpt with the gyro bias read
    /// at rest to the one without it (measured 1.004° against 1.302°, 0.77×, 2026-12-25, with
    /// the IMU's delay and the mean of eight rest samples; 0.977° against 1.280° before).
    const HEADING_WITH_TO_WITHOUT_MAX: f64 = 0.85;

    #[test]
    fn the_zero_velocity_update_on_every_eighth_sample_scores_as_on_every_sample() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../tests/data/broad/04_undisturbed_slow_rotation_with_breaks_A_60s.csv.gz");
        let trial = read(&path).unwrap();
        let every = OrientationOptions {
            zero_velocity_every: 1,
            ..OrientationOptions::default()
        };
        let eighth = OrientationOptions {
            zero_velocity_every: 8,
            ..OrientationOptions::default()
        };
        let (a, b) = (
            score(&trial, &estimate(&trial, &every).unwrap()),
            score(&trial, &estimate(&trial, &eighth).unwrap()),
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
        let one = score(&trial, &estimate(&trial, &o).unwrap());
        let rts = score(&trial, &smooth(&trial, &o).unwrap());
        assert_eq!(one.samples, rts.samples);
        assert!(
            rts.inclination_rmse_deg < one.inclination_rmse_deg,
            "{rts:?} vs {one:?}"
        );
    }

    #[test]
    fn the_gyro_bias_read_at_rest_lowers_the_9d_heading_error_on_trial_04s_excerpt() {
        // Slow rotations with rests between them, a minute of them.
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../tests/data/broad/04_undisturbed_slow_rotation_with_breaks_A_60s.csv.gz");
        let trial = read(&path).unwrap();
        let on = OrientationOptions::nine_d();
        assert!(
            on.rest_zero_rate_sigma_radps > 0.0,
            "9D reads the bias at rest"
        );
        let off = OrientationOptions {
            rest_zero_rate_sigma_radps: 0.0,
            ..on
        };
        let (with, without) = (
            score(&trial, &estimate(&trial, &on).unwrap()),
            score(&trial, &estimate(&trial, &off).unwrap()),
        );
        eprintln!("9D on the excerpt: {with:?} with the bias read at rest, {without:?} without");
        assert!(
            with.heading_rmse_deg < HEADING_WITH_TO_WITHOUT_MAX * without.heading_rmse_deg,
            "{with:?} vs {without:?}"
        );
        // The tilt is gravity's: the update leaves it (0.480° against 0.475°).
        assert!(
            with.inclination_rmse_deg < 1.05 * without.inclination_rmse_deg,
            "{with:?} vs {without:?}"
        );
    }

    #[test]
    fn the_offline_estimate_of_broad_trial_02_stays_under_its_bound() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../tests/data/broad/02_undisturbed_slow_rotation_B_60s.csv.gz");
        let trial = read(&path).unwrap();
        let est = estimate(&trial, &OrientationOptions::default()).unwrap();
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
        // The synthetic IMU has no delay of its own.
        let on = OrientationOptions {
            imu_delay_s: 0.0,
            ..OrientationOptions::default()
        };
        assert!(on.filter.gyro_scale_sigma > 0.0);
        let off = OrientationOptions {
            filter: quadstate_ekf::FilterParams {
                gyro_scale_sigma: 0.0,
                ..on.filter
            },
            ..on
        };
        let with = score(trial, &estimate(trial, &on).unwrap());
        let without = score(trial, &estimate(trial, &off).unwrap());
        let learned = run_filter(trial, &on, None, false, |_| {})
            .unwrap()
            .unwrap();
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

    #[test]
    fn an_imu_whose_samples_lag_the_reference_is_published_ahead_by_its_delay() {
        // The turning trial's IMU one sample (5 ms) behind its reference: each sample is
        // the one before's.
        let on_time = turning_trial(Vector3::zeros());
        let mut late = on_time.clone();
        for k in (1..late.len()).rev() {
            late.gyro_radps[k] = late.gyro_radps[k - 1];
            late.accel_mps2[k] = late.accel_mps2[k - 1];
        }
        let inclination = |trial: &Trial, delay_s: f64| {
            let o = OrientationOptions {
                imu_delay_s: delay_s,
                ..OrientationOptions::default()
            };
            score(trial, &estimate(trial, &o).unwrap()).inclination_rmse_deg
        };
        let (truth, lagging, compensated) = (
            inclination(&on_time, 0.0),
            inclination(&late, 0.0),
            inclination(&late, 0.005),
        );
        eprintln!(
            "inclination: {truth:.3}° on time, {lagging:.3}° a sample late, \
             {compensated:.3}° late and published ahead by it"
        );
        // 1.5 rad/s × 5 ms is 0.43° behind while turning (measured: 0.056° on time, 0.279°
        // late, 0.060° compensated).
        assert!(lagging > 3.0 * truth, "{lagging}° against {truth}°");
        assert!(
            compensated < truth + 0.02,
            "{compensated}° against {truth}°"
        );
    }

    #[test]
    fn a_magnet_that_travels_with_the_sensor_is_learned_and_the_heading_follows_the_earths_field() {
        // The turning trial with a magnetometer: the earth's field, and a magnet fixed to the
        // sensor (its field constant in the body frame) from the start.
        let earth_ut = Vector3::new(0.0, 15.0, -42.0);
        let magnet_ut = Vector3::new(12.0, -8.0, 10.0);
        let mut trial = turning_trial(Vector3::zeros());
        let mut noise = uniform_noise(21);
        for k in 0..trial.len() {
            let q = trial.reference[k].unwrap();
            trial.mag_ut[k] = q.inverse() * earth_ut
                + magnet_ut
                + Vector3::new(noise(0.3), noise(0.3), noise(0.3));
            // Scored over the trial's second half, once the offset can have been learned.
            trial.movement[k] = trial.t_s[k] > 0.5 * trial.t_s[trial.len() - 1];
        }
        let heading = |hard_iron: bool| {
            let o = OrientationOptions {
                // The synthetic IMU has no delay of its own, and its magnetometer no lag.
                imu_delay_s: 0.0,
                magnetometer_delay_s: 0.0,
                mag_hard_iron: hard_iron.then(Default::default),
                ..OrientationOptions::nine_d()
            };
            score(&trial, &estimate(&trial, &o).unwrap()).heading_rmse_deg
        };
        let (raw, learned) = (heading(false), heading(true));
        eprintln!(
            "heading RMSE with a magnet on the sensor: {raw:.3}° as read, {learned:.3}° learned"
        );
        // Measured: 61.6° as read, 2.4° learned (the heading comes back at the update's
        // loose σ once the offset is known and the field learned with it is the reference).
        assert!(raw > 30.0, "{raw}°");
        assert!(learned < 4.0, "{learned}° against {raw}°");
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
                // The synthetic IMU has no delay of its own.
                imu_delay_s: 0.0,
                ..OrientationOptions::nine_d()
            };
            score(&trial, &estimate(&trial, &o).unwrap()).heading_rmse_deg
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
                // The synthetic IMU has no delay of its own.
                imu_delay_s: 0.0,
                ..OrientationOptions::nine_d()
            };
            score(&trial, &estimate(&trial, &o).unwrap()).heading_rmse_deg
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
