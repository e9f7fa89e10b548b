//! `quadstate-view`: the live view. A WebSocket server speaking Foxglove's protocol
//! (`foxglove.websocket.v1`), so Foxglove (or any client of that protocol) connects to the
//! running robot and sees every topic with the recorder's schemas.
//!
//! Contract:
//! - **The recording's channels**: `/<topic>` as `quadstate_msgs/msg/<Type>` for every bus
//!   topic and the standard views `/ros/imu`, `/ros/mocap`, `/ros/odometry`, CDR with
//!   `ros2msg` schemas (`quadstate-recording`); a message's timestamp is when this process
//!   received the sample, as realtime ns (what Foxglove's clock shows).
//! - **Off the real-time path, bounded, never blocking**: one more subscriber on the bus; its
//!   loop (normal priority, off the estimator's core) encodes only what some client
//!   subscribed to and hands it to that client's bounded queue (`view.queue_messages`); a
//!   full queue drops the newest message and counts it (`dropped`); each client's socket is
//!   written by its own thread, so a slow client slows only itself, and one that takes
//!   nothing for 1 s is disconnected (`connection_errors`). At most [`MAX_CLIENTS`] at once;
//!   a client must complete its handshake within 1 s and offer the protocol, and may send
//!   messages of 64 KiB at most.
//! - Protocol: on connect the server sends `serverInfo` and `advertise` (every channel);
//!   it honours `subscribe` / `unsubscribe`; data goes as binary `messageData` frames (opcode
//!   1, subscription id u32 LE, timestamp u64 LE, payload).
//! - `health/view` counts clients, subscriptions, drops, connections and connection errors.

use std::collections::HashMap;
use std::io::ErrorKind;
use std::net::{TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender, TrySendError};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Duration;

use quadstate_bus::{topics, Bus};
use quadstate_config::Config;
use quadstate_messages::{health_flags, Health, Role, RoleCounters, ViewCounters};
use quadstate_recording::codec;
use quadstate_recording::tap::Tap;
use quadstate_recording::views::{self, View};
use quadstate_recording::Payload;
use quadstate_rt::health::HealthReporter;
use quadstate_rt::systemd::SystemdLink;
use quadstate_rt::task::{RoleLoop, Turn};
use quadstate_rt::{monotonic_now_ns, ExitError, Shutdown};
use tungstenite::handshake::server::{Request, Response};
use tungstenite::{Message, WebSocket};

/// The WebSocket subprotocol of Foxglove's live connections.
pub const SUBPROTOCOL: &str = "foxglove.websocket.v1";
/// Opcode of a binary `messageData` frame.
const MESSAGE_DATA: u8 = 0x01;
/// The subscribers are drained every this long, in a batch (as the recorder does, for the
/// same reason: the publishers' path), ns.
const DRAIN_PERIOD_NS: u64 = 10_000_000;
/// A client that does not complete its handshake, or does not take what it is sent, this
/// long is disconnected (and counted in `connection_errors`); also what a stop waits for a
/// client's socket at most.
const CLIENT_TIMEOUT: Duration = Duration::from_secs(1);
/// The largest message a client may send (subscribe and unsubscribe are a few hundred bytes).
const MAX_CLIENT_MESSAGE: usize = 64 << 10;
/// Clients served at once; more are refused (closed at once, counted).
pub const MAX_CLIENTS: u64 = 8;

/// One channel the server advertises.
#[derive(Debug, Clone)]
struct Channel {
    id: u32,
    topic: String,
    schema_name: String,
    schema: String,
}

/// Every channel: each bus topic's full sample, then the standard views.
fn channels() -> (Vec<Channel>, HashMap<&'static str, u32>, [u32; 3]) {
    let mut v = Vec::new();
    let mut by_topic = HashMap::new();
    for (i, t) in topics::all().iter().enumerate() {
        let id = i as u32 + 1;
        by_topic.insert(t.name, id);
        v.push(Channel {
            id,
            topic: quadstate_recording::channel_topic(t.name),
            schema_name: codec::message_name(t.payload),
            schema: codec::definition(t.payload),
        });
    }
    let mut view_ids = [0u32; 3];
    for (k, view) in View::ALL.iter().enumerate() {
        let id = v.len() as u32 + 1;
        view_ids[k] = id;
        v.push(Channel {
            id,
            topic: view.channel_topic().to_string(),
            schema_name: view.type_name().to_string(),
            schema: view.definition(),
        });
    }
    (v, by_topic, view_ids)
}

/// A message for one client: its subscription, the timestamp and the payload.
type Outgoing = (u32, u64, Arc<Vec<u8>>);

/// A connected client as the loop sees it.
struct Client {
    tx: SyncSender<Outgoing>,
    /// Channel id → the client's subscription id.
    subscriptions: HashMap<u32, u32>,
}

#[derive(Default)]
struct Shared {
    clients: Mutex<HashMap<u64, Client>>,
    next_client: AtomicU64,
    sent: AtomicU64,
    dropped: AtomicU64,
    connections: AtomicU64,
    connection_errors: AtomicU64,
    /// Connections accepted whose handshake is not done.
    handshaking: AtomicU64,
    done: AtomicBool,
}

fn server_info() -> String {
    serde_json::json!({
        "op": "serverInfo",
        "name": "quadstate",
        "capabilities": [],
        "supportedEncodings": ["cdr"],
        "metadata": { "version": env!("CARGO_PKG_VERSION") },
    })
    .to_string()
}

fn advertise(channels: &[Channel]) -> String {
    let list: Vec<serde_json::Value> = channels
        .iter()
        .map(|c| {
            serde_json::json!({
                "id": c.id, "topic": c.topic, "encoding": "cdr",
                "schemaName": c.schema_name, "schema": c.schema, "schemaEncoding": "ros2msg",
            })
        })
        .collect();
    serde_json::json!({ "op": "advertise", "channels": list }).to_string()
}

/// A client's text message: subscribe or unsubscribe (anything else is ignored, as the
/// protocol allows for capabilities this server does not have).
fn handle_text(text: &str, id: u64, shared: &Shared, known: &[Channel]) {
    let Ok(v) = serde_json::from_str::<serde_json::Value>(text) else {
        return;
    };
    let mut clients = shared
        .clients
        .lock()
        .unwrap_or_else(PoisonError::into_inner);
    let Some(c) = clients.get_mut(&id) else {
        return;
    };
    match v["op"].as_str() {
        Some("subscribe") => {
            for s in v["subscriptions"].as_array().into_iter().flatten() {
                if let (Some(sub), Some(ch)) = (s["id"].as_u64(), s["channelId"].as_u64()) {
                    if known.iter().any(|k| u64::from(k.id) == ch) {
                        c.subscriptions.insert(ch as u32, sub as u32);
                    }
                }
            }
        }
        Some("unsubscribe") => {
            for sub in v["subscriptionIds"].as_array().into_iter().flatten() {
                if let Some(sub) = sub.as_u64() {
                    c.subscriptions.retain(|_, s| u64::from(*s) != sub);
                }
            }
        }
        _ => {}
    }
}

/// One client's thread: the handshake, the advertisement, then its messages both ways
/// until it leaves, stops taking what it is sent (for [`CLIENT_TIMEOUT`]), or the process
/// stops.
fn serve_client(stream: TcpStream, shared: &Shared, known: &[Channel], queue: usize) {
    let fail = || {
        shared.connection_errors.fetch_add(1, Ordering::Relaxed);
    };
    let _ = stream.set_nodelay(true);
    // A client that connects and says nothing, or sends a huge message, costs a thread for
    // at most the timeout and a bounded buffer.
    if stream.set_read_timeout(Some(CLIENT_TIMEOUT)).is_err()
        || stream.set_write_timeout(Some(CLIENT_TIMEOUT)).is_err()
    {
        fail();
        return;
    }
    let answer = |req: &Request, mut resp: Response| {
        let offered = req
            .headers()
            .get("Sec-WebSocket-Protocol")
            .and_then(|v| v.to_str().ok())
            .is_some_and(|v| v.split(',').any(|p| p.trim() == SUBPROTOCOL));
        match SUBPROTOCOL.parse() {
            Ok(v) if offered => {
                resp.headers_mut().insert("Sec-WebSocket-Protocol", v);
                Ok(resp)
            }
            // The protocol's rule: a client that does not speak it is refused.
            _ => {
                let mut refusal = tungstenite::handshake::server::ErrorResponse::new(Some(
                    format!("this server speaks {SUBPROTOCOL} only"),
                ));
                *refusal.status_mut() = tungstenite::http::StatusCode::BAD_REQUEST;
                Err(refusal)
            }
        }
    };
    let limits = tungstenite::protocol::WebSocketConfig::default()
        .max_message_size(Some(MAX_CLIENT_MESSAGE))
        .max_frame_size(Some(MAX_CLIENT_MESSAGE));
    shared.handshaking.fetch_add(1, Ordering::Relaxed);
    let handshake = tungstenite::accept_hdr_with_config(stream, answer, Some(limits));
    shared.handshaking.fetch_sub(1, Ordering::Relaxed);
    let Ok(mut ws): Result<WebSocket<TcpStream>, _> = handshake else {
        fail();
        return;
    };
    if ws
        .get_ref()
        .set_read_timeout(Some(Duration::from_millis(5)))
        .is_err()
    {
        fail();
        return;
    }
    let (tx, rx): (SyncSender<Outgoing>, Receiver<Outgoing>) = sync_channel(queue);
    let id = shared.next_client.fetch_add(1, Ordering::Relaxed);
    shared
        .clients
        .lock()
        .unwrap_or_else(PoisonError::into_inner)
        .insert(
            id,
            Client {
                tx,
                subscriptions: HashMap::new(),
            },
        );
    shared.connections.fetch_add(1, Ordering::Relaxed);
    let mut errored = false;
    let mut ok = ws.send(Message::text(server_info())).is_ok()
        && ws.send(Message::text(advertise(known))).is_ok();
    while ok && !shared.done.load(Ordering::Relaxed) {
        match ws.read() {
            Ok(Message::Text(t)) => handle_text(t.as_str(), id, shared, known),
            Ok(Message::Close(_)) => break,
            Ok(_) => {}
            Err(tungstenite::Error::Io(e))
                if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {}
            Err(_) => {
                errored = true;
                break;
            }
        }
        // What the loop queued, as binary frames, in one flush.
        let mut wrote = 0u64;
        while let Ok((sub, t_ns, payload)) = rx.try_recv() {
            let mut frame = Vec::with_capacity(13 + payload.len());
            frame.push(MESSAGE_DATA);
            frame.extend_from_slice(&sub.to_le_bytes());
            frame.extend_from_slice(&t_ns.to_le_bytes());
            frame.extend_from_slice(&payload);
            // A write that cannot go out within the timeout: the client is not reading.
            if ws.write(Message::binary(frame)).is_err() {
                ok = false;
                errored = true;
                break;
            }
            wrote += 1;
            if wrote >= 512 {
                break;
            }
        }
        if wrote > 0 {
            shared.sent.fetch_add(wrote, Ordering::Relaxed);
            if ws.flush().is_err() {
                ok = false;
                errored = true;
            }
        }
    }
    shared
        .clients
        .lock()
        .unwrap_or_else(PoisonError::into_inner)
        .remove(&id);
    // Counted once the client is gone, so no health record shows the error with the client.
    if errored || !ok {
        fail();
        return;
    }
    // A polite close, but never a long wait for it.
    let _ = ws
        .get_ref()
        .set_write_timeout(Some(Duration::from_millis(100)));
    let _ = ws.close(None);
    let _ = ws.flush();
}

/// The accepting thread: a client thread per connection until the process stops.
fn accept_loop(listener: TcpListener, shared: &Shared, known: &[Channel], queue: usize) {
    std::thread::scope(|scope| {
        while !shared.done.load(Ordering::Relaxed) {
            match listener.accept() {
                Ok((stream, _)) => {
                    let connected = shared
                        .clients
                        .lock()
                        .unwrap_or_else(PoisonError::into_inner)
                        .len() as u64;
                    if connected + shared.handshaking.load(Ordering::Relaxed) >= MAX_CLIENTS {
                        shared.connection_errors.fetch_add(1, Ordering::Relaxed);
                        drop(stream);
                        continue;
                    }
                    let _ = stream.set_nonblocking(false);
                    let spawned = std::thread::Builder::new()
                        .name("view-client".into())
                        .spawn_scoped(scope, move || serve_client(stream, shared, known, queue));
                    if spawned.is_err() {
                        shared.connection_errors.fetch_add(1, Ordering::Relaxed);
                    }
                }
                Err(e) if e.kind() == ErrorKind::WouldBlock => {
                    std::thread::sleep(Duration::from_millis(20));
                }
                Err(_) => {
                    shared.connection_errors.fetch_add(1, Ordering::Relaxed);
                    std::thread::sleep(Duration::from_millis(20));
                }
            }
        }
    });
}

pub fn run(config: &Config, shutdown: &Shutdown, link: &SystemdLink) -> Result<(), ExitError> {
    let ns = config
        .bus
        .namespace()
        .map_err(|e| ExitError::config(e.to_string()))?;
    let bus = Bus::for_role(&ns, Role::View).map_err(ExitError::bus)?;
    let tap = Tap::open(&bus).map_err(ExitError::bus)?;
    let reporter = HealthReporter::new(&bus, Role::View, (1e9 / config.health.rate_hz) as u64)
        .map_err(ExitError::bus)?;
    let listener = TcpListener::bind(&config.view.listen)
        .and_then(|l| l.set_nonblocking(true).map(|()| l))
        .map_err(|e| ExitError::bus(format!("cannot listen on {}: {e}", config.view.listen)))?;
    let (known, by_topic, view_ids) = channels();
    let queue = usize::try_from(config.view.queue_messages).unwrap_or(usize::MAX);
    let shared = Shared::default();
    let stall = config.fault_injection.hook()?;
    let wall_ns = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64);
    let realtime_minus_monotonic_ns = wall_ns.saturating_sub(monotonic_now_ns());
    std::thread::scope(|scope| {
        let (shared_ref, known_ref) = (&shared, &known);
        let acceptor = std::thread::Builder::new()
            .name("view-accept".into())
            .spawn_scoped(scope, move || {
                accept_loop(listener, shared_ref, known_ref, queue)
            })
            .map_err(|e| ExitError::bus(format!("cannot start the accepting thread: {e}")))?;
        let role_loop = RoleLoop::new(Role::View, shutdown, link, stall, reporter);
        let mut buf = Vec::new();
        let mut drains = quadstate_rt::Periodic::new(monotonic_now_ns(), DRAIN_PERIOD_NS);
        let result = role_loop.run("view: subscribed, listening", |h: &mut Health| {
            let clients = shared
                .clients
                .lock()
                .unwrap_or_else(PoisonError::into_inner);
            let n = tap.take_all(&mut |payload, rx_ns| {
                let topic = payload.topic();
                let Some(&full) = by_topic.get(topic) else {
                    return;
                };
                let view = match payload {
                    Payload::Imu(_) => Some((view_ids[0], View::Imu)),
                    Payload::Mocap(_) => Some((view_ids[1], View::Pose)),
                    Payload::Estimate(_) => Some((view_ids[2], View::Odometry)),
                    _ => None,
                };
                let t_ns = rx_ns + realtime_minus_monotonic_ns;
                for (channel, as_view) in
                    [(Some(full), None), (view.map(|v| v.0), view.map(|v| v.1))]
                {
                    let Some(channel) = channel else { continue };
                    let wanted: Vec<(&Client, u32)> = clients
                        .values()
                        .filter_map(|c| c.subscriptions.get(&channel).map(|s| (c, *s)))
                        .collect();
                    if wanted.is_empty() {
                        continue;
                    }
                    let data = match (as_view, payload) {
                        (Some(View::Imu), Payload::Imu(s)) => {
                            views::imu(&s, std::mem::take(&mut buf))
                        }
                        (Some(View::Pose), Payload::Mocap(m)) => {
                            views::pose(&m, std::mem::take(&mut buf))
                        }
                        (Some(View::Odometry), Payload::Estimate(e)) => {
                            views::odometry(&e, std::mem::take(&mut buf))
                        }
                        _ => payload.encode_into(std::mem::take(&mut buf)),
                    };
                    let data = Arc::new(data);
                    for (c, sub) in wanted {
                        if let Err(TrySendError::Full(_)) =
                            c.tx.try_send((sub, t_ns, Arc::clone(&data)))
                        {
                            shared.dropped.fetch_add(1, Ordering::Relaxed);
                        }
                    }
                }
            });
            let subscriptions: usize = clients.values().map(|c| c.subscriptions.len()).sum();
            let client_count = clients.len();
            // Read under the lock a leaving client removes itself under (and counts its error
            // after): no record shows a dropped client's error beside the client.
            let connection_errors = shared.connection_errors.load(Ordering::Relaxed);
            drop(clients);
            h.published = shared.sent.load(Ordering::Relaxed);
            h.flags = health_flags::RUNNING;
            h.set_counters(RoleCounters::View(ViewCounters {
                clients: client_count as u64,
                subscriptions: subscriptions as u64,
                dropped: shared.dropped.load(Ordering::Relaxed),
                connections: shared.connections.load(Ordering::Relaxed),
                connection_errors,
            }));
            // On absolute deadlines; after a stall, no burst of drains.
            drains.wait(&quadstate_rt::MonotonicClock);
            Ok(if n == 0 { Turn::Idle } else { Turn::Cycle })
        });
        shared.done.store(true, Ordering::Relaxed);
        let _ = acceptor.join();
        result
    })
}
