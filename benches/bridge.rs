//! `cargo bench --bench bridge [-- --rounds N --json F --out DIR --config F --quick]` (after
//! `cargo build --release -p quadstate-proc-bridge`), or `-- --table-from F` to print the
//! tables of a JSON it wrote: the Zenoh bridge measured against the set without it, in rounds
//! that rotate the variants' order. `-- --saturation [--json F]`: one bridge alone at offered
//! rates above the set's ([`saturation`]).
//!
//! Variants, each a fresh `quadstate up` on the simulated robot in a namespace of its own:
//! - `plain`: the set alone;
//! - `recorder`: with `--record` (the cost the bridge is held to);
//! - `bridge_all`: with `--bridge` forwarding every bus topic and every ROS view, and a remote
//!   Zenoh session in this process (peer, explicit loopback endpoint, no scouting) subscribed
//!   to all of them: the estimator's cost, the estimate's latency from its `sent_ns` to the
//!   remote callback, the messages per second the remote side receives, the bridge's drops
//!   and its CPU (utime + stime of its process);
//! - `bridge_1ms`: with `--bridge` on its default topics and `bridge.drain_ms = 1` (the knob
//!   between the estimate's latency to the far side and the bus's cost): the same figures;
//! - `zenoh_mocap`: with `--bridge` taking motion capture in (`mocap.source = "external"`,
//!   `bridge.mocap_in`): the remote session puts a frame every 1/480 s; each frame's latency
//!   is its put time to the bus `mocap` sample's `sent_ns`, matched by frame number;
//! - `udp_mocap`: no bridge, `mocap.source = "udp"` on a loopback port: this process sends
//!   the same stream as packets of the UDP format; each frame's latency is its `send` time to
//!   the bus `mocap` sample's `sent_ns` (receiver, marker fit, publish).
//!
//! Both motion-capture senders show a body standing still while the simulated robot bounds,
//! so the estimator gates their poses: the latency of the input path is what is measured.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use hdrhistogram::Histogram;
use quadstate_bench::e2e::{self, E2eConfig};
use quadstate_bus::{topics, Bus, Namespace};
use quadstate_messages::{MocapSample, Role, StateEstimate};
use quadstate_proc_bridge::zenoh::{self, Wait};
use quadstate_recording::codec;
use quadstate_rt::monitor::new_histogram;
use quadstate_rt::monotonic_now_ns;

/// What one bridge bench run needs.
struct BridgeBench {
    pub exe: PathBuf,
    pub base_config: PathBuf,
    pub work_dir: PathBuf,
    pub wait: &'static str,
    pub probe_core: usize,
    pub warmup: Duration,
    pub measure: Duration,
    pub rounds: u32,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Variant {
    Plain,
    Recorder,
    BridgeAll,
    Bridge1ms,
    ZenohMocap,
    UdpMocap,
}

impl Variant {
    const ALL: [Variant; 6] = [
        Variant::Plain,
        Variant::Recorder,
        Variant::BridgeAll,
        Variant::Bridge1ms,
        Variant::ZenohMocap,
        Variant::UdpMocap,
    ];

    fn name(self) -> &'static str {
        match self {
            Variant::Plain => "plain",
            Variant::Recorder => "recorder",
            Variant::BridgeAll => "bridge_all",
            Variant::Bridge1ms => "bridge_1ms",
            Variant::ZenohMocap => "zenoh_mocap",
            Variant::UdpMocap => "udp_mocap",
        }
    }

    fn has_bridge(self) -> bool {
        matches!(
            self,
            Variant::BridgeAll | Variant::Bridge1ms | Variant::ZenohMocap
        )
    }
}

/// What the side of a run (remote session, senders) measured.
#[derive(Default)]
struct Side {
    /// Estimate `sent_ns` → the remote callback, ns.
    estimate_ns: Option<Histogram<u64>>,
    /// Motion-capture frame sent → bus `mocap` `sent_ns`, ns.
    mocap_ns: Option<Histogram<u64>>,
    frames_sent: u64,
    /// Messages per second at the remote side, by key (topic), over the measured window.
    remote_per_s: BTreeMap<String, f64>,
    remote_total_per_s: f64,
    /// The bridge's CPU over the measured window, fraction of one core.
    bridge_cpu: Option<f64>,
    /// The bridge's own counters at the end (messages put, dropped).
    bridge_put_per_s: Option<f64>,
    bridge_dropped: Option<u64>,
    error: Option<String>,
}

fn free_port(udp: bool) -> std::io::Result<u16> {
    Ok(if udp {
        std::net::UdpSocket::bind("127.0.0.1:0")?
            .local_addr()?
            .port()
    } else {
        std::net::TcpListener::bind("127.0.0.1:0")?
            .local_addr()?
            .port()
    })
}

/// The remote side: a peer that connects to the bridge's endpoint only.
fn remote_session(port: u16) -> anyhow::Result<zenoh::Session> {
    let mut c = zenoh::Config::default();
    for (k, v) in [
        ("mode", "\"peer\"".to_string()),
        ("listen/endpoints", "[]".to_string()),
        ("connect/endpoints", format!("[\"tcp/127.0.0.1:{port}\"]")),
        ("scouting/multicast/enabled", "false".to_string()),
        ("connect/timeout_ms", "-1".to_string()),
        ("connect/exit_on_failure", "false".to_string()),
    ] {
        c.insert_json5(k, &v)
            .map_err(|e| anyhow::anyhow!("remote session config {k}: {e}"))?;
    }
    zenoh::open(c)
        .wait()
        .map_err(|e| anyhow::anyhow!("remote session: {e}"))
}

/// utime + stime of the process started as `quadstate-bridge` with `config` (s).
fn bridge_cpu_s(config: &Path) -> Option<f64> {
    let want = config.to_string_lossy().to_string();
    // SAFETY: sysconf has no preconditions.
    let tck = unsafe { libc::sysconf(libc::_SC_CLK_TCK) }.max(1) as f64;
    for entry in std::fs::read_dir("/proc").ok()?.flatten() {
        let Ok(cmdline) = std::fs::read(entry.path().join("cmdline")) else {
            continue;
        };
        let args: Vec<String> = cmdline
            .split(|b| *b == 0)
            .map(|a| String::from_utf8_lossy(a).to_string())
            .collect();
        if !args
            .first()
            .is_some_and(|a| a.ends_with("quadstate-bridge"))
            || !args.contains(&want)
        {
            continue;
        }
        let stat = std::fs::read_to_string(entry.path().join("stat")).ok()?;
        let rest = stat.rsplit_once(')')?.1;
        let f: Vec<&str> = rest.split_whitespace().collect();
        // After the command: state is field 3, utime 14 and stime 15 (1-based in stat).
        let ticks: f64 = f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?;
        return Some(ticks / tck);
    }
    None
}

/// Every bus topic and every ROS view: the bridge at full rate.
fn all_out_topics() -> Vec<String> {
    let mut v: Vec<String> = topics::all().iter().map(|t| t.name.to_string()).collect();
    v.extend(quadstate_config::BRIDGE_VIEWS.iter().map(|s| s.to_string()));
    v
}

fn overrides(
    variant: Variant,
    zenoh_port: u16,
    udp_port: u16,
) -> Vec<(String, String, toml::Value)> {
    let s = |v: &str| toml::Value::String(v.into());
    let o = |t: &str, k: &str, v: toml::Value| (t.to_string(), k.to_string(), v);
    let listen = toml::Value::Array(vec![s(&format!("tcp/127.0.0.1:{zenoh_port}"))]);
    match variant {
        Variant::Plain | Variant::Recorder => Vec::new(),
        Variant::BridgeAll => vec![
            o("bridge", "listen", listen),
            o(
                "bridge",
                "out_topics",
                toml::Value::Array(all_out_topics().iter().map(|t| s(t)).collect()),
            ),
        ],
        Variant::Bridge1ms => vec![
            o("bridge", "listen", listen),
            o("bridge", "drain_ms", toml::Value::Float(1.0)),
        ],
        Variant::ZenohMocap => vec![
            o("bridge", "listen", listen),
            o("bridge", "mocap_in", toml::Value::Boolean(true)),
            o("mocap", "source", s("external")),
        ],
        Variant::UdpMocap => vec![
            o("mocap", "source", s("udp")),
            o("mocap", "udp_bind", s(&format!("127.0.0.1:{udp_port}"))),
            o(
                "mocap",
                "allowed_sources",
                toml::Value::Array(vec![s("127.0.0.1")]),
            ),
        ],
    }
}

/// Waits for the set's nodes in `ns` (`up` refuses a namespace that has live nodes before
/// it starts, so the side joins after).
fn wait_for_set(ns: &Namespace, stop: &AtomicBool) -> anyhow::Result<()> {
    let t0 = monotonic_now_ns();
    loop {
        let (alive, _) = quadstate_bus::count_nodes(ns)?;
        if alive >= 5 {
            return Ok(());
        }
        if stop.load(Ordering::Relaxed) || monotonic_now_ns() - t0 > 30_000_000_000 {
            anyhow::bail!("the set did not come up in {ns:?}");
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// The side of one run: runs until `stop`, measures after `warmup` from the set's start.
fn side(
    variant: Variant,
    ns: &Namespace,
    config: &Path,
    zenoh_port: u16,
    udp_port: u16,
    warmup: Duration,
    measure: Duration,
    stop: &AtomicBool,
) -> anyhow::Result<Side> {
    let mut out = Side::default();
    if variant == Variant::Plain || variant == Variant::Recorder {
        return Ok(out);
    }
    wait_for_set(ns, stop)?;
    // The window: from a second after the probe's warm-up would start to the end of its
    // measurement (the set is stopped after it: nothing of the stopping is counted).
    let measure_from = monotonic_now_ns() + warmup.as_nanos() as u64 + 1_000_000_000;
    let measure_until = measure_from
        + (measure.as_nanos() as u64)
            .saturating_sub(1_000_000_000)
            .max(500_000_000);
    let bus = Bus::open(ns, "bench-bridge-side")?;
    let mocap_sub = bus.subscriber(topics::MOCAP)?;
    let health_sub = bus.subscriber(topics::health(Role::Bridge))?;
    let session = if variant.has_bridge() {
        Some(remote_session(zenoh_port)?)
    } else {
        None
    };
    // Remote subscriber on everything the bridge puts.
    let counts: Arc<Mutex<BTreeMap<String, u64>>> = Arc::default();
    let est_hist = Arc::new(Mutex::new(new_histogram()));
    let prefix = format!("quadstate/{}/", ns.as_str());
    let _sub = match &session {
        Some(s) => {
            let (c, h, p) = (Arc::clone(&counts), Arc::clone(&est_hist), prefix.clone());
            Some(
                s.declare_subscriber(format!("quadstate/{}/**", ns.as_str()))
                    .callback(move |sample| {
                        let now = monotonic_now_ns();
                        let key = sample.key_expr().as_str();
                        let topic = key.strip_prefix(&p).unwrap_or(key).to_string();
                        if topic == "estimate" && now >= measure_from && now < measure_until {
                            let bytes = sample.payload().to_bytes();
                            if let Ok(e) = codec::decode::<StateEstimate>(&bytes) {
                                let _ = h
                                    .lock()
                                    .unwrap_or_else(|e| e.into_inner())
                                    .record(now.saturating_sub(e.header.sent_ns).max(1));
                            }
                        }
                        *c.lock()
                            .unwrap_or_else(|e| e.into_inner())
                            .entry(topic)
                            .or_default() += 1;
                    })
                    .wait()
                    .map_err(|e| anyhow::anyhow!("remote subscriber: {e}"))?,
            )
        }
        None => None,
    };
    let mocap_key = format!("quadstate/{}/mocap", ns.as_str());
    let zenoh_pub = match (&session, variant) {
        (Some(s), Variant::ZenohMocap) => Some(
            s.declare_publisher(mocap_key)
                .wait()
                .map_err(|e| anyhow::anyhow!("remote publisher: {e}"))?,
        ),
        _ => None,
    };
    let udp = if variant == Variant::UdpMocap {
        let sock = std::net::UdpSocket::bind("127.0.0.1:0")?;
        sock.connect(("127.0.0.1", udp_port))?;
        Some(sock)
    } else {
        None
    };
    let run_config = quadstate_config::Config::load(config).map_err(|e| anyhow::anyhow!("{e}"))?;
    let mut packets = quadstate_proc_mocap::TestSender::new(&run_config);
    const RING: usize = 4096;
    let mut sent_at = vec![(0u64, 0u64); RING];
    let mut mocap_hist = new_histogram();
    let sends = zenoh_pub.is_some() || udp.is_some();
    let period_ns = (1e9 / 480.0) as u64;
    let start = monotonic_now_ns();
    let mut next_send = start;
    let mut frame = 0u64;
    // (time, remote count, bridge CPU, the bridge's health (stamp, put)) at the start of the window and at the newest tick.
    let mut first: Option<(u64, u64, Option<f64>, (u64, u64))> = None;
    let mut last = first;
    let mut next_tick = start;
    let total = |c: &Mutex<BTreeMap<String, u64>>| -> u64 {
        c.lock().unwrap_or_else(|e| e.into_inner()).values().sum()
    };
    let mut per_key_first = BTreeMap::new();
    let mut health_put = None;
    while !stop.load(Ordering::Relaxed) {
        let now = monotonic_now_ns();
        if sends && now >= next_send {
            next_send += period_ns;
            frame += 1;
            let t = monotonic_now_ns();
            let ok = if let Some(p) = &zenoh_pub {
                let m = MocapSample {
                    frame,
                    pos_world_m: [0.0, 0.0, 0.33],
                    world_from_body: [1.0, 0.0, 0.0, 0.0],
                    fit_rms_m: 0.0005,
                    markers_used: 4,
                    flags: quadstate_messages::mocap_flags::FULL_POSE,
                    ..Default::default()
                };
                p.put(codec::encode(&m)).wait().is_ok()
            } else if let Some(s) = &udp {
                let t_s = (t - start) as f64 * 1e-9;
                let mut pk = packets.next_packet(t_s, t);
                pk.frame = frame;
                s.send(&pk.encode()).is_ok()
            } else {
                false
            };
            if ok {
                sent_at[(frame as usize) % RING] = (frame, t);
                out.frames_sent += 1;
            }
        }
        while let Ok(Some(m)) = mocap_sub.receive() {
            let (f, t) = sent_at[(m.frame as usize) % RING];
            if f == m.frame && t >= measure_from && t < measure_until {
                let _ = mocap_hist.record(m.header.sent_ns.saturating_sub(t).max(1));
            }
        }
        while let Ok(Some(h)) = health_sub.receive() {
            health_put = Some((h.header.stamp_ns, h.published, h.bridge().dropped));
        }
        if now >= measure_from && now >= next_tick && now <= measure_until {
            next_tick = now + 250_000_000;
            let sample = (
                now,
                total(&counts),
                bridge_cpu_s(config),
                health_put.map_or((0, 0), |h| (h.0, h.1)),
            );
            if first.is_none() {
                first = Some(sample);
                per_key_first = counts.lock().unwrap_or_else(|e| e.into_inner()).clone();
            } else {
                last = Some(sample);
            }
        }
        std::thread::sleep(Duration::from_micros(200));
    }
    if let (Some(a), Some(b)) = (first, last) {
        let span_s = (b.0 - a.0) as f64 * 1e-9;
        out.remote_total_per_s = (b.1 - a.1) as f64 / span_s;
        let now_counts = counts.lock().unwrap_or_else(|e| e.into_inner()).clone();
        out.remote_per_s = now_counts
            .iter()
            .map(|(k, n)| {
                let n0 = per_key_first.get(k).copied().unwrap_or(0);
                (k.clone(), (n - n0) as f64 / span_s)
            })
            .collect();
        if let (Some(c0), Some(c1)) = (a.2, b.2) {
            out.bridge_cpu = Some((c1 - c0) / span_s);
        }
        // The bridge's own count, over the span of its own health records.
        if variant.has_bridge() && b.3 .0 > a.3 .0 {
            out.bridge_put_per_s =
                Some(b.3 .1.saturating_sub(a.3 .1) as f64 / ((b.3 .0 - a.3 .0) as f64 * 1e-9));
        }
    }
    out.bridge_dropped = health_put.map(|h| h.2);
    if variant.has_bridge() {
        out.estimate_ns = Some(est_hist.lock().unwrap_or_else(|e| e.into_inner()).clone());
    }
    if sends {
        out.mocap_ns = Some(mocap_hist);
    }
    Ok(out)
}

fn q_us(h: &Histogram<u64>, q: f64) -> f64 {
    if h.is_empty() {
        f64::NAN
    } else {
        h.value_at_quantile(q) as f64 / 1e3
    }
}

/// Runs the rounds; returns the JSON of every round and the pooled figures.
fn run(b: &BridgeBench) -> anyhow::Result<serde_json::Value> {
    let pid = std::process::id();
    let record_dir = b.work_dir.join("bridge-bench-record");
    let mut per_round = Vec::new();
    let mut pooled: BTreeMap<&str, Histogram<u64>> = BTreeMap::new();
    let mut pool = |k: &'static str, h: &Histogram<u64>| {
        pooled.entry(k).or_insert_with(new_histogram).add(h).ok();
    };
    for round in 0..b.rounds {
        let mut r = serde_json::Map::new();
        let n = Variant::ALL.len();
        let order: Vec<Variant> = (0..n)
            .map(|i| Variant::ALL[(i + round as usize) % n])
            .collect();
        r.insert(
            "order".into(),
            serde_json::json!(order.iter().map(|v| v.name()).collect::<Vec<_>>()),
        );
        for v in order {
            let zenoh_port = free_port(false)?;
            let udp_port = free_port(true)?;
            let index = Variant::ALL.iter().position(|x| *x == v).unwrap_or(0);
            let namespace = format!("bz-{pid}-{round}{index}");
            let ns = Namespace::new(&namespace)?;
            let c = E2eConfig {
                exe: b.exe.clone(),
                base_config: b.base_config.clone(),
                work_dir: b.work_dir.clone(),
                namespace,
                wait: b.wait,
                hog_core: None,
                probe_core: b.probe_core,
                warmup: b.warmup,
                measure: b.measure,
                up_args: match v {
                    Variant::Recorder => vec!["--record".into(), record_dir.clone().into()],
                    v if v.has_bridge() => vec!["--bridge".into()],
                    _ => Vec::new(),
                },
                overrides: overrides(v, zenoh_port, udp_port),
            };
            let config = e2e::config_path(&c);
            let stop = AtomicBool::new(false);
            let (warmup, measure) = (b.warmup, b.measure);
            let (result, side) = std::thread::scope(|s| {
                let side = std::thread::Builder::new()
                    .name("bench-bridge-side".into())
                    .spawn_scoped(s, || {
                        let r = side(
                            v, &ns, &config, zenoh_port, udp_port, warmup, measure, &stop,
                        );
                        r
                    });
                let result = e2e::run(&c);
                stop.store(true, Ordering::Relaxed);
                let side = match side {
                    Ok(h) => h
                        .join()
                        .unwrap_or_else(|_| Err(anyhow::anyhow!("the side thread panicked"))),
                    Err(e) => Err(anyhow::anyhow!("side thread: {e}")),
                };
                (result, side)
            });
            // The side's node was the last in the namespace: its files go now.
            let _ = quadstate_bus::sweep_dead_nodes(&ns);
            let _ = quadstate_bus::remove_namespace_leftovers(&ns);
            let result = result.map_err(|e| anyhow::anyhow!("bridge bench {}: {e}", v.name()))?;
            let side = side.unwrap_or_else(|e| Side {
                error: Some(format!("{e:#}")),
                ..Side::default()
            });
            let h = &result.reader_to_published_ns;
            pool(
                match v {
                    Variant::Plain => "reader_to_published_plain",
                    Variant::Recorder => "reader_to_published_recorder",
                    Variant::BridgeAll => "reader_to_published_bridge_all",
                    Variant::Bridge1ms => "reader_to_published_bridge_1ms",
                    Variant::ZenohMocap => "reader_to_published_zenoh_mocap",
                    Variant::UdpMocap => "reader_to_published_udp_mocap",
                },
                h,
            );
            if let Some(e) = &side.estimate_ns {
                pool(
                    match v {
                        Variant::BridgeAll => "estimate_to_remote_all_topics",
                        Variant::Bridge1ms => "estimate_to_remote_drain_1ms",
                        _ => "estimate_to_remote_default_topics",
                    },
                    e,
                );
            }
            if let Some(m) = &side.mocap_ns {
                pool(
                    if v == Variant::UdpMocap {
                        "mocap_udp_to_bus"
                    } else {
                        "mocap_zenoh_to_bus"
                    },
                    m,
                );
            }
            r.insert(
                v.name().into(),
                serde_json::json!({
                    "reader_to_published_p50_us": q_us(h, 0.5),
                    "reader_to_published_p99_us": q_us(h, 0.99),
                    "estimates": result.estimates_seen,
                    "estimate_to_remote_p50_us": side.estimate_ns.as_ref().map(|h| q_us(h, 0.5)),
                    "estimate_to_remote_p99_us": side.estimate_ns.as_ref().map(|h| q_us(h, 0.99)),
                    "estimate_to_remote_count": side.estimate_ns.as_ref().map(|h| h.len()),
                    "mocap_to_bus_p50_us": side.mocap_ns.as_ref().map(|h| q_us(h, 0.5)),
                    "mocap_to_bus_p99_us": side.mocap_ns.as_ref().map(|h| q_us(h, 0.99)),
                    "mocap_frames_matched": side.mocap_ns.as_ref().map(|h| h.len()),
                    "mocap_frames_sent": side.frames_sent,
                    "remote_messages_per_s": side.remote_total_per_s,
                    "remote_per_topic_per_s": side.remote_per_s,
                    "bridge_put_per_s": side.bridge_put_per_s,
                    "bridge_dropped": side.bridge_dropped,
                    "bridge_cpu_fraction_of_a_core": side.bridge_cpu,
                    "side_error": side.error,
                }),
            );
            eprintln!("bench: bridge round {} {} done", round + 1, v.name());
        }
        per_round.push(serde_json::Value::Object(r));
    }
    let _ = std::fs::remove_dir_all(&record_dir);
    let delta = |variant: &str, q: &str| {
        let mut v: Vec<f64> = per_round
            .iter()
            .filter_map(|r| {
                Some(
                    r[variant][format!("reader_to_published_{q}_us")].as_f64()?
                        - r["plain"][format!("reader_to_published_{q}_us")].as_f64()?,
                )
            })
            .collect();
        v.sort_by(f64::total_cmp);
        v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
    };
    let median_of = |variant: &str, key: &str| {
        let mut v: Vec<f64> = per_round
            .iter()
            .filter_map(|r| r[variant][key].as_f64())
            .collect();
        v.sort_by(f64::total_cmp);
        v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
    };
    let pooled_json: serde_json::Map<String, serde_json::Value> = pooled
        .iter()
        .map(|(k, h)| {
            (
                (*k).to_string(),
                serde_json::json!({
                    "p50_us": q_us(h, 0.5), "p90_us": q_us(h, 0.9), "p99_us": q_us(h, 0.99),
                    "max_us": if h.is_empty() { f64::NAN } else { h.max() as f64 / 1e3 },
                    "count": h.len(),
                }),
            )
        })
        .collect();
    Ok(serde_json::json!({
        "what": "the Zenoh bridge against the set without it and with the recorder; motion capture in over Zenoh and over UDP; interleaved rounds, variant order rotated",
        "wait": b.wait,
        "measure_s": b.measure.as_secs_f64(),
        "median_p50_delta_us": {
            "recorder": delta("recorder", "p50"), "bridge_all": delta("bridge_all", "p50"),
            "bridge_1ms": delta("bridge_1ms", "p50"), "zenoh_mocap": delta("zenoh_mocap", "p50"),
        },
        "median_p99_delta_us": {
            "recorder": delta("recorder", "p99"), "bridge_all": delta("bridge_all", "p99"),
            "bridge_1ms": delta("bridge_1ms", "p99"), "zenoh_mocap": delta("zenoh_mocap", "p99"),
        },
        "median_remote_messages_per_s": median_of("bridge_all", "remote_messages_per_s"),
        "median_bridge_put_per_s": median_of("bridge_all", "bridge_put_per_s"),
        "median_bridge_cpu_fraction_of_a_core": median_of("bridge_all", "bridge_cpu_fraction_of_a_core"),
        "median_bridge_cpu_mocap_in": median_of("zenoh_mocap", "bridge_cpu_fraction_of_a_core"),
        "median_bridge_cpu_drain_1ms": median_of("bridge_1ms", "bridge_cpu_fraction_of_a_core"),
        "pooled": pooled_json,
        "per_round": per_round,
    }))
}

/// The markdown tables of a JSON this benchmark wrote.
fn tables(j: &serde_json::Value) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let f = |v: &serde_json::Value| v.as_f64().map_or("–".into(), |x| format!("{x:.1}"));
    let _ = writeln!(s, "| path | p50 µs | p90 µs | p99 µs | max µs | count |");
    let _ = writeln!(s, "|---|---|---|---|---|---|");
    for (k, what) in [
        (
            "estimate_to_remote_default_topics",
            "estimate: estimator send → remote Zenoh subscriber (default topics, motion capture in)",
        ),
        (
            "estimate_to_remote_all_topics",
            "estimate: estimator send → remote Zenoh subscriber (every topic)",
        ),
        (
            "estimate_to_remote_drain_1ms",
            "estimate: estimator send → remote Zenoh subscriber (default topics, drain_ms 1)",
        ),
        (
            "mocap_zenoh_to_bus",
            "motion capture in over Zenoh: put → bus `mocap` send",
        ),
        (
            "mocap_udp_to_bus",
            "motion capture in over UDP: send → bus `mocap` send",
        ),
    ] {
        let p = &j["pooled"][k];
        let _ = writeln!(
            s,
            "| {what} | {} | {} | {} | {} | {} |",
            f(&p["p50_us"]),
            f(&p["p90_us"]),
            f(&p["p99_us"]),
            f(&p["max_us"]),
            p["count"]
        );
    }
    let _ = writeln!(
        s,
        "\n| round | plain p50 | recorder p50 | bridge (all) p50 | bridge (1 ms) p50 | plain p99 | recorder p99 | bridge (all) p99 | bridge (1 ms) p99 |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|");
    let g = |v: &serde_json::Value| v.as_f64().map_or("–".into(), |x| format!("{x:.2}"));
    for (i, r) in j["per_round"].as_array().into_iter().flatten().enumerate() {
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} |",
            i + 1,
            g(&r["plain"]["reader_to_published_p50_us"]),
            g(&r["recorder"]["reader_to_published_p50_us"]),
            g(&r["bridge_all"]["reader_to_published_p50_us"]),
            g(&r["bridge_1ms"]["reader_to_published_p50_us"]),
            g(&r["plain"]["reader_to_published_p99_us"]),
            g(&r["recorder"]["reader_to_published_p99_us"]),
            g(&r["bridge_all"]["reader_to_published_p99_us"]),
            g(&r["bridge_1ms"]["reader_to_published_p99_us"]),
        );
    }
    let _ = writeln!(
        s,
        "\nMedian Δ against plain (reader sent_ns → estimator sent_ns), p50: recorder {} µs, bridge \
         (every topic) {} µs, bridge (drain_ms 1) {} µs; p99: recorder {} µs, bridge (every \
         topic) {} µs, bridge (drain_ms 1) {} µs. Every topic: the remote side received {} \
         messages/s (the bridge put {}/s); bridge CPU {} % of a core with every topic, {} % with \
         the default topics and motion capture in at 480 Hz, {} % with drain_ms 1.",
        g(&j["median_p50_delta_us"]["recorder"]),
        g(&j["median_p50_delta_us"]["bridge_all"]),
        g(&j["median_p50_delta_us"]["bridge_1ms"]),
        g(&j["median_p99_delta_us"]["recorder"]),
        g(&j["median_p99_delta_us"]["bridge_all"]),
        g(&j["median_p99_delta_us"]["bridge_1ms"]),
        f(&j["median_remote_messages_per_s"]),
        f(&j["median_bridge_put_per_s"]),
        j["median_bridge_cpu_fraction_of_a_core"]
            .as_f64()
            .map_or("–".into(), |x| format!("{:.1}", x * 100.0)),
        j["median_bridge_cpu_mocap_in"]
            .as_f64()
            .map_or("–".into(), |x| format!("{:.1}", x * 100.0)),
        j["median_bridge_cpu_drain_1ms"]
            .as_f64()
            .map_or("–".into(), |x| format!("{:.1}", x * 100.0)),
    );
    s
}

/// The bus topics the saturation run offers: the set's five streams.
const SATURATION_TOPICS: [&str; 5] = ["imu", "legs", "command", "estimate", "sim/truth"];

/// `--saturation`: one bridge alone (no set) forwarding the five stream topics, fed by this
/// process's own publishers at offered rates far above the set's, with a far side in this
/// process that counts what arrives; the bridge drains every 1 ms (its 64-sample
/// subscriber buffers hold 64 k samples/s per topic at that period). Per offered rate:
/// what the far side received per second, the bridge's puts, its counted drops (bus-side
/// sequence gaps and its queue's) and its CPU. What one bridge sustains is the highest
/// offered rate the far side receives in full (≥ 99 %).
fn saturation(
    exe: &Path,
    base_config: &Path,
    work_dir: &Path,
    rates: &[f64],
    step: Duration,
) -> anyhow::Result<serde_json::Value> {
    use quadstate_messages::{ImuSample, LegCommand, LegState, SimTruth};
    let pid = std::process::id();
    let name = format!("bsat-{pid}");
    let ns = Namespace::new(&name)?;
    let port = free_port(false)?;
    let text = std::fs::read_to_string(base_config)?;
    let mut doc: toml::Table = text.parse()?;
    let mut set = |t: &str, k: &str, v: toml::Value| {
        let mut section = match doc.get(t) {
            Some(toml::Value::Table(x)) => x.clone(),
            _ => toml::Table::new(),
        };
        section.insert(k.into(), v);
        doc.insert(t.into(), toml::Value::Table(section));
    };
    let s = |v: &str| toml::Value::String(v.into());
    set("bus", "namespace", s(&name));
    set("bus", "root_dir", s(quadstate_bus::DEFAULT_ROOT_DIR));
    set(
        "bridge",
        "listen",
        toml::Value::Array(vec![s(&format!("tcp/127.0.0.1:{port}"))]),
    );
    set(
        "bridge",
        "out_topics",
        toml::Value::Array(SATURATION_TOPICS.iter().map(|t| s(t)).collect()),
    );
    set("bridge", "drain_ms", toml::Value::Float(1.0));
    let config = work_dir.join(format!("{name}.toml"));
    std::fs::write(&config, doc.to_string())?;
    // This process's publishers (the bus's topics have no set here to own them).
    let bus = Bus::open(&ns, "bench-saturation")?;
    let mut imu = bus.publisher(topics::IMU)?;
    let mut legs = bus.publisher(topics::LEGS)?;
    let mut command = bus.publisher(topics::COMMAND)?;
    let mut estimate = bus.publisher(topics::ESTIMATE)?;
    let mut truth = bus.publisher(topics::SIM_TRUTH)?;
    let log = std::fs::File::create(work_dir.join(format!("{name}-bridge.log")))?;
    let mut bridge = std::process::Command::new(exe.with_file_name("quadstate-bridge"))
        .arg("--config")
        .arg(&config)
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::null())
        .stderr(log)
        .spawn()?;
    let result = (|| -> anyhow::Result<serde_json::Value> {
        let remote = remote_session(port)?;
        let received = Arc::new(std::sync::atomic::AtomicU64::new(0));
        let r = Arc::clone(&received);
        let _sub = remote
            .declare_subscriber(format!("quadstate/{name}/**"))
            .callback(move |_| {
                r.fetch_add(1, Ordering::Relaxed);
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("far side subscriber: {e}"))?;
        let health = bus.subscriber(topics::health(Role::Bridge))?;
        let newest = || {
            let mut last = None;
            let t0 = monotonic_now_ns();
            while monotonic_now_ns() - t0 < 2_000_000_000 {
                while let Ok(Some(h)) = health.receive() {
                    last = Some(h);
                }
                if last.is_some() {
                    break;
                }
                std::thread::sleep(Duration::from_millis(20));
            }
            last.ok_or_else(|| anyhow::anyhow!("no bridge health within 2 s"))
        };
        // Until the far side gets what is offered.
        let t0 = monotonic_now_ns();
        while received.load(Ordering::Relaxed) == 0 {
            anyhow::ensure!(
                monotonic_now_ns() - t0 < 20_000_000_000,
                "the far side received nothing in 20 s"
            );
            imu.publish_now(ImuSample::default(), monotonic_now_ns).ok();
            std::thread::sleep(Duration::from_millis(10));
        }
        let mut steps = Vec::new();
        for &rate in rates {
            // Batches every 1 ms, the topics in turn.
            let per_ms = rate / 1000.0;
            let mut owed = 0.0;
            let mut offered = 0u64;
            let (h0, cpu0, got0) = (
                newest()?,
                bridge_cpu_s(&config),
                received.load(Ordering::Relaxed),
            );
            let start = monotonic_now_ns();
            let mut next = start;
            let mut k = 0usize;
            while monotonic_now_ns() - start < step.as_nanos() as u64 {
                owed += per_ms;
                while owed >= 1.0 {
                    owed -= 1.0;
                    let now = monotonic_now_ns;
                    let sent = match k % SATURATION_TOPICS.len() {
                        0 => imu.publish_now(ImuSample::default(), now).is_ok(),
                        1 => legs.publish_now(LegState::default(), now).is_ok(),
                        2 => command.publish_now(LegCommand::default(), now).is_ok(),
                        3 => estimate.publish_now(StateEstimate::default(), now).is_ok(),
                        _ => truth.publish_now(SimTruth::default(), now).is_ok(),
                    };
                    offered += u64::from(sent);
                    k += 1;
                }
                next += 1_000_000;
                let wait = next.saturating_sub(monotonic_now_ns());
                std::thread::sleep(Duration::from_nanos(wait));
            }
            let secs = (monotonic_now_ns() - start) as f64 * 1e-9;
            // What is in flight arrives.
            std::thread::sleep(Duration::from_millis(300));
            let (h1, cpu1, got1) = (
                newest()?,
                bridge_cpu_s(&config),
                received.load(Ordering::Relaxed),
            );
            let got = (got1 - got0) as f64;
            let row = serde_json::json!({
                "offered_per_s": offered as f64 / secs,
                "received_per_s": got / secs,
                "received_fraction": got / (offered.max(1) as f64),
                "bridge_put_per_s": (h1.published - h0.published) as f64 / secs,
                "bridge_dropped": h1.bridge().dropped - h0.bridge().dropped,
                "bridge_lost_in_gaps": h1.bridge().lost_in_gaps - h0.bridge().lost_in_gaps,
                "bridge_cpu": match (cpu0, cpu1) {
                    (Some(a), Some(b)) => Some((b - a) / (secs + 0.3)),
                    _ => None,
                },
            });
            eprintln!("bench: bridge saturation {row}");
            steps.push(row);
        }
        let sustained = steps
            .iter()
            .filter(|r| r["received_fraction"].as_f64().unwrap_or(0.0) >= 0.99)
            .filter_map(|r| r["received_per_s"].as_f64())
            .fold(0.0, f64::max);
        Ok(serde_json::json!({
            "topics": SATURATION_TOPICS,
            "drain_ms": 1.0,
            "step_s": step.as_secs_f64(),
            "steps": steps,
            "sustained_per_s": sustained,
        }))
    })();
    let _ = bridge.kill();
    let _ = bridge.wait();
    drop((imu, legs, command, estimate, truth, bus));
    let _ = quadstate_bus::sweep_dead_nodes(&ns);
    let _ = quadstate_bus::remove_namespace_leftovers(&ns);
    result
}

fn saturation_table(j: &serde_json::Value) -> String {
    let mut t = String::from(
        "| offered msg/s | received at the far side msg/s | received | bridge put msg/s | dropped (counted) | bridge CPU |\n|---|---|---|---|---|---|\n",
    );
    for r in j["steps"].as_array().into_iter().flatten() {
        let f = |k: &str| r[k].as_f64().unwrap_or(f64::NAN);
        t += &format!(
            "| {:.0} | {:.0} | {:.1} % | {:.0} | {} | {:.1} % |\n",
            f("offered_per_s"),
            f("received_per_s"),
            100.0 * f("received_fraction"),
            f("bridge_put_per_s"),
            r["bridge_dropped"],
            100.0 * f("bridge_cpu"),
        );
    }
    t += &format!(
        "\nSustained (received ≥ 99 % of what was offered): {:.0} messages/s.\n",
        j["sustained_per_s"].as_f64().unwrap_or(0.0)
    );
    t
}

struct Args {
    rounds: u32,
    json: Option<PathBuf>,
    out: PathBuf,
    config: PathBuf,
    quick: bool,
    table_from: Option<PathBuf>,
    saturation: bool,
}

fn args() -> anyhow::Result<Args> {
    let mut a = Args {
        rounds: 4,
        json: None,
        out: PathBuf::from("target/bench-bridge"),
        config: PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/config/sim.toml")),
        quick: false,
        table_from: None,
        saturation: false,
    };
    let mut it = std::env::args().skip(1);
    while let Some(k) = it.next() {
        let mut value = || {
            it.next()
                .ok_or_else(|| anyhow::anyhow!("{k} needs a value"))
        };
        match k.as_str() {
            // What `cargo bench` passes to every benchmark.
            "--bench" => {}
            "--rounds" => a.rounds = value()?.parse()?,
            "--json" => a.json = Some(value()?.into()),
            "--out" => a.out = value()?.into(),
            "--config" => a.config = value()?.into(),
            "--table-from" => a.table_from = Some(value()?.into()),
            "--quick" => a.quick = true,
            "--saturation" => a.saturation = true,
            other => anyhow::bail!(
                "unknown argument {other:?} (--rounds N, --json F, --out DIR, --config F, --quick, \
                 --table-from F, --saturation)"
            ),
        }
    }
    Ok(a)
}

fn main() -> anyhow::Result<()> {
    let a = args()?;
    if let Some(path) = &a.table_from {
        let j: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(path)?)?;
        if j.get("steps").is_some() {
            print!("{}", saturation_table(&j));
        } else {
            print!("{}", tables(&j));
        }
        return Ok(());
    }
    quadstate_bus::quiet_iceoryx2_logs();
    let exe = PathBuf::from(env!("CARGO_BIN_EXE_quadstate"));
    let bridge = exe.with_file_name("quadstate-bridge");
    anyhow::ensure!(
        bridge.is_file(),
        "{} is not there: cargo build --release -p quadstate-proc-bridge",
        bridge.display()
    );
    let config = quadstate_config::Config::load(&a.config).map_err(|e| anyhow::anyhow!("{e}"))?;
    // The far side lives on another computer: here its Zenoh threads (spawned later, they
    // inherit this) at least stay off the estimator's core, as the set's own processes do.
    if config.estimator.exclusive_core {
        quadstate_rt::avoid_core(config.estimator.core).map_err(|e| anyhow::anyhow!("{e}"))?;
    }
    let probe_core = quadstate_rt::available_cores()
        .into_iter()
        .find(|c| *c != config.estimator.core)
        .unwrap_or(config.estimator.core);
    std::fs::create_dir_all(&a.out)?;
    if a.saturation {
        let rates = [8_000.0, 16_000.0, 32_000.0, 64_000.0, 128_000.0, 256_000.0];
        let step = if a.quick {
            Duration::from_secs(1)
        } else {
            Duration::from_secs(4)
        };
        let j = saturation(&exe, &a.config, &a.out, &rates, step)?;
        print!("{}", saturation_table(&j));
        if let Some(path) = &a.json {
            std::fs::write(path, serde_json::to_string_pretty(&j)?)?;
        }
        return Ok(());
    }
    let started = std::time::Instant::now();
    let (warmup, measure) = if a.quick {
        (Duration::from_millis(500), Duration::from_secs(3))
    } else {
        (Duration::from_secs(1), Duration::from_secs(12))
    };
    let mut j = run(&BridgeBench {
        exe,
        base_config: a.config.clone(),
        work_dir: a.out.clone(),
        wait: config.estimator.wait.as_str(),
        probe_core,
        warmup,
        measure,
        rounds: a.rounds,
    })?;
    j["duration_s"] = serde_json::json!(started.elapsed().as_secs_f64());
    j["quick"] = serde_json::json!(a.quick);
    print!("{}", tables(&j));
    if let Some(path) = &a.json {
        std::fs::write(path, serde_json::to_string_pretty(&j)?)?;
    }
    Ok(())
}
