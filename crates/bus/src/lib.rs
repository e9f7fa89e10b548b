//! The bus: every quadstate process opens its iceoryx2 services through this crate.
//!
//! Contract:
//! - **One place for names and QoS.** [`topics`] lists every service with its payload type and
//!   QoS; nothing else in the project spells a service name.
//! - **Isolation.** A [`Namespace`] maps to its own iceoryx2 file prefix (`iox2_qs_<ns>_`) and
//!   root path (`/dev/shm/quadstate/<ns>/`), built in code from `Config::default()` (no
//!   config-file lookup), so two deployments or two tests on one machine never see each other.
//! - **No publisher ever blocks.** Every service is created with safe overflow (a full
//!   subscriber buffer overwrites its oldest sample) and every publisher discards rather than
//!   retries.
//! - **Dead nodes are swept.** [`Bus::sweep_dead_nodes`] removes the stale resources of
//!   processes that died without cleaning up; consumers call it when an input falls silent.
//! - **Leftovers.** iceoryx2 never removes its `…global_mgmt` file; [`remove_namespace_leftovers`]
//!   does, once no node of the namespace is alive (the owner of a namespace calls it).
//! - Errors are typed per operation ([`BusOpenError`], [`PortError`], [`SendError`]); a process
//!   maps a setup failure to exit code 3.
//!
//! # Example
//!
//! The pure parts, which touch no shared memory: namespace validation, where a namespace's
//! iceoryx2 resources live, and the topics with their QoS. (A process then opens its node
//! with [`Bus::for_role`] and its ports with [`Bus::publisher`] / [`Bus::subscriber`], which
//! do create shared memory.)
//!
//! ```
//! use quadstate_bus::{topics, Namespace};
//! use quadstate_messages::Role;
//!
//! let ns = Namespace::new("lab-2")?;
//! assert_eq!(ns.file_prefix(), "iox2_qs_lab-2_");
//! assert_eq!(ns.root_path(), std::path::Path::new("/dev/shm/quadstate/lab-2/"));
//!
//! // Names that could escape the prefix, or make event listeners fail, are refused.
//! for bad in ["", "../etc", "Lab", "a-namespace-too-long"] {
//!     assert!(Namespace::new(bad).is_err(), "{bad:?} was accepted");
//! }
//!
//! // Every service name and its QoS comes from `topics`.
//! assert_eq!(topics::IMU.name(), "imu");
//! assert_eq!(topics::health(Role::Estimator).name(), "health/estimator");
//! assert_eq!(topics::health(Role::Estimator).qos.history, 1); // late joiners get the latest
//! assert_eq!(topics::IMU.qos.history, 0); // a stream: no replay of old samples
//! # Ok::<(), quadstate_bus::InvalidNamespace>(())
//! ```

use core::fmt::Debug;
use core::marker::PhantomData;
use core::time::Duration;
use std::path::PathBuf;

use iceoryx2::node::{NodeCreationFailure, NodeView};
use iceoryx2::port::backpressure_strategy::BackpressureStrategy;
use iceoryx2::port::listener::{Listener, ListenerCreateError};
use iceoryx2::port::notifier::{Notifier, NotifierCreateError};
use iceoryx2::port::publisher::{Publisher, PublisherCreateError};
use iceoryx2::port::subscriber::{Subscriber, SubscriberCreateError};
use iceoryx2::port::LoanError;
use iceoryx2::prelude::*;
use iceoryx2::service::builder::event::{EventOpenError, EventOpenOrCreateError};
use iceoryx2::service::builder::publish_subscribe::{
    PublishSubscribeOpenError, PublishSubscribeOpenOrCreateError,
};
use iceoryx2::service::port_factory::publish_subscribe::PortFactory;
use iceoryx2::service::service_name::ServiceNameError;
use quadstate_messages::{Header, Role};

pub use iceoryx2::prelude::ZeroCopySend;

/// A deployment namespace: lowercase letters, digits, `-` and `_`, 1 to
/// [`Namespace::MAX_LEN`] characters. The name is in iceoryx2's prefix and root path both,
/// and an event listener's Unix socket path (108 bytes at most) holds them with hashes:
/// at 20 characters creating a listener fails (`ResourceCreationFailed`, measured).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Namespace(String, PathBuf);

#[derive(Debug, thiserror::Error, PartialEq, Eq)]
#[error("namespace {0:?} is invalid: use 1 to 19 of a-z, 0-9, '-', '_'")]
pub struct InvalidNamespace(pub String);

impl Namespace {
    /// The longest name whose event services can still be made.
    pub const MAX_LEN: usize = 19;
    /// The characters a name may have.
    pub const ALPHABET: &'static str = "abcdefghijklmnopqrstuvwxyz0123456789-_";

    pub fn new(name: &str) -> Result<Self, InvalidNamespace> {
        let ok = !name.is_empty()
            && name.len() <= Self::MAX_LEN
            && name.bytes().all(|b| Self::ALPHABET.as_bytes().contains(&b));
        if ok {
            Ok(Self(name.to_string(), PathBuf::from(DEFAULT_ROOT_DIR)))
        } else {
            Err(InvalidNamespace(name.to_string()))
        }
    }

    pub fn as_str(&self) -> &str {
        &self.0
    }

    /// The same namespace with its iceoryx2 root under `dir` (`bus.root_dir`; the robot's
    /// is `/run/quadstate`, a directory only the set's group can enter).
    pub fn with_root_dir(self, dir: &std::path::Path) -> Self {
        Self(self.0, dir.to_path_buf())
    }

    /// The iceoryx2 file prefix of this namespace (files in /dev/shm start with it):
    /// [`FILE_PREFIX_START`], the name, [`FILE_PREFIX_END`].
    pub fn file_prefix(&self) -> String {
        format!("{FILE_PREFIX_START}{}{FILE_PREFIX_END}", self.0)
    }

    /// The iceoryx2 root path of this namespace: `<root dir>/<name>/`.
    pub fn root_path(&self) -> PathBuf {
        let mut p = self.1.join(&self.0).into_os_string();
        p.push("/");
        PathBuf::from(p)
    }

    /// The iceoryx2 configuration of this namespace, built in code.
    pub fn iceoryx2_config(&self) -> Result<Config, InvalidNamespace> {
        let mut config = Config::default();
        let prefix = FileName::new(self.file_prefix().as_bytes())
            .map_err(|_| InvalidNamespace(self.0.clone()))?;
        let root = Path::new(self.root_path().to_string_lossy().as_bytes())
            .map_err(|_| InvalidNamespace(self.0.clone()))?;
        config.global.prefix = prefix;
        config.global.set_root_path(&root);
        // iceoryx2 would list every node of the namespace (reading each one's details file)
        // whenever a node is made, to remove the dead: ≈3 ms of each process's start here,
        // spent again by every restart. The dead are swept off the restart instead: every
        // role process once, a while after its start (`quadstate_rt::sweeper`), a consumer
        // once its input falls silent, and a port or service whose every place is taken
        // ([`Bus::publisher`], `swept_if_full`).
        config.global.node.cleanup_dead_nodes_on_creation = false;
        // Nor every service it opens (a killed writer's whole node, before its successor
        // may publish: 6–9 ms of an at-once restart here): the successor takes the second
        // slot instead ([`Bus::publisher`]).
        config.global.service.cleanup_dead_nodes_on_open = false;
        Ok(config)
    }
}

/// What a namespace's iceoryx2 file prefix starts with.
pub const FILE_PREFIX_START: &str = "iox2_qs_";
/// What a namespace's iceoryx2 file prefix ends with, after the name.
pub const FILE_PREFIX_END: &str = "_";

/// Where namespaces keep their iceoryx2 root unless `bus.root_dir` says otherwise: a tmpfs,
/// as the robot's `/run/quadstate` is. iceoryx2 fsyncs a file for every node and port it
/// makes (22 when the estimator starts); on a disk-backed /tmp that is ≈0.5 ms each here
/// and more on a busy disk, paid by every restart (docs/decisions.md).
pub const DEFAULT_ROOT_DIR: &str = "/dev/shm/quadstate";

/// The longest root directory (bytes) with which a [`Namespace::MAX_LEN`] name can still
/// make event listeners: their socket path (108 bytes) holds the root, the name and hashes.
pub const ROOT_DIR_MAX_LEN: usize = 23;

/// Quality of service of one topic.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Qos {
    /// Samples a subscriber can hold before the oldest is overwritten.
    pub subscriber_buffer: usize,
    /// Samples a late-joining subscriber receives on connect.
    pub history: usize,
    /// Publisher slots: [`PUBLISHER_SLOTS`], for one live writer (kept to one by its
    /// writer lock, see [`Bus::publisher`]) and the successor of a killed one, whose port
    /// stays until it is swept.
    pub max_publishers: usize,
    pub max_subscribers: usize,
    pub max_nodes: usize,
}

/// Publisher slots of every topic: the writer's and its successor's (iceoryx2 frees a
/// killed writer's slot only when its node is swept, which took 6–9 ms of an at-once
/// restart here; docs/decisions.md).
pub const PUBLISHER_SLOTS: usize = 2;

const QOS_STREAM: Qos = Qos {
    subscriber_buffer: 64,
    history: 0,
    max_publishers: PUBLISHER_SLOTS,
    max_subscribers: 8,
    max_nodes: 16,
};

const QOS_LATEST: Qos = Qos {
    subscriber_buffer: 8,
    history: 1,
    max_publishers: PUBLISHER_SLOTS,
    max_subscribers: 8,
    max_nodes: 16,
};

/// A topic: a service name, its payload type and its QoS.
#[derive(Debug)]
pub struct Topic<P> {
    name: &'static str,
    pub qos: Qos,
    _payload: PhantomData<fn() -> P>,
}

impl<P> Clone for Topic<P> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<P> Copy for Topic<P> {}

impl<P> Topic<P> {
    const fn new(name: &'static str, qos: Qos) -> Self {
        Self {
            name,
            qos,
            _payload: PhantomData,
        }
    }

    pub fn name(&self) -> &'static str {
        self.name
    }
}

/// Every service of the process set.
pub mod topics {
    use super::*;
    use quadstate_messages::*;

    /// Declares the set's topics and, from the same list, [`all`]: a topic added here is
    /// in every binding's table without another list to keep.
    macro_rules! set_topics {
        ($($(#[$m:meta])* $c:ident: $p:ty = $name:literal, $qos:expr, by $owner:ident;)+) => {
            $($(#[$m])* pub const $c: Topic<$p> = Topic::new($name, $qos);)+

            /// Every topic of the process set (the benchmark's ping and pong aside), with
            /// the role that publishes it; `health/<role>` for each role last.
            pub fn all() -> std::vec::Vec<TopicInfo> {
                let mut v = std::vec![$(info($c, Role::$owner)),+];
                v.extend(Role::ALL.iter().map(|r| info(health(*r), *r)));
                v
            }
        };
    }

    set_topics! {
        IMU: ImuSample = "imu", QOS_STREAM, by Imu;
        MOCAP: MocapSample = "mocap", QOS_STREAM, by Mocap;
        LEGS: LegState = "legs", QOS_STREAM, by Gait;
        COMMAND: LegCommand = "command", QOS_STREAM, by Gait;
        ESTIMATE: StateEstimate = "estimate", QOS_STREAM, by Estimator;
        /// The fixed-lag smoothed estimate (every `estimator.fixed_lag_every_ms`).
        ESTIMATE_SMOOTHED: StateEstimate = "estimate/smoothed", QOS_STREAM, by Estimator;
        SIM_TRUTH: SimTruth = "sim/truth", QOS_STREAM, by Sim;
        /// The estimator's aiding status: one record per aiding source, at the health rate.
        ESTIMATOR_AIDING: AidingStatus = "estimator/aiding", QOS_LATEST, by Estimator;
    }

    /// Event service the IMU reader notifies after each sample (the estimator's event mode).
    pub const IMU_EVENT: &str = "imu/event";
    /// Event service the simulator notifies after each `sim/truth` sample (sim sources wake on it).
    pub const SIM_TRUTH_EVENT: &str = "sim/truth/event";

    /// Ping and pong of `quadstate bench`'s hop measurement (our own samples, our QoS).
    pub const BENCH_PING: Topic<ImuSample> = Topic::new("bench/ping", QOS_STREAM);
    pub const BENCH_PONG: Topic<ImuSample> = Topic::new("bench/pong", QOS_STREAM);
    pub const BENCH_PING_EVENT: &str = "bench/ping/event";
    pub const BENCH_PONG_EVENT: &str = "bench/pong/event";

    /// A topic as a binding in another language sees it: its name, its payload's layout,
    /// its QoS (which a binding must request exactly, so that whichever side makes the
    /// service first, the other opens it) and the role that publishes it.
    #[derive(Debug, Clone, Copy)]
    pub struct TopicInfo {
        pub name: &'static str,
        pub payload: &'static quadstate_messages::schema::TypeSchema,
        pub qos: Qos,
        pub owner: Role,
    }

    fn info<P: quadstate_messages::schema::HasSchema>(t: Topic<P>, owner: Role) -> TopicInfo {
        TopicInfo {
            name: t.name,
            payload: P::SCHEMA,
            qos: t.qos,
            owner,
        }
    }

    /// `health/<role>`.
    pub const fn health(role: Role) -> Topic<Health> {
        let name = match role {
            Role::Sim => "health/sim",
            Role::Imu => "health/imu",
            Role::Mocap => "health/mocap",
            Role::Estimator => "health/estimator",
            Role::Gait => "health/gait",
            Role::Record => "health/record",
            Role::View => "health/view",
            Role::Bridge => "health/bridge",
        };
        Topic::new(name, QOS_LATEST)
    }
}

#[derive(Debug, thiserror::Error)]
pub enum BusOpenError {
    #[error(transparent)]
    Namespace(#[from] InvalidNamespace),
    #[error("invalid iceoryx2 node name {node:?}: {source}")]
    NodeName {
        node: String,
        #[source]
        source: SemanticStringError,
    },
    #[error("could not create the iceoryx2 node {node:?}: {source}")]
    Node {
        node: String,
        #[source]
        source: NodeCreationFailure,
    },
}

/// Why a port (and the service it belongs to) could not be made: iceoryx2's own error of
/// the step that failed, with the service's name.
#[derive(Debug, thiserror::Error)]
pub enum PortError {
    #[error("invalid service name {service:?}: {source}")]
    ServiceName {
        service: &'static str,
        #[source]
        source: ServiceNameError,
    },
    #[error("could not open the service {service:?}: {source}")]
    PublishSubscribe {
        service: &'static str,
        #[source]
        source: PublishSubscribeOpenOrCreateError,
    },
    #[error("could not open the event service {service:?}: {source}")]
    Event {
        service: &'static str,
        #[source]
        source: EventOpenOrCreateError,
    },
    #[error(
        "{service:?} already has its writer, alive (its writer lock, or every publisher slot \
         after sweeping dead nodes, held for {waited_ms} ms): is another process of this role \
         running in the namespace? alive nodes: {alive}"
    )]
    PublisherTaken {
        service: &'static str,
        waited_ms: u64,
        alive: String,
    },
    #[error("could not take the writer lock of {service:?} at {path:?}: {source}")]
    WriterLock {
        service: &'static str,
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(
        "{service:?} was made (by an older build?) for {allowed} publishers, not {PUBLISHER_SLOTS}: \
         stop the whole set so it is made again"
    )]
    TooManyPublishersAllowed {
        service: &'static str,
        allowed: usize,
    },
    #[error("could not create a publisher on {service:?}: {source}")]
    Publisher {
        service: &'static str,
        #[source]
        source: PublisherCreateError,
    },
    #[error("could not create a subscriber on {service:?}: {source}")]
    Subscriber {
        service: &'static str,
        #[source]
        source: SubscriberCreateError,
    },
    #[error("could not create a notifier on {service:?}: {source}")]
    Notifier {
        service: &'static str,
        #[source]
        source: NotifierCreateError,
    },
    #[error("could not create a listener on {service:?}: {source}")]
    Listener {
        service: &'static str,
        #[source]
        source: ListenerCreateError,
    },
}

#[derive(Debug, thiserror::Error)]
pub enum SendError {
    #[error("could not loan a sample on {service:?}: {source}")]
    Loan {
        service: &'static str,
        #[source]
        source: LoanError,
    },
    #[error("could not send on {service:?}: {source}")]
    Send {
        service: &'static str,
        #[source]
        source: iceoryx2::port::SendError,
    },
}

#[derive(Debug, thiserror::Error)]
#[error("could not receive on {service:?}: {source}")]
pub struct ReceiveError {
    pub service: &'static str,
    #[source]
    pub source: iceoryx2::port::ReceiveError,
}

/// A process's connection to the bus: one iceoryx2 node in one namespace.
pub struct Bus {
    node: Node<ipc::Service>,
    namespace: Namespace,
    config: Config,
}

impl Debug for Bus {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("Bus")
            .field("namespace", &self.namespace)
            .finish()
    }
}

/// Sets iceoryx2's own log level to errors (its default is chatty; real-time processes
/// must not print on their loop).
pub fn quiet_iceoryx2_logs() {
    set_log_level(LogLevel::Error);
}

impl Bus {
    /// Opens a node named `quadstate-<role>` (or `node_name`) in the namespace.
    pub fn open(namespace: &Namespace, node_name: &str) -> Result<Self, BusOpenError> {
        let config = namespace.iceoryx2_config()?;
        let name = NodeName::new(node_name).map_err(|source| BusOpenError::NodeName {
            node: node_name.to_string(),
            source,
        })?;
        let node = NodeBuilder::new()
            .name(&name)
            .config(&config)
            // The processes handle SIGINT/SIGTERM themselves.
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(|source| BusOpenError::Node {
                node: node_name.to_string(),
                source,
            })?;
        Ok(Self {
            node,
            namespace: namespace.clone(),
            config,
        })
    }

    pub fn for_role(namespace: &Namespace, role: Role) -> Result<Self, BusOpenError> {
        Self::open(namespace, &format!("quadstate-{}", role.name()))
    }

    pub fn namespace(&self) -> &Namespace {
        &self.namespace
    }

    fn service<P: Debug + ZeroCopySend + Copy + 'static>(
        &self,
        topic: Topic<P>,
    ) -> Result<PortFactory<ipc::Service, P, ()>, PortError> {
        let name = ServiceName::new(topic.name).map_err(|source| PortError::ServiceName {
            service: topic.name,
            source,
        })?;
        self.swept_if_full(
            || {
                self.node
                    .service_builder(&name)
                    .publish_subscribe::<P>()
                    .enable_safe_overflow(true)
                    .subscriber_max_buffer_size(topic.qos.subscriber_buffer)
                    .history_size(topic.qos.history)
                    .max_publishers(topic.qos.max_publishers)
                    .max_subscribers(topic.qos.max_subscribers)
                    .max_nodes(topic.qos.max_nodes)
                    .open_or_create()
            },
            |e| {
                matches!(
                    e,
                    PublishSubscribeOpenOrCreateError::PublishSubscribeOpenError(
                        PublishSubscribeOpenError::ExceedsMaxNumberOfNodes
                    )
                )
            },
        )
        .map_err(|source| PortError::PublishSubscribe {
            service: topic.name,
            source,
        })
    }

    /// `make`, and once more after a sweep that removed a dead node when it failed for a
    /// limit (`full`) the dead may be taking up: iceoryx2 no longer sweeps on opening a
    /// service (see [`Namespace::iceoryx2_config`]).
    fn swept_if_full<T, E>(
        &self,
        make: impl Fn() -> Result<T, E>,
        full: impl Fn(&E) -> bool,
    ) -> Result<T, E> {
        match make() {
            Err(e) if full(&e) && self.node.try_cleanup_dead_nodes().cleanups > 0 => make(),
            other => other,
        }
    }

    /// The topic's publisher. A topic has one writer: the one holding its writer lock (a
    /// file lock the kernel drops when the holder dies, so a killed writer's successor takes
    /// it at once). A lock held by a live process is waited for up to
    /// [`PUBLISHER_WAIT_MS`], then [`PortError::PublisherTaken`]. With the lock, the
    /// publisher takes a free one of the topic's [`PUBLISHER_SLOTS`]: the killed writer's
    /// port keeps its slot until swept (by the consumers, off the restart), so the
    /// successor does not wait for that sweep; if no slot is free (writers killed one after
    /// the other, none swept yet) it sweeps the namespace's dead nodes and tries again,
    /// within the same wait.
    pub fn publisher<P: Debug + ZeroCopySend + Copy + 'static>(
        &self,
        topic: Topic<P>,
    ) -> Result<Pub<P>, PortError> {
        let service = self.service(topic)?;
        // A service an older build made with more slots (it outlives a rolling upgrade in
        // /dev/shm) would let a second writer in: refuse it until the set restarts whole.
        let allowed =
            iceoryx2::service::port_factory::PortFactory::static_config(&service).max_publishers();
        if allowed > topic.qos.max_publishers {
            return Err(PortError::TooManyPublishersAllowed {
                service: topic.name,
                allowed,
            });
        }
        let mut retry = Retry::default();
        let taken = |waited_ms| PortError::PublisherTaken {
            service: topic.name,
            waited_ms,
            alive: alive_node_names(&self.config).join(", "),
        };
        let path = self.writer_lock_path(topic.name);
        let writer_lock = loop {
            match try_lock_writer(&path) {
                Ok(Some(file)) => break file,
                Ok(None) if retry.wait() => {}
                Ok(None) => return Err(taken(retry.waited_ms)),
                Err(source) => {
                    return Err(PortError::WriterLock {
                        service: topic.name,
                        path,
                        source,
                    })
                }
            }
        };
        let mut retried_at_once = 0;
        let publisher = loop {
            match service
                .publisher_builder()
                .backpressure_strategy(BackpressureStrategy::DiscardData)
                .max_loaned_samples(PUBLISHER_MAX_LOANED_SAMPLES)
                .create()
            {
                Ok(p) => break p,
                Err(PublisherCreateError::ExceedsMaxSupportedPublishers) => {
                    // Every slot held while the writer lock is ours: by killed writers not
                    // yet swept (or by a program that bypasses the lock). A sweep that
                    // removed a node has freed slots: try again at once; otherwise the
                    // nodes may be being swept right now elsewhere (iceoryx2 lets one at a
                    // time): wait and try again.
                    let swept = self.node.try_cleanup_dead_nodes().cleanups;
                    if swept > 0 && retried_at_once < PUBLISHER_RETRIES_AT_ONCE {
                        retried_at_once += 1;
                    } else if !retry.wait() {
                        return Err(taken(retry.waited_ms));
                    }
                }
                Err(source) => {
                    return Err(PortError::Publisher {
                        service: topic.name,
                        source,
                    })
                }
            }
        };
        Ok(Pub {
            publisher,
            _service: service,
            _writer_lock: writer_lock,
            name: topic.name,
            seq: 0,
        })
    }

    /// Where the writer lock of `service` is: `<root>/writers/<service, '/' as '.'>.lock`.
    fn writer_lock_path(&self, service: &str) -> PathBuf {
        self.namespace
            .root_path()
            .join(WRITER_LOCK_DIR)
            .join(format!("{}.lock", service.replace('/', ".")))
    }

    pub fn subscriber<P: Debug + ZeroCopySend + Copy + 'static>(
        &self,
        topic: Topic<P>,
    ) -> Result<Sub<P>, PortError> {
        let service = self.service(topic)?;
        let subscriber = self
            .swept_if_full(
                || {
                    service
                        .subscriber_builder()
                        .buffer_size(topic.qos.subscriber_buffer)
                        .create()
                },
                |e| matches!(e, SubscriberCreateError::ExceedsMaxSupportedSubscribers),
            )
            .map_err(|source| PortError::Subscriber {
                service: topic.name,
                source,
            })?;
        Ok(Sub {
            subscriber,
            _service: service,
            name: topic.name,
        })
    }

    fn event_service(
        &self,
        name: &'static str,
    ) -> Result<iceoryx2::service::port_factory::event::PortFactory<ipc::Service>, PortError> {
        let service_name = ServiceName::new(name).map_err(|source| PortError::ServiceName {
            service: name,
            source,
        })?;
        self.swept_if_full(
            || {
                self.node
                    .service_builder(&service_name)
                    .event()
                    .max_notifiers(4)
                    .max_listeners(8)
                    .max_nodes(16)
                    .open_or_create()
            },
            |e| {
                matches!(
                    e,
                    EventOpenOrCreateError::EventOpenError(EventOpenError::ExceedsMaxNumberOfNodes)
                )
            },
        )
        .map_err(|source| PortError::Event {
            service: name,
            source,
        })
    }

    pub fn notifier(&self, name: &'static str) -> Result<Notify, PortError> {
        let service = self.event_service(name)?;
        let notifier = self
            .swept_if_full(
                || service.notifier_builder().create(),
                |e| matches!(e, NotifierCreateError::ExceedsMaxSupportedNotifiers),
            )
            .map_err(|source| PortError::Notifier {
                service: name,
                source,
            })?;
        Ok(Notify { notifier })
    }

    pub fn listener(&self, name: &'static str) -> Result<Listen, PortError> {
        let service = self.event_service(name)?;
        let listener = self
            .swept_if_full(
                || service.listener_builder().create(),
                |e| matches!(e, ListenerCreateError::ExceedsMaxSupportedListeners),
            )
            .map_err(|source| PortError::Listener {
                service: name,
                source,
            })?;
        Ok(Listen { listener })
    }

    /// Removes the stale resources of every dead node of the namespace; returns how many
    /// nodes were cleaned up.
    pub fn sweep_dead_nodes(&self) -> u64 {
        self.node.try_cleanup_dead_nodes().cleanups
    }

    /// Nodes of the namespace: (alive, dead).
    pub fn count_nodes(&self) -> (usize, usize) {
        count_nodes_in(&self.config)
    }
}

/// The directory of the writer locks, in the namespace's root.
pub const WRITER_LOCK_DIR: &str = "writers";

/// The writer lock at `path`, if no one else holds it (the directory and file are made as
/// needed, readable by the set's user only). It is `flock(2)`, as Python's `fcntl.flock`
/// takes it, so Rust and Python writers exclude each other; a file that was removed or
/// replaced after it was opened (a namespace's leftovers removed meanwhile) is not the lock
/// any more: opened again.
fn try_lock_writer(path: &std::path::Path) -> std::io::Result<Option<std::fs::File>> {
    use std::os::fd::AsRawFd;
    use std::os::unix::fs::{DirBuilderExt, MetadataExt, OpenOptionsExt};
    loop {
        if let Some(dir) = path.parent() {
            std::fs::DirBuilder::new()
                .recursive(true)
                .mode(0o750)
                .create(dir)?;
        }
        let file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .mode(0o600)
            .open(path)?;
        // SAFETY: flock on a descriptor this function owns.
        if unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } != 0 {
            let e = std::io::Error::last_os_error();
            return match e.raw_os_error() {
                Some(libc::EWOULDBLOCK) => Ok(None),
                _ => Err(e),
            };
        }
        let held = file.metadata()?;
        match std::fs::metadata(path) {
            Ok(now) if now.dev() == held.dev() && now.ino() == held.ino() => return Ok(Some(file)),
            Ok(_) => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(e),
        }
    }
}

/// The waits of [`Bus::publisher`]: every 1 ms for the first [`PUBLISHER_FAST_RETRY_MS`] (a
/// sweep elsewhere ends within it), then growing to [`PUBLISHER_RETRY_MS`] (a live holder);
/// none after [`PUBLISHER_WAIT_MS`] in all.
struct Retry {
    waited_ms: u64,
    retry_ms: u64,
}

impl Default for Retry {
    fn default() -> Self {
        Self {
            waited_ms: 0,
            retry_ms: 1,
        }
    }
}

impl Retry {
    /// Waits once; false (without waiting) when the time is up.
    fn wait(&mut self) -> bool {
        if self.waited_ms >= PUBLISHER_WAIT_MS {
            return false;
        }
        std::thread::sleep(Duration::from_millis(self.retry_ms));
        self.waited_ms += self.retry_ms;
        if self.waited_ms >= PUBLISHER_FAST_RETRY_MS {
            self.retry_ms = (self.retry_ms * 2).min(PUBLISHER_RETRY_MS);
        }
        true
    }
}

/// Samples a publisher may hold on loan at once (one being written, one spare).
pub const PUBLISHER_MAX_LOANED_SAMPLES: usize = 2;

/// How long [`Bus::publisher`] waits for a topic's writer lock held by a live process, or
/// for a free slot (sweeping), ms.
pub const PUBLISHER_WAIT_MS: u64 = 1000;
/// How long [`Bus::publisher`] retries every 1 ms (a sweep elsewhere ends within it), ms.
const PUBLISHER_FAST_RETRY_MS: u64 = 50;
/// The longest wait between two tries, ms.
const PUBLISHER_RETRY_MS: u64 = 20;
/// Retries without a wait after sweeps that removed a node (bounded, so a namespace whose
/// nodes keep dying cannot keep it from waiting).
const PUBLISHER_RETRIES_AT_ONCE: u32 = 4;

fn alive_node_names(config: &Config) -> Vec<String> {
    let mut names = Vec::new();
    let _ = Node::<ipc::Service>::list(config, |state| {
        if let NodeState::Alive(view) = state {
            let name = NodeView::details(&view)
                .as_ref()
                .map_or_else(|| "?".to_string(), |d| d.name().to_string());
            names.push(name);
        }
        CallbackProgression::Continue
    });
    names
}

fn count_nodes_in(config: &Config) -> (usize, usize) {
    let mut alive = 0;
    let mut dead = 0;
    let _ = Node::<ipc::Service>::list(config, |state| {
        match state {
            NodeState::Alive(_) => alive += 1,
            NodeState::Dead(_) => dead += 1,
            _ => {}
        }
        CallbackProgression::Continue
    });
    (alive, dead)
}

/// The names of a namespace's live nodes, without opening a node of one's own.
pub fn alive_nodes(namespace: &Namespace) -> Result<Vec<String>, InvalidNamespace> {
    Ok(alive_node_names(&namespace.iceoryx2_config()?))
}

/// Nodes of a namespace: (alive, dead), without opening a node of one's own.
pub fn count_nodes(namespace: &Namespace) -> Result<(usize, usize), InvalidNamespace> {
    Ok(count_nodes_in(&namespace.iceoryx2_config()?))
}

/// Removes the stale resources of the namespace's dead nodes without opening a node.
pub fn sweep_dead_nodes(namespace: &Namespace) -> Result<u64, InvalidNamespace> {
    let config = namespace.iceoryx2_config()?;
    let mut cleaned = 0;
    let _ = Node::<ipc::Service>::list(&config, |state| {
        if let NodeState::Dead(view) = state {
            if view.try_remove_stale_resources().is_ok() {
                cleaned += 1;
            }
        }
        CallbackProgression::Continue
    });
    Ok(cleaned)
}

/// Files in /dev/shm that belong to the namespace.
pub fn shm_files(namespace: &Namespace) -> Vec<PathBuf> {
    let prefix = namespace.file_prefix();
    let Ok(dir) = std::fs::read_dir("/dev/shm") else {
        return Vec::new();
    };
    let mut files: Vec<PathBuf> = dir
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().starts_with(&prefix))
        .map(|e| e.path())
        .collect();
    files.sort();
    files
}

#[derive(Debug, thiserror::Error)]
pub enum LeftoverRemovalError {
    #[error(transparent)]
    Namespace(#[from] InvalidNamespace),
    #[error("{alive} node(s) of namespace {namespace:?} are still alive")]
    NodesAlive { namespace: String, alive: usize },
}

/// Once no node of the namespace is alive: sweeps dead nodes, then removes what iceoryx2
/// leaves behind (the `…global_mgmt` file and any file of the namespace in /dev/shm, and the
/// namespace's root directory). Returns the number of /dev/shm files removed.
pub fn remove_namespace_leftovers(namespace: &Namespace) -> Result<usize, LeftoverRemovalError> {
    sweep_dead_nodes(namespace)?;
    let (alive, _) = count_nodes(namespace)?;
    if alive > 0 {
        return Err(LeftoverRemovalError::NodesAlive {
            namespace: namespace.as_str().to_string(),
            alive,
        });
    }
    let mut removed = 0;
    for file in shm_files(namespace) {
        if std::fs::remove_file(&file).is_ok() {
            removed += 1;
        }
    }
    let _ = std::fs::remove_dir_all(namespace.root_path());
    Ok(removed)
}

/// A publisher of one topic; stamps the header (`seq`, `sent_ns`) of every sample.
pub struct Pub<P: Debug + ZeroCopySend + Copy + 'static> {
    publisher: Publisher<ipc::Service, P, ()>,
    _service: PortFactory<ipc::Service, P, ()>,
    /// Held for the publisher's life (the kernel releases it when the process dies).
    _writer_lock: std::fs::File,
    name: &'static str,
    seq: u64,
}

/// Samples whose header the bus writes.
pub trait Stamped {
    fn header_mut(&mut self) -> &mut Header;
    fn header(&self) -> &Header;
}

macro_rules! stamped {
    ($($t:ty),*) => {$(
        impl Stamped for $t {
            fn header_mut(&mut self) -> &mut Header { &mut self.header }
            fn header(&self) -> &Header { &self.header }
        }
    )*};
}
stamped!(
    quadstate_messages::ImuSample,
    quadstate_messages::MocapSample,
    quadstate_messages::LegState,
    quadstate_messages::LegCommand,
    quadstate_messages::StateEstimate,
    quadstate_messages::Health,
    quadstate_messages::SimTruth,
    quadstate_messages::AidingStatus
);

impl<P: Debug + ZeroCopySend + Copy + Stamped + 'static> Pub<P> {
    /// Writes `value` into a loaned shared-memory sample with the next `seq` and `sent_ns`,
    /// and sends it. Never blocks. Returns the sequence number used.
    pub fn publish(&mut self, value: P, sent_ns: u64) -> Result<u64, SendError> {
        self.publish_now(value, || sent_ns)
    }

    /// Like [`Pub::publish`], but stamps `sent_ns` from `clock` at the last moment, after the
    /// loan, so the stamp is as close to the send as possible.
    pub fn publish_now(&mut self, value: P, clock: impl Fn() -> u64) -> Result<u64, SendError> {
        self.seq += 1;
        let seq = self.seq;
        self.loan_and_send(value, |v| {
            let header = v.header_mut();
            header.seq = seq;
            header.sent_ns = clock();
        })?;
        Ok(seq)
    }

    /// Sends `value` with its header exactly as given (`seq`, `stamp_ns`, `sent_ns`): for
    /// replaying recorded samples and for fault injection. Never blocks.
    pub fn publish_as_is(&mut self, value: P) -> Result<(), SendError> {
        self.loan_and_send(value, |_| {})
    }

    /// Loans a sample, lets `fill` finish the value (after the loan, so a stamp taken there is
    /// as late as it can be), writes and sends it.
    fn loan_and_send(&mut self, mut value: P, fill: impl FnOnce(&mut P)) -> Result<(), SendError> {
        let sample = self
            .publisher
            .loan_uninit()
            .map_err(|source| SendError::Loan {
                service: self.name,
                source,
            })?;
        fill(&mut value);
        sample
            .write_payload(value)
            .send()
            .map(|_| ())
            .map_err(|source| SendError::Send {
                service: self.name,
                source,
            })
    }

    pub fn last_seq(&self) -> u64 {
        self.seq
    }
}

/// A subscriber of one topic.
pub struct Sub<P: Debug + ZeroCopySend + Copy + 'static> {
    subscriber: Subscriber<ipc::Service, P, ()>,
    _service: PortFactory<ipc::Service, P, ()>,
    name: &'static str,
}

impl<P: Debug + ZeroCopySend + Copy + 'static> Sub<P> {
    /// The oldest sample not yet received, copied out of shared memory.
    pub fn receive(&self) -> Result<Option<P>, ReceiveError> {
        match self.subscriber.receive() {
            Ok(Some(sample)) => Ok(Some(*sample.payload())),
            Ok(None) => Ok(None),
            Err(source) => Err(ReceiveError {
                service: self.name,
                source,
            }),
        }
    }

    /// The publishers and subscribers the topic has now (every process's, this one's too;
    /// a killed writer's port counts until it is swept).
    pub fn ports(&self) -> (usize, usize) {
        use iceoryx2::service::port_factory::PortFactory as _;
        let d = self._service.dynamic_config();
        (d.number_of_publishers(), d.number_of_subscribers())
    }

    /// Drains the buffer; returns the newest sample and how many were drained.
    pub fn latest(&self) -> Result<(Option<P>, usize), ReceiveError> {
        let mut newest = None;
        let mut n = 0;
        while let Some(s) = self.receive()? {
            newest = Some(s);
            n += 1;
        }
        Ok((newest, n))
    }
}

/// An event notifier (wakes listeners).
pub struct Notify {
    notifier: Notifier<ipc::Service>,
}

impl Notify {
    pub fn notify(&self) -> bool {
        self.notifier.notify().is_ok()
    }
}

/// An event listener.
pub struct Listen {
    listener: Listener<ipc::Service>,
}

impl Listen {
    /// Waits up to `timeout` for a notification; returns whether one arrived.
    pub fn wait(&self, timeout: Duration) -> bool {
        let mut woke = false;
        let _ = self.listener.timed_wait(|_| woke = true, timeout);
        woke
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use quadstate_messages::ImuSample;

    fn unique_namespace(tag: &str) -> Namespace {
        Namespace::new(&format!("t-{tag}-{}", std::process::id())).unwrap()
    }

    #[test]
    fn every_topic_is_listed_once_with_its_owner() {
        let all = topics::all();
        for (i, t) in all.iter().enumerate() {
            assert!(
                all[..i].iter().all(|o| o.name != t.name),
                "{} twice",
                t.name
            );
        }
        for role in Role::ALL {
            let h = all.iter().find(|t| t.name == topics::health(role).name());
            assert_eq!(h.map(|t| t.owner), Some(role));
        }
        let est = all
            .iter()
            .find(|t| t.name == "estimate")
            .map(|t| (t.owner, t.payload.name));
        assert_eq!(est, Some((Role::Estimator, "StateEstimate")));
    }

    #[test]
    fn namespaces_reject_characters_that_could_escape_the_prefix() {
        assert!(Namespace::new("lab-1_a").is_ok());
        assert!(Namespace::new("").is_err());
        assert!(Namespace::new("../x").is_err());
        assert!(Namespace::new("Upper").is_err());
        assert!(Namespace::new(&"a".repeat(Namespace::MAX_LEN + 1)).is_err());
    }

    #[test]
    fn a_namespace_of_the_longest_name_allowed_can_make_event_listeners() {
        // The pid's last digits keep the name at the limit and unique.
        let pid = format!("{:07}", std::process::id());
        let name = format!(
            "lst-{}-{}",
            "x".repeat(Namespace::MAX_LEN - 4 - 8),
            &pid[pid.len() - 7..]
        );
        assert_eq!(name.len(), Namespace::MAX_LEN);
        // The default root, and the longest root a config may name.
        let longest_root = format!("/dev/shm/qs-{}", &pid[pid.len() - 7..]);
        let longest_root = format!(
            "{longest_root}{}",
            "r".repeat(ROOT_DIR_MAX_LEN - longest_root.len())
        );
        assert_eq!(longest_root.len(), ROOT_DIR_MAX_LEN);
        for root in [DEFAULT_ROOT_DIR, longest_root.as_str()] {
            let ns = Namespace::new(&name)
                .unwrap()
                .with_root_dir(std::path::Path::new(root));
            {
                let bus = Bus::open(&ns, "test-node").unwrap();
                let listener = bus.listener(topics::IMU_EVENT);
                assert!(listener.is_ok(), "root {root}: {:?}", listener.err());
                let notifier = bus.notifier(topics::IMU_EVENT);
                assert!(notifier.is_ok(), "root {root}: {:?}", notifier.err());
            }
            remove_namespace_leftovers(&ns).unwrap();
        }
        let _ = std::fs::remove_dir_all(&longest_root);
    }

    #[test]
    fn a_sample_published_is_received_with_its_header_stamped() {
        let ns = unique_namespace("pubsub");
        {
            let bus = Bus::open(&ns, "test-node").unwrap();
            let mut publisher = bus.publisher(topics::IMU).unwrap();
            let subscriber = bus.subscriber(topics::IMU).unwrap();
            let mut s = ImuSample::default();
            s.header.stamp_ns = 42;
            s.gyro_radps = [1.0, 2.0, 3.0];
            publisher.publish(s, 99).unwrap();
            publisher.publish(s, 100).unwrap();
            let first = subscriber.receive().unwrap().unwrap();
            assert_eq!(first.header.seq, 1);
            assert_eq!(first.header.stamp_ns, 42);
            assert_eq!(first.header.sent_ns, 99);
            assert_eq!(first.gyro_radps, [1.0, 2.0, 3.0]);
            let (newest, n) = subscriber.latest().unwrap();
            assert_eq!(n, 1);
            assert_eq!(newest.unwrap().header.seq, 2);
        }
        remove_namespace_leftovers(&ns).unwrap();
        assert!(shm_files(&ns).is_empty());
    }

    #[test]
    fn a_publisher_never_blocks_when_a_subscriber_does_not_read() {
        let ns = unique_namespace("overflow");
        {
            let bus = Bus::open(&ns, "test-node").unwrap();
            let mut publisher = bus.publisher(topics::IMU).unwrap();
            let subscriber = bus.subscriber(topics::IMU).unwrap();
            let n = topics::IMU.qos.subscriber_buffer as u64 * 4;
            for i in 0..n {
                publisher.publish(ImuSample::default(), i).unwrap();
            }
            // The oldest were overwritten: the first one left is a late one.
            let first = subscriber.receive().unwrap().unwrap();
            assert!(first.header.seq > n - topics::IMU.qos.subscriber_buffer as u64 - 1);
        }
        remove_namespace_leftovers(&ns).unwrap();
    }

    #[test]
    fn a_second_publisher_of_a_topic_is_refused_and_the_first_keeps_working() {
        let ns = unique_namespace("one-pub");
        {
            let first_bus = Bus::open(&ns, "quadstate-imu").unwrap();
            let mut first = first_bus.publisher(topics::IMU).unwrap();
            let reader = Bus::open(&ns, "reader").unwrap();
            let sub = reader.subscriber(topics::IMU).unwrap();
            let rogue = Bus::open(&ns, "rogue").unwrap();
            let e = rogue
                .publisher(topics::IMU)
                .err()
                .expect("a second publisher");
            assert!(
                matches!(e, PortError::PublisherTaken { service: "imu", waited_ms, .. } if waited_ms >= PUBLISHER_WAIT_MS),
                "{e}"
            );
            let text = e.to_string();
            assert!(
                text.contains("quadstate-imu") && text.contains("\"imu\""),
                "{text}"
            );
            first.publish(ImuSample::default(), 7).unwrap();
            assert_eq!(sub.receive().unwrap().unwrap().header.seq, 1);
            // Another topic is free for it.
            assert!(rogue.publisher(topics::MOCAP).is_ok());
        }
        remove_namespace_leftovers(&ns).unwrap();
    }

    /// A publisher as its process's death leaves it: the port keeps its slot (here its
    /// node lives on, so no sweep frees it), the writer lock is gone. Returns the port, to
    /// be dropped at the test's end.
    fn abandon<P: Debug + ZeroCopySend + Copy + 'static>(
        p: Pub<P>,
    ) -> (
        Publisher<ipc::Service, P, ()>,
        PortFactory<ipc::Service, P, ()>,
    ) {
        let Pub {
            publisher,
            _service,
            _writer_lock,
            ..
        } = p;
        drop(_writer_lock);
        (publisher, _service)
    }

    #[test]
    fn a_killed_writers_successor_takes_the_spare_slot_at_once_and_a_third_is_refused() {
        let ns = unique_namespace("spare-slot");
        {
            let reader = Bus::open(&ns, "reader").unwrap();
            let sub = reader.subscriber(topics::IMU).unwrap();
            let first = Bus::open(&ns, "first").unwrap();
            let abandoned = abandon(first.publisher(topics::IMU).unwrap());
            let successor = Bus::open(&ns, "successor").unwrap();
            let t0 = std::time::Instant::now();
            let mut p = successor.publisher(topics::IMU).unwrap();
            // No wait: the first try has the lock and the spare slot.
            assert!(t0.elapsed() < Duration::from_millis(PUBLISHER_FAST_RETRY_MS));
            assert_eq!(sub.ports().0, 2, "the abandoned port and the successor's");
            p.publish(ImuSample::default(), 7).unwrap();
            assert_eq!(sub.receive().unwrap().unwrap().header.seq, 1);
            // The successor holds the lock: a third is refused, the reason names the lock.
            let third = Bus::open(&ns, "third").unwrap();
            let e = third
                .publisher(topics::IMU)
                .err()
                .expect("a third publisher");
            assert!(
                matches!(e, PortError::PublisherTaken { service: "imu", waited_ms, .. } if waited_ms >= PUBLISHER_WAIT_MS),
                "{e}"
            );
            assert!(e.to_string().contains("writer lock"), "{e}");
            drop(abandoned);
        }
        remove_namespace_leftovers(&ns).unwrap();
    }

    #[test]
    fn with_the_writer_lock_free_but_every_slot_held_by_the_living_the_publisher_is_refused() {
        let ns = unique_namespace("slots-held");
        {
            let holders: Vec<Bus> = (0..PUBLISHER_SLOTS)
                .map(|i| Bus::open(&ns, &format!("holder-{i}")).unwrap())
                .collect();
            let abandoned: Vec<_> = holders
                .iter()
                .map(|h| abandon(h.publisher(topics::MOCAP).unwrap()))
                .collect();
            let late = Bus::open(&ns, "late").unwrap();
            let e = late
                .publisher(topics::MOCAP)
                .err()
                .expect("no slot is free");
            assert!(
                matches!(e, PortError::PublisherTaken { service: "mocap", waited_ms, .. } if waited_ms >= PUBLISHER_WAIT_MS),
                "{e}"
            );
            drop(abandoned);
        }
        remove_namespace_leftovers(&ns).unwrap();
    }

    #[test]
    fn two_namespaces_do_not_see_each_other() {
        let a = unique_namespace("iso-a");
        let b = unique_namespace("iso-b");
        {
            let bus_a = Bus::open(&a, "a").unwrap();
            let bus_b = Bus::open(&b, "b").unwrap();
            let mut pa = bus_a.publisher(topics::IMU).unwrap();
            let sb = bus_b.subscriber(topics::IMU).unwrap();
            pa.publish(ImuSample::default(), 1).unwrap();
            assert!(sb.receive().unwrap().is_none());
        }
        remove_namespace_leftovers(&a).unwrap();
        remove_namespace_leftovers(&b).unwrap();
        assert!(shm_files(&a).is_empty() && shm_files(&b).is_empty());
    }

    #[test]
    fn leftovers_are_not_removed_while_a_node_is_alive() {
        let ns = unique_namespace("alive");
        let bus = Bus::open(&ns, "x").unwrap();
        let _p = bus.publisher(topics::IMU).unwrap();
        assert!(matches!(
            remove_namespace_leftovers(&ns),
            Err(LeftoverRemovalError::NodesAlive { .. })
        ));
        drop(_p);
        drop(bus);
        remove_namespace_leftovers(&ns).unwrap();
        assert!(shm_files(&ns).is_empty());
    }
}
