//! `quadstate replay RUN.mcap|DIR`: republishes a recording's sensor topics (`imu`, `mocap`,
//! `legs`) on the bus of the configuration's namespace at their recorded timing, so the live
//! processes (an estimator, a monitor, Python) run on it as on the robot.
//!
//! Timing: each sample goes out when its recorded `sent_ns` comes round again, scaled by
//! `--speed`. Stamps: by default every `stamp_ns` is moved by the same map as the send times
//! (the samples look live: a consumer's staleness and future-stamp checks hold); with
//! `--keep-stamps` they stay as recorded. Sequence numbers stay as recorded. At a speed
//! other than 1 the samples' physics no longer match their stamps' spacing (a gyro rate is
//! still per real second): for viewing, not for estimating.
//!
//! A topic's writer lock must be free: run it in a namespace where the set's roles that
//! publish these topics (the IMU reader, the receiver, the gait controller) are not running.

use std::path::PathBuf;

use quadstate_bus::{topics, Bus, Stamped};
use quadstate_recording::Payload;
use quadstate_rt::{exit_code, monotonic_now_ns, sleep_until_ns, Shutdown};

#[derive(clap::Args, Debug, Clone)]
pub struct ReplayArgs {
    /// A recording of `quadstate record` (`.mcap`), or a directory of them (read in name
    /// order as one).
    input: PathBuf,
    /// The configuration whose namespace receives the samples.
    #[arg(long, default_value = "config/sim.toml")]
    config: PathBuf,
    /// Playback speed (2 = twice as fast).
    #[arg(long, default_value_t = 1.0)]
    speed: f64,
    /// Keep the recorded stamps (default: moved with the send times, so they look live).
    #[arg(long)]
    keep_stamps: bool,
}

/// A recording's files: the file, or a directory's `.mcap` files in name order.
pub fn recording_files(input: &std::path::Path) -> Vec<PathBuf> {
    if input.is_dir() {
        let mut v: Vec<PathBuf> = std::fs::read_dir(input)
            .map(|d| {
                d.filter_map(|e| e.ok().map(|e| e.path()))
                    .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
                    .collect()
            })
            .unwrap_or_default();
        v.sort();
        v
    } else {
        vec![input.to_path_buf()]
    }
}

pub fn run(args: &ReplayArgs) -> i32 {
    quadstate_bus::quiet_iceoryx2_logs();
    if !(args.speed.is_finite() && args.speed > 0.0) {
        eprintln!(
            "quadstate replay: --speed must be a positive number, got {}",
            args.speed
        );
        return exit_code::CONFIG;
    }
    let config = match quadstate_config::Config::load(&args.config) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("quadstate replay: {e}");
            return exit_code::CONFIG;
        }
    };
    let Ok(ns) = config.bus.namespace() else {
        eprintln!("quadstate replay: invalid namespace");
        return exit_code::CONFIG;
    };
    let files = recording_files(&args.input);
    if files.is_empty() {
        eprintln!(
            "quadstate replay: {} holds no .mcap file",
            args.input.display()
        );
        return exit_code::CONFIG;
    }
    let mut samples = Vec::new();
    for f in &files {
        match quadstate_recording::read(f) {
            Ok(r) => {
                if let Some(d) = &r.damage {
                    eprintln!(
                        "quadstate replay: {}: read up to its damage: {d}",
                        f.display()
                    );
                }
                samples.extend(r.samples.into_iter().filter(|c| {
                    matches!(
                        c.payload,
                        Payload::Imu(_) | Payload::Mocap(_) | Payload::Legs(_)
                    )
                }));
            }
            Err(e) => {
                eprintln!("quadstate replay: {e}");
                return exit_code::CONFIG;
            }
        }
    }
    // In the order they were sent (the file holds them in the order they were received).
    samples.sort_by_key(|c| c.payload.header().sent_ns);
    let Some(first) = samples.first() else {
        eprintln!(
            "quadstate replay: no imu, mocap or legs samples in {}",
            args.input.display()
        );
        return exit_code::CONFIG;
    };
    let shutdown = match Shutdown::install() {
        Ok(s) => s,
        Err(e) => {
            eprintln!("quadstate replay: cannot install signal handlers: {e}");
            return exit_code::BUS;
        }
    };
    let bus = match Bus::open(&ns, "quadstate-replay") {
        Ok(b) => b,
        Err(e) => {
            eprintln!("quadstate replay: {e}");
            return exit_code::BUS;
        }
    };
    // What iceoryx2 no longer does when a node is made (a tool's start may take the time).
    let _ = bus.sweep_dead_nodes();
    let ports = (
        bus.publisher(topics::IMU),
        bus.publisher(topics::MOCAP),
        bus.publisher(topics::LEGS),
        bus.notifier(topics::IMU_EVENT),
    );
    let (mut imu, mut mocap, mut legs, event) = match ports {
        (Ok(a), Ok(b), Ok(c), Ok(d)) => (a, b, c, d),
        (a, b, c, d) => {
            let e = [
                a.err().map(|e| e.to_string()),
                b.err().map(|e| e.to_string()),
                c.err().map(|e| e.to_string()),
                d.err().map(|e| e.to_string()),
            ];
            eprintln!(
                "quadstate replay: {} (is a role that publishes these topics running in namespace {:?}?)",
                e.into_iter().flatten().collect::<Vec<_>>().join("; "),
                ns.as_str()
            );
            return exit_code::BUS;
        }
    };
    let s0 = first.payload.header().sent_ns;
    let t0 = monotonic_now_ns() + 50_000_000;
    let map = |t: u64| t0 as f64 + (t as f64 - s0 as f64) / args.speed;
    let (mut sent, mut failed) = ([0u64; 3], 0u64);
    for c in &samples {
        if shutdown.requested() {
            break;
        }
        let h = c.payload.header();
        sleep_until_ns(map(h.sent_ns).max(0.0) as u64);
        let now = monotonic_now_ns();
        let restamp = |mut x: quadstate_messages::Header| {
            if !args.keep_stamps {
                x.stamp_ns = map(x.stamp_ns).max(0.0) as u64;
            }
            x.sent_ns = now;
            x
        };
        let result = match c.payload {
            Payload::Imu(mut s) => {
                *s.header_mut() = restamp(s.header);
                sent[0] += 1;
                let r = imu.publish_as_is(s);
                event.notify();
                r
            }
            Payload::Mocap(mut s) => {
                *s.header_mut() = restamp(s.header);
                sent[1] += 1;
                mocap.publish_as_is(s)
            }
            Payload::Legs(mut s) => {
                *s.header_mut() = restamp(s.header);
                sent[2] += 1;
                legs.publish_as_is(s)
            }
            _ => Ok(()),
        };
        if result.is_err() {
            failed += 1;
        }
    }
    println!(
        "{}",
        serde_json::json!({
            "input": args.input.display().to_string(),
            "namespace": ns.as_str(),
            "speed": args.speed,
            "published": { "imu": sent[0], "mocap": sent[1], "legs": sent[2] },
            "send_failures": failed,
            "stopped_early": shutdown.requested(),
        })
    );
    exit_code::OK
}
