//! The Zenoh key space of the service, under a prefix P (default `zmpc`):
//!
//! | key | kind |
//! |---|---|
//! | `P/session/{id}/config` | queryable: get (no payload) or set (config JSON) |
//! | `P/session/{id}/tune` | queryable: SessionTune → SessionInfo, keeping the controller's memory |
//! | `P/session/{id}/step` | queryable: Measurement → Command |
//! | `P/session/{id}/measurement` | subscriber: Measurement; the server publishes on `command` |
//! | `P/session/{id}/command` | publication: Command or ErrorReply |
//! | `P/server/{zenoh id}` | liveliness token held while a server runs |
//! | `P/owner/{id}/{zenoh id}` | liveliness token held while a server answers session `id` |

/// Why a session id or prefix is refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum KeyError {
    /// A session id must match `[A-Za-z0-9_-]{1,64}`.
    #[error("session id must match [A-Za-z0-9_-]{{1,64}}, got {0:?}")]
    BadSessionId(String),
    /// A prefix must be one or more non-empty chunks of `[A-Za-z0-9_-]`, separated by `/`.
    #[error("prefix must be chunks of [A-Za-z0-9_-] separated by '/', got {0:?}")]
    BadPrefix(String),
}

/// Longest accepted session id.
pub const MAX_SESSION_ID_LEN: usize = 64;

fn is_id_char(c: char) -> bool {
    c.is_ascii_alphanumeric() || c == '_' || c == '-'
}

/// Checks a session id against `[A-Za-z0-9_-]{1,64}`.
pub fn validate_session_id(id: &str) -> Result<(), KeyError> {
    if id.is_empty() || id.len() > MAX_SESSION_ID_LEN || !id.chars().all(is_id_char) {
        let shown: String = id.chars().take(80).collect();
        return Err(KeyError::BadSessionId(shown));
    }
    Ok(())
}

/// The channels of one session.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Channel {
    /// `config`
    Config,
    /// `tune`
    Tune,
    /// `step`
    Step,
    /// `measurement`
    Measurement,
    /// `command`
    Command,
}

impl Channel {
    /// The last key chunk of this channel.
    pub fn as_str(self) -> &'static str {
        match self {
            Channel::Config => "config",
            Channel::Tune => "tune",
            Channel::Step => "step",
            Channel::Measurement => "measurement",
            Channel::Command => "command",
        }
    }
}

/// Key expressions under one prefix.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct KeySpace {
    /// The validated prefix, without a trailing '/'.
    prefix: String,
}

impl KeySpace {
    /// The key space under `prefix`, e.g. `zmpc` or `lab/zmpc`.
    pub fn new(prefix: &str) -> Result<Self, KeyError> {
        if prefix.is_empty()
            || !prefix
                .split('/')
                .all(|chunk| !chunk.is_empty() && chunk.chars().all(is_id_char))
        {
            return Err(KeyError::BadPrefix(prefix.to_string()));
        }
        Ok(Self {
            prefix: prefix.to_string(),
        })
    }

    /// The prefix.
    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    /// `P/session/{id}/{channel}`. The id must already be valid.
    pub fn session(&self, id: &str, channel: Channel) -> String {
        format!("{}/session/{id}/{}", self.prefix, channel.as_str())
    }

    /// `P/session/*/{channel}`: what the server declares.
    pub fn all_sessions(&self, channel: Channel) -> String {
        format!("{}/session/*/{}", self.prefix, channel.as_str())
    }

    /// `P/server/{zid}`: the liveliness token of a server.
    pub fn server_token(&self, zenoh_id: &str) -> String {
        format!("{}/server/{zenoh_id}", self.prefix)
    }

    /// `P/server/*`: every server's liveliness token.
    pub fn all_servers(&self) -> String {
        format!("{}/server/*", self.prefix)
    }

    /// `P/owner/{id}/{zid}`: the liveliness token server `zenoh_id` holds while it
    /// answers session `id`. The id must already be valid.
    pub fn owner_token(&self, id: &str, zenoh_id: &str) -> String {
        format!("{}/owner/{id}/{zenoh_id}", self.prefix)
    }

    /// `P/owner/*/*`: every server's claim on every session.
    pub fn all_owner_tokens(&self) -> String {
        format!("{}/owner/*/*", self.prefix)
    }

    /// The session and the server an owner token's key names; `None` for another shape.
    pub fn owner_token_of<'k>(&self, key: &'k str) -> Option<(&'k str, &'k str)> {
        let rest = key.strip_prefix(&self.prefix)?.strip_prefix("/owner/")?;
        let (id, server) = rest.split_once('/')?;
        (!id.is_empty() && !server.is_empty() && !server.contains('/')).then_some((id, server))
    }

    /// The key a server replicates a config write of session `id` on (a query to every
    /// other server, answered by a [`crate::ConfigAck`]).
    pub fn replication(&self, id: &str) -> String {
        format!("{}/cluster/replicate/{id}", self.prefix)
    }

    /// The key expression of every session's replication key.
    pub fn all_replication(&self) -> String {
        format!("{}/cluster/replicate/*", self.prefix)
    }

    /// The key a joining server asks the others for every [`crate::ConfigRecord`] they
    /// hold, tombstones included.
    pub fn config_records(&self) -> String {
        format!("{}/cluster/records", self.prefix)
    }

    /// The session id in a key `P/session/{id}/{channel}`, unchecked against the id
    /// rules (so that a bad id can be reported as such). `None` if the key has another shape.
    pub fn session_id_of<'k>(&self, key: &'k str, channel: Channel) -> Option<&'k str> {
        let rest = key.strip_prefix(&self.prefix)?.strip_prefix("/session/")?;
        rest.strip_suffix(channel.as_str())?.strip_suffix('/')
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_follow_the_documented_space() {
        let keys = KeySpace::new("zmpc").expect("valid");
        assert_eq!(keys.session("cart-1", Channel::Step), "zmpc/session/cart-1/step");
        assert_eq!(keys.session("cart-1", Channel::Tune), "zmpc/session/cart-1/tune");
        assert_eq!(keys.all_sessions(Channel::Measurement), "zmpc/session/*/measurement");
        assert_eq!(keys.server_token("abc"), "zmpc/server/abc");
        assert_eq!(keys.replication("cart-1"), "zmpc/cluster/replicate/cart-1");
        assert_eq!(keys.all_replication(), "zmpc/cluster/replicate/*");
        assert_eq!(keys.config_records(), "zmpc/cluster/records");
        assert_eq!(keys.owner_token("cart-1", "4f2a"), "zmpc/owner/cart-1/4f2a");
        assert_eq!(keys.all_owner_tokens(), "zmpc/owner/*/*");
        assert_eq!(keys.owner_token_of("zmpc/owner/cart-1/4f2a"), Some(("cart-1", "4f2a")));
        for other in [
            "zmpc/owner/cart-1",
            "zmpc/owner//4f2a",
            "zmpc/owner/a/b/c",
            "zmpc/server/4f2a",
        ] {
            assert_eq!(keys.owner_token_of(other), None, "{other}");
        }
        assert_eq!(
            keys.session_id_of("zmpc/session/cart-1/config", Channel::Config),
            Some("cart-1")
        );
        assert_eq!(keys.session_id_of("zmpc/session/cart-1/config", Channel::Step), None);
        assert_eq!(keys.session_id_of("other/session/cart-1/config", Channel::Config), None);
        let nested = KeySpace::new("lab/zmpc").expect("valid");
        assert_eq!(
            nested.session_id_of("lab/zmpc/session/x/step", Channel::Step),
            Some("x")
        );
    }

    #[test]
    fn ids_and_prefixes_are_checked() {
        assert!(validate_session_id("cart_1-A").is_ok());
        assert!(validate_session_id(&"a".repeat(64)).is_ok());
        for bad in ["", "a b", "a/b", "*", "é", &"a".repeat(65)] {
            assert!(validate_session_id(bad).is_err(), "{bad}");
        }
        for bad in ["", "/zmpc", "zmpc/", "a//b", "zm*", "$x"] {
            assert!(KeySpace::new(bad).is_err(), "{bad}");
        }
    }
}
