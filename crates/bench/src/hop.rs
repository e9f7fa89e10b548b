//! One hop of an [`ImuSample`] between two threads, by ping-pong, over four transports.
//!
//! Contract: both sides run on the cores the [`Placement`] names (pinned before any port is
//! made); every transport carries the same 88-byte sample (the socket baselines serialise it
//! field by field, as a network transport must); a round trip that does not come back within
//! [`ROUND_TRIP_TIMEOUT`] ends the measurement with [`HopError::Timeout`] instead of hanging.
//! Two figures per run: half the round-trip time, measured on one clock read pair by the
//! pinger, and the one-way time from the header stamp (`receive time − sent_ns`, both
//! CLOCK_MONOTONIC), recorded by both sides.
//!
//! Busy-poll on one core yields between polls (`sched_yield`): without it the poller would
//! hold the core for a whole scheduler slice and the peer could not answer.

use core::time::Duration;
use std::io::ErrorKind;
use std::net::UdpSocket;
use std::os::unix::net::UnixDatagram;
use std::sync::{Arc, Barrier};

use hdrhistogram::Histogram;
use iceoryx2::prelude::*;
use quadstate_bus::{topics, Bus, Listen, Namespace, Notify, Pub, Sub};
use quadstate_messages::{Header, ImuSample};
use quadstate_rt::monitor::new_histogram;
use quadstate_rt::monotonic_now_ns;

/// A round trip slower than this aborts the run (a lost sample would otherwise hang it).
pub const ROUND_TRIP_TIMEOUT: Duration = Duration::from_secs(2);

/// Bytes of an [`ImuSample`] on a socket.
pub const WIRE_BYTES: usize = 88;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Transport {
    /// quadstate_bus: our topics, QoS and header stamping on iceoryx2.
    Ours,
    /// A bare iceoryx2 publisher/subscriber pair with iceoryx2's default QoS.
    RawIceoryx2,
    /// UDP datagrams on 127.0.0.1.
    Udp,
    /// A Unix-domain datagram socket pair.
    Uds,
}

impl Transport {
    pub const ALL: [Transport; 4] = [Self::Ours, Self::RawIceoryx2, Self::Udp, Self::Uds];

    pub fn name(self) -> &'static str {
        match self {
            Self::Ours => "ours",
            Self::RawIceoryx2 => "raw_iceoryx2",
            Self::Udp => "udp",
            Self::Uds => "uds",
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Wake {
    /// Poll the receive side in a loop.
    BusyPoll,
    /// Sleep until woken: an iceoryx2 event, or a blocking socket read.
    Event,
}

impl Wake {
    pub fn name(self) -> &'static str {
        match self {
            Self::BusyPoll => "busy",
            Self::Event => "event",
        }
    }
}

/// Where the pinger and the ponger run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Placement {
    pub pinger_core: usize,
    pub ponger_core: usize,
}

impl Placement {
    pub fn same_core(&self) -> bool {
        self.pinger_core == self.ponger_core
    }

    pub fn name(&self) -> String {
        if self.same_core() {
            format!("same_core{}", self.pinger_core)
        } else {
            format!("cores{}-{}", self.pinger_core, self.ponger_core)
        }
    }
}

#[derive(Debug, Clone, Copy)]
pub struct HopConfig {
    pub transport: Transport,
    pub wake: Wake,
    pub placement: Placement,
    /// Recorded round trips.
    pub round_trips: u64,
    /// Round trips before recording starts (page faults, caches, first wake-ups).
    pub warmup: u64,
}

impl HopConfig {
    /// `<transport>_<wake>_<placement>`, the name of the run's histogram files.
    pub fn name(&self) -> String {
        format!(
            "{}_{}_{}",
            self.transport.name(),
            self.wake.name(),
            self.placement.name()
        )
    }
}

#[derive(Debug)]
pub struct HopResult {
    pub config: HopConfig,
    /// Round-trip time ÷ 2, ns.
    pub half_round_trip_ns: Histogram<u64>,
    /// Receive time − header `sent_ns`, both directions, ns.
    pub one_way_ns: Histogram<u64>,
}

#[derive(Debug, thiserror::Error)]
pub enum HopError {
    #[error("core {0} does not exist on this machine")]
    NoSuchCore(usize),
    #[error("setting up {transport}: {detail}")]
    Setup {
        transport: &'static str,
        detail: String,
    },
    #[error("{transport}: no answer within {timeout:?} (round trip {round_trip})")]
    Timeout {
        transport: &'static str,
        timeout: Duration,
        round_trip: u64,
    },
    #[error("{transport}: {detail}")]
    Io {
        transport: &'static str,
        detail: String,
    },
    #[error("a measurement thread panicked")]
    ThreadPanicked,
}

/// Writes the sample's fields, little-endian, as a socket transport must.
pub fn encode(s: &ImuSample) -> [u8; WIRE_BYTES] {
    let mut b = [0u8; WIRE_BYTES];
    let words: [u64; 11] = [
        s.header.seq,
        s.header.stamp_ns,
        s.header.sent_ns,
        s.gyro_radps[0].to_bits(),
        s.gyro_radps[1].to_bits(),
        s.gyro_radps[2].to_bits(),
        s.accel_mps2[0].to_bits(),
        s.accel_mps2[1].to_bits(),
        s.accel_mps2[2].to_bits(),
        s.temperature_c.to_bits(),
        u64::from(s.flags) | (u64::from(s._pad) << 32),
    ];
    for (chunk, w) in b.chunks_exact_mut(8).zip(words) {
        chunk.copy_from_slice(&w.to_le_bytes());
    }
    b
}

/// Reads what [`encode`] wrote; `None` for a datagram of the wrong length.
pub fn decode(b: &[u8]) -> Option<ImuSample> {
    if b.len() != WIRE_BYTES {
        return None;
    }
    let mut w = [0u64; 11];
    for (word, chunk) in w.iter_mut().zip(b.chunks_exact(8)) {
        let mut a = [0u8; 8];
        a.copy_from_slice(chunk);
        *word = u64::from_le_bytes(a);
    }
    let f = f64::from_bits;
    Some(ImuSample {
        header: Header {
            seq: w[0],
            stamp_ns: w[1],
            sent_ns: w[2],
        },
        gyro_radps: [f(w[3]), f(w[4]), f(w[5])],
        accel_mps2: [f(w[6]), f(w[7]), f(w[8])],
        temperature_c: f(w[9]),
        flags: w[10] as u32,
        _pad: (w[10] >> 32) as u32,
    })
}

/// One side's port pair: sends on one channel, receives on the other.
trait Endpoint {
    fn send(&mut self, s: ImuSample) -> Result<(), HopError>;
    /// A sample if one is there, without waiting.
    fn try_receive(&mut self) -> Result<Option<ImuSample>, HopError>;
    /// Sleeps until woken or `timeout`; then like `try_receive`.
    fn wait_receive(&mut self, timeout: Duration) -> Result<Option<ImuSample>, HopError>;
}

fn io(transport: Transport, e: impl core::fmt::Debug) -> HopError {
    HopError::Io {
        transport: transport.name(),
        detail: format!("{e:?}"),
    }
}

fn setup(transport: Transport, e: impl core::fmt::Debug) -> HopError {
    HopError::Setup {
        transport: transport.name(),
        detail: format!("{e:?}"),
    }
}

struct OursEndpoint {
    publisher: Pub<ImuSample>,
    subscriber: Sub<ImuSample>,
    notifier: Notify,
    listener: Listen,
    _bus: Bus,
}

impl OursEndpoint {
    fn new(ns: &Namespace, pinger: bool) -> Result<Self, HopError> {
        let t = Transport::Ours;
        let bus = Bus::open(ns, if pinger { "bench-ping" } else { "bench-pong" })
            .map_err(|e| setup(t, e))?;
        let (out, inp, out_ev, in_ev) = if pinger {
            (
                topics::BENCH_PING,
                topics::BENCH_PONG,
                topics::BENCH_PING_EVENT,
                topics::BENCH_PONG_EVENT,
            )
        } else {
            (
                topics::BENCH_PONG,
                topics::BENCH_PING,
                topics::BENCH_PONG_EVENT,
                topics::BENCH_PING_EVENT,
            )
        };
        Ok(Self {
            publisher: bus.publisher(out).map_err(|e| setup(t, e))?,
            subscriber: bus.subscriber(inp).map_err(|e| setup(t, e))?,
            notifier: bus.notifier(out_ev).map_err(|e| setup(t, e))?,
            listener: bus.listener(in_ev).map_err(|e| setup(t, e))?,
            _bus: bus,
        })
    }
}

impl Endpoint for OursEndpoint {
    fn send(&mut self, s: ImuSample) -> Result<(), HopError> {
        self.publisher
            .publish_now(s, monotonic_now_ns)
            .map_err(|e| io(Transport::Ours, e))?;
        self.notifier.notify();
        Ok(())
    }

    fn try_receive(&mut self) -> Result<Option<ImuSample>, HopError> {
        self.subscriber
            .receive()
            .map_err(|e| io(Transport::Ours, e))
    }

    fn wait_receive(&mut self, timeout: Duration) -> Result<Option<ImuSample>, HopError> {
        if let Some(s) = self.try_receive()? {
            return Ok(Some(s));
        }
        self.listener.wait(timeout);
        self.try_receive()
    }
}

/// The floor: iceoryx2 as it comes, no wrapper, no QoS of ours.
struct RawEndpoint {
    publisher: iceoryx2::port::publisher::Publisher<ipc::Service, ImuSample, ()>,
    subscriber: iceoryx2::port::subscriber::Subscriber<ipc::Service, ImuSample, ()>,
    notifier: iceoryx2::port::notifier::Notifier<ipc::Service>,
    listener: iceoryx2::port::listener::Listener<ipc::Service>,
    _services: (
        iceoryx2::service::port_factory::publish_subscribe::PortFactory<
            ipc::Service,
            ImuSample,
            (),
        >,
        iceoryx2::service::port_factory::publish_subscribe::PortFactory<
            ipc::Service,
            ImuSample,
            (),
        >,
    ),
    _node: Node<ipc::Service>,
}

impl RawEndpoint {
    fn new(ns: &Namespace, pinger: bool) -> Result<Self, HopError> {
        let t = Transport::RawIceoryx2;
        let config = ns.iceoryx2_config().map_err(|e| setup(t, e))?;
        let node = NodeBuilder::new()
            .config(&config)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(|e| setup(t, e))?;
        let name = |s: &str| ServiceName::new(s).map_err(|e| setup(t, e));
        let (out, inp) = if pinger {
            ("bench/raw/ping", "bench/raw/pong")
        } else {
            ("bench/raw/pong", "bench/raw/ping")
        };
        let pubsub = |n: &str| {
            node.service_builder(&name(n)?)
                .publish_subscribe::<ImuSample>()
                .open_or_create()
                .map_err(|e| setup(t, e))
        };
        let event = |n: &str| {
            node.service_builder(&name(n)?)
                .event()
                .open_or_create()
                .map_err(|e| setup(t, e))
        };
        let out_service = pubsub(out)?;
        let in_service = pubsub(inp)?;
        let publisher = out_service
            .publisher_builder()
            .create()
            .map_err(|e| setup(t, e))?;
        let subscriber = in_service
            .subscriber_builder()
            .create()
            .map_err(|e| setup(t, e))?;
        let notifier = event(&format!("{out}/event"))?
            .notifier_builder()
            .create()
            .map_err(|e| setup(t, e))?;
        let listener = event(&format!("{inp}/event"))?
            .listener_builder()
            .create()
            .map_err(|e| setup(t, e))?;
        Ok(Self {
            publisher,
            subscriber,
            notifier,
            listener,
            _services: (out_service, in_service),
            _node: node,
        })
    }
}

impl Endpoint for RawEndpoint {
    fn send(&mut self, mut s: ImuSample) -> Result<(), HopError> {
        let t = Transport::RawIceoryx2;
        let sample = self.publisher.loan_uninit().map_err(|e| io(t, e))?;
        s.header.sent_ns = monotonic_now_ns();
        sample.write_payload(s).send().map_err(|e| io(t, e))?;
        self.notifier.notify().map_err(|e| io(t, e))?;
        Ok(())
    }

    fn try_receive(&mut self) -> Result<Option<ImuSample>, HopError> {
        match self.subscriber.receive() {
            Ok(Some(sample)) => Ok(Some(*sample.payload())),
            Ok(None) => Ok(None),
            Err(e) => Err(io(Transport::RawIceoryx2, e)),
        }
    }

    fn wait_receive(&mut self, timeout: Duration) -> Result<Option<ImuSample>, HopError> {
        if let Some(s) = self.try_receive()? {
            return Ok(Some(s));
        }
        let _ = self.listener.timed_wait(|_| {}, timeout);
        self.try_receive()
    }
}

/// A connected socket of either kind.
enum Socket {
    Udp(UdpSocket),
    Uds(UnixDatagram),
}

struct SocketEndpoint {
    socket: Socket,
    transport: Transport,
    nonblocking: Option<bool>,
}

impl SocketEndpoint {
    fn set_nonblocking(&mut self, on: bool) -> Result<(), HopError> {
        if self.nonblocking == Some(on) {
            return Ok(());
        }
        let r = match &self.socket {
            Socket::Udp(s) => s.set_nonblocking(on),
            Socket::Uds(s) => s.set_nonblocking(on),
        };
        r.map_err(|e| io(self.transport, e))?;
        self.nonblocking = Some(on);
        Ok(())
    }

    fn receive(&mut self) -> Result<Option<ImuSample>, HopError> {
        let mut buf = [0u8; 128];
        let r = match &self.socket {
            Socket::Udp(s) => s.recv(&mut buf),
            Socket::Uds(s) => s.recv(&mut buf),
        };
        match r {
            Ok(n) => decode(&buf[..n]).map(Some).ok_or(HopError::Io {
                transport: self.transport.name(),
                detail: format!("datagram of {n} bytes, expected {WIRE_BYTES}"),
            }),
            Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => Ok(None),
            Err(e) => Err(io(self.transport, e)),
        }
    }
}

impl Endpoint for SocketEndpoint {
    fn send(&mut self, mut s: ImuSample) -> Result<(), HopError> {
        s.header.sent_ns = monotonic_now_ns();
        let bytes = encode(&s);
        let r = match &self.socket {
            Socket::Udp(u) => u.send(&bytes),
            Socket::Uds(u) => u.send(&bytes),
        };
        r.map(|_| ()).map_err(|e| io(self.transport, e))
    }

    fn try_receive(&mut self) -> Result<Option<ImuSample>, HopError> {
        self.set_nonblocking(true)?;
        self.receive()
    }

    fn wait_receive(&mut self, timeout: Duration) -> Result<Option<ImuSample>, HopError> {
        self.set_nonblocking(false)?;
        let r = match &self.socket {
            Socket::Udp(s) => s.set_read_timeout(Some(timeout)),
            Socket::Uds(s) => s.set_read_timeout(Some(timeout)),
        };
        r.map_err(|e| io(self.transport, e))?;
        self.receive()
    }
}

fn socket_pair(transport: Transport) -> Result<(Socket, Socket), HopError> {
    match transport {
        Transport::Udp => {
            let a = UdpSocket::bind("127.0.0.1:0").map_err(|e| setup(transport, e))?;
            let b = UdpSocket::bind("127.0.0.1:0").map_err(|e| setup(transport, e))?;
            let addr_a = a.local_addr().map_err(|e| setup(transport, e))?;
            let addr_b = b.local_addr().map_err(|e| setup(transport, e))?;
            a.connect(addr_b).map_err(|e| setup(transport, e))?;
            b.connect(addr_a).map_err(|e| setup(transport, e))?;
            Ok((Socket::Udp(a), Socket::Udp(b)))
        }
        _ => {
            let (a, b) = UnixDatagram::pair().map_err(|e| setup(transport, e))?;
            Ok((Socket::Uds(a), Socket::Uds(b)))
        }
    }
}

/// Waits for the next sample the configured way; `None` after the timeout.
fn next(ep: &mut dyn Endpoint, wake: Wake, same_core: bool) -> Result<Option<ImuSample>, HopError> {
    let deadline = monotonic_now_ns() + ROUND_TRIP_TIMEOUT.as_nanos() as u64;
    loop {
        let got = match wake {
            Wake::BusyPoll => ep.try_receive()?,
            Wake::Event => ep.wait_receive(Duration::from_millis(100))?,
        };
        if got.is_some() {
            return Ok(got);
        }
        if same_core && wake == Wake::BusyPoll {
            std::thread::yield_now();
        }
        if monotonic_now_ns() > deadline {
            return Ok(None);
        }
    }
}

fn pin(core: usize) -> Result<(), HopError> {
    let ok = core_affinity::get_core_ids()
        .unwrap_or_default()
        .into_iter()
        .find(|c| c.id == core)
        .is_some_and(core_affinity::set_for_current);
    if ok {
        Ok(())
    } else {
        Err(HopError::NoSuchCore(core))
    }
}

/// A fresh endpoint on the calling thread (iceoryx2 ports stay on the thread that made them).
fn endpoint(
    transport: Transport,
    ns: &Namespace,
    pinger: bool,
    socket: Option<Socket>,
) -> Result<Box<dyn Endpoint>, HopError> {
    Ok(match (transport, socket) {
        (Transport::Ours, _) => Box::new(OursEndpoint::new(ns, pinger)?),
        (Transport::RawIceoryx2, _) => Box::new(RawEndpoint::new(ns, pinger)?),
        (t, Some(socket)) => Box::new(SocketEndpoint {
            socket,
            transport: t,
            nonblocking: None,
        }),
        (t, None) => {
            return Err(HopError::Setup {
                transport: t.name(),
                detail: "no socket".into(),
            })
        }
    })
}

fn sample(seq: u64) -> ImuSample {
    ImuSample {
        header: Header {
            seq,
            stamp_ns: monotonic_now_ns(),
            sent_ns: 0,
        },
        gyro_radps: [0.01, -0.02, 0.8],
        accel_mps2: [0.1, 0.2, 9.8],
        temperature_c: 25.0,
        flags: 1,
        _pad: 0,
    }
}

/// Runs one ping-pong measurement in namespace `ns` (iceoryx2 transports).
pub fn run(config: HopConfig, ns: &Namespace) -> Result<HopResult, HopError> {
    let (socket_ping, socket_pong) = match config.transport {
        Transport::Udp | Transport::Uds => {
            let (a, b) = socket_pair(config.transport)?;
            (Some(a), Some(b))
        }
        _ => (None, None),
    };
    let total = config.warmup + config.round_trips;
    let same_core = config.placement.same_core();
    // Both sides' ports exist before the first ping, and the ponger is waiting.
    let ready = Arc::new(Barrier::new(2));
    let ns_pong = ns.clone();
    let ready_pong = Arc::clone(&ready);
    let ponger = std::thread::Builder::new()
        .name("bench-pong".into())
        .spawn(move || -> Result<Histogram<u64>, HopError> {
            let r = (|| {
                pin(config.placement.ponger_core)?;
                endpoint(config.transport, &ns_pong, false, socket_pong)
            })();
            ready_pong.wait();
            let mut ep = r?;
            let mut one_way = new_histogram();
            for i in 0..total {
                let Some(ping) = next(ep.as_mut(), config.wake, same_core)? else {
                    return Err(HopError::Timeout {
                        transport: config.transport.name(),
                        timeout: ROUND_TRIP_TIMEOUT,
                        round_trip: i,
                    });
                };
                let now = monotonic_now_ns();
                if i >= config.warmup {
                    let _ = one_way.record(now.saturating_sub(ping.header.sent_ns));
                }
                ep.send(ping)?;
            }
            Ok(one_way)
        })
        .map_err(|e| setup(config.transport, e))?;

    let ns_ping = ns.clone();
    let pinger = std::thread::Builder::new()
        .name("bench-ping".into())
        .spawn(
            move || -> Result<(Histogram<u64>, Histogram<u64>), HopError> {
                let r = (|| {
                    pin(config.placement.pinger_core)?;
                    endpoint(config.transport, &ns_ping, true, socket_ping)
                })();
                ready.wait();
                let mut ep = r?;
                let mut half = new_histogram();
                let mut one_way = new_histogram();
                for i in 0..total {
                    let t0 = monotonic_now_ns();
                    ep.send(sample(i))?;
                    let Some(pong) = next(ep.as_mut(), config.wake, same_core)? else {
                        return Err(HopError::Timeout {
                            transport: config.transport.name(),
                            timeout: ROUND_TRIP_TIMEOUT,
                            round_trip: i,
                        });
                    };
                    let t1 = monotonic_now_ns();
                    if i >= config.warmup {
                        let _ = half.record(((t1 - t0) / 2).max(1));
                        let _ = one_way.record(t1.saturating_sub(pong.header.sent_ns).max(1));
                    }
                }
                Ok((half, one_way))
            },
        )
        .map_err(|e| setup(config.transport, e))?;
    let ping_result = pinger.join().map_err(|_| HopError::ThreadPanicked)?;
    let pong_result = ponger.join().map_err(|_| HopError::ThreadPanicked)?;
    // A side that failed makes the other time out: report the cause, not the timeout.
    let cause = |e: &HopError| match e {
        HopError::NoSuchCore(_) | HopError::Setup { .. } => 0,
        HopError::Io { .. } | HopError::ThreadPanicked => 1,
        HopError::Timeout { .. } => 2,
    };
    let (half, mut one_way, pong_one_way) = match (ping_result, pong_result) {
        (Ok((h, o)), Ok(p)) => (h, o, p),
        (Err(a), Err(b)) => return Err(if cause(&b) < cause(&a) { b } else { a }),
        (Err(e), _) | (_, Err(e)) => return Err(e),
    };
    let _ = one_way.add(&pong_one_way);
    Ok(HopResult {
        config,
        half_round_trip_ns: half,
        one_way_ns: one_way,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_sample_survives_the_socket_encoding_bit_for_bit() {
        let mut s = sample(42);
        s.header.sent_ns = 123_456_789;
        s.gyro_radps[1] = f64::NAN;
        s.flags = 0xdead_beef;
        s._pad = 7;
        let back = decode(&encode(&s)).unwrap();
        assert_eq!(back.header, s.header);
        assert_eq!(back.gyro_radps[0], s.gyro_radps[0]);
        assert!(back.gyro_radps[1].is_nan());
        assert_eq!(back.accel_mps2, s.accel_mps2);
        assert_eq!((back.flags, back._pad), (s.flags, s._pad));
        assert!(decode(&encode(&s)[..87]).is_none());
    }

    #[test]
    fn every_transport_and_wake_mode_completes_its_round_trips_and_leaves_no_files() {
        let ns = Namespace::new(&format!("t-hop-{}", std::process::id())).unwrap();
        let core = quadstate_rt::available_cores()[0];
        for transport in Transport::ALL {
            for wake in [Wake::BusyPoll, Wake::Event] {
                let config = HopConfig {
                    transport,
                    wake,
                    placement: Placement {
                        pinger_core: core,
                        ponger_core: *quadstate_rt::available_cores().last().unwrap(),
                    },
                    round_trips: 300,
                    warmup: 20,
                };
                let r = run(config, &ns).unwrap();
                assert_eq!(r.half_round_trip_ns.len(), 300, "{}", config.name());
                // Both directions are stamped.
                assert_eq!(r.one_way_ns.len(), 600, "{}", config.name());
                assert!(r.half_round_trip_ns.min() > 0);
                // Half a round trip cannot be shorter than the fastest one-way trip.
                assert!(r.half_round_trip_ns.max() >= r.one_way_ns.min());
            }
        }
        quadstate_bus::remove_namespace_leftovers(&ns).unwrap();
        assert!(quadstate_bus::shm_files(&ns).is_empty());
    }

    #[test]
    fn a_core_that_does_not_exist_is_an_error_not_a_hang() {
        let ns = Namespace::new(&format!("t-hopcore-{}", std::process::id())).unwrap();
        let config = HopConfig {
            transport: Transport::Uds,
            wake: Wake::Event,
            placement: Placement {
                pinger_core: 0,
                ponger_core: 4096,
            },
            round_trips: 10,
            warmup: 0,
        };
        let err = run(config, &ns).unwrap_err();
        assert!(matches!(err, HopError::NoSuchCore(4096)), "{err}");
        quadstate_bus::remove_namespace_leftovers(&ns).unwrap();
    }
}
