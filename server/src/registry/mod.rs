//! The sessions: one controller each, keyed by session id, shared by the Zenoh bus and
//! the HTTP API so that a change through either is visible through both at once.
//!
//! Locking: the map is behind a std `RwLock` held only to look up or swap an entry;
//! each session's controller is behind its own std `Mutex`, held only for one step (a
//! few microseconds). Neither is ever held across an `.await`, and no session's lock
//! delays another's. Configuration writes are serialised by an async mutex so that the
//! store and the map always agree on the last write, and so that the quota checks see
//! every earlier write.
//!
//! Limits (`crate::limits`): a config is checked against `--max-sessions` before it is
//! built and against the memory budget after (the estimate needs the built controller),
//! and before anything is persisted; each step against its session's rate before the
//! seq rules, so that a refused step leaves the session as it was.

//!
//! # Layout
//! - `hosted`: one session ([`Hosted`]) and how a config becomes one.
//! - `quota`: the session count and the memory budget, checked before a write.
//! - `writes`: config writes (create, replace, tune, delete) and other servers'
//!   writes, ordered by their last-writer-wins stamps.
//! - `ownership`: the cluster's views: the sessions this server owns, those it takes
//!   over, the owners.
//! - `step`: the hot path, a Measurement's payload to an encoded Command.
//! - `views`: what the admin interfaces read: a session's config, status, recording and
//!   live samples, the list.

mod hosted;
mod ownership;
mod quota;
mod step;
mod views;
mod writes;

use std::collections::BTreeMap;
use std::sync::{Arc, RwLock};

use zmpc_proto::{ConfigChange, SessionConfig, decode_json, validate_session_id};

pub use hosted::Hosted;
pub use step::EncodedCommand;
pub use views::LiveSamples;

use crate::error::ServiceError;
use crate::limits::{Limits, RateClock};
use crate::membership::Membership;
use crate::metrics::Metrics;
use crate::recorder::Recorder;
use crate::store::Store;
use hosted::{build, new_hosted};

/// Every session of this server.
#[derive(Debug)]
pub struct Registry {
    /// Sessions by id.
    sessions: RwLock<BTreeMap<String, Arc<Hosted>>>,
    /// Where configurations are persisted before any reply.
    store: Arc<Store>,
    /// Service-wide counters.
    metrics: Arc<Metrics>,
    /// Serialises configuration writes (create, replace, delete).
    config_writes: tokio::sync::Mutex<()>,
    /// What the sessions may use together and each.
    limits: Limits,
    /// The clock of the step rates.
    clock: RateClock,
    /// The live servers, for owners and the `server` of Commands.
    membership: Arc<Membership>,
    /// Counts the changes of the set of sessions (created, deleted, retuned).
    population: tokio::sync::watch::Sender<u64>,
    /// The count of `population` whose sessions the bus has declared (or claims to wait
    /// for); `None` without a bus.
    served: tokio::sync::watch::Sender<Option<u64>>,
}

/// How long a config write waits for the bus to declare what it changed.
const SERVE_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(2);

/// Mebibytes, for messages.
fn mib(bytes: usize) -> f64 {
    bytes as f64 / f64::from(1 << 20)
}

impl Registry {
    /// Opens the registry over `store`, restoring every stored session. A stored config
    /// that no longer validates is logged and skipped, never fatal. Stored sessions are
    /// restored even beyond `limits` (a lowered quota drops no acknowledged config);
    /// the quota then refuses new sessions until enough are deleted.
    pub fn restore(
        store: Arc<Store>,
        metrics: Arc<Metrics>,
        limits: Limits,
        membership: Arc<Membership>,
    ) -> Result<Self, crate::store::StoreError> {
        let mut sessions = BTreeMap::new();
        for (id, json) in store.load_all()? {
            let restored = decode_json::<SessionConfig>(json.as_bytes(), usize::MAX)
                .map_err(|error| ServiceError::decode("stored config", error))
                .and_then(|config| build(&id, &config));
            match restored {
                Ok((controller, info)) => {
                    let step_rate = limits.step_rate(info.config.ts);
                    let recorder = Recorder::new(
                        limits.recording_seconds,
                        controller.controller(),
                        ConfigChange::Configure,
                    );
                    sessions.insert(id, new_hosted(controller, info, step_rate, recorder));
                }
                Err(error) => tracing::error!(session = %id, %error, "stored session could not be restored; skipped"),
            }
        }
        let footprint: usize = sessions.values().map(|hosted| hosted.footprint_bytes()).sum();
        tracing::info!(
            sessions = sessions.len(),
            memory_mib = mib(footprint),
            "sessions restored"
        );
        if sessions.len() > limits.max_sessions || footprint > limits.session_memory_bytes {
            tracing::warn!(
                sessions = sessions.len(),
                memory_mib = mib(footprint),
                "the stored sessions exceed the quota; new sessions are refused until some are deleted"
            );
        }
        metrics.set_sessions(sessions.len(), footprint);
        Ok(Self {
            sessions: RwLock::new(sessions),
            store,
            metrics,
            config_writes: tokio::sync::Mutex::new(()),
            limits,
            clock: RateClock::default(),
            membership,
            population: tokio::sync::watch::Sender::new(0),
            served: tokio::sync::watch::Sender::new(None),
        })
    }

    /// The live servers, as this server sees them.
    pub fn membership(&self) -> &Arc<Membership> {
        &self.membership
    }

    /// The service-wide counters.
    pub fn metrics(&self) -> &Arc<Metrics> {
        &self.metrics
    }

    /// Publishes how many sessions there are and the bytes they hold.
    pub(super) fn publish_population(&self, sessions: &BTreeMap<String, Arc<Hosted>>) {
        let footprint = sessions.values().map(|hosted| hosted.footprint_bytes()).sum();
        self.metrics.set_sessions(sessions.len(), footprint);
        self.population.send_modify(|count| *count += 1);
    }

    /// A receiver that sees every change of the set of sessions.
    pub fn watch_population(&self) -> tokio::sync::watch::Receiver<u64> {
        self.population.subscribe()
    }

    /// Records that the bus has declared what the sessions of population count
    /// `generation` need (`None`: no bus declares anything).
    pub fn mark_served(&self, generation: Option<u64>) {
        self.served.send_if_modified(|served| {
            let changed = *served != generation;
            *served = generation;
            changed
        });
    }

    /// Waits (bounded) until the bus has declared what the sessions as they are now
    /// need: so that a config write is answered only once the owner's subscriber and
    /// queryable for a new session exist, and a cart streaming right after it loses
    /// nothing. At once without a bus.
    pub async fn await_served(&self) {
        let target = *self.population.borrow();
        let mut served = self.served.subscribe();
        let done = served.wait_for(|served| served.is_none_or(|generation| generation >= target));
        if tokio::time::timeout(SERVE_TIMEOUT, done).await.is_err() {
            tracing::warn!("the bus did not declare a session's keys within {SERVE_TIMEOUT:?}");
        }
    }

    pub(super) fn read(&self) -> std::sync::RwLockReadGuard<'_, BTreeMap<String, Arc<Hosted>>> {
        self.sessions.read().unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    pub(super) fn write(&self) -> std::sync::RwLockWriteGuard<'_, BTreeMap<String, Arc<Hosted>>> {
        self.sessions.write().unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// The hosted session `id`, checking the id's form first.
    pub fn hosted(&self, id: &str) -> Result<Arc<Hosted>, ServiceError> {
        validate_session_id(id).map_err(ServiceError::BadSessionId)?;
        self.read()
            .get(id)
            .cloned()
            .ok_or_else(|| ServiceError::UnknownSession(id.to_string()))
    }

    /// Whether a session `id` exists.
    pub fn contains(&self, id: &str) -> bool {
        self.read().contains_key(id)
    }

    /// Number of sessions.
    pub fn len(&self) -> usize {
        self.read().len()
    }
}
