//! A delaying and dropping UDP relay between two hosts' zenoh endpoints (issue 19): network
//! delay and loss where the kernel has no `netem` qdisc (this machine's answers
//! "Specified qdisc kind is unknown"). Written here because it is a few dozen lines on
//! tokio's UDP sockets and no crate does exactly this; where netem exists it does the same
//! in the kernel.
//!
//! One relay serves one pair: datagrams from the client (the far host's tunnel) to
//! `--listen` go on to `--to`, the answers come back to the client; each datagram, either
//! way, is held `delay` and dropped with probability `loss`, independently (seeded).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;
use tokio::net::UdpSocket;
use tokio::sync::mpsc;
use tokio::time::Instant;
use tracing::{info, warn};

/// What a relay did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RelayStats {
    /// Datagrams towards `to` forwarded and dropped.
    pub up_forwarded: u64,
    pub up_dropped: u64,
    /// Datagrams back to the client forwarded and dropped.
    pub down_forwarded: u64,
    pub down_dropped: u64,
}

/// The impairment of one link.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Impairment {
    /// Added one-way delay.
    pub delay: Duration,
    /// Probability that a datagram is dropped.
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

enum Way {
    Up,
    Down(SocketAddr),
}

/// Relays until `stop` is raised; returns the counts.
pub async fn run(
    listen: SocketAddr,
    to: SocketAddr,
    impairment: Impairment,
    seed: u64,
    stop: Arc<AtomicBool>,
) -> std::io::Result<RelayStats> {
    let front = Arc::new(UdpSocket::bind(listen).await?);
    let back = Arc::new(UdpSocket::bind(SocketAddr::new(to.ip(), 0)).await?);
    back.connect(to).await?;
    info!(%listen, %to, delay_ms = impairment.delay.as_millis() as u64, loss = impairment.loss, "relay up");
    let (tx, mut rx) = mpsc::unbounded_channel::<(Instant, Way, Vec<u8>)>();
    // The delay is the same for every datagram, so the queue is in delivery order.
    let (f, b) = (Arc::clone(&front), Arc::clone(&back));
    let sender = tokio::spawn(async move {
        while let Some((at, way, bytes)) = rx.recv().await {
            tokio::time::sleep_until(at).await;
            let sent = match way {
                Way::Up => b.send(&bytes).await,
                Way::Down(client) => f.send_to(&bytes, client).await,
            };
            if let Err(e) = sent {
                warn!(error = %e, "relay send failed");
            }
        }
    });
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut stats = RelayStats::default();
    let mut client: Option<SocketAddr> = None;
    let (mut up_buf, mut down_buf) = (vec![0u8; 65_536], vec![0u8; 65_536]);
    let mut ticker = tokio::time::interval(Duration::from_millis(50));
    while !stop.load(Ordering::Relaxed) {
        tokio::select! {
            got = front.recv_from(&mut up_buf) => {
                let (n, from) = got?;
                client = Some(from);
                if rng.random_bool(impairment.loss) {
                    stats.up_dropped += 1;
                } else {
                    stats.up_forwarded += 1;
                    let _ = tx.send((Instant::now() + impairment.delay, Way::Up, up_buf[..n].to_vec()));
                }
            }
            got = back.recv(&mut down_buf) => {
                // Until the client has spoken there is nobody to answer (nor anything to answer).
                let Ok(n) = got else { continue };
                let Some(c) = client else { continue };
                if rng.random_bool(impairment.loss) {
                    stats.down_dropped += 1;
                } else {
                    stats.down_forwarded += 1;
                    let _ = tx.send((Instant::now() + impairment.delay, Way::Down(c), down_buf[..n].to_vec()));
                }
            }
            _ = ticker.tick() => {}
        }
    }
    drop(tx);
    let _ = sender.await;
    Ok(stats)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn holds_each_datagram_and_drops_the_given_share() {
        let server = UdpSocket::bind("127.0.0.1:0").await.unwrap();
        let to = server.local_addr().unwrap();
        let probe = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        let listen = probe.local_addr().unwrap();
        drop(probe);
        let stop = Arc::new(AtomicBool::new(false));
        let imp = Impairment::new(30, 0.2).unwrap();
        let relay = tokio::spawn(run(listen, to, imp, 7, Arc::clone(&stop)));
        tokio::time::sleep(Duration::from_millis(50)).await;
        let client = UdpSocket::bind("127.0.0.1:0").await.unwrap();
        // One datagram, timed: held about 30 ms (retried until it is not the dropped one).
        let mut buf = [0u8; 16];
        let mut delay = None;
        for _ in 0..20 {
            let t = Instant::now();
            client.send_to(b"ping", listen).await.unwrap();
            if let Ok(Ok((n, _))) =
                tokio::time::timeout(Duration::from_millis(200), server.recv_from(&mut buf)).await
            {
                assert_eq!(&buf[..n], b"ping");
                delay = Some(t.elapsed());
                break;
            }
        }
        let delay = delay.expect("some datagram got through");
        assert!(delay >= Duration::from_millis(29), "{delay:?}");
        assert!(delay < Duration::from_millis(150), "{delay:?}");
        // Many: about a fifth dropped; the answers come back to the client.
        for i in 0..500u32 {
            client.send_to(&i.to_le_bytes(), listen).await.unwrap();
        }
        let mut got = 0;
        let mut peer = None;
        while let Ok(Ok((_, from))) =
            tokio::time::timeout(Duration::from_millis(300), server.recv_from(&mut buf)).await
        {
            got += 1;
            peer = Some(from);
        }
        assert!((330..=470).contains(&got), "{got} of 500 got through");
        server.send_to(b"pong", peer.unwrap()).await.unwrap();
        let mut answered = false;
        for _ in 0..20 {
            if let Ok(Ok((n, _))) =
                tokio::time::timeout(Duration::from_millis(100), client.recv_from(&mut buf)).await
            {
                answered = &buf[..n] == b"pong";
                break;
            }
            server.send_to(b"pong", peer.unwrap()).await.unwrap();
        }
        assert!(answered);
        stop.store(true, Ordering::Relaxed);
        let stats = relay.await.unwrap().unwrap();
        assert!(
            stats.up_dropped > 50 && stats.up_forwarded > 300,
            "{stats:?}"
        );
        assert!(Impairment::new(10, 1.0).is_err() && Impairment::new(20_000, 0.0).is_err());
    }
}
