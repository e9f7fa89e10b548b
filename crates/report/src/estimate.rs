//! The estimate report (`quadstate sim --report DIR`, `quadstate estimate --report DIR`): an
//! estimator run against its truth or reference, as a page of plots in the style of
//! `quadstate assess`'s: estimate and reference per axis, the errors with the filter's own
//! ±3σ, the NEES against its χ² band, each aiding source's NIS, and the reset and gating
//! events.
//!
//! Conventions: the attitude error is the body-frame rotation vector of `q_ref⁻¹ ⊗ q_est`
//! (degrees), the position error world-frame (mm); σ comes from the estimate's published
//! covariance diagonal; the NEES is over attitude and position (6 dof) with that diagonal.

use std::path::{Path, PathBuf};

use nalgebra::Vector3;
use quadstate_frames::from_wxyz;
use quadstate_messages::{aid_source, estimate_flags, AidingStatus, StateEstimate};

use crate::html::{figure, page_end, page_start, row};
use crate::{line_plot, Plot, PlotError, Series, Style};

/// The reference of one estimate: the truth (simulator) or motion capture.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reference {
    pub world_from_body: [f64; 4],
    pub pos_world_m: [f64; 3],
}

/// One estimate with its reference at the same stamp.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Point {
    pub t_s: f64,
    pub estimate: StateEstimate,
    pub reference: Option<Reference>,
}

/// What the page shows.
#[derive(Debug, Clone)]
pub struct RunReport<'a> {
    pub title: &'a str,
    /// What the reference is ("simulator truth", "motion capture").
    pub reference_name: &'a str,
    pub points: &'a [Point],
    /// The filter's aiding status over the run (time, record).
    pub aiding: &'a [(f64, AidingStatus)],
    /// The summary table's rows (figures the caller scored).
    pub summary: Vec<(String, String)>,
}

/// χ²(6) 95 % band of the NEES.
const NEES_BAND_6: (f64, f64) = (1.237, 14.449);
/// At most this many points per series (a 60 s run has 60 000).
const MAX_POINTS: usize = 6000;

fn thin<T: Copy>(v: &[T]) -> Vec<T> {
    let step = v.len().div_ceil(MAX_POINTS).max(1);
    v.iter().step_by(step).copied().collect()
}

struct Errors {
    t: f64,
    att_deg: Vector3<f64>,
    pos_mm: Vector3<f64>,
    att_3sigma_deg: Vector3<f64>,
    pos_3sigma_mm: Vector3<f64>,
    nees: f64,
}

fn errors(p: &Point) -> Option<Errors> {
    let r = p.reference?;
    let e = &p.estimate;
    let att = (from_wxyz(r.world_from_body).inverse() * from_wxyz(e.world_from_body)).scaled_axis();
    let pos = Vector3::from(e.pos_world_m) - Vector3::from(r.pos_world_m);
    let var = |i: usize| e.cov_diag[i].max(1e-30);
    let nees = (0..3)
        .map(|i| att[i] * att[i] / var(i) + pos[i] * pos[i] / var(3 + i))
        .sum();
    Some(Errors {
        t: p.t_s,
        att_deg: att.map(f64::to_degrees),
        pos_mm: pos * 1e3,
        att_3sigma_deg: Vector3::from_fn(|i, _| 3.0 * var(i).sqrt()).map(f64::to_degrees),
        pos_3sigma_mm: Vector3::from_fn(|i, _| 3.0 * var(3 + i).sqrt() * 1e3),
        nees,
    })
}

/// Writes `DIR/index.html` and its PNG plots; returns the page's path.
pub fn write(dir: &Path, r: &RunReport) -> Result<PathBuf, PlotError> {
    std::fs::create_dir_all(dir).map_err(|e| PlotError::Io {
        path: dir.to_path_buf(),
        source: e,
    })?;
    // Times from the run's first estimate (a recording's stamps are CLOCK_MONOTONIC).
    let t0 = r.points.first().map_or(0.0, |p| p.t_s);
    let shifted: Vec<Point> = r
        .points
        .iter()
        .map(|p| Point {
            t_s: p.t_s - t0,
            ..*p
        })
        .collect();
    let aiding: Vec<(f64, AidingStatus)> = r.aiding.iter().map(|(t, a)| (t - t0, *a)).collect();
    let r = &RunReport {
        points: &shifted,
        aiding: &aiding,
        summary: r.summary.clone(),
        ..*r
    };
    let valid: Vec<Point> = thin(
        &r.points
            .iter()
            .copied()
            .filter(|p| p.estimate.is_valid())
            .collect::<Vec<_>>(),
    );
    let mut figures = Vec::new();
    let mut empty = Vec::new();
    let mut plot =
        |file: &str, caption: String, y: &str, series: Vec<Series>| -> Result<(), PlotError> {
            let mut p = Plot::new(&caption, "t (s) from the first estimate", y);
            p.size_px = (1200, 420);
            match line_plot(&dir.join(file), &p, &series) {
                Ok(()) => figures.push((file.to_string(), caption)),
                // Nothing to draw (no valid estimate yet, no reference): said on the page.
                Err(PlotError::Empty { .. }) => empty.push(caption),
                Err(e) => return Err(e),
            }
            Ok(())
        };
    let axes = ["x (roll)", "y (pitch)", "z (yaw)"];
    // Estimate and reference per axis: attitude as Euler angles for reading, position.
    for (k, name) in ["roll", "pitch", "yaw"].iter().enumerate() {
        let euler = |q: [f64; 4]| {
            let (r, p, y) = from_wxyz(q).euler_angles();
            [r, p, y][k].to_degrees()
        };
        let est = valid
            .iter()
            .map(|p| (p.t_s, euler(p.estimate.world_from_body)))
            .collect();
        let refs = valid
            .iter()
            .filter_map(|p| p.reference.map(|r| (p.t_s, euler(r.world_from_body))))
            .collect();
        plot(
            &format!("attitude_{name}.png"),
            format!("{name}: estimate and {}", r.reference_name),
            "deg",
            vec![
                Series::new("estimate", est),
                Series::new(r.reference_name, refs).styled(Style::Reference),
            ],
        )?;
    }
    for (k, name) in ["x", "y", "z"].iter().enumerate() {
        let est = valid
            .iter()
            .map(|p| (p.t_s, p.estimate.pos_world_m[k]))
            .collect();
        let refs = valid
            .iter()
            .filter_map(|p| p.reference.map(|r| (p.t_s, r.pos_world_m[k])))
            .collect();
        plot(
            &format!("position_{name}.png"),
            format!(
                "CoM position {name} (world): estimate and {}",
                r.reference_name
            ),
            "m",
            vec![
                Series::new("estimate", est),
                Series::new(r.reference_name, refs).styled(Style::Reference),
            ],
        )?;
    }
    let errs: Vec<Errors> = valid.iter().filter_map(errors).collect();
    if !errs.is_empty() {
        for k in 0..3 {
            let band = |f: fn(&Errors) -> Vector3<f64>, sign: f64| -> Vec<(f64, f64)> {
                errs.iter().map(|e| (e.t, sign * f(e)[k])).collect()
            };
            plot(
                &format!("attitude_error_{k}.png"),
                format!(
                    "attitude error about body {}, with the filter's ±3σ",
                    axes[k]
                ),
                "deg",
                vec![
                    Series::new("error", errs.iter().map(|e| (e.t, e.att_deg[k])).collect()),
                    Series::new("+3σ", band(|e| e.att_3sigma_deg, 1.0)).styled(Style::Guide),
                    Series::new("−3σ", band(|e| e.att_3sigma_deg, -1.0)).styled(Style::Guide),
                ],
            )?;
            plot(
                &format!("position_error_{k}.png"),
                format!(
                    "position error along world {}, with the filter's ±3σ",
                    ["x", "y", "z"][k]
                ),
                "mm",
                vec![
                    Series::new("error", errs.iter().map(|e| (e.t, e.pos_mm[k])).collect()),
                    Series::new("+3σ", band(|e| e.pos_3sigma_mm, 1.0)).styled(Style::Guide),
                    Series::new("−3σ", band(|e| e.pos_3sigma_mm, -1.0)).styled(Style::Guide),
                ],
            )?;
        }
        let (t0, t1) = (errs[0].t, errs[errs.len() - 1].t);
        plot(
            "nees.png",
            "NEES of attitude and position (6 dof), with the χ²(6) 95 % band".to_string(),
            "NEES",
            vec![
                Series::new("NEES", errs.iter().map(|e| (e.t, e.nees)).collect()),
                Series::new("2.5 %", vec![(t0, NEES_BAND_6.0), (t1, NEES_BAND_6.0)])
                    .styled(Style::Guide),
                Series::new("97.5 %", vec![(t0, NEES_BAND_6.1), (t1, NEES_BAND_6.1)])
                    .styled(Style::Guide),
            ],
        )?;
    }
    let nis: Vec<Series> = (0..aid_source::COUNT)
        .map(|i| {
            Series::new(
                aid_source::NAMES[i],
                r.aiding
                    .iter()
                    .map(|(t, a)| (*t, a.sources[i].nis))
                    .collect(),
            )
        })
        .filter(|s| s.points.iter().any(|p| p.1.is_finite()))
        .collect();
    if !nis.is_empty() {
        plot(
            "nis.png",
            "innovations: each aiding source's last NIS (normalised innovation squared)"
                .to_string(),
            "NIS",
            nis,
        )?;
    }
    let events = |bit: u32, y: f64| -> Vec<(f64, f64)> {
        r.points
            .iter()
            .filter(|p| p.estimate.flags & bit != 0)
            .map(|p| (p.t_s, y))
            .collect()
    };
    let resets = events(estimate_flags::RESET, 2.0);
    let gated = events(estimate_flags::MEAS_REJECTED, 1.0);
    let mut event_series = Vec::new();
    if !resets.is_empty() {
        event_series
            .push(Series::new(format!("reset ({})", resets.len()), resets).styled(Style::Points));
    }
    if !gated.is_empty() {
        event_series.push(
            Series::new(format!("measurement gated ({})", gated.len()), gated)
                .styled(Style::Points),
        );
    }
    if !event_series.is_empty() {
        plot(
            "events.png",
            "events: filter resets (2) and cycles with a gated measurement (1)".to_string(),
            "event",
            event_series,
        )?;
    }
    let mut html = page_start(r.title);
    html += "<h2>Summary</h2><table>\n";
    for (k, v) in &r.summary {
        html += &row(k, v);
    }
    html += "</table>\n<h2>Plots</h2>\n";
    for (file, caption) in &figures {
        html += &figure(file, caption);
    }
    if !empty.is_empty() {
        html += &format!(
            "<p>Nothing to draw (no valid estimate with a reference): {}.</p>\n",
            crate::html::esc(&empty.join("; "))
        );
    }
    html += page_end();
    let index = dir.join("index.html");
    std::fs::write(&index, html).map_err(|e| PlotError::Io {
        path: index.clone(),
        source: e,
    })?;
    Ok(index)
}
