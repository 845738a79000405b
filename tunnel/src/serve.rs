//! The tunnel's loop: iceoryx2's `Tunnel` over the waking backend, propagating when woken,
//! discovering when this host's service directory changed or another host told of a
//! service. Apart from `main` so that the tests can run two tunnels
//! (two "hosts": two iceoryx2 prefixes, two zenoh sessions) in one process.

use crate::discovery::Heard;
use crate::waking::{self, Stats, WakingConfig, WakingZenoh, Wiring};
use anyhow::{bail, Context, Result};
use iceoryx2::prelude::*;
use iceoryx2_services_tunnel::Config as TunnelConfig;
use std::collections::VecDeque;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tracing::{info, warn};

/// How often the loop propagates without being woken, and the other hosts are queried for
/// their services.
#[derive(Debug, Clone, Copy)]
pub struct Periods {
    pub backstop: Duration,
    pub discovery: Duration,
}

/// One host's tunnel and the poll its backend wakes. It discovers this host's services
/// when their directory changed (`ServiceDirectory`), the other hosts' when one announces
/// a service or answers the query sent every discovery period (`crate::discovery`).
pub struct Tunnel {
    inner: iceoryx2_services_tunnel::Tunnel<ipc::Service, WakingZenoh>,
    poll: mio::Poll,
    wiring: Wiring,
    local_services: ServiceDirectory,
    backstop: Duration,
}

impl Tunnel {
    pub fn create(
        iceoryx: &iceoryx2::config::Config,
        zenoh: zenoh::Config,
        periods: Periods,
    ) -> Result<Self> {
        let poll = mio::Poll::new().context("creating the tunnel's poll")?;
        let wiring = Wiring {
            iceoryx: iceoryx.clone(),
            registry: Arc::new(poll.registry().try_clone().context("the poll's registry")?),
            waker: Arc::new(
                mio::Waker::new(poll.registry(), waking::WAKER).context("the poll's waker")?,
            ),
            stats: Arc::new(Stats::default()),
            passes: Arc::new(AtomicU64::new(0)),
            heard: Arc::new(Heard::default()),
            discovery_period: periods.discovery,
        };
        let inner = iceoryx2_services_tunnel::Tunnel::<ipc::Service, WakingZenoh>::create(
            &TunnelConfig::default(),
            iceoryx,
            &WakingConfig {
                zenoh,
                wiring: Some(wiring.clone()),
            },
        )
        .map_err(|e| anyhow::anyhow!("creating the tunnel: {e:?}"))?;
        Ok(Self {
            inner,
            poll,
            wiring,
            local_services: ServiceDirectory::new(iceoryx),
            backstop: periods.backstop,
        })
    }

    /// Runs until `stop` is raised; what the loop did.
    pub fn serve(&mut self, stop: &AtomicBool) -> Result<Report> {
        let mut report = Report::default();
        let mut last_look: Option<Instant> = None;
        let mut events = mio::Events::with_capacity(64);
        while !stop.load(Ordering::Relaxed) {
            if last_look.is_none_or(|t| t.elapsed() >= ServiceDirectory::LOOK) {
                last_look = Some(Instant::now());
                self.discover_local(&mut report);
            }
            if self.wiring.heard.pending.load(Ordering::Acquire) {
                // Another host announced a service, or answered a query: tunnel it now.
                self.discover_remote(&mut report);
            }
            let began = Instant::now();
            self.wiring.passes.fetch_add(1, Ordering::AcqRel);
            if let Err(e) = self.inner.propagate() {
                report.propagate_errors += 1;
                warn!(error = ?e, "propagation failed");
            }
            report.propagation.add(began.elapsed());
            // Until something arrives (a remote sample, event or service, a local
            // notification), the backstop or the next look, whichever is first. A signal
            // ends the wait too.
            let until_look = last_look.map_or(Duration::ZERO, |t| {
                ServiceDirectory::LOOK.saturating_sub(t.elapsed())
            });
            let wait = self.backstop.min(until_look);
            match self.poll.poll(&mut events, Some(wait)) {
                Ok(()) if events.is_empty() => report.backstops += 1,
                Ok(()) => report.wakeups += 1,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => bail!("waiting for the tunnel's poll: {e}"),
            }
        }
        let stats = &self.wiring.stats;
        report.dropped = stats.dropped.load(Ordering::Relaxed);
        report.malformed = stats.malformed.load(Ordering::Relaxed);
        report.unwoken_services = stats.unwoken_services.load(Ordering::Relaxed);
        report.delivered = stats.delivered.load(Ordering::Relaxed);
        report.undelivered = stats.undelivered.load(Ordering::Relaxed);
        report.sent = stats.sent.load(Ordering::Relaxed);
        Ok(report)
    }

    fn discover_local(&mut self, report: &mut Report) {
        if self.local_services.sync_due(Instant::now()) {
            let began = Instant::now();
            if let Err(e) = self.inner.discover_over_iceoryx() {
                report.discover_errors += 1;
                warn!(error = ?e, "discovery of this host's services failed");
            }
            report.local_discovery.add(began.elapsed());
            self.note_services(report);
        }
    }

    fn discover_remote(&mut self, report: &mut Report) {
        let began = Instant::now();
        if let Err(e) = self.inner.discover_over_backend() {
            report.discover_errors += 1;
            warn!(error = ?e, "discovery of the other hosts' services failed");
        }
        report.remote_discovery.add(began.elapsed());
        self.note_services(report);
    }

    fn note_services(&self, report: &mut Report) {
        let tunneled = self.inner.tunneled_services().len();
        if tunneled != report.services {
            info!(services = tunneled, "tunneled services changed");
            report.services = tunneled;
        }
    }
}

/// Whether this host's iceoryx2 services may have changed since the last look. iceoryx2's
/// discovery (`Tracker::sync`) opens and parses every service's static configuration:
/// measured 4 ms a sync on average and up to 24 ms, every discovery period, the tunnel
/// moving nothing meanwhile. A service is created or removed as a file in the service
/// directory, which changes the directory's modification time; so the loop looks at that
/// time often (`LOOK`, a `stat`) and syncs when it changed, and again `SETTLE` and twice
/// `SETTLE` after: a service caught half-made by a sync is complete by then (iceoryx2
/// gives a creation half a second), and a second change within the first one's timestamp
/// granularity (a jiffy) is seen too. No periodic full sync: each would hold one tick in
/// about two hundred for milliseconds, and it would find nothing these rules miss.
struct ServiceDirectory {
    path: PathBuf,
    seen: Option<std::time::SystemTime>,
    /// When the syncs after the last change are due, the first first.
    resyncs: VecDeque<Instant>,
}

impl ServiceDirectory {
    /// How often the directory's time is looked at.
    const LOOK: Duration = Duration::from_millis(25);
    const SETTLE: Duration = Duration::from_millis(500);

    fn new(iceoryx: &iceoryx2::config::Config) -> Self {
        let dir = iceoryx.global.service_dir();
        Self::at(PathBuf::from(
            String::from_utf8_lossy(dir.as_bytes()).into_owned(),
        ))
    }

    fn at(path: PathBuf) -> Self {
        Self {
            path,
            seen: None,
            resyncs: VecDeque::new(),
        }
    }

    /// True when a sync is due at `now`; counts it as done.
    fn sync_due(&mut self, now: Instant) -> bool {
        // No directory yet, or unreadable: sync at every look (iceoryx2 reports what is
        // wrong).
        let Ok(modified) = std::fs::metadata(&self.path).and_then(|m| m.modified()) else {
            return true;
        };
        if self.seen != Some(modified) {
            self.seen = Some(modified);
            self.resyncs = [now + Self::SETTLE, now + 2 * Self::SETTLE].into();
            return true;
        }
        if self.resyncs.front().is_some_and(|at| *at <= now) {
            self.resyncs.pop_front();
            return true;
        }
        false
    }
}

/// What the loop did, for the summary line.
#[derive(Debug, Default)]
pub struct Report {
    /// Waits ended by a sample, an event or a notification.
    pub wakeups: u64,
    /// Waits that ran out (the backstop, or a look at the service directory due).
    pub backstops: u64,
    pub propagation: Durations,
    /// Syncs with this host's iceoryx2 services (only when they may have changed).
    pub local_discovery: Durations,
    /// Discoveries of the other hosts' services (a period's query, or an announcement).
    pub remote_discovery: Durations,
    pub propagate_errors: u64,
    pub discover_errors: u64,
    /// The backend's counters (`waking::Stats`).
    pub dropped: u64,
    pub malformed: u64,
    pub unwoken_services: u64,
    pub delivered: u64,
    pub undelivered: u64,
    pub sent: u64,
    /// Services tunneled at the end.
    pub services: usize,
}

/// Count, mean and longest of a repeated step's durations.
#[derive(Debug, Default)]
pub struct Durations {
    count: u64,
    total: Duration,
    longest: Duration,
}

impl Durations {
    fn add(&mut self, d: Duration) {
        self.count += 1;
        self.total += d;
        self.longest = self.longest.max(d);
    }
}

impl std::fmt::Display for Durations {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let mean_us = self.total.as_secs_f64() * 1e6 / self.count.max(1) as f64;
        write!(
            f,
            "{}x mean {mean_us:.0} us longest {:.0} us",
            self.count,
            self.longest.as_secs_f64() * 1e6
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use iceoryx2::port::listener::Listener;
    use iceoryx2::port::notifier::Notifier;
    use iceoryx2::port::publisher::Publisher;
    use iceoryx2::port::subscriber::Subscriber;
    use iceoryx2::service::port_factory::publish_subscribe::PortFactory;

    #[test]
    fn this_hosts_services_are_synced_when_their_directory_changed_and_twice_after() {
        let dir = std::env::temp_dir().join(format!("swarm-tunnel-dir-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let mut services = ServiceDirectory::at(dir.clone());
        let t0 = Instant::now();
        // No directory yet: every look syncs.
        assert!(services.sync_due(t0) && services.sync_due(t0));
        std::fs::create_dir_all(&dir).unwrap();
        let settle = ServiceDirectory::SETTLE;
        // Looks at these offsets from a change: at once, then after one and two settles.
        let offsets = [
            Duration::ZERO,
            Duration::from_millis(1),
            settle - Duration::from_millis(1),
            settle,
            settle + Duration::from_millis(1),
            2 * settle,
            3 * settle,
            10 * settle,
        ];
        let expected = [true, false, false, true, false, true, false, false];
        let pattern = |s: &mut ServiceDirectory, at: Instant| offsets.map(|o| s.sync_due(at + o));
        assert_eq!(pattern(&mut services, t0), expected);
        // A new entry changes the directory's time (a jiffy's granularity: wait one out).
        std::thread::sleep(Duration::from_millis(20));
        std::fs::write(dir.join("a.service"), "x").unwrap();
        let t1 = t0 + 20 * settle;
        assert_eq!(pattern(&mut services, t1), expected);
        std::thread::sleep(Duration::from_millis(20));
        std::fs::remove_file(dir.join("a.service")).unwrap();
        assert_eq!(pattern(&mut services, t1 + 20 * settle), expected);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    fn host_config(instance: &str) -> iceoryx2::config::Config {
        crate::iceoryx_config(instance).unwrap()
    }

    fn zenoh_peer(listen: &[String], connect: &[String]) -> zenoh::Config {
        let mut cfg = zenoh::Config::default();
        let list = |l: &[String]| serde_json::to_string(l).unwrap();
        for (key, value) in [
            ("mode", r#""peer""#.to_string()),
            ("listen/endpoints", list(listen)),
            ("connect/endpoints", list(connect)),
            ("scouting/multicast/enabled", "false".into()),
            ("scouting/gossip/enabled", "false".into()),
        ] {
            cfg.insert_json5(key, &value).unwrap();
        }
        cfg
    }

    /// Opens host B's copies of the tunneled services once its tunnel made them.
    fn far_ports(
        node: &Node<ipc::Service>,
        deadline: Instant,
    ) -> (Subscriber<ipc::Service, u64, ()>, Listener<ipc::Service>) {
        loop {
            let ports = (|| {
                let topic = node
                    .service_builder(&"tt/topic".try_into().ok()?)
                    .publish_subscribe::<u64>()
                    .open()
                    .ok()?;
                let event = node
                    .service_builder(&"tt/topic-event".try_into().ok()?)
                    .event()
                    .open()
                    .ok()?;
                Some((
                    topic.subscriber_builder().create().ok()?,
                    event.listener_builder().create().ok()?,
                ))
            })();
            if let Some(p) = ports {
                return p;
            }
            assert!(
                Instant::now() < deadline,
                "host B's tunnel never made the services"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Host A's ports of the two test services, made with room for the tunnel's and its
    /// backend's ports beside the test's.
    struct HostA {
        topic: PortFactory<ipc::Service, u64, ()>,
        publisher: Publisher<ipc::Service, u64, ()>,
        notifier: Notifier<ipc::Service>,
        _node: Node<ipc::Service>,
    }

    impl HostA {
        fn new(cfg: &iceoryx2::config::Config) -> Self {
            let node = NodeBuilder::new()
                .config(cfg)
                .create::<ipc::Service>()
                .unwrap();
            let topic = node
                .service_builder(&"tt/topic".try_into().unwrap())
                .publish_subscribe::<u64>()
                .max_publishers(4)
                .max_subscribers(4)
                .create()
                .unwrap();
            let event = node
                .service_builder(&"tt/topic-event".try_into().unwrap())
                .event()
                .max_notifiers(4)
                .max_listeners(4)
                .create()
                .unwrap();
            Self {
                publisher: topic.publisher_builder().create().unwrap(),
                notifier: event.notifier_builder().create().unwrap(),
                topic,
                _node: node,
            }
        }

        /// Publishes, then notifies, as every swarm publisher does.
        fn send(&self, value: u64) {
            self.publisher.send_copy(value).unwrap();
            self.notifier.notify().unwrap();
        }
    }

    /// Sends until a sample has crossed to host B (zenoh's subscriptions have to meet
    /// first), then empties B's ports.
    fn warm_up(
        send: &dyn Fn(u64),
        subscriber: &Subscriber<ipc::Service, u64, ()>,
        listener: &Listener<ipc::Service>,
    ) {
        let warm = Instant::now() + Duration::from_secs(20);
        'warm: loop {
            send(0);
            while let Ok(Some(_)) = listener.timed_wait_one(Duration::from_millis(100)) {
                if subscriber.receive().unwrap().is_some() {
                    break 'warm;
                }
            }
            assert!(Instant::now() < warm, "nothing crossed in 20 s");
        }
        while subscriber.receive().unwrap().is_some() {}
        while let Ok(Some(_)) = listener.try_wait_one() {}
    }

    /// Two hosts in one process (two iceoryx2 prefixes, two zenoh sessions on loopback),
    /// a backstop of 2 s and discovery every 1 s: every sample crosses within 100 ms, so the
    /// tunnels were woken by it and did not wait for either period; and host B's listener
    /// never woke before its sample was there. (The race `waking`'s order rules close is
    /// too narrow to force from here: its rule is tested in `waking`, its effect counted by
    /// `swarm bench lockstep`'s drains without wake-up.) Nothing comes back: host B, which
    /// publishes nothing, sends nothing, and host A's own subscriber gets each sample once.
    #[test]
    fn samples_cross_when_they_arrive_and_never_behind_their_wake_up() {
        set_log_level(LogLevel::Error);
        let (a_cfg, b_cfg, endpoint) = two_hosts("tt", 0);
        let stop = Arc::new(AtomicBool::new(false));
        let periods = Periods {
            backstop: Duration::from_secs(2),
            discovery: Duration::from_secs(1),
        };
        let runners = two_tunnels(&a_cfg, &b_cfg, &endpoint, periods, [&stop, &stop]);
        let a = HostA::new(&a_cfg);
        let on_a = a.topic.subscriber_builder().create().unwrap();
        let b = NodeBuilder::new()
            .config(&b_cfg)
            .create::<ipc::Service>()
            .unwrap();
        let (subscriber, listener) = far_ports(&b, Instant::now() + Duration::from_secs(20));
        let (sent_by_a, mut seen_on_a) = (std::cell::Cell::new(0), 0);
        let send = |value: u64| {
            a.send(value);
            sent_by_a.set(sent_by_a.get() + 1);
        };
        warm_up(&send, &subscriber, &listener);
        let (mut latencies, mut woken_to_nothing) = (Vec::new(), 0);
        for value in 1..=40u64 {
            std::thread::sleep(Duration::from_millis(5 + value % 7));
            let sent = Instant::now();
            send(value);
            let got = loop {
                let woke = listener.timed_wait_one(Duration::from_secs(5)).unwrap();
                assert!(woke.is_some(), "sample {value}: no wake-up in 5 s");
                match subscriber.receive().unwrap() {
                    Some(s) => break *s,
                    None => woken_to_nothing += 1,
                }
            };
            latencies.push(sent.elapsed());
            assert_eq!(got, value, "samples crossed out of order or were lost");
            while let Ok(Some(_)) = listener.try_wait_one() {}
            while on_a.receive().unwrap().is_some() {
                seen_on_a += 1;
            }
        }
        // Time for an echo to come back, were there one.
        std::thread::sleep(Duration::from_millis(200));
        while on_a.receive().unwrap().is_some() {
            seen_on_a += 1;
        }
        stop.store(true, Ordering::Relaxed);
        let reports: Vec<Report> = runners.into_iter().map(|r| r.join()).collect();
        latencies.sort();
        let slowest = *latencies.last().unwrap();
        assert!(
            slowest < Duration::from_millis(100),
            "slowest crossing {slowest:?} (median {:?}): a tunnel waited for its period",
            latencies[latencies.len() / 2]
        );
        assert_eq!(
            woken_to_nothing, 0,
            "host B woke before its sample was there"
        );
        for r in &reports {
            assert_eq!(
                r.propagate_errors + r.dropped + r.malformed + r.unwoken_services,
                0,
                "{r:?}"
            );
            assert!(r.wakeups > 0, "{r:?}");
        }
        assert_eq!(
            seen_on_a,
            sent_by_a.get(),
            "host A's subscriber got a sample other than once"
        );
        let (a_report, b_report) = (&reports[0], &reports[1]);
        assert_eq!(
            b_report.sent, 0,
            "host B sent back what it got: {b_report:?}"
        );
        assert!(a_report.sent >= 80, "{a_report:?}");
        assert!(b_report.delivered >= 80, "{b_report:?}");
    }

    /// Host B's loop stopped (its tunnel kept): samples and events from host A still reach
    /// B's subscriber and listener, in order, as zenoh's receive thread delivers them.
    #[test]
    fn remote_samples_are_delivered_without_the_far_loop() {
        set_log_level(LogLevel::Error);
        let (a_cfg, b_cfg, endpoint) = two_hosts("tw", 5_003);
        let (stop_a, stop_b) = (
            Arc::new(AtomicBool::new(false)),
            Arc::new(AtomicBool::new(false)),
        );
        let periods = Periods {
            backstop: Duration::from_millis(1),
            discovery: Duration::from_secs(1),
        };
        let a = HostA::new(&a_cfg);
        let runners = two_tunnels(&a_cfg, &b_cfg, &endpoint, periods, [&stop_a, &stop_b]);
        let b = NodeBuilder::new()
            .config(&b_cfg)
            .create::<ipc::Service>()
            .unwrap();
        let (subscriber, listener) = far_ports(&b, Instant::now() + Duration::from_secs(20));
        warm_up(&|value| a.send(value), &subscriber, &listener);
        stop_b.store(true, Ordering::Relaxed);
        while !runners[1].loop_ended.load(Ordering::Acquire) {
            std::thread::sleep(Duration::from_millis(5));
        }
        while subscriber.receive().unwrap().is_some() {}
        while let Ok(Some(_)) = listener.try_wait_one() {}
        for value in 1..=20u64 {
            std::thread::sleep(Duration::from_millis(5));
            a.send(value);
            let woke = listener.timed_wait_one(Duration::from_secs(2)).unwrap();
            assert!(
                woke.is_some(),
                "sample {value}: no wake-up with B's loop stopped"
            );
            let got = subscriber.receive().unwrap().map(|s| *s);
            assert_eq!(got, Some(value), "B woke to the wrong sample, or to none");
            while let Ok(Some(_)) = listener.try_wait_one() {}
        }
        stop_a.store(true, Ordering::Relaxed);
        let reports: Vec<Report> = runners.into_iter().map(|r| r.join()).collect();
        assert!(reports[0].sent >= 40, "{:?}", reports[0]);
    }

    /// Two hosts' iceoryx2 configurations (prefixes `<tag><pid>a` and `b`: tests running at
    /// once do not meet) and a loopback endpoint for their zenoh link, its port offset by
    /// `port_salt` so that the tests get different ones.
    fn two_hosts(
        tag: &str,
        port_salt: u32,
    ) -> (iceoryx2::config::Config, iceoryx2::config::Config, String) {
        let pid = std::process::id();
        (
            host_config(&format!("{tag}{pid}a")),
            host_config(&format!("{tag}{pid}b")),
            format!("tcp/127.0.0.1:{}", 20_000 + (pid + port_salt) % 20_000),
        )
    }

    /// A tunnel's thread: its loop runs until its stop, the tunnel lives until both loops
    /// ended (so that host B's can be stopped with its tunnel kept).
    struct Runner {
        thread: std::thread::JoinHandle<Report>,
        loop_ended: Arc<AtomicBool>,
    }

    impl Runner {
        fn join(self) -> Report {
            self.thread.join().unwrap()
        }
    }

    /// Host A's and B's tunnels, A listening on `endpoint` and B connecting to it, in
    /// threads, each loop until its stop (`stops[0]` A's, `stops[1]` B's).
    fn two_tunnels(
        a_cfg: &iceoryx2::config::Config,
        b_cfg: &iceoryx2::config::Config,
        endpoint: &str,
        periods: Periods,
        stops: [&Arc<AtomicBool>; 2],
    ) -> Vec<Runner> {
        let endpoint = endpoint.to_string();
        [
            (
                a_cfg.clone(),
                zenoh_peer(std::slice::from_ref(&endpoint), &[]),
            ),
            (
                b_cfg.clone(),
                zenoh_peer(&[], std::slice::from_ref(&endpoint)),
            ),
        ]
        .into_iter()
        .zip(stops)
        .map(|((cfg, zenoh), stop)| {
            let (stop, all) = (Arc::clone(stop), stops.map(Arc::clone));
            let loop_ended = Arc::new(AtomicBool::new(false));
            let ended = Arc::clone(&loop_ended);
            let thread = std::thread::spawn(move || {
                let mut tunnel = Tunnel::create(&cfg, zenoh, periods).unwrap();
                let report = tunnel.serve(&stop).unwrap();
                ended.store(true, Ordering::Release);
                while !all.iter().all(|s| s.load(Ordering::Relaxed)) {
                    std::thread::sleep(Duration::from_millis(5));
                }
                report
            });
            Runner { thread, loop_ended }
        })
        .collect()
    }

    /// How long until host B's tunnel has made its copy of service `name` (none: `limit`).
    fn made_on_b_within(b: &Node<ipc::Service>, name: &str, limit: Duration) -> Option<Duration> {
        let began = Instant::now();
        let name: ServiceName = name.try_into().unwrap();
        while began.elapsed() < limit {
            if b.service_builder(&name)
                .publish_subscribe::<u64>()
                .open()
                .is_ok()
            {
                return Some(began.elapsed());
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        None
    }

    /// A service made on host A while both tunnels run is tunneled to host B at once: A's
    /// tunnel sees its service directory change within a look, announces it, and B's hears
    /// the announcement, all under a discovery period of 4 s (before: A found it at its next
    /// period, B at its next query after that, 4-8 s here, 0.5-1 s at the default period).
    #[test]
    fn a_service_made_later_is_tunneled_on_its_announcement_not_a_period_later() {
        set_log_level(LogLevel::Error);
        let (a_cfg, b_cfg, endpoint) = two_hosts("td", 10_007);
        let stop = Arc::new(AtomicBool::new(false));
        let periods = Periods {
            backstop: Duration::from_millis(1),
            discovery: Duration::from_secs(4),
        };
        let a = NodeBuilder::new()
            .config(&a_cfg)
            .create::<ipc::Service>()
            .unwrap();
        let b = NodeBuilder::new()
            .config(&b_cfg)
            .create::<ipc::Service>()
            .unwrap();
        let make = |name: &str| {
            a.service_builder(&name.try_into().unwrap())
                .publish_subscribe::<u64>()
                .create()
                .unwrap()
        };
        // Made before the tunnels run: found by a query (the first, or the next period's
        // when B's first went out before the two were connected). It proves them connected.
        let _first = make("td/first");
        let runners = two_tunnels(&a_cfg, &b_cfg, &endpoint, periods, [&stop, &stop]);
        assert!(
            made_on_b_within(&b, "td/first", Duration::from_secs(20)).is_some(),
            "the first service never reached host B"
        );
        let _second = make("td/second");
        let took = made_on_b_within(&b, "td/second", Duration::from_secs(3));
        stop.store(true, Ordering::Relaxed);
        let reports: Vec<Report> = runners.into_iter().map(|r| r.join()).collect();
        let took = took.expect("the second service took over 3 s: a tunnel waited for its period");
        assert!(
            took < Duration::from_millis(1500),
            "the second service reached host B after {took:?}"
        );
        for r in &reports {
            assert_eq!(r.discover_errors, 0, "{r:?}");
        }
    }
}
