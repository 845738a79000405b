//! A delaying and dropping IP link between host 0 and one other simulated host (issue 19):
//! netem's job, where the kernel has no `netem` qdisc (this machine's answers "Specified
//! qdisc kind is unknown"). Where it has one, the launcher uses netem on the hosts' veth
//! pair instead ([`netem_available`], [`apply_netem`]).
//!
//! Two TUN devices, `sbcl<k>` in host 0's network namespace (`10.78.k.1`) and in host k's
//! (`10.78.k.2`), point to point, and this process between them: every IP packet, either
//! way, is held `delay` and dropped with probability `loss`, independently (seeded). The
//! tunnels' zenoh runs over TCP across it, as it would over a lossy radio link: TCP sees the
//! loss and retransmits, and the swarm sees the stalls. The devices live as long as this
//! process holds them: its death is a cut cable, and nothing is left to clean up.
//!
//! Hand-written because it is one ioctl and a timed queue on tokio; the TUN crates bring
//! their own async runtimes or address management, and none opens a device in another
//! network namespace.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::VecDeque;
use std::os::fd::{AsRawFd, OwnedFd};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;
use tokio::io::unix::AsyncFd;
use tokio::time::Instant;
use tracing::{info, warn};

/// What a link did.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RelayStats {
    /// Packets from host 0 to host k forwarded and dropped.
    pub up_forwarded: u64,
    pub up_dropped: u64,
    /// Packets from host k to host 0 forwarded and dropped.
    pub down_forwarded: u64,
    pub down_dropped: u64,
    /// How much later than due the forwarded packets were written, each way.
    pub up_late: Lateness,
    pub down_late: Lateness,
}

/// A histogram of how late a link wrote its packets (10 us buckets up to 100 ms, the rest
/// in the last): what the emulated wire added to its delay, which a real one would not.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Lateness {
    buckets: Vec<u64>,
    max: Duration,
}

impl Default for Lateness {
    fn default() -> Self {
        Self {
            buckets: vec![0; Self::BUCKETS],
            max: Duration::ZERO,
        }
    }
}

impl Lateness {
    const BUCKET: Duration = Duration::from_micros(10);
    const BUCKETS: usize = 10_000;

    pub fn record(&mut self, late: Duration) {
        let i = (late.as_nanos() / Self::BUCKET.as_nanos()) as usize;
        self.buckets[i.min(Self::BUCKETS - 1)] += 1;
        self.max = self.max.max(late);
    }

    /// The upper edge of the bucket holding quantile `q`, or the largest when that is less or
    /// the quantile is in the last bucket (0 when nothing was recorded).
    pub fn quantile(&self, q: f64) -> Duration {
        let rank = (q.clamp(0.0, 1.0) * self.count() as f64).ceil().max(1.0) as u64;
        let mut seen = 0;
        for (i, n) in self.buckets.iter().enumerate() {
            seen += n;
            if seen >= rank {
                return match i {
                    i if i == Self::BUCKETS - 1 => self.max,
                    i => (Self::BUCKET * (i as u32 + 1)).min(self.max),
                };
            }
        }
        Duration::ZERO
    }

    pub fn max(&self) -> Duration {
        self.max
    }

    pub fn count(&self) -> u64 {
        self.buckets.iter().sum()
    }
}

/// The impairment of one link.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Impairment {
    /// Added one-way delay.
    pub delay: Duration,
    /// Probability that a packet is dropped.
    pub loss: f64,
}

impl Impairment {
    /// Checks the values.
    pub fn new(delay_ms: u64, loss: f64) -> Result<Self, String> {
        if !(0.0..1.0).contains(&loss) {
            return Err(format!("loss {loss}: a probability in [0, 1)"));
        }
        if delay_ms > 10_000 {
            return Err(format!("delay {delay_ms} ms: at most 10000"));
        }
        Ok(Self {
            delay: Duration::from_millis(delay_ms),
            loss,
        })
    }
}

/// How the links are impaired: the kernel's netem qdisc on the hosts' veth pair where the
/// kernel has it, else this module's TUN link.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LinkKind {
    Netem,
    Tun,
}

/// Whether netem works here: adds and removes a netem qdisc on network namespace `netns`'s
/// loopback (a namespace of the run's own, so nothing else is touched).
pub fn netem_available(netns: &str) -> bool {
    let probe = [
        "-n", netns, "qdisc", "add", "dev", "lo", "root", "netem", "delay", "0ms",
    ];
    let added = command("netem probe", "tc", &probe).is_ok();
    if added {
        let _ = command(
            "netem probe",
            "tc",
            &["-n", netns, "qdisc", "del", "dev", "lo", "root"],
        );
    }
    added
}

/// The `tc` arguments that give device `dev` this impairment on egress (one way; the
/// other end of the veth gets its own).
pub fn netem_args(dev: &str, imp: Impairment) -> Vec<String> {
    let mut a: Vec<String> = ["qdisc", "add", "dev", dev, "root", "netem", "delay"]
        .map(String::from)
        .to_vec();
    a.push(format!("{}ms", imp.delay.as_millis()));
    if imp.loss > 0.0 {
        a.extend(["loss".into(), format!("{}%", imp.loss * 100.0)]);
    }
    a
}

/// Impairs the veth between host 0 (`hub`, device `hub_dev`) and host k (`netns`, device
/// `dev`) with netem, both ways, and gives its routes the congestion control for its loss.
pub fn apply_netem(
    hub: &str,
    hub_dev: &str,
    netns: &str,
    dev: &str,
    k: usize,
    imp: Impairment,
) -> std::io::Result<()> {
    for (ns, d) in [(hub, hub_dev), (netns, dev)] {
        let mut args = vec!["-n".to_string(), ns.to_string()];
        args.extend(netem_args(d, imp));
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        command("netem on a link", "tc", &args)?;
    }
    let (near, far) = (
        crate::hosts::HostSet::address(0, k),
        crate::hosts::HostSet::address(k, 0),
    );
    for (ns, d, to, from) in [(hub, hub_dev, &far, &near), (netns, dev, &near, &far)] {
        crate::hosts::set_link_route(Some(ns), d, to, from, imp.loss, &[])
            .map_err(std::io::Error::other)?;
    }
    Ok(())
}

/// The address of host k's link on host 0's side (`side = 0`) or on host k's (`side = 1`).
pub fn link_address(k: usize, side: usize) -> String {
    format!("10.78.{k}.{}", side + 1)
}

/// The TUN device name of host k's link (the same in both namespaces).
pub fn link_device(k: usize) -> String {
    format!("sbcl{k}")
}

/// Host k's end of its link is addressed and up (the link process's last step), seen from
/// host 0 with `ip -n`.
pub fn far_end_is_up(netns: &str, k: usize) -> bool {
    let dev = link_device(k);
    command(
        "the link's state",
        "ip",
        &["-n", netns, "-o", "addr", "show", "dev", &dev, "up"],
    )
    .is_ok_and(|out| out.contains(&format!("inet {}", link_address(k, 1))))
}

/// One direction of a link: packets in, each dropped or held until its time.
#[derive(Debug)]
pub struct DelayLine {
    impairment: Impairment,
    rng: ChaCha8Rng,
    queue: VecDeque<(Instant, Vec<u8>)>,
    /// Packets taken and dropped.
    pub forwarded: u64,
    pub dropped: u64,
    /// How late the forwarded ones left.
    pub late: Lateness,
}

impl DelayLine {
    /// An empty line.
    pub fn new(impairment: Impairment, seed: u64) -> Self {
        Self {
            impairment,
            rng: ChaCha8Rng::seed_from_u64(seed),
            queue: VecDeque::new(),
            forwarded: 0,
            dropped: 0,
            late: Lateness::default(),
        }
    }

    /// Takes a packet that arrived at `now`: dropped, or queued for `now + delay`.
    pub fn offer(&mut self, now: Instant, packet: &[u8]) {
        if self.rng.random_bool(self.impairment.loss) {
            self.dropped += 1;
        } else {
            self.forwarded += 1;
            // One delay for every packet: the queue stays in delivery order.
            self.queue
                .push_back((now + self.impairment.delay, packet.to_vec()));
        }
    }

    /// When the next packet is due.
    pub fn next_due(&self) -> Option<Instant> {
        self.queue.front().map(|(at, _)| *at)
    }

    /// The next packet if it is due at `now`.
    pub fn pop_due(&mut self, now: Instant) -> Option<Vec<u8>> {
        match self.queue.front() {
            Some((at, _)) if *at <= now => {
                self.late.record(now - *at);
                self.queue.pop_front().map(|(_, p)| p)
            }
            _ => None,
        }
    }
}

// From <linux/if_tun.h>: _IOW('T', 202, int), and the flags.
const TUNSETIFF: libc::c_ulong = 0x4004_54ca;
const IFF_TUN: libc::c_short = 0x0001;
const IFF_NO_PI: libc::c_short = 0x1000;

/// Opens (creates) TUN device `name` in this thread's network namespace, non-blocking.
fn open_tun(name: &str) -> std::io::Result<OwnedFd> {
    use std::os::fd::FromRawFd;
    if name.len() >= libc::IFNAMSIZ {
        return Err(std::io::Error::other(format!(
            "device name {name}: too long"
        )));
    }
    let path = c"/dev/net/tun";
    // SAFETY: a valid NUL-terminated path; the returned descriptor is owned below.
    let fd = unsafe {
        libc::open(
            path.as_ptr(),
            libc::O_RDWR | libc::O_NONBLOCK | libc::O_CLOEXEC,
        )
    };
    if fd < 0 {
        return Err(std::io::Error::last_os_error());
    }
    // SAFETY: `fd` was just opened and is owned by nobody else.
    let fd = unsafe { OwnedFd::from_raw_fd(fd) };
    // SAFETY: ifreq is plain data; all-zero is a valid value.
    let mut req: libc::ifreq = unsafe { std::mem::zeroed() };
    for (dst, src) in req.ifr_name.iter_mut().zip(name.bytes()) {
        *dst = src as libc::c_char;
    }
    req.ifr_ifru.ifru_flags = IFF_TUN | IFF_NO_PI;
    // SAFETY: TUNSETIFF reads and writes one ifreq, which `req` is.
    if unsafe { libc::ioctl(fd.as_raw_fd(), TUNSETIFF as _, &mut req) } < 0 {
        return Err(std::io::Error::last_os_error());
    }
    Ok(fd)
}

/// Runs `f` with this thread in the named network namespace (`/run/netns/<netns>`), then
/// returns to its own.
fn in_netns<T>(netns: &str, f: impl FnOnce() -> T) -> std::io::Result<T> {
    use nix::sched::{setns, CloneFlags};
    let own = std::fs::File::open("/proc/thread-self/ns/net")?;
    let target = std::fs::File::open(format!("/run/netns/{netns}"))?;
    setns(&target, CloneFlags::CLONE_NEWNET).map_err(std::io::Error::from)?;
    let out = f();
    setns(&own, CloneFlags::CLONE_NEWNET).map_err(std::io::Error::from)?;
    Ok(out)
}

/// One command of the link's set-up ([`crate::hosts`]' runner), its stdout.
fn command(what: &str, program: &str, args: &[&str]) -> std::io::Result<String> {
    crate::hosts::run(what, program, args).map_err(std::io::Error::other)
}

fn ip(args: &[&str]) -> std::io::Result<()> {
    command("making a link", "ip", args).map(drop)
}

/// Makes host k's link from this (host 0's) network namespace to `netns` and relays until
/// `stop` is raised; returns the counts.
pub async fn run(
    netns: &str,
    k: usize,
    impairment: Impairment,
    seed: u64,
    stop: Arc<AtomicBool>,
) -> std::io::Result<RelayStats> {
    let dev = link_device(k);
    let near = open_tun(&dev)?;
    let far = in_netns(netns, || open_tun(&dev))??;
    let (a, b) = (link_address(k, 0), link_address(k, 1));
    ip(&["addr", "add", &a, "peer", &b, "dev", &dev])?;
    ip(&["link", "set", &dev, "up"])?;
    ip(&["-n", netns, "addr", "add", &b, "peer", &a, "dev", &dev])?;
    ip(&["-n", netns, "link", "set", &dev, "up"])?;
    // TCP over a lossy link, tuned as one would tune it for a lossy radio: Linux's 200 ms
    // minimum retransmission timeout, doubling per loss of the same segment, made a stall
    // of over a second now and then (3 losses in a row; at 5% it happened in about one
    // 200-tick run in 14, and the world declared that host's followers dead). Linear
    // timeouts for thin streams and a 100 ms floor on the link's routes (2.5 times its
    // round trip at 20 ms each way; 50 ms retransmitted spuriously and raised the median
    // round trip from 90 to 112 ms) keep a stall to a few hundred milliseconds. The
    // congestion control by the loss: `crate::hosts::congestion_control` says why.
    const RTO_MIN: &str = "100ms";
    let route = |netns: Option<&str>, to: &str, from: &str| {
        crate::hosts::set_link_route(
            netns,
            &dev,
            to,
            from,
            impairment.loss,
            &["rto_min", RTO_MIN],
        )
        .map_err(std::io::Error::other)
    };
    route(None, &b, &a)?;
    route(Some(netns), &a, &b)?;
    let thin = "/proc/sys/net/ipv4/tcp_thin_linear_timeouts";
    std::fs::write(thin, "1")?;
    in_netns(netns, || std::fs::write(thin, "1"))??;
    info!(
        %netns, near = %a, far = %b,
        delay_ms = impairment.delay.as_millis() as u64,
        loss = impairment.loss,
        "link up"
    );
    // SAFETY: each OwnedFd is moved into its AsyncFd, which keeps it open (the same
    // descriptor) until the AsyncFd is dropped.
    let (near, far) = unsafe { (AsyncFd::register(near)?, AsyncFd::register(far)?) };
    let mut up = DelayLine::new(impairment, seed);
    let mut down = DelayLine::new(impairment, seed ^ 0x9e37_79b9_7f4a_7c15);
    let mut buf = vec![0u8; 65_536];
    let mut ticker = tokio::time::interval(Duration::from_millis(50));
    // tokio's timers have a 1 ms resolution and fire late by up to that (measured: 20 ms
    // each way gave a 42.7 ms UDP round trip on an idle machine): the due packets wait on a
    // timerfd instead, the kernel's high-resolution timer.
    let timer = PreciseTimer::new()?;
    run_as_a_wire();
    while !stop.load(Ordering::Relaxed) {
        let due = [up.next_due(), down.next_due()].into_iter().flatten().min();
        timer.arm(due)?;
        tokio::select! {
            r = near.readable() => {
                let mut guard = r?;
                while let Ok(n) = read(near.get_ref(), &mut buf) {
                    up.offer(Instant::now(), &buf[..n]);
                }
                guard.clear_ready();
            }
            r = far.readable() => {
                let mut guard = r?;
                while let Ok(n) = read(far.get_ref(), &mut buf) {
                    down.offer(Instant::now(), &buf[..n]);
                }
                guard.clear_ready();
            }
            r = timer.fd.readable() => {
                let mut guard = r?;
                timer.drain();
                guard.clear_ready();
            }
            _ = ticker.tick() => {}
        }
        let now = Instant::now();
        while let Some(p) = up.pop_due(now) {
            write(far.get_ref(), &p);
        }
        while let Some(p) = down.pop_due(now) {
            write(near.get_ref(), &p);
        }
    }
    Ok(RelayStats {
        up_forwarded: up.forwarded,
        up_dropped: up.dropped,
        down_forwarded: down.forwarded,
        down_dropped: down.dropped,
        up_late: up.late,
        down_late: down.late,
    })
}

/// A real wire does not wait for a CPU: this process (one thread, the current-thread
/// runtime) runs at a real-time priority above the swarm's processes. Under the default
/// policy it queued behind the followers on the same two cores, and its packets left late
/// by 0.45 ms at p90 and 2.8 ms at p99 (up to 9.6 ms); at `SCHED_FIFO` 0.08-0.11 and
/// 0.14-0.19 ms.
/// Without the privilege it keeps the default and says so.
fn run_as_a_wire() {
    let param = libc::sched_param { sched_priority: 10 };
    // SAFETY: sets this thread's policy; `param` is a valid sched_param for the call.
    if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } != 0 {
        warn!(
            error = %std::io::Error::last_os_error(),
            "link not at SCHED_FIFO: its packets queue for a CPU behind the swarm's"
        );
    }
}

/// A one-shot monotonic timerfd on the runtime: readable once the armed time has come.
struct PreciseTimer {
    fd: AsyncFd<TimerHandle>,
}

/// The timerfd as tokio registers it (nix's type offers `AsFd` only).
struct TimerHandle(nix::sys::timerfd::TimerFd);

impl AsRawFd for TimerHandle {
    fn as_raw_fd(&self) -> std::os::fd::RawFd {
        use std::os::fd::AsFd;
        self.0.as_fd().as_raw_fd()
    }
}

impl PreciseTimer {
    fn new() -> std::io::Result<Self> {
        use nix::sys::timerfd::{ClockId, TimerFd, TimerFlags};
        let t = TimerFd::new(
            ClockId::CLOCK_MONOTONIC,
            TimerFlags::TFD_NONBLOCK | TimerFlags::TFD_CLOEXEC,
        )?;
        // SAFETY: the TimerFd is moved into the AsyncFd, which keeps the descriptor open
        // until it is dropped.
        let fd = unsafe { AsyncFd::register(TimerHandle(t)) }?;
        Ok(Self { fd })
    }

    /// Fires at `at` (at once if it has passed); `None` disarms.
    fn arm(&self, at: Option<Instant>) -> std::io::Result<()> {
        use nix::sys::time::TimeSpec;
        use nix::sys::timerfd::{Expiration, TimerSetTimeFlags};
        let Some(at) = at else {
            return Ok(self.fd.get_ref().0.unset()?);
        };
        // A zero time would disarm it: 1 us is "now".
        let left = at
            .saturating_duration_since(Instant::now())
            .max(Duration::from_micros(1));
        Ok(self.fd.get_ref().0.set(
            Expiration::OneShot(TimeSpec::from_duration(left)),
            TimerSetTimeFlags::empty(),
        )?)
    }

    /// Consumes the expiry count so the descriptor is no longer readable.
    fn drain(&self) {
        let mut count = [0u8; 8];
        let _ = nix::unistd::read(&self.fd.get_ref().0, &mut count);
    }
}

/// One packet from a non-blocking TUN descriptor (`WouldBlock` when there is none).
fn read(fd: &OwnedFd, buf: &mut [u8]) -> std::io::Result<usize> {
    nix::unistd::read(fd, buf).map_err(std::io::Error::from)
}

/// One packet into a TUN descriptor: the kernel takes it as received on that device. A
/// failure loses the packet, which the link may do anyway.
fn write(fd: &OwnedFd, packet: &[u8]) {
    if let Err(e) = nix::unistd::write(fd, packet) {
        warn!(error = %e, "link write failed: packet lost");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_packet_is_held_the_delay_and_the_given_share_dropped() {
        let imp = Impairment::new(20, 0.05).unwrap();
        let mut line = DelayLine::new(imp, 7);
        let t0 = Instant::now();
        for i in 0..10_000u32 {
            line.offer(t0 + Duration::from_micros(u64::from(i)), &i.to_le_bytes());
        }
        assert_eq!(line.forwarded + line.dropped, 10_000);
        // 5% of 10000: 500, within about four standard deviations (22).
        assert!((410..=590).contains(&line.dropped), "{}", line.dropped);
        // Nothing before its 20 ms; then every kept packet, in order.
        assert_eq!(line.pop_due(t0 + Duration::from_millis(19)), None);
        let due = line.next_due().unwrap();
        assert!(due >= t0 + Duration::from_millis(20) && due < t0 + Duration::from_millis(21));
        let mut last = None;
        let mut n = 0;
        while let Some(p) = line.pop_due(t0 + Duration::from_secs(1)) {
            let i = u32::from_le_bytes(p[..4].try_into().unwrap());
            assert!(last.is_none_or(|l| i > l));
            last = Some(i);
            n += 1;
        }
        assert_eq!(n, line.forwarded);
        assert!(Impairment::new(10, 1.0).is_err() && Impairment::new(20_000, 0.0).is_err());
        // Seeded: the same drops again.
        let (mut a, mut b) = (DelayLine::new(imp, 3), DelayLine::new(imp, 3));
        for i in 0..1000u32 {
            a.offer(t0, &i.to_le_bytes());
            b.offer(t0, &i.to_le_bytes());
        }
        assert_eq!(a.dropped, b.dropped);
    }

    #[test]
    fn lateness_quantiles_are_bucket_edges_capped_by_the_largest() {
        let mut late = Lateness::default();
        assert_eq!(late.quantile(0.99), Duration::ZERO);
        for us in [5, 12, 12, 47, 300] {
            late.record(Duration::from_micros(us));
        }
        assert_eq!(late.count(), 5);
        assert_eq!(late.quantile(0.2), Duration::from_micros(10));
        assert_eq!(late.quantile(0.5), Duration::from_micros(20));
        assert_eq!(late.quantile(0.8), Duration::from_micros(50));
        assert_eq!(late.quantile(1.0), Duration::from_micros(300));
        late.record(Duration::from_secs(3));
        assert_eq!(late.quantile(1.0), Duration::from_secs(3));
        assert_eq!(late.max(), Duration::from_secs(3));
    }

    #[test]
    fn netem_is_given_the_same_delay_and_loss() {
        let imp = Impairment::new(20, 0.05).unwrap();
        assert_eq!(
            netem_args("sbc1", imp).join(" "),
            "qdisc add dev sbc1 root netem delay 20ms loss 5%"
        );
        let delay_only = Impairment::new(7, 0.0).unwrap();
        assert_eq!(
            netem_args("eth0", delay_only).join(" "),
            "qdisc add dev eth0 root netem delay 7ms"
        );
    }
}
