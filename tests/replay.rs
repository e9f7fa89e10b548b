//! Record and replay: a scenario written to a log by `quadstate sim --out` and replayed by
//! `quadstate estimate --input` gives the estimator exactly what the in-process run gave it,
//! so the two scores are identical to the last bit; a damaged log is refused with its line.

use std::process::Command;

fn quadstate(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_quadstate"))
        .args(args)
        .output()
        .unwrap()
}

/// `quadstate ARGS`, which must succeed (its stderr is the failure's message).
fn quadstate_ok(args: &[&str]) -> std::process::Output {
    let out = quadstate(args);
    assert!(
        out.status.success(),
        "quadstate {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

#[test]
fn a_replayed_scenario_log_scores_exactly_like_the_run_that_wrote_it() {
    let dir = std::env::temp_dir().join(format!("qs-replay-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/replay.toml");
    let log = dir.join("bound.log");
    let (a, b) = (dir.join("run.json"), dir.join("replay.json"));
    quadstate_ok(&[
        "sim",
        "--config",
        config,
        "--scenario",
        "bound-60s",
        "--duration",
        "6",
        "--out",
        log.to_str().unwrap(),
        "--metrics",
        a.to_str().unwrap(),
    ]);
    quadstate_ok(&[
        "estimate",
        "--config",
        config,
        "--input",
        log.to_str().unwrap(),
        "--metrics",
        b.to_str().unwrap(),
    ]);
    let a: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&a).unwrap()).unwrap();
    let b: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&b).unwrap()).unwrap();
    assert!(a["scored_samples"].as_u64().unwrap() > 4000);
    assert_eq!(a["scored_samples"], b["scored_samples"]);
    assert_eq!(a["pitch_rmse_deg"], b["pitch_rmse_deg"]);
    assert_eq!(a["height_rmse_mm"], b["height_rmse_mm"]);

    // A damaged log: a record cut short.
    let text = std::fs::read_to_string(&log).unwrap();
    let mut lines: Vec<&str> = text.lines().collect();
    let cut = lines[100].rsplit_once(',').unwrap().0.to_string();
    lines[100] = &cut;
    let damaged = dir.join("damaged.log");
    std::fs::write(&damaged, lines.join("\n")).unwrap();
    let out = quadstate(&[
        "estimate",
        "--config",
        config,
        "--input",
        damaged.to_str().unwrap(),
    ]);
    assert_eq!(out.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("damaged.log:101:") && stderr.contains("fields"),
        "{stderr}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_scenario_written_as_mcap_replays_bit_for_bit_and_reports_in_html() {
    let dir = std::env::temp_dir().join(format!("qs-replay-mcap-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/replay.toml");
    let run_mcap = dir.join("bound.mcap");
    let (sim_report, est_report, metrics) = (dir.join("sim"), dir.join("est"), dir.join("m.json"));
    let run = quadstate_ok(&[
        "sim",
        "--config",
        config,
        "--scenario",
        "bound-60s",
        "--duration",
        "8",
        "--out",
        run_mcap.to_str().unwrap(),
        "--report",
        sim_report.to_str().unwrap(),
    ]);
    let sim: serde_json::Value = serde_json::from_slice(&run.stdout).unwrap();
    quadstate_ok(&[
        "estimate",
        "--input",
        run_mcap.to_str().unwrap(),
        "--report",
        est_report.to_str().unwrap(),
        "--metrics",
        metrics.to_str().unwrap(),
    ]);
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&metrics).unwrap()).unwrap();
    // One estimate per simulated millisecond, every one reproduced bit for bit.
    assert_eq!(r["live_estimates"], 8000, "{r}");
    assert_eq!(r["bit_identical"], 8000, "{r}");
    assert_eq!(r["reference"], "simulator truth");
    // Scored against the same truth: the in-process run's pitch RMSE within its rounding
    // (the run scores every valid estimate, the replay those with a truth within 0.6 ms).
    let (a, b) = (
        sim["pitch_rmse_deg"].as_f64().unwrap(),
        r["pitch_rmse_deg"].as_f64().unwrap(),
    );
    assert!((a - b).abs() < 0.05 * a, "run {a}, replay {b}");
    for report in [&sim_report, &est_report] {
        let html = std::fs::read_to_string(report.join("index.html")).unwrap();
        for png in [
            "attitude_pitch.png",
            "position_z.png",
            "attitude_error_1.png",
            "position_error_2.png",
            "nees.png",
            "nis.png",
        ] {
            assert!(
                html.contains(&format!("src=\"{png}\"")),
                "{png} not on the page"
            );
            let img = image::open(report.join(png)).unwrap().to_rgb8();
            let drawn = img.pixels().filter(|p| p.0 != [255, 255, 255]).count();
            assert!(drawn > 5_000, "{png} looks blank");
        }
        assert!(html.contains("pitch_rmse_deg"), "no summary");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn an_effect_on_top_of_a_scenario_reaches_the_sensors_replays_exactly_and_an_unknown_one_is_refused(
) {
    let dir = std::env::temp_dir().join(format!("qs-effect-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/replay.toml");
    // `quadstate estimate` on a log: its metrics.
    let replay = |log: &std::path::Path, json: &std::path::Path| -> serde_json::Value {
        quadstate_ok(&[
            "estimate",
            "--config",
            config,
            "--input",
            log.to_str().unwrap(),
            "--metrics",
            json.to_str().unwrap(),
        ]);
        serde_json::from_str(&std::fs::read_to_string(json).unwrap()).unwrap()
    };
    let run = |effect: Option<&str>, name: &str| {
        let (log, json) = (
            dir.join(format!("{name}.log")),
            dir.join(format!("{name}.json")),
        );
        let mut args = vec![
            "sim",
            "--config",
            config,
            "--scenario",
            "bound-60s",
            "--duration",
            "4",
            "--out",
            log.to_str().unwrap(),
            "--metrics",
            json.to_str().unwrap(),
        ];
        if let Some(e) = effect {
            args.extend(["--effect", e]);
        }
        quadstate_ok(&args);
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
        (log, v)
    };
    let (_, ideal) = run(None, "ideal");
    // With latency jitter two frames can fall due in one step: the log must still hold
    // every frame the estimator took, so it replays to the same score.
    let (jitter_log, jittered) = run(Some("mocap-latency-jitter"), "jitter");
    let jr = replay(&jitter_log, &dir.join("jitter-replay.json"));
    assert_eq!(jr["height_rmse_mm"], jittered["height_rmse_mm"]);
    assert_eq!(jr["pitch_rmse_deg"], jittered["pitch_rmse_deg"]);
    assert_ne!(jittered["height_rmse_mm"], ideal["height_rmse_mm"]);
    let (log, tilted) = run(Some("mocap-calibration-error"), "tilted");
    // The calibration error moves what the cameras report, so the score moves.
    assert_ne!(ideal["height_rmse_mm"], tilted["height_rmse_mm"]);
    assert!(ideal["height_drift_mm"].is_f64());
    // It lives in the sensor streams: the log replays to the same score.
    let r = replay(&log, &dir.join("replay.json"));
    assert_eq!(r["height_rmse_mm"], tilted["height_rmse_mm"]);
    // Refused with the configuration error's code, stderr naming the problem by every needle.
    let refused = |args: &[&str], needles: &[&str]| {
        let out = quadstate(args);
        assert_eq!(out.status.code(), Some(2), "{args:?}");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(
            needles.iter().all(|n| stderr.contains(n)),
            "{args:?}: {stderr}"
        );
    };
    let bound = ["sim", "--config", config, "--scenario", "bound-60s"];
    refused(
        &[&bound[..], &["--effect", "gremlins"]].concat(),
        &["unknown effect \"gremlins\"", "imu-warm-up"],
    );
    // Without a scenario an effect would be lost: refused.
    refused(
        &["sim", "--config", config, "--effect", "imu-warm-up"],
        &["--effect needs --scenario"],
    );
    // The controller's feedback: the estimate or the truth, nothing else, and only offline.
    refused(
        &[&bound[..], &["--controller-feedback", "oracle"]].concat(),
        &["'oracle'", "--controller-feedback"],
    );
    refused(
        &["sim", "--config", config, "--controller-feedback", "truth"],
        &["--controller-feedback needs --scenario"],
    );
    std::fs::remove_dir_all(&dir).unwrap();
}
