//! What is wrong with an IMU's axes and scales, from its rates against the reference's.
//!
//! Contract:
//! - [`fit_axes`] fits the IMU-to-body map without forcing a rotation first: of the 48 signed
//!   axis permutations Π, the corrected rates Π·a are rotation-fitted onto the reference
//!   rates b. Proper (det +1) and improper (det −1) permutations each share one residual (a
//!   rotation absorbs the rest), so a reflection shows as the improper class fitting far
//!   better ([`REFLECTION_RATIO`]); within the better class the permutation that leaves the
//!   smallest rotation is taken (the IMU is mounted near its nominal pose; a large remaining
//!   rotation is more likely mislabelled axes). The rotation is then fitted on the corrected
//!   axes.
//! - [`rate_scales`]: per axis, the IMU rate against the reference rate by an errors-in-
//!   variables (Deming) fit with the two noise variances estimated from each signal, a 95 %
//!   interval from a block jackknife, and the excitation (the reference rate's standard
//!   deviation on that axis, its noise taken out); an axis that barely moved gets no scale.
//! - [`Diagnosis`]: each finding as a code (`metrics.json`) and a sentence (the report).

use nalgebra::{Matrix3, UnitQuaternion, Vector3};

use crate::align::rotation_from_pairs;

/// The improper class must fit this much better (residual ratio) to call a reflection.
pub const REFLECTION_RATIO: f64 = 0.5;
/// A reference rate standard deviation below this on an axis is too little motion to read a
/// scale from, rad/s.
pub const MIN_EXCITATION_RADPS: f64 = 0.1;

const AXES: [&str; 3] = ["x", "y", "z"];

/// A signed permutation: corrected axis i = `sign[i]` · reported axis `from[i]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AxisMap {
    pub from: [usize; 3],
    pub sign: [i8; 3],
}

impl AxisMap {
    pub const IDENTITY: Self = Self {
        from: [0, 1, 2],
        sign: [1, 1, 1],
    };

    pub fn all() -> Vec<Self> {
        const PERMS: [[usize; 3]; 6] = [
            [0, 1, 2],
            [0, 2, 1],
            [1, 0, 2],
            [1, 2, 0],
            [2, 0, 1],
            [2, 1, 0],
        ];
        let mut v = Vec::with_capacity(48);
        for from in PERMS {
            for bits in 0..8u8 {
                let sign = [0, 1, 2].map(|i| if bits & (1 << i) != 0 { -1 } else { 1 });
                v.push(Self { from, sign });
            }
        }
        v
    }

    pub fn matrix(&self) -> Matrix3<f64> {
        let mut m = Matrix3::zeros();
        for i in 0..3 {
            m[(i, self.from[i])] = f64::from(self.sign[i]);
        }
        m
    }

    pub fn apply(&self, v: &Vector3<f64>) -> Vector3<f64> {
        Vector3::from_fn(|i, _| f64::from(self.sign[i]) * v[self.from[i]])
    }

    pub fn is_proper(&self) -> bool {
        self.matrix().determinant() > 0.0
    }

    /// The fault this map corrects, as the IMU reports it: reported axis `from[i]` carries
    /// `sign[i]` × true axis i. Named the way a person says it.
    pub fn fault(&self) -> Option<(String, String)> {
        if *self == Self::IDENTITY {
            return None;
        }
        let inverted: Vec<&str> = (0..3)
            .filter(|&i| self.sign[i] < 0)
            .map(|i| AXES[i])
            .collect();
        if self.from == [0, 1, 2] {
            let (code, text) = match inverted.as_slice() {
                [a] => (format!("axis_inverted_{a}"), format!("{a} axis inverted")),
                [a, b] => (
                    format!("axes_inverted_{a}{b}"),
                    format!("{a} and {b} axes inverted (the same as the IMU turned 180° about the third)"),
                ),
                _ => (
                    "axes_inverted_xyz".into(),
                    "all three axes inverted".into(),
                ),
            };
            return Some((code, text));
        }
        let moved: Vec<usize> = (0..3).filter(|&i| self.from[i] != i).collect();
        if moved.len() == 2 && inverted.is_empty() {
            let (a, b) = (AXES[moved[0]], AXES[moved[1]]);
            return Some((
                format!("axes_swapped_{a}{b}"),
                format!("{a} and {b} swapped"),
            ));
        }
        // Reported axis j reads sign · true axis i.
        let mut reads = [String::new(), String::new(), String::new()];
        for i in 0..3 {
            let s = if self.sign[i] < 0 { "−" } else { "" };
            reads[self.from[i]] = format!("{s}{}", AXES[i]);
        }
        Some((
            "axes_permuted".into(),
            format!(
                "axes permuted: the IMU's x, y, z read the body's {}, {}, {} (or it is mounted turned by that much)",
                reads[0], reads[1], reads[2]
            ),
        ))
    }
}

/// The fitted map from the IMU's reported axes to the body.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AxisFit {
    /// The correction applied to the IMU's readings first.
    pub correction: AxisMap,
    /// Then this rotation: body = `body_from_imu` · correction · reported.
    pub body_from_imu: UnitQuaternion<f64>,
    /// RMS residual of the proper and improper classes, rad/s.
    pub residual_proper: f64,
    pub residual_improper: f64,
}

fn residual(a: &[Vector3<f64>], b: &[Vector3<f64>], m: &AxisMap, r: &UnitQuaternion<f64>) -> f64 {
    let n = a.len() as f64;
    let ma = a.iter().map(|v| m.apply(v)).sum::<Vector3<f64>>() / n;
    let mb = b.iter().sum::<Vector3<f64>>() / n;
    let s: f64 = a
        .iter()
        .zip(b)
        .map(|(ai, bi)| ((bi - mb) - r * (m.apply(ai) - ma)).norm_squared())
        .sum();
    (s / n).sqrt()
}

/// The IMU-to-body map of IMU rates `a` against reference body rates `b` (same instants).
pub fn fit_axes(a: &[Vector3<f64>], b: &[Vector3<f64>]) -> Option<AxisFit> {
    let mut fits = Vec::with_capacity(48);
    for m in AxisMap::all() {
        let corrected: Vec<Vector3<f64>> = a.iter().map(|v| m.apply(v)).collect();
        let r = rotation_from_pairs(&corrected, b)?;
        let res = residual(a, b, &m, &r);
        fits.push((m, r, res));
    }
    let best = |proper: bool| {
        fits.iter()
            .filter(|f| f.0.is_proper() == proper)
            .map(|f| f.2)
            .fold(f64::INFINITY, f64::min)
    };
    let (rp, ri) = (best(true), best(false));
    let reflected = ri < REFLECTION_RATIO * rp;
    let class_best = if reflected { ri } else { rp };
    // Within the class, the map that leaves the smallest rotation (ties to the identity).
    let chosen = fits
        .iter()
        .filter(|f| f.0.is_proper() != reflected && f.2 <= class_best * 1.05 + 1e-12)
        .min_by(|x, y| {
            let ax = x.1.angle() - if x.0 == AxisMap::IDENTITY { 1e-6 } else { 0.0 };
            let ay = y.1.angle() - if y.0 == AxisMap::IDENTITY { 1e-6 } else { 0.0 };
            ax.total_cmp(&ay)
        })?;
    Some(AxisFit {
        correction: chosen.0,
        body_from_imu: chosen.1,
        residual_proper: rp,
        residual_improper: ri,
    })
}

/// One axis's rate scale.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RateScale {
    /// IMU rate / reference rate (None: the axis was not excited enough).
    pub scale: Option<f64>,
    /// Half-width of its 95 % interval.
    pub ci95: Option<f64>,
    /// The reference rate's standard deviation on the axis, its noise taken out, rad/s.
    pub excitation_radps: f64,
}

/// Variance of a series' white noise from its first differences (the motion between
/// neighbouring samples is small against the noise at these rates).
pub fn noise_variance(v: &[f64]) -> f64 {
    let d: Vec<f64> = v
        .windows(2)
        .map(|w| w[1] - w[0])
        .filter(|x| x.is_finite())
        .collect();
    if d.is_empty() {
        return 0.0;
    }
    d.iter().map(|x| x * x).sum::<f64>() / d.len() as f64 / 2.0
}

/// Deming slope of y on x with error-variance ratio λ = σ_y² / σ_x².
fn deming(x: &[f64], y: &[f64], lambda: f64) -> Option<f64> {
    let n = x.len() as f64;
    if x.len() < 10 {
        return None;
    }
    let mx = x.iter().sum::<f64>() / n;
    let my = y.iter().sum::<f64>() / n;
    let (mut sxx, mut syy, mut sxy) = (0.0, 0.0, 0.0);
    for (a, b) in x.iter().zip(y) {
        sxx += (a - mx) * (a - mx);
        syy += (b - my) * (b - my);
        sxy += (a - mx) * (b - my);
    }
    if sxy.abs() < 1e-300 {
        return None;
    }
    let d = syy - lambda * sxx;
    Some((d + (d * d + 4.0 * lambda * sxy * sxy).sqrt()) / (2.0 * sxy))
}

/// Per-axis scales of body-frame IMU rates `imu` against reference rates `reference` (pairs
/// at the same instants), with noise variances per axis of each (`noise_imu`,
/// `noise_reference`).
pub fn rate_scales(
    imu: &[Vector3<f64>],
    reference: &[Vector3<f64>],
    noise_imu: [f64; 3],
    noise_reference: [f64; 3],
) -> [RateScale; 3] {
    const BLOCKS: usize = 20;
    [0, 1, 2].map(|i| {
        let x: Vec<f64> = reference.iter().map(|v| v[i]).collect();
        let y: Vec<f64> = imu.iter().map(|v| v[i]).collect();
        let n = x.len().max(1) as f64;
        let mean = x.iter().sum::<f64>() / n;
        // The motion's own spread: the reference's noise variance taken out.
        let excitation = (x.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n
            - noise_reference[i])
            .max(0.0)
            .sqrt();
        if excitation < MIN_EXCITATION_RADPS {
            return RateScale {
                scale: None,
                ci95: None,
                excitation_radps: excitation,
            };
        }
        let lambda = if noise_reference[i] > 0.0 {
            noise_imu[i] / noise_reference[i]
        } else {
            1.0
        };
        let scale = deming(&x, &y, lambda);
        // Block jackknife: the pairs are correlated in time, so leave out whole blocks.
        let len = x.len() / BLOCKS;
        let ci95 = (len >= 10).then(|| {
            let leave_out: Vec<f64> = (0..BLOCKS)
                .filter_map(|j| {
                    let keep = |v: &[f64]| -> Vec<f64> {
                        v[..j * len]
                            .iter()
                            .chain(&v[(j + 1) * len..])
                            .copied()
                            .collect()
                    };
                    deming(&keep(&x), &keep(&y), lambda)
                })
                .collect();
            let k = leave_out.len() as f64;
            let m = leave_out.iter().sum::<f64>() / k;
            let var = (k - 1.0) / k * leave_out.iter().map(|v| (v - m).powi(2)).sum::<f64>();
            // Student's t for 19 degrees of freedom (20 blocks), 97.5 %.
            2.093 * var.sqrt()
        });
        RateScale {
            scale,
            ci95,
            excitation_radps: excitation,
        }
    })
}

/// One finding.
#[derive(Debug, Clone, PartialEq)]
pub enum Diagnosis {
    /// The IMU's axes are mislabelled: inverted, swapped or permuted (corrected before the
    /// rotation fit).
    Axes { code: String, text: String },
    /// Every axis reads 57.3× the reference: °/s taken for rad/s.
    DegreesReadAsRadians,
    /// Every axis reads 1/57.3 of the reference: rad/s taken for °/s.
    RadiansReadAsDegrees,
    /// Every axis reads the same wrong scale.
    ScaleAllAxes { scale: f64 },
    /// One axis reads a wrong scale.
    ScaleAxis {
        axis: usize,
        scale: f64,
        ci95: Option<f64>,
    },
    /// An axis moved too little to read its scale.
    NotExcited { axis: usize, excitation_radps: f64 },
    /// After the axes are corrected, the IMU is still this far from the marker body.
    Misaligned { deg: f64 },
    /// The rates correlate poorly at the best offset.
    LowCorrelation { correlation: f64 },
    /// The improper class fits better, but not clearly: an axis may be inverted and the
    /// motion too little to tell.
    AxesAmbiguous { ratio: f64 },
    /// The log has capture times, but no camera clock could be fitted to them.
    NoCameraClock,
    /// The IMU's stamps have gaps or repeats (the analysis uses the stamps as they are).
    ImuTimeGaps {
        gaps: usize,
        missing: usize,
        duplicates: usize,
    },
}

impl Diagnosis {
    pub fn code(&self) -> String {
        match self {
            Self::Axes { code, .. } => code.clone(),
            Self::DegreesReadAsRadians => "deg_read_as_rad".into(),
            Self::RadiansReadAsDegrees => "rad_read_as_deg".into(),
            Self::ScaleAllAxes { .. } => "scale_all_axes".into(),
            Self::ScaleAxis { axis, .. } => format!("scale_{}", AXES[*axis]),
            Self::NotExcited { axis, .. } => format!("not_excited_{}", AXES[*axis]),
            Self::Misaligned { .. } => "misaligned".into(),
            Self::LowCorrelation { .. } => "low_correlation".into(),
            Self::ImuTimeGaps { .. } => "imu_time_gaps".into(),
            Self::AxesAmbiguous { .. } => "axes_ambiguous".into(),
            Self::NoCameraClock => "no_camera_clock".into(),
        }
    }

    pub fn text(&self) -> String {
        match self {
            Self::Axes { text, .. } => format!("{text} (corrected before the rotation fit)"),
            Self::DegreesReadAsRadians => {
                "gyro in °/s read as rad/s: every axis reads 57.3× the reference rate".into()
            }
            Self::RadiansReadAsDegrees => {
                "gyro in rad/s read as °/s: every axis reads 1/57.3 of the reference rate".into()
            }
            Self::ScaleAllAxes { scale } => format!(
                "scale ×{scale:.2} on all axes: a wrong scale factor or range setting"
            ),
            Self::ScaleAxis { axis, scale, ci95 } => format!(
                "the {} gyro reads {scale:.3}×{} the reference rate: a scale error on that axis",
                AXES[*axis],
                ci95.map_or(String::new(), |c| format!(" (±{c:.3})"))
            ),
            Self::NotExcited {
                axis,
                excitation_radps,
            } => format!(
                "the {} axis moved too little to read its scale (reference rate σ {excitation_radps:.3} rad/s, needs {MIN_EXCITATION_RADPS})",
                AXES[*axis]
            ),
            Self::Misaligned { deg } => format!(
                "the IMU frame is {deg:.1}° from the marker body after the axis correction: mounted turned, or the markers' body frame is not the IMU's"
            ),
            Self::LowCorrelation { correlation } => format!(
                "the angular rates correlate only {correlation:.2} at the best offset: the records may not show the same motion"
            ),
            Self::ImuTimeGaps {
                gaps,
                missing,
                duplicates,
            } => format!(
                "the IMU's stamps have {gaps} gaps ({missing} samples missing) and {duplicates} repeated stamps (dropped): the offset and drift are found on the stamps as recorded, gaps left as gaps; the record lost data"
            ),
            Self::AxesAmbiguous { ratio } => format!(
                "the axes fit nearly as well with one inverted as without (residual ratio {ratio:.2}): too little motion to tell an inverted axis; check the sign of each axis"
            ),
            Self::NoCameraClock => "the log has capture times, but no camera clock could be fitted to them (too few frames): the frames keep their receive times".into(),
        }
    }
}

/// The scale findings of three axes' scales.
pub fn scale_findings(scales: &[RateScale; 3]) -> Vec<Diagnosis> {
    let mut out = Vec::new();
    for (i, s) in scales.iter().enumerate() {
        if s.scale.is_none() {
            out.push(Diagnosis::NotExcited {
                axis: i,
                excitation_radps: s.excitation_radps,
            });
        }
    }
    let known: Vec<f64> = scales.iter().filter_map(|s| s.scale).collect();
    let deg = 180.0 / core::f64::consts::PI;
    let all_near =
        |k: f64, tol: f64| known.len() >= 2 && known.iter().all(|v| (v / k - 1.0).abs() < tol);
    if all_near(deg, 0.05) {
        out.push(Diagnosis::DegreesReadAsRadians);
        return out;
    }
    if all_near(1.0 / deg, 0.05) {
        out.push(Diagnosis::RadiansReadAsDegrees);
        return out;
    }
    if known.len() >= 2 {
        let mut sorted = known.clone();
        sorted.sort_by(|a, b| a.total_cmp(b));
        let median = sorted[sorted.len() / 2];
        if all_near(median, 0.03) && (median - 1.0).abs() > 0.1 {
            out.push(Diagnosis::ScaleAllAxes { scale: median });
            return out;
        }
    }
    for (i, s) in scales.iter().enumerate() {
        if let Some(k) = s.scale {
            if (k - 1.0).abs() > 0.1 {
                out.push(Diagnosis::ScaleAxis {
                    axis: i,
                    scale: k,
                    ci95: s.ci95,
                });
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Zero-mean uniform noise of standard deviation `s` (xorshift from `seed`).
    fn uniform_noise(mut seed: u64) -> impl FnMut(f64) -> f64 {
        move |s: f64| {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            (((seed >> 11) as f64) / (1u64 << 53) as f64 - 0.5) * s * 12f64.sqrt()
        }
    }

    fn rates() -> Vec<Vector3<f64>> {
        (0..3000)
            .map(|k| {
                let t = k as f64 * 0.01;
                Vector3::new(
                    (1.1 * t).sin(),
                    (0.7 * t).cos() * 0.6,
                    (2.3 * t).sin() * 0.8,
                )
            })
            .collect()
    }

    #[test]
    fn a_flipped_axis_and_a_swap_are_named_and_a_mounting_rotation_is_not_an_axis_fault() {
        let body = rates();
        let small = UnitQuaternion::from_euler_angles(0.02, -0.03, 0.05);
        // The IMU mounted 3° off, reporting z inverted.
        let flipped: Vec<_> = body
            .iter()
            .map(|w| {
                let v = small.inverse() * w;
                Vector3::new(v.x, v.y, -v.z)
            })
            .collect();
        let fit = fit_axes(&flipped, &body).unwrap();
        assert_eq!(fit.correction.fault().unwrap().0, "axis_inverted_z");
        assert!(
            fit.body_from_imu.angle_to(&small) < 1e-6,
            "{:?}",
            fit.body_from_imu
        );
        assert!(fit.residual_improper < 0.1 * fit.residual_proper);
        // x and y swapped.
        let swapped: Vec<_> = body.iter().map(|w| Vector3::new(w.y, w.x, w.z)).collect();
        let fit = fit_axes(&swapped, &body).unwrap();
        assert_eq!(fit.correction.fault().unwrap().0, "axes_swapped_xy");
        assert!(fit.body_from_imu.angle() < 1e-6);
        // Nothing wrong but a 3° mounting: identity map, the rotation found.
        let mounted: Vec<_> = body.iter().map(|w| small.inverse() * w).collect();
        let fit = fit_axes(&mounted, &body).unwrap();
        assert_eq!(fit.correction, AxisMap::IDENTITY);
        assert!(fit.body_from_imu.angle_to(&small) < 1e-6);
    }

    #[test]
    fn a_cyclic_permutation_is_named_as_what_each_axis_reads() {
        let body = rates();
        let imu: Vec<_> = body.iter().map(|w| Vector3::new(w.y, w.z, w.x)).collect();
        let fit = fit_axes(&imu, &body).unwrap();
        let (code, text) = fit.correction.fault().unwrap();
        assert_eq!(code, "axes_permuted");
        assert!(text.contains("read the body's y, z, x"), "{text}");
    }

    #[test]
    fn the_errors_in_variables_scale_is_not_pulled_to_zero_by_a_noisy_reference() {
        let truth = rates();
        let mut noise = uniform_noise(7);
        let reference: Vec<_> = truth
            .iter()
            .map(|w| w + Vector3::new(noise(0.2), noise(0.2), noise(0.2)))
            .collect();
        let imu: Vec<_> = truth
            .iter()
            .map(|w| w + Vector3::new(noise(0.01), noise(0.01), noise(0.01)))
            .collect();
        let ols: f64 = {
            let (nu, de) = imu
                .iter()
                .zip(&reference)
                .fold((0.0, 0.0), |(n, d), (a, b)| (n + a.y * b.y, d + b.y * b.y));
            nu / de
        };
        let s = rate_scales(&imu, &reference, [1e-4; 3], [0.04; 3]);
        let k = s[1].scale.unwrap();
        assert!(ols < 0.93, "plain least squares {ols}: the bias this fixes");
        assert!((k - 1.0).abs() < 0.02, "{k}");
        assert!(s[1].ci95.unwrap() < 0.05);
        assert!((k - 1.0).abs() < 3.0 * s[1].ci95.unwrap());
    }

    #[test]
    fn an_axis_that_only_shows_noise_is_not_excited_and_gets_no_scale() {
        let truth = rates();
        let mut noise = uniform_noise(3);
        // z still (0.02 rad/s of motion under 0.06 of reference noise).
        let reference: Vec<_> = truth
            .iter()
            .map(|w| {
                Vector3::new(w.x, w.y, 0.02 * w.z)
                    + Vector3::new(noise(0.06), noise(0.06), noise(0.06))
            })
            .collect();
        let imu: Vec<_> = truth
            .iter()
            .map(|w| Vector3::new(w.x, w.y, 0.02 * w.z))
            .collect();
        let s = rate_scales(&imu, &reference, [1e-6; 3], [0.0036; 3]);
        assert!(s[0].scale.is_some() && s[1].scale.is_some());
        assert_eq!(s[2].scale, None, "{:?}", s[2]);
        assert!(s[2].excitation_radps < MIN_EXCITATION_RADPS, "{:?}", s[2]);
    }

    #[test]
    fn scale_findings_name_the_unit_mistakes_and_an_unexcited_axis() {
        let s = |k: f64| RateScale {
            scale: Some(k),
            ci95: Some(0.01),
            excitation_radps: 1.0,
        };
        let deg = 57.2958;
        assert_eq!(
            scale_findings(&[s(deg), s(deg * 1.01), s(deg)]),
            vec![Diagnosis::DegreesReadAsRadians]
        );
        assert_eq!(
            scale_findings(&[s(1.0 / deg), s(1.0 / deg), s(1.0 / deg)]),
            vec![Diagnosis::RadiansReadAsDegrees]
        );
        assert!(matches!(
            scale_findings(&[s(2.67), s(2.66), s(2.68)])[..],
            [Diagnosis::ScaleAllAxes { .. }]
        ));
        let still = RateScale {
            scale: None,
            ci95: None,
            excitation_radps: 0.02,
        };
        let f = scale_findings(&[s(1.0), s(1.3), still]);
        assert_eq!(
            f.iter().map(|d| d.code()).collect::<Vec<_>>(),
            ["not_excited_z", "scale_y"]
        );
    }
}
