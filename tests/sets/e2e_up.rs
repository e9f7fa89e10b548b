//! End to end: `quadstate up` runs the five real processes over real iceoryx2 shared memory
//! in a namespace of this test's own; the test subscribes to `estimate` and `sim/truth` like
//! any client and checks rates, sequence numbers, accuracy and cleanup.
//!
//! Bound (documented in README.md): the RMS pitch error of valid estimates against
//! `sim/truth` stays under 0.2° while bounding with motion capture (measured ≈ 0.03°).

use crate::common;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use quadstate_bus::{topics, Bus, Namespace};
use quadstate_messages::{estimate_flags, SimTruth};

const PITCH_RMS_BOUND_DEG: f64 = 0.2;
const RUN_S: f64 = 9.0;

/// Pitch error: the body-y component of the rotation from the true to the estimated attitude.
fn pitch_error_rad(est: [f64; 4], truth: [f64; 4]) -> f64 {
    // q_err = q_truth⁻¹ ⊗ q_est; for small errors its vector part ≈ half the rotation vector.
    let (a, b) = (truth, est);
    let (aw, ax, ay, az) = (a[0], -a[1], -a[2], -a[3]);
    let (bw, bx, by, bz) = (b[0], b[1], b[2], b[3]);
    let w = aw * bw - ax * bx - ay * by - az * bz;
    let y = aw * by - ax * bz + ay * bw + az * bx;
    let (w, y) = if w < 0.0 { (-w, -y) } else { (w, y) };
    let v = {
        let x = aw * bx + ax * bw + ay * bz - az * by;
        let z = aw * bz + ax * by - ay * bx + az * bw;
        (x * x + y * y + z * z).sqrt()
    };
    if v < 1e-12 {
        2.0 * y
    } else {
        2.0 * v.atan2(w) * y / v
    }
}

#[test]
fn the_process_set_runs_end_to_end_and_leaves_nothing_behind() {
    let _file = common::file_gate(module_path!());
    let ns_name = format!("e2e-{}", std::process::id());
    let ns = Namespace::new(&ns_name).unwrap();
    let dir = std::env::temp_dir().join(&ns_name);
    std::fs::create_dir_all(&dir).unwrap();
    let fixture = include_str!("e2e_up.toml").replace("NAMESPACE", &ns_name);
    let config = dir.join("e2e.toml");
    std::fs::write(&config, fixture).unwrap();
    let summary = dir.join("summary.json");

    let mut up = Command::new(env!("CARGO_BIN_EXE_quadstate"))
        .args(["up", "--duration", &RUN_S.to_string(), "--config"])
        .arg(&config)
        .arg("--summary")
        .arg(&summary)
        .stdout(Stdio::null())
        .spawn()
        .unwrap();

    // Wait for the estimator to publish valid estimates, then listen for a window.
    std::thread::sleep(Duration::from_millis(1500));
    let (estimates, truth, nodes_alive, smoothed, aiding) = {
        let bus = Bus::open(&ns, "e2e-client").unwrap();
        let est_sub = bus.subscriber(topics::ESTIMATE).unwrap();
        let truth_sub = bus.subscriber(topics::SIM_TRUTH).unwrap();
        let smoothed_sub = bus.subscriber(topics::ESTIMATE_SMOOTHED).unwrap();
        let aiding_sub = bus.subscriber(topics::ESTIMATOR_AIDING).unwrap();
        let mut aiding = Vec::new();
        let mut smoothed = Vec::new();
        let mut estimates = Vec::new();
        let mut truth: Vec<SimTruth> = Vec::new();
        let t0 = Instant::now();
        let mut nodes_alive = 0;
        while t0.elapsed() < Duration::from_secs(5) {
            while let Some(e) = est_sub.receive().unwrap() {
                estimates.push(e);
            }
            while let Some(t) = truth_sub.receive().unwrap() {
                truth.push(t);
            }
            while let Some(e) = smoothed_sub.receive().unwrap() {
                smoothed.push(e);
            }
            while let Some(a) = aiding_sub.receive().unwrap() {
                aiding.push(a);
            }
            if t0.elapsed() > Duration::from_secs(4) && nodes_alive == 0 {
                nodes_alive = bus.count_nodes().0;
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        (estimates, truth, nodes_alive, smoothed, aiding)
    };
    let status = up.wait().unwrap();
    assert!(status.success(), "quadstate up exited with {status}");

    // The aiding status comes with each health record (10 Hz): motion capture, legs and
    // gravity fused, their counts only growing; motion capture (480 Hz) fused within the
    // last health period of the record's stamp, the stance legs and gravity (which a bound's
    // flight and impacts leave out) within a second, two and a half strides.
    assert!(
        aiding.len() >= 40,
        "only {} aiding records in 5 s",
        aiding.len()
    );
    let last = aiding.last().unwrap();
    for (i, name) in quadstate_messages::aid_source::NAMES.iter().enumerate() {
        let r = &last.sources[i];
        match *name {
            "mocap_attitude" | "mocap_position" | "stance_leg" | "gravity" => {
                assert!(r.fused > 1000, "{name}: {r:?}");
                let within_ns = if name.starts_with("mocap") {
                    100_000_000
                } else {
                    1_000_000_000
                };
                assert!(
                    last.header.stamp_ns - r.last_fused_ns < within_ns,
                    "{name} last fused {} ns before the record",
                    last.header.stamp_ns - r.last_fused_ns
                );
            }
            _ => assert_eq!(r.fused + r.gated, 0, "{name} is not configured: {r:?}"),
        }
    }
    for w in aiding.windows(2) {
        for i in 0..quadstate_messages::aid_source::COUNT {
            assert!(w[1].sources[i].fused >= w[0].sources[i].fused);
        }
    }

    // All five processes alive (plus the launcher's node and ours).
    assert!(
        nodes_alive >= 7,
        "only {nodes_alive} live nodes in the namespace"
    );
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&summary).unwrap()).unwrap();
    assert_eq!(s["processes_alive_at_end"], 5, "{s}");
    assert_eq!(s["leftover_processes"], 0);

    // One estimate per IMU sample: the IMU-stale ones the estimator adds while the IMU is
    // late (the fault contract: it keeps publishing, flagged, stamped now) are not counted.
    let estimates: Vec<_> = estimates
        .into_iter()
        .filter(|e| e.flags & quadstate_messages::estimate_flags::IMU_STALE == 0)
        .collect();
    // Estimates arrive at the IMU rate (±5 %), measured on the estimates' own stamps.
    let first = estimates.first().unwrap();
    let last = estimates.last().unwrap();
    let span_s = (last.header.stamp_ns - first.header.stamp_ns) as f64 * 1e-9;
    let rate = (estimates.len() - 1) as f64 / span_s;
    assert!((rate / 1000.0 - 1.0).abs() < 0.05, "estimate rate {rate}/s");

    // IMU sequence numbers in the estimates increase, gaps within the configured tolerance.
    let tolerance = 2;
    let mut big_gaps = 0;
    for w in estimates.windows(2) {
        assert!(w[1].imu_seq > w[0].imu_seq || w[1].flags & estimate_flags::IMU_STALE != 0);
        if w[1].imu_seq > w[0].imu_seq + 1 + tolerance {
            big_gaps += 1;
        }
    }
    assert_eq!(big_gaps, 0, "IMU sequence gaps beyond tolerance");

    // Pitch error against the truth.
    let mut sq = 0.0;
    let mut n = 0;
    for e in estimates
        .iter()
        .filter(|e| e.flags & estimate_flags::VALID != 0)
    {
        if let Some(t) = truth
            .iter()
            .find(|t| t.header.stamp_ns.abs_diff(e.header.stamp_ns) < 500_000)
        {
            let err = pitch_error_rad(e.world_from_body, t.world_from_body).to_degrees();
            sq += err * err;
            n += 1;
        }
    }
    assert!(n > 2000, "only {n} valid estimates matched to truth");
    let rms = (sq / n as f64).sqrt();
    assert!(
        rms < PITCH_RMS_BOUND_DEG,
        "pitch RMS error {rms}° over {n} estimates"
    );

    // The fixed-lag stream (`estimator.fixed_lag_ms` = 50 every 20 ms in the fixture): about
    // 50 per second, flagged, each the state at least 50 ms before it was sent,
    // and as close to the truth as the one pass.
    let n_sm = smoothed.len() as f64;
    assert!(
        (n_sm / 5.0 / 50.0 - 1.0).abs() < 0.1,
        "{n_sm} smoothed in 5 s"
    );
    let (mut sq_sm, mut n_matched) = (0.0, 0);
    for e in &smoothed {
        assert_eq!(e.flags & estimate_flags::SMOOTHED, estimate_flags::SMOOTHED);
        assert!(e.header.sent_ns - e.header.stamp_ns >= 50_000_000, "{e:?}");
        if let Some(t) = truth
            .iter()
            .find(|t| t.header.stamp_ns.abs_diff(e.header.stamp_ns) < 500_000)
        {
            let err = pitch_error_rad(e.world_from_body, t.world_from_body).to_degrees();
            sq_sm += err * err;
            n_matched += 1;
        }
    }
    assert!(
        n_matched > 200,
        "only {n_matched} smoothed estimates matched to truth"
    );
    let rms_sm = (sq_sm / n_matched as f64).sqrt();
    assert!(
        rms_sm < PITCH_RMS_BOUND_DEG,
        "smoothed pitch RMS error {rms_sm}° (one pass {rms}°)"
    );

    // `up` cleaned its namespace up (the client node was dropped before it stopped).
    common::assert_up_left_the_namespace_clean(&s, &ns);
    let _ = std::fs::remove_dir_all(&dir);
}
