//! `quadstate-bridge`: chosen topics of the bus out to Zenoh, and motion capture in, so the
//! motion-capture PC, people's laptops and ROS 2 software on other computers reach the set.
//!
//! Contract:
//! - **Keys and payloads** ([`keys`]): bus topic `t` of namespace `ns` is the key
//!   `<bridge.key_prefix>/<ns>/<t>`, carrying the recorder's CDR message
//!   (`quadstate_msgs/msg/<Type>`, every field, header included) with the encoding
//!   `application/cdr;quadstate_msgs/msg/<Type>`; `ros/imu`, `ros/mocap`, `ros/odometry` carry
//!   the recorder's standard ROS 2 views. Which topics go out is `bridge.out_topics`.
//! - **Motion capture in** (`bridge.mocap_in`, with `mocap.source = "external"`): a
//!   `quadstate_msgs/msg/MocapSample` put on `<prefix>/<ns>/mocap` is published as `mocap` on
//!   the bus, stamped at its receipt here − `mocap.latency_s` (the sender's clock is another
//!   computer's: it is not used), its frame number and pose as sent; the estimator checks it
//!   as it checks any pose. A message that does not decode is refused and counted.
//! - **Never in the way**: one more subscriber on the bus (only the topics it forwards),
//!   drained in a batch every `bridge.drain_ms` at normal priority off the estimator's core.
//!   What goes out waits in one bounded queue (`bridge.queue_messages`) for the Zenoh thread;
//!   a full queue drops the oldest message and counts it. The Zenoh thread's puts wait
//!   (`CongestionControl::Block`) when the network does not take them, so congestion backs
//!   up into that queue, where the oldest is dropped and counted (Zenoh's own drop mode
//!   drops the newest, uncounted). The price: the slowest peer paces every peer. A peer
//!   whose link takes nothing for `bridge.stalled_peer_close_ms` is disconnected (what
//!   Zenoh still held for that link, at most its two 64 KiB batches, goes with it
//!   uncounted), and reconnects. The bus side waits for neither, so a slow or absent
//!   network never reaches the bus.
//! - **Reconnects on its own**: the session keeps retrying its `bridge.connect` endpoints and
//!   accepts peers on `bridge.listen` for as long as it runs.
//! - `health/bridge` counts what was put (`published`), dropped (the network side behind),
//!   lost in sequence gaps (the bridge's own bus side behind), received, refused, the puts
//!   Zenoh refused and the peers connected now; `INPUT_STALE` while motion capture in
//!   is on and nothing came for a second.

pub mod keys;

/// The Zenoh crate this bridge is built with (for tests and benchmarks that need the far side).
pub use zenoh;

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, PoisonError};
use std::time::Duration;

use keys::{Carries, OutKey};
use quadstate_bus::{topics, Bus};
use quadstate_config::{BridgeSection, Config};
use quadstate_messages::{health_flags, BridgeCounters, Health, MocapSample, Role, RoleCounters};
use quadstate_recording::views::{self, View};
use quadstate_recording::{
    codec,
    tap::{SeqGaps, Tap},
    Payload,
};
use quadstate_rt::health::HealthReporter;
use quadstate_rt::systemd::SystemdLink;
use quadstate_rt::task::{RoleLoop, Turn};
use quadstate_rt::{monotonic_now_ns, ExitError, Shutdown};
use zenoh::Wait;

/// Inbound motion-capture frames waiting for the bus side at most (a second at 256 Hz;
/// more only if the bus loop stalls): past that the oldest goes, counted.
const IN_QUEUE: usize = 256;
/// Motion capture in is stale (`INPUT_STALE`) after this long without a frame, ns.
const IN_STALE_NS: u64 = 1_000_000_000;
/// Messages the Zenoh thread takes from the queue at a time.
const PUT_BATCH: usize = 32;
/// How often the Zenoh thread counts its peers, ns.
const PEERS_EVERY_NS: u64 = 200_000_000;
/// How long one attempt of a client to open its session waits for its router, ms (the
/// Zenoh thread tries again until it is there or the bridge stops).
const CLIENT_OPEN_TIMEOUT_MS: u64 = 1000;

/// Why the bridge could not start.
#[derive(Debug, thiserror::Error)]
pub enum BridgeError {
    #[error("bridge.{key}: Zenoh does not take it: {detail}")]
    Config { key: &'static str, detail: String },
    #[error("cannot open the Zenoh session (listen {listen:?}, connect {connect:?}): {cause}")]
    Open {
        listen: Vec<String>,
        connect: Vec<String>,
        cause: zenoh::Error,
    },
    #[error("cannot declare the Zenoh {what} of {key}: {cause}")]
    Declare {
        what: &'static str,
        key: String,
        cause: zenoh::Error,
    },
    #[error("cannot start the bridge's Zenoh thread: {0}")]
    Thread(std::io::Error),
}

/// The Zenoh configuration of `[bridge]`: its mode and endpoints, multicast scouting as
/// configured, connection retries from 0.2 s up to 2 s, and never an exit because a peer
/// is absent.
pub fn zenoh_config(b: &BridgeSection) -> Result<zenoh::Config, BridgeError> {
    let mut c = zenoh::Config::default();
    let json = |v: serde_json::Value| v.to_string();
    // A client waits in `open` for its router: a bounded wait, retried by the Zenoh thread
    // (which can then stop), instead of one that never returns.
    let open_timeout_ms = match b.mode {
        quadstate_config::ZenohMode::Client => CLIENT_OPEN_TIMEOUT_MS.to_string(),
        quadstate_config::ZenohMode::Peer => "-1".to_string(),
    };
    let close_us = (b.stalled_peer_close_ms * 1e3).round().max(1.0) as u64;
    let entries: [(&'static str, String); 9] = [
        ("mode", json(serde_json::json!(b.mode.as_str()))),
        ("listen/endpoints", json(serde_json::json!(b.listen))),
        ("connect/endpoints", json(serde_json::json!(b.connect))),
        (
            "scouting/multicast/enabled",
            json(serde_json::json!(b.multicast_scouting)),
        ),
        // Only the configured endpoints (and multicast when asked): no peer learns of
        // others through this bridge, nor this bridge of them.
        ("scouting/gossip/enabled", "false".into()),
        (
            "connect/retry",
            "{period_init_ms: 200, period_max_ms: 2000, period_increase_factor: 2}".into(),
        ),
        ("connect/exit_on_failure", "false".into()),
        // A peer retries for ever (0 would try each endpoint once), and its open returns at
        // once and connects in the background.
        ("connect/timeout_ms", open_timeout_ms),
        (
            "transport/link/tx/queue/congestion_control/block/wait_before_close",
            close_us.to_string(),
        ),
    ];
    for (key, value) in entries {
        c.insert_json5(key, &value)
            .map_err(|e| BridgeError::Config {
                key,
                detail: e.to_string(),
            })?;
    }
    Ok(c)
}

/// A bounded queue that drops its oldest entry when full (and says so).
struct DropOldest<T> {
    items: Mutex<VecDeque<T>>,
    ready: Condvar,
    cap: usize,
}

impl<T> DropOldest<T> {
    fn new(cap: usize) -> Self {
        Self {
            items: Mutex::new(VecDeque::with_capacity(cap.min(1 << 16))),
            ready: Condvar::new(),
            cap: cap.max(1),
        }
    }

    /// Adds `item`; true when the oldest had to go for it.
    fn push(&self, item: T) -> bool {
        let mut q = self.items.lock().unwrap_or_else(PoisonError::into_inner);
        let dropped = q.len() >= self.cap && q.pop_front().is_some();
        q.push_back(item);
        drop(q);
        self.ready.notify_one();
        dropped
    }

    /// Everything queued, waiting up to `timeout` for something.
    fn take_all(&self, timeout: Duration, into: &mut Vec<T>) {
        self.take_up_to(timeout, usize::MAX, into);
    }

    /// The oldest `max` queued at most, waiting up to `timeout` for something.
    fn take_up_to(&self, timeout: Duration, max: usize, into: &mut Vec<T>) {
        let q = self.items.lock().unwrap_or_else(PoisonError::into_inner);
        let (mut q, _) = self
            .ready
            .wait_timeout_while(q, timeout, |q| q.is_empty())
            .unwrap_or_else(PoisonError::into_inner);
        let n = q.len().min(max);
        into.extend(q.drain(..n));
    }
}

/// What both sides count, shared.
#[derive(Default)]
struct Counts {
    put: AtomicU64,
    dropped: AtomicU64,
    lost_in_gaps: AtomicU64,
    in_received: AtomicU64,
    in_refused: AtomicU64,
    put_errors: AtomicU64,
    peers: AtomicU64,
    last_in_ns: AtomicU64,
    done: AtomicBool,
}

/// One frame that came in: when, and what.
type Inbound = (u64, MocapSample);

/// The Zenoh thread: opens the session first if it is not open yet (a client whose router
/// is not there: until then what the bus side queues is dropped and counted), then puts
/// what the bus side queued, in order, and counts the peers.
fn put_loop(
    opened: Option<Zenoh>,
    open: impl Fn() -> Result<Zenoh, BridgeError>,
    out: &DropOldest<(usize, Vec<u8>)>,
    counts: &Counts,
) {
    let mut batch = Vec::new();
    let z = match opened {
        Some(z) => z,
        None => loop {
            if counts.done.load(Ordering::Relaxed) {
                return;
            }
            match open() {
                Ok(z) => break z,
                Err(_) => {
                    // Nothing waits for a session that is not there: the queue goes.
                    out.take_all(Duration::ZERO, &mut batch);
                    counts
                        .dropped
                        .fetch_add(batch.len() as u64, Ordering::Relaxed);
                    batch.clear();
                }
            }
        },
    };
    let (session, publishers) = (&z.session, &z.publishers);
    let mut peers_at = 0u64;
    while !counts.done.load(Ordering::Relaxed) {
        // A few at a time: while a put waits for the network the rest stay in the queue,
        // whose overflow then drops the oldest (taken all at once, the oldest would wait
        // here and the newer ones be dropped).
        out.take_up_to(Duration::from_millis(50), PUT_BATCH, &mut batch);
        for (k, bytes) in batch.drain(..) {
            // A stop waits for one put at most (≤ `bridge.stalled_peer_close_ms`).
            if counts.done.load(Ordering::Relaxed) {
                break;
            }
            let Some(p) = publishers.get(k) else { continue };
            match p.put(bytes).wait() {
                Ok(()) => counts.put.fetch_add(1, Ordering::Relaxed),
                Err(_) => counts.put_errors.fetch_add(1, Ordering::Relaxed),
            };
        }
        batch.clear();
        let now = monotonic_now_ns();
        if now.saturating_sub(peers_at) >= PEERS_EVERY_NS {
            peers_at = now;
            let info = session.info();
            let n = info.peers_zid().wait().count() + info.routers_zid().wait().count();
            counts.peers.store(n as u64, Ordering::Relaxed);
        }
    }
}

/// The session, its publishers (one per outbound key) and the inbound subscriber.
struct Zenoh {
    session: zenoh::Session,
    publishers: Vec<zenoh::pubsub::Publisher<'static>>,
    _mocap_in: Option<zenoh::pubsub::Subscriber<()>>,
}

fn open_zenoh(
    b: &BridgeSection,
    ns: &str,
    out_keys: &[OutKey],
    inbound: &Arc<DropOldest<Inbound>>,
    counts: &Arc<Counts>,
) -> Result<Zenoh, BridgeError> {
    let session = zenoh::open(zenoh_config(b)?)
        .wait()
        .map_err(|cause| BridgeError::Open {
            listen: b.listen.clone(),
            connect: b.connect.clone(),
            cause,
        })?;
    let mut publishers = Vec::with_capacity(out_keys.len());
    for k in out_keys {
        let p = session
            .declare_publisher(k.key.clone())
            .encoding(zenoh::bytes::Encoding::from(keys::encoding(&k.type_name)))
            // Congestion waits here, off the bus, and backs up into the counted queue.
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
            .map_err(|cause| BridgeError::Declare {
                what: "publisher",
                key: k.key.clone(),
                cause,
            })?;
        publishers.push(p);
    }
    let mocap_in = if b.mocap_in {
        let key = keys::mocap_in_key(&b.key_prefix, ns);
        let (q, c) = (Arc::clone(inbound), Arc::clone(counts));
        let sub = session
            .declare_subscriber(key.clone())
            .callback(move |sample| {
                let rx_ns = monotonic_now_ns();
                c.in_received.fetch_add(1, Ordering::Relaxed);
                match codec::decode::<MocapSample>(&sample.payload().to_bytes()) {
                    Ok(m) => {
                        c.last_in_ns.store(rx_ns, Ordering::Relaxed);
                        if q.push((rx_ns, m)) {
                            c.dropped.fetch_add(1, Ordering::Relaxed);
                        }
                    }
                    Err(_) => {
                        c.in_refused.fetch_add(1, Ordering::Relaxed);
                    }
                }
            })
            .wait()
            .map_err(|cause| BridgeError::Declare {
                what: "subscriber",
                key,
                cause,
            })?;
        Some(sub)
    } else {
        None
    };
    Ok(Zenoh {
        session,
        publishers,
        _mocap_in: mocap_in,
    })
}

/// The outbound message of `payload` for key `k` (a buffer of its own: Zenoh takes it).
fn encode(k: &OutKey, payload: &Payload) -> Option<Vec<u8>> {
    let buf = Vec::new();
    Some(match (k.carries, payload) {
        (Carries::Full, p) => p.encode_into(buf),
        (Carries::View(View::Imu), Payload::Imu(s)) => views::imu(s, buf),
        (Carries::View(View::Pose), Payload::Mocap(m)) => views::pose(m, buf),
        (Carries::View(View::Odometry), Payload::Estimate(e)) => views::odometry(e, buf),
        _ => return None,
    })
}

pub fn run(config: &Config, shutdown: &Shutdown, link: &SystemdLink) -> Result<(), ExitError> {
    let b = &config.bridge;
    let ns = config
        .bus
        .namespace()
        .map_err(|e| ExitError::config(e.to_string()))?;
    let bus = Bus::for_role(&ns, Role::Bridge).map_err(ExitError::bus)?;
    let out_keys = keys::out_keys(&b.key_prefix, ns.as_str(), &b.out_topics);
    // The writer lock and its publisher slot first, before this node opens a dozen other
    // services.
    let mut mocap_pub = if b.mocap_in {
        Some(bus.publisher(topics::MOCAP).map_err(ExitError::bus)?)
    } else {
        None
    };
    let tap = Tap::open_only(&bus, |t| out_keys.iter().any(|k| k.bus_topic == t))
        .map_err(ExitError::bus)?;
    let reporter = HealthReporter::new(&bus, Role::Bridge, (1e9 / config.health.rate_hz) as u64)
        .map_err(ExitError::bus)?;
    let counts = Arc::new(Counts::default());
    let inbound = Arc::new(DropOldest::<Inbound>::new(IN_QUEUE));
    let out = DropOldest::<(usize, Vec<u8>)>::new(
        usize::try_from(b.queue_messages).unwrap_or(usize::MAX),
    );
    // A setting Zenoh does not take is a bad config (exit 2, not restarted).
    zenoh_config(b).map_err(|e| ExitError::config(e.to_string()))?;
    let open = || open_zenoh(b, ns.as_str(), &out_keys, &inbound, &counts);
    // A peer's session opens at once (and connects in the background): a failure, say a
    // port already taken, is the bus side's too (exit 3). A client's waits for its router,
    // which the Zenoh thread does, so the bus side runs (and is ready) meanwhile.
    let opened = match b.mode {
        quadstate_config::ZenohMode::Peer => {
            Some(open().map_err(|e| ExitError::bus(e.to_string()))?)
        }
        quadstate_config::ZenohMode::Client => None,
    };
    let stall = config.fault_injection.hook()?;
    let latency_ns = (config.mocap.latency_s * 1e9) as u64;
    let drain_ns = (b.drain_ms * 1e6).round().max(1.0) as u64;
    let started_ns = monotonic_now_ns();
    std::thread::scope(|scope| {
        let (o, c) = (&out, &*counts);
        let putter = std::thread::Builder::new()
            .name("bridge-zenoh".into())
            .spawn_scoped(scope, move || put_loop(opened, open, o, c))
            .map_err(|e| ExitError::bus(BridgeError::Thread(e).to_string()))?;
        let mut drains = quadstate_rt::Periodic::new(monotonic_now_ns(), drain_ns);
        let mut frames = Vec::new();
        // Samples the bridge's subscribers missed: its bus side behind, not the network.
        let mut gaps = SeqGaps::default();
        let role_loop = RoleLoop::new(Role::Bridge, shutdown, link, stall, reporter);
        let result = role_loop.run(
            "bridge: subscribed, Zenoh session open (a client's opens when its router answers)",
            |h: &mut Health| {
                let n = tap.take_all(&mut |payload, _rx_ns| {
                    let lost = gaps.lost_before(payload.topic(), payload.header().seq);
                    counts.lost_in_gaps.fetch_add(lost, Ordering::Relaxed);
                    for (i, k) in out_keys.iter().enumerate() {
                        if k.bus_topic != payload.topic() {
                            continue;
                        }
                        if let Some(bytes) = encode(k, &payload) {
                            if out.push((i, bytes)) {
                                counts.dropped.fetch_add(1, Ordering::Relaxed);
                            }
                        }
                    }
                });
                let now = monotonic_now_ns();
                h.flags = health_flags::RUNNING;
                if b.mocap_in {
                    let last = counts.last_in_ns.load(Ordering::Relaxed).max(started_ns);
                    if now.saturating_sub(last) > IN_STALE_NS {
                        h.flags |= health_flags::INPUT_STALE;
                    }
                }
                h.published = counts.put.load(Ordering::Relaxed);
                h.set_counters(RoleCounters::Bridge(BridgeCounters {
                    dropped: counts.dropped.load(Ordering::Relaxed),
                    lost_in_gaps: counts.lost_in_gaps.load(Ordering::Relaxed),
                    in_received: counts.in_received.load(Ordering::Relaxed),
                    in_refused: counts.in_refused.load(Ordering::Relaxed),
                    put_errors: counts.put_errors.load(Ordering::Relaxed),
                    peers: counts.peers.load(Ordering::Relaxed),
                }));
                // Motion capture waits for no drain: until the next one, a frame that comes
                // in is published at once (its latency is Zenoh's, not the drain period's).
                if let Some(p) = mocap_pub.as_mut() {
                    let deadline = drains.next_deadline_ns();
                    loop {
                        inbound.take_all(
                            Duration::from_nanos(deadline.saturating_sub(monotonic_now_ns())),
                            &mut frames,
                        );
                        for (rx_ns, mut m) in frames.drain(..) {
                            m.header.stamp_ns = rx_ns.saturating_sub(latency_ns);
                            if p.publish_now(m, monotonic_now_ns).is_err() {
                                counts.dropped.fetch_add(1, Ordering::Relaxed);
                            }
                        }
                        if monotonic_now_ns() >= deadline {
                            break;
                        }
                    }
                }
                // On absolute deadlines; after a stall, no burst of drains.
                drains.wait(&quadstate_rt::MonotonicClock);
                Ok(if n == 0 { Turn::Idle } else { Turn::Cycle })
            },
        );
        counts.done.store(true, Ordering::Relaxed);
        out.ready.notify_all();
        let _ = putter.join();
        result
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_full_queue_drops_its_oldest_entry_and_says_so() {
        let q = DropOldest::new(2);
        assert!(!q.push(1));
        assert!(!q.push(2));
        assert!(q.push(3));
        let mut v = Vec::new();
        q.take_all(Duration::ZERO, &mut v);
        assert_eq!(v, [2, 3]);
    }

    #[test]
    fn the_zenoh_config_takes_every_setting_of_the_section() {
        let b = BridgeSection {
            listen: vec!["tcp/127.0.0.1:7999".into()],
            connect: vec!["tcp/127.0.0.1:7998".into()],
            ..BridgeSection::default()
        };
        let c = zenoh_config(&b).unwrap();
        let text = format!("{c}");
        assert!(text.contains("tcp/127.0.0.1:7999"), "{text}");
        assert!(text.contains("tcp/127.0.0.1:7998"), "{text}");
        // A stalled peer is closed after the section's time, in µs.
        let close = c
            .get_json("transport/link/tx/queue/congestion_control/block/wait_before_close")
            .unwrap();
        assert_eq!(close, "1000000");
        let quick = zenoh_config(&BridgeSection {
            stalled_peer_close_ms: 250.0,
            ..b.clone()
        })
        .unwrap();
        assert_eq!(
            quick
                .get_json("transport/link/tx/queue/congestion_control/block/wait_before_close")
                .unwrap(),
            "250000"
        );
        let mut bad = b.clone();
        bad.listen = vec!["not an endpoint".into()];
        assert!(matches!(
            zenoh_config(&bad),
            Err(BridgeError::Config {
                key: "listen/endpoints",
                ..
            })
        ));
    }
}
