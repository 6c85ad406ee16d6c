//! Who answers a session right now: each server's claims, as liveliness tokens
//! `P/owner/{id}/{zid}`, and the rule by which a server takes, keeps or gives up a
//! session.
//!
//! The live set ([`crate::membership`]) names a session's owner, but two servers can
//! see different live sets for a while: one that lost its router and came back, one
//! whose events are late because its core is busy. A claim turns that disagreement
//! into a gap rather than two answers:
//!
//! - a server answers a session only while it holds its token, declared before its
//!   per-session subscriber and queryable, and given up after them;
//! - it claims a session that the live set gives it only once no other server holds
//!   the session's token, so a new owner waits for the old one to let go (or for the
//!   old one's tokens to vanish: at once when its transport closes, after the lease
//!   when it hangs);
//! - two servers that claim one session at the same moment both see the other's token;
//!   the one with the lower id gives it up.
//!
//! Every server follows every claim through one liveliness subscriber with history.

use std::collections::{BTreeSet, HashMap};
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};

use tokio::sync::watch;
use zenoh::Session;
use zenoh::pubsub::Subscriber;
use zenoh::sample::SampleKind;
use zmpc_proto::KeySpace;

/// What a server does about one session, from what it sees.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Move {
    /// Declare the token, then answer.
    Claim,
    /// Nothing to do: answering and entitled to, or neither.
    Stay,
    /// The live set gives it this session, but another server still holds it.
    Wait,
    /// Stop answering, then undeclare the token.
    Release,
}

/// The move of server `me` for a session that the live set gives it (`owns`) or not,
/// that it holds (`holds`) or not, and that `others` hold besides it.
pub fn next_move(me: &str, owns: bool, holds: bool, others: &BTreeSet<String>) -> Move {
    match (owns, holds) {
        (false, false) => Move::Stay,
        (false, true) => Move::Release,
        (true, false) if others.is_empty() => Move::Claim,
        (true, false) => Move::Wait,
        // Two claims at once: the lower id yields, and claims again once the other's
        // token is gone (if the live set still gives it the session).
        (true, true) if others.iter().any(|other| other.as_str() > me) => Move::Release,
        (true, true) => Move::Stay,
    }
}

/// Every server's claims, as this server sees them.
#[derive(Debug)]
pub struct Claims {
    /// This server's zenoh id.
    self_id: String,
    /// Session id → the other servers holding its token.
    holders: Mutex<HashMap<String, BTreeSet<String>>>,
    /// Counts changes, for the loop that claims and releases.
    changes: watch::Sender<u64>,
}

impl Claims {
    /// No claims seen yet, for server `self_id`.
    pub fn new(self_id: impl Into<String>) -> Self {
        Self {
            self_id: self_id.into(),
            holders: Mutex::new(HashMap::new()),
            changes: watch::Sender::new(0),
        }
    }

    fn lock(&self) -> MutexGuard<'_, HashMap<String, BTreeSet<String>>> {
        self.holders.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// Records that `server` holds (or no longer holds) session `id`'s token. This
    /// server's own tokens are not recorded: it knows what it holds.
    pub fn update(&self, id: &str, server: &str, held: bool) {
        if server == self.self_id {
            return;
        }
        let mut holders = self.lock();
        let changed = if held {
            holders.entry(id.to_string()).or_default().insert(server.to_string())
        } else {
            let removed = holders.get_mut(id).is_some_and(|set| set.remove(server));
            if holders.get(id).is_some_and(BTreeSet::is_empty) {
                holders.remove(id);
            }
            removed
        };
        drop(holders);
        if changed {
            self.changes.send_modify(|count| *count += 1);
        }
    }

    /// The other servers that hold session `id`'s token.
    pub fn others(&self, id: &str) -> BTreeSet<String> {
        self.lock().get(id).cloned().unwrap_or_default()
    }

    /// A receiver that sees every change.
    pub fn watch(&self) -> watch::Receiver<u64> {
        self.changes.subscribe()
    }

    /// Follows every server's claims under `keys` on `zenoh`, the ones alive now
    /// included, until the returned subscriber is undeclared.
    pub async fn follow(self: &Arc<Self>, zenoh: &Session, keys: &KeySpace) -> zenoh::Result<Subscriber<()>> {
        let (claims, keys) = (Arc::clone(self), keys.clone());
        zenoh
            .liveliness()
            .declare_subscriber(keys.all_owner_tokens())
            .history(true)
            .callback(move |sample| {
                if let Some((id, server)) = keys.owner_token_of(sample.key_expr().as_str()) {
                    claims.update(id, server, sample.kind() == SampleKind::Put);
                }
            })
            .await
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn set(ids: &[&str]) -> BTreeSet<String> {
        ids.iter().map(|id| (*id).to_string()).collect()
    }

    #[test]
    fn a_new_owner_waits_for_the_old_one_to_let_go() {
        assert_eq!(next_move("b", true, false, &set(&["a"])), Move::Wait);
        assert_eq!(next_move("b", true, false, &set(&[])), Move::Claim);
        assert_eq!(next_move("a", false, true, &set(&[])), Move::Release);
        assert_eq!(next_move("a", false, false, &set(&["b"])), Move::Stay);
        assert_eq!(next_move("a", true, true, &set(&[])), Move::Stay);
    }

    #[test]
    fn of_two_claims_at_once_the_lower_id_yields() {
        assert_eq!(next_move("a", true, true, &set(&["b"])), Move::Release);
        assert_eq!(next_move("b", true, true, &set(&["a"])), Move::Stay);
        // Once it has yielded, it waits for the other's token to go.
        assert_eq!(next_move("a", true, false, &set(&["b"])), Move::Wait);
    }

    #[test]
    fn claims_track_other_servers_only_and_report_changes() {
        let claims = Claims::new("me");
        let mut changes = claims.watch();
        claims.update("cart-1", "me", true);
        assert!(claims.others("cart-1").is_empty());
        assert!(!changes.has_changed().expect("open"));
        claims.update("cart-1", "other", true);
        claims.update("cart-1", "third", true);
        assert_eq!(claims.others("cart-1"), set(&["other", "third"]));
        assert!(changes.has_changed().expect("open"));
        changes.mark_unchanged();
        claims.update("cart-1", "other", false);
        claims.update("cart-1", "third", false);
        assert!(claims.others("cart-1").is_empty());
        assert!(claims.lock().is_empty(), "no empty sets are kept");
        assert!(changes.has_changed().expect("open"));
        changes.mark_unchanged();
        claims.update("cart-1", "other", false);
        assert!(!changes.has_changed().expect("open"), "a repeated delete is no change");
    }
}
