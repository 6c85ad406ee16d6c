//! A userspace fault-injecting proxy between an agent and the server (this machine has
//! no netem). Run the zenoh link over `udp/` through it for real datagram loss, over
//! `tcp/` for stalls and connection resets.
//!
//! - UDP: each datagram, in each direction, is dropped with probability `loss`, or
//!   delayed by `delay` plus jitter uniform in [−jitter/2, jitter/2], kept in order
//!   (see `InOrder`); during an outage every datagram is dropped.
//! - TCP: bytes are delayed by `delay` plus jitter, kept in order; during an outage they
//!   are held (a stall) and flow on after it; at each reset time every connection is
//!   closed with a TCP reset.
//!
//! Loss, jitter and the draws are seeded ([`super::rng`]): datagram n of a direction meets
//! the same fate in every run with the same seed.

use std::collections::HashMap;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, OnceLock};
use std::time::Duration;

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream, UdpSocket};
use tokio::sync::{mpsc, watch};
use tokio::time::Instant;

use super::rng::{Draws, Stream};

/// The largest datagram forwarded (zenoh's UDP batches are at most 64 KiB).
const MAX_DATAGRAM: usize = 65_535;
/// At most this many distinct UDP clients at once.
const MAX_UDP_CLIENTS: usize = 1024;

/// The faults a proxy injects.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FaultSpec {
    /// One-way delay added in each direction.
    pub delay: Duration,
    /// Jitter width, in each direction.
    pub jitter: Duration,
    /// Loss probability of each datagram in each direction, in [0, 1] (UDP only).
    pub loss: f64,
    /// Outages: (start after the proxy starts, length).
    pub outages: Vec<(Duration, Duration)>,
    /// Times after the start at which every TCP connection is reset.
    pub resets: Vec<Duration>,
    /// Seed of the draws.
    pub seed: u64,
}

impl FaultSpec {
    /// The end of the outage that `at` falls in, if any.
    fn outage_end(&self, started: Instant, at: Instant) -> Option<Instant> {
        let since = at.saturating_duration_since(started);
        self.outages
            .iter()
            .find(|(start, length)| *start <= since && since < *start + *length)
            .map(|(start, length)| started + *start + *length)
    }

    /// The delay of message `index` on jitter stream `stream`.
    fn delay_of(&self, draws: &Draws, stream: Stream, index: u64) -> Duration {
        let jitter = self.jitter.as_secs_f64() * (draws.uniform(stream, index) - 0.5);
        Duration::from_secs_f64((self.delay.as_secs_f64() + jitter).max(0.0))
    }
}

/// When the faults of a UDP proxy begin. Until it is armed, datagrams are delayed (with
/// jitter) but never lost, so that a zenoh session can open and declare what it needs
/// (zenoh sends its handshake and declarations over the same unreliable link, and a
/// lost one leaves the session deaf: docs/reliability.md); outage times count from the arming.
#[derive(Debug, Clone, Default)]
pub struct FaultClock(Arc<OnceLock<Instant>>);

impl FaultClock {
    /// A clock armed now: faults from the first datagram (the CLI's proxy).
    pub fn armed_now() -> Self {
        let clock = Self::default();
        clock.arm();
        clock
    }

    /// Starts the faults now (once; later calls change nothing).
    pub fn arm(&self) {
        let _ = self.0.set(Instant::now());
    }

    fn epoch(&self) -> Option<Instant> {
        self.0.get().copied()
    }
}

/// Counts of what the proxy did, for its log.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct ProxyCounts {
    /// Datagrams forwarded (UDP), or connections accepted (TCP).
    pub forwarded: u64,
    /// Datagrams dropped by loss or an outage.
    pub dropped: u64,
    /// TCP connections reset.
    pub resets: u64,
}

/// The UDP counts, shared by the uplink loop and the downlink pumps.
#[derive(Debug, Default)]
struct Tally {
    forwarded: AtomicU64,
    dropped: AtomicU64,
}

impl Tally {
    /// Counts one datagram: forwarded, or dropped (by loss, an outage or a full queue).
    fn record(&self, forwarded: bool) {
        let counter = if forwarded { &self.forwarded } else { &self.dropped };
        counter.fetch_add(1, Ordering::Relaxed);
    }
}

/// Forwards UDP datagrams between clients of `listen` and `upstream`, with faults from
/// the arming of `clock`, until `shutdown` turns true.
pub async fn udp(
    listen: Arc<UdpSocket>,
    upstream: SocketAddr,
    spec: &FaultSpec,
    clock: FaultClock,
    mut shutdown: watch::Receiver<bool>,
) -> std::io::Result<ProxyCounts> {
    let draws = Draws::new(spec.seed);
    let tally = Arc::new(Tally::default());
    let mut clients: HashMap<SocketAddr, InOrder> = HashMap::new();
    let mut buffer = vec![0u8; MAX_DATAGRAM];
    let mut uplink_index = 0u64;
    let downlink_index = Arc::new(AtomicU64::new(0));
    loop {
        tokio::select! {
            _ = shutdown.changed() => break,
            received = listen.recv_from(&mut buffer) => {
                let (length, client) = received?;
                if !clients.contains_key(&client) {
                    if clients.len() == MAX_UDP_CLIENTS {
                        continue;
                    }
                    let socket = Arc::new(UdpSocket::bind("127.0.0.1:0").await?);
                    socket.connect(upstream).await?;
                    let downlink = Downlink {
                        upstream: Arc::clone(&socket),
                        to_client: InOrder::new(Arc::clone(&listen), Some(client)),
                        spec: spec.clone(),
                        clock: clock.clone(),
                        index: Arc::clone(&downlink_index),
                        tally: Arc::clone(&tally),
                    };
                    tokio::spawn(downlink.pump(shutdown.clone()));
                    clients.insert(client, InOrder::new(socket, None));
                }
                uplink_index += 1;
                let verdict = fate(spec, &draws, &clock, Stream::UplinkLoss, Stream::UplinkJitter, uplink_index);
                if let Some(to_server) = clients.get_mut(&client) {
                    tally.record(verdict.is_some_and(|due| to_server.send_at(due, &buffer[..length])));
                }
            }
        }
    }
    Ok(ProxyCounts {
        forwarded: tally.forwarded.load(Ordering::Relaxed),
        dropped: tally.dropped.load(Ordering::Relaxed),
        resets: 0,
    })
}

/// When a datagram is due, or `None` if it is lost (only once `clock` is armed).
fn fate(
    spec: &FaultSpec,
    draws: &Draws,
    clock: &FaultClock,
    loss: Stream,
    jitter: Stream,
    index: u64,
) -> Option<Instant> {
    let now = Instant::now();
    if let Some(started) = clock.epoch()
        && (spec.outage_end(started, now).is_some() || draws.uniform(loss, index) < spec.loss)
    {
        return None;
    }
    Some(now + spec.delay_of(draws, jitter, index))
}

/// Datagrams queued for one direction at most; more are dropped, and counted so.
const DIRECTION_QUEUE: usize = 1024;

/// One direction of one UDP client: sends datagrams at their due times in the order they
/// came. A datagram due before the one ahead of it waits for it, so jitter never
/// reorders: zenoh drops a reliable message that arrives after a later one, so a
/// reordering proxy would add loss of its own (and tokio may wake timers of the same
/// millisecond in any order).
#[derive(Debug)]
struct InOrder {
    queue: mpsc::Sender<(Instant, Vec<u8>)>,
    last_due: Instant,
}

impl InOrder {
    /// Sends on `socket`, to `to` (or to its connected peer).
    fn new(socket: Arc<UdpSocket>, to: Option<SocketAddr>) -> Self {
        let (queue, mut queued) = mpsc::channel::<(Instant, Vec<u8>)>(DIRECTION_QUEUE);
        tokio::spawn(async move {
            while let Some((due, datagram)) = queued.recv().await {
                tokio::time::sleep_until(due).await;
                let _ = match to {
                    Some(address) => socket.send_to(&datagram, address).await,
                    None => socket.send(&datagram).await,
                };
            }
        });
        Self {
            queue,
            last_due: Instant::now(),
        }
    }

    /// Queues `datagram` for `due` (or later, behind the one ahead); false if the queue
    /// is full.
    fn send_at(&mut self, due: Instant, datagram: &[u8]) -> bool {
        self.last_due = due.max(self.last_due);
        self.queue.try_send((self.last_due, datagram.to_vec())).is_ok()
    }
}

/// The server-to-client direction of one UDP client.
#[derive(Debug)]
struct Downlink {
    upstream: Arc<UdpSocket>,
    to_client: InOrder,
    spec: FaultSpec,
    clock: FaultClock,
    /// Datagrams of every client's downlink so far (the draw index).
    index: Arc<AtomicU64>,
    tally: Arc<Tally>,
}

impl Downlink {
    /// Forwards the server's datagrams to the client until `shutdown` changes.
    async fn pump(mut self, mut shutdown: watch::Receiver<bool>) {
        let draws = Draws::new(self.spec.seed);
        let mut buffer = vec![0u8; MAX_DATAGRAM];
        loop {
            let length = tokio::select! {
                _ = shutdown.changed() => break,
                received = self.upstream.recv(&mut buffer) => match received {
                    Ok(length) => length,
                    Err(_) => break,
                },
            };
            let n = self.index.fetch_add(1, Ordering::Relaxed) + 1;
            let verdict = fate(
                &self.spec,
                &draws,
                &self.clock,
                Stream::DownlinkLoss,
                Stream::DownlinkJitter,
                n,
            );
            let forwarded = verdict.is_some_and(|due| self.to_client.send_at(due, &buffer[..length]));
            self.tally.record(forwarded);
        }
    }
}

/// Forwards TCP connections from `listen` to `upstream` until `shutdown` turns true.
pub async fn tcp(
    listen: TcpListener,
    upstream: SocketAddr,
    spec: &FaultSpec,
    mut shutdown: watch::Receiver<bool>,
) -> std::io::Result<ProxyCounts> {
    let started = Instant::now();
    let (reset_tx, _) = watch::channel(0u64);
    let mut counts = ProxyCounts::default();
    let mut resets = spec.resets.clone();
    resets.sort();
    let mut next_reset = resets.into_iter();
    let mut reset_at = next_reset.next().map(|at| started + at);
    let mut connection = 0u64;
    loop {
        let reset_sleep = async {
            match reset_at {
                Some(at) => tokio::time::sleep_until(at).await,
                None => std::future::pending().await,
            }
        };
        tokio::select! {
            _ = shutdown.changed() => break,
            () = reset_sleep => {
                reset_tx.send_modify(|generation| *generation += 1);
                counts.resets += 1;
                reset_at = next_reset.next().map(|at| started + at);
            }
            accepted = listen.accept() => {
                let (client, _) = accepted?;
                connection += 1;
                let Ok(server) = TcpStream::connect(upstream).await else { continue };
                // Linger 0: closing the sockets at a reset sends a TCP reset, not a FIN.
                #[allow(deprecated)]
                let _ = (client.set_nodelay(true), server.set_nodelay(true), client.set_linger(Some(Duration::ZERO)), server.set_linger(Some(Duration::ZERO)));
                tokio::spawn(tcp_connection(client, server, spec.clone(), started, connection, reset_tx.subscribe()));
                counts.forwarded += 1;
            }
        }
    }
    Ok(counts)
}

/// Both directions of one TCP connection, until either side closes or a reset.
async fn tcp_connection(
    client: TcpStream,
    server: TcpStream,
    spec: FaultSpec,
    started: Instant,
    connection: u64,
    mut reset: watch::Receiver<u64>,
) {
    let (client_read, client_write) = client.into_split();
    let (server_read, server_write) = server.into_split();
    let draws = Draws::new(spec.seed ^ connection);
    let uplink = tcp_direction(client_read, server_write, &spec, &draws, started, Stream::UplinkJitter);
    let downlink = tcp_direction(
        server_read,
        client_write,
        &spec,
        &draws,
        started,
        Stream::DownlinkJitter,
    );
    tokio::select! {
        _ = async { tokio::join!(uplink, downlink) } => {}
        _ = reset.changed() => {}
    }
}

async fn tcp_direction(
    mut from: tokio::net::tcp::OwnedReadHalf,
    mut to: tokio::net::tcp::OwnedWriteHalf,
    spec: &FaultSpec,
    draws: &Draws,
    started: Instant,
    jitter: Stream,
) {
    let (tx, mut rx) = mpsc::channel::<(Instant, Vec<u8>)>(1024);
    let reader = async move {
        let mut buffer = vec![0u8; 16 * 1024];
        let mut last_due = Instant::now();
        let mut index = 0u64;
        while let Ok(length) = from.read(&mut buffer).await {
            if length == 0 {
                break;
            }
            index += 1;
            let now = Instant::now();
            let mut due = (now + spec.delay_of(draws, jitter, index)).max(last_due);
            if let Some(end) = spec.outage_end(started, now) {
                due = due.max(end);
            }
            last_due = due;
            if tx.send((due, buffer[..length].to_vec())).await.is_err() {
                break;
            }
        }
    };
    let writer = async move {
        while let Some((due, bytes)) = rx.recv().await {
            tokio::time::sleep_until(due).await;
            if to.write_all(&bytes).await.is_err() {
                break;
            }
        }
        let _ = to.shutdown().await;
    };
    tokio::join!(reader, writer);
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Sends `count` numbered datagrams from a client through a UDP proxy with `spec`
    /// and `clock`, and returns the numbers the upstream receives, in arrival order.
    async fn through_udp_proxy(spec: FaultSpec, clock: FaultClock, count: u32) -> (Vec<u32>, ProxyCounts) {
        let upstream = UdpSocket::bind("127.0.0.1:0").await.expect("upstream");
        let listen = Arc::new(UdpSocket::bind("127.0.0.1:0").await.expect("listen"));
        let proxy_address = listen.local_addr().expect("address");
        let upstream_address = upstream.local_addr().expect("address");
        let (stop, stopped) = watch::channel(false);
        let proxy = tokio::spawn(async move { udp(listen, upstream_address, &spec, clock, stopped).await });
        let client = UdpSocket::bind("127.0.0.1:0").await.expect("client");
        // Paced, so that no socket buffer on the way overflows (that loss is not the proxy's).
        let sender = tokio::spawn(async move {
            for n in 0..count {
                client.send_to(&n.to_be_bytes(), proxy_address).await.expect("send");
                if n % 10 == 9 {
                    tokio::time::sleep(Duration::from_millis(1)).await;
                }
            }
        });
        let mut received = Vec::new();
        let mut buffer = [0u8; 16];
        while let Ok(Ok(length)) = tokio::time::timeout(Duration::from_millis(300), upstream.recv(&mut buffer)).await {
            assert_eq!(length, 4);
            received.push(u32::from_be_bytes(buffer[..4].try_into().expect("4 bytes")));
        }
        tokio::time::timeout(Duration::from_secs(5), sender)
            .await
            .expect("sent")
            .expect("joins");
        stop.send(true).expect("stop");
        let counts = tokio::time::timeout(Duration::from_secs(5), proxy)
            .await
            .expect("proxy stops")
            .expect("joins")
            .expect("no io error");
        (received, counts)
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn udp_jitter_delays_but_never_reorders() {
        let spec = FaultSpec {
            delay: Duration::from_millis(5),
            jitter: Duration::from_millis(10),
            seed: 7,
            ..FaultSpec::default()
        };
        let (received, counts) = through_udp_proxy(spec, FaultClock::armed_now(), 300).await;
        assert_eq!(received, (0..300).collect::<Vec<_>>());
        assert_eq!((counts.forwarded, counts.dropped), (300, 0));
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn udp_loss_waits_for_the_clock_and_then_drops_its_share() {
        let lossy = FaultSpec {
            loss: 0.3,
            seed: 11,
            ..FaultSpec::default()
        };
        let (received, counts) = through_udp_proxy(lossy.clone(), FaultClock::default(), 200).await;
        assert_eq!(received.len(), 200, "nothing is lost before the clock is armed");
        assert_eq!(counts.dropped, 0);
        let (received, counts) = through_udp_proxy(lossy, FaultClock::armed_now(), 1000).await;
        assert_eq!(received.len() as u64, counts.forwarded);
        // Binomial(1000, 0.3): mean 300, standard deviation 14.5.
        assert!((230..=370).contains(&counts.dropped), "dropped {}", counts.dropped);
        assert!(received.windows(2).all(|pair| pair[0] < pair[1]), "in order");
    }
}
