//! Server configuration: clap flags (in the style of the zenoh examples) and the
//! environment, validated into one [`ServerConfig`].

use std::net::SocketAddr;
use std::path::PathBuf;

use zmpc_proto::KeySpace;

use crate::limits::{
    DEFAULT_MAX_SESSIONS, DEFAULT_SESSION_MEMORY_MIB, DEFAULT_STEP_BURST, DEFAULT_STEP_RATE_FACTOR, Limits,
};
use crate::recorder::{DEFAULT_RECORDING_SECONDS, MAX_RECORDING_SECONDS};

/// The zenoh mode of the server's session.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ZenohMode {
    /// An embedded router: clients connect to it directly (the default).
    Router,
    /// A peer.
    Peer,
    /// A client of existing routers (use `--connect`).
    Client,
}

impl ZenohMode {
    fn as_str(self) -> &'static str {
        match self {
            ZenohMode::Router => "router",
            ZenohMode::Peer => "peer",
            ZenohMode::Client => "client",
        }
    }
}

/// Raw command-line arguments of `zmpc-server`.
#[derive(Debug, Clone, clap::Parser)]
#[command(
    name = "zmpc-server",
    version,
    about = "MPC sessions as a service over Zenoh, with an HTTP admin API"
)]
pub struct ServerArgs {
    /// Zenoh endpoint to listen on (repeatable). Default: tcp/127.0.0.1:7447 in router
    /// and peer mode, unless a --zenoh-config file sets listen endpoints; nothing in
    /// client mode.
    #[arg(long = "listen", value_name = "ENDPOINT")]
    pub listen: Vec<String>,
    /// Zenoh endpoint to connect to, e.g. an existing zenohd router (repeatable).
    #[arg(long = "connect", value_name = "ENDPOINT")]
    pub connect: Vec<String>,
    /// Zenoh mode. Default: router (an embedded router).
    #[arg(long, value_enum)]
    pub mode: Option<ZenohMode>,
    /// A full zenoh configuration file (JSON5): TLS, access control, authentication.
    /// Flags given on the command line override it.
    #[arg(long = "zenoh-config", value_name = "FILE")]
    pub zenoh_config: Option<PathBuf>,
    /// One zenoh configuration value, as zenohd's --cfg: `KEY:VALUE` with VALUE in
    /// JSON5, e.g. `transport/auth/usrpwd/dictionary_file:"/etc/zmpc/users.txt"`
    /// (repeatable). Applied over the file, under the other flags.
    #[arg(long = "zenoh-cfg", value_name = "KEY:VALUE")]
    pub zenoh_cfg: Vec<String>,
    /// Opt-in low-latency mode: zenoh's low-latency transport with QoS off, on every
    /// link whose other end asks for it too (`zmpc-agent --low-latency`); other links
    /// stay ordinary. Trades priorities and batching for one thread wake-up less per
    /// message (docs/benchmarks-analysis.md).
    #[arg(long = "low-latency")]
    pub low_latency: bool,
    /// Key prefix of the service.
    #[arg(long, default_value = "zmpc")]
    pub prefix: String,
    /// Address of the HTTP admin API.
    #[arg(long, default_value = "127.0.0.1:8080")]
    pub http: String,
    /// Directory of the session database.
    #[arg(long = "data-dir", default_value = "./zmpc-data")]
    pub data_dir: PathBuf,
    /// File holding the admin token for the HTTP API (else $ZMPC_ADMIN_TOKEN).
    #[arg(long = "admin-token-file", value_name = "FILE")]
    pub admin_token_file: Option<PathBuf>,
    /// Most sessions this server hosts; a config for one more is refused with
    /// `quota_exceeded`.
    #[arg(long = "max-sessions", value_name = "N", default_value_t = DEFAULT_MAX_SESSIONS)]
    pub max_sessions: usize,
    /// Memory, in MiB, that all sessions together may hold by their estimate (the QP
    /// matrices dominate: about 10 MiB for the largest session accepted); a config that
    /// would exceed it is refused with `quota_exceeded`.
    #[arg(long = "session-memory-mib", value_name = "MIB", default_value_t = DEFAULT_SESSION_MEMORY_MIB)]
    pub session_memory_mib: usize,
    /// A session may step at most F/ts times per second on average (ts its sample
    /// period); faster steps are refused with `rate_limited`. 0 lifts the limit, for
    /// runs that step faster than real time on purpose.
    #[arg(long = "step-rate-factor", value_name = "F", default_value_t = DEFAULT_STEP_RATE_FACTOR)]
    pub step_rate_factor: f64,
    /// Steps a session may take back to back beyond its average rate.
    #[arg(long = "step-burst", value_name = "N", default_value_t = DEFAULT_STEP_BURST)]
    pub step_burst: u32,
    /// Seconds of each session's last samples kept for the dashboard and
    /// `GET /api/v1/sessions/{id}/recording` (at most 16 MiB a session, counted in
    /// --session-memory-mib); 0 records nothing.
    #[arg(long = "recording-seconds", value_name = "S", default_value_t = DEFAULT_RECORDING_SECONDS)]
    pub recording_seconds: f64,
    /// Run the demo: this server plus an edge agent running the paper's constrained
    /// scenario against it over Zenoh TCP, then stop.
    #[cfg(feature = "demo")]
    #[arg(long)]
    pub demo: bool,
    /// With --demo: where the trajectory CSV and the figures go.
    #[cfg(feature = "demo")]
    #[arg(long = "demo-out", default_value = "./zmpc-demo")]
    pub demo_out: PathBuf,
}

/// Why the configuration is refused.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// A flag has an unusable value.
    #[error("--{flag}: {reason}")]
    Flag {
        /// The flag, without dashes.
        flag: &'static str,
        /// What is wrong.
        reason: String,
    },
}

/// The validated server configuration.
#[derive(Debug, Clone)]
pub struct ServerConfig {
    /// Zenoh endpoints to listen on; empty means the file's or none.
    pub listen: Vec<String>,
    /// Zenoh endpoints to connect to.
    pub connect: Vec<String>,
    /// Zenoh mode, if given.
    pub mode: Option<ZenohMode>,
    /// A zenoh configuration file, if given.
    pub zenoh_config: Option<PathBuf>,
    /// `--zenoh-cfg` values: (key, JSON5 value), in order.
    pub zenoh_cfg: Vec<(String, String)>,
    /// The low-latency transport mode.
    pub low_latency: bool,
    /// Key expressions under the prefix.
    pub keys: KeySpace,
    /// HTTP listen address.
    pub http: SocketAddr,
    /// Data directory.
    pub data_dir: PathBuf,
    /// The admin token, if any. Never logged.
    pub admin_token: Option<String>,
    /// What the sessions may use.
    pub limits: Limits,
}

/// The default zenoh listen endpoint of the embedded router.
pub const DEFAULT_LISTEN: &str = "tcp/127.0.0.1:7447";

impl ServerConfig {
    /// Validates raw arguments; `env_token` is the value of `ZMPC_ADMIN_TOKEN`.
    pub fn from_args(args: &ServerArgs, env_token: Option<String>) -> Result<Self, ConfigError> {
        let keys = KeySpace::new(&args.prefix).map_err(|error| ConfigError::Flag {
            flag: "prefix",
            reason: error.to_string(),
        })?;
        let http: SocketAddr = args.http.parse().map_err(|error| ConfigError::Flag {
            flag: "http",
            reason: format!("{:?} is not an address like 127.0.0.1:8080: {error}", args.http),
        })?;
        let admin_token = match &args.admin_token_file {
            Some(path) => {
                let text = std::fs::read_to_string(path).map_err(|error| ConfigError::Flag {
                    flag: "admin-token-file",
                    reason: format!("cannot read {}: {error}", path.display()),
                })?;
                Some(text.trim().to_string())
            }
            None => env_token.map(|token| token.trim().to_string()),
        };
        if admin_token.as_deref() == Some("") {
            return Err(ConfigError::Flag {
                flag: "admin-token-file",
                reason: "the admin token is empty".to_string(),
            });
        }
        if !http.ip().is_loopback() && admin_token.is_none() {
            return Err(ConfigError::Flag {
                flag: "http",
                reason: format!(
                    "refusing to serve the admin API on the non-loopback address {http} without an admin token: \
                     set ZMPC_ADMIN_TOKEN or --admin-token-file, or listen on 127.0.0.1"
                ),
            });
        }
        let zenoh_cfg = parse_zenoh_cfg(&args.zenoh_cfg)?;
        let limits = limits_of(args)?;
        // An embedded router or a peer listens on loopback by default; a client of
        // existing routers listens on nothing unless told to, so that several client
        // servers share a host.
        let listen = if args.listen.is_empty() && args.zenoh_config.is_none() && args.mode != Some(ZenohMode::Client) {
            vec![DEFAULT_LISTEN.to_string()]
        } else {
            args.listen.clone()
        };
        Ok(Self {
            listen,
            connect: args.connect.clone(),
            mode: args.mode,
            zenoh_config: args.zenoh_config.clone(),
            zenoh_cfg,
            low_latency: args.low_latency,
            keys,
            http,
            data_dir: args.data_dir.clone(),
            admin_token,
            limits,
        })
    }

    /// The zenoh configuration: the file if given, else defaults, with multicast
    /// scouting off, then the `--zenoh-cfg` values, then the other flags on top.
    pub fn zenoh_config(&self) -> zenoh::Result<zenoh::Config> {
        let mut config = match &self.zenoh_config {
            Some(path) => zenoh::Config::from_file(path)?,
            None => {
                let mut config = zenoh::Config::default();
                config.insert_json5("scouting/multicast/enabled", "false")?;
                config.insert_json5("mode", "\"router\"")?;
                config
            }
        };
        for (key, value) in &self.zenoh_cfg {
            config.insert_json5(key, value)?;
        }
        if self.low_latency {
            for (key, value) in zmpc_proto::transport::LOW_LATENCY {
                config.insert_json5(key, value)?;
            }
        }
        if let Some(mode) = self.mode {
            config.insert_json5("mode", &format!("\"{}\"", mode.as_str()))?;
        }
        if !self.listen.is_empty() || (self.mode == Some(ZenohMode::Client) && self.zenoh_config.is_none()) {
            config.insert_json5("listen/endpoints", &serde_json::to_string(&self.listen)?)?;
        }
        if !self.connect.is_empty() {
            config.insert_json5("connect/endpoints", &serde_json::to_string(&self.connect)?)?;
        }
        Ok(config)
    }
}

/// `--zenoh-cfg` values as (key, JSON5 value) pairs, in order.
pub fn parse_zenoh_cfg(entries: &[String]) -> Result<Vec<(String, String)>, ConfigError> {
    entries
        .iter()
        .map(|entry| match entry.split_once(':') {
            Some((key, value)) if !key.trim().is_empty() => Ok((key.trim().to_string(), value.to_string())),
            _ => Err(ConfigError::Flag {
                flag: "zenoh-cfg",
                reason: format!("expected KEY:VALUE (VALUE in JSON5), got {entry:?}"),
            }),
        })
        .collect()
}

/// The limits the flags set.
fn limits_of(args: &ServerArgs) -> Result<Limits, ConfigError> {
    if args.max_sessions == 0 {
        return Err(ConfigError::Flag {
            flag: "max-sessions",
            reason: "must be at least 1".to_string(),
        });
    }
    let session_memory_bytes = args
        .session_memory_mib
        .checked_mul(1 << 20)
        .filter(|bytes| *bytes > 0)
        .ok_or_else(|| ConfigError::Flag {
            flag: "session-memory-mib",
            reason: format!("{} MiB is not a usable budget", args.session_memory_mib),
        })?;
    let factor = args.step_rate_factor;
    if !factor.is_finite() || factor < 0.0 {
        return Err(ConfigError::Flag {
            flag: "step-rate-factor",
            reason: format!("{factor} is not a finite factor ≥ 0 (0 lifts the limit)"),
        });
    }
    let seconds = args.recording_seconds;
    if !seconds.is_finite() || !(0.0..=MAX_RECORDING_SECONDS).contains(&seconds) {
        return Err(ConfigError::Flag {
            flag: "recording-seconds",
            reason: format!("{seconds} is not a span in [0, {MAX_RECORDING_SECONDS}] s"),
        });
    }
    Ok(Limits {
        max_sessions: args.max_sessions,
        session_memory_bytes,
        step_rate_factor: (factor > 0.0).then_some(factor),
        step_burst: args.step_burst,
        recording_seconds: seconds,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    fn args(extra: &[&str]) -> ServerArgs {
        ServerArgs::parse_from(std::iter::once("zmpc-server").chain(extra.iter().copied()))
    }

    #[test]
    fn defaults_are_an_embedded_router_on_loopback() {
        let config = ServerConfig::from_args(&args(&[]), None).expect("valid");
        assert_eq!(config.listen, vec![DEFAULT_LISTEN.to_string()]);
        assert_eq!(config.http.to_string(), "127.0.0.1:8080");
        assert_eq!(config.keys.prefix(), "zmpc");
        assert!(config.admin_token.is_none());
        assert_eq!(config.limits, Limits::default());
        let zenoh = config.zenoh_config().expect("zenoh config");
        let text = format!("{zenoh}");
        assert!(text.contains("router"));
    }

    #[test]
    fn a_client_mode_server_listens_on_nothing_unless_told() {
        let config =
            ServerConfig::from_args(&args(&["--mode", "client", "--connect", "tcp/127.0.0.1:1"]), None).expect("valid");
        assert!(config.listen.is_empty());
        let zenoh = config.zenoh_config().expect("zenoh config");
        assert_eq!(zenoh.get_json("listen/endpoints").expect("set"), "[]");
        let told =
            ServerConfig::from_args(&args(&["--mode", "client", "--listen", "tcp/127.0.0.1:2"]), None).expect("valid");
        assert_eq!(told.listen, vec!["tcp/127.0.0.1:2".to_string()]);
    }

    #[test]
    fn a_public_http_address_needs_a_token() {
        let error = ServerConfig::from_args(&args(&["--http", "0.0.0.0:8080"]), None).expect_err("no token");
        assert!(error.to_string().contains("ZMPC_ADMIN_TOKEN"));
        let config =
            ServerConfig::from_args(&args(&["--http", "0.0.0.0:8080"]), Some("s3cret\n".into())).expect("token");
        assert_eq!(config.admin_token.as_deref(), Some("s3cret"));
    }

    #[test]
    fn zenoh_cfg_values_go_over_the_file_and_under_the_flags() {
        let config = ServerConfig::from_args(
            &args(&[
                "--zenoh-config",
                concat!(env!("CARGO_MANIFEST_DIR"), "/../deploy/zenoh-router.json5"),
                "--zenoh-cfg",
                "listen/endpoints:[\"tcp/127.0.0.1:1\"]",
                "--zenoh-cfg",
                "transport/auth/usrpwd/dictionary_file:\"/tmp/users.txt\"",
                "--listen",
                "tcp/127.0.0.1:2",
            ]),
            None,
        )
        .expect("valid");
        let zenoh = config.zenoh_config().expect("zenoh config");
        assert_eq!(
            zenoh.get_json("transport/auth/usrpwd/dictionary_file").expect("set"),
            "\"/tmp/users.txt\""
        );
        assert_eq!(
            zenoh.get_json("listen/endpoints").expect("set"),
            "[\"tcp/127.0.0.1:2\"]"
        );
        let bad = ServerConfig::from_args(&args(&["--zenoh-cfg", "a/b:not json"]), None).expect("parsed");
        assert!(bad.zenoh_config().is_err());
    }

    #[test]
    fn low_latency_sets_zenoh_low_latency_transport_without_qos() {
        let config = ServerConfig::from_args(&args(&["--low-latency"]), None).expect("valid");
        let zenoh = config.zenoh_config().expect("zenoh config");
        assert_eq!(zenoh.get_json("transport/unicast/lowlatency").expect("set"), "true");
        assert_eq!(zenoh.get_json("transport/unicast/qos/enabled").expect("set"), "false");
        let ordinary = ServerConfig::from_args(&args(&[]), None).expect("valid");
        let zenoh = ordinary.zenoh_config().expect("zenoh config");
        assert_eq!(zenoh.get_json("transport/unicast/lowlatency").expect("set"), "false");
    }

    #[test]
    fn limit_flags_set_the_limits() {
        let flags = [
            "--max-sessions",
            "3",
            "--session-memory-mib",
            "64",
            "--step-rate-factor",
            "2.5",
            "--step-burst",
            "7",
        ];
        let config = ServerConfig::from_args(&args(&flags), None).expect("valid");
        let expected = Limits {
            max_sessions: 3,
            session_memory_bytes: 64 << 20,
            step_rate_factor: Some(2.5),
            step_burst: 7,
            recording_seconds: DEFAULT_RECORDING_SECONDS,
        };
        assert_eq!(config.limits, expected);
        let lifted = ServerConfig::from_args(&args(&["--step-rate-factor", "0"]), None).expect("valid");
        assert_eq!(lifted.limits.step_rate_factor, None);
    }

    #[test]
    fn bad_flags_are_named() {
        for (flags, flag) in [
            (&["--prefix", "a/*"][..], "--prefix"),
            (&["--http", "localhost"][..], "--http"),
            (&["--zenoh-cfg", "no-colon"][..], "--zenoh-cfg"),
            (&["--max-sessions", "0"][..], "--max-sessions"),
            (&["--session-memory-mib", "0"][..], "--session-memory-mib"),
            (&["--step-rate-factor=-1"][..], "--step-rate-factor"),
            (&["--step-rate-factor", "inf"][..], "--step-rate-factor"),
        ] {
            let error = ServerConfig::from_args(&args(flags), None).expect_err("refused");
            assert!(error.to_string().starts_with(flag), "{error}");
        }
    }
}
