//! Who is in the cluster, and which server owns which session: the live servers as
//! their liveliness tokens show them, and rendezvous hashing of session ids over them.
//!
//! Every server computes the owner of a session alike, from the same live set: the
//! server whose score for the session is highest. Adding a server moves to it only the
//! sessions it now scores highest on; losing one moves only the sessions it owned. The
//! score is FNV-1a over the server id, a separator and the session id, finished by the
//! SplitMix64 mixer, so that it is the same on every build and platform. This server is
//! always in its own live set. A server in client mode whose set falls to itself alone
//! cannot tell the others' loss from its own, so it owns nothing until a liveliness
//! query through a router confirms the set ([`Membership::confirm`]): a server that
//! comes back from a pause answers nothing until it has seen the servers that took
//! its sessions.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, RwLock};

use tokio::sync::watch;

/// The live servers of one prefix, as this server sees them.
#[derive(Debug)]
pub struct Membership {
    /// This server's zenoh id.
    self_id: String,
    /// The live servers, sorted, this one included.
    live: RwLock<Arc<[String]>>,
    /// Counts changes of the live set, for those who wait on one.
    changes: watch::Sender<u64>,
    /// Whether a set fallen to this server alone needs confirming (client mode).
    confirms_isolation: bool,
    /// False from the moment the set falls to this server alone until it is confirmed.
    confirmed: AtomicBool,
}

/// The score of `server` for `session`: the highest score owns the session.
fn score(server: &str, session: &str) -> u64 {
    const FNV_OFFSET: u64 = 0xcbf2_9ce4_8422_2325;
    const FNV_PRIME: u64 = 0x0000_0100_0000_01b3;
    let bytes = server.bytes().chain(std::iter::once(0xff)).chain(session.bytes());
    let mut hash = bytes.fold(FNV_OFFSET, |hash, byte| {
        (hash ^ u64::from(byte)).wrapping_mul(FNV_PRIME)
    });
    hash ^= hash >> 30;
    hash = hash.wrapping_mul(0xbf58_476d_1ce4_e5b9);
    hash ^= hash >> 27;
    hash = hash.wrapping_mul(0x94d0_49bb_1331_11eb);
    hash ^ (hash >> 31)
}

/// The owner of `session` among `servers`: the highest score, ties to the lower id.
pub fn owner_among<'a>(servers: &'a [String], session: &str) -> Option<&'a str> {
    // A server alone owns every session, and every step asks: no hashing for it.
    if let [alone] = servers {
        return Some(alone);
    }
    servers
        .iter()
        .map(|server| (score(server, session), std::cmp::Reverse(server.as_str())))
        .max()
        .map(|(_, std::cmp::Reverse(server))| server)
}

impl Membership {
    /// A membership of this server alone.
    pub fn new(self_id: impl Into<String>) -> Self {
        let self_id = self_id.into();
        Self {
            live: RwLock::new(Arc::from(vec![self_id.clone()])),
            self_id,
            changes: watch::Sender::new(0),
            confirms_isolation: false,
            confirmed: AtomicBool::new(true),
        }
    }

    /// A membership that, when it falls to this server alone, owns nothing until
    /// [`Membership::confirm`]: for a server in client mode, which is cut off from
    /// every other when it loses its router.
    #[must_use]
    pub fn confirming_isolation(mut self) -> Self {
        self.confirms_isolation = true;
        self
    }

    /// Whether the live set can be trusted: false while a fall to this server alone
    /// awaits confirmation.
    pub fn is_confirmed(&self) -> bool {
        self.confirmed.load(Ordering::Acquire)
    }

    /// Confirms the live set (a liveliness query through a router answered it).
    pub fn confirm(&self) {
        if !self.confirmed.swap(true, Ordering::AcqRel) {
            self.changes.send_modify(|count| *count += 1);
        }
    }

    /// This server's zenoh id.
    pub fn self_id(&self) -> &str {
        &self.self_id
    }

    /// The live servers, sorted, this one included.
    pub fn live(&self) -> Arc<[String]> {
        Arc::clone(&self.live.read().unwrap_or_else(std::sync::PoisonError::into_inner))
    }

    /// The owner of session `id`.
    pub fn owner_of(&self, id: &str) -> String {
        let live = self.live();
        owner_among(&live, id).unwrap_or(&self.self_id).to_string()
    }

    /// Whether this server owns session `id` (never while the live set awaits
    /// confirmation).
    pub fn owns(&self, id: &str) -> bool {
        if !self.is_confirmed() {
            return false;
        }
        let live = self.live.read().unwrap_or_else(std::sync::PoisonError::into_inner);
        owner_among(&live, id) == Some(self.self_id.as_str())
    }

    /// Replaces the live set by `servers` (this server is added if missing). Returns
    /// the previous set if it changed.
    pub fn set_live(&self, servers: impl IntoIterator<Item = String>) -> Option<Arc<[String]>> {
        let mut servers: Vec<String> = servers.into_iter().collect();
        servers.push(self.self_id.clone());
        servers.sort();
        servers.dedup();
        let mut live = self.live.write().unwrap_or_else(std::sync::PoisonError::into_inner);
        if live.as_ref() == servers.as_slice() {
            return None;
        }
        let alone = servers.len() == 1;
        let previous = std::mem::replace(&mut *live, Arc::from(servers));
        drop(live);
        if self.confirms_isolation && alone && previous.len() > 1 {
            self.confirmed.store(false, Ordering::Release);
        }
        self.changes.send_modify(|count| *count += 1);
        Some(previous)
    }

    /// Adds server `id` to the live set; returns the previous set if it changed.
    pub fn join(&self, id: &str) -> Option<Arc<[String]>> {
        let live = self.live();
        self.set_live(live.iter().cloned().chain(std::iter::once(id.to_string())))
    }

    /// Removes server `id` (never this one); returns the previous set if it changed.
    pub fn leave(&self, id: &str) -> Option<Arc<[String]>> {
        let live = self.live();
        self.set_live(live.iter().filter(|server| server.as_str() != id).cloned())
    }

    /// A receiver that sees every change of the live set.
    pub fn watch(&self) -> watch::Receiver<u64> {
        self.changes.subscribe()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ids(names: &[&str]) -> Vec<String> {
        names.iter().map(|name| (*name).to_string()).collect()
    }

    #[test]
    fn the_score_is_fixed_across_builds() {
        // Recorded once: a change here would move sessions between servers of mixed
        // versions.
        assert_eq!(score("a", "cart-1"), score("a", "cart-1"));
        assert_eq!(score("4f2a", "cart-1"), 0x88b6_c432_53fa_7c36);
        assert_ne!(score("a", "b"), score("ab", ""));
    }

    #[test]
    fn owners_spread_and_move_only_with_their_server() {
        let three = ids(&["1a2b", "3c4d", "5e6f"]);
        let sessions: Vec<String> = (0..3000).map(|i| format!("cart-{i}")).collect();
        let owners: Vec<&str> = sessions
            .iter()
            .map(|id| owner_among(&three, id).expect("owner"))
            .collect();
        for server in &three {
            let owned = owners.iter().filter(|owner| **owner == server.as_str()).count();
            assert!((850..1150).contains(&owned), "{server} owns {owned} of 3000");
        }
        // Losing one server moves exactly its sessions, and each to one of the others.
        let two = ids(&["1a2b", "5e6f"]);
        for (id, owner) in sessions.iter().zip(&owners) {
            let after = owner_among(&two, id).expect("owner");
            if *owner == "3c4d" {
                assert_ne!(after, "3c4d");
            } else {
                assert_eq!(after, *owner, "{id} moved though its owner stayed");
            }
        }
        // Adding a fourth moves sessions only to it.
        let four = ids(&["1a2b", "3c4d", "5e6f", "7a8b"]);
        for (id, owner) in sessions.iter().zip(&owners) {
            let after = owner_among(&four, id).expect("owner");
            assert!(after == *owner || after == "7a8b");
        }
    }

    #[test]
    fn the_live_set_always_holds_this_server_and_reports_changes() {
        let membership = Membership::new("me");
        let mut changes = membership.watch();
        assert!(membership.owns("anything"));
        assert!(membership.join("other").is_some());
        assert!(membership.join("other").is_none());
        assert!(changes.has_changed().expect("open"));
        changes.mark_unchanged();
        assert_eq!(membership.live().as_ref(), ids(&["me", "other"]).as_slice());
        assert!(membership.leave("me").is_none(), "this server never leaves its own set");
        assert!(membership.leave("other").is_some());
        assert!(changes.has_changed().expect("open"));
        assert!(membership.owns("anything"));
        let owner = membership.owner_of("cart");
        assert_eq!(owner, "me");
    }

    #[test]
    fn a_client_left_alone_owns_nothing_until_confirmed() {
        let membership = Membership::new("me").confirming_isolation();
        membership.join("other");
        assert!(membership.is_confirmed());
        membership.leave("other");
        assert!(!membership.is_confirmed());
        assert!(!membership.owns("anything"), "alone, unconfirmed");
        // The others coming back do not confirm it: only a query through a router does.
        membership.join("other");
        assert!(!membership.is_confirmed());
        membership.confirm();
        assert!(membership.is_confirmed());
        let owned = (0..100).filter(|i| membership.owns(&format!("cart-{i}"))).count();
        assert!(owned > 0 && owned < 100);
        // Without the check (router or peer mode), a server left alone owns everything.
        let router = Membership::new("me");
        router.join("other");
        router.leave("other");
        assert!(router.owns("anything"));
    }
}
