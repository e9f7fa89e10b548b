//! `quadstate top` against a live set, as a person and as a script use it: its screen read
//! from tmux while it refreshes, and `--once --json` parsed.

mod common;

use std::process::{Command, Stdio};
use std::time::Duration;

use quadstate_bus::Namespace;

fn tmux(args: &[&str]) -> String {
    let out = Command::new("tmux").args(args).output().expect("tmux runs");
    assert!(
        out.status.success(),
        "tmux {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).to_string()
}

#[test]
fn top_shows_a_live_set_on_screen_and_as_json() {
    let _serial = common::serial();
    let name = format!("top-{}", std::process::id());
    let ns = Namespace::new(&name).unwrap();
    let (dir, config) = common::sim_config(&name, &[]);
    let mut up = common::up_command(&config, 40).spawn().unwrap();
    std::thread::sleep(Duration::from_secs(4));

    // For scripts: one window as JSON.
    let out = Command::new(env!("CARGO_BIN_EXE_quadstate"))
        .args(["top", "--once", "--json", "--config"])
        .arg(&config)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let j: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(j["namespace"], name.as_str());
    for topic in ["imu", "estimate", "legs", "command", "sim/truth"] {
        let t = &j["topics"][topic];
        let rate = t["rate_hz"].as_f64().unwrap();
        assert!((900.0..1100.0).contains(&rate), "{topic}: {t}");
        assert_eq!(t["publishers"], 1, "{topic}: {t}");
        // Its consumers, `up`'s monitor and top itself.
        assert!(t["subscribers"].as_u64().unwrap() >= 2, "{topic}: {t}");
        assert!(
            t["sent_minus_stamp_us"]["p50"].as_f64().is_some(),
            "{topic}: {t}"
        );
    }
    let mocap = j["topics"]["mocap"]["rate_hz"].as_f64().unwrap();
    assert!((400.0..600.0).contains(&mocap), "mocap {mocap}");
    let est = &j["roles"]["estimator"];
    assert_eq!(est["state"], "reporting", "{est}");
    assert!(
        est["flags"].as_array().unwrap().contains(&"RUNNING".into()),
        "{est}"
    );
    assert!(est["compute_us"]["p50"].as_f64().unwrap() > 0.0, "{est}");
    assert!(
        est["counters"]["gate_rejections"].as_u64().is_some(),
        "{est}"
    );
    assert_eq!(j["roles"]["gait"]["state"], "reporting");
    assert!(j["roles"]["gait"]["counters"]["strides"].as_u64().is_some());
    // No recorder in this set.
    assert_eq!(j["roles"]["record"]["state"], "absent");

    // As a person: in a terminal, refreshed each second.
    let session = format!("qs-{name}");
    let exe = env!("CARGO_BIN_EXE_quadstate");
    tmux(&[
        "new-session",
        "-d",
        "-s",
        &session,
        "-x",
        "140",
        "-y",
        "40",
        &format!("{exe} top --config {}", config.display()),
    ]);
    std::thread::sleep(Duration::from_millis(2500));
    let first = tmux(&["capture-pane", "-p", "-t", &session]);
    std::thread::sleep(Duration::from_millis(1500));
    let second = tmux(&["capture-pane", "-p", "-t", &session]);
    std::fs::write(dir.join("screen.txt"), &second).unwrap();
    eprintln!("{second}");
    for screen in [&first, &second] {
        assert!(
            screen.contains(&format!("quadstate top — namespace {name}")),
            "{screen}"
        );
        let imu = screen
            .lines()
            .find(|l| l.starts_with("imu "))
            .unwrap_or_else(|| panic!("no imu row: {screen}"));
        let rate: f64 = imu.split_whitespace().nth(1).unwrap().parse().unwrap();
        assert!((900.0..1100.0).contains(&rate), "{imu}");
        assert!(
            screen
                .lines()
                .any(|l| l.starts_with("estimator  reporting  RUNNING")),
            "{screen}"
        );
    }
    // It refreshed: the estimator's cycle count moved on between the two reads.
    let cycles = |s: &str| -> String {
        s.lines()
            .find(|l| l.starts_with("estimate "))
            .unwrap_or("")
            .to_string()
    };
    assert_ne!(
        first,
        second,
        "the screen did not refresh: {}",
        cycles(&second)
    );
    // Ctrl-C ends it and gives the terminal back.
    tmux(&["send-keys", "-t", &session, "C-c"]);
    std::thread::sleep(Duration::from_millis(800));
    let gone = Command::new("tmux")
        .args(["has-session", "-t", &session])
        .stderr(Stdio::null())
        .status()
        .unwrap();
    if gone.success() {
        let _ = Command::new("tmux")
            .args(["kill-session", "-t", &session])
            .status();
        panic!("quadstate top did not end on Ctrl-C");
    }
    let status = common::term_and_wait(&mut up);
    let _ = quadstate_bus::sweep_dead_nodes(&ns);
    let _ = quadstate_bus::remove_namespace_leftovers(&ns);
    assert!(status.success(), "up: {status}");
    let _ = std::fs::remove_dir_all(&dir);
}
