//! `quadstate sim --scenario NAME`: a named scenario offline, scored against its truth.

use std::path::Path;

use quadstate_ekf::orientation::OrientationOptions;
use quadstate_messages::estimate_flags;
use quadstate_rt::exit_code;
use quadstate_scenario::log::{LogWriter, Record};
use quadstate_scenario::Scenario;

/// Writes `text` to `path` when one is given; reports a failure on stderr.
fn write_file(path: Option<&Path>, text: &str, tool: &str) -> bool {
    let Some(path) = path else { return true };
    match std::fs::write(path, text) {
        Ok(()) => true,
        Err(e) => {
            eprintln!("quadstate {tool}: cannot write {}: {e}", path.display());
            false
        }
    }
}

/// What `estimate` prints and writes of a run: the metrics JSON on stdout and to
/// `--metrics`, the estimates as CSV to `--out`; false once a file could not be written.
fn emit_estimate(
    json: &serde_json::Value,
    estimates_csv_text: impl FnOnce() -> String,
    out: Option<&Path>,
    metrics: Option<&Path>,
) -> bool {
    let report_text = serde_json::to_string_pretty(json).unwrap_or_default();
    println!("{report_text}");
    if out.is_some() && !write_file(out, &estimates_csv_text(), "estimate") {
        return false;
    }
    write_file(metrics, &report_text, "estimate")
}

use quadstate_scenario::effects::Effect;
use quadstate_scenario::stats::ErrorStats as Rms;

/// What `quadstate sim --scenario` runs.
pub struct ScenarioRun<'a> {
    pub name: &'a str,
    pub config: &'a Path,
    pub seed: Option<u64>,
    pub duration: Option<f64>,
    /// Effects of a robot that is not the filter's model, on top of the scenario
    /// (`quadstate_scenario::effects`), by name.
    pub effects: &'a [String],
    /// What the gait controller acts on.
    pub controller_feedback: quadstate_scenario::ControllerFeedback,
    pub metrics: Option<&'a Path>,
    pub out: Option<&'a Path>,
    pub report: Option<&'a Path>,
}

pub fn run_scenario(args: &ScenarioRun<'_>) -> i32 {
    let ScenarioRun {
        name,
        config,
        seed,
        duration,
        effects,
        controller_feedback,
        metrics,
        out,
        report,
    } = *args;
    let feedback = controller_feedback;
    let Some(scenario) = Scenario::from_name(name) else {
        let known: Vec<&str> = Scenario::ALL.iter().map(|s| s.name()).collect();
        eprintln!("quadstate sim: unknown scenario {name:?}; known: {known:?}");
        return exit_code::CONFIG;
    };
    let mut applied = Vec::with_capacity(effects.len());
    for e in effects {
        match Effect::from_name(e) {
            Some(effect) => applied.push(effect),
            None => {
                let known: Vec<&str> = Effect::ALL.iter().map(|e| e.name()).collect();
                eprintln!("quadstate sim: unknown effect {e:?}; known: {known:?}");
                return exit_code::CONFIG;
            }
        }
    }
    let base = match quadstate_config::Config::load(config) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("quadstate sim: {e}");
            return exit_code::CONFIG;
        }
    };
    let mut cfg = scenario.configure(&base);
    for effect in &applied {
        effect.apply(&mut cfg);
    }
    if let Some(s) = seed {
        cfg.scenario.seed = s;
    }
    let duration_s = duration.unwrap_or(scenario.duration_s());
    if !(duration_s.is_finite() && duration_s > 0.0) {
        eprintln!("quadstate sim: --duration must be positive, got {duration_s}");
        return exit_code::CONFIG;
    }
    let (mut pitch, mut height, mut pos) = (Rms::default(), Rms::default(), Rms::default());
    // (stamp, CoM height error mm) of every scored sample, for the drift.
    let mut height_series: Vec<(u64, f64)> = Vec::new();
    // CoM apex of each flight (both pairs off the ground, vertical speed crossing zero).
    let (mut apex_sum, mut apexes, mut prev_vz) = (0.0f64, 0u64, 0.0f64);
    let (mut speed_sum, mut speed_n) = (0.0f64, 0u64);
    // `--out RUN.mcap`: the recording format of `quadstate record` (what `estimate` replays
    // and compares, what Foxglove opens); any other name: the CSV log.
    let is_mcap_name = |p: &&Path| p.extension().is_some_and(|x| x == "mcap");
    let mut recording = out.filter(is_mcap_name).map(|path| {
        let mut about = std::collections::BTreeMap::new();
        about.insert("namespace".to_string(), "offline".to_string());
        about.insert("scenario".to_string(), scenario.name().to_string());
        about.insert("seed".to_string(), cfg.scenario.seed.to_string());
        about.insert(
            "config".to_string(),
            toml::to_string(&cfg).unwrap_or_default(),
        );
        about.insert(
            "times".to_string(),
            "simulated time, ns; log_time = publish_time = the sample's sent_ns".to_string(),
        );
        quadstate_recording::RecordingWriter::new(
            quadstate_recording::RecordingOptions::single_file(
                path,
                vec![("quadstate".to_string(), about)],
            ),
            0,
        )
    });
    let mut estimate_seq = 0u64;
    let out = out.filter(|p| !is_mcap_name(p));
    let mut writer = match out.map(std::fs::File::create).transpose() {
        Ok(file) => match file
            .map(|f| LogWriter::new(f, scenario.name(), cfg.scenario.seed))
            .transpose()
        {
            Ok(w) => w,
            Err(e) => {
                eprintln!("quadstate sim: cannot write the log: {e}");
                return 1;
            }
        },
        Err(e) => {
            eprintln!("quadstate sim: cannot create the log: {e}");
            return 1;
        }
    };
    let mut write_failed = None;
    let started = std::time::Instant::now();
    let mut points: Vec<quadstate_report::estimate::Point> = Vec::new();
    let mut aiding: Vec<(f64, quadstate_messages::AidingStatus)> = Vec::new();
    // One run's NEES against the χ²(3) band, from the first valid estimate on.
    let mut in_band = quadstate_scenario::consistency::InBand::default();
    // Stance feet the filter stopped trusting (`stance_model = "foot_position"`).
    let mut feet_distrusted = 0u64;
    // The thesis's planar model on the same samples, fed as they come.
    let mut planar = quadstate_scenario::planar::PlanarStream::new(&cfg.estimator);
    // The NEES is judged after the filter's first two seconds (its start-up transient), as
    // the Monte-Carlo's `skip_s`.
    let mut first_filter_ns: Option<u64> = None;
    let mut last_filter_slips = 0u64;
    // The motion-capture frame's tilt the estimator fitted, at the run's end (deg), and the
    // footholds it was fitted on.
    let mut mocap_tilt = (0.0f64, 0u64, 0u64);
    let summary = quadstate_scenario::run_with(scenario, &cfg, duration_s, feedback, |s| {
        if let Some(m) = s.mocap {
            planar.offer(&Record::Mocap(m));
        }
        planar.offer(&Record::Legs(s.legs));
        planar.offer(&Record::Imu(s.imu));
        planar.offer(&Record::Truth(s.truth));
        if report.is_some() {
            let t_s = s.truth.header.stamp_ns as f64 * 1e-9;
            if let Some(e) = s.estimate {
                points.push(quadstate_report::estimate::Point {
                    t_s,
                    estimate: e,
                    reference: Some(quadstate_report::estimate::Reference {
                        world_from_body: s.truth.world_from_body,
                        pos_world_m: s.truth.pos_world_m,
                    }),
                });
            }
            if s.truth.header.stamp_ns % 100_000_000 == 0 {
                aiding.push((t_s, s.estimator.aiding_status(s.truth.header.stamp_ns)));
            }
        }
        if let Some(w) = recording.as_mut() {
            use quadstate_recording::{Captured, Payload};
            let mut payloads = Vec::with_capacity(5);
            if let Some(m) = s.mocap {
                payloads.push(Payload::Mocap(m));
            }
            payloads.push(Payload::Legs(s.legs));
            payloads.push(Payload::Imu(s.imu));
            if let Some(mut e) = s.estimate {
                // Numbered as a publisher numbers them: how a replay tells runs apart.
                estimate_seq += 1;
                e.header.seq = estimate_seq;
                e.header.sent_ns = s.imu.header.sent_ns;
                payloads.push(Payload::Estimate(e));
            }
            payloads.push(Payload::Truth(s.truth));
            for payload in payloads {
                let t = payload.header().sent_ns;
                let c = Captured { rx_ns: t, payload };
                if let Err(e) = w
                    .write(&c, t)
                    .and_then(|()| w.tick(t, &quadstate_recording::Losses::default))
                {
                    write_failed.get_or_insert(std::io::Error::other(e.to_string()));
                }
            }
        }
        if let Some(w) = writer.as_mut() {
            // In delivery order: what the estimator takes before the IMU sample of this step.
            let mut step_records = Vec::with_capacity(4);
            if let Some(m) = s.mocap {
                step_records.push(Record::Mocap(m));
            }
            step_records.push(Record::Legs(s.legs));
            step_records.push(Record::Imu(s.imu));
            step_records.push(Record::Truth(s.truth));
            for r in &step_records {
                if let Err(e) = w.write(r) {
                    write_failed.get_or_insert(e);
                }
            }
        }
        let vz = s.truth.vel_world_mps[2];
        if prev_vz > 0.0 && vz <= 0.0 && s.truth.contact == [0, 0] {
            apex_sum += s.truth.pos_world_m[2];
            apexes += 1;
        }
        prev_vz = vz;
        if matches!(
            s.gait_mode,
            quadstate_gait::Mode::Bound | quadstate_gait::Mode::Pronk
        ) {
            speed_sum += s.truth.vel_world_mps[0];
            speed_n += 1;
        }
        let fit = s.estimator.mocap_frame_fit();
        mocap_tilt = (
            (fit.world_from_mocap * nalgebra::Vector3::z())
                .angle(&nalgebra::Vector3::z())
                .to_degrees(),
            fit.footholds,
            fit.patches,
        );
        let Some(e) = s.estimate.filter(|e| e.flags & estimate_flags::VALID != 0) else {
            return;
        };
        if let Some(f) = s.filter {
            // Counted across the filter's restarts (each starts its count at zero).
            feet_distrusted += f.feet.slips.saturating_sub(last_filter_slips);
            last_filter_slips = f.feet.slips;
            let t0 = *first_filter_ns.get_or_insert(s.truth.header.stamp_ns);
            if s.truth.header.stamp_ns >= t0 + 2_000_000_000 {
                if let Some(n) = quadstate_scenario::consistency::step_nees(f, &s.truth) {
                    in_band.add(&n);
                }
            }
        } else {
            last_filter_slips = 0;
        }
        let q_t = quadstate_sim::rotation::from_wxyz(s.truth.world_from_body);
        let q_e = quadstate_sim::rotation::from_wxyz(e.world_from_body);
        pitch.add((q_t.inverse() * q_e).scaled_axis().y.to_degrees());
        height.add((e.pos_world_m[2] - s.truth.pos_world_m[2]) * 1e3);
        height_series.push((
            s.truth.header.stamp_ns,
            (e.pos_world_m[2] - s.truth.pos_world_m[2]) * 1e3,
        ));
        let d =
            nalgebra::Vector3::from(e.pos_world_m) - nalgebra::Vector3::from(s.truth.pos_world_m);
        pos.add(d.norm() * 1e3);
    });
    let wall_s = started.elapsed().as_secs_f64();
    if let Some(mut w) = recording {
        if let Err(e) = w.close(&quadstate_recording::Losses::default()) {
            write_failed.get_or_insert(std::io::Error::other(e.to_string()));
        }
    }
    if let Some(w) = writer {
        if let Err(e) = w.finish() {
            write_failed.get_or_insert(e);
        }
    }
    if let Some(e) = write_failed {
        eprintln!("quadstate sim: writing the log failed: {e}");
        return 1;
    }
    let planar = planar.finish();
    let [att_in, pos_in, vel_in] = in_band.fractions();
    let [att_mean, pos_mean, vel_mean] = in_band.means();
    let json = serde_json::json!({
        "scenario": scenario.name(),
        "controller_feedback": match feedback {
            quadstate_scenario::ControllerFeedback::Estimate => "estimate",
            quadstate_scenario::ControllerFeedback::Truth => "truth",
        },
        "seed": cfg.scenario.seed,
        "duration_s": duration_s,
        "strides": summary.strides,
        "mean_apex_m": apex_sum / apexes.max(1) as f64,
        "mean_speed_mps": speed_sum / speed_n.max(1) as f64,
        "falls": summary.falls,
        "slip_events": summary.slip_events,
        "false_contacts": summary.false_contacts,
        "missed_contacts": summary.missed_contacts,
        "feet_distrusted": feet_distrusted,
        "mocap_tilt": {
            "fitted_deg": mocap_tilt.0, "footholds": mocap_tilt.1, "patches": mocap_tilt.2,
        },
        "nees_in_band_fraction": {
            "attitude": att_in, "position": pos_in, "velocity": vel_in,
        },
        "mean_nees": {
            "attitude": att_mean, "position": pos_mean, "velocity": vel_mean,
        },
        "planar": planar.map(|p| serde_json::json!({
            "pitch_rmse_deg": p.pitch_rmse_deg,
            "height_rmse_mm": p.height_rmse_mm,
            "resets": p.resets,
        })),
        "pitch_rmse_deg": pitch.rms(),
        "pitch_mae_deg": pitch.mae(),
        "height_rmse_mm": height.rms(),
        "height_mae_mm": height.mae(),
        "height_drift_mm": height_drift_mm(&height_series),
        "pos_rmse_mm": pos.rms(),
        "scored_samples": pitch.count(),
        "steps_per_s": summary.steps as f64 / wall_s,
    });
    let text = serde_json::to_string_pretty(&json).unwrap_or_default();
    println!("{text}");
    if !write_file(metrics, &text, "sim") {
        return 1;
    }
    if let Some(dir) = report {
        let title = format!(
            "quadstate sim --scenario {} (seed {})",
            scenario.name(),
            cfg.scenario.seed
        );
        if !write_report(
            dir,
            &title,
            "simulator truth",
            &points,
            &aiding,
            &json,
            "sim",
        ) {
            return 1;
        }
    }
    exit_code::OK
}

/// The CoM height error's drift over a run: the mean over its last second of scored samples
/// minus the mean over its first (0 for a run shorter than two seconds of them).
fn height_drift_mm(series: &[(u64, f64)]) -> f64 {
    const SECOND_NS: u64 = 1_000_000_000;
    let (Some(&(first, _)), Some(&(last, _))) = (series.first(), series.last()) else {
        return 0.0;
    };
    if last - first < 2 * SECOND_NS {
        return 0.0;
    }
    let mean = |keep: &dyn Fn(u64) -> bool| {
        let (sum, n) = series
            .iter()
            .filter(|(t, _)| keep(*t))
            .fold((0.0, 0u64), |(s, n), (_, e)| (s + e, n + 1));
        sum / n.max(1) as f64
    };
    mean(&|t| t > last - SECOND_NS) - mean(&|t| t < first + SECOND_NS)
}

/// The estimate report of a run (`--report DIR`), its summary from the run's metrics.
fn write_report(
    dir: &Path,
    title: &str,
    reference_name: &str,
    points: &[quadstate_report::estimate::Point],
    aiding: &[(f64, quadstate_messages::AidingStatus)],
    metrics: &serde_json::Value,
    tool: &str,
) -> bool {
    // Every scalar figure of the run's metrics, as the summary table.
    let summary = metrics
        .as_object()
        .map(|m| {
            m.iter()
                .filter_map(|(k, v)| match v {
                    serde_json::Value::Number(n) => n.as_f64().map(|x| {
                        (
                            k.clone(),
                            if x.fract() == 0.0 && x.abs() < 1e15 {
                                format!("{x:.0}")
                            } else {
                                format!("{x:.4}")
                            },
                        )
                    }),
                    serde_json::Value::String(t) => Some((k.clone(), t.clone())),
                    serde_json::Value::Bool(b) => Some((k.clone(), b.to_string())),
                    _ => None,
                })
                .collect()
        })
        .unwrap_or_default();
    let r = quadstate_report::estimate::RunReport {
        title,
        reference_name,
        points,
        aiding,
        summary,
    };
    match quadstate_report::estimate::write(dir, &r) {
        Ok(index) => {
            eprintln!("quadstate {tool}: report in {}", index.display());
            true
        }
        Err(e) => {
            eprintln!("quadstate {tool}: the report failed: {e}");
            false
        }
    }
}

/// `quadstate estimate --input TRIAL`: the 6D orientation estimate of a BROAD trial, scored
/// with the benchmark's metric.
pub fn estimate(
    input: &Path,
    config_given: Option<&Path>,
    mag: bool,
    smooth: bool,
    out: Option<&Path>,
    metrics: Option<&Path>,
    report: Option<&Path>,
) -> i32 {
    use quadstate_assess::broad;
    let config = config_given.unwrap_or(Path::new("config/sim.toml"));
    if input.is_dir() || is_mcap(input) {
        return estimate_recording(input, config_given, out, metrics, report);
    }
    if quadstate_scenario::log::is_log(input) {
        return estimate_log(input, config, smooth, out, metrics, report);
    }
    if report.is_some() {
        eprintln!("quadstate estimate: --report is for recordings and scenario logs (a BROAD trial's orientation is scored, not reported)");
        return exit_code::CONFIG;
    }
    let trial = match broad::read(input) {
        Ok(t) => t,
        Err(e) => {
            eprintln!("quadstate estimate: {e}");
            return exit_code::CONFIG;
        }
    };
    let options = if mag {
        OrientationOptions::nine_d()
    } else {
        OrientationOptions::default()
    };
    let started = std::time::Instant::now();
    let est = match broad::estimate(&trial, &options) {
        Ok(est) => est,
        Err(e) => {
            eprintln!("quadstate estimate: {}: {e}", input.display());
            return exit_code::CONFIG;
        }
    };
    let wall_s = started.elapsed().as_secs_f64();
    let s = broad::score(&trial, &est);
    let mut json = serde_json::json!({
        "input": input.display().to_string(),
        "samples": trial.len(),
        "scored_samples": s.samples,
        "inclination_rmse_deg": s.inclination_rmse_deg,
        "heading_rmse_deg": s.heading_rmse_deg,
        "total_rmse_deg": s.total_rmse_deg,
        "samples_per_s": trial.len() as f64 / wall_s,
        "mode": if mag { "9D (gyro + accelerometer + magnetometer heading)" } else { "6D (gyro + accelerometer)" },
    });
    if smooth {
        let t0 = std::time::Instant::now();
        let sm = match broad::smooth(&trial, &options) {
            Ok(sm) => sm,
            Err(e) => {
                eprintln!("quadstate estimate: {}: {e}", input.display());
                return exit_code::CONFIG;
            }
        };
        let seconds = t0.elapsed().as_secs_f64();
        let ss = broad::score(&trial, &sm);
        json["rts"] = serde_json::json!({
            "inclination_rmse_deg": ss.inclination_rmse_deg,
            "heading_rmse_deg": ss.heading_rmse_deg,
            "total_rmse_deg": ss.total_rmse_deg,
            "seconds": seconds,
            "note": "offline Rauch-Tung-Striebel smoother over the same forward pass: every sample's estimate uses the whole recording, so it is not comparable with a causal filter's score",
        });
    }
    let report = serde_json::to_string_pretty(&json).unwrap_or_default();
    println!("{report}");
    if let Some(path) = out {
        let mut text = String::from("t_s,qw,qx,qy,qz\n");
        for (t, q) in trial.t_s.iter().zip(&est) {
            text += &format!("{t},{},{},{},{}\n", q.w, q.i, q.j, q.k);
        }
        if !write_file(Some(path), &text, "estimate") {
            return 1;
        }
    }
    if !write_file(metrics, &report, "estimate") {
        return 1;
    }
    exit_code::OK
}

/// Scores of an estimate stream against the truth of a log.
#[derive(Default)]
struct LogScores {
    roll: Rms,
    pitch: Rms,
    yaw: Rms,
    pos: Rms,
    height: Rms,
    nees_sum: f64,
    nees_n: u64,
}

/// `quadstate estimate --input LOG`: the estimator replayed on a scenario log.
/// Pitch, height and position RMSE of a sequence of states against the truth at the same
/// stamps (after `skip` samples).
fn score_states(
    t_ns: &[u64],
    states: &[quadstate_ekf::NominalState],
    truth: &std::collections::HashMap<u64, quadstate_messages::SimTruth>,
    skip: usize,
) -> (f64, f64, f64) {
    let (mut p, mut h, mut d, mut n) = (0.0, 0.0, 0.0, 0.0);
    for (t, x) in t_ns.iter().zip(states).skip(skip) {
        let Some(tr) = truth.get(t) else { continue };
        let q = quadstate_sim::rotation::from_wxyz(tr.world_from_body);
        let e = (q.inverse() * x.world_from_body).scaled_axis();
        let dp = x.pos_world_m - nalgebra::Vector3::from(tr.pos_world_m);
        p += e.y.to_degrees().powi(2);
        h += (dp.z * 1e3).powi(2);
        d += (dp.norm() * 1e3).powi(2);
        n += 1.0;
    }
    ((p / n).sqrt(), (h / n).sqrt(), (d / n).sqrt())
}

fn estimate_log(
    input: &Path,
    config: &Path,
    smooth: bool,
    out: Option<&Path>,
    metrics: Option<&Path>,
    report: Option<&Path>,
) -> i32 {
    let cfg = match quadstate_config::Config::load(config) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("quadstate estimate: {e}");
            return exit_code::CONFIG;
        }
    };
    let records = match quadstate_scenario::log::read(input) {
        Ok(r) => r,
        Err(e) => {
            eprintln!("quadstate estimate: {e}");
            return exit_code::CONFIG;
        }
    };
    let mut estimator = quadstate_proc_estimator::Estimator::new(cfg.estimator.clone());
    let mut truths: std::collections::VecDeque<quadstate_messages::SimTruth> =
        std::collections::VecDeque::new();
    let mut pending: std::collections::VecDeque<quadstate_messages::StateEstimate> =
        std::collections::VecDeque::new();
    let mut estimates = Vec::new();
    let mut scores = LogScores::default();
    let mut imu_samples = 0u64;
    let mut smoothed: Vec<quadstate_messages::StateEstimate> = Vec::new();
    let mut smoothing_s = 0.0;
    let mut log_aiding: Vec<(f64, quadstate_messages::AidingStatus)> = Vec::new();
    let started = std::time::Instant::now();
    let score = |e: &quadstate_messages::StateEstimate,
                 t: &quadstate_messages::SimTruth,
                 sc: &mut LogScores| {
        let q_t = quadstate_sim::rotation::from_wxyz(t.world_from_body);
        let q_e = quadstate_sim::rotation::from_wxyz(e.world_from_body);
        let err = (q_t.inverse() * q_e).scaled_axis();
        sc.roll.add(err.x.to_degrees());
        sc.pitch.add(err.y.to_degrees());
        sc.yaw.add(err.z.to_degrees());
        let d = nalgebra::Vector3::from(e.pos_world_m) - nalgebra::Vector3::from(t.pos_world_m);
        sc.pos.add(d.norm() * 1e3);
        sc.height.add(d.z * 1e3);
        // NEES of attitude and position with the published (diagonal) covariance.
        let mut nees = 0.0;
        for i in 0..3 {
            nees += err[i] * err[i] / e.cov_diag[i].max(1e-30);
            nees += d[i] * d[i] / e.cov_diag[3 + i].max(1e-30);
        }
        sc.nees_sum += nees;
        sc.nees_n += 1;
    };
    for r in &records {
        match r {
            Record::Mocap(m) => estimator.offer_mocap(*m),
            Record::Legs(l) => estimator.offer_legs(*l),
            Record::Imu(s) => {
                imu_samples += 1;
                if report.is_some() && s.header.stamp_ns % 100_000_000 < 1_000_000 {
                    log_aiding.push((
                        s.header.stamp_ns as f64 * 1e-9,
                        estimator.aiding_status(s.header.stamp_ns),
                    ));
                }
                if let Some(e) = estimator.step(s) {
                    estimates.push(e);
                    if e.flags & estimate_flags::VALID != 0 {
                        pending.push_back(e);
                    }
                }
                let t_sm = std::time::Instant::now();
                if let Some(sm) = estimator.smooth_lagged() {
                    smoothed.push(sm);
                }
                smoothing_s += t_sm.elapsed().as_secs_f64();
            }
            Record::Truth(t) => {
                truths.push_back(*t);
                if truths.len() > 8 {
                    truths.pop_front();
                }
            }
        }
        while let Some(e) = pending.front().copied() {
            let Some(t) = truths
                .iter()
                .find(|t| t.header.stamp_ns.abs_diff(e.header.stamp_ns) < 600_000)
                .copied()
            else {
                if truths
                    .back()
                    .is_some_and(|t| t.header.stamp_ns > e.header.stamp_ns + 600_000)
                {
                    pending.pop_front();
                    continue;
                }
                break;
            };
            pending.pop_front();
            score(&e, &t, &mut scores);
        }
    }
    let wall_s = started.elapsed().as_secs_f64();
    let mut json = serde_json::json!({
        "input": input.display().to_string(),
        "imu_samples": imu_samples,
        "scored_samples": scores.pitch.count(),
        "pitch_rmse_deg": scores.pitch.rms(),
        "roll_rmse_deg": scores.roll.rms(),
        "yaw_rmse_deg": scores.yaw.rms(),
        "pos_rmse_mm": scores.pos.rms(),
        "height_rmse_mm": scores.height.rms(),
        "pitch_mae_deg": scores.pitch.mae(),
        "height_mae_mm": scores.height.mae(),
        "nees_mean": scores.nees_sum / scores.nees_n.max(1) as f64,
        "nees_note": "attitude and position (6 dof) with the diagonal of the published covariance",
        // The one pass; the fixed-lag smoother is timed apart.
        "samples_per_s": imu_samples as f64 / (wall_s - smoothing_s).max(1e-9),
        "samples_per_s_with_fixed_lag": imu_samples as f64 / wall_s.max(1e-9),
    });
    // The fixed-lag smoothed stream (what `estimate/smoothed` carries), scored the same way.
    {
        let mut truth_by_ms: std::collections::HashMap<u64, quadstate_messages::SimTruth> =
            std::collections::HashMap::new();
        for r in &records {
            if let Record::Truth(t) = r {
                truth_by_ms.insert((t.header.stamp_ns + 500_000) / 1_000_000, *t);
            }
        }
        let one_pass_by_ms: std::collections::HashMap<u64, &quadstate_messages::StateEstimate> =
            estimates
                .iter()
                .filter(|e| e.flags & estimate_flags::VALID != 0)
                .map(|e| ((e.header.stamp_ns + 500_000) / 1_000_000, e))
                .collect();
        // The one pass scored at the same instants, for a like-for-like comparison.
        let (mut fl, mut op) = (LogScores::default(), LogScores::default());
        for e in &smoothed {
            let ms = (e.header.stamp_ns + 500_000) / 1_000_000;
            if let (Some(t), Some(o)) = (truth_by_ms.get(&ms), one_pass_by_ms.get(&ms)) {
                score(e, t, &mut fl);
                score(o, t, &mut op);
            }
        }
        json["fixed_lag"] = serde_json::json!({
            "lag_ms": cfg.estimator.fixed_lag_ms,
            "every_ms": cfg.estimator.fixed_lag_every_ms,
            "estimates": smoothed.len(),
            "pitch_rmse_deg": fl.pitch.rms(),
            "height_rmse_mm": fl.height.rms(),
            "pos_rmse_mm": fl.pos.rms(),
            "one_pass_at_same_stamps": {
                "pitch_rmse_deg": op.pitch.rms(),
                "height_rmse_mm": op.height.rms(),
                "pos_rmse_mm": op.pos.rms(),
            },
            "seconds": smoothing_s,
        });
    }
    // The thesis's planar model on the same log, beside the 3D filter (issue 3).
    if let Some(p) = quadstate_scenario::planar::run(&records, &cfg.estimator) {
        json["planar"] = serde_json::json!({
            "note": "the estimator with estimator.model = \"planar\": the thesis's planar bounding model ([estimator.planar]), started from the 3D filter's first valid estimate; motion capture fused on arrival with its age (against the state carried back along its rates) and its own covariance; scored with the 3D filter's metrics",
            "pitch_rmse_deg": p.pitch_rmse_deg,
            "height_rmse_mm": p.height_rmse_mm,
            "x_rmse_mm": p.x_rmse_mm,
            "scored_samples": p.scored_samples,
            "resets": p.resets,
        });
    }
    if smooth {
        let t0 = std::time::Instant::now();
        let run = quadstate_scenario::smooth::rts(&records, &cfg.estimator);
        let smooth_s = t0.elapsed().as_secs_f64();
        let truth: std::collections::HashMap<u64, quadstate_messages::SimTruth> = records
            .iter()
            .filter_map(|r| match r {
                Record::Truth(t) => Some((t.header.stamp_ns, *t)),
                _ => None,
            })
            .collect();
        // Skip the first second of the smoother's run (the alignment's hand-over).
        let (fp, fh, fd) = score_states(&run.t_ns, &run.forward, &truth, 1000);
        let (sp, sh, sd) = score_states(&run.t_ns, &run.smoothed, &truth, 1000);
        json["rts"] = serde_json::json!({
            "forward_pitch_rmse_deg": fp, "forward_height_rmse_mm": fh, "forward_pos_rmse_mm": fd,
            "smoothed_pitch_rmse_deg": sp, "smoothed_height_rmse_mm": sh, "smoothed_pos_rmse_mm": sd,
            "pitch_improvement": fp / sp, "height_improvement": fh / sh,
            "samples": run.t_ns.len(), "seconds": smooth_s,
            "note": "forward = the smoother's own forward pass (every frame fused at its capture step); smoothed = RTS over it",
        });
    }
    if !emit_estimate(&json, || estimates_csv(&estimates), out, metrics) {
        return 1;
    }
    if let Some(dir) = report {
        let truth: std::collections::HashMap<u64, quadstate_messages::SimTruth> = records
            .iter()
            .filter_map(|r| match r {
                Record::Truth(t) => Some((t.header.stamp_ns, *t)),
                _ => None,
            })
            .collect();
        let points = points_with_truth(&estimates, &truth);
        let title = format!("quadstate estimate --input {}", input.display());
        if !write_report(
            dir,
            &title,
            "simulator truth",
            &points,
            &log_aiding,
            &json,
            "estimate",
        ) {
            return 1;
        }
    }
    exit_code::OK
}

/// Estimates with the truth nearest their stamp (within 0.6 ms: the simulator's truth and
/// the IMU's samples are stamped on their own ticks).
fn points_with_truth(
    estimates: &[quadstate_messages::StateEstimate],
    truth: &std::collections::HashMap<u64, quadstate_messages::SimTruth>,
) -> Vec<quadstate_report::estimate::Point> {
    let mut sorted: Vec<&quadstate_messages::SimTruth> = truth.values().collect();
    sorted.sort_by_key(|t| t.header.stamp_ns);
    estimates
        .iter()
        .map(|e| {
            let at = sorted.partition_point(|t| t.header.stamp_ns < e.header.stamp_ns);
            let nearest = [at.checked_sub(1), Some(at)]
                .into_iter()
                .flatten()
                .filter_map(|i| sorted.get(i))
                .min_by_key(|t| t.header.stamp_ns.abs_diff(e.header.stamp_ns))
                .filter(|t| t.header.stamp_ns.abs_diff(e.header.stamp_ns) < 600_000);
            quadstate_report::estimate::Point {
                t_s: e.header.stamp_ns as f64 * 1e-9,
                estimate: *e,
                reference: nearest.map(|t| quadstate_report::estimate::Reference {
                    world_from_body: t.world_from_body,
                    pos_world_m: t.pos_world_m,
                }),
            }
        })
        .collect()
}

/// Estimates as `estimate --out` writes them: stamp, flags, attitude, position, velocity.
fn estimates_csv(estimates: &[quadstate_messages::StateEstimate]) -> String {
    let mut text = String::from("stamp_ns,flags,qw,qx,qy,qz,px,py,pz,vx,vy,vz\n");
    for e in estimates {
        let (q, p, v) = (e.world_from_body, e.pos_world_m, e.vel_world_mps);
        text += &format!(
            "{},{},{},{},{},{},{},{},{},{},{},{}\n",
            e.header.stamp_ns, e.flags, q[0], q[1], q[2], q[3], p[0], p[1], p[2], v[0], v[1], v[2]
        );
    }
    text
}

/// Whether `path` is an MCAP file (its magic bytes).
fn is_mcap(path: &Path) -> bool {
    use std::io::Read;
    let mut magic = [0u8; 8];
    std::fs::File::open(path)
        .and_then(|mut f| f.read_exact(&mut magic))
        .is_ok()
        && magic == *mcap::MAGIC
}

/// `quadstate estimate --input RUN.mcap`: the estimator on a recording of a live run, in the
/// live order (`quadstate_recording::order`), every estimate compared with the one the live
/// estimator published. The configuration is the recording's own unless `--config` names one.
fn estimate_recording(
    input: &Path,
    config: Option<&Path>,
    out: Option<&Path>,
    metrics: Option<&Path>,
    report: Option<&Path>,
) -> i32 {
    use quadstate_recording::order::{self, Input};
    // A directory: its files in name order (a rotated recording), read as one.
    let files = crate::replay::recording_files(input);
    if files.is_empty() {
        eprintln!(
            "quadstate estimate: {} holds no .mcap file",
            input.display()
        );
        return exit_code::CONFIG;
    }
    let mut rec = quadstate_recording::Recording::default();
    let mut damaged = Vec::new();
    for f in &files {
        match quadstate_recording::read(f) {
            Ok(r) => {
                if let Some(d) = r.damage {
                    damaged.push(format!("{}: {d}", f.display()));
                }
                rec.samples.extend(r.samples);
                // The first file's configuration, the last file's losses.
                for (name, m) in r.metadata {
                    if name != "quadstate" || !rec.metadata.contains_key(&name) {
                        rec.metadata.insert(name, m);
                    }
                }
            }
            Err(e) => {
                eprintln!("quadstate estimate: {e}");
                return exit_code::CONFIG;
            }
        }
    }
    let cfg = match config {
        Some(path) => quadstate_config::Config::load(path),
        None => match rec.metadata.get("quadstate").and_then(|m| m.get("config")) {
            Some(text) => quadstate_config::Config::parse(text, &input.join("#config")),
            None => {
                eprintln!(
                    "quadstate estimate: {} has no recorded configuration; name one with --config",
                    input.display()
                );
                return exit_code::CONFIG;
            }
        },
    };
    let cfg = match cfg {
        Ok(c) => c,
        Err(e) => {
            eprintln!("quadstate estimate: {e}");
            return exit_code::CONFIG;
        }
    };
    let runs = match order::rebuild(&rec.samples) {
        Ok(r) => r,
        Err(e) => {
            eprintln!("quadstate estimate: {}: {e}", input.display());
            return exit_code::CONFIG;
        }
    };
    let started = std::time::Instant::now();
    let (mut identical, mut different, mut missing, mut extra) = (0u64, 0u64, 0u64, 0u64);
    let mut first_mismatch = serde_json::Value::Null;
    let mut replayed_all = Vec::new();
    let mut imu_samples = 0u64;
    let mut rec_aiding: Vec<(f64, quadstate_messages::AidingStatus)> = Vec::new();
    let mut next_aiding_ns = 0u64;
    for (r, run) in runs.iter().enumerate() {
        let mut estimator = quadstate_proc_estimator::Estimator::new(cfg.estimator.clone());
        let mut live = run.estimates.iter().peekable();
        for input in &run.inputs {
            match input {
                Input::Legs(l) => estimator.offer_legs(*l),
                Input::Mocap(m) => estimator.offer_mocap(*m),
                Input::Imu(s) => {
                    imu_samples += 1;
                    if report.is_some() && s.header.stamp_ns >= next_aiding_ns {
                        next_aiding_ns = s.header.stamp_ns + 100_000_000;
                        rec_aiding.push((
                            s.header.stamp_ns as f64 * 1e-9,
                            estimator.aiding_status(s.header.stamp_ns),
                        ));
                    }
                    let Some(e) = estimator.step(s) else { continue };
                    replayed_all.push(e);
                    // Live estimates of samples the replay refused are missing from it.
                    while live.peek().is_some_and(|l| {
                        l.imu_seq != e.imu_seq && l.header.stamp_ns < e.header.stamp_ns
                    }) {
                        live.next();
                        missing += 1;
                    }
                    match live.peek() {
                        Some(l) if l.imu_seq == e.imu_seq => {
                            match order::first_difference(l, &e) {
                                None => identical += 1,
                                Some(field) => {
                                    different += 1;
                                    if first_mismatch.is_null() {
                                        first_mismatch = serde_json::json!({
                                            "run": r, "imu_seq": e.imu_seq, "field": field,
                                            "live": format!("{l:?}"), "replayed": format!("{e:?}"),
                                        });
                                    }
                                }
                            }
                            live.next();
                        }
                        _ => extra += 1,
                    }
                }
            }
        }
        missing += live.count() as u64;
    }
    let wall_s = started.elapsed().as_secs_f64();
    let live_estimates: usize = runs.iter().map(|r| r.estimates.len()).sum();
    let losses = rec
        .metadata
        .get("quadstate.losses")
        .cloned()
        .unwrap_or_default();
    // Scored against the simulator's truth when the recording has it, else against motion
    // capture (the newest frame at or before each estimate, within 20 ms).
    let truth: std::collections::HashMap<u64, quadstate_messages::SimTruth> = rec
        .samples
        .iter()
        .filter_map(|c| match c.payload {
            quadstate_recording::Payload::Truth(t) => Some((t.header.stamp_ns, t)),
            _ => None,
        })
        .collect();
    let (reference_name, points) = if truth.is_empty() {
        let mut frames: Vec<quadstate_messages::MocapSample> = rec
            .samples
            .iter()
            .filter_map(|c| match c.payload {
                quadstate_recording::Payload::Mocap(m) => Some(m),
                _ => None,
            })
            .collect();
        frames.sort_by_key(|m| m.header.stamp_ns);
        let points = replayed_all
            .iter()
            .map(|e| {
                let at = frames.partition_point(|m| m.header.stamp_ns <= e.header.stamp_ns);
                let reference = at
                    .checked_sub(1)
                    .map(|i| frames[i])
                    .filter(|m| e.header.stamp_ns - m.header.stamp_ns < 20_000_000)
                    .map(|m| quadstate_report::estimate::Reference {
                        world_from_body: m.world_from_body,
                        pos_world_m: m.pos_world_m,
                    });
                quadstate_report::estimate::Point {
                    t_s: e.header.stamp_ns as f64 * 1e-9,
                    estimate: *e,
                    reference,
                }
            })
            .collect::<Vec<_>>();
        ("motion capture", points)
    } else {
        ("simulator truth", points_with_truth(&replayed_all, &truth))
    };
    let (mut pitch, mut height) = (Rms::default(), Rms::default());
    for p in points.iter().filter(|p| p.estimate.is_valid()) {
        if let Some(r) = p.reference {
            let q_r = quadstate_sim::rotation::from_wxyz(r.world_from_body);
            let q_e = quadstate_sim::rotation::from_wxyz(p.estimate.world_from_body);
            pitch.add((q_r.inverse() * q_e).scaled_axis().y.to_degrees());
            height.add((p.estimate.pos_world_m[2] - r.pos_world_m[2]) * 1e3);
        }
    }
    let json = serde_json::json!({
        "input": input.display().to_string(),
        "reference": reference_name,
        "pitch_rmse_deg": pitch.rms(),
        "height_rmse_mm": height.rms(),
        "scored_samples": pitch.count(),
        "files": files.len(),
        "damaged_files": damaged,
        "estimator_runs": runs.len(),
        "imu_samples": imu_samples,
        "live_estimates": live_estimates,
        "replayed_estimates": replayed_all.len(),
        "bit_identical": identical,
        "different": different,
        "missing_from_replay": missing,
        "imu_samples_without_live_estimate": runs.iter().map(|r| r.imu_not_taken).sum::<u64>(),
        "estimates_whose_imu_sample_was_not_recorded": runs.iter().map(|r| r.imu_missing).sum::<u64>(),
        "extra_in_replay": extra,
        "first_mismatch": first_mismatch,
        "compared": "every field but the live publisher's seq and sent_ns, compute_ns and the DEADLINE_TROUBLE flag, bit for bit",
        "recording_losses": losses,
        "samples_per_s": imu_samples as f64 / wall_s.max(1e-9),
    });
    if !emit_estimate(&json, || estimates_csv(&replayed_all), out, metrics) {
        return 1;
    }
    if let Some(dir) = report {
        let title = format!("quadstate estimate --input {}", input.display());
        if !write_report(
            dir,
            &title,
            reference_name,
            &points,
            &rec_aiding,
            &json,
            "estimate",
        ) {
            return 1;
        }
    }
    exit_code::OK
}
