//! `quadstate top`: attaches to a running namespace (from `up` or from systemd) as one more
//! subscriber and shows, refreshed each interval: per topic its rate, publishers and
//! subscribers, sequence gaps and latency from the samples' headers; per role its health
//! (flags, deadline misses, resets, gated updates, restarts seen), the estimator's compute
//! time and the gait's state. `--once` prints one window and exits, `--json` as JSON.
//!
//! Latency columns: `sent−stamp` is the publisher's own delay (time of validity to publish);
//! `rx−sent` is the hop to this monitor, which includes its own polling (every 1 ms), so it
//! bounds the bus's hop from above.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::PathBuf;
use std::time::Duration;

use hdrhistogram::Histogram;
use quadstate_bus::{topics, Bus, Namespace, Stamped, Sub, Topic, ZeroCopySend};
use quadstate_messages::{health_flags, Health, Role, RoleCounters};
use quadstate_rt::monitor::{new_latency_histogram, Percentiles};
use quadstate_rt::{exit_code, monotonic_now_ns, Shutdown};

#[derive(clap::Args, Debug, Clone)]
pub struct TopArgs {
    /// The set's configuration (its namespace and bus root are used).
    #[arg(long, default_value = "config/sim.toml")]
    config: PathBuf,
    /// One window, printed once, then exit.
    #[arg(long)]
    once: bool,
    /// Print the window as JSON (with `--once`: one document; else one per line).
    #[arg(long)]
    json: bool,
    /// Window length, ms.
    #[arg(long, default_value_t = 1000)]
    interval_ms: u64,
}

/// One topic's window.
#[derive(Debug, Default, Clone)]
struct TopicWindow {
    received: u64,
    lost: u64,
    last_seq: Option<u64>,
    publishers: usize,
    subscribers: usize,
    sent_minus_stamp: Option<Histogram<u64>>,
    rx_minus_sent: Option<Histogram<u64>>,
}

/// A subscriber of any topic, as the monitor polls it.
trait Watch {
    fn name(&self) -> &'static str;
    /// Takes what came; `health` gets the record when the topic is a health topic.
    fn poll(&mut self, w: &mut TopicWindow, health: &mut dyn FnMut(Health));
    fn ports(&self) -> (usize, usize);
}

struct Watched<P: core::fmt::Debug + ZeroCopySend + Copy + Stamped + 'static> {
    name: &'static str,
    sub: Sub<P>,
    as_health: fn(&P) -> Option<Health>,
}

impl<P: core::fmt::Debug + ZeroCopySend + Copy + Stamped + 'static> Watch for Watched<P> {
    fn name(&self) -> &'static str {
        self.name
    }

    fn poll(&mut self, w: &mut TopicWindow, health: &mut dyn FnMut(Health)) {
        while let Ok(Some(s)) = self.sub.receive() {
            let rx = monotonic_now_ns();
            let h = *s.header();
            w.received += 1;
            if let Some(last) = w.last_seq {
                if h.seq > last + 1 {
                    w.lost += h.seq - last - 1;
                }
            }
            w.last_seq = Some(h.seq);
            let rec = |slot: &mut Option<Histogram<u64>>, v: u64| {
                slot.get_or_insert_with(new_latency_histogram)
                    .saturating_record(v.max(1));
            };
            rec(
                &mut w.sent_minus_stamp,
                h.sent_ns.saturating_sub(h.stamp_ns),
            );
            rec(&mut w.rx_minus_sent, rx.saturating_sub(h.sent_ns));
            if let Some(hr) = (self.as_health)(&s) {
                health(hr);
            }
        }
    }

    fn ports(&self) -> (usize, usize) {
        self.sub.ports()
    }
}

fn watch<P: core::fmt::Debug + ZeroCopySend + Copy + Stamped + 'static>(
    bus: &Bus,
    topic: Topic<P>,
    as_health: fn(&P) -> Option<Health>,
) -> Result<Box<dyn Watch>, String> {
    Ok(Box::new(Watched {
        name: topic.name(),
        sub: bus.subscriber(topic).map_err(|e| e.to_string())?,
        as_health,
    }))
}

fn no_health<P>(_: &P) -> Option<Health> {
    None
}

/// What top knows of a role across windows.
#[derive(Debug, Default, Clone, Copy)]
struct RoleSeen {
    last: Option<Health>,
    last_rx_ns: u64,
    /// Restarts seen: the health's sequence numbers starting again.
    restarts: u64,
}

fn flag_names(flags: u32) -> Vec<&'static str> {
    health_flags::ALL
        .iter()
        .filter(|(_, bit)| flags & bit != 0)
        .map(|(n, _)| *n)
        .collect()
}

fn percentiles_us(h: &Option<Histogram<u64>>) -> serde_json::Value {
    h.as_ref().map_or(serde_json::Value::Null, |h| {
        let p = Percentiles::of(h);
        serde_json::json!({ "p50": p.p50 as f64 / 1e3, "p99": p.p99 as f64 / 1e3 })
    })
}

fn role_json(role: Role, seen: &RoleSeen, now: u64) -> serde_json::Value {
    let Some(h) = seen.last else {
        return serde_json::json!({ "state": "absent" });
    };
    let age_s = now.saturating_sub(seen.last_rx_ns) as f64 * 1e-9;
    let mut j = serde_json::json!({
        "state": if age_s > 1.0 { "silent" } else { "reporting" },
        "health_age_s": age_s,
        "flags": flag_names(h.flags),
        "cycles": h.cycles,
        "published": h.published,
        "rejected_inputs": h.rejected_inputs,
        "deadline_misses": h.deadline_misses,
        "overruns": h.overruns,
        "restarts_seen": seen.restarts,
        "compute_us": { "p50": h.compute_ns[0] as f64 / 1e3, "p99": h.compute_ns[1] as f64 / 1e3 },
    });
    let counters: serde_json::Map<String, serde_json::Value> = match h.counters() {
        Some(c) => RoleCounters::names(role)
            .iter()
            .zip(c.values())
            .map(|(n, v)| (n.to_string(), v.into()))
            .collect(),
        None => serde_json::Map::new(),
    };
    j["counters"] = counters.into();
    j
}

/// One window: every topic's figures, every role's health.
fn snapshot(
    ns: &Namespace,
    windows: &BTreeMap<&'static str, TopicWindow>,
    roles: &BTreeMap<&'static str, RoleSeen>,
    window_s: f64,
    now: u64,
) -> serde_json::Value {
    let topics: serde_json::Map<String, serde_json::Value> = windows
        .iter()
        .map(|(name, w)| {
            (
                name.to_string(),
                serde_json::json!({
                    "rate_hz": w.received as f64 / window_s,
                    "publishers": w.publishers,
                    "subscribers": w.subscribers,
                    "lost_in_gaps": w.lost,
                    "sent_minus_stamp_us": percentiles_us(&w.sent_minus_stamp),
                    "rx_minus_sent_us": percentiles_us(&w.rx_minus_sent),
                }),
            )
        })
        .collect();
    let role_map: serde_json::Map<String, serde_json::Value> = Role::ALL
        .iter()
        .map(|r| {
            let seen = roles.get(r.name()).copied().unwrap_or_default();
            (r.name().to_string(), role_json(*r, &seen, now))
        })
        .collect();
    serde_json::json!({
        "namespace": ns.as_str(),
        "window_s": window_s,
        "topics": topics,
        "roles": role_map,
    })
}

fn render(j: &serde_json::Value) -> String {
    let mut out = String::new();
    let f =
        |v: &serde_json::Value, d: usize| v.as_f64().map_or("–".into(), |x| format!("{x:.d$}"));
    out += &format!(
        "quadstate top — namespace {}, window {} s\n\n",
        j["namespace"].as_str().unwrap_or("?"),
        f(&j["window_s"], 1)
    );
    out += &format!(
        "{:<20} {:>8} {:>4} {:>4} {:>6} {:>17} {:>17}\n",
        "TOPIC", "RATE/s", "PUB", "SUB", "LOST", "SENT−STAMP p50/99", "RX−SENT p50/99 µs"
    );
    if let Some(t) = j["topics"].as_object() {
        for (name, v) in t {
            let pair = |k: &str| format!("{}/{}", f(&v[k]["p50"], 1), f(&v[k]["p99"], 1));
            out += &format!(
                "{:<20} {:>8} {:>4} {:>4} {:>6} {:>17} {:>17}\n",
                name,
                f(&v["rate_hz"], 1),
                v["publishers"].to_string(),
                v["subscribers"].to_string(),
                v["lost_in_gaps"].to_string(),
                pair("sent_minus_stamp_us"),
                pair("rx_minus_sent_us")
            );
        }
    }
    out += &format!(
        "\n{:<10} {:<10} {:<28} {:>7} {:>8} {:>9}  {}\n",
        "ROLE", "STATE", "FLAGS", "MISSES", "RESTARTS", "CPU p50µs", "COUNTERS"
    );
    if let Some(r) = j["roles"].as_object() {
        for (name, v) in r {
            let flags = v["flags"]
                .as_array()
                .map(|a| {
                    a.iter()
                        .filter_map(|x| x.as_str())
                        .collect::<Vec<_>>()
                        .join(",")
                })
                .unwrap_or_default();
            let counters = v["counters"]
                .as_object()
                .map(|m| {
                    m.iter()
                        .map(|(k, x)| format!("{k}={x}"))
                        .collect::<Vec<_>>()
                        .join(" ")
                })
                .unwrap_or_default();
            out += &format!(
                "{:<10} {:<10} {:<28} {:>7} {:>8} {:>9}  {}\n",
                name,
                v["state"].as_str().unwrap_or(""),
                flags,
                v["deadline_misses"]
                    .as_u64()
                    .map_or("–".into(), |x| x.to_string()),
                v["restarts_seen"]
                    .as_u64()
                    .map_or("–".into(), |x| x.to_string()),
                f(&v["compute_us"]["p50"], 1),
                counters
            );
        }
    }
    out
}

pub fn run(args: &TopArgs) -> i32 {
    quadstate_bus::quiet_iceoryx2_logs();
    let config = match quadstate_config::Config::load(&args.config) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("quadstate top: {e}");
            return exit_code::CONFIG;
        }
    };
    let ns = match config.bus.namespace() {
        Ok(n) => n,
        Err(e) => {
            eprintln!("quadstate top: {e}");
            return exit_code::CONFIG;
        }
    };
    match watch_namespace(&ns, args) {
        Ok(()) => exit_code::OK,
        Err(e) => {
            eprintln!("quadstate top: {e}");
            exit_code::BUS
        }
    }
}

fn watch_namespace(ns: &Namespace, args: &TopArgs) -> Result<(), String> {
    let shutdown = Shutdown::install().map_err(|e| e.to_string())?;
    let bus = Bus::open(ns, "quadstate-top").map_err(|e| e.to_string())?;
    // The dead nodes' ports would count as publishers and subscribers here (iceoryx2 no
    // longer sweeps when a node is made; a tool's start may take the time).
    let _ = bus.sweep_dead_nodes();
    let health_of = |h: &Health| Some(*h);
    let mut watches: Vec<Box<dyn Watch>> = vec![
        watch(&bus, topics::IMU, no_health)?,
        watch(&bus, topics::MOCAP, no_health)?,
        watch(&bus, topics::LEGS, no_health)?,
        watch(&bus, topics::COMMAND, no_health)?,
        watch(&bus, topics::ESTIMATE, no_health)?,
        watch(&bus, topics::ESTIMATE_SMOOTHED, no_health)?,
        watch(&bus, topics::SIM_TRUTH, no_health)?,
        watch(&bus, topics::ESTIMATOR_AIDING, no_health)?,
    ];
    for r in Role::ALL {
        watches.push(watch(&bus, topics::health(r), health_of)?);
    }
    let mut roles: BTreeMap<&'static str, RoleSeen> = BTreeMap::new();
    // What was queued before the first window (a health topic's history sample, samples
    // since the subscribers connected) is no window's: the roles' health is kept, the
    // figures are not.
    {
        let now = monotonic_now_ns();
        let mut discard = TopicWindow::default();
        for w in watches.iter_mut() {
            w.poll(&mut discard, &mut |h: Health| {
                if let Some(role) = h.role() {
                    let seen = roles.entry(role.name()).or_default();
                    seen.last = Some(h);
                    seen.last_rx_ns = h.header.stamp_ns.min(now);
                }
            });
        }
    }
    let interval_ns = args.interval_ms.max(100) * 1_000_000;
    let mut stdout = std::io::stdout();
    if !args.once && !args.json {
        // The alternate screen, so the terminal is as it was after Ctrl-C.
        let _ = write!(stdout, "\x1b[?1049h\x1b[?25l");
    }
    let result = loop {
        let start = monotonic_now_ns();
        let mut windows: BTreeMap<&'static str, TopicWindow> = BTreeMap::new();
        while monotonic_now_ns() - start < interval_ns && !shutdown.requested() {
            let now = monotonic_now_ns();
            for w in watches.iter_mut() {
                let win = windows.entry(w.name()).or_default();
                w.poll(win, &mut |h: Health| {
                    if let Some(role) = h.role() {
                        let seen = roles.entry(role.name()).or_default();
                        if seen.last.is_some_and(|l| h.header.seq < l.header.seq) {
                            seen.restarts += 1;
                        }
                        seen.last = Some(h);
                        seen.last_rx_ns = h.header.stamp_ns.min(now);
                    }
                });
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        let now = monotonic_now_ns();
        for w in &watches {
            if let Some(win) = windows.get_mut(w.name()) {
                (win.publishers, win.subscribers) = w.ports();
            }
        }
        let window_s = (now - start) as f64 * 1e-9;
        let j = snapshot(ns, &windows, &roles, window_s, now);
        let text = if args.json {
            if args.once {
                serde_json::to_string_pretty(&j).unwrap_or_default() + "\n"
            } else {
                serde_json::to_string(&j).unwrap_or_default() + "\n"
            }
        } else if args.once {
            render(&j)
        } else {
            format!("\x1b[H\x1b[2J{}\n(Ctrl-C to quit)", render(&j))
        };
        if write!(stdout, "{text}")
            .and_then(|()| stdout.flush())
            .is_err()
        {
            break Ok(());
        }
        if args.once || shutdown.requested() {
            break Ok(());
        }
    };
    if !args.once && !args.json {
        let _ = write!(stdout, "\x1b[?25h\x1b[?1049l");
        let _ = stdout.flush();
    }
    result
}
