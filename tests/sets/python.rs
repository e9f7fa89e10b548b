//! The bus from Python: the generated definitions are current and laid out as Rust lays out
//! the types, and a Python program reads a live set and feeds it motion capture through
//! iceoryx2's own Python binding (real processes, real shared memory).
//!
//! The layout tests need only `python3`. The live test needs a Python with the package's
//! dependencies (`iceoryx2` 0.10, `matplotlib` for the plot example, `mypy` for the type
//! hints): `$QUADSTATE_PYTHON`
//! if set (`.ci/run` makes one), else a virtual environment this test makes once under the
//! target directory with pip (PyPI must be reachable then).

use crate::common;

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use quadstate_bus::{topics, Bus, Namespace, PortError};
use quadstate_messages::{aid_source, estimate_flags, RejectReason, Role, StateEstimate};

fn repo() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn quadstate() -> Command {
    Command::new(env!("CARGO_BIN_EXE_quadstate"))
}

fn ok(out: Output, what: &str) -> String {
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(
        out.status.success(),
        "{what}: {}\nstdout:\n{stdout}\nstderr:\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    stdout
}

fn python() -> &'static Path {
    common::python()
}

/// A Python command on the source tree's package (never a stale installed copy).
fn py(script: &str) -> Command {
    let mut c = Command::new(python());
    c.arg(repo().join("python").join(script))
        .env("PYTHONPATH", repo().join("python"));
    c
}

#[test]
fn the_committed_python_definitions_are_what_the_generator_writes() {
    let _file = common::file_gate(module_path!());
    let out = quadstate()
        .args(["schema", "--check", "--python"])
        .arg(repo().join("python/quadstate/messages.py"))
        .output()
        .unwrap();
    ok(
        out,
        "python/quadstate/messages.py is stale: run `cargo run --release -- schema --python \
         python/quadstate/messages.py`",
    );

    // The check fails on a file that differs.
    let dir = tempdir("py-stale");
    let stale = dir.join("messages.py");
    let text = std::fs::read_to_string(repo().join("python/quadstate/messages.py")).unwrap();
    std::fs::write(&stale, text.replace("SIZE = 88", "SIZE = 96")).unwrap();
    let out = quadstate()
        .args(["schema", "--check", "--python"])
        .arg(&stale)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("is not what"));
}

fn tempdir(tag: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("{tag}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

#[test]
fn python_ctypes_lay_out_every_type_as_the_rust_compiler_does() {
    let _file = common::file_gate(module_path!());
    let dir = tempdir("py-layout");
    let layout = dir.join("layout.json");
    let json = ok(
        quadstate().args(["schema", "--json"]).output().unwrap(),
        "schema --json",
    );
    std::fs::write(&layout, &json).unwrap();
    let v: serde_json::Value = serde_json::from_str(&json).unwrap();
    // The JSON is the compiler's layout: spot-check it against offset_of! here too.
    let est = v["types"]
        .as_array()
        .unwrap()
        .iter()
        .find(|t| t["name"] == "StateEstimate")
        .unwrap();
    assert_eq!(est["size"], std::mem::size_of::<StateEstimate>());
    let flags = est["fields"]
        .as_array()
        .unwrap()
        .iter()
        .find(|f| f["name"] == "flags")
        .unwrap();
    assert_eq!(flags["offset"], std::mem::offset_of!(StateEstimate, flags));

    let check = |layout: &Path| {
        Command::new("python3")
            .arg(repo().join("python/tests/check_layout.py"))
            .arg(layout)
            .output()
            .unwrap()
    };
    let out = ok(check(&layout), "check_layout.py");
    assert!(
        out.contains("10 types, 90 fields, 16 topics, 0 mismatches"),
        "{out}"
    );

    // The check can fail: a Rust layout with one offset moved is caught, by name.
    let moved = json.replacen("\"offset\": 32,", "\"offset\": 40,", 1);
    assert_ne!(moved, json);
    let bad = dir.join("moved.json");
    std::fs::write(&bad, moved).unwrap();
    let out = check(&bad);
    assert_eq!(out.status.code(), Some(1));
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("offset 32, Rust 40"), "{text}");
}

#[test]
fn the_package_examples_and_scripts_type_check() {
    let _file = common::file_gate(module_path!());
    let out = Command::new(python())
        .current_dir(repo().join("python"))
        .args(["-m", "mypy", "quadstate", "examples", "tests"])
        .output()
        .unwrap();
    let text = ok(out, "mypy (config in python/pyproject.toml)");
    assert!(text.contains("Success: no issues found"), "{text}");
}

/// The set's `up`, stopped (SIGTERM, then its children with it) if the test fails, so a
/// failed run leaves no set loading the machine for the next.
struct SetGuard(std::process::Child, Namespace);

impl Drop for SetGuard {
    fn drop(&mut self) {
        if matches!(self.0.try_wait(), Ok(None)) {
            let _ = common::term_and_wait(&mut self.0);
            // Declared before the test's own node, so that node is gone by now.
            let _ = quadstate_bus::remove_namespace_leftovers(&self.1);
        }
    }
}

/// Drains `sub` into `into` for as long as `child` runs.
fn collect_while<T: Copy + std::fmt::Debug + quadstate_bus::ZeroCopySend + 'static>(
    child: &mut std::process::Child,
    sub: &quadstate_bus::Sub<T>,
    limit: Duration,
    mut into: impl FnMut(T),
) -> std::process::ExitStatus {
    let t0 = Instant::now();
    loop {
        while let Some(s) = sub.receive().unwrap() {
            into(s);
        }
        if let Some(status) = child.try_wait().unwrap() {
            return status;
        }
        if t0.elapsed() > limit {
            let _ = child.kill();
            panic!("{:?} ran past {limit:?}", child.id());
        }
        std::thread::sleep(Duration::from_millis(1));
    }
}

fn bytes_of(e: &StateEstimate) -> String {
    // SAFETY: StateEstimate is repr(C), Copy and fully initialised with explicit padding
    // fields; reading its bytes is reading its fields.
    let b = unsafe {
        std::slice::from_raw_parts(
            e as *const StateEstimate as *const u8,
            std::mem::size_of::<StateEstimate>(),
        )
    };
    b.iter().map(|x| format!("{x:02x}")).collect()
}

#[test]
fn python_reads_a_live_set_and_feeds_it_motion_capture() {
    let _file = common::file_gate(module_path!());
    let _serial = common::serial();
    let py_bin = python();
    let ns_name = format!("py-{}", std::process::id());
    let ns = Namespace::new(&ns_name).unwrap();
    let dir = tempdir(&ns_name);
    let config = dir.join("python.toml");
    // The shipped configuration for an external motion-capture source, in a namespace of
    // this test's own.
    let shipped = include_str!("../../config/sim-external-mocap.toml");
    assert!(shipped.contains("namespace = \"sim\""));
    std::fs::write(
        &config,
        shipped.replace("namespace = \"sim\"", &format!("namespace = {ns_name:?}")),
    )
    .unwrap();
    // With it the receiver role has nothing to do, and refuses to start (never a second
    // writer of `mocap`).
    let refused = quadstate()
        .arg("mocap")
        .arg("--config")
        .arg(&config)
        .output()
        .unwrap();
    assert_eq!(refused.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&refused.stderr).contains("mocap.source = \"external\""));
    let summary = dir.join("summary.json");
    // A client's node may be in the namespace before the set: `up` starts beside it. (The
    // guard is declared first so that it drops last, after the test's node.)
    let mut up: SetGuard;
    let bus = Bus::open(&ns, "py-test").unwrap();
    up = SetGuard(
        quadstate()
            .args(["up", "--duration", "60", "--config"])
            .arg(&config)
            .arg("--summary")
            .arg(&summary)
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(dir.join("up.stderr")).unwrap())
            .spawn()
            .unwrap(),
        ns.clone(),
    );
    let up_stderr = || std::fs::read_to_string(dir.join("up.stderr")).unwrap_or_default();

    let est_sub = bus.subscriber(topics::ESTIMATE).unwrap();
    let aiding_sub = bus.subscriber(topics::ESTIMATOR_AIDING).unwrap();
    let health_sub = bus.subscriber(topics::health(Role::Estimator)).unwrap();
    let t0 = Instant::now();
    let mut latest: Option<StateEstimate> = None;
    while !latest.is_some_and(|e| e.is_valid()) {
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "no valid estimate in 20 s; up: {:?}\n{}",
            up.0.try_wait(),
            up_stderr()
        );
        latest = est_sub.latest().unwrap().0.or(latest);
        std::thread::sleep(Duration::from_millis(10));
    }

    // 1. Python reads `estimate` while this test does: the same samples, bit for bit.
    let seen_path = dir.join("seen.json");
    let mut check = py("tests/live_check.py")
        .args(["--namespace", &ns_name, "--seconds", "4", "--out"])
        .arg(&seen_path)
        .spawn()
        .unwrap();
    let mut ours: HashMap<u64, StateEstimate> = HashMap::new();
    let status = collect_while(&mut check, &est_sub, Duration::from_secs(30), |e| {
        ours.insert(e.header.seq, e);
    });
    assert!(status.success(), "live_check.py: {status}");
    let seen: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&seen_path).unwrap()).unwrap();
    eprintln!(
        "python live check: {} estimates in {:.2} s ({:.1}/s; the estimator's health says \
         {:.1}/s), {} lost, latency sent_ns → Python p50 {:.1} µs p99 {:.1} µs max {:.1} µs",
        seen["received"],
        seen["wall_s"].as_f64().unwrap(),
        seen["received_per_s"].as_f64().unwrap(),
        seen["health_published_per_s"].as_f64().unwrap_or(f64::NAN),
        seen["gaps"],
        seen["latency_us"]["p50"].as_f64().unwrap(),
        seen["latency_us"]["p99"].as_f64().unwrap(),
        seen["latency_us"]["max"].as_f64().unwrap(),
    );
    let received = seen["received"].as_u64().unwrap();
    let (first, last) = (
        seen["first_seq"].as_u64().unwrap(),
        seen["last_seq"].as_u64().unwrap(),
    );
    let gaps = seen["gaps"].as_u64().unwrap();
    assert!(received > 3000, "{received} estimates in 4 s");
    assert_eq!(seen["not_increasing"], 0, "sequence numbers went back");
    assert_eq!(
        received + gaps,
        last - first + 1,
        "received + lost ≠ the span"
    );
    assert!(gaps * 100 <= received, "{gaps} of {received} lost");
    assert_eq!(seen["non_finite"], 0);
    assert!(seen["worst_quaternion_norm_error"].as_f64().unwrap() < 1e-9);
    // The estimates of IMU samples come at the IMU's rate by their stamps, and what
    // Python received per second is what the estimator's own health says it published
    // (those and the last state republished while the IMU is late).
    // (At the rate the IMU reader's own health says it published: 1 kHz on a quiet machine,
    // less when the machine holds the simulator off.)
    let stamp_rate = seen["stamp_rate_hz"].as_f64().unwrap();
    let imu_rate = seen["imu_health_published_per_s"]
        .as_f64()
        .expect("live_check.py read two health records of the IMU reader");
    assert!(
        (stamp_rate - imu_rate).abs() < 0.03 * imu_rate,
        "estimates of IMU samples at {stamp_rate} Hz, the IMU reader published {imu_rate}/s"
    );
    let health_rate = seen["health_published_per_s"]
        .as_f64()
        .expect("live_check.py read two health records of the estimator");
    let received_rate = seen["received_per_s"].as_f64().unwrap();
    assert!(
        (received_rate - health_rate).abs() < 0.02 * health_rate,
        "Python {received_rate}/s, health {health_rate}/s"
    );
    assert_eq!(seen["health_role"], "estimator");
    let kept = seen["kept"].as_array().unwrap();
    assert!(kept.len() > 50, "{} kept", kept.len());
    let mut compared = 0;
    for k in kept {
        let seq = k[0].as_u64().unwrap();
        if let Some(e) = ours.get(&seq) {
            assert_eq!(
                k[1].as_str().unwrap(),
                bytes_of(e),
                "estimate {seq} differs"
            );
            compared += 1;
        }
    }
    assert!(
        compared * 10 >= kept.len() * 9,
        "only {compared} of {} compared",
        kept.len()
    );

    // 2. Before a motion-capture source runs, none is fused and the estimate says so.
    let aiding_before = aiding_sub.latest().unwrap().0.expect("an aiding record");
    let mocap_pos = aid_source::NAMES
        .iter()
        .position(|n| *n == "mocap_position")
        .unwrap();
    assert_eq!(aiding_before.sources[mocap_pos].fused, 0);
    // (The subscriber was drained a moment ago: wait for the next estimate.)
    let t0 = Instant::now();
    let e = loop {
        if let (Some(e), _) = est_sub.latest().unwrap() {
            break e;
        }
        assert!(t0.elapsed() < Duration::from_secs(2), "no estimate in 2 s");
        std::thread::sleep(Duration::from_millis(2));
    };
    assert_ne!(e.flags & estimate_flags::MOCAP_STALE, 0);

    // 3. The Python motion-capture source: its frames are fused, its broken ones refused
    // by the estimator's checks and counted, and it holds the topic's writer lock.
    let mut source = py("examples/mocap_source.py")
        .args([
            "--namespace",
            &ns_name,
            "--seconds",
            "7",
            "--nan-every",
            "50",
        ])
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    // Once its frames are fused it holds the writer lock: a Rust publisher and a second
    // Python source are both refused.
    let t0 = Instant::now();
    while aiding_sub
        .latest()
        .unwrap()
        .0
        .map_or(0, |a| a.sources[mocap_pos].fused)
        == 0
    {
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "no Python frame fused"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    // The frames gated until then: the estimate, on the IMU and legs alone since the set
    // started, has drifted from the camera, and takes the camera's pose only after 24
    // frames in a row that move as the IMU does (more than one run of them on a loaded
    // machine, whose Python stamps jitter).
    let gated_at_takeover = health_sub
        .latest()
        .unwrap()
        .0
        .map_or(0, |h| h.rejected_by_reason[RejectReason::Gated.index()]);
    match bus.publisher(topics::MOCAP) {
        Err(PortError::PublisherTaken { .. }) => {}
        other => panic!(
            "a second mocap publisher beside Python's: {:?}",
            other.err()
        ),
    }
    let second = py("examples/mocap_source.py")
        .args(["--namespace", &ns_name, "--seconds", "1"])
        .output()
        .unwrap();
    assert_eq!(second.status.code(), Some(3), "a second Python source");
    let err = String::from_utf8_lossy(&second.stderr);
    assert!(err.contains("already has its writer"), "{err}");
    // A topic whose role runs is never Python's, even for the asking.
    let taken = Command::new(python())
        .env("PYTHONPATH", repo().join("python"))
        .args([
            "-c",
            &format!(
                "import sys\nfrom quadstate import Bus, Namespace, PublisherTaken\n\
                 try:\n    Bus(Namespace({ns_name:?})).publisher('estimate')\n\
                 except PublisherTaken as e:\n    print(e)\n    sys.exit(3)\n"
            ),
        ])
        .output()
        .unwrap();
    assert_eq!(taken.status.code(), Some(3), "Python took `estimate`");
    let text = String::from_utf8_lossy(&taken.stdout);
    assert!(text.contains("belongs to quadstate-estimator"), "{text}");
    let mut fresh = 0;
    let status = collect_while(&mut source, &est_sub, Duration::from_secs(30), |e| {
        if e.flags & estimate_flags::MOCAP_STALE == 0 {
            fresh += 1;
        }
    });
    assert!(status.success(), "mocap_source.py: {status}");
    let mut out = String::new();
    std::io::Read::read_to_string(&mut source.stdout.take().unwrap(), &mut out).unwrap();
    eprintln!("{}", out.trim());
    let words: Vec<&str> = out.split_whitespace().collect();
    let sent: u64 = words[2].parse().unwrap();
    let broken: u64 = words[4].trim_start_matches('(').parse().unwrap();
    assert!(sent > 500 && broken >= 10, "{out}");
    std::thread::sleep(Duration::from_millis(300));
    let aiding_after = aiding_sub.latest().unwrap().0.expect("an aiding record");
    let fused = aiding_after.sources[mocap_pos].fused;
    let health = health_sub.latest().unwrap().0.expect("estimator health");
    let refused_nan = health.rejected_by_reason[RejectReason::NonFinite.index()];
    let too_late = health.rejected_by_reason[RejectReason::TooLate.index()];
    let gated = health.rejected_by_reason[RejectReason::Gated.index()];
    let superseded = health.estimator().mocap_superseded;
    eprintln!(
        "python mocap source: {sent} frames sent, {broken} broken; the estimator fused \
         {fused} positions, refused {refused_nan} as non_finite, {too_late} as too late, \
         {gated} gated, passed over {superseded} while the IMU was silent; {fresh} estimates \
         with motion capture fresh"
    );
    assert_eq!(
        refused_nan, broken,
        "every broken frame refused, and only those"
    );
    // A good frame is fused, or, when the machine held the source or the estimator off for
    // longer than the estimator's history (a loaded CI machine: once 740 of 824 fused),
    // refused as too late, or, while the IMU was silent past its deadline (a loaded machine
    // holding the IMU reader off), passed over for a newer one: each counted, that is the
    // estimator's contract, not a fault of the Python path. Either way it is accounted for.
    // (A broken frame is refused and counted in every case, the equality above: one taken
    // while the IMU was silent once went uncounted, 15 of 16.) Once, on a loaded machine,
    // 719 of 823 good frames were fused and 103 gated.
    // The frames gated while the estimate took the camera over are the contract too.
    assert!(
        (fused + too_late + superseded + gated_at_takeover) * 10 >= (sent - broken) * 9,
        "{fused} fused, {too_late} refused as too late, {superseded} passed over, \
         {gated_at_takeover} gated while taking over, of {} good ({gated} gated in all)",
        sent - broken
    );
    // At least a second of estimates with motion capture fresh (the take-over waits for 24
    // frames that agree with the IMU, so how soon varies from run to run).
    assert!(fresh > 1000, "{fresh} estimates with motion capture fresh");

    // 4. The examples: the estimate printed at 10 Hz (the namespace from the set's config
    // file), the plot written headless.
    let out = ok(
        py("examples/print_estimate.py")
            .args(["--seconds", "2", "--config"])
            .arg(&config)
            .output()
            .unwrap(),
        "print_estimate.py",
    );
    let rows = out
        .lines()
        .filter(|l| {
            l.split_whitespace()
                .next()
                .is_some_and(|w| w.parse::<u64>().is_ok())
        })
        .count();
    assert!((10..=21).contains(&rows), "{rows} rows in 2 s:\n{out}");
    let png = dir.join("pitch_height.png");
    let out = ok(
        py("examples/plot_pitch_height.py")
            .args(["--namespace", &ns_name, "--seconds", "3", "--save"])
            .arg(&png)
            .output()
            .unwrap(),
        "plot_pitch_height.py",
    );
    eprintln!("{}", out.trim());
    let pairs: u64 = out.split_whitespace().nth(1).unwrap().parse().unwrap();
    assert!(pairs > 2000, "{out}");
    let bytes = std::fs::read(&png).unwrap();
    assert!(bytes.starts_with(b"\x89PNG") && bytes.len() > 20_000);

    drop((est_sub, aiding_sub, health_sub, bus));
    let status = common::term_and_wait(&mut up.0);
    assert!(status.success(), "quadstate up: {status}");
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&summary).unwrap()).unwrap();
    // `up` cleaned its namespace up (the client node was dropped before it stopped).
    common::assert_up_left_the_namespace_clean(&s, &ns);
    let _ = py_bin;
    let _ = std::fs::remove_dir_all(&dir);
}
