//! The IMU-against-motion-capture analysis (`quadstate assess`), as data in, figures out.
//!
//! Contract: [`analyse`] takes a [`Record`] (IMU samples on the IMU's clock, reference
//! orientations — and positions when there are any — on the reference's clock) and returns
//! an [`Analysis`]: the time offset and clock drift ([`crate::sync`]), the IMU-to-body
//! rotation ([`crate::align`]), roll/pitch/yaw from plain gyro integration and from the
//! estimator (`quadstate-ekf` through [`crate::broad::estimate`]) against the reference, the
//! error and IMU/reference ratio series with their statistics, a diagnosis when the figures
//! point to a scale, sign or axis error, and the Allan deviation of every axis over a static
//! segment ([`crate::allan`]) written as estimator noise settings. Angles are degrees,
//! rates rad/s, times s. Nothing here draws or writes files ([`crate::report`] does).

use nalgebra::{UnitQuaternion, Vector3};

use crate::allan::{allan_deviation, terms, AllanCurve, NoiseTerms, Term};
use crate::broad::{errors_deg, estimate, Trial};
use crate::butter::{filtfilt, ButterError, Butterworth};
use crate::diagnose::{
    fit_axes, noise_variance, rate_scales, scale_findings, AxisMap, Diagnosis, RateScale,
};
use crate::sync::{clock_drift, correlation_curve, resample, time_offset, Uniform};
use crate::timing::{camera_clock, imu_time_quality, CameraClock, TimeQuality};
use quadstate_ekf::orientation::{OrientationError, OrientationOptions};

/// Two records, each on its own clock.
#[derive(Debug, Clone, Default)]
pub struct Record {
    pub name: String,
    pub imu_t_s: Vec<f64>,
    pub gyro_radps: Vec<Vector3<f64>>,
    pub accel_mps2: Vec<Vector3<f64>>,
    pub ref_t_s: Vec<f64>,
    /// world_from_body (the marker body); None where the markers were lost.
    pub ref_q: Vec<Option<UnitQuaternion<f64>>>,
    pub ref_pos_m: Vec<Option<Vector3<f64>>>,
    /// IMU samples dropped at reading for repeating the previous stamp.
    pub imu_duplicates: usize,
    /// The camera's own capture time of each reference frame, on its clock (`ref_t_s` is then
    /// the host's receive time); None when the stream has none.
    pub ref_capture_t_s: Option<Vec<f64>>,
}

impl Record {
    /// A BROAD trial: one clock for both, the reference already world_from_imu.
    pub fn from_trial(t: &Trial) -> Self {
        Self {
            name: t.name.clone(),
            imu_t_s: t.t_s.clone(),
            gyro_radps: t.gyro_radps.clone(),
            accel_mps2: t.accel_mps2.clone(),
            ref_t_s: t.t_s.clone(),
            ref_q: t.reference.clone(),
            ref_pos_m: t.ref_pos_m.clone(),
            imu_duplicates: 0,
            ref_capture_t_s: None,
        }
    }

    /// The IMU's nominal sample period: the median spacing of its stamps (gaps and jitter
    /// do not move it; the mean would).
    pub fn imu_period_s(&self) -> f64 {
        crate::timing::median_period_s(&self.imu_t_s)
    }
}

#[derive(Debug, Clone)]
pub struct Options {
    /// The offset is searched within ±this, s.
    pub max_lag_s: f64,
    /// Butterworth low-pass of the IMU signals before the comparison: (order, cut-off Hz).
    pub lowpass: Option<(usize, f64)>,
    /// A record at rest for the Allan deviation (else the longest static segment is found).
    pub static_imu: Option<(f64, Vec<Vector3<f64>>, Vec<Vector3<f64>>)>,
    pub orientation: OrientationOptions,
}

impl Default for Options {
    fn default() -> Self {
        Self {
            max_lag_s: 2.0,
            lowpass: None,
            static_imu: None,
            // The records are aligned in time before the estimator runs (the offset found):
            // the IMU's delay is already taken out, so it is not carried ahead again.
            orientation: OrientationOptions {
                imu_delay_s: 0.0,
                ..OrientationOptions::default()
            },
        }
    }
}

#[derive(Debug, Clone, thiserror::Error)]
pub enum AnalysisError {
    #[error("too few samples: {imu} IMU, {reference} with a reference (need 200 of each)")]
    TooShort { imu: usize, reference: usize },
    #[error("the records do not overlap in motion (correlation {0:.2}): no offset can be found")]
    NoOverlap(f64),
    #[error("too little rotation to align the frames")]
    NoRotation,
    #[error("low-pass: {0}")]
    Lowpass(#[from] ButterError),
    #[error("the orientation filter: {0}")]
    Orientation(#[from] OrientationError),
}

/// Statistics of one error series, degrees.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Stats {
    pub mean: f64,
    pub rmse: f64,
    pub max_abs: f64,
    pub drift_deg_per_min: f64,
}

impl Stats {
    pub fn of(t_s: &[f64], e: &[f64]) -> Self {
        let pts: Vec<(f64, f64)> = t_s
            .iter()
            .zip(e)
            .filter(|(_, v)| v.is_finite())
            .map(|(t, v)| (*t, *v))
            .collect();
        if pts.is_empty() {
            return Self::default();
        }
        let n = pts.len() as f64;
        let mean = pts.iter().map(|p| p.1).sum::<f64>() / n;
        let rmse = (pts.iter().map(|p| p.1 * p.1).sum::<f64>() / n).sqrt();
        let max_abs = pts.iter().map(|p| p.1.abs()).fold(0.0, f64::max);
        let mt = pts.iter().map(|p| p.0).sum::<f64>() / n;
        let stt: f64 = pts.iter().map(|p| (p.0 - mt).powi(2)).sum();
        let ste: f64 = pts.iter().map(|p| (p.0 - mt) * (p.1 - mean)).sum();
        let drift = if stt > 0.0 { ste / stt * 60.0 } else { 0.0 };
        Self {
            mean,
            rmse,
            max_abs,
            drift_deg_per_min: drift,
        }
    }
}

/// Statistics of an attitude error without singularities.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ErrorStats {
    /// Of the body-frame rotation vector's x, y, z components.
    pub body: [Stats; 3],
    pub total: Stats,
    pub heading: Stats,
    pub inclination: Stats,
}

/// The body-frame rotation vector of `reference⁻¹ ⊗ q`, degrees.
fn body_error_deg(q: &UnitQuaternion<f64>, reference: &UnitQuaternion<f64>) -> [f64; 3] {
    let v = (reference.inverse() * q).scaled_axis();
    [v.x.to_degrees(), v.y.to_degrees(), v.z.to_degrees()]
}

/// The comparison series on the IMU's time base (after the offset).
#[derive(Debug, Clone, Default)]
pub struct Series {
    pub t_s: Vec<f64>,
    /// [roll, pitch, yaw], degrees; NaN where the reference is missing.
    pub reference_rpy_deg: Vec<[f64; 3]>,
    pub gyro_rpy_deg: Vec<[f64; 3]>,
    pub estimator_rpy_deg: Vec<[f64; 3]>,
    /// Per-axis Euler differences (a labelled view only: they have gimbal artefacts).
    pub gyro_error_deg: Vec<[f64; 3]>,
    pub estimator_error_deg: Vec<[f64; 3]>,
    /// The attitude error as a rotation vector in the body frame,
    /// `log(q_reference⁻¹ ⊗ q)`, degrees (x, y, z); NaN where the reference is missing.
    pub gyro_error_body_deg: Vec<[f64; 3]>,
    pub estimator_error_body_deg: Vec<[f64; 3]>,
    /// The same error as the benchmark splits it: total angle, heading, inclination, degrees.
    pub gyro_error_split_deg: Vec<[f64; 3]>,
    pub estimator_error_split_deg: Vec<[f64; 3]>,
    /// Gyro-integration pitch / reference pitch where |reference pitch| > 2° (else NaN).
    pub pitch_ratio: Vec<f64>,
    /// Reference position (x, z) of the body, m (NaN where missing).
    pub ref_pos_xz_m: Vec<(f64, f64)>,
    /// Angular rate in the body frame, rad/s: the IMU's (corrected, rotated, low-passed as
    /// compared) and the reference's at the same instants (NaN where missing).
    pub imu_rate_body_radps: Vec<[f64; 3]>,
    pub ref_rate_body_radps: Vec<[f64; 3]>,
    /// The rate magnitudes' correlation against the lag (reference − IMU time, s), around
    /// the peak found, and that peak's lag (the offset over the whole record).
    pub correlation_vs_lag: Vec<(f64, f64)>,
    pub correlation_peak_s: f64,
}

#[derive(Debug, Clone)]
pub struct AxisNoise {
    pub axis: &'static str,
    pub curve: AllanCurve,
    pub terms: Option<NoiseTerms>,
}

#[derive(Debug, Clone)]
pub struct Analysis {
    /// Reference time − IMU time at the middle of the IMU record (with drift it changes along
    /// the record by `clock_drift_ppm`).
    pub time_offset_s: f64,
    pub offset_correlation: f64,
    pub clock_drift_ppm: Option<f64>,
    /// The IMU's reported axes are first corrected by this (identity: nothing mislabelled) ...
    pub axis_correction: AxisMap,
    /// ... then rotated into the body by this.
    pub body_from_imu: UnitQuaternion<f64>,
    pub misalignment_deg: f64,
    /// Per axis (x, y, z): IMU rate / reference rate after the correction and the rotation,
    /// errors-in-variables, with its interval and the axis's excitation.
    pub rate_scales: [RateScale; 3],
    pub series: Series,
    /// Statistics of the errors: Euler view (roll, pitch, yaw) ...
    pub gyro_stats: [Stats; 3],
    pub estimator_stats: [Stats; 3],
    /// ... and without singularities: the body-frame rotation vector (x, y, z) and the
    /// total / heading / inclination split.
    pub gyro_error: ErrorStats,
    pub estimator_error: ErrorStats,
    pub diagnosis: Vec<Diagnosis>,
    /// What the IMU's stamps show.
    pub imu_time: TimeQuality,
    /// The camera's clock against the host's (None: the stream has no capture times).
    pub camera_clock: Option<CameraClock>,
    /// Where the static segment came from, and its length, s.
    pub static_segment: String,
    pub noise: Vec<AxisNoise>,
    pub noise_toml: String,
    /// The same noise as a Kalibr / OpenVINS `imu.yaml`.
    pub kalibr_yaml: String,
    pub samples: usize,
}

/// Body-frame angular velocity between two orientations, at their midpoint.
fn body_rate(a: &UnitQuaternion<f64>, b: &UnitQuaternion<f64>, dt: f64) -> Vector3<f64> {
    (a.inverse() * b).scaled_axis() / dt
}

fn wrap180(d: f64) -> f64 {
    (d + 180.0).rem_euclid(360.0) - 180.0
}

fn rpy_deg(q: &UnitQuaternion<f64>) -> [f64; 3] {
    let (r, p, y) = q.euler_angles();
    [r.to_degrees(), p.to_degrees(), y.to_degrees()]
}

/// The reference orientation at reference time `t` (slerp between neighbours; None in gaps
/// or outside).
fn ref_at(rec: &Record, t: f64, hint: &mut usize) -> Option<UnitQuaternion<f64>> {
    let ts = &rec.ref_t_s;
    if ts.is_empty() || t < ts[0] || t > ts[ts.len() - 1] {
        return None;
    }
    while *hint + 1 < ts.len() && ts[*hint + 1] < t {
        *hint += 1;
    }
    while *hint > 0 && ts[*hint] > t {
        *hint -= 1;
    }
    let i = *hint;
    let j = (i + 1).min(ts.len() - 1);
    let (a, b) = (rec.ref_q[i]?, rec.ref_q[j]?);
    let f = if ts[j] > ts[i] {
        (t - ts[i]) / (ts[j] - ts[i])
    } else {
        0.0
    };
    Some(a.slerp(&b, f.clamp(0.0, 1.0)))
}

fn lowpassed(v: &[Vector3<f64>], f: &Butterworth) -> Vec<Vector3<f64>> {
    let comps: Vec<Vec<f64>> = (0..3)
        .map(|i| filtfilt(f, &v.iter().map(|x| x[i]).collect::<Vec<_>>()))
        .collect();
    (0..v.len())
        .map(|k| Vector3::new(comps[0][k], comps[1][k], comps[2][k]))
        .collect()
}

/// A static segment shorter than this is not used for the Allan deviation, s: at 200 Hz and
/// τ = 1 s the overlapping estimate then has about 30 degrees of freedom (±25 % at 95 %, as
/// the report's interval says); the long-τ terms need far longer and say so.
pub const MIN_STATIC_S: f64 = 20.0;

/// The longest stretch of at least [`MIN_STATIC_S`] where the IMU is still, with hysteresis
/// (still once |ω| < 0.05 rad/s and ||a| − g| < 0.5 m/s² for 1 s; moving again only past
/// 0.08 rad/s or 0.8 m/s², the second before that left out as the ramp into motion) and
/// never across a gap in the stamps.
fn static_segment(rec: &Record) -> Option<(usize, usize)> {
    let g = 9.81;
    let dt = rec.imu_period_s();
    let settle = (1.0 / dt.max(1e-6)).ceil() as usize;
    let mut best: Option<(usize, usize)> = None;
    let (mut calm_since, mut start): (Option<usize>, Option<usize>) = (None, None);
    let n = rec.gyro_radps.len();
    for k in 0..=n {
        let (calm, moving) = if k < n {
            let (w, a) = (
                rec.gyro_radps[k].norm(),
                (rec.accel_mps2[k].norm() - g).abs(),
            );
            let gap = k > 0 && rec.imu_t_s[k] - rec.imu_t_s[k - 1] > 1.5 * dt;
            (w < 0.05 && a < 0.5 && !gap, w > 0.08 || a > 0.8 || gap)
        } else {
            (false, true)
        };
        match start {
            None => {
                if calm {
                    let s0 = *calm_since.get_or_insert(k);
                    if k + 1 - s0 >= settle {
                        start = Some(s0);
                    }
                } else {
                    calm_since = None;
                }
            }
            Some(s0) => {
                if moving {
                    // The last second before "moving" may already be the ramp into motion.
                    let end = k.saturating_sub(settle).max(s0 + 1);
                    let len_s = rec.imu_t_s[end - 1] - rec.imu_t_s[s0];
                    if best.is_none_or(|(a, b)| len_s > rec.imu_t_s[b - 1] - rec.imu_t_s[a]) {
                        best = Some((s0, end));
                    }
                    start = None;
                    calm_since = if calm { Some(k) } else { None };
                }
            }
        }
    }
    best.filter(|(a, b)| rec.imu_t_s[b - 1] - rec.imu_t_s[*a] >= MIN_STATIC_S)
}

/// The Allan deviation of every axis over the static segment, and the settings read off it.
fn noise_of(rec: &Record, o: &Options) -> (String, Vec<AxisNoise>, String, String) {
    let dt = rec.imu_period_s();
    let (static_segment, sdt, sg, sa) = match &o.static_imu {
        Some((sdt, g, a)) => (
            format!("static file, {:.1} s", g.len() as f64 * sdt),
            *sdt,
            g.clone(),
            a.clone(),
        ),
        None => match static_segment(rec) {
            Some((a0, b0)) => (
                format!(
                    "longest still segment of the record, {:.1} s from t = {:.1} s",
                    (b0 - a0) as f64 * dt,
                    rec.imu_t_s[a0]
                ),
                dt,
                rec.gyro_radps[a0..b0].to_vec(),
                rec.accel_mps2[a0..b0].to_vec(),
            ),
            None => (
                format!("none (no still segment of {MIN_STATIC_S} s; give --static)"),
                dt,
                vec![],
                vec![],
            ),
        },
    };
    let n = static_noise(static_segment, sdt, &sg, &sa);
    (n.segment, n.axes, n.noise_toml, n.kalibr_yaml)
}

/// The noise of a record at rest: each axis's Allan deviation and terms, and the settings read
/// off them (the worst axis of each sensor).
#[derive(Debug, Clone)]
pub struct StaticNoise {
    /// Where the record came from, and its length.
    pub segment: String,
    /// gyro x, y, z, then accel x, y, z.
    pub axes: Vec<AxisNoise>,
    /// The estimator's `[estimator.filter]` noise keys, each with its 95 % interval (or
    /// commented out with the record length it would need).
    pub noise_toml: String,
    /// The same as a Kalibr / OpenVINS `imu.yaml`.
    pub kalibr_yaml: String,
}

/// The Allan deviation of every axis of `gyro` and `accel` (evenly spaced by `dt_s`, at rest).
pub fn static_noise(
    segment: String,
    dt_s: f64,
    gyro: &[Vector3<f64>],
    accel: &[Vector3<f64>],
) -> StaticNoise {
    let (static_segment, sdt, sg, sa) = (segment, dt_s, gyro, accel);
    let mut noise = Vec::new();
    for (name, data, i) in [
        ("gyro_x", sg, 0),
        ("gyro_y", sg, 1),
        ("gyro_z", sg, 2),
        ("accel_x", sa, 0),
        ("accel_y", sa, 1),
        ("accel_z", sa, 2),
    ] {
        let v: Vec<f64> = data.iter().map(|x| x[i]).collect();
        let curve = allan_deviation(&v, sdt);
        let terms = terms(&curve);
        noise.push(AxisNoise {
            axis: name,
            curve,
            terms,
        });
    }
    // The worst axis of each sensor, of the terms the segment shows.
    let worst = |range: core::ops::Range<usize>, f: &dyn Fn(&NoiseTerms) -> Term| {
        let ts: Vec<Term> = noise[range]
            .iter()
            .filter_map(|a| a.terms.as_ref().map(f))
            .collect();
        let best = ts
            .iter()
            .filter(|t| t.observable())
            .max_by(|a, b| a.value.unwrap_or(0.0).total_cmp(&b.value.unwrap_or(0.0)))
            .copied();
        best.or_else(|| ts.first().copied())
    };
    let mut noise_toml = String::from("[estimator.filter]\n# From the Allan deviation of the static segment (the worst axis of each sensor).\n");
    let line = |k: &str, t: Option<Term>, what: &str| match t {
        Some(Term {
            value: Some(v),
            ci95: Some((lo, hi)),
            ..
        }) => format!("{k} = {v:.3e}   # {what} (95 %: {lo:.2e} to {hi:.2e})\n"),
        Some(Term {
            needs_record_s: Some(needs),
            ..
        }) => {
            format!("# {k}: {what} not observable in this record (needs ≥ {needs:.0} s at rest)\n")
        }
        _ => format!("# {k}: {what} not measurable (no static segment, or one too short)\n"),
    };
    noise_toml += &line(
        "gyro_noise_radps_rthz",
        worst(0..3, &|f| f.white),
        "angle random walk",
    );
    noise_toml += &line(
        "accel_noise_mps2_rthz",
        worst(3..6, &|f| f.white),
        "velocity random walk",
    );
    noise_toml += &line(
        "gyro_bias_walk_radps2_rthz",
        worst(0..3, &|f| f.rate_random_walk),
        "rate random walk",
    );
    noise_toml += &line(
        "accel_bias_walk_mps3_rthz",
        worst(3..6, &|f| f.rate_random_walk),
        "acceleration random walk",
    );
    let kalibr = kalibr_yaml(
        1.0 / sdt.max(1e-9),
        [
            worst(0..3, &|f| f.white),
            worst(0..3, &|f| f.rate_random_walk),
            worst(3..6, &|f| f.white),
            worst(3..6, &|f| f.rate_random_walk),
        ],
    );

    StaticNoise {
        segment: static_segment,
        axes: noise,
        noise_toml,
        kalibr_yaml: kalibr,
    }
}

/// The noise as a Kalibr / OpenVINS `imu.yaml` (continuous-time densities: rad/s/√Hz,
/// rad/s²/√Hz, m/s²/√Hz, m/s³/√Hz). A term the record cannot show is left commented out.
fn kalibr_yaml(rate_hz: f64, t: [Option<Term>; 4]) -> String {
    let line = |k: &str, t: Option<Term>, what: &str| match t.and_then(|t| t.value) {
        Some(v) => format!("{k}: {v:.6e}   # {what}\n"),
        None => format!(
            "# {k}: not observable in this record{}   # {what}\n",
            t.and_then(|t| t.needs_record_s)
                .map_or(String::new(), |s| format!(" (needs ≥ {s:.0} s at rest)"))
        ),
    };
    let mut y = String::from("# IMU noise from the Allan deviation of a static segment (quadstate assess).\n#Accelerometers\n");
    y += &line(
        "accelerometer_noise_density",
        t[2],
        "noise density, m/s²/√Hz",
    );
    y += &line(
        "accelerometer_random_walk",
        t[3],
        "bias random walk, m/s³/√Hz",
    );
    y += "#Gyroscopes\n";
    y += &line("gyroscope_noise_density", t[0], "noise density, rad/s/√Hz");
    y += &line(
        "gyroscope_random_walk",
        t[1],
        "bias random walk, rad/s²/√Hz",
    );
    y += "rostopic: /imu0\n";
    y += &format!("update_rate: {rate_hz:.1}   # Hz\n");
    y
}

pub fn analyse(
    rec: &Record,
    o: &Options,
    progress: &mut dyn FnMut(&str),
) -> Result<Analysis, AnalysisError> {
    let n = rec.imu_t_s.len();
    let valid_ref = rec.ref_q.iter().filter(|q| q.is_some()).count();
    if n < 200 || valid_ref < 200 {
        return Err(AnalysisError::TooShort {
            imu: n,
            reference: valid_ref,
        });
    }
    let imu_time = imu_time_quality(&rec.imu_t_s, rec.imu_duplicates);
    let rec_in_capture = rec.ref_capture_t_s.is_some();
    // With the camera's own capture times, the frames are stamped by them, mapped to the
    // host's clock (the receive jitter then does not enter the comparison).
    let camera = rec
        .ref_capture_t_s
        .as_ref()
        .and_then(|c| camera_clock(&rec.ref_t_s, c));
    let restamped;
    let rec = match (&camera, &rec.ref_capture_t_s) {
        (Some(clock), Some(capture)) => {
            let mut r = rec.clone();
            r.ref_t_s = capture.iter().map(|c| clock.to_host(*c)).collect();
            restamped = r;
            &restamped
        }
        _ => rec,
    };
    let dt = rec.imu_period_s();
    progress("angular rates");
    // The reference's body rate, at the midpoints of consecutive valid orientations.
    let mut rt = Vec::with_capacity(rec.ref_t_s.len());
    let mut rw = Vec::with_capacity(rec.ref_t_s.len());
    for k in 0..rec.ref_t_s.len().saturating_sub(1) {
        if let (Some(a), Some(b)) = (rec.ref_q[k], rec.ref_q[k + 1]) {
            let h = rec.ref_t_s[k + 1] - rec.ref_t_s[k];
            if h > 0.0 {
                rt.push(0.5 * (rec.ref_t_s[k] + rec.ref_t_s[k + 1]));
                rw.push(body_rate(&a, &b, h));
            }
        }
    }
    let ref_mag = resample(&rt, &rw.iter().map(|w| w.norm()).collect::<Vec<_>>(), dt);
    let ref_axes: Vec<Uniform> = (0..3)
        .map(|i| resample(&rt, &rw.iter().map(|w| w[i]).collect::<Vec<_>>(), dt))
        .collect();
    // On the IMU's real stamps (gaps stay gaps), not k · period.
    let imu_mag = resample(
        &rec.imu_t_s,
        &rec.gyro_radps.iter().map(|w| w.norm()).collect::<Vec<_>>(),
        dt,
    );
    progress("time offset");
    let off = time_offset(&imu_mag, &ref_mag, o.max_lag_s);
    if off.correlation < 0.3 {
        return Err(AnalysisError::NoOverlap(off.correlation));
    }
    let correlation_vs_lag = correlation_curve(&imu_mag, &ref_mag, off.offset_s, 0.5, 201);
    let duration = rec.imu_t_s[n - 1] - rec.imu_t_s[0];
    let drift = (duration > 60.0)
        .then(|| clock_drift(&imu_mag, &ref_mag, off.offset_s, 8))
        .flatten();
    // With drift the offset moves along the record: t_ref = t + offset_at(t), the line through
    // the window offsets; without, one offset.
    let line = drift.as_ref().map(|d| {
        let n = d.windows.len() as f64;
        let mt = d.windows.iter().map(|w| w.0).sum::<f64>() / n;
        let mo = d.windows.iter().map(|w| w.1).sum::<f64>() / n;
        (mt, mo, d.drift_ppm * 1e-6)
    });
    let offset_at = |t: f64| line.map_or(off.offset_s, |(mt, mo, k)| mo + k * (t - mt));
    let t_mid = rec.imu_t_s[0] + 0.5 * duration;
    let drift = drift.map(|d| d.drift_ppm);

    progress("frame alignment");
    let stride = (n / 20_000).max(1);
    let (mut a, mut b) = (Vec::new(), Vec::new());
    for k in (0..n).step_by(stride) {
        let t = rec.imu_t_s[k] + offset_at(rec.imu_t_s[k]);
        let w = rec.gyro_radps[k];
        if let (Some(x), Some(y), Some(z)) =
            (ref_axes[0].at(t), ref_axes[1].at(t), ref_axes[2].at(t))
        {
            // Moving by the reference (its units are right; the IMU's may not be).
            let moving = (x * x + y * y + z * z).sqrt() >= 0.2;
            if moving && x.is_finite() && y.is_finite() && z.is_finite() {
                a.push(w);
                b.push(Vector3::new(x, y, z));
            }
        }
    }
    let fit = fit_axes(&a, &b).ok_or(AnalysisError::NoRotation)?;
    let (correction, body_from_imu) = (fit.correction, fit.body_from_imu);
    let to_body = |w: &Vector3<f64>| body_from_imu * correction.apply(w);
    // The noise of each signal per axis, for the errors-in-variables scale.
    let gyro_body_raw: Vec<Vector3<f64>> = rec.gyro_radps.iter().map(to_body).collect();
    let noise_imu =
        [0, 1, 2].map(|i| noise_variance(&gyro_body_raw.iter().map(|w| w[i]).collect::<Vec<_>>()));
    let noise_ref = [0, 1, 2].map(|i| noise_variance(&ref_axes[i].v));
    let a_body: Vec<Vector3<f64>> = a.iter().map(to_body).collect();
    let scales = rate_scales(&a_body, &b, noise_imu, noise_ref);

    progress("comparison (the Allan deviation beside it)");
    std::thread::scope(|scope| {
        let allan = std::thread::Builder::new()
            .name("assess-allan".into())
            .spawn_scoped(scope, || noise_of(rec, o))
            .ok();
        let (mut gyro, mut accel) = (rec.gyro_radps.clone(), rec.accel_mps2.clone());
        if let Some((order, cutoff)) = o.lowpass {
            let f = Butterworth::low_pass(order, cutoff, 1.0 / dt)?;
            gyro = lowpassed(&gyro, &f);
            accel = lowpassed(&accel, &f);
        }
        let gyro_body: Vec<Vector3<f64>> = gyro.iter().map(to_body).collect();
        let accel_body: Vec<Vector3<f64>> = accel.iter().map(to_body).collect();
        let mut hint = 0;
        let reference: Vec<Option<UnitQuaternion<f64>>> = rec
            .imu_t_s
            .iter()
            .map(|t| ref_at(rec, t + offset_at(*t), &mut hint))
            .collect();
        // Plain gyro integration from the first reference orientation.
        let first = reference.iter().position(|q| q.is_some()).unwrap_or(0);
        let mut q = reference[first].unwrap_or_else(UnitQuaternion::identity);
        let mut gyro_q = vec![UnitQuaternion::identity(); n];
        gyro_q[first] = q;
        for k in first + 1..n {
            let h = rec.imu_t_s[k] - rec.imu_t_s[k - 1];
            q *= UnitQuaternion::from_scaled_axis(0.5 * (gyro_body[k - 1] + gyro_body[k]) * h);
            gyro_q[k] = q;
        }
        // The estimator on the aligned IMU (its heading is its own: turned onto the reference's
        // at the first reference sample).
        let trial = Trial {
            name: rec.name.clone(),
            t_s: rec.imu_t_s.clone(),
            gyro_radps: gyro_body.clone(),
            accel_mps2: accel_body,
            mag_ut: vec![Vector3::zeros(); n],
            reference: reference.clone(),
            movement: vec![true; n],
            ref_pos_m: vec![None; n],
        };
        let est = estimate(&trial, &o.orientation)?;
        let heading = reference[first].map_or(UnitQuaternion::identity(), |r| {
            let d = r * est[first].inverse();
            UnitQuaternion::from_euler_angles(0.0, 0.0, d.euler_angles().2)
        });
        let mut s = Series::default();
        let mut hint_p = 0;
        for k in 0..n {
            let t = rec.imu_t_s[k];
            let nan3 = [f64::NAN; 3];
            let r = reference[k].map_or(nan3, |q| rpy_deg(&q));
            let g = rpy_deg(&gyro_q[k]);
            let e = rpy_deg(&(heading * est[k]));
            let err = |x: [f64; 3]| [0, 1, 2].map(|i| wrap180(x[i] - r[i]));
            s.t_s.push(t);
            s.reference_rpy_deg.push(r);
            s.gyro_rpy_deg.push(g);
            s.estimator_rpy_deg.push(e);
            s.gyro_error_deg.push(err(g));
            s.estimator_error_deg.push(err(e));
            let est_q = heading * est[k];
            let (body, split) = match reference[k] {
                Some(rq) => {
                    let split = |q: &UnitQuaternion<f64>| {
                        let (t, h, i) = errors_deg(q, &rq);
                        [t, h, i]
                    };
                    (
                        [body_error_deg(&gyro_q[k], &rq), body_error_deg(&est_q, &rq)],
                        [split(&gyro_q[k]), split(&est_q)],
                    )
                }
                None => ([nan3; 2], [nan3; 2]),
            };
            s.gyro_error_body_deg.push(body[0]);
            s.estimator_error_body_deg.push(body[1]);
            s.gyro_error_split_deg.push(split[0]);
            s.estimator_error_split_deg.push(split[1]);
            s.pitch_ratio.push(if r[1].abs() > 2.0 {
                g[1] / r[1]
            } else {
                f64::NAN
            });
            let tr = t + offset_at(t);
            while hint_p + 1 < rec.ref_t_s.len() && rec.ref_t_s[hint_p + 1] <= tr {
                hint_p += 1;
            }
            let w = gyro_body[k];
            s.imu_rate_body_radps.push([w.x, w.y, w.z]);
            s.ref_rate_body_radps
                .push([0, 1, 2].map(|i| ref_axes[i].at(tr).unwrap_or(f64::NAN)));
            let p = rec.ref_pos_m.get(hint_p).copied().flatten();
            s.ref_pos_xz_m
                .push(p.map_or((f64::NAN, f64::NAN), |p| (p.x, p.z)));
        }
        let axis_stats = |e: &[[f64; 3]]| {
            [0, 1, 2].map(|i| Stats::of(&s.t_s, &e.iter().map(|x| x[i]).collect::<Vec<_>>()))
        };
        let gyro_stats = axis_stats(&s.gyro_error_deg);
        let estimator_stats = axis_stats(&s.estimator_error_deg);
        let error_stats = |body: &[[f64; 3]], split: &[[f64; 3]]| {
            let [total, heading, inclination] = axis_stats(split);
            ErrorStats {
                body: axis_stats(body),
                total,
                heading,
                inclination,
            }
        };
        s.correlation_vs_lag = correlation_vs_lag;
        s.correlation_peak_s = off.offset_s;
        let gyro_error = error_stats(&s.gyro_error_body_deg, &s.gyro_error_split_deg);
        let estimator_error =
            error_stats(&s.estimator_error_body_deg, &s.estimator_error_split_deg);

        let misalignment_deg = body_from_imu.angle().to_degrees();
        let mut diagnosis = Vec::new();
        if let Some((code, text)) = correction.fault() {
            diagnosis.push(Diagnosis::Axes { code, text });
        }
        diagnosis.extend(scale_findings(&scales));
        if misalignment_deg > 20.0 {
            diagnosis.push(Diagnosis::Misaligned {
                deg: misalignment_deg,
            });
        }
        if off.correlation < 0.8 {
            diagnosis.push(Diagnosis::LowCorrelation {
                correlation: off.correlation,
            });
        }
        if rec_in_capture && camera.is_none() {
            diagnosis.push(Diagnosis::NoCameraClock);
        }
        if fit.residual_improper < 0.8 * fit.residual_proper
            && fit.residual_improper >= crate::diagnose::REFLECTION_RATIO * fit.residual_proper
        {
            diagnosis.push(Diagnosis::AxesAmbiguous {
                ratio: fit.residual_improper / fit.residual_proper,
            });
        }
        if imu_time.gaps > 0 || imu_time.duplicates > 0 {
            diagnosis.push(Diagnosis::ImuTimeGaps {
                gaps: imu_time.gaps,
                missing: imu_time.missing_samples,
                duplicates: imu_time.duplicates,
            });
        }

        let (static_segment, noise, noise_toml, kalibr_yaml) = match allan {
            Some(h) => h.join().unwrap_or_else(|_| noise_of(rec, o)),
            None => noise_of(rec, o),
        };
        Ok(Analysis {
            time_offset_s: offset_at(t_mid),
            offset_correlation: off.correlation,
            clock_drift_ppm: drift,
            axis_correction: correction,
            body_from_imu,
            misalignment_deg,
            rate_scales: scales,
            series: s,
            gyro_stats,
            estimator_stats,
            gyro_error,
            estimator_error,
            diagnosis,
            imu_time,
            camera_clock: camera,
            static_segment,
            noise,
            noise_toml,
            kalibr_yaml,
            samples: n,
        })
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn near_ninety_degrees_pitch_a_small_error_stays_small_in_the_body_frame_not_in_euler_angles() {
        // The reference pitched to 89.8°, the estimate 0.5° further about the body's y axis:
        // past 90°, where the Euler angles flip roll and yaw by 180°.
        let reference = UnitQuaternion::from_euler_angles(0.0, 89.8f64.to_radians(), 0.0);
        let q = reference * UnitQuaternion::from_scaled_axis(Vector3::y() * 0.5f64.to_radians());
        let body = body_error_deg(&q, &reference);
        assert!((body[1] - 0.5).abs() < 1e-9 && body[0].abs() < 1e-9 && body[2].abs() < 1e-9);
        let (e, r) = (rpy_deg(&q), rpy_deg(&reference));
        let euler_worst = (0..3)
            .map(|i| wrap180(e[i] - r[i]).abs())
            .fold(0.0, f64::max);
        assert!(
            euler_worst > 170.0,
            "Euler differences {euler_worst}° (the artefact)"
        );
        let (total, _, _) = errors_deg(&q, &reference);
        assert!((total - 0.5).abs() < 1e-9);
    }
}
