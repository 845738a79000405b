//! Instance names, service names, and the one place that creates or opens every iceoryx2
//! service of a swarm with the same limits.
//!
//! Every service is created by whoever comes first (`open_or_create`) with the limits fixed
//! here; an opener asking for other limits would fail, so no process builds a service itself.
//! Each publish-subscribe service has a companion event service: a subscriber cannot be
//! attached to a wait, so senders `notify()` after `send()` and receivers wait on the listener.
//! Rules kept for the zenoh tunnel (`../shared/notes/cross-host.md`): no `max_publishers(1)`,
//! spare ports on every service, no notifier created/dropped/dead events and no event deadline
//! (deadlines live on the receiving side), liveness from payload heartbeats.

/// The publisher a sample came from.
pub type PublisherId = iceoryx2::identifiers::UniquePublisherId;

use crate::broadcast::BroadcastHeader;
use crate::follower_action::FollowerAction;
use crate::image_frame::ImageFrame;
use crate::limits::{MAX_BROADCAST_BYTES, MAX_FOLLOWERS, SPARE_PORTS};
use crate::peer_message::PeerMessage;
use crate::world_state::WorldState;
use core::fmt::Debug;
use core::time::Duration;
use iceoryx2::node::NodeView;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::{event, publish_subscribe};

/// Processes per swarm besides the followers: world, leader, launcher monitor.
const FIXED_PROCESSES: usize = 3;
/// Ports of one kind a service admits: every process of the swarm plus the spares.
const MAX_PORTS: usize = MAX_FOLLOWERS + FIXED_PROCESSES + SPARE_PORTS;
/// Nodes a service admits: every process plus the spares.
const MAX_NODES: usize = MAX_FOLLOWERS + FIXED_PROCESSES + 2 * SPARE_PORTS;
/// Samples a subscriber buffers per publisher. Lockstep keeps at most a few in flight;
/// the world re-publishes its state while waiting, so a little slack avoids losing actions.
const SUBSCRIBER_BUFFER: usize = 8;
/// The same for follower actions: room for a whole tick of them from one publisher. Across
/// hosts every remote follower's action reaches the world through host 0's one tunnel
/// publisher, within a millisecond of the others; with 8, 32 followers over 3 hosts lost
/// actions to the overflow every tick and ran at 6 ticks/s, round trip p99 1 s
/// (`swarm bench lockstep --hosts 3`).
/// MASIA's peer messages use it too: behind a tunnel, one publisher carries every remote
/// follower's message of a tick.
const ACTION_BUFFER: usize = MAX_PORTS;
/// First loan size of the broadcast slice; larger frames grow the segment (power of two).
const INITIAL_FRAME_BYTES: usize = 1024;

/// Errors of the IPC layer; each names the service or port it concerns.
#[derive(Debug, thiserror::Error)]
pub enum IpcError {
    /// The instance name is not usable in file and service names.
    #[error("invalid instance name {name:?}: use 1-24 characters from [A-Za-z0-9_-]")]
    InstanceName { name: String },
    /// The node (this process's iceoryx2 identity) could not be created.
    #[error("cannot create iceoryx2 node {name:?}: {detail}")]
    Node { name: String, detail: String },
    /// A service could not be created or opened (usually: limits or types of a stale peer).
    #[error("cannot open service {service:?}: {detail}")]
    Service { service: String, detail: String },
    /// A port (publisher, subscriber, notifier, listener) could not be created.
    #[error("cannot create {port} on {service:?}: {detail}")]
    Port {
        port: &'static str,
        service: String,
        detail: String,
    },
    /// Sending, receiving, waiting or listing failed at run time.
    #[error("{op} on {service:?} failed: {detail}")]
    Io {
        op: &'static str,
        service: String,
        detail: String,
    },
    /// A frame is longer than the broadcast limit.
    #[error("broadcast frame of {len} bytes exceeds the limit of {MAX_BROADCAST_BYTES}")]
    FrameTooLong { len: usize },
}

/// Name of one swarm on this machine: part of every service name and of the iceoryx2 file
/// prefix, so two swarms (or two tests) never see each other.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Instance(String);

impl Instance {
    /// Validates an instance name.
    pub fn new(name: &str) -> Result<Self, IpcError> {
        let ok = !name.is_empty()
            && name.len() <= 24
            && name
                .bytes()
                .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-');
        if ok {
            Ok(Self(name.to_string()))
        } else {
            Err(IpcError::InstanceName {
                name: name.to_string(),
            })
        }
    }

    /// The name as given.
    pub fn as_str(&self) -> &str {
        &self.0
    }

    /// Service name for a topic of this instance.
    pub fn service_name(&self, topic: &str) -> String {
        format!("sbc/{}/{topic}", self.0)
    }

    /// The iceoryx2 configuration of this instance: default settings with a file prefix of
    /// its own, so node lists and stale-resource cleanup stay within the instance.
    pub fn iceoryx_config(&self) -> Config {
        let mut cfg = Config::default();
        let prefix = format!("sbc_{}_", self.0);
        // The instance name was validated above, so the prefix is a legal file name.
        if let Ok(p) = FileName::new(prefix.as_bytes()) {
            cfg.global.prefix = p;
        }
        cfg
    }
}

/// The topics of a swarm; the service names are `sbc/<instance>/<topic>`.
pub mod topic {
    /// World ground truth, [`crate::WorldState`].
    pub const WORLD_STATE: &str = "world/state";
    /// Wake-ups for new world states.
    pub const WORLD_STATE_EVENT: &str = "world/state-event";
    /// Leader broadcast frames: `[u8]` behind a [`crate::BroadcastHeader`].
    pub const BROADCAST: &str = "leader/broadcast";
    /// Wake-ups for new broadcast frames.
    pub const BROADCAST_EVENT: &str = "leader/broadcast-event";
    /// Follower actions, one publisher per follower, [`crate::FollowerAction`].
    pub const ACTION: &str = "followers/action";
    /// Wake-ups for new actions.
    pub const ACTION_EVENT: &str = "followers/action-event";
    /// MASIA's peer messages, one publisher per follower, every follower subscribed,
    /// [`crate::PeerMessage`].
    pub const PEER_MESSAGE: &str = "followers/message";
    /// Wake-ups for new peer messages.
    pub const PEER_MESSAGE_EVENT: &str = "followers/message-event";
    /// The leader's semantic images, [`crate::image_frame::ImageFrame`] (for the recorder).
    pub const LEADER_IMAGE: &str = "leader/image";
    /// Wake-ups for new leader images.
    pub const LEADER_IMAGE_EVENT: &str = "leader/image-event";
    /// Reconstructions of the followers that publish them, [`crate::image_frame::ImageFrame`].
    pub const FOLLOWER_IMAGE: &str = "followers/image";
    /// Wake-ups for new reconstructions.
    pub const FOLLOWER_IMAGE_EVENT: &str = "followers/image-event";
}

/// Node name of follower `id`.
pub fn follower_node_name(id: usize) -> String {
    format!("follower-{id}")
}

type Svc = ipc::Service;
type FrameFactory = publish_subscribe::PortFactory<Svc, [u8], BroadcastHeader>;

/// A process's iceoryx2 node within one swarm instance, and the factory of its ports.
pub struct SwarmNode {
    node: Node<Svc>,
    instance: Instance,
    config: Config,
}

/// Publisher plus notifier of one fixed-size message type.
pub struct Outbox<T: Debug + Copy + ZeroCopySend + 'static> {
    service: String,
    publisher: Publisher<Svc, T, ()>,
    notifier: Notifier<Svc>,
}

/// Subscriber plus listener of one fixed-size message type.
pub struct Inbox<T: Debug + Copy + ZeroCopySend + 'static> {
    service: String,
    factory: publish_subscribe::PortFactory<Svc, T, ()>,
    subscriber: Subscriber<Svc, T, ()>,
    listener: Listener<Svc>,
    failed_waits: core::cell::Cell<u32>,
    /// When the last wake-up came and the gap to the next re-check after it.
    recheck: core::cell::Cell<Option<(std::time::Instant, Duration)>>,
    /// Whether the last wait ended without a wake-up.
    unwoken: core::cell::Cell<bool>,
    /// Drains after a wait without a wake-up that found samples.
    found_unwoken: core::cell::Cell<u64>,
}

/// Re-checks after a wake-up, first this long after it, then at doubling gaps: a wake-up
/// that crossed a zenoh tunnel can come before its sample. The tunnel forwards a service's
/// samples and its events in separate steps of each propagation (iceoryx2 0.9.3's
/// `Tunnel::propagate`: every publish-subscribe service, then every event service), so a
/// sample published between the two steps leaves one period after its event, and the far
/// side's listener wakes, finds nothing, and would sleep out its whole timeout (100 ms for
/// the world's actions, 50 ms for a follower's state). `swarm-tunnel` keeps the order (its
/// backend lets an event through only a pass after the event came, `tunnel/src/waking.rs`);
/// the re-checks (0.2, 0.6, 1.4, 3.0, 6.2, 12.6, 25.4 ms) cover any tunnel that does not,
/// iceoryx2's own with periods up to 16 ms.
const RECHECK_FIRST: Duration = Duration::from_micros(200);
/// The longest re-check gap; after it the waits are whole again until the next wake-up.
const RECHECK_LAST: Duration = Duration::from_millis(16);

/// The shortest wait handed to the listener.
const MIN_WAIT: Duration = Duration::from_micros(50);

/// The re-check after the one due at `at + gap`, if any.
fn next_recheck(at: std::time::Instant, gap: Duration) -> Option<(std::time::Instant, Duration)> {
    (gap * 2 <= RECHECK_LAST).then(|| (at + gap, gap * 2))
}

/// Consecutive failed waits tolerated before a wait error is reported. A signal (SIGINT,
/// SIGTERM, SIGCHLD in the launcher) interrupts the listener's socket read, which iceoryx2
/// 0.9.3 reports as `InternalFailure`; callers drain and re-check their stop flag anyway, so
/// an interrupted wait is just an early return. A persistent failure still surfaces.
const MAX_FAILED_WAITS: u32 = 100;

/// No state arrived for too long: the world is gone.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("no world state for {waited_ms} ms (last tick {last_tick:?}): the world is gone")]
pub struct WorldSilent {
    /// How long nothing arrived.
    pub waited_ms: u64,
    /// The last tick seen, if any.
    pub last_tick: Option<u64>,
}

/// Why [`StateWatch::poll`] failed.
#[derive(Debug, thiserror::Error)]
pub enum WatchError {
    /// Shared-memory communication failed.
    #[error(transparent)]
    Ipc(#[from] IpcError),
    /// The world is gone.
    #[error(transparent)]
    Silent(#[from] WorldSilent),
}

/// The world-state subscription of a non-world process with the silence rule they all
/// share: nothing for `startup` before the first state, or for `silent` after it, means
/// the world is gone. (The world re-publishes at least once per action deadline.)
pub struct StateWatch {
    inbox: Inbox<WorldState>,
    startup: Duration,
    silent: Duration,
    last_heard: std::time::Instant,
    last_tick: Option<u64>,
}

impl StateWatch {
    /// Wraps a state inbox.
    pub fn new(inbox: Inbox<WorldState>, startup: Duration, silent: Duration) -> Self {
        Self {
            inbox,
            startup,
            silent,
            last_heard: std::time::Instant::now(),
            last_tick: None,
        }
    }

    /// States found by a wait that no wake-up ended ([`Inbox::found_without_wakeup`]).
    pub fn found_without_wakeup(&self) -> u64 {
        self.inbox.found_without_wakeup()
    }

    /// Waits up to 50 ms; the newest state received (not yet validated), `None` if nothing
    /// came, or the silence error.
    pub fn poll(&mut self) -> Result<Option<WorldState>, WatchError> {
        self.inbox.wait(Duration::from_millis(50))?;
        match self.inbox.drain()?.into_iter().last() {
            Some(s) => {
                self.last_heard = std::time::Instant::now();
                self.last_tick = Some(s.tick);
                Ok(Some(s))
            }
            None => {
                let limit = if self.last_tick.is_some() {
                    self.silent
                } else {
                    self.startup
                };
                let waited = self.last_heard.elapsed();
                if waited > limit {
                    Err(WorldSilent {
                        waited_ms: waited.as_millis() as u64,
                        last_tick: self.last_tick,
                    }
                    .into())
                } else {
                    Ok(None)
                }
            }
        }
    }
}

/// The leader's broadcast sender.
pub struct FrameOutbox {
    service: String,
    publisher: Publisher<Svc, [u8], BroadcastHeader>,
    notifier: Notifier<Svc>,
}

/// A follower's broadcast receiver.
pub struct FrameInbox {
    service: String,
    subscriber: Subscriber<Svc, [u8], BroadcastHeader>,
    listener: Listener<Svc>,
}

fn err_service(service: &str, e: impl Debug) -> IpcError {
    IpcError::Service {
        service: service.to_string(),
        detail: format!("{e:?}"),
    }
}

fn err_port(port: &'static str, service: &str, e: impl Debug) -> IpcError {
    IpcError::Port {
        port,
        service: service.to_string(),
        detail: format!("{e:?}"),
    }
}

fn err_io(op: &'static str, service: &str, e: impl Debug) -> IpcError {
    IpcError::Io {
        op,
        service: service.to_string(),
        detail: format!("{e:?}"),
    }
}

impl SwarmNode {
    /// Creates the node `name` in `instance`. Signal handling stays with the process (the
    /// binaries install their own flags), and creation cleans up nodes of this instance that
    /// died without cleaning up (e.g. after a `kill -9` of a whole swarm).
    pub fn create(instance: &Instance, name: &str) -> Result<Self, IpcError> {
        let config = instance.iceoryx_config();
        let node_err = |detail: String| IpcError::Node {
            name: name.to_string(),
            detail,
        };
        let node_name = NodeName::new(name).map_err(|e| node_err(format!("{e:?}")))?;
        let node = NodeBuilder::new()
            .name(&node_name)
            .config(&config)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<Svc>()
            .map_err(|e| node_err(format!("{e:?}")))?;
        Ok(Self {
            node,
            instance: instance.clone(),
            config,
        })
    }

    /// The instance this node belongs to.
    pub fn instance(&self) -> &Instance {
        &self.instance
    }

    fn pubsub<T: Debug + Copy + ZeroCopySend + 'static>(
        &self,
        topic: &str,
        history: usize,
    ) -> Result<(String, publish_subscribe::PortFactory<Svc, T, ()>), IpcError> {
        let name = self.instance.service_name(topic);
        let sn = ServiceName::new(&name).map_err(|e| err_service(&name, e))?;
        let buffer = if topic == topic::ACTION || topic == topic::PEER_MESSAGE {
            ACTION_BUFFER
        } else {
            SUBSCRIBER_BUFFER
        };
        let f = self
            .node
            .service_builder(&sn)
            .publish_subscribe::<T>()
            .max_publishers(MAX_PORTS)
            .max_subscribers(MAX_PORTS)
            .max_nodes(MAX_NODES)
            .subscriber_max_buffer_size(buffer)
            .history_size(history)
            .open_or_create()
            .map_err(|e| err_service(&name, e))?;
        Ok((name, f))
    }

    fn frames(&self) -> Result<(String, FrameFactory), IpcError> {
        let name = self.instance.service_name(topic::BROADCAST);
        let sn = ServiceName::new(&name).map_err(|e| err_service(&name, e))?;
        let f = self
            .node
            .service_builder(&sn)
            .publish_subscribe::<[u8]>()
            .user_header::<BroadcastHeader>()
            .max_publishers(MAX_PORTS)
            .max_subscribers(MAX_PORTS)
            .max_nodes(MAX_NODES)
            .subscriber_max_buffer_size(SUBSCRIBER_BUFFER)
            .history_size(1)
            .open_or_create()
            .map_err(|e| err_service(&name, e))?;
        Ok((name, f))
    }

    fn event(&self, topic: &str) -> Result<(String, event::PortFactory<Svc>), IpcError> {
        let name = self.instance.service_name(topic);
        let sn = ServiceName::new(&name).map_err(|e| err_service(&name, e))?;
        let f = self
            .node
            .service_builder(&sn)
            .event()
            .max_listeners(MAX_PORTS)
            .max_notifiers(MAX_PORTS)
            .max_nodes(MAX_NODES)
            .open_or_create()
            .map_err(|e| err_service(&name, e))?;
        Ok((name, f))
    }

    fn outbox<T: Debug + Copy + ZeroCopySend + 'static>(
        &self,
        topic: &str,
        event_topic: &str,
        history: usize,
    ) -> Result<Outbox<T>, IpcError> {
        let (service, f) = self.pubsub::<T>(topic, history)?;
        let publisher = f
            .publisher_builder()
            .create()
            .map_err(|e| err_port("publisher", &service, e))?;
        let (ev, e) = self.event(event_topic)?;
        let notifier = e
            .notifier_builder()
            .create()
            .map_err(|e| err_port("notifier", &ev, e))?;
        Ok(Outbox {
            service,
            publisher,
            notifier,
        })
    }

    fn inbox<T: Debug + Copy + ZeroCopySend + 'static>(
        &self,
        topic: &str,
        event_topic: &str,
        history: usize,
    ) -> Result<Inbox<T>, IpcError> {
        let (service, f) = self.pubsub::<T>(topic, history)?;
        let subscriber = f
            .subscriber_builder()
            .create()
            .map_err(|e| err_port("subscriber", &service, e))?;
        let (ev, e) = self.event(event_topic)?;
        let listener = e
            .listener_builder()
            .create()
            .map_err(|e| err_port("listener", &ev, e))?;
        Ok(Inbox {
            service,
            factory: f,
            subscriber,
            listener,
            failed_waits: core::cell::Cell::new(0),
            recheck: core::cell::Cell::new(None),
            unwoken: core::cell::Cell::new(false),
            found_unwoken: core::cell::Cell::new(0),
        })
    }

    /// The world's state sender. History 1: a late subscriber gets the latest state at once.
    pub fn world_state_outbox(&self) -> Result<Outbox<WorldState>, IpcError> {
        self.outbox(topic::WORLD_STATE, topic::WORLD_STATE_EVENT, 1)
    }

    /// A state receiver (leader, followers, launcher monitor).
    pub fn world_state_inbox(&self) -> Result<Inbox<WorldState>, IpcError> {
        self.inbox(topic::WORLD_STATE, topic::WORLD_STATE_EVENT, 1)
    }

    /// A follower's action sender.
    pub fn action_outbox(&self) -> Result<Outbox<FollowerAction>, IpcError> {
        self.outbox(topic::ACTION, topic::ACTION_EVENT, 0)
    }

    /// The world's action receiver.
    pub fn action_inbox(&self) -> Result<Inbox<FollowerAction>, IpcError> {
        self.inbox(topic::ACTION, topic::ACTION_EVENT, 0)
    }

    /// A MASIA follower's peer-message sender.
    pub fn peer_message_outbox(&self) -> Result<Outbox<PeerMessage>, IpcError> {
        self.outbox(topic::PEER_MESSAGE, topic::PEER_MESSAGE_EVENT, 0)
    }

    /// A MASIA follower's receiver of every follower's messages (its own among them, which
    /// it drops: it keeps its own message itself).
    pub fn peer_message_inbox(&self) -> Result<Inbox<PeerMessage>, IpcError> {
        self.inbox(topic::PEER_MESSAGE, topic::PEER_MESSAGE_EVENT, 0)
    }

    /// The leader's semantic-image sender (`leader/image`).
    pub fn leader_image_outbox(&self) -> Result<Outbox<ImageFrame>, IpcError> {
        self.outbox(topic::LEADER_IMAGE, topic::LEADER_IMAGE_EVENT, 0)
    }

    /// The recorder's receiver of the leader's images.
    pub fn leader_image_inbox(&self) -> Result<Inbox<ImageFrame>, IpcError> {
        self.inbox(topic::LEADER_IMAGE, topic::LEADER_IMAGE_EVENT, 0)
    }

    /// A follower's reconstruction sender (`followers/image`).
    pub fn follower_image_outbox(&self) -> Result<Outbox<ImageFrame>, IpcError> {
        self.outbox(topic::FOLLOWER_IMAGE, topic::FOLLOWER_IMAGE_EVENT, 0)
    }

    /// The recorder's receiver of the followers' reconstructions.
    pub fn follower_image_inbox(&self) -> Result<Inbox<ImageFrame>, IpcError> {
        self.inbox(topic::FOLLOWER_IMAGE, topic::FOLLOWER_IMAGE_EVENT, 0)
    }

    /// The leader's frame sender.
    pub fn frame_outbox(&self) -> Result<FrameOutbox, IpcError> {
        let (service, f) = self.frames()?;
        let publisher = f
            .publisher_builder()
            .initial_max_slice_len(INITIAL_FRAME_BYTES)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(|e| err_port("publisher", &service, e))?;
        let (ev, e) = self.event(topic::BROADCAST_EVENT)?;
        let notifier = e
            .notifier_builder()
            .create()
            .map_err(|e| err_port("notifier", &ev, e))?;
        Ok(FrameOutbox {
            service,
            publisher,
            notifier,
        })
    }

    /// A follower's frame receiver.
    pub fn frame_inbox(&self) -> Result<FrameInbox, IpcError> {
        let (service, f) = self.frames()?;
        let subscriber = f
            .subscriber_builder()
            .create()
            .map_err(|e| err_port("subscriber", &service, e))?;
        let (ev, e) = self.event(topic::BROADCAST_EVENT)?;
        let listener = e
            .listener_builder()
            .create()
            .map_err(|e| err_port("listener", &ev, e))?;
        Ok(FrameInbox {
            service,
            subscriber,
            listener,
        })
    }

    /// Names of the nodes of this instance that died without cleaning up. Only meaningful on
    /// one host: behind a tunnel a remote death shows up as missed deadlines instead.
    pub fn dead_node_names(&self) -> Result<Vec<String>, IpcError> {
        Ok(list_nodes(&self.instance)?.dead)
    }

    /// Names of the live nodes of this instance.
    pub fn alive_node_names(&self) -> Result<Vec<String>, IpcError> {
        Ok(list_nodes(&self.instance)?.alive)
    }

    /// Removes the resources of dead nodes of this instance; returns how many were cleaned.
    /// Several survivors may race for the same node: losing that race is harmless.
    pub fn cleanup_dead_nodes(&self) -> u64 {
        Node::<Svc>::try_cleanup_dead_nodes(&self.config).cleanups
    }
}

/// The nodes of an instance by state.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct NodeList {
    /// Names of live nodes.
    pub alive: Vec<String>,
    /// Names of nodes whose process died without cleaning up.
    pub dead: Vec<String>,
}

/// Lists the nodes of `instance` without creating one (creating a node would clean up the
/// dead ones first).
pub fn list_nodes(instance: &Instance) -> Result<NodeList, IpcError> {
    let mut list = NodeList::default();
    Node::<Svc>::list(&instance.iceoryx_config(), |state| {
        match &state {
            NodeState::Alive(view) => {
                if let Some(d) = view.details() {
                    list.alive.push(d.name().as_str().to_string());
                }
            }
            NodeState::Dead(view) => {
                if let Some(d) = view.details() {
                    list.dead.push(d.name().as_str().to_string());
                }
            }
            NodeState::Inaccessible(_) | NodeState::Undefined(_) => {}
        }
        CallbackProgression::Continue
    })
    .map_err(|e| err_io("node list", instance.as_str(), e))?;
    Ok(list)
}

impl<T: Debug + Copy + ZeroCopySend + 'static> Outbox<T> {
    /// Sends one message and wakes the receivers.
    pub fn send(&self, value: T) -> Result<(), IpcError> {
        self.publisher
            .send_copy(value)
            .map_err(|e| err_io("send", &self.service, e))?;
        self.notifier
            .notify()
            .map_err(|e| err_io("notify", &self.service, e))?;
        Ok(())
    }
}

impl<T: Debug + Copy + ZeroCopySend + 'static> Inbox<T> {
    /// Waits up to `timeout` for a wake-up; returns whether one came. Samples may also be
    /// there without a wake-up (history, or a sample behind its wake-up across a tunnel:
    /// [`RECHECK_FIRST`]), so callers always drain after waiting; after a wake-up the waits
    /// end early a few times so that they do.
    pub fn wait(&self, timeout: Duration) -> Result<bool, IpcError> {
        let now = std::time::Instant::now();
        let (timeout, recheck) = match self.recheck.get() {
            Some((at, gap)) if at + gap <= now => {
                // Overdue (the caller was busy): one wait that returns at once stands for
                // every re-check passed, and the schedule moves to the next one ahead.
                let mut next = next_recheck(at, gap);
                while let Some((at, gap)) = next.filter(|&(at, gap)| at + gap <= now) {
                    next = next_recheck(at, gap);
                }
                self.recheck.set(next);
                (Duration::ZERO, false)
            }
            Some((at, gap)) => {
                let due = at + gap - now;
                (timeout.min(due), due <= timeout)
            }
            None => (timeout, false),
        };
        // A zero timeout would block for ever (the listener's socket takes it as "no
        // timeout"), as an overdue re-check once did.
        let timeout = timeout.max(MIN_WAIT);
        let mut woke = false;
        let result = self.listener.timed_wait_all(|_| woke = true, timeout);
        self.unwoken.set(!woke);
        if woke {
            self.recheck
                .set(Some((std::time::Instant::now(), RECHECK_FIRST)));
        } else if recheck {
            // This wait was a re-check: the next one waits twice as long, then whole.
            self.recheck.set(
                self.recheck
                    .get()
                    .and_then(|(at, gap)| next_recheck(at, gap)),
            );
        }
        match result {
            Ok(()) => {
                self.failed_waits.set(0);
                Ok(woke)
            }
            Err(e) => {
                let n = self.failed_waits.get() + 1;
                self.failed_waits.set(n);
                if n >= MAX_FAILED_WAITS {
                    Err(err_io("wait", &self.service, e))
                } else {
                    Ok(false)
                }
            }
        }
    }

    /// Takes every message received so far, oldest first.
    pub fn drain(&self) -> Result<Vec<T>, IpcError> {
        self.drain_each(|_, v| v)
    }

    /// [`Self::drain`] with the publisher each message came from (iceoryx2's port id in
    /// the sample header, which a sender cannot choose): what binds a follower id to the
    /// process that answers for it.
    pub fn drain_with_origin(&self) -> Result<Vec<(PublisherId, T)>, IpcError> {
        self.drain_each(|origin, v| (origin, v))
    }

    /// The publishers the service lists now (a SIGKILLed one until its dead node is
    /// cleaned up): whether the publisher a follower is bound to still exists.
    pub fn publishers(&self) -> Vec<PublisherId> {
        let mut out = Vec::new();
        self.factory.dynamic_config().list_publishers(|p| {
            out.push(p.publisher_id);
            CallbackProgression::Continue
        });
        out
    }

    /// Every message received so far through `f(origin, message)`, oldest first.
    fn drain_each<R>(&self, f: impl Fn(PublisherId, T) -> R) -> Result<Vec<R>, IpcError> {
        let mut out = Vec::new();
        while let Some(sample) = self
            .subscriber
            .receive()
            .map_err(|e| err_io("receive", &self.service, e))?
        {
            out.push(f(sample.origin(), *sample.payload()));
        }
        if !out.is_empty() && self.unwoken.replace(false) {
            self.found_unwoken.set(self.found_unwoken.get() + 1);
        }
        Ok(out)
    }

    /// Drains that found samples after a wait that no wake-up ended (history at start-up,
    /// or samples that came after their wake-up, across a tunnel).
    pub fn found_without_wakeup(&self) -> u64 {
        self.found_unwoken.get()
    }
}

impl FrameOutbox {
    /// Sends one frame: `header.len` is set from `payload`.
    pub fn send(&self, mut header: BroadcastHeader, payload: &[u8]) -> Result<(), IpcError> {
        header.len = payload.len() as u32;
        self.send_as_is(header, payload)
    }

    /// Sends `header` exactly as given, even when its `len` disagrees with `payload`: for
    /// tests that publish malformed frames (the receivers must refuse them). The payload
    /// itself is still held to the broadcast limit.
    pub fn send_as_is(&self, header: BroadcastHeader, payload: &[u8]) -> Result<(), IpcError> {
        if payload.len() > MAX_BROADCAST_BYTES {
            return Err(IpcError::FrameTooLong { len: payload.len() });
        }
        let mut sample = self
            .publisher
            .loan_slice_uninit(payload.len())
            .map_err(|e| err_io("loan", &self.service, e))?;
        *sample.user_header_mut() = header;
        let sample = sample.write_from_slice(payload);
        sample
            .send()
            .map_err(|e| err_io("send", &self.service, e))?;
        self.notifier
            .notify()
            .map_err(|e| err_io("notify", &self.service, e))?;
        Ok(())
    }
}

impl FrameInbox {
    /// Takes every frame received so far (header and bytes). iceoryx2 hands them out
    /// publisher by publisher, each publisher's oldest first: with more than one publisher
    /// (a second leader, a rogue one) the order across publishers is not the order they were
    /// sent in, so the receiver picks by what the headers say (`follower::scheme`).
    pub fn drain(&self) -> Result<Vec<(BroadcastHeader, Vec<u8>)>, IpcError> {
        let mut out = Vec::new();
        while let Some(sample) = self
            .subscriber
            .receive()
            .map_err(|e| err_io("receive", &self.service, e))?
        {
            out.push((*sample.user_header(), sample.payload().to_vec()));
        }
        Ok(out)
    }

    /// Takes every frame received so far and returns the last one handed out: the newest
    /// when there is one publisher (see [`Self::drain`] for several).
    pub fn latest(&self) -> Result<Option<(BroadcastHeader, Vec<u8>)>, IpcError> {
        Ok(self.drain()?.pop())
    }

    /// Consumes pending wake-ups without blocking (frames are polled each tick).
    pub fn clear_wakeups(&self) -> Result<(), IpcError> {
        self.listener
            .try_wait_all(|_| {})
            .map_err(|e| err_io("wait", &self.service, e))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn instance_names_are_validated() {
        assert!(Instance::new("swarm-1_a").is_ok());
        assert!(matches!(
            Instance::new("has space"),
            Err(IpcError::InstanceName { .. })
        ));
        assert!(Instance::new("").is_err());
        assert!(Instance::new(&"x".repeat(25)).is_err());
        let i = Instance::new("t1").unwrap();
        assert_eq!(i.service_name(topic::WORLD_STATE), "sbc/t1/world/state");
    }

    #[test]
    fn a_sample_behind_its_wake_up_is_found_by_the_re_check() {
        // What a tunnel can do: the wake-up arrives, its sample a moment later with none.
        let i = Instance::new(&format!("ut-rc-{}", std::process::id())).unwrap();
        let n = SwarmNode::create(&i, "world").unwrap();
        let out = n.action_outbox().unwrap();
        let inbox = n.action_inbox().unwrap();
        let action = |tick| FollowerAction::new(0, tick, [0.0, 0.0], 0);
        out.send(action(1)).unwrap();
        assert!(inbox.wait(Duration::from_secs(1)).unwrap());
        assert_eq!(inbox.drain().unwrap().len(), 1);
        // Published without a notification.
        out.publisher.send_copy(action(2)).unwrap();
        let t0 = std::time::Instant::now();
        let mut found = Vec::new();
        while found.is_empty() && t0.elapsed() < Duration::from_secs(1) {
            assert!(!inbox.wait(Duration::from_secs(1)).unwrap());
            found = inbox.drain().unwrap();
        }
        // Within the re-checks (0.2, 0.6, 1.4 ... ms after the wake-up), not the 1 s timeout.
        assert!(
            t0.elapsed() < Duration::from_millis(200),
            "{:?}",
            t0.elapsed()
        );
        assert_eq!(found.iter().map(|a| a.tick).collect::<Vec<_>>(), [2]);
        assert_eq!(inbox.found_without_wakeup(), 1);
        // The re-checks that passed while the caller was busy stand as one wait that
        // returns at once; after the last, the waits are whole again.
        std::thread::sleep(Duration::from_millis(40));
        let t1 = std::time::Instant::now();
        assert!(!inbox.wait(Duration::from_millis(150)).unwrap());
        assert!(
            t1.elapsed() < Duration::from_millis(20),
            "{:?}",
            t1.elapsed()
        );
        let t2 = std::time::Instant::now();
        assert!(!inbox.wait(Duration::from_millis(150)).unwrap());
        assert!(
            t2.elapsed() >= Duration::from_millis(140),
            "{:?}",
            t2.elapsed()
        );
    }

    #[test]
    fn a_zero_timeout_returns_at_once() {
        let i = Instance::new(&format!("ut-zt-{}", std::process::id())).unwrap();
        let n = SwarmNode::create(&i, "world").unwrap();
        let inbox = n.action_inbox().unwrap();
        let t0 = std::time::Instant::now();
        assert!(!inbox.wait(Duration::ZERO).unwrap());
        assert!(t0.elapsed() < Duration::from_millis(100));
    }

    #[test]
    fn two_instances_do_not_see_each_other() {
        let a = Instance::new(&format!("ut-a-{}", std::process::id())).unwrap();
        let b = Instance::new(&format!("ut-b-{}", std::process::id())).unwrap();
        let na = SwarmNode::create(&a, "world").unwrap();
        let nb = SwarmNode::create(&b, "world").unwrap();
        let out_a = na.world_state_outbox().unwrap();
        let in_a = na.world_state_inbox().unwrap();
        let in_b = nb.world_state_inbox().unwrap();
        let s = WorldState {
            tick: 42,
            ..Default::default()
        };
        out_a.send(s).unwrap();
        assert!(in_a.wait(Duration::from_millis(200)).unwrap());
        assert_eq!(in_a.drain().unwrap().last().map(|s| s.tick), Some(42));
        assert!(in_b.drain().unwrap().is_empty());
        assert!(na
            .alive_node_names()
            .unwrap()
            .contains(&"world".to_string()));
    }

    #[test]
    fn frames_round_trip_with_header() {
        let inst = Instance::new(&format!("ut-f-{}", std::process::id())).unwrap();
        let node = SwarmNode::create(&inst, "leader").unwrap();
        let out = node.frame_outbox().unwrap();
        let inbox = node.frame_inbox().unwrap();
        let payload: Vec<u8> = (0..3000u32).map(|i| (i % 251) as u8).collect();
        let header = BroadcastHeader {
            format_version: crate::FORMAT_VERSION,
            scheme_id: 1,
            tick: 5,
            frame_id: 9,
            ..Default::default()
        };
        out.send(header, &payload).unwrap();
        let (h, bytes) = inbox.latest().unwrap().expect("frame");
        assert_eq!(h.frame_id, 9);
        assert_eq!(h.len as usize, payload.len());
        assert_eq!(bytes, payload);
        assert!(matches!(
            out.send(header, &vec![0; MAX_BROADCAST_BYTES + 1]),
            Err(IpcError::FrameTooLong { .. })
        ));
        // A lying header goes out as it is, and the receiver's validation refuses it.
        let liar = BroadcastHeader {
            len: u32::MAX,
            frame_id: 10,
            ..header
        };
        out.send_as_is(liar, &payload[..16]).unwrap();
        let (h, bytes) = inbox.latest().unwrap().expect("frame");
        assert_eq!((h.frame_id, h.len, bytes.len()), (10, u32::MAX, 16));
        assert!(matches!(
            h.validate(bytes.len()),
            Err(crate::broadcast::FrameError::Length { .. })
        ));
    }
}
