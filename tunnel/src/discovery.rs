//! Remote service discovery that hears announcements (issue 36).
//!
//! Upstream's zenoh discovery (`iceoryx2-integrations-zenoh-tunnel-backend::discovery`) puts
//! each local service's static configuration under `iox2/service_details/<hash>` when the
//! tunnel first tunnels it, and answers queries for it; but it only ever *queries*: a
//! service that appeared on another host was found at the next discovery period or the one
//! after (the query's replies are read one period after it was sent), up to a second at the
//! default 500 ms; followers on the other hosts flew on local sensing meanwhile. And each
//! discovery parsed every reply's JSON again, known or not: 0.4 ms a discovery on average,
//! up to 7.5 ms, the tunnel moving nothing meanwhile.
//!
//! This one speaks the same keys and payloads (a host running upstream's backend and one
//! running this one discover each other), and:
//! - subscribes to the announcements: a put from another host is queued by zenoh's
//!   receive thread and wakes the tunnel's poll (`Wiring::waker`), with `Heard::pending`
//!   set, so the loop discovers at once;
//! - still queries every discovery period (a host that connects later, or whose
//!   announcement was lost with its link, answers the query), but from a thread of its
//!   own whose replies join the announcements: sending a query took the loop 0.7 ms on
//!   average, every period; and a reply or announcement whose key is already tunneled is
//!   skipped unparsed.

use crate::waking::Wiring;
use iceoryx2::service::static_config::StaticConfig;
use iceoryx2_integrations_zenoh_tunnel_backend::keys;
use std::collections::{HashSet, VecDeque};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{self, RecvTimeoutError};
use std::sync::{Arc, Mutex};
use tracing::warn;
use zenoh::pubsub::Subscriber;
use zenoh::sample::Locality;
use zenoh::{Session, Wait};

/// Announcements kept for the loop before the oldest is dropped (the periodic query finds
/// a dropped one again).
const HEARD_CAPACITY: usize = 4096;

#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum DiscoveryError {
    #[error("a discovered service could not be tunneled")]
    Processing,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum AnnouncementError {
    #[error("the service's static configuration could not be serialised")]
    Serialization,
    #[error("the announcement could not be put to the other hosts")]
    Put,
    #[error("the queryable answering later hosts could not be declared")]
    Queryable,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum CreationError {
    #[error("declaring the discovery querier failed")]
    Querier,
    #[error("declaring the announcement subscriber failed")]
    Subscriber,
    #[error("the discovery query thread could not be started")]
    Thread,
}

/// Announcements heard from the other hosts and replies to the queries, waiting for the
/// loop: (key, payload).
#[derive(Debug, Default)]
pub struct Heard {
    queue: Mutex<VecDeque<(String, Vec<u8>)>>,
    /// Set with each announcement or reply, taken by the loop: discover now.
    pub pending: AtomicBool,
}

impl Heard {
    fn push(&self, key: String, payload: Vec<u8>) {
        let mut queue = self.queue.lock().unwrap_or_else(|p| p.into_inner());
        if queue.len() >= HEARD_CAPACITY {
            queue.pop_front();
        }
        queue.push_back((key, payload));
        self.pending.store(true, Ordering::Release);
    }

    fn take(&self) -> VecDeque<(String, Vec<u8>)> {
        std::mem::take(&mut *self.queue.lock().unwrap_or_else(|p| p.into_inner()))
    }
}

pub struct HearingDiscovery {
    session: Session,
    heard: Arc<Heard>,
    _announcements: Subscriber<()>,
    /// Dropped with this: the query thread ends.
    _querying: mpsc::Sender<()>,
    /// Keys whose service the tunnel has taken (processed without error), or whose details
    /// do not parse: skipped unparsed.
    known: Mutex<HashSet<String>>,
}

impl std::fmt::Debug for HearingDiscovery {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("HearingDiscovery").finish_non_exhaustive()
    }
}

impl HearingDiscovery {
    /// Hears the other hosts' announcements, and queries them now and every
    /// `wiring.discovery_period`.
    pub fn create(session: &Session, wiring: &Wiring) -> Result<Self, CreationError> {
        let period = wiring.discovery_period;
        let heard = Arc::clone(&wiring.heard);
        let hear = {
            let (into, waker) = (Arc::clone(&heard), Arc::clone(&wiring.waker));
            move |sample: &zenoh::sample::Sample| {
                into.push(
                    sample.key_expr().as_str().to_owned(),
                    sample.payload().to_bytes().into_owned(),
                );
                // A failed wake (the tunnel is stopping) loses what the next query finds.
                let _ = waker.wake();
            }
        };
        let on_announcement = hear.clone();
        let announcements = session
            .declare_subscriber(keys::service_discovery())
            .callback(move |sample| on_announcement(&sample))
            .allowed_origin(Locality::Remote)
            .wait()
            .map_err(|_| CreationError::Subscriber)?;
        let querier = session
            .declare_querier(keys::service_discovery())
            .allowed_destination(Locality::Remote)
            .wait()
            .map_err(|_| CreationError::Querier)?;
        let (querying, stopped) = mpsc::channel::<()>();
        let own_session = session.clone();
        std::thread::Builder::new()
            .name("tunnel-query".into())
            .spawn(move || loop {
                let on_reply = hear.clone();
                let sent = querier
                    .get()
                    .callback(move |reply| match reply.result() {
                        Ok(sample) => on_reply(sample),
                        Err(e) => warn!(error = ?e.payload().try_to_string(), "discovery reply with an error"),
                    })
                    .wait();
                match sent {
                    Ok(()) => {}
                    // The tunnel is stopping: its session closes before this is dropped.
                    Err(_) if own_session.is_closed() => break,
                    Err(e) => warn!(error = %e, "discovery query not sent (again next period)"),
                }
                match stopped.recv_timeout(period) {
                    Err(RecvTimeoutError::Timeout) => {}
                    Ok(()) | Err(RecvTimeoutError::Disconnected) => break,
                }
            })
            .map_err(|_| CreationError::Thread)?;
        Ok(Self {
            session: session.clone(),
            heard,
            _announcements: announcements,
            _querying: querying,
            known: Mutex::new(HashSet::new()),
        })
    }
}

impl iceoryx2_services_tunnel_backend::traits::Discovery for HearingDiscovery {
    type DiscoveryError = DiscoveryError;
    type AnnouncementError = AnnouncementError;

    fn announce(&self, static_config: &StaticConfig) -> Result<(), AnnouncementError> {
        let key = keys::service_details(static_config.service_hash());
        let details =
            serde_json::to_string(static_config).map_err(|_| AnnouncementError::Serialization)?;
        // The hosts connected now hear it at once; later ones query.
        self.session
            .put(key.clone(), details.clone())
            .allowed_destination(Locality::Remote)
            .wait()
            .map_err(|_| AnnouncementError::Put)?;
        let reply_key = key.clone();
        self.session
            .declare_queryable(key)
            .callback(move |query| {
                if let Err(e) = query.reply(reply_key.clone(), details.clone()).wait() {
                    warn!(key = %reply_key, error = %e, "service details not sent to a querying host");
                }
            })
            .allowed_origin(Locality::Remote)
            .background()
            .wait()
            .map_err(|_| AnnouncementError::Queryable)
    }

    /// Takes what was heard (announcements, replies), each service once. A service that
    /// fails to be tunneled is tried again when it is heard of again; the others are
    /// processed all the same.
    fn discover<E: std::error::Error, F: FnMut(&StaticConfig) -> Result<(), E>>(
        &self,
        mut process: F,
    ) -> Result<(), DiscoveryError> {
        self.heard.pending.store(false, Ordering::Release);
        let found = self.heard.take();
        let mut failed = false;
        let mut known = self.known.lock().unwrap_or_else(|p| p.into_inner());
        for (key, payload) in found {
            if known.contains(&key) {
                continue;
            }
            match serde_json::from_slice::<StaticConfig>(&payload) {
                Ok(config) => match process(&config) {
                    Ok(()) => {
                        known.insert(key);
                    }
                    Err(e) => {
                        warn!(%key, error = %e, "discovered service not tunneled");
                        failed = true;
                    }
                },
                Err(e) => {
                    // The same key brings the same bytes again: said once.
                    warn!(%key, error = %e, "service details that do not parse, skipped");
                    known.insert(key);
                }
            }
        }
        if failed {
            return Err(DiscoveryError::Processing);
        }
        Ok(())
    }
}
