//! `quadstate assess`: the IMU against motion capture.
//!
//! Inputs: a BROAD trial (`--input`, gzip or plain), or an IMU log and a motion-capture log
//! on their own clocks (`--imu`, `--mocap`, schemas in `quadstate_assess::logs`). Output:
//! `--out DIR` with `index.html`, the PNG plots and `metrics.json`. `--shift-reference-s`
//! and `--misalign-deg` inject a known offset / IMU rotation and report how well they are
//! recovered (against the same analysis without them). Exit 2 on an input or argument
//! problem (the message names the file, the line and the problem), 1 if the analysis fails.

use std::path::PathBuf;
use std::time::Instant;

use nalgebra::{Unit, UnitQuaternion, Vector3};
use quadstate_assess::analysis::{analyse, Analysis, Options, Record};

#[derive(clap::Args, Debug, Clone)]
pub struct AssessArgs {
    /// A synchronised IMU + reference CSV (BROAD layout).
    #[arg(long, conflicts_with_all = ["imu", "mocap"])]
    input: Option<PathBuf>,
    /// An IMU log (t_s,gyr_x,gyr_y,gyr_z,acc_x,acc_y,acc_z).
    #[arg(long, requires = "mocap")]
    imu: Option<PathBuf>,
    /// A motion-capture log (t_s,qw,qx,qy,qz,px,py,pz), its own clock.
    #[arg(long, requires = "imu", conflicts_with = "markers")]
    mocap: Option<PathBuf>,
    /// A marker export of the camera system (one row per frame, x y z per marker), with
    /// `--columns`; the marker model and calibration come from `--config`.
    #[arg(long, requires_all = ["imu", "columns"])]
    markers: Option<PathBuf>,
    /// The export's column map (TOML, see `quadstate_mocap_wire::text_export`).
    #[arg(long)]
    columns: Option<PathBuf>,
    /// Configuration with the marker model and the camera calibration (`[mocap]`).
    #[arg(long, default_value = "config/sim.toml")]
    config: PathBuf,
    /// Markers (indices) of the export laid along the world's x axis (e.g. LEDs along a
    /// treadmill): the camera-to-world rotation is found from them in the first frame that sees
    /// them all, instead of the configuration's.
    #[arg(long, value_delimiter = ',')]
    line_markers: Option<Vec<usize>>,
    /// The two markers (indices, front then back) for the two-marker pitch/yaw fallback.
    #[arg(long, value_delimiter = ',')]
    fallback_markers: Option<Vec<usize>>,
    /// An IMU log at rest for the Allan deviation (default: the longest still segment): an
    /// IMU log as `--imu`, or a `quadstate sim --out` log (its IMU samples). Alone (no
    /// `--input`, `--imu`), the noise only: `DIR/noise.toml` holds the estimator's noise keys
    /// read off it, `DIR/imu.yaml` the same for Kalibr, `DIR/metrics.json` every axis's terms.
    #[arg(long = "static")]
    static_log: Option<PathBuf>,
    /// Butterworth low-pass of the IMU before the comparison: cut-off, Hz.
    #[arg(long)]
    lowpass_hz: Option<f64>,
    #[arg(long, default_value_t = 4)]
    lowpass_order: usize,
    /// The offset is searched within ±this, s.
    #[arg(long, default_value_t = 2.0)]
    max_lag_s: f64,
    /// Validation: delay the reference by this, s (recovered offset reported).
    #[arg(long)]
    shift_reference_s: Option<f64>,
    /// Validation: rotate the IMU frame by this many degrees about --misalign-axis.
    #[arg(long)]
    misalign_deg: Option<f64>,
    #[arg(long, default_value = "1,2,3", value_delimiter = ',')]
    misalign_axis: Vec<f64>,
    /// Output directory.
    #[arg(long)]
    out: PathBuf,
}

fn load(a: &AssessArgs) -> Result<Record, String> {
    if let (Some(export), Some(columns), Some(imu)) = (&a.markers, &a.columns, &a.imu) {
        use quadstate_mocap_wire::text_export;
        let config = quadstate_config::Config::load(&a.config).map_err(|e| e.to_string())?;
        let map = text_export::ColumnMap::load(columns).map_err(|e| e.to_string())?;
        let frames = text_export::read(export, &map).map_err(|e| e.to_string())?;
        let mut record = quadstate_assess::logs::read_imu(imu).map_err(|e| e.to_string())?;
        record.name = format!(
            "{} + {}",
            imu.file_name()
                .map(|n| n.to_string_lossy().to_string())
                .unwrap_or_default(),
            export
                .file_name()
                .map(|n| n.to_string_lossy().to_string())
                .unwrap_or_default()
        );
        let model = quadstate_proc_mocap::marker_model(&config);
        let mut calib = quadstate_proc_mocap::calibration(&config);
        if let Some(line) = &a.line_markers {
            let pts = frames
                .iter()
                .find_map(|f| {
                    line.iter()
                        .map(|i| {
                            f.markers_camera_m
                                .get(*i)
                                .copied()
                                .flatten()
                                .map(Vector3::from)
                        })
                        .collect::<Option<Vec<_>>>()
                })
                .ok_or_else(|| {
                    format!(
                        "--line-markers {line:?}: no frame of {} sees them all",
                        export.display()
                    )
                })?;
            let r = quadstate_assess::align::camera_from_line(&pts)
                .ok_or_else(|| "--line-markers: the markers do not define a line".to_string())?;
            let (roll, pitch, yaw) = r.euler_angles();
            eprintln!("assess: camera-to-world from the line markers: roll {roll:.4} pitch {pitch:.4} yaw {yaw:.4} rad");
            calib.world_from_camera = r;
        }
        let fallback = a
            .fallback_markers
            .as_ref()
            .and_then(|v| (v.len() == 2).then(|| (v[0], v[1])));
        let st = quadstate_assess::markers::reference_from_markers(
            &mut record,
            &frames,
            &model,
            &calib,
            config.mocap.max_fit_rms_m,
            fallback,
        );
        eprintln!(
            "assess: markers: {} frames, {} fitted (median residual {:.2} mm), {} two-marker, {} lost",
            st.frames,
            st.fitted,
            st.median_fit_rms_m * 1e3,
            st.two_marker,
            st.lost
        );
        return Ok(record);
    }
    match (&a.input, &a.imu, &a.mocap) {
        (Some(input), _, _) => quadstate_assess::broad::read(input)
            .map(|t| Record::from_trial(&t))
            .map_err(|e| e.to_string()),
        (None, Some(imu), Some(mocap)) => {
            quadstate_assess::logs::read_pair(imu, mocap).map_err(|e| e.to_string())
        }
        _ => Err("give --input, or --imu and --mocap".into()),
    }
}

fn progress(t0: Instant) -> impl FnMut(&str) {
    move |stage: &str| eprintln!("assess: {:6.2} s  {stage}", t0.elapsed().as_secs_f64())
}

/// `--static` alone: the noise of a record at rest, no reference.
fn run_static(a: &AssessArgs, path: &std::path::Path) -> i32 {
    let started = Instant::now();
    if a.shift_reference_s.is_some() || a.misalign_deg.is_some() || a.lowpass_hz.is_some() {
        eprintln!("quadstate assess: --shift-reference-s, --misalign-deg and --lowpass-hz need a reference (--input, or --imu with --mocap or --markers); --static alone reads the noise only");
        return 2;
    }
    let (dt, gyro, accel) = match read_static(path) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("quadstate assess: {e}");
            return 2;
        }
    };
    if let Err(e) = at_rest(&gyro, &accel) {
        eprintln!("quadstate assess: {}: {e}", path.display());
        return 2;
    }
    let segment = format!(
        "{}, {:.1} s at {:.0} Hz",
        path.display(),
        gyro.len() as f64 * dt,
        1.0 / dt
    );
    let noise = quadstate_assess::analysis::static_noise(segment, dt, &gyro, &accel);
    let metrics = quadstate_assess::report::static_metrics(&noise, started.elapsed().as_secs_f64());
    let written = std::fs::create_dir_all(&a.out)
        .and_then(|()| std::fs::write(a.out.join("noise.toml"), &noise.noise_toml))
        .and_then(|()| std::fs::write(a.out.join("imu.yaml"), &noise.kalibr_yaml))
        .and_then(|()| {
            std::fs::write(
                a.out.join("metrics.json"),
                serde_json::to_string_pretty(&metrics).unwrap_or_default(),
            )
        });
    if let Err(e) = written {
        eprintln!("quadstate assess: {}: {e}", a.out.display());
        return 1;
    }
    println!(
        "noise ({}):\n{}",
        noise.segment,
        noise.noise_toml.trim_end()
    );
    println!("written: {}", a.out.join("noise.toml").display());
    0
}

pub fn run(a: &AssessArgs) -> i32 {
    if let (None, None, Some(p)) = (&a.input, &a.imu, &a.static_log) {
        return run_static(a, p);
    }
    let t0 = Instant::now();
    let base = match load(a) {
        Ok(r) => r,
        Err(e) => {
            eprintln!("quadstate assess: {e}");
            return 2;
        }
    };
    let mut o = Options {
        max_lag_s: a.max_lag_s,
        lowpass: a.lowpass_hz.map(|f| (a.lowpass_order, f)),
        ..Options::default()
    };
    if let Some(p) = &a.static_log {
        match read_static(p) {
            Ok(s) => o.static_imu = Some(s),
            Err(e) => {
                eprintln!("quadstate assess: {e}");
                return 2;
            }
        }
    }
    let injected = inject(&base, a);
    let record = injected.as_ref().unwrap_or(&base);
    eprintln!(
        "assess: {} IMU samples, {} reference samples",
        record.imu_t_s.len(),
        record.ref_t_s.len()
    );
    let started = Instant::now();
    let analysis = match analyse(record, &o, &mut progress(t0)) {
        Ok(x) => x,
        Err(e) => {
            eprintln!("quadstate assess: {e}");
            return 1;
        }
    };
    let elapsed = started.elapsed().as_secs_f64();
    let mut metrics = quadstate_assess::report::metrics(&analysis, elapsed);
    if injected.is_some() {
        match analyse(&base, &o, &mut |_| {}) {
            Ok(b) => {
                metrics["injection"] = injection_report(a, &b, &analysis);
            }
            Err(e) => {
                eprintln!("quadstate assess: baseline: {e}");
                return 1;
            }
        }
    }
    let title = format!("IMU assessment: {}", record.name);
    if let Err(e) = quadstate_assess::report::write(&a.out, &title, &analysis, elapsed) {
        eprintln!("quadstate assess: {e}");
        return 1;
    }
    // The metrics with the injection figures (write() wrote them without).
    let _ = std::fs::write(
        a.out.join("metrics.json"),
        serde_json::to_string_pretty(&metrics).unwrap_or_default(),
    );
    print_summary(&analysis, &metrics);
    println!("report: {}", a.out.join("index.html").display());
    0
}

/// Refuses a "static" record that moves: its Allan deviation would read the motion as noise.
/// Moving = a sample's rate above 0.1 rad/s or its specific force off the record's mean by
/// more than 0.5 m/s² (each far beyond an IMU's noise at rest); 1 % of such samples is
/// allowed (a knock on the bench).
fn at_rest(gyro: &[Vector3<f64>], accel: &[Vector3<f64>]) -> Result<(), String> {
    if accel.is_empty() {
        return Err("no samples".into());
    }
    let mean_accel = accel.iter().sum::<Vector3<f64>>() / accel.len() as f64;
    let moving = gyro
        .iter()
        .zip(accel)
        .filter(|(w, f)| w.norm() > 0.1 || (*f - mean_accel).norm() > 0.5)
        .count();
    let share = moving as f64 / accel.len() as f64;
    if share > 0.01 {
        return Err(format!(
            "not at rest: {:.1} % of the samples move (rate above 0.1 rad/s, or specific force 0.5 m/s² off its mean); the Allan deviation needs a record at rest",
            100.0 * share
        ));
    }
    Ok(())
}

/// A static log for the Allan deviation: its longest stretch without a gap in the stamps
/// (the deviation needs evenly spaced samples), with what was left out said.
fn read_static(p: &std::path::Path) -> Result<(f64, Vec<Vector3<f64>>, Vec<Vector3<f64>>), String> {
    let r = if quadstate_scenario::log::is_log(p) {
        imu_of_scenario_log(p)?
    } else {
        quadstate_assess::logs::read_imu(p).map_err(|e| e.to_string())?
    };
    let dt = r.imu_period_s();
    let limit = quadstate_assess::timing::GAP_FACTOR * dt;
    let (mut best, mut start) = ((0, 0), 0);
    for k in 1..=r.imu_t_s.len() {
        if k == r.imu_t_s.len() || r.imu_t_s[k] - r.imu_t_s[k - 1] > limit {
            if k - start > best.1 - best.0 {
                best = (start, k);
            }
            start = k;
        }
    }
    if best.1 - best.0 < r.imu_t_s.len() {
        eprintln!(
            "assess: {}: gaps in the stamps; the Allan deviation uses its longest stretch without one ({} of {} samples)",
            p.display(),
            best.1 - best.0,
            r.imu_t_s.len()
        );
    }
    if r.imu_duplicates > 0 {
        eprintln!(
            "assess: {}: {} repeated stamps dropped",
            p.display(),
            r.imu_duplicates
        );
    }
    Ok((
        dt,
        r.gyro_radps[best.0..best.1].to_vec(),
        r.accel_mps2[best.0..best.1].to_vec(),
    ))
}

/// The IMU samples of a `quadstate sim --out` log, in stamp order (a repeated stamp dropped
/// and counted, as the IMU log reader does).
fn imu_of_scenario_log(p: &std::path::Path) -> Result<Record, String> {
    let mut samples: Vec<quadstate_messages::ImuSample> = quadstate_scenario::log::read(p)
        .map_err(|e| e.to_string())?
        .into_iter()
        .filter_map(|r| match r {
            quadstate_scenario::log::Record::Imu(s) => Some(s),
            _ => None,
        })
        .collect();
    samples.sort_by_key(|s| s.header.stamp_ns);
    let before = samples.len();
    samples.dedup_by_key(|s| s.header.stamp_ns);
    if samples.len() < 2 {
        return Err(format!("{}: fewer than two IMU samples", p.display()));
    }
    Ok(Record {
        name: p.display().to_string(),
        imu_t_s: samples
            .iter()
            .map(|s| s.header.stamp_ns as f64 * 1e-9)
            .collect(),
        gyro_radps: samples
            .iter()
            .map(|s| Vector3::from(s.gyro_radps))
            .collect(),
        accel_mps2: samples
            .iter()
            .map(|s| Vector3::from(s.accel_mps2))
            .collect(),
        imu_duplicates: before - samples.len(),
        ..Record::default()
    })
}

fn misalignment(a: &AssessArgs) -> Option<UnitQuaternion<f64>> {
    let deg = a.misalign_deg?;
    let v = Vector3::new(
        a.misalign_axis.first().copied().unwrap_or(1.0),
        a.misalign_axis.get(1).copied().unwrap_or(0.0),
        a.misalign_axis.get(2).copied().unwrap_or(0.0),
    );
    Some(UnitQuaternion::from_axis_angle(
        &Unit::new_normalize(v),
        deg.to_radians(),
    ))
}

fn inject(r: &Record, a: &AssessArgs) -> Option<Record> {
    if a.shift_reference_s.is_none() && a.misalign_deg.is_none() {
        return None;
    }
    let mut x = r.clone();
    if let Some(s) = a.shift_reference_s {
        x.ref_t_s.iter_mut().for_each(|t| *t += s);
    }
    if let Some(m) = misalignment(a) {
        // The IMU turned by m in the body: it reads m⁻¹ of what it read.
        let inv = m.inverse();
        x.gyro_radps.iter_mut().for_each(|w| *w = inv * *w);
        x.accel_mps2.iter_mut().for_each(|f| *f = inv * *f);
    }
    Some(x)
}

fn injection_report(a: &AssessArgs, base: &Analysis, with: &Analysis) -> serde_json::Value {
    let shift = a.shift_reference_s.unwrap_or(0.0);
    let recovered_shift = with.time_offset_s - base.time_offset_s;
    let m = misalignment(a).unwrap_or_else(UnitQuaternion::identity);
    // Expected: body_from_imu' = body_from_imu · m.
    let expected = base.body_from_imu * m;
    serde_json::json!({
        "shift_reference_s": shift,
        "recovered_shift_s": recovered_shift,
        "shift_error_ms": (recovered_shift - shift) * 1e3,
        "misalign_deg": a.misalign_deg.unwrap_or(0.0),
        "recovered_misalign_deg": (base.body_from_imu.inverse() * with.body_from_imu).angle().to_degrees(),
        "rotation_error_deg": with.body_from_imu.angle_to(&expected).to_degrees(),
    })
}

fn print_summary(a: &Analysis, m: &serde_json::Value) {
    println!(
        "time offset {:.4} s (correlation {:.3}), clock drift {}",
        a.time_offset_s,
        a.offset_correlation,
        a.clock_drift_ppm
            .map_or("—".into(), |d| format!("{d:.1} ppm"))
    );
    let q = a.body_from_imu;
    println!(
        "IMU → body {:.5} {:.5} {:.5} {:.5} (w x y z), misalignment {:.3}°",
        q.w, q.i, q.j, q.k, a.misalignment_deg
    );
    for (who, e) in [
        ("gyro integration", &a.gyro_error),
        ("estimator", &a.estimator_error),
    ] {
        println!(
            "{who:<17} attitude error RMSE {:.3}° (inclination {:.3}°, heading {:.3}°); body x/y/z {:.3}° {:.3}° {:.3}°, y drift {:.3}°/min",
            e.total.rmse, e.inclination.rmse, e.heading.rmse, e.body[0].rmse, e.body[1].rmse, e.body[2].rmse, e.body[1].drift_deg_per_min
        );
    }
    for d in &a.diagnosis {
        println!("diagnosis: {} ({})", d.text(), d.code());
    }
    println!("noise ({}):\n{}", a.static_segment, a.noise_toml.trim_end());
    if let Some(i) = m.get("injection") {
        println!("injection: {i}");
    }
    println!(
        "{} samples in {:.2} s: {:.0} samples/s",
        a.samples,
        m["analysis_s"].as_f64().unwrap_or(0.0),
        m["samples_per_s"].as_f64().unwrap_or(0.0)
    );
}
