//! The Rust client of the zmpc service over Zenoh: a [`Client`] (one zenoh session in
//! client mode), a per-session [`SessionHandle`] that tracks seq as the Python client
//! does, and the lower-level [`Stepper`], [`CommandStream`] and [`SessionLink`] that an
//! edge loop drives with Measurements it builds itself.
//!
//! Every call waits at most the client's timeout ([`DEFAULT_TIMEOUT`] unless the
//! builder or [`Client::with_timeout`] says otherwise); [`SessionLink::exchange`] waits
//! until its deadline. A timeout is [`ClientError::Timeout`], kept apart from every
//! other failure: it is where an edge falls back.

use std::future::{Future, IntoFuture};
use std::path::PathBuf;
use std::pin::Pin;
use std::time::Duration;

use serde::de::DeserializeOwned;
use tokio::time::Instant;
use zenoh::Session;
use zenoh::handlers::FifoChannelHandler;
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::query::{ConsolidationMode, Querier, Reply};
use zenoh::sample::Sample;
use zmpc_proto::{
    Channel, Command, DecodeError, ErrorReply, IntoInputValues, KeyError, KeySpace, Measurement, ReferenceValue,
    SessionConfig, SessionInfo, SessionTune, decode_json, encode_json, limits::MAX_PAYLOAD_BYTES, validate_session_id,
};

/// How long a call waits for its reply unless told otherwise, as in the Python client.
pub const DEFAULT_TIMEOUT: Duration = Duration::from_secs(1);
/// The service's key prefix unless told otherwise.
pub const DEFAULT_PREFIX: &str = "zmpc";
/// The endpoint of a server's embedded router on this machine.
pub const DEFAULT_ENDPOINT: &str = "tcp/127.0.0.1:7447";
/// How long a client keeps trying to open its session, in ms.
pub const CONNECT_TIMEOUT_MS: u64 = 10_000;

/// How long [`Client::stream`] waits for a server to subscribe to the session's
/// Measurements before it hands the stream over anyway.
pub const SUBSCRIBER_WAIT: Duration = Duration::from_secs(1);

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

/// Turns on the low-latency transport mode ([`zmpc_proto::transport::LOW_LATENCY`]);
/// it takes effect on links whose other end (`zmpc-server --low-latency`) asks for it too.
pub fn set_low_latency(config: &mut zenoh::Config) -> Result<(), ClientError> {
    for (key, value) in zmpc_proto::transport::LOW_LATENCY {
        config.insert_json5(key, value).map_err(ClientError::zenoh)?;
    }
    Ok(())
}

/// How a [`Client`] connects: endpoints, an optional zenoh configuration file, the key
/// prefix, the timeout of every call and the transport mode.
#[derive(Debug, Clone)]
pub struct ClientBuilder {
    /// Zenoh endpoints of the server or a router; when empty, the file's, else
    /// [`DEFAULT_ENDPOINT`].
    endpoints: Vec<String>,
    /// A zenoh configuration file (credentials, TLS).
    zenoh_config_file: Option<PathBuf>,
    /// A zenoh configuration to start from, instead of a file or the defaults.
    base_config: Option<zenoh::Config>,
    /// The service's key prefix.
    prefix: String,
    /// How long each call waits for its reply.
    timeout: Duration,
    /// Zenoh's low-latency transport with QoS off.
    low_latency: bool,
}

impl Default for ClientBuilder {
    fn default() -> Self {
        Self {
            endpoints: Vec::new(),
            zenoh_config_file: None,
            base_config: None,
            prefix: DEFAULT_PREFIX.to_string(),
            timeout: DEFAULT_TIMEOUT,
            low_latency: false,
        }
    }
}

impl ClientBuilder {
    /// The zenoh endpoints to connect to (e.g. `tcp/127.0.0.1:7447`); they replace a
    /// configuration file's.
    #[must_use]
    pub fn endpoints<I, S>(mut self, endpoints: I) -> Self
    where
        I: IntoIterator<Item = S>,
        S: Into<String>,
    {
        self.endpoints = endpoints.into_iter().map(Into::into).collect();
        self
    }

    /// A zenoh configuration file (JSON5: credentials, TLS; see
    /// `deploy/agent-cart-1.json5`). Whatever it says, the session is a client with
    /// multicast scouting off.
    #[must_use]
    pub fn zenoh_config_file(mut self, path: impl Into<PathBuf>) -> Self {
        self.zenoh_config_file = Some(path.into());
        self
    }

    /// A zenoh configuration to start from (credentials or TLS set in code), instead of
    /// a file or the defaults; the same settings are then imposed on it.
    #[must_use]
    pub fn base_config(mut self, config: zenoh::Config) -> Self {
        self.base_config = Some(config);
        self
    }

    /// The service's key prefix (default `zmpc`).
    #[must_use]
    pub fn prefix(mut self, prefix: impl Into<String>) -> Self {
        self.prefix = prefix.into();
        self
    }

    /// How long each call waits for its reply (default [`DEFAULT_TIMEOUT`]).
    #[must_use]
    pub fn timeout(mut self, timeout: Duration) -> Self {
        self.timeout = timeout;
        self
    }

    /// Zenoh's low-latency transport with QoS off, in effect when the server runs with
    /// `--low-latency` too (docs/benchmarks-analysis.md says when it pays).
    #[must_use]
    pub fn low_latency(mut self, low_latency: bool) -> Self {
        self.low_latency = low_latency;
        self
    }

    /// The zenoh configuration [`ClientBuilder::connect`] opens: client mode, these
    /// endpoints, multicast scouting off, and [`CONNECT_TIMEOUT_MS`] of retrying the
    /// connection (zenoh's client default is 0: a lossy link or a server still starting
    /// would fail the first handshake).
    pub fn zenoh_config(&self) -> Result<zenoh::Config, ClientError> {
        let mut config = match (&self.base_config, &self.zenoh_config_file) {
            (Some(base), _) => base.clone(),
            (None, Some(path)) => zenoh::Config::from_file(path)
                .map_err(|error| ClientError::Zenoh(format!("zenoh config {}: {error}", path.display())))?,
            (None, None) => zenoh::Config::default(),
        };
        config.insert_json5("mode", "\"client\"").map_err(ClientError::zenoh)?;
        let has_own_endpoints = self.base_config.is_some() || self.zenoh_config_file.is_some();
        let endpoints = match (&self.endpoints[..], has_own_endpoints) {
            ([], true) => None,
            ([], false) => Some(vec![DEFAULT_ENDPOINT.to_string()]),
            (endpoints, _) => Some(endpoints.to_vec()),
        };
        if let Some(endpoints) = endpoints {
            let endpoints = serde_json::to_string(&endpoints).map_err(ClientError::zenoh)?;
            config
                .insert_json5("connect/endpoints", &endpoints)
                .map_err(ClientError::zenoh)?;
        }
        config
            .insert_json5("scouting/multicast/enabled", "false")
            .map_err(ClientError::zenoh)?;
        config
            .insert_json5("connect/timeout_ms", &CONNECT_TIMEOUT_MS.to_string())
            .map_err(ClientError::zenoh)?;
        if self.low_latency {
            set_low_latency(&mut config)?;
        }
        Ok(config)
    }

    /// Opens the zenoh session.
    pub async fn connect(self) -> Result<Client, ClientError> {
        let keys = KeySpace::new(&self.prefix)?;
        let zenoh = zenoh::open(self.zenoh_config()?).await.map_err(ClientError::zenoh)?;
        Ok(Client {
            zenoh,
            keys,
            timeout: self.timeout,
        })
    }
}

/// A connection to the service: one zenoh session in client mode.
///
/// Cloning is cheap and shares the session; [`Client::close`] closes it for every clone.
///
/// ```no_run
/// # async fn example() -> Result<(), zmpc_client::ClientError> {
/// use std::time::Duration;
/// use zmpc_client::Client;
/// use zmpc_proto::{Measurement, SessionConfig};
///
/// let client = Client::connect(["tcp/127.0.0.1:7447"]).await?;
/// let info = client.configure("cart-1", &SessionConfig::default()).await?;
/// println!("K_y = {}, spectral radius {:?}", info.gains.ky[0][0], info.spectral_radius);
///
/// // One step with a Measurement built by hand; a SessionHandle numbers them itself.
/// let measurement = Measurement::new(1, vec![0.0, 0.0, 0.02, 0.0], 1.0);
/// let command = client.step("cart-1", &measurement).await?;
/// println!("apply {} N", command.u[0]);
///
/// // Another timeout for some calls: a clone that shares the session.
/// let patient = client.with_timeout(Duration::from_secs(5));
/// let config = patient.get_config("cart-1").await?;
/// assert_eq!(config.np, 20);
/// client.close().await;
/// # Ok(()) }
/// ```
#[derive(Debug, Clone)]
pub struct Client {
    /// The zenoh session, in client mode.
    zenoh: Session,
    /// Key expressions under the service prefix.
    keys: KeySpace,
    /// How long each call waits for its reply.
    timeout: Duration,
}

impl Client {
    /// Connects in client mode to `endpoints` (e.g. `["tcp/127.0.0.1:7447"]`), with the
    /// prefix `zmpc` and the default timeout; [`Client::builder`] changes either.
    pub async fn connect<I, S>(endpoints: I) -> Result<Self, ClientError>
    where
        I: IntoIterator<Item = S>,
        S: Into<String>,
    {
        Self::builder().endpoints(endpoints).connect().await
    }

    /// A builder, for the prefix, the timeout, a zenoh configuration file or the
    /// low-latency transport.
    pub fn builder() -> ClientBuilder {
        ClientBuilder::default()
    }

    /// The zenoh session.
    pub fn zenoh(&self) -> &Session {
        &self.zenoh
    }

    /// The key space.
    pub fn keys(&self) -> &KeySpace {
        &self.keys
    }

    /// How long each call waits for its reply.
    pub fn timeout(&self) -> Duration {
        self.timeout
    }

    /// The same client (the same zenoh session) with another timeout.
    #[must_use]
    pub fn with_timeout(&self, timeout: Duration) -> Self {
        Self {
            timeout,
            ..self.clone()
        }
    }

    /// A handle on session `id` that numbers its Measurements (see [`SessionHandle`]).
    pub fn session(&self, id: &str) -> Result<SessionHandle, ClientError> {
        validate_session_id(id)?;
        Ok(SessionHandle {
            client: self.clone(),
            id: id.to_string(),
            last_seq: None,
            stepper: None,
            stream: None,
        })
    }

    /// Creates or replaces session `id`; returns its SessionInfo (gains, warnings).
    pub async fn configure(&self, id: &str, config: &SessionConfig) -> Result<SessionInfo, ClientError> {
        validate_session_id(id)?;
        self.query(self.keys.session(id, Channel::Config), Some(encode_json(config)))
            .await
    }

    /// Retunes session `id` between two steps: the weights, bounds or solver settings
    /// `tune` gives replace the session's, and the controller keeps its memory (x(k−1),
    /// u(k−1), the seq). Returns the new SessionInfo, with its gains recomputed.
    pub async fn tune(&self, id: &str, tune: &SessionTune) -> Result<SessionInfo, ClientError> {
        validate_session_id(id)?;
        self.query(self.keys.session(id, Channel::Tune), Some(encode_json(tune)))
            .await
    }

    /// The current configuration of session `id`, with all defaults filled in.
    pub async fn get_config(&self, id: &str) -> Result<SessionConfig, ClientError> {
        validate_session_id(id)?;
        self.query(self.keys.session(id, Channel::Config), None).await
    }

    /// One solve step by query, with a Measurement numbered by the caller.
    pub async fn step(&self, id: &str, measurement: &Measurement) -> Result<Command, ClientError> {
        validate_session_id(id)?;
        self.query(self.keys.session(id, Channel::Step), Some(encode_json(measurement)))
            .await
    }

    async fn query<T: DeserializeOwned>(&self, key: String, payload: Option<Vec<u8>>) -> Result<T, ClientError> {
        let mut get = self
            .zenoh
            .get(key)
            .consolidation(ConsolidationMode::None)
            .timeout(self.timeout);
        if let Some(payload) = payload {
            get = get.payload(payload);
        }
        let replies = get.await.map_err(ClientError::zenoh)?;
        let reply = tokio::time::timeout(self.timeout, replies.recv_async())
            .await
            .map_err(|_| ClientError::Timeout(self.timeout))?;
        decode_reply(reply.map_err(|_| ClientError::NoReply)?, self.timeout)
    }

    /// A handle for repeated step queries to one session (a declared querier), each
    /// waiting at most the client's timeout.
    pub async fn stepper(&self, id: &str) -> Result<Stepper, ClientError> {
        validate_session_id(id)?;
        let querier = self
            .zenoh
            .declare_querier(self.keys.session(id, Channel::Step))
            .consolidation(ConsolidationMode::None)
            .timeout(self.timeout)
            .await
            .map_err(ClientError::zenoh)?;
        Ok(Stepper {
            querier,
            timeout: self.timeout,
        })
    }

    /// The streaming path of session `id`: publish Measurements, receive Commands.
    pub async fn stream(&self, id: &str) -> Result<CommandStream, ClientError> {
        validate_session_id(id)?;
        // The subscriber first, so that no Command answering the first Measurement is missed.
        let subscriber = self
            .zenoh
            .declare_subscriber(self.keys.session(id, Channel::Command))
            .await
            .map_err(ClientError::zenoh)?;
        let publisher = self
            .zenoh
            // Not `express`, as in the Python client and for the server's Commands:
            // zenoh batches only under back-pressure (docs/benchmarks-analysis.md).
            .declare_publisher(self.keys.session(id, Channel::Measurement))
            .await
            .map_err(ClientError::zenoh)?;
        await_subscriber(&publisher, id).await?;
        Ok(CommandStream { publisher, subscriber })
    }

    /// Session `id`'s path to the server in `mode`.
    pub async fn link(&self, id: &str, mode: LinkMode) -> Result<SessionLink, ClientError> {
        Ok(match mode {
            LinkMode::Query => SessionLink::Query(self.stepper(id).await?),
            LinkMode::Stream => SessionLink::Stream(self.stream(id).await?),
        })
    }

    /// Closes the zenoh session (of every clone of this client).
    pub async fn close(self) {
        if let Err(error) = self.zenoh.close().await {
            tracing::warn!(%error, "closing the zenoh session failed");
        }
    }
}

/// Waits (at most [`SUBSCRIBER_WAIT`]) until zenoh knows of a subscriber to
/// `publisher`'s key: a publisher sends nothing while it knows of none, and the server
/// that answers a session subscribes to that session's Measurements alone, so the first
/// Measurements of a fresh stream would be dropped at the source until its zenoh has
/// heard of that subscriber. Past the wait (no server hosts the session, or none answers
/// it at the moment) it logs so and returns.
async fn await_subscriber(publisher: &Publisher<'static>, id: &str) -> Result<(), ClientError> {
    let listener = publisher.matching_listener().await.map_err(ClientError::zenoh)?;
    let matched = async {
        if publisher.matching_status().await.is_ok_and(|status| status.matching()) {
            return;
        }
        while let Ok(status) = listener.recv_async().await {
            if status.matching() {
                return;
            }
        }
    };
    if tokio::time::timeout(SUBSCRIBER_WAIT, matched).await.is_err() {
        tracing::warn!(
            session = id,
            "no server subscribes to the session's Measurements yet (is it configured?); streaming anyway"
        );
    }
    if let Err(error) = listener.undeclare().await {
        tracing::debug!(%error, "undeclaring a matching listener failed");
    }
    Ok(())
}

/// One MPC session on the server, as the Python client sees it: Measurements are
/// numbered for it (the last seq + 1, unless a seq is given), by query or on the stream
/// alike, and `configure` starts the numbering again.
///
/// ```no_run
/// # async fn example() -> Result<(), zmpc_client::ClientError> {
/// use zmpc_client::Client;
/// use zmpc_proto::SessionConfig;
///
/// let client = Client::connect(["tcp/127.0.0.1:7447"]).await?;
/// let mut cart = client.session("cart-1")?;
/// cart.configure(&SessionConfig::default()).await?;
///
/// // By query: seq 1, then seq 2 with the force the edge really applied.
/// let state = [0.0, 0.0, 0.02, 0.0];
/// let first = cart.step(&state, 1.0).await?;
/// let second = cart.step(&state, 1.0).u_applied(first.u[0].clamp(-5.0, 5.0)).await?;
/// assert_eq!((first.seq, second.seq), (1, 2));
///
/// // On the stream: seq 3, and the Command that answers it.
/// let seq = cart.send(&state, 1.0).await?;
/// let command = cart.recv().await?;
/// assert_eq!(command.seq, seq);
/// client.close().await;
/// # Ok(()) }
/// ```
#[derive(Debug)]
pub struct SessionHandle {
    /// The connection, shared with the client it came from.
    client: Client,
    /// The session id, already validated.
    id: String,
    /// The seq of the last Measurement sent, by query or on the stream.
    last_seq: Option<u64>,
    /// The step querier, declared at the first step.
    stepper: Option<Stepper>,
    /// The stream, declared at the first send.
    stream: Option<CommandStream>,
}

impl SessionHandle {
    /// The session id.
    pub fn id(&self) -> &str {
        &self.id
    }

    /// The seq of the last Measurement sent, if any since the handle was made or the
    /// session configured.
    pub fn last_seq(&self) -> Option<u64> {
        self.last_seq
    }

    /// Creates or replaces the session (see [`Client::configure`]); the next Measurement
    /// is seq 1 again, as the new controller accepts any seq.
    pub async fn configure(&mut self, config: &SessionConfig) -> Result<SessionInfo, ClientError> {
        let info = self.client.configure(&self.id, config).await?;
        self.last_seq = None;
        Ok(info)
    }

    /// Retunes the session (see [`Client::tune`]); the seq goes on, as the controller
    /// keeps its memory.
    pub async fn tune(&self, tune: &SessionTune) -> Result<SessionInfo, ClientError> {
        self.client.tune(&self.id, tune).await
    }

    /// The session's configuration, with all defaults filled in.
    pub async fn config(&self) -> Result<SessionConfig, ClientError> {
        self.client.get_config(&self.id).await
    }

    /// One solve step by query: the state x(k) and the reference (a set-point, or a
    /// preview of np values). Await it, after setting `u_applied`, `seq` or `t` if needed.
    pub fn step(&mut self, state: &[f64], reference: impl Into<ReferenceValue>) -> StepRequest<'_> {
        StepRequest {
            handle: self,
            draft: Draft::new(state, reference.into()),
        }
    }

    /// Publishes a Measurement on the stream; awaiting it gives its seq. The Command
    /// comes from [`SessionHandle::recv`].
    pub fn send(&mut self, state: &[f64], reference: impl Into<ReferenceValue>) -> SendRequest<'_> {
        SendRequest {
            handle: self,
            draft: Draft::new(state, reference.into()),
        }
    }

    /// The Command answering the last Measurement sent on the stream, waiting at most
    /// the client's timeout. Replies about other seqs are discarded, so a late command
    /// is never returned; an error reply is [`ClientError::Server`]. Before anything was
    /// sent on the stream there is nothing to wait for: [`ClientError::Timeout`] at once.
    pub async fn recv(&mut self) -> Result<Command, ClientError> {
        let timeout = self.client.timeout;
        let (Some(stream), Some(seq)) = (&self.stream, self.last_seq) else {
            return Err(ClientError::Timeout(timeout));
        };
        match stream.recv_for(seq, Instant::now() + timeout).await? {
            StreamReply::Command(command) => Ok(command),
            StreamReply::Error(error) => Err(ClientError::Server(error)),
        }
    }

    /// The Measurement of a draft, numbered: its own seq, else the last one + 1.
    fn number(&mut self, draft: Draft) -> Measurement {
        let seq = draft.seq.unwrap_or_else(|| self.last_seq.map_or(1, |last| last + 1));
        self.last_seq = Some(seq);
        let mut measurement = Measurement::new(seq, draft.state, draft.reference);
        measurement.u_applied = draft.u_applied;
        measurement.t = draft.t;
        measurement
    }
}

/// What a step or a send carries before it is numbered.
#[derive(Debug)]
struct Draft {
    /// x(k).
    state: Vec<f64>,
    /// r(k), or r(k+1..k+np).
    reference: ReferenceValue,
    /// The inputs applied over the last period, when they differ from the last Command.
    u_applied: Option<Vec<f64>>,
    /// A seq given by the caller instead of the next one.
    seq: Option<u64>,
    /// The edge's timestamp, in seconds.
    t: Option<f64>,
}

impl Draft {
    fn new(state: &[f64], reference: ReferenceValue) -> Self {
        Self {
            state: state.to_vec(),
            reference,
            u_applied: None,
            seq: None,
            t: None,
        }
    }
}

/// Sets the optional fields of a step or a send.
macro_rules! measurement_options {
    ($request:ident) => {
        impl $request<'_> {
            /// The inputs actually applied over the last period (the force in N for
            /// the cart), when they differ from the last Command (a fallback, a clipped
            /// force): a number for a single input, else one per input.
            pub fn u_applied(mut self, u_applied: impl IntoInputValues) -> Self {
                self.draft.u_applied = Some(u_applied.into_input_values());
                self
            }

            /// This seq instead of the last one + 1.
            pub fn seq(mut self, seq: u64) -> Self {
                self.draft.seq = Some(seq);
                self
            }

            /// The edge's timestamp of the sample, in seconds.
            pub fn t(mut self, t: f64) -> Self {
                self.draft.t = Some(t);
                self
            }
        }
    };
}

/// A step query of a [`SessionHandle`], sent when awaited.
#[derive(Debug)]
#[must_use = "a step is sent when awaited"]
pub struct StepRequest<'a> {
    /// The session, for its seq and querier.
    handle: &'a mut SessionHandle,
    /// The Measurement before numbering.
    draft: Draft,
}

/// A publication on a [`SessionHandle`]'s stream, sent when awaited.
#[derive(Debug)]
#[must_use = "a measurement is sent when awaited"]
pub struct SendRequest<'a> {
    /// The session, for its seq and stream.
    handle: &'a mut SessionHandle,
    /// The Measurement before numbering.
    draft: Draft,
}

measurement_options!(StepRequest);
measurement_options!(SendRequest);

impl<'a> IntoFuture for StepRequest<'a> {
    type Output = Result<Command, ClientError>;
    type IntoFuture = Pin<Box<dyn Future<Output = Self::Output> + Send + 'a>>;

    fn into_future(self) -> Self::IntoFuture {
        Box::pin(async move {
            let handle = self.handle;
            if handle.stepper.is_none() {
                handle.stepper = Some(handle.client.stepper(&handle.id).await?);
            }
            let measurement = handle.number(self.draft);
            match &handle.stepper {
                Some(stepper) => stepper.step(&measurement).await,
                None => Err(ClientError::NoReply),
            }
        })
    }
}

impl<'a> IntoFuture for SendRequest<'a> {
    type Output = Result<u64, ClientError>;
    type IntoFuture = Pin<Box<dyn Future<Output = Self::Output> + Send + 'a>>;

    fn into_future(self) -> Self::IntoFuture {
        Box::pin(async move {
            let handle = self.handle;
            if handle.stream.is_none() {
                handle.stream = Some(handle.client.stream(&handle.id).await?);
            }
            let measurement = handle.number(self.draft);
            match &handle.stream {
                Some(stream) => stream.send(&measurement).await.map(|()| measurement.seq),
                None => Err(ClientError::NoReply),
            }
        })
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
    /// One step; fails with `Timeout` when no Command arrives within the timeout.
    pub async fn step(&self, measurement: &Measurement) -> Result<Command, ClientError> {
        let replies = self
            .querier
            .get()
            .payload(encode_json(measurement))
            .await
            .map_err(ClientError::zenoh)?;
        let reply = tokio::time::timeout(self.timeout, replies.recv_async())
            .await
            .map_err(|_| ClientError::Timeout(self.timeout))?;
        decode_reply(reply.map_err(|_| ClientError::NoReply)?, self.timeout)
    }
}

/// How Measurements reach the server: `stream` or `query`, as on the command lines.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum LinkMode {
    /// Publish on `measurement`, receive on `command`.
    Stream,
    /// One `step` query per sample.
    Query,
}

impl LinkMode {
    /// The name used on the command line and in reports.
    pub fn as_str(self) -> &'static str {
        match self {
            LinkMode::Stream => "stream",
            LinkMode::Query => "query",
        }
    }
}

/// A name that is neither `stream` nor `query`.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown mode {0:?}: expected stream or query")]
pub struct UnknownLinkMode(String);

impl std::str::FromStr for LinkMode {
    type Err = UnknownLinkMode;

    fn from_str(name: &str) -> Result<Self, Self::Err> {
        [LinkMode::Stream, LinkMode::Query]
            .into_iter()
            .find(|mode| mode.as_str() == name)
            .ok_or_else(|| UnknownLinkMode(name.to_string()))
    }
}

impl std::fmt::Display for LinkMode {
    fn fmt(&self, formatter: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        formatter.write_str(self.as_str())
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
    /// Sends one Measurement and waits for its Command until `deadline`, whichever the
    /// mode; past it, [`ClientError::Timeout`].
    pub async fn exchange(&self, measurement: &Measurement, deadline: Instant) -> Result<Command, ClientError> {
        match self {
            SessionLink::Query(stepper) => {
                let waited = deadline.saturating_duration_since(Instant::now());
                tokio::time::timeout_at(deadline, stepper.step(measurement))
                    .await
                    .map_err(|_| ClientError::Timeout(waited))?
            }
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
            .put(encode_json(measurement))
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
    /// other seqs (late arrivals) are discarded: a late command is never applied.
    pub async fn recv_for(&self, seq: u64, deadline: Instant) -> Result<StreamReply, ClientError> {
        loop {
            let remaining = deadline.saturating_duration_since(Instant::now());
            let reply = self.recv(remaining).await?;
            match reply.seq() {
                Some(got) if got == seq => return Ok(reply),
                // An error without seq (undecodable, unknown session) answers the latest send.
                None => return Ok(reply),
                Some(_) => continue,
            }
        }
    }
}
