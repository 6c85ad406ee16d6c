//! Zenoh transport settings that both ends of a link must share.

/// The opt-in low-latency mode, as zenoh configuration `(key, JSON5 value)` pairs.
///
/// Zenoh's low-latency unicast transport writes each message to the socket from the
/// thread that sends it, instead of queueing it for the transmit thread: one thread
/// wake-up less per message on each side. It requires QoS (priorities) to be off. Both
/// ends of a link negotiate it when the link opens; if only one asks, the link quietly
/// uses the ordinary transport, so a server in this mode still serves other clients.
/// The price: no priorities, no batching of many small messages into one write, and a
/// sender blocks on its socket write. See `docs/benchmarks-analysis.md`.
pub const LOW_LATENCY: [(&str, &str); 2] = [
    ("transport/unicast/lowlatency", "true"),
    ("transport/unicast/qos/enabled", "false"),
];
