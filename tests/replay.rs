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

#[test]
fn a_replayed_scenario_log_scores_exactly_like_the_run_that_wrote_it() {
    let dir = std::env::temp_dir().join(format!("qs-replay-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/replay.toml");
    let log = dir.join("bound.log");
    let (a, b) = (dir.join("run.json"), dir.join("replay.json"));
    let run = quadstate(&[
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
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let replay = quadstate(&[
        "estimate",
        "--config",
        config,
        "--input",
        log.to_str().unwrap(),
        "--metrics",
        b.to_str().unwrap(),
    ]);
    assert!(
        replay.status.success(),
        "{}",
        String::from_utf8_lossy(&replay.stderr)
    );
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
