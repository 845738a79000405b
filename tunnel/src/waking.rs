//! A zenoh backend for iceoryx2's tunnel that says when there is something to move (issue 36).
//!
//! iceoryx2 0.9.3's own zenoh backend (`iceoryx2-integrations-zenoh-tunnel-backend`) receives
//! into zenoh FIFO channels that the tunnel drains by polling (`try_recv` in every
//! `Tunnel::propagate`), and it offers nothing to wait on: each hop waited for the tunnel's
//! next period, up to 1 ms, four hops a cross-host round trip. This backend moves the same
//! bytes under the same zenoh keys (its `keys` are reused as they are), with three
//! differences:
//! - its zenoh subscribers are callbacks that queue the sample and wake the tunnel's `mio`
//!   poll (`Wiring::waker`), so a remote sample is propagated the moment it arrives;
//! - for every event service it tunnels it holds a listener of its own on this host, its
//!   socket registered in the same poll, so a local notification (every swarm publisher
//!   notifies after it publishes, `ipc_types::services`) wakes the tunnel too;
//! - its discovery hears the other hosts' announcements (`crate::discovery`).
//!
//! Order. iceoryx2 publishers here publish, then notify; a listener woken by the
//! notification expects the sample to be there. The tunnel's `propagate` moves every
//! publish-subscribe service first and every event service after, so a sample that arrives
//! between those two steps would leave (or be ingested) after its event, and the far side's
//! listener would wake to nothing (the race of docs/experiments/performance.md). This
//! backend counts the tunnel's passes (`Wiring::passes`, advanced before each
//! `propagate`) and lets an event through only in a pass that began after the event
//! arrived: a remote event waits for the next pass when it arrived during this one (its
//! sample, before it on the same zenoh link, has then been ingested by that pass's
//! publish-subscribe step), and a local event is sent one pass after it was read (that pass
//! has sent the sample published before the notification). A held event wakes the loop, so
//! the next pass follows at once.
//!
//! What cannot be woken for (a listener that could not be opened, a publisher that never
//! notifies) is still moved by the tunnel's backstop period (`--propagate-ms`).

use crate::discovery::{Heard, HearingDiscovery};
use iceoryx2::port::listener::Listener;
use iceoryx2::prelude::*;
use iceoryx2::service::builder::CustomHeaderMarker;
use iceoryx2::service::static_config::StaticConfig;
use iceoryx2_integrations_zenoh_tunnel_backend::keys;
use iceoryx2_services_tunnel_backend::traits::{
    Backend, EventRelay, PublishSubscribeRelay, RelayBuilder, RelayFactory,
};
use iceoryx2_services_tunnel_backend::types::publish_subscribe::{LoanFn, Sample, SampleMut};
use mio::unix::SourceFd;
use mio::{Interest, Registry, Token, Waker};
use std::collections::VecDeque;
use std::fmt;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tracing::warn;
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::qos::Reliability;
use zenoh::sample::Locality;
use zenoh::{Session, Wait};

type Svc = ipc::Service;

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
    node: Node<Svc>,
    wiring: Wiring,
    next_token: AtomicUsize,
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
            .create::<Svc>()
            .map_err(|_| CreationError::Node)?;
        Ok(Self {
            session,
            discovery,
            node,
            wiring,
            next_token: AtomicUsize::new(WAKER.0 + 1),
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

/// The zenoh publisher and callback subscriber of one key: what both relays share.
struct Link {
    service: String,
    publisher: Publisher<'static>,
    inbox: Arc<Held<zenoh::sample::Sample>>,
    _subscriber: Subscriber<()>,
    wiring: Wiring,
}

impl Link {
    fn declare(backend: &WakingZenoh, key: String, service: String) -> Result<Self, RelayError> {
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
        Ok(PubSubRelay {
            link: Link::declare(
                backend,
                keys::publish_subscribe(static_config.service_hash()),
                static_config.name().to_string(),
            )?,
            header_size,
        })
    }
}

impl PublishSubscribeRelay<Svc> for PubSubRelay {
    type SendError = RelayError;
    type ReceiveError = RelayError;

    /// The user header's bytes, then the payload's: the layout of upstream's backend.
    fn send(&self, sample: Sample<Svc>) -> Result<(), RelayError> {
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
        self.link
            .publisher
            .put(bytes)
            .wait()
            .map_err(|_| RelayError::Put)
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
            let mut sample = loan(payload.len()).map_err(|_| RelayError::Loan)?;
            if sample.payload_mut().len() < payload.len() {
                return Err(RelayError::Loan);
            }
            // SAFETY: the loaned sample has room for the service's header and at least
            // `payload.len()` payload bytes (checked above); both are written whole before
            // `assume_init`.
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
                return Ok(Some(sample.assume_init()));
            }
        }
    }
}

/// This host's own listener of a tunneled event service, registered in the tunnel's poll.
struct LocalWake {
    listener: Listener<Svc>,
    registry: Arc<Registry>,
}

impl LocalWake {
    fn open(backend: &WakingZenoh, static_config: &StaticConfig) -> Option<Self> {
        let service = backend
            .node
            .service_builder(static_config.name())
            .event()
            .open()
            .inspect_err(|e| warn!(service = %static_config.name(), error = ?e, "no local wake-up: opening the event service failed"))
            .ok()?;
        let listener = service
            .listener_builder()
            .create()
            .inspect_err(|e| warn!(service = %static_config.name(), error = ?e, "no local wake-up: creating a listener failed"))
            .ok()?;
        let token = Token(backend.next_token.fetch_add(1, Ordering::Relaxed));
        let fd = raw_fd(&listener);
        backend
            .wiring
            .registry
            .register(&mut SourceFd(&fd), token, Interest::READABLE)
            .inspect_err(|e| warn!(service = %static_config.name(), error = %e, "no local wake-up: registering the listener failed"))
            .ok()?;
        Some(Self {
            listener,
            registry: Arc::clone(&backend.wiring.registry),
        })
    }

    /// Empties the listener's socket: the poll is edge-triggered, and a full socket would
    /// make the swarm's notifiers fail.
    fn drain(&self) {
        let _ = self.listener.try_wait_all(|_| {});
    }
}

/// The listener's socket, for the poll to watch.
fn raw_fd(listener: &Listener<Svc>) -> i32 {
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

pub struct WakingEventRelay {
    link: Link,
    local: Option<LocalWake>,
    /// Local events read, each with the pass that read it, to be sent a pass later.
    outbox: Held<EventId>,
}

impl fmt::Debug for WakingEventRelay {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("WakingEventRelay")
            .field("link", &self.link)
            .field("local_wake", &self.local.is_some())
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
        let link = Link::declare(
            backend,
            keys::event(static_config.service_hash()),
            static_config.name().to_string(),
        )?;
        let local = LocalWake::open(backend, static_config);
        if local.is_none() {
            backend
                .wiring
                .stats
                .unwoken_services
                .fetch_add(1, Ordering::Relaxed);
        }
        Ok(WakingEventRelay {
            link,
            local,
            outbox: Held::default(),
        })
    }
}

impl EventRelay<Svc> for WakingEventRelay {
    type SendError = RelayError;
    type ReceiveError = RelayError;

    /// Held for the next pass (see the module's "Order"), which is asked for at once.
    fn send(&self, event_id: EventId) -> Result<(), RelayError> {
        if self.outbox.push(self.link.wiring.pass(), event_id) {
            self.link
                .wiring
                .stats
                .dropped
                .fetch_add(1, Ordering::Relaxed);
        }
        let _ = self.link.wiring.waker.wake();
        Ok(())
    }

    /// Sends the local events read in earlier passes (the event id's native-endian bytes,
    /// upstream's layout), then hands over a remote event that arrived before this pass.
    fn receive(&self) -> Result<Option<EventId>, RelayError> {
        if let Some(local) = &self.local {
            local.drain();
        }
        let pass = self.link.wiring.pass();
        while let Some(id) = self.outbox.pop_before(pass) {
            self.link
                .publisher
                .put(id.as_value().to_ne_bytes())
                .wait()
                .map_err(|_| RelayError::Put)?;
        }
        loop {
            let Some(remote) = self.link.inbox.pop_before(pass) else {
                return Ok(None);
            };
            let bytes = remote.payload().to_bytes();
            match <[u8; std::mem::size_of::<usize>()]>::try_from(&bytes[..]) {
                Ok(id) => return Ok(Some(EventId::new(usize::from_ne_bytes(id)))),
                Err(_) => {
                    self.link
                        .wiring
                        .stats
                        .malformed
                        .fetch_add(1, Ordering::Relaxed);
                }
            }
        }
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
    fn a_full_queue_drops_its_oldest_and_says_so() {
        let held = Held::default();
        for i in 0..INBOX_CAPACITY {
            assert!(!held.push(0, i));
        }
        assert!(held.push(0, INBOX_CAPACITY));
        assert_eq!(held.pop_before(1), Some(1));
    }
}
