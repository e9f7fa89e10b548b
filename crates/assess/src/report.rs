//! The assessment's files: `metrics.json`, `imu.yaml`, the PNG plots and `index.html` that
//! shows them.
//!
//! Contract: [`write`] creates `dir` and writes `metrics.json` (keys at least `time_offset_s`,
//! `clock_drift_ppm`, `imu_to_body_quat_wxyz`, `misalignment_deg`, `diagnosis` (codes),
//! `imu_time_gaps`, `camera_clock_offset_s`, `camera_clock_drift_ppm`, the attitude errors,
//! `allan` per axis with each term's `value`, `ci95` and `observable`), the Kalibr-style
//! `imu.yaml`, the plots `roll.png`, `pitch.png`, `yaw.png` (Euler view, the reference drawn
//! over the estimates), `attitude_error.png` and `gyro_attitude_error.png` (body-frame error
//! vector and angle), `rate_x.png`, `rate_y.png`, `rate_z.png` (the IMU's rate over the
//! reference's), `xcorr.png` (correlation against lag, the offset marked), `pitch_ratio.png`,
//! `trajectory.png` (when the reference has positions), `allan_gyro.png` and
//! `allan_accel.png` (with slope guides and the read-off points), and `index.html`: a summary
//! table first, then the details and every plot it wrote, each with units and a legend. A
//! plot that cannot be drawn (no font, no data) is left out of the page with the reason
//! written in its place; the metrics are always written.

use std::path::{Path, PathBuf};

use quadstate_report::{line_plot, Plot, Series, Style};

use crate::analysis::{Analysis, ErrorStats, Stats};

#[derive(Debug, thiserror::Error)]
#[error("writing {path}: {detail}")]
pub struct ReportError {
    pub path: PathBuf,
    pub detail: String,
}

fn stats_json(s: &Stats) -> serde_json::Value {
    serde_json::json!({
        "mean_deg": s.mean, "rmse_deg": s.rmse, "max_abs_deg": s.max_abs,
        "drift_deg_per_min": s.drift_deg_per_min,
    })
}

/// A noise term: its value, interval, where it was read, whether the record shows it.
fn term_json(t: &crate::allan::Term) -> serde_json::Value {
    serde_json::json!({
        "value": t.value,
        "ci95": t.ci95.map(|(a, b)| [a, b]),
        "observable": t.observable(),
        "tau_range_s": t.tau_range_s.map(|(a, b)| [a, b]),
        "needs_record_s": t.needs_record_s,
    })
}

fn term_cell(t: &crate::allan::Term) -> String {
    match (t.value, t.ci95, t.tau_range_s) {
        (Some(v), Some((lo, hi)), Some((a, b))) => {
            format!("{v:.3e} ({lo:.2e} – {hi:.2e}; τ {a:.3}–{b:.3} s)")
        }
        (Some(v), _, _) => format!("{v:.3e}"),
        _ => format!(
            "not observable in this record{}",
            t.needs_record_s
                .map_or(String::new(), |s| format!(" (needs ≥ {s:.0} s)"))
        ),
    }
}

/// An attitude error's statistics: body-frame rotation vector, the split, and the Euler view.
fn error_json(e: &ErrorStats, euler: &[Stats; 3]) -> serde_json::Value {
    let per = |names: [&str; 3], st: &[Stats; 3]| -> serde_json::Value {
        names
            .iter()
            .zip(st)
            .map(|(k, s)| (k.to_string(), stats_json(s)))
            .collect::<serde_json::Map<_, _>>()
            .into()
    };
    serde_json::json!({
        "error_body": per(["x", "y", "z"], &e.body),
        "total": stats_json(&e.total),
        "heading": stats_json(&e.heading),
        "inclination": stats_json(&e.inclination),
        "euler_view": per(["roll", "pitch", "yaw"], euler),
    })
}

/// Each axis's noise terms (`metrics.json`'s `allan`).
pub fn allan_json(axes: &[crate::analysis::AxisNoise]) -> serde_json::Value {
    axes.iter()
        .map(|n| {
            let v = match &n.terms {
                Some(f) => serde_json::json!({
                    "white_noise_density_rthz": term_json(&f.white),
                    "bias_instability": term_json(&f.bias_instability),
                    "rate_random_walk": term_json(&f.rate_random_walk),
                }),
                None => serde_json::Value::Null,
            };
            (n.axis.to_string(), v)
        })
        .collect::<serde_json::Map<String, serde_json::Value>>()
        .into()
}

/// The metrics of a noise-only assessment (a record at rest, no reference).
pub fn static_metrics(n: &crate::analysis::StaticNoise, elapsed_s: f64) -> serde_json::Value {
    serde_json::json!({
        "analysis_s": elapsed_s,
        "static_segment": n.segment,
        "allan": allan_json(&n.axes),
        "noise_toml": n.noise_toml,
        "kalibr_imu_yaml": n.kalibr_yaml,
    })
}

pub fn metrics(a: &Analysis, elapsed_s: f64) -> serde_json::Value {
    let q = a.body_from_imu;
    let allan = allan_json(&a.noise);
    let ratio: Vec<f64> = a
        .series
        .pitch_ratio
        .iter()
        .copied()
        .filter(|v| v.is_finite())
        .collect();
    let mut sorted = ratio.clone();
    sorted.sort_by(|x, y| x.total_cmp(y));
    serde_json::json!({
        "samples": a.samples,
        "analysis_s": elapsed_s,
        "samples_per_s": a.samples as f64 / elapsed_s.max(1e-9),
        "time_offset_s": a.time_offset_s,
        "offset_correlation": a.offset_correlation,
        "clock_drift_ppm": a.clock_drift_ppm,
        "imu_to_body_quat_wxyz": [q.w, q.i, q.j, q.k],
        "misalignment_deg": a.misalignment_deg,
        "rate_scale_xyz": a.rate_scales.map(|r| r.scale),
        "rate_scale": a.rate_scales.iter().zip(["x", "y", "z"]).map(|(r, k)| (k.to_string(), serde_json::json!({
            "value": r.scale, "ci95": r.ci95, "excitation_radps": r.excitation_radps,
        }))).collect::<serde_json::Map<_, _>>(),
        "imu_axis_correction": a.axis_correction.matrix().row_iter().map(|r| [r[0], r[1], r[2]]).collect::<Vec<_>>(),
        // Pitch: the body-frame rotation vector's y component (no gimbal singularity).
        "gyro_integration_pitch_rmse_deg": a.gyro_error.body[1].rmse,
        "estimator_pitch_rmse_deg": a.estimator_error.body[1].rmse,
        "gyro_integration": error_json(&a.gyro_error, &a.gyro_stats),
        "estimator": error_json(&a.estimator_error, &a.estimator_stats),
        "pitch_ratio_median": sorted.get(sorted.len() / 2),
        "diagnosis": a.diagnosis.iter().map(|d| d.code()).collect::<Vec<_>>(),
        "diagnosis_text": a.diagnosis.iter().map(|d| d.text()).collect::<Vec<_>>(),
        "imu_time_gaps": {
            "count": a.imu_time.gaps,
            "missing_samples": a.imu_time.missing_samples,
            "longest_s": a.imu_time.longest_gap_s,
            "duplicates": a.imu_time.duplicates,
            "spacing_jitter_us": a.imu_time.jitter_s * 1e6,
            "period_s": a.imu_time.period_s,
        },
        "camera_clock_offset_s": a.camera_clock.map(|c| c.offset_s),
        "camera_clock_drift_ppm": a.camera_clock.map(|c| c.drift_ppm),
        "camera_receive_delay_s": a.camera_clock.map(|c| serde_json::json!({"median": c.delay_median_s, "p95": c.delay_p95_s})),
        "static_segment": a.static_segment,
        "allan": allan,
        "noise_toml": a.noise_toml,
        "kalibr_imu_yaml": a.kalibr_yaml,
    })
}

/// Keeps at most ~4000 points per curve (a plot needs no more).
fn thin(pts: Vec<(f64, f64)>) -> Vec<(f64, f64)> {
    let step = (pts.len() / 4000).max(1);
    pts.into_iter().step_by(step).collect()
}

use quadstate_report::html::esc;

pub fn write(
    dir: &Path,
    title: &str,
    a: &Analysis,
    elapsed_s: f64,
) -> Result<Vec<PathBuf>, ReportError> {
    let err = |path: &Path, e: &dyn core::fmt::Display| ReportError {
        path: path.to_path_buf(),
        detail: e.to_string(),
    };
    std::fs::create_dir_all(dir).map_err(|e| err(dir, &e))?;
    let m = metrics(a, elapsed_s);
    let mpath = dir.join("metrics.json");
    std::fs::write(&mpath, serde_json::to_string_pretty(&m).unwrap_or_default())
        .map_err(|e| err(&mpath, &e))?;
    let ypath = dir.join("imu.yaml");
    std::fs::write(&ypath, &a.kalibr_yaml).map_err(|e| err(&ypath, &e))?;
    let s = &a.series;
    let t = &s.t_s;
    let col = |v: &[[f64; 3]], i: usize| thin(t.iter().zip(v).map(|(t, x)| (*t, x[i])).collect());
    let mut figures: Vec<(String, String, Result<(), String>)> = Vec::new();
    let mut plot = |file: &str, caption: &str, p: Plot, series: Vec<Series>| {
        let path = dir.join(file);
        let r = line_plot(&path, &p, &series).map_err(|e| e.to_string());
        figures.push((file.to_string(), caption.to_string(), r));
    };
    let ref_col = |v: &[[f64; 3]], i: usize| col(v, i);
    for (i, axis) in ["roll", "pitch", "yaw"].iter().enumerate() {
        plot(
            &format!("{axis}.png"),
            &format!("{axis} (Euler view): reference, plain gyro integration, estimator, degrees against time on the IMU's clock"),
            Plot::new(&format!("{axis} (Euler view)"), "t (s, IMU clock)", &format!("{axis} (°)")),
            vec![
                Series::new("gyro integration", col(&s.gyro_rpy_deg, i)),
                Series::new("estimator", col(&s.estimator_rpy_deg, i)),
                Series::new("reference", ref_col(&s.reference_rpy_deg, i)).styled(Style::Reference),
            ],
        );
    }
    for (file, who, body, split) in [
        (
            "attitude_error.png",
            "estimator",
            &s.estimator_error_body_deg,
            &s.estimator_error_split_deg,
        ),
        (
            "gyro_attitude_error.png",
            "gyro integration",
            &s.gyro_error_body_deg,
            &s.gyro_error_split_deg,
        ),
    ] {
        plot(
            file,
            &format!("Attitude error of the {who}: the rotation vector from the reference to it, in the body frame (x, y, z) and its angle, degrees"),
            Plot::new(&format!("Attitude error, {who} (body frame)"), "t (s)", "error (°)"),
            vec![
                Series::new("body x", col(body, 0)),
                Series::new("body y", col(body, 1)),
                Series::new("body z", col(body, 2)),
                Series::new("total angle", col(split, 0)).styled(Style::Reference),
            ],
        );
    }
    for (i, axis) in ["x", "y", "z"].iter().enumerate() {
        plot(
            &format!("rate_{axis}.png"),
            &format!("Angular rate about the body's {axis} axis: the IMU (axes corrected, rotated into the body) and the reference's (differentiated orientation), rad/s"),
            Plot::new(&format!("Angular rate, body {axis}"), "t (s)", "rate (rad/s)"),
            vec![
                Series::new("IMU", col(&s.imu_rate_body_radps, i)),
                Series::new("reference", col(&s.ref_rate_body_radps, i)).styled(Style::Reference),
            ],
        );
    }
    let (lo, hi) = s
        .correlation_vs_lag
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| {
            (lo.min(p.1), hi.max(p.1))
        });
    plot(
        "xcorr.png",
        &format!(
            "Correlation of the angular-rate magnitudes against the lag (reference − IMU time) over the whole record; its peak, {:.4} s, marked (with drift the offset then moves along the record: {:.4} s at its middle)",
            s.correlation_peak_s, a.time_offset_s
        ),
        Plot::new("Cross-correlation of |ω|", "lag (s)", "correlation"),
        vec![
            Series::new("correlation", s.correlation_vs_lag.clone()),
            Series::new(
                format!("peak {:.4} s", s.correlation_peak_s),
                vec![(s.correlation_peak_s, lo), (s.correlation_peak_s, hi)],
            )
            .styled(Style::Guide),
        ],
    );
    plot(
        "pitch_ratio.png",
        "Gyro-integration pitch / reference pitch (Euler view) where |reference pitch| > 2°: 1 is a right scale",
        Plot::new("Pitch ratio IMU / reference", "t (s)", "ratio"),
        vec![Series::new(
            "ratio",
            thin(t.iter().zip(&s.pitch_ratio).map(|(t, r)| (*t, r.clamp(-5.0, 5.0))).collect()),
        )],
    );
    if s.ref_pos_xz_m.iter().any(|p| p.0.is_finite()) {
        plot(
            "trajectory.png",
            "Reference trajectory of the body, x against z (world frame), metres",
            Plot::new("Trajectory", "x (m)", "z (m)"),
            vec![Series::new("body", thin(s.ref_pos_xz_m.clone()))],
        );
    }
    for (file, sensor, unit, range) in [
        ("allan_gyro.png", "gyroscope", "rad/s", 0..3),
        ("allan_accel.png", "accelerometer", "m/s²", 3..6),
    ] {
        let mut p = Plot::new(
            if sensor == "gyroscope" {
                "Allan deviation, gyroscope"
            } else {
                "Allan deviation, accelerometer"
            },
            "τ (s)",
            if sensor == "gyroscope" {
                "σ (rad/s)"
            } else {
                "σ (m/s²)"
            },
        );
        p.log_x = true;
        p.log_y = true;
        let mut series = Vec::new();
        let mut marks = Vec::new();
        for n in &a.noise[range] {
            let c = &n.curve;
            series.push(Series::new(
                n.axis,
                c.tau_s
                    .iter()
                    .copied()
                    .zip(c.sigma.iter().copied())
                    .collect(),
            ));
            if let Some(t) = &n.terms {
                if let Some(v) = t.white.value {
                    marks.push((1.0, v));
                    // The −½ guide over the curve's τ range.
                    if let (Some(a0), Some(a1)) = (c.tau_s.first(), c.tau_s.last()) {
                        series.push(
                            Series::new(
                                format!("{} N/√τ (slope −½)", n.axis),
                                vec![(*a0, v / a0.sqrt()), (*a1, v / a1.sqrt())],
                            )
                            .styled(Style::Guide),
                        );
                    }
                }
                if let (Some(b), Some((tb, _))) =
                    (t.bias_instability.value, t.bias_instability.tau_range_s)
                {
                    marks.push((tb, 0.664 * b));
                }
                if let (Some(k), Some((r0, r1))) =
                    (t.rate_random_walk.value, t.rate_random_walk.tau_range_s)
                {
                    marks.push((3.0, k));
                    series.push(
                        Series::new(
                            format!("{} K√(τ/3) (slope +½)", n.axis),
                            vec![(r0, k * (r0 / 3.0).sqrt()), (r1, k * (r1 / 3.0).sqrt())],
                        )
                        .styled(Style::Guide),
                    );
                }
            }
        }
        series.push(
            Series::new(
                "read-off points (N at 1 s, B at its minimum, K at 3 s)",
                marks,
            )
            .styled(Style::Points),
        );
        plot(
            file,
            &format!("Overlapping Allan deviation of the {sensor} axes ({unit}), with the slope guides and the points the noise terms are read at ({})", a.static_segment),
            p,
            series,
        );
    }
    // The page.
    let row = |k: &str, v: String| format!("<tr><th>{}</th><td>{}</td></tr>\n", esc(k), esc(&v));
    let mut html = quadstate_report::html::page_start(title);
    let best_white = |range: core::ops::Range<usize>| {
        a.noise[range]
            .iter()
            .filter_map(|n| n.terms.and_then(|t| t.white.value))
            .fold(None, |m: Option<f64>, v| Some(m.map_or(v, |m| m.max(v))))
    };
    html += "<h2>Summary</h2><table>\n";
    html += &row(
        "diagnosis",
        if a.diagnosis.is_empty() {
            "nothing points to an axis, scale or timing fault".into()
        } else {
            a.diagnosis
                .iter()
                .map(|d| format!("{} [{}]", d.text(), d.code()))
                .collect::<Vec<_>>()
                .join("; ")
        },
    );
    html += &row(
        "time offset, clock drift",
        format!(
            "{:.4} s (correlation {:.3}), {}",
            a.time_offset_s,
            a.offset_correlation,
            a.clock_drift_ppm.map_or(
                "drift not measured (a record under 60 s, or windows that did not correlate)"
                    .into(),
                |d| format!("{d:.1} ppm")
            )
        ),
    );
    html += &row(
        "IMU to body",
        format!("{:.3}° after the axis correction", a.misalignment_deg),
    );
    for (who, e) in [
        ("estimator", &a.estimator_error),
        ("gyro integration", &a.gyro_error),
    ] {
        html += &row(
            &format!("{who}: attitude error RMSE"),
            format!(
                "{:.3}° (inclination {:.3}°, heading {:.3}°)",
                e.total.rmse, e.inclination.rmse, e.heading.rmse
            ),
        );
    }
    html += &row(
        "noise density, gyroscope / accelerometer",
        format!(
            "{} / {}",
            best_white(0..3).map_or("—".into(), |v| format!("{v:.3e} rad/s/√Hz")),
            best_white(3..6).map_or("—".into(), |v| format!("{v:.3e} m/s²/√Hz"))
        ),
    );
    html += &row(
        "IMU stamps",
        format!(
            "period {:.4} ms, {} gaps ({} samples missing), {} repeated, spacing jitter {:.1} µs RMS",
            a.imu_time.period_s * 1e3,
            a.imu_time.gaps,
            a.imu_time.missing_samples,
            a.imu_time.duplicates,
            a.imu_time.jitter_s * 1e6
        ),
    );
    if let Some(c) = &a.camera_clock {
        html += &row(
            "camera clock",
            format!(
                "host − camera {:.4} s, camera {:+.1} ppm fast; receive delay above the floor median {:.1} ms, p95 {:.1} ms",
                c.offset_s,
                c.drift_ppm,
                c.delay_median_s * 1e3,
                c.delay_p95_s * 1e3
            ),
        );
    }
    html += "</table>\n<h2>Alignment</h2><table>\n";
    html += &row(
        "time offset (reference − IMU)",
        format!(
            "{:.4} s (correlation {:.3})",
            a.time_offset_s, a.offset_correlation
        ),
    );
    html += &row(
        "clock drift",
        a.clock_drift_ppm
            .map_or("record too short".into(), |d| format!("{d:.1} ppm")),
    );
    html += &row(
        "axis correction (applied first)",
        match a.axis_correction.fault() {
            Some((_, text)) => format!(
                "{text}: {:?}",
                a.axis_correction
                    .matrix()
                    .row_iter()
                    .map(|r| [r[0], r[1], r[2]])
                    .collect::<Vec<_>>()
            ),
            None => "none (the IMU's axes are the body's, up to the rotation below)".into(),
        },
    );
    let q = a.body_from_imu;
    html += &row(
        "IMU → body rotation (w x y z)",
        format!("{:.5} {:.5} {:.5} {:.5}", q.w, q.i, q.j, q.k),
    );
    html += &row("misalignment", format!("{:.3}°", a.misalignment_deg));
    let scale = |r: &crate::diagnose::RateScale| match (r.scale, r.ci95) {
        (Some(k), Some(c)) => format!("{k:.4} ± {c:.4}"),
        (Some(k), None) => format!("{k:.4}"),
        _ => format!("not excited (σ {:.3} rad/s)", r.excitation_radps),
    };
    html += &row(
        "rate scale x / y / z (IMU ÷ reference, 95 %)",
        a.rate_scales
            .iter()
            .map(scale)
            .collect::<Vec<_>>()
            .join(" / "),
    );
    html += "</table>\n<h2>Errors against the reference (°)</h2>\n<p>The attitude error as a rotation vector in the body frame (log of reference⁻¹ ⊗ estimate: no gimbal singularity), its angle split into heading and inclination; the Euler angles' differences below only as a view.</p><table><tr><th></th><th>mean</th><th>RMSE</th><th>max</th><th>drift °/min</th></tr>\n";
    for (who, e) in [
        ("gyro integration", &a.gyro_error),
        ("estimator", &a.estimator_error),
    ] {
        let rows = [
            ("body x", &e.body[0]),
            ("body y", &e.body[1]),
            ("body z", &e.body[2]),
            ("total angle", &e.total),
            ("heading", &e.heading),
            ("inclination", &e.inclination),
        ];
        for (what, x) in rows {
            html += &format!(
                "<tr><th>{who} {what}</th><td>{:.3}</td><td>{:.3}</td><td>{:.3}</td><td>{:.3}</td></tr>\n",
                x.mean, x.rmse, x.max_abs, x.drift_deg_per_min
            );
        }
    }
    html += "</table>\n<h3>Euler view (roll, pitch, yaw differences; near ±90° pitch they are not errors)</h3><table><tr><th></th><th>mean</th><th>RMSE</th><th>max</th><th>drift °/min</th></tr>\n";
    for (who, st) in [
        ("gyro integration", &a.gyro_stats),
        ("estimator", &a.estimator_stats),
    ] {
        for (axis, x) in ["roll", "pitch", "yaw"].iter().zip(st.iter()) {
            html += &format!(
                "<tr><th>{who} {axis}</th><td>{:.3}</td><td>{:.3}</td><td>{:.3}</td><td>{:.3}</td></tr>\n",
                x.mean, x.rmse, x.max_abs, x.drift_deg_per_min
            );
        }
    }
    html += "</table>\n<h2>Diagnosis</h2>\n";
    if a.diagnosis.is_empty() {
        html += "<p>Nothing points to a scale, sign or axis error.</p>\n";
    } else {
        html += "<ul>\n";
        for d in &a.diagnosis {
            html += &format!("<li>{}</li>\n", esc(&d.text()));
        }
        html += "</ul>\n";
    }
    html += "<h2>Noise</h2><p>Overlapping Allan deviation; each term with its 95 % interval and the τ range it was read from.</p><table><tr><th>axis</th><th>white noise density (/√Hz)</th><th>bias instability</th><th>rate random walk (/s/√Hz)</th></tr>\n";
    for n in &a.noise {
        match &n.terms {
            Some(f) => {
                html += &format!(
                    "<tr><th>{}</th><td>{}</td><td>{}</td><td>{}</td></tr>\n",
                    n.axis,
                    esc(&term_cell(&f.white)),
                    esc(&term_cell(&f.bias_instability)),
                    esc(&term_cell(&f.rate_random_walk)),
                )
            }
            None => {
                html += &format!(
                    "<tr><th>{}</th><td colspan=3>not measurable</td></tr>\n",
                    n.axis
                )
            }
        }
    }
    html += &format!(
        "</table>\n<p>For the configuration:</p><pre>{}</pre>\n<p>For Kalibr / OpenVINS (<a href=\"imu.yaml\">imu.yaml</a>):</p><pre>{}</pre>\n<h2>Plots</h2>\n",
        esc(&a.noise_toml),
        esc(&a.kalibr_yaml)
    );
    let mut written = vec![mpath];
    for (file, caption, r) in &figures {
        match r {
            Ok(()) => {
                html += &format!(
                    "<figure><img src=\"{file}\" alt=\"{}\"><figcaption>{}</figcaption></figure>\n",
                    esc(caption),
                    esc(caption)
                );
                written.push(dir.join(file));
            }
            Err(e) => html += &format!("<p>{}: not drawn ({})</p>\n", esc(caption), esc(e)),
        }
    }
    html += "</body></html>\n";
    let hpath = dir.join("index.html");
    std::fs::write(&hpath, html).map_err(|e| err(&hpath, &e))?;
    written.push(hpath);
    Ok(written)
}
