//! The network model of the fault study: what happens to each message between the
//! agent and the server.
//!
//! - Delay: half the added round trip each way, plus a fixed base (loopback and
//!   processing), plus jitter uniform in [−w/2, w/2] with w = `jitter_fraction` of the
//!   one-way delay. Jitter can reorder messages, as on a real link.
//! - Loss: each message independently, in each direction, with probability `loss`.
//! - Link outages: every message sent while one lasts is lost, in both directions.
//! - A server outage: the server is down (a crash); on restart it has its config but has
//!   forgotten its controller's memory and the last seq, as the real server does when
//!   it restores a session from its database.

use super::rng::{Draws, Stream};

/// The one-way base latency of the link without faults, in seconds (loopback plus the
/// server's solve, as measured at the control rate on this machine).
pub const BASE_ONE_WAY: f64 = 0.000_15;

/// A class of outage.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum OutageClass {
    /// No outage.
    None,
    /// `count` link outages of `duration` seconds each, at random times.
    Link {
        /// Length of each, in seconds.
        duration: f64,
        /// How many per run.
        count: usize,
    },
    /// One server crash of `duration` seconds at a random time.
    Server {
        /// Time until the server answers again, in seconds.
        duration: f64,
    },
}

/// The faults of one cell of the matrix.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Conditions {
    /// Added round-trip time, in seconds.
    pub round_trip: f64,
    /// Jitter width as a fraction of the one-way delay.
    pub jitter_fraction: f64,
    /// Loss probability of each message in each direction, in [0, 1].
    pub loss: f64,
    /// The outages.
    pub outage: OutageClass,
}

/// One interval of an outage.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Outage {
    /// Start, in seconds.
    pub start: f64,
    /// End, in seconds.
    pub end: f64,
    /// A server crash rather than a link outage.
    pub server: bool,
}

/// The modelled network of one seeded run.
#[derive(Debug, Clone)]
pub struct NetworkModel {
    conditions: Conditions,
    draws: Draws,
    outages: Vec<Outage>,
}

impl NetworkModel {
    /// The network of run `draws`, with outages drawn uniformly in [`from`, `until` − duration].
    pub fn new(conditions: Conditions, draws: Draws, from: f64, until: f64) -> Self {
        let place = |index: u64, duration: f64| {
            let start = from + draws.uniform(Stream::Outage, index) * (until - duration - from).max(0.0);
            (start, start + duration)
        };
        let outages = match conditions.outage {
            OutageClass::None => Vec::new(),
            OutageClass::Link { duration, count } => (0..count as u64)
                .map(|i| {
                    let (start, end) = place(i, duration);
                    Outage {
                        start,
                        end,
                        server: false,
                    }
                })
                .collect(),
            OutageClass::Server { duration } => {
                let (start, end) = place(0, duration);
                vec![Outage {
                    start,
                    end,
                    server: true,
                }]
            }
        };
        Self {
            conditions,
            draws,
            outages,
        }
    }

    /// The outages of this run.
    pub fn outages(&self) -> &[Outage] {
        &self.outages
    }

    /// When the Measurement sent at `sent` for sample `k` reaches the server, or `None`
    /// if it is lost.
    pub fn uplink(&self, k: u64, sent: f64) -> Option<f64> {
        self.transit(k, sent, Stream::UplinkLoss, Stream::UplinkJitter)
    }

    /// When the Command answering sample `k`'s Measurement, sent at `sent`, reaches the
    /// agent, or `None` if it is lost.
    pub fn downlink(&self, k: u64, sent: f64) -> Option<f64> {
        self.transit(k, sent, Stream::DownlinkLoss, Stream::DownlinkJitter)
    }

    /// The server crash that `t` falls in, if any.
    pub fn server_down(&self, t: f64) -> Option<&Outage> {
        self.outages
            .iter()
            .find(|outage| outage.server && outage.start <= t && t < outage.end)
    }

    fn transit(&self, k: u64, sent: f64, loss: Stream, jitter: Stream) -> Option<f64> {
        let link_down = self
            .outages
            .iter()
            .any(|outage| !outage.server && outage.start <= sent && sent < outage.end);
        if link_down || self.draws.uniform(loss, k) < self.conditions.loss {
            return None;
        }
        let one_way = 0.5 * self.conditions.round_trip;
        let width = self.conditions.jitter_fraction * one_way;
        Some(sent + BASE_ONE_WAY + one_way + width * (self.draws.uniform(jitter, k) - 0.5))
    }
}
