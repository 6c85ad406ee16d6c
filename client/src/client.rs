//! A Rust client of the zmpc service over Zenoh.
//!
//! ```no_run
//! # async fn example() -> Result<(), zmpc_client::client::ClientError> {
//! use std::time::Duration;
//! use zmpc_client::client::Client;
//! use zmpc_proto::{Measurement, ReferenceValue, SessionConfig};
//!
//! let client = Client::connect(&["tcp/127.0.0.1:7447".to_string()], "zmpc").await?;
//! let info = client.configure("cart-1", &SessionConfig::default(), Duration::from_secs(2)).await?;
//! let measurement = Measurement { seq: 1, t: None, state: vec![0.0; 4], reference: ReferenceValue::SetPoint(1.0), u_applied: None, lead: None };
//! let command = client.step("cart-1", &measurement, Duration::from_millis(50)).await?;
//! println!("apply {} N (K_y = {})", command.u, info.gains.ky);
//! client.close().await;
//! # Ok(()) }
//! ```

use std::path::Path;
use std::time::Duration;

use serde::de::DeserializeOwned;
use zenoh::Session;
use zenoh::handlers::FifoChannelHandler;
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::query::{ConsolidationMode, Querier, Reply};
use zenoh::sample::Sample;
use zmpc_proto::{
    Channel, Command, DecodeError, ErrorReply, KeyError, KeySpace, Measurement, SessionConfig, SessionInfo,
    decode_json, limits::MAX_PAYLOAD_BYTES, validate_session_id,
};

/// Why a client call failed. A timeout is kept apart from every other failure: it is
/// where an edge agent falls back.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// Zenoh failed (open, declare, send).
    #[error("zenoh: {0}")]
    Zenoh(String),
    /// No reply within the deadline.
    #[error("no reply within {0:?}")]
    Timeout(Duration),
    /// The query ended without any reply: no server answers this key.
    #[error("no server answered")]
    NoReply,
    /// The server refused the request.
    #[error("server error {}: {}", .0.error.code, .0.error.message)]
    Server(ErrorReply),
    /// The reply could not be decoded.
    #[error("undecodable reply: {0}")]
    Decode(#[from] DecodeError),
    /// The session id is malformed (checked before sending).
    #[error(transparent)]
    BadSessionId(#[from] KeyError),
}

impl ClientError {
    fn zenoh(error: impl std::fmt::Display) -> Self {
        ClientError::Zenoh(error.to_string())
    }
}

fn encode<T: serde::Serialize>(value: &T) -> Vec<u8> {
    serde_json::to_vec(value).unwrap_or_default()
}

/// The zenoh configuration of a client: client mode, these endpoints, no multicast
/// scouting.
pub fn client_config(endpoints: &[String]) -> Result<zenoh::Config, ClientError> {
    client_config_from(None, endpoints)
}

/// The zenoh configuration of a client from a zenoh configuration file (credentials,
/// TLS; see `deploy/agent-cart-1.json5`), or the defaults without one. Whatever the
/// file says, the session is a client with multicast scouting off that keeps trying to
/// connect for [`CONNECT_TIMEOUT_MS`]; `endpoints`, when not empty, replace the file's
/// `connect/endpoints`.
pub fn client_config_from(file: Option<&Path>, endpoints: &[String]) -> Result<zenoh::Config, ClientError> {
    let mut config = match file {
        Some(path) => zenoh::Config::from_file(path)
            .map_err(|error| ClientError::Zenoh(format!("zenoh config {}: {error}", path.display())))?,
        None => zenoh::Config::default(),
    };
    config.insert_json5("mode", "\"client\"").map_err(ClientError::zenoh)?;
    if !endpoints.is_empty() {
        let endpoints = serde_json::to_string(endpoints).map_err(ClientError::zenoh)?;
        config
            .insert_json5("connect/endpoints", &endpoints)
            .map_err(ClientError::zenoh)?;
    }
    config
        .insert_json5("scouting/multicast/enabled", "false")
        .map_err(ClientError::zenoh)?;
    // Keep trying to reach the router for a while rather than failing at the first lost
    // handshake (a lossy link, a server still starting); zenoh's client default is 0.
    config
        .insert_json5("connect/timeout_ms", &CONNECT_TIMEOUT_MS.to_string())
        .map_err(ClientError::zenoh)?;
    Ok(config)
}

/// Turns on the low-latency transport mode ([`zmpc_proto::transport::LOW_LATENCY`]);
/// it takes effect on links whose other end (`zmpc-server --low-latency`) asks for it too.
pub fn set_low_latency(config: &mut zenoh::Config) -> Result<(), ClientError> {
    for (key, value) in zmpc_proto::transport::LOW_LATENCY {
        config.insert_json5(key, value).map_err(ClientError::zenoh)?;
    }
    Ok(())
}

/// How long a client keeps trying to open its session, in ms.
pub const CONNECT_TIMEOUT_MS: u64 = 10_000;

/// A connection to the service.
#[derive(Debug)]
pub struct Client {
    /// The zenoh session, in client mode.
    session: Session,
    /// Key expressions under the service prefix.
    keys: KeySpace,
}

impl Client {
    /// Connects in client mode to `endpoints` (e.g. `tcp/127.0.0.1:7447`).
    pub async fn connect(endpoints: &[String], prefix: &str) -> Result<Self, ClientError> {
        Self::open(client_config(endpoints)?, prefix).await
    }

    /// Opens with a full zenoh configuration (credentials, TLS).
    pub async fn open(config: zenoh::Config, prefix: &str) -> Result<Self, ClientError> {
        let keys = KeySpace::new(prefix)?;
        let session = zenoh::open(config).await.map_err(ClientError::zenoh)?;
        Ok(Self { session, keys })
    }

    /// The zenoh session.
    pub fn session(&self) -> &Session {
        &self.session
    }

    /// The key space.
    pub fn keys(&self) -> &KeySpace {
        &self.keys
    }

    /// Creates or replaces session `id`; returns its SessionInfo (gains, warnings).
    pub async fn configure(
        &self,
        id: &str,
        config: &SessionConfig,
        timeout: Duration,
    ) -> Result<SessionInfo, ClientError> {
        validate_session_id(id)?;
        self.query(self.keys.session(id, Channel::Config), Some(encode(config)), timeout)
            .await
    }

    /// The current configuration of session `id`, with all defaults filled in.
    pub async fn get_config(&self, id: &str, timeout: Duration) -> Result<SessionConfig, ClientError> {
        validate_session_id(id)?;
        self.query(self.keys.session(id, Channel::Config), None, timeout).await
    }

    /// One solve step by query.
    pub async fn step(&self, id: &str, measurement: &Measurement, timeout: Duration) -> Result<Command, ClientError> {
        validate_session_id(id)?;
        self.query(self.keys.session(id, Channel::Step), Some(encode(measurement)), timeout)
            .await
    }

    async fn query<T: DeserializeOwned>(
        &self,
        key: String,
        payload: Option<Vec<u8>>,
        timeout: Duration,
    ) -> Result<T, ClientError> {
        let mut get = self
            .session
            .get(key)
            .consolidation(ConsolidationMode::None)
            .timeout(timeout);
        if let Some(payload) = payload {
            get = get.payload(payload);
        }
        let replies = get.await.map_err(ClientError::zenoh)?;
        let reply = tokio::time::timeout(timeout, replies.recv_async())
            .await
            .map_err(|_| ClientError::Timeout(timeout))?;
        decode_reply(reply.map_err(|_| ClientError::NoReply)?, timeout)
    }

    /// A handle for repeated step queries to one session (a declared querier).
    pub async fn stepper(&self, id: &str, timeout: Duration) -> Result<Stepper, ClientError> {
        validate_session_id(id)?;
        let querier = self
            .session
            .declare_querier(self.keys.session(id, Channel::Step))
            .consolidation(ConsolidationMode::None)
            .timeout(timeout)
            .await
            .map_err(ClientError::zenoh)?;
        Ok(Stepper { querier, timeout })
    }

    /// The streaming path of session `id`: publish Measurements, receive Commands.
    pub async fn stream(&self, id: &str) -> Result<CommandStream, ClientError> {
        validate_session_id(id)?;
        let subscriber = self
            .session
            .declare_subscriber(self.keys.session(id, Channel::Command))
            .await
            .map_err(ClientError::zenoh)?;
        let publisher = self
            .session
            // Not `express`: zenoh batches only under back-pressure (docs/benchmarks.md).
            .declare_publisher(self.keys.session(id, Channel::Measurement))
            .await
            .map_err(ClientError::zenoh)?;
        Ok(CommandStream { publisher, subscriber })
    }

    /// Closes the zenoh session.
    pub async fn close(self) {
        if let Err(error) = self.session.close().await {
            tracing::warn!(%error, "closing the zenoh session failed");
        }
    }
}

/// The error reply zenoh itself produces when a query times out. The server's own
/// error replies are always JSON objects, so this cannot be mistaken for one.
const ZENOH_TIMEOUT: &[u8] = b"Timeout";

fn decode_reply<T: DeserializeOwned>(reply: Reply, timeout: Duration) -> Result<T, ClientError> {
    match reply.result() {
        Ok(sample) => Ok(decode_json(&sample.payload().to_bytes(), MAX_PAYLOAD_BYTES)?),
        Err(error) => {
            let payload = error.payload().to_bytes();
            if payload.as_ref() == ZENOH_TIMEOUT {
                return Err(ClientError::Timeout(timeout));
            }
            Err(ClientError::Server(decode_json(&payload, MAX_PAYLOAD_BYTES)?))
        }
    }
}

/// Repeated step queries to one session through a declared querier.
#[derive(Debug)]
pub struct Stepper {
    /// The querier on `P/session/{id}/step`.
    querier: Querier<'static>,
    /// The deadline of each step.
    timeout: Duration,
}

impl Stepper {
    /// One step; fails with `Timeout` when no Command arrives within the deadline.
    pub async fn step(&self, measurement: &Measurement) -> Result<Command, ClientError> {
        let replies = self
            .querier
            .get()
            .payload(encode(measurement))
            .await
            .map_err(ClientError::zenoh)?;
        let reply = tokio::time::timeout(self.timeout, replies.recv_async())
            .await
            .map_err(|_| ClientError::Timeout(self.timeout))?;
        decode_reply(reply.map_err(|_| ClientError::NoReply)?, self.timeout)
    }
}

/// One session's path to the server: a step query per sample, or the stream.
#[derive(Debug)]
pub enum SessionLink {
    /// `step` queries through a declared querier.
    Query(Stepper),
    /// Measurements published, Commands received.
    Stream(CommandStream),
}

impl SessionLink {
    /// Sends one Measurement and waits for its Command until `deadline`.
    pub async fn exchange(
        &self,
        measurement: &Measurement,
        deadline: tokio::time::Instant,
    ) -> Result<Command, ClientError> {
        match self {
            SessionLink::Query(stepper) => stepper.step(measurement).await,
            SessionLink::Stream(stream) => {
                stream.send(measurement).await?;
                match stream.recv_for(measurement.seq, deadline).await? {
                    StreamReply::Command(command) => Ok(command),
                    StreamReply::Error(error) => Err(ClientError::Server(error)),
                }
            }
        }
    }
}

/// The streaming path of one session.
#[derive(Debug)]
pub struct CommandStream {
    /// Publishes on `P/session/{id}/measurement`.
    publisher: Publisher<'static>,
    /// Receives from `P/session/{id}/command`.
    subscriber: Subscriber<FifoChannelHandler<Sample>>,
}

/// What arrives on a session's command key.
#[derive(Debug, Clone, PartialEq)]
pub enum StreamReply {
    /// A Command.
    Command(Command),
    /// An error about one Measurement.
    Error(ErrorReply),
}

impl StreamReply {
    /// The seq the reply is about, if known.
    pub fn seq(&self) -> Option<u64> {
        match self {
            StreamReply::Command(command) => Some(command.seq),
            StreamReply::Error(error) => error.seq,
        }
    }
}

impl CommandStream {
    /// Publishes a Measurement.
    pub async fn send(&self, measurement: &Measurement) -> Result<(), ClientError> {
        self.publisher
            .put(encode(measurement))
            .await
            .map_err(ClientError::zenoh)
    }

    /// The next reply on the command key, waiting at most `timeout`.
    pub async fn recv(&self, timeout: Duration) -> Result<StreamReply, ClientError> {
        let sample = tokio::time::timeout(timeout, self.subscriber.recv_async())
            .await
            .map_err(|_| ClientError::Timeout(timeout))?
            .map_err(ClientError::zenoh)?;
        let bytes = sample.payload().to_bytes();
        match decode_json::<Command>(&bytes, MAX_PAYLOAD_BYTES) {
            Ok(command) => Ok(StreamReply::Command(command)),
            Err(command_error) => match decode_json::<ErrorReply>(&bytes, MAX_PAYLOAD_BYTES) {
                Ok(error) => Ok(StreamReply::Error(error)),
                Err(_) => Err(ClientError::Decode(command_error)),
            },
        }
    }

    /// Receives until the reply about `seq` arrives or `deadline` passes. Replies about
    /// older seqs (late arrivals) are discarded: a late command is never applied.
    pub async fn recv_for(&self, seq: u64, deadline: tokio::time::Instant) -> Result<StreamReply, ClientError> {
        loop {
            let remaining = deadline.saturating_duration_since(tokio::time::Instant::now());
            let reply = self.recv(remaining).await?;
            match reply.seq() {
                Some(got) if got == seq => return Ok(reply),
                Some(got) if got < seq => continue,
                // An error without seq (undecodable, unknown session) answers the latest send.
                None => return Ok(reply),
                Some(_) => continue,
            }
        }
    }
}
