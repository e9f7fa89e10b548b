//! `quadstate up --scenario NAME`: a named scenario of `quadstate sim` runs live, as real
//! processes over real iceoryx2 shared memory in a namespace of this test's own. The
//! scenario's robot is the one the processes simulate (its leg sensors read by the gait
//! process, no motion-capture receiver without motion capture), and an offline-only
//! scenario is refused by name.
//!
//! Fixture: `config/sim.toml` as shipped, its namespace replaced (`common::sim_config`),
//! with the scenario's keys over it as `up --scenario` applies them.

use crate::common;
use std::process::Command;
use std::time::{Duration, Instant};

use quadstate_bus::{topics, Bus, Namespace};

const RUN_S: u32 = 7;

#[test]
fn a_named_scenario_runs_live_with_its_own_robot() {
    let _file = common::file_gate(module_path!());
    let ns_name = format!("scen-{}", std::process::id());
    let ns = Namespace::new(&ns_name).unwrap();
    let (dir, config) = common::sim_config(&ns_name, &[]);
    let summary = dir.join("summary.json");
    let mut up = common::up_command(&config, RUN_S)
        .args(["--scenario", "bound-60s-real-no-mocap", "--summary"])
        .arg(&summary)
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_millis(1500));
    // The legs as the gait process publishes them against the plant's joints: the
    // scenario's length sensor reads 2 mm long (its offset), which the ideal robot's does not.
    let (legs_mean_m, truth_mean_m, n) = {
        let bus = Bus::open(&ns, "scenario-client").unwrap();
        let legs_sub = bus.subscriber(topics::LEGS).unwrap();
        let truth_sub = bus.subscriber(topics::SIM_TRUTH).unwrap();
        let (mut legs_sum, mut legs_n, mut truth_sum, mut truth_n) = (0.0, 0u32, 0.0, 0u32);
        let t0 = Instant::now();
        while t0.elapsed() < Duration::from_secs(4) {
            while let Some(l) = legs_sub.receive().unwrap() {
                legs_sum += l.length_m[0] + l.length_m[1];
                legs_n += 2;
            }
            while let Some(t) = truth_sub.receive().unwrap() {
                truth_sum += t.leg_length_m[0] + t.leg_length_m[1];
                truth_n += 2;
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        (
            legs_sum / f64::from(legs_n.max(1)),
            truth_sum / f64::from(truth_n.max(1)),
            legs_n.min(truth_n),
        )
    };
    let status = up.wait().unwrap();
    assert!(status.success(), "quadstate up exited with {status}");
    assert!(n > 4000, "only {n} leg readings in 4 s");
    let offset_m = legs_mean_m - truth_mean_m;
    assert!(
        (offset_m - 0.002).abs() < 0.0005,
        "the legs read {offset_m} m long on average, not the scenario's 2 mm"
    );
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&summary).unwrap()).unwrap();
    assert_eq!(
        s["topic_rates_per_s"]["mocap"].as_f64(),
        Some(0.0),
        "a scenario without motion capture runs no receiver: {s}"
    );
    assert!(s["valid_estimates_per_s"].as_f64().unwrap() > 500.0, "{s}");
    assert!(
        s["ended"]["reason"] == "duration",
        "ended by {}",
        s["ended"]
    );
    // Offline only: refused by name, with the configuration error's exit code, nothing run.
    let refused = Command::new(env!("CARGO_BIN_EXE_quadstate"))
        .args(["up", "--scenario", "four-strides-fall", "--config"])
        .arg(&config)
        .output()
        .unwrap();
    assert_eq!(refused.status.code(), Some(2));
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(
        err.contains("four-strides-fall") && err.contains("offline only"),
        "{err}"
    );
    // `up` cleaned its namespace up (the client node was dropped before it stopped).
    common::assert_up_left_the_namespace_clean(&s, &ns);
    let _ = std::fs::remove_dir_all(&dir);
}
