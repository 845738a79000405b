//! A zenoh backend for iceoryx2's tunnel that says when there is something to move (issue 36).
//!
//! iceoryx2 0.9.3's own zenoh backend (`iceoryx2-integrations-zenoh-tunnel-backend`) receives
//! into zenoh FIFO channels that the tunnel drains by polling (`try_recv` in every
//! `Tunnel::propagate`), and it offers nothing to wait on: each hop waited for the tunnel's
//! next period, up to 1 ms, four hops a cross-host round trip. This backend moves the same
//! bytes under the same zenoh keys (its `keys` are reused as they are), with four
//! differences:
//! - a remote sample or event is delivered on zenoh's receive thread the moment it arrives:
//!   the callback publishes the sample (or notifies the event) with ports of the backend's
//!   own node (`Deliver`), so no other thread has to wake for it (handed to the tunnel's loop
//!   instead, a remote event waited 75-80 us at p50 and 1.8-2.1 ms at p99 on the follower
//!   hosts of a 20 ms-link run, and all through the loop's service syncs;
//!   docs/experiments/performance.md, "a sixth look");
//! - what cannot be delivered there (the backend's own port could not be made) is queued
//!   and wakes the tunnel's `mio` poll (`Wiring::waker`), so the loop propagates it at once;
//! - for every event service it tunnels it holds a listener of its own on this host, its
//!   socket registered in the same poll, so a local notification (every swarm publisher
//!   notifies after it publishes, `ipc_types::services`) wakes the tunnel too;
//! - its discovery hears the other hosts' announcements (`crate::discovery`).
//!
//! Loopback. The tunnel's own ports ignore what the tunnel's node publishes, not what this
//! backend's node does: a delivered sample reaches the tunnel's subscriber like a local one,
//! and `PubSubRelay::send` drops it by its node id. A delivered event carries no origin, so
//! an event relay that delivers reads this host's events from its own listener, on the same
//! node as its notifier (which skips that node's listeners), and ignores what the tunnel's
//! listener hands it.
//!
//! Order. iceoryx2 publishers here publish, then notify; a listener woken by the
//! notification expects the sample to be there.
//! - Remote, delivered: zenoh hands a link's messages over in the order they came, so a
//!   sample is published before the event sent after it is notified.
//! - Through the loop: the tunnel's `propagate` moves every publish-subscribe service first
//!   and every event service after, so a sample that arrives between those two steps would
//!   leave (or be ingested) after its event, and the far listener would wake to nothing (the
//!   race of docs/experiments/performance.md). This backend counts the tunnel's passes
//!   (`Wiring::passes`, advanced before each `propagate`) and lets an event through only in
//!   a pass that began after it arrived: a local event is sent one pass after it was read
//!   (that pass has sent the sample published before the notification), and a remote event
//!   queued for the loop waits for the pass after the one it came in (its sample, before it
//!   on the link, has been ingested by then). Once any relay's samples have to go through
//!   the loop, every remote event does too (`WakingZenoh::through_loop`), so that none is
//!   notified ahead of its sample. A held event wakes the loop: the next pass follows at once.
//!
//! What cannot be woken for (a listener that could not be opened, a publisher that never
//! notifies) is still moved by the tunnel's backstop period (`--propagate-ms`).

use crate::discovery::{Heard, HearingDiscovery};
use iceoryx2::identifiers::UniqueNodeId;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use iceoryx2::service::builder::CustomHeaderMarker;
use iceoryx2::service::static_config::message_type_details::TypeVariant;
use iceoryx2::service::static_config::StaticConfig;
use iceoryx2_integrations_zenoh_tunnel_backend::keys;
use iceoryx2_services_tunnel_backend::traits::{
    Backend, EventRelay, PublishSubscribeRelay, RelayBuilder, RelayFactory,
};
use iceoryx2_services_tunnel_backend::types::publish_subscribe::{
    Header, LoanFn, Payload, Sample, SampleMut, SampleMutUninit,
};
use mio::unix::SourceFd;
use mio::{Interest, Registry, Token, Waker};
use std::collections::VecDeque;
use std::fmt;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tracing::warn;
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::qos::Reliability;
use zenoh::sample::Locality;
use zenoh::{Session, Wait};

type Svc = ipc::Service;
/// The backend's own ports: thread-safe, as zenoh's receive threads deliver with them. The
/// same shared memory as `ipc` (the two differ only in how a port guards itself in-process).
type Direct = ipc_threadsafe::Service;

/// The poll token of the waker; local listeners get the tokens after it.
pub const WAKER: Token = Token(0);

/// Samples (or events) one relay holds for the tunnel before it drops the oldest. The
/// tunnel drains them the moment it is woken, so only a stalled tunnel fills this; zenoh's
/// receive thread is never blocked by one (upstream's FIFO of 10 blocks it, stalling every
/// service of the link).
const INBOX_CAPACITY: usize = 256;

/// What the backend needs from the tunnel's loop: the iceoryx2 configuration of the swarm
/// instance (for its own listeners), the poll it wakes and registers in, and counters.
#[derive(Debug, Clone)]
pub struct Wiring {
    pub iceoryx: iceoryx2::config::Config,
    pub registry: Arc<Registry>,
    pub waker: Arc<Waker>,
    pub stats: Arc<Stats>,
    /// The tunnel's propagation passes so far: the loop adds one before each `propagate`.
    pub passes: Arc<AtomicU64>,
    /// Services announced by the other hosts or found by a query, not yet discovered.
    pub heard: Arc<Heard>,
    /// How often the other hosts are queried for their services.
    pub discovery_period: Duration,
}

impl Wiring {
    fn pass(&self) -> u64 {
        self.passes.load(Ordering::Acquire)
    }
}

/// The backend's configuration (`Default` because iceoryx2's `Backend` trait asks for it; a
/// default one has no wiring and is refused by `create`).
#[derive(Debug, Default)]
pub struct WakingConfig {
    pub zenoh: zenoh::Config,
    pub wiring: Option<Wiring>,
}

/// Counters for the tunnel's summary line.
#[derive(Debug, Default)]
pub struct Stats {
    /// Samples and events dropped because more than `INBOX_CAPACITY` waited in a relay.
    pub dropped: AtomicU64,
    /// Remote payloads that could not be ingested (a sample shorter than its header, an
    /// event id of the wrong size).
    pub malformed: AtomicU64,
    /// Event services tunneled without a local listener (moved by the backstop only).
    pub unwoken_services: AtomicU64,
    /// Remote samples and events delivered on zenoh's receive thread.
    pub delivered: AtomicU64,
    /// Remote samples and events that could not be delivered (a loan, send or notification
    /// failed): lost, as on a lossy link.
    pub undelivered: AtomicU64,
    /// Samples and events put to zenoh.
    pub sent: AtomicU64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum CreationError {
    #[error("the waking backend was given no wiring (poll, waker)")]
    NoWiring,
    #[error("the zenoh session could not be opened")]
    Session,
    #[error("zenoh service discovery could not be set up")]
    Discovery,
    #[error("the backend's iceoryx2 node could not be created")]
    Node,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum RelayError {
    #[error("declaring a zenoh publisher failed")]
    PublisherDeclaration,
    #[error("declaring a zenoh subscriber failed")]
    SubscriberDeclaration,
    #[error("putting a sample to zenoh failed")]
    Put,
    #[error("loaning an iceoryx2 sample failed")]
    Loan,
}

pub struct WakingZenoh {
    session: Session,
    discovery: HearingDiscovery,
    /// The node of the backend's own ports (listeners, delivering publishers and notifiers).
    node: Node<Direct>,
    node_id: UniqueNodeId,
    wiring: Wiring,
    next_token: AtomicUsize,
    /// Raised when a publish-subscribe relay could not make its delivering publisher: its
    /// samples then go through the loop, and so do all remote events from then on.
    through_loop: Arc<AtomicBool>,
}

impl fmt::Debug for WakingZenoh {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("WakingZenoh")
            .field("zid", &self.session.zid())
            .finish_non_exhaustive()
    }
}

impl Backend<Svc> for WakingZenoh {
    type Config = WakingConfig;
    type CreationError = CreationError;
    type Discovery = HearingDiscovery;
    type PublishSubscribeRelay = PubSubRelay;
    type EventRelay = WakingEventRelay;
    type RelayFactory<'b> = Factory<'b>;

    fn create(config: &WakingConfig) -> Result<Self, CreationError> {
        let wiring = config.wiring.clone().ok_or(CreationError::NoWiring)?;
        let session = zenoh::open(config.zenoh.clone()).wait().map_err(|e| {
            warn!(error = %e, "zenoh session");
            CreationError::Session
        })?;
        let discovery = HearingDiscovery::create(&session, &wiring).map_err(|e| {
            warn!(error = %e, "zenoh discovery");
            CreationError::Discovery
        })?;
        let node = NodeBuilder::new()
            .config(&wiring.iceoryx)
            .create::<Direct>()
            .map_err(|_| CreationError::Node)?;
        Ok(Self {
            session,
            discovery,
            node_id: *node.id(),
            node,
            wiring,
            next_token: AtomicUsize::new(WAKER.0 + 1),
            through_loop: Arc::new(AtomicBool::new(false)),
        })
    }

    fn discovery(&self) -> &impl iceoryx2_services_tunnel_backend::traits::Discovery {
        &self.discovery
    }

    fn relay_builder(&self) -> Factory<'_> {
        Factory { backend: self }
    }
}

#[derive(Debug)]
pub struct Factory<'b> {
    backend: &'b WakingZenoh,
}

impl RelayFactory<Svc> for Factory<'_> {
    type PublishSubscribeRelay = PubSubRelay;
    type EventRelay = WakingEventRelay;
    type PublishSubscribeBuilder<'c>
        = PubSubBuilder<'c>
    where
        Self: 'c;
    type EventBuilder<'c>
        = EventBuilder<'c>
    where
        Self: 'c;

    fn publish_subscribe<'c>(&self, static_config: &'c StaticConfig) -> PubSubBuilder<'c>
    where
        Self: 'c,
    {
        PubSubBuilder(Target {
            backend: self.backend,
            static_config,
        })
    }

    fn event<'c>(&self, static_config: &'c StaticConfig) -> EventBuilder<'c>
    where
        Self: 'c,
    {
        EventBuilder(Target {
            backend: self.backend,
            static_config,
        })
    }
}

/// The service a relay is built for, and the backend it is built in.
pub struct Target<'c> {
    backend: &'c WakingZenoh,
    static_config: &'c StaticConfig,
}

impl fmt::Debug for Target<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Target")
            .field("service", &self.static_config.name().as_str())
            .finish()
    }
}

#[derive(Debug)]
pub struct PubSubBuilder<'c>(Target<'c>);

#[derive(Debug)]
pub struct EventBuilder<'c>(Target<'c>);

/// Items waiting for the tunnel, oldest first, each with the pass it came in: remote
/// samples and events (from zenoh's receive thread), local events to be sent.
struct Held<T> {
    queue: Mutex<VecDeque<(u64, T)>>,
}

impl<T> Default for Held<T> {
    fn default() -> Self {
        Self {
            queue: Mutex::new(VecDeque::new()),
        }
    }
}

impl<T> Held<T> {
    /// Adds an item that came in pass `pass`; true when the oldest had to be dropped for it
    /// (more than `INBOX_CAPACITY` waiting).
    fn push(&self, pass: u64, item: T) -> bool {
        let mut queue = self.queue.lock().unwrap_or_else(|p| p.into_inner());
        let full = queue.len() >= INBOX_CAPACITY;
        if full {
            queue.pop_front();
        }
        queue.push_back((pass, item));
        full
    }

    /// The oldest item, if it came before pass `before` began.
    fn pop_before(&self, before: u64) -> Option<T> {
        let mut queue = self.queue.lock().unwrap_or_else(|p| p.into_inner());
        match queue.front() {
            Some((pass, _)) if *pass < before => queue.pop_front().map(|(_, item)| item),
            _ => None,
        }
    }
}

/// Where a remote payload goes on zenoh's receive thread, the moment it arrives.
trait Deliver: Send + Sync {
    /// Whether the payload was dealt with here (delivered, or counted as malformed or
    /// undelivered); false: it is queued for the tunnel's loop.
    fn deliver(&self, payload: &[u8]) -> bool;
}

/// The zenoh publisher and callback subscriber of one key: what both relays share.
struct Link {
    service: String,
    publisher: Publisher<'static>,
    inbox: Arc<Held<zenoh::sample::Sample>>,
    _subscriber: Subscriber<()>,
    wiring: Wiring,
}

impl Link {
    fn declare(
        backend: &WakingZenoh,
        key: String,
        service: String,
        deliver: Option<Arc<dyn Deliver>>,
    ) -> Result<Self, RelayError> {
        let publisher = backend
            .session
            .declare_publisher(key.clone())
            .allowed_destination(Locality::Remote)
            .reliability(Reliability::Reliable)
            .wait()
            .map_err(|_| RelayError::PublisherDeclaration)?;
        let inbox = Arc::new(Held::default());
        let (into, wiring) = (Arc::clone(&inbox), backend.wiring.clone());
        let subscriber = backend
            .session
            .declare_subscriber(key)
            .callback(move |sample| {
                if let Some(deliver) = &deliver {
                    if deliver.deliver(&sample.payload().to_bytes()) {
                        return;
                    }
                }
                if into.push(wiring.pass(), sample) {
                    wiring.stats.dropped.fetch_add(1, Ordering::Relaxed);
                }
                // A failed wake (the poll is gone: the tunnel is stopping) loses nothing
                // the backstop would not move.
                let _ = wiring.waker.wake();
            })
            .allowed_origin(Locality::Remote)
            .wait()
            .map_err(|_| RelayError::SubscriberDeclaration)?;
        Ok(Self {
            service,
            publisher,
            inbox,
            _subscriber: subscriber,
            wiring: backend.wiring.clone(),
        })
    }
}

impl Link {
    fn put(&self, bytes: impl Into<zenoh::bytes::ZBytes>) -> Result<(), RelayError> {
        self.publisher
            .put(bytes)
            .wait()
            .map_err(|_| RelayError::Put)?;
        self.wiring.stats.sent.fetch_add(1, Ordering::Relaxed);
        Ok(())
    }
}

/// The slice length a payload of `bytes` bytes is for a service's payload type: 1 for a
/// fixed-size type of exactly that size, the number of elements for a slice of whole ones;
/// none for anything else (a malformed sample).
fn slice_len(
    payload: &iceoryx2::service::static_config::message_type_details::TypeDetail,
    bytes: usize,
) -> Option<usize> {
    match payload.variant() {
        TypeVariant::FixedSize => (bytes == payload.size()).then_some(1),
        TypeVariant::Dynamic => {
            let size = payload.size().max(1);
            bytes.is_multiple_of(size).then_some(bytes / size)
        }
    }
}

/// A remote sample's header (the service's user header, whole) and payload written into a
/// loaned sample; none when the loan has no room for the payload.
fn fill<S: iceoryx2::service::Service>(
    mut sample: SampleMutUninit<S>,
    header: &[u8],
    payload: &[u8],
) -> Option<SampleMut<S>> {
    if sample.payload_mut().len() < payload.len() {
        return None;
    }
    // SAFETY: the loaned sample has room for the service's header (`header` is exactly its
    // size: both callers split at it) and at least `payload.len()` payload bytes (checked
    // above); both are written whole before `assume_init`.
    unsafe {
        std::ptr::copy_nonoverlapping(
            header.as_ptr(),
            sample.user_header_mut() as *mut CustomHeaderMarker as *mut u8,
            header.len(),
        );
        std::ptr::copy_nonoverlapping(
            payload.as_ptr(),
            sample.payload_mut().as_mut_ptr().cast::<u8>(),
            payload.len(),
        );
        Some(sample.assume_init())
    }
}

/// Warns of the first delivery that failed; the rest are counted (`Stats::undelivered`).
fn undelivered(stats: &Stats, service: &str, error: &dyn fmt::Debug) {
    if stats.undelivered.fetch_add(1, Ordering::Relaxed) == 0 {
        warn!(
            service,
            ?error,
            "a remote sample or event could not be delivered (the first; the rest are counted)"
        );
    }
}

impl fmt::Debug for Link {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Link")
            .field("service", &self.service)
            .finish_non_exhaustive()
    }
}

#[derive(Debug)]
pub struct PubSubRelay {
    link: Link,
    header_size: usize,
    /// The backend's node: what it delivered comes back from the tunnel's subscriber.
    own_node: UniqueNodeId,
}

/// Publishes remote samples into this host's copy of a service, on zenoh's thread.
struct SampleDelivery {
    service: String,
    publisher: iceoryx2::port::publisher::Publisher<Direct, Payload, Header>,
    header_size: usize,
    payload: iceoryx2::service::static_config::message_type_details::TypeDetail,
    stats: Arc<Stats>,
}

impl SampleDelivery {
    fn open(backend: &WakingZenoh, static_config: &StaticConfig) -> Option<Self> {
        let details = static_config.publish_subscribe().message_type_details();
        let name = static_config.name();
        // SAFETY: the type details are the service's own (its static configuration), so the
        // custom header and payload markers stand for the types the service was made with.
        let service = unsafe {
            backend
                .node
                .service_builder(name)
                .publish_subscribe::<Payload>()
                .user_header::<Header>()
                .__internal_set_user_header_type_details(&details.user_header)
                .__internal_set_payload_type_details(&details.payload)
                .open()
        }
        .inspect_err(|e| warn!(service = %name, error = ?e, "samples through the loop: opening the service failed"))
        .ok()?;
        // A subscriber with a full buffer (a service without safe overflow) loses the sample
        // rather than block zenoh's receive thread, and with it every service of the link.
        let publisher = service
            .publisher_builder()
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .backpressure_strategy(BackpressureStrategy::DiscardData)
            .create()
            .inspect_err(|e| warn!(service = %name, error = ?e, "samples through the loop: creating a publisher failed"))
            .ok()?;
        Some(Self {
            service: name.to_string(),
            publisher,
            header_size: details.user_header.size(),
            payload: details.payload,
            stats: Arc::clone(&backend.wiring.stats),
        })
    }

    fn publish(&self, header: &[u8], payload: &[u8], elements: usize) -> Result<(), String> {
        // SAFETY: `elements` is 1 for a fixed-size payload and the slice length for a
        // dynamic one (`elements`), as the loan requires.
        let sample = unsafe { self.publisher.loan_custom_payload(elements) }
            .map_err(|e| format!("loan: {e:?}"))?;
        let sample = fill(sample, header, payload)
            .ok_or_else(|| format!("loan: too small for a {}-byte payload", payload.len()))?;
        sample
            .send()
            .map(|_| ())
            .map_err(|e| format!("send: {e:?}"))
    }
}

impl Deliver for SampleDelivery {
    fn deliver(&self, bytes: &[u8]) -> bool {
        let elements = bytes
            .len()
            .checked_sub(self.header_size)
            .and_then(|len| slice_len(&self.payload, len));
        let Some(elements) = elements else {
            self.stats.malformed.fetch_add(1, Ordering::Relaxed);
            return true;
        };
        let (header, payload) = bytes.split_at(self.header_size);
        match self.publish(header, payload, elements) {
            Ok(()) => {
                self.stats.delivered.fetch_add(1, Ordering::Relaxed);
            }
            Err(e) => undelivered(&self.stats, &self.service, &e),
        }
        true
    }
}

impl RelayBuilder for PubSubBuilder<'_> {
    type CreationError = RelayError;
    type Relay = PubSubRelay;

    fn create(self) -> Result<PubSubRelay, RelayError> {
        let Target {
            backend,
            static_config,
        } = self.0;
        let header_size = static_config
            .publish_subscribe()
            .message_type_details()
            .user_header
            .size();
        let delivery = SampleDelivery::open(backend, static_config);
        if delivery.is_none() {
            // Its samples wait for the loop: so must every remote event (see "Order").
            backend.through_loop.store(true, Ordering::Release);
        }
        Ok(PubSubRelay {
            link: Link::declare(
                backend,
                keys::publish_subscribe(static_config.service_hash()),
                static_config.name().to_string(),
                delivery.map(|d| Arc::new(d) as Arc<dyn Deliver>),
            )?,
            header_size,
            own_node: backend.node_id,
        })
    }
}

impl PublishSubscribeRelay<Svc> for PubSubRelay {
    type SendError = RelayError;
    type ReceiveError = RelayError;

    /// The user header's bytes, then the payload's: the layout of upstream's backend.
    fn send(&self, sample: Sample<Svc>) -> Result<(), RelayError> {
        if sample.header().node_id() == self.own_node {
            // Delivered here from another host (see "Loopback").
            return Ok(());
        }
        let header = sample.user_header() as *const CustomHeaderMarker as *const u8;
        // SAFETY: the header is `header_size` bytes of the service's user header type and
        // the payload `len()` bytes, both borrowed from the sample for this call.
        let (header, payload) = unsafe {
            (
                std::slice::from_raw_parts(header, self.header_size),
                std::slice::from_raw_parts(
                    sample.payload().as_ptr() as *const u8,
                    sample.payload().len(),
                ),
            )
        };
        let mut bytes = Vec::with_capacity(header.len() + payload.len());
        bytes.extend_from_slice(header);
        bytes.extend_from_slice(payload);
        self.link.put(bytes)
    }

    fn receive<LoanError>(
        &self,
        loan: &mut LoanFn<'_, Svc, LoanError>,
    ) -> Result<Option<SampleMut<Svc>>, RelayError> {
        loop {
            // Every sample there, whenever it came: only events wait for a pass.
            let Some(remote) = self.link.inbox.pop_before(u64::MAX) else {
                return Ok(None);
            };
            let bytes = remote.payload().to_bytes();
            if bytes.len() < self.header_size {
                // Not ours to ingest: count it and look at the next one.
                self.link
                    .wiring
                    .stats
                    .malformed
                    .fetch_add(1, Ordering::Relaxed);
                continue;
            }
            let (header, payload) = bytes.split_at(self.header_size);
            let sample = loan(payload.len()).map_err(|_| RelayError::Loan)?;
            return fill(sample, header, payload)
                .map(Some)
                .ok_or(RelayError::Loan);
        }
    }
}

/// This host's own listener of a tunneled event service, registered in the tunnel's poll.
struct LocalWake {
    listener: Listener<Direct>,
    registry: Arc<Registry>,
}

impl LocalWake {
    fn open(
        backend: &WakingZenoh,
        service: &iceoryx2::service::port_factory::event::PortFactory<Direct>,
    ) -> Option<Self> {
        let name = service.name();
        let listener = service
            .listener_builder()
            .create()
            .inspect_err(|e| warn!(service = %name, error = ?e, "no local wake-up: creating a listener failed"))
            .ok()?;
        let token = Token(backend.next_token.fetch_add(1, Ordering::Relaxed));
        let fd = raw_fd(&listener);
        backend
            .wiring
            .registry
            .register(&mut SourceFd(&fd), token, Interest::READABLE)
            .inspect_err(|e| warn!(service = %name, error = %e, "no local wake-up: registering the listener failed"))
            .ok()?;
        Some(Self {
            listener,
            registry: Arc::clone(&backend.wiring.registry),
        })
    }

    /// Empties the listener's socket (the poll is edge-triggered, and a full socket would
    /// make the swarm's notifiers fail), handing each event id to `each`.
    fn drain(&self, each: impl FnMut(EventId)) {
        let _ = self.listener.try_wait_all(each);
    }
}

/// The listener's socket, for the poll to watch.
fn raw_fd(listener: &Listener<Direct>) -> i32 {
    // SAFETY: the number is only registered with (and removed from) the poll; the socket
    // is neither closed nor read here, and the registration is removed before the
    // listener is dropped (`LocalWake::drop`).
    unsafe { listener.file_descriptor().native_handle() }
}

impl Drop for LocalWake {
    fn drop(&mut self) {
        let fd = raw_fd(&self.listener);
        let _ = self.registry.deregister(&mut SourceFd(&fd));
    }
}

/// A remote event's id from its payload, the id's native-endian bytes (upstream's layout);
/// anything else is counted as malformed.
fn event_id(bytes: &[u8], stats: &Stats) -> Option<EventId> {
    let id = <[u8; std::mem::size_of::<usize>()]>::try_from(bytes);
    if id.is_err() {
        stats.malformed.fetch_add(1, Ordering::Relaxed);
    }
    id.ok().map(|id| EventId::new(usize::from_ne_bytes(id)))
}

/// Notifies remote events to this host's listeners, on zenoh's thread (or the loop's, for
/// those queued while samples go through the loop).
struct EventDelivery {
    service: String,
    notifier: Notifier<Direct>,
    through_loop: Arc<AtomicBool>,
    stats: Arc<Stats>,
}

impl EventDelivery {
    fn notify(&self, id: EventId) {
        // Skipping this node's own listener (`LocalWake`): what it hears is sent to the
        // other hosts, and this event came from them. (`__internal_notify` is what the
        // tunnel's own ports use for the same reason; iceoryx2 is pinned at 0.9.3.)
        match self.notifier.__internal_notify(id, true) {
            Ok(_) => {
                self.stats.delivered.fetch_add(1, Ordering::Relaxed);
            }
            Err(e) => undelivered(&self.stats, &self.service, &e),
        }
    }
}

impl Deliver for EventDelivery {
    fn deliver(&self, bytes: &[u8]) -> bool {
        if self.through_loop.load(Ordering::Acquire) {
            return false;
        }
        if let Some(id) = event_id(bytes, &self.stats) {
            self.notify(id);
        }
        true
    }
}

pub struct WakingEventRelay {
    link: Link,
    local: Option<LocalWake>,
    /// With a local listener and a notifier of the backend's node: remote events are
    /// notified by it and this host's events read from `local` (see "Loopback"), none pass
    /// the tunnel's own ports.
    delivery: Option<Arc<EventDelivery>>,
    /// Local events read, each with the pass that read it, to be sent a pass later.
    outbox: Held<EventId>,
}

impl fmt::Debug for WakingEventRelay {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("WakingEventRelay")
            .field("link", &self.link)
            .field("local_wake", &self.local.is_some())
            .field("delivers", &self.delivery.is_some())
            .finish()
    }
}

impl RelayBuilder for EventBuilder<'_> {
    type CreationError = RelayError;
    type Relay = WakingEventRelay;

    fn create(self) -> Result<WakingEventRelay, RelayError> {
        let Target {
            backend,
            static_config,
        } = self.0;
        let name = static_config.name();
        let service = backend
            .node
            .service_builder(name)
            .event()
            .open()
            .inspect_err(|e| warn!(service = %name, error = ?e, "no local wake-up: opening the event service failed"))
            .ok();
        let local = service.as_ref().and_then(|s| LocalWake::open(backend, s));
        let delivery = match (&service, &local) {
            (Some(service), Some(_)) => service
                .notifier_builder()
                .create()
                .inspect_err(|e| warn!(service = %name, error = ?e, "events through the loop: creating a notifier failed"))
                .ok()
                .map(|notifier| {
                    Arc::new(EventDelivery {
                        service: name.to_string(),
                        notifier,
                        through_loop: Arc::clone(&backend.through_loop),
                        stats: Arc::clone(&backend.wiring.stats),
                    })
                }),
            _ => None,
        };
        if local.is_none() {
            backend
                .wiring
                .stats
                .unwoken_services
                .fetch_add(1, Ordering::Relaxed);
        }
        let link = Link::declare(
            backend,
            keys::event(static_config.service_hash()),
            name.to_string(),
            delivery.clone().map(|d| d as Arc<dyn Deliver>),
        )?;
        Ok(WakingEventRelay {
            link,
            local,
            delivery,
            outbox: Held::default(),
        })
    }
}

impl WakingEventRelay {
    fn hold_for_next_pass(&self, pass: u64, event_id: EventId) {
        if self.outbox.push(pass, event_id) {
            self.link
                .wiring
                .stats
                .dropped
                .fetch_add(1, Ordering::Relaxed);
        }
    }
}

impl EventRelay<Svc> for WakingEventRelay {
    type SendError = RelayError;
    type ReceiveError = RelayError;

    /// Held for the next pass (see the module's "Order"), which is asked for at once. A
    /// relay that delivers reads this host's events itself (`receive`): what the tunnel's
    /// listener hands it may be its own deliveries.
    fn send(&self, event_id: EventId) -> Result<(), RelayError> {
        if self.delivery.is_some() {
            return Ok(());
        }
        self.hold_for_next_pass(self.link.wiring.pass(), event_id);
        let _ = self.link.wiring.waker.wake();
        Ok(())
    }

    /// Sends the local events read in earlier passes (the event id's native-endian bytes,
    /// upstream's layout), then hands over (or notifies) a remote event that arrived before
    /// this pass.
    fn receive(&self) -> Result<Option<EventId>, RelayError> {
        let pass = self.link.wiring.pass();
        if let Some(local) = &self.local {
            if self.delivery.is_some() {
                let mut read = false;
                local.drain(|id| {
                    self.hold_for_next_pass(pass, id);
                    read = true;
                });
                if read {
                    let _ = self.link.wiring.waker.wake();
                }
            } else {
                local.drain(|_| {});
            }
        }
        while let Some(id) = self.outbox.pop_before(pass) {
            self.link.put(id.as_value().to_ne_bytes())?;
        }
        while let Some(remote) = self.link.inbox.pop_before(pass) {
            let Some(id) = event_id(&remote.payload().to_bytes(), &self.link.wiring.stats) else {
                continue;
            };
            match &self.delivery {
                // Queued while samples went through the loop: notified here, in order.
                Some(delivery) => delivery.notify(id),
                None => return Ok(Some(id)),
            }
        }
        Ok(None)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_item_waits_for_the_pass_after_the_one_it_came_in() {
        let held = Held::default();
        assert!(!held.push(5, "state"));
        assert!(!held.push(5, "its event"));
        assert!(!held.push(6, "later"));
        // In pass 5 nothing that came in pass 5 goes; in pass 6, those do, in order.
        assert_eq!(held.pop_before(5), None);
        assert_eq!(held.pop_before(6), Some("state"));
        assert_eq!(held.pop_before(6), Some("its event"));
        assert_eq!(held.pop_before(6), None);
        assert_eq!(held.pop_before(7), Some("later"));
        assert_eq!(held.pop_before(u64::MAX), None);
    }

    #[test]
    fn a_remote_payload_is_a_whole_number_of_the_services_elements_or_malformed() {
        use iceoryx2::service::static_config::message_type_details::TypeDetail;
        let fixed = TypeDetail::new::<u64>(TypeVariant::FixedSize);
        assert_eq!(slice_len(&fixed, 8), Some(1));
        assert_eq!(slice_len(&fixed, 7), None);
        assert_eq!(slice_len(&fixed, 16), None);
        let slice = TypeDetail::new::<u32>(TypeVariant::Dynamic);
        assert_eq!(slice_len(&slice, 0), Some(0));
        assert_eq!(slice_len(&slice, 12), Some(3));
        assert_eq!(slice_len(&slice, 13), None);
    }

    #[test]
    fn a_full_queue_drops_its_oldest_and_says_so() {
        let held = Held::default();
        for i in 0..INBOX_CAPACITY {
            assert!(!held.push(0, i));
        }
        assert!(held.push(0, INBOX_CAPACITY));
        assert_eq!(held.pop_before(1), Some(1));
    }
}
