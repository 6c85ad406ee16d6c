//! A userspace fault-injecting proxy between an agent and the server (this machine has
//! no netem). Run the zenoh link over `udp/` through it for real datagram loss, over
//! `tcp/` for stalls and connection resets.
//!
//! - UDP: each datagram, in each direction, is dropped with probability `loss`, or
//!   delayed by `delay` plus jitter uniform in [−jitter/2, jitter/2] (so datagrams can
//!   reorder); during an outage every datagram is dropped.
//! - TCP: bytes are delayed by `delay` plus jitter, kept in order; during an outage they
//!   are held (a stall) and flow on after it; at each reset time every connection is
//!   closed with a TCP reset.
//!
//! Loss, jitter and the draws are seeded ([`super::rng`]): datagram n of a direction meets
//! the same fate in every run with the same seed.

use std::collections::HashMap;
use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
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
    /// Counts one datagram's fate and passes it on.
    fn count(&self, due: Option<Instant>) -> Option<Instant> {
        let counter = if due.is_some() { &self.forwarded } else { &self.dropped };
        counter.fetch_add(1, Ordering::Relaxed);
        due
    }
}

/// Forwards UDP datagrams between clients of `listen` and `upstream` until `shutdown`
/// turns true.
pub async fn udp(
    listen: Arc<UdpSocket>,
    upstream: SocketAddr,
    spec: &FaultSpec,
    mut shutdown: watch::Receiver<bool>,
) -> std::io::Result<ProxyCounts> {
    let started = Instant::now();
    let draws = Draws::new(spec.seed);
    let tally = Arc::new(Tally::default());
    let mut clients: HashMap<SocketAddr, Arc<UdpSocket>> = HashMap::new();
    let mut buffer = vec![0u8; MAX_DATAGRAM];
    let mut uplink_index = 0u64;
    let downlink_index = Arc::new(AtomicU64::new(0));
    loop {
        tokio::select! {
            _ = shutdown.changed() => break,
            received = listen.recv_from(&mut buffer) => {
                let (length, client) = received?;
                let socket = match clients.get(&client) {
                    Some(socket) => Arc::clone(socket),
                    None if clients.len() < MAX_UDP_CLIENTS => {
                        let socket = Arc::new(UdpSocket::bind("127.0.0.1:0").await?);
                        socket.connect(upstream).await?;
                        clients.insert(client, Arc::clone(&socket));
                        let downlink = Downlink {
                            upstream: Arc::clone(&socket),
                            listen: Arc::clone(&listen),
                            client,
                            spec: spec.clone(),
                            started,
                            index: Arc::clone(&downlink_index),
                            tally: Arc::clone(&tally),
                        };
                        tokio::spawn(downlink.pump(shutdown.clone()));
                        socket
                    }
                    None => continue,
                };
                uplink_index += 1;
                let verdict = fate(spec, &draws, started, Stream::UplinkLoss, Stream::UplinkJitter, uplink_index);
                if let Some(due) = tally.count(verdict) {
                    let datagram = buffer[..length].to_vec();
                    tokio::spawn(async move {
                        tokio::time::sleep_until(due).await;
                        let _ = socket.send(&datagram).await;
                    });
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

/// When a message is due, or `None` if it is lost.
fn fate(
    spec: &FaultSpec,
    draws: &Draws,
    started: Instant,
    loss: Stream,
    jitter: Stream,
    index: u64,
) -> Option<Instant> {
    let now = Instant::now();
    if spec.outage_end(started, now).is_some() || draws.uniform(loss, index) < spec.loss {
        return None;
    }
    Some(now + spec.delay_of(draws, jitter, index))
}

/// The server-to-client direction of one UDP client.
#[derive(Debug)]
struct Downlink {
    upstream: Arc<UdpSocket>,
    listen: Arc<UdpSocket>,
    client: SocketAddr,
    spec: FaultSpec,
    started: Instant,
    /// Datagrams of every client's downlink so far (the draw index).
    index: Arc<AtomicU64>,
    tally: Arc<Tally>,
}

impl Downlink {
    /// Forwards the server's datagrams to the client until `shutdown` changes.
    async fn pump(self, mut shutdown: watch::Receiver<bool>) {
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
                self.started,
                Stream::DownlinkLoss,
                Stream::DownlinkJitter,
                n,
            );
            if let Some(due) = self.tally.count(verdict) {
                let datagram = buffer[..length].to_vec();
                let (listen, client) = (Arc::clone(&self.listen), self.client);
                tokio::spawn(async move {
                    tokio::time::sleep_until(due).await;
                    let _ = listen.send_to(&datagram, client).await;
                });
            }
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
