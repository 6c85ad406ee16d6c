//! The cluster: servers that share a prefix and reach each other through zenoh form one
//! service, with no other messaging and no consensus of their own.
//!
//! - **Membership.** Each server's liveliness token `P/server/{zid}` says it is alive;
//!   a liveliness subscriber and a periodic liveliness query keep the live set of
//!   [`crate::membership::Membership`], from which every server computes each
//!   session's owner alike. In client mode a set fallen to this server alone is
//!   confirmed by a liveliness query through a router (every 50 ms until one answers)
//!   before the server owns anything again.
//! - **Replication.** A config write (put, tune, delete) through any server is stamped
//!   with that server's zenoh HLC timestamp, persisted there, then sent as a
//!   [`ConfigRecord`] by a query to every other server's replication queryable
//!   (`P/cluster/replicate/{id}`). Each persists it, if it is newer than what it holds
//!   (the last writer wins; deletes leave tombstones), and answers a [`ConfigAck`]. The
//!   write is acknowledged once every server in the live set has confirmed it or left
//!   the set; after [`REPLICATION_TIMEOUT`] it is answered `replication_incomplete`.
//! - **Joining.** A starting server declares its replication queryable first (so that
//!   no write from then on misses it), learns the live set, then asks every live server
//!   for its records (`P/cluster/records`) and applies them, before the bus declares its
//!   token and starts answering.
//!
//! Without a zenoh session ([`Cluster::local`], for the HTTP tests) writes are stamped
//! from the system clock and replicate nowhere.

use std::collections::BTreeSet;
use std::sync::Arc;
use std::time::Duration;

use tokio_util::sync::CancellationToken;
use tokio_util::task::TaskTracker;
use zenoh::Session;
use zenoh::Wait;
use zenoh::query::{ConsolidationMode, Query, QueryTarget, Queryable};
use zenoh::sample::{Locality, SampleKind};
use zenoh::time::{Timestamp, TimestampId};
use zmpc_proto::{
    ClusterView, ConfigAck, ConfigRecord, KeySpace, SessionInfo, decode_json, encode_json, limits::MAX_PAYLOAD_BYTES,
};

use crate::error::ServiceError;
use crate::registry::Registry;

/// How long a config write waits for the live servers' confirmations. Longer than the
/// cluster's lease (deploy/cluster: 1 s), so that a hung server has left the live set
/// before a write gives up on it.
pub const REPLICATION_TIMEOUT: Duration = Duration::from_secs(3);

/// How long a joining server waits for the others' records.
const ALIGN_TIMEOUT: Duration = Duration::from_secs(5);

/// How often the live set is checked against a liveliness query, in case an event was
/// missed (a token seen by query before its delete arrived, for instance).
const RECONCILE_PERIOD: Duration = Duration::from_secs(2);

/// How often while the live set awaits confirmation (a client that lost its router).
const CONFIRM_PERIOD: Duration = Duration::from_millis(50);

/// The largest record a server accepts: a config at the payload limit and its envelope.
const MAX_RECORD_BYTES: usize = MAX_PAYLOAD_BYTES + 4096;

/// The cluster as this server takes part in it.
#[derive(Debug)]
pub struct Cluster {
    /// The sessions.
    registry: Arc<Registry>,
    /// The zenoh side; `None` for a server without zenoh.
    mesh: Option<Mesh>,
    /// The HLC id of the stamps of a server without zenoh.
    local_id: TimestampId,
}

/// What a server on zenoh holds for the cluster.
#[derive(Debug)]
struct Mesh {
    /// The zenoh session.
    zenoh: Session,
    /// Key expressions under the prefix.
    keys: KeySpace,
    /// Answers the other servers' replicated writes.
    replication: Queryable<()>,
    /// Answers joining servers with this server's records.
    records: Queryable<()>,
    /// Follows the servers' liveliness tokens.
    servers: zenoh::pubsub::Subscriber<()>,
    /// The replies to replicated writes and joiners, and the reconciliation loop.
    tasks: TaskTracker,
    /// Stops the reconciliation loop.
    stop: CancellationToken,
}

fn zenoh_error(error: impl std::fmt::Display) -> ServiceError {
    ServiceError::Internal(format!("zenoh: {error}"))
}

/// The zenoh id a server token's key names.
fn server_of(keys: &KeySpace, key: &str) -> Option<String> {
    let id = key.strip_prefix(keys.prefix())?.strip_prefix("/server/")?;
    (!id.is_empty() && !id.contains('/')).then(|| id.to_string())
}

impl Cluster {
    /// A server without zenoh, for the HTTP tests: writes are stamped by the system
    /// clock and replicate nowhere.
    #[cfg(test)]
    pub fn local(registry: Arc<Registry>) -> Self {
        Self {
            registry,
            mesh: None,
            local_id: TimestampId::rand(),
        }
    }

    /// Joins the cluster on `zenoh`: declares the replication and records queryables,
    /// learns the live servers, and aligns the store with theirs. Returns once aligned;
    /// the caller then starts answering (the bus declares the token).
    pub async fn join(zenoh: Session, keys: KeySpace, registry: Arc<Registry>) -> zenoh::Result<Self> {
        let tasks = TaskTracker::new();
        let runtime = tokio::runtime::Handle::current();
        let (ctx_registry, ctx_tasks, ctx_runtime) = (Arc::clone(&registry), tasks.clone(), runtime.clone());
        let self_id = registry.membership().self_id().to_string();
        let replication = zenoh
            .declare_queryable(keys.all_replication())
            .allowed_origin(Locality::Remote)
            .callback(move |query| {
                let (registry, self_id) = (Arc::clone(&ctx_registry), self_id.clone());
                ctx_tasks.spawn_on(
                    async move { answer_replication(&registry, &self_id, query).await },
                    &ctx_runtime,
                );
            })
            .await?;
        let (ctx_registry, ctx_tasks, ctx_runtime) = (Arc::clone(&registry), tasks.clone(), runtime.clone());
        let records = zenoh
            .declare_queryable(keys.config_records())
            .allowed_origin(Locality::Remote)
            .callback(move |query| {
                let registry = Arc::clone(&ctx_registry);
                ctx_tasks.spawn_on(async move { answer_records(&registry, query).await }, &ctx_runtime);
            })
            .await?;
        let (ctx_registry, ctx_keys) = (Arc::clone(&registry), keys.clone());
        let servers = zenoh
            .liveliness()
            .declare_subscriber(keys.all_servers())
            // With history the subscription's interest covers the tokens alive when it
            // is declared, and again whenever the session reconnects to a router:
            // without it a server that lost its router would see the others leave and
            // never come back, and answer their sessions too.
            .history(true)
            .callback(move |sample| {
                let Some(server) = server_of(&ctx_keys, sample.key_expr().as_str()) else {
                    return;
                };
                let membership = ctx_registry.membership();
                let previous = match sample.kind() {
                    SampleKind::Put => membership.join(&server),
                    SampleKind::Delete => membership.leave(&server),
                };
                if let Some(previous) = previous {
                    membership_changed(&ctx_registry, &previous);
                }
            })
            .await?;
        let stop = CancellationToken::new();
        let cluster = Self {
            registry: Arc::clone(&registry),
            mesh: Some(Mesh {
                zenoh: zenoh.clone(),
                keys: keys.clone(),
                replication,
                records,
                servers,
                tasks: tasks.clone(),
                stop: stop.clone(),
            }),
            local_id: TimestampId::rand(),
        };
        let others = reconcile(&zenoh, &keys, &registry).await;
        let aligned = cluster.align().await;
        tracing::info!(
            servers = others + 1,
            records = aligned,
            sessions = registry.len(),
            "cluster joined"
        );
        if others > 0 {
            // The sessions this server owns from now on were running elsewhere.
            registry.take_over_from(&[]);
        }
        tasks.spawn(async move {
            let mut changes = registry.membership().watch();
            loop {
                let period = if registry.membership().is_confirmed() {
                    RECONCILE_PERIOD
                } else {
                    CONFIRM_PERIOD
                };
                tokio::select! {
                    () = stop.cancelled() => break,
                    () = tokio::time::sleep(period) => { reconcile(&zenoh, &keys, &registry).await; }
                    // A change may have left the set awaiting confirmation.
                    _ = changes.changed() => {}
                }
            }
        });
        Ok(cluster)
    }

    /// Asks every live server for its records and applies the newer ones; returns how
    /// many were applied.
    async fn align(&self) -> usize {
        let Some(mesh) = &self.mesh else { return 0 };
        let replies = match mesh
            .zenoh
            .get(mesh.keys.config_records())
            .target(QueryTarget::All)
            .consolidation(ConsolidationMode::None)
            .allowed_destination(Locality::Remote)
            .timeout(ALIGN_TIMEOUT)
            .await
        {
            Ok(replies) => replies,
            Err(error) => {
                tracing::error!(%error, "cannot ask the other servers for their configs");
                return 0;
            }
        };
        let mut applied = 0;
        while let Ok(reply) = replies.recv_async().await {
            let Ok(sample) = reply.result() else { continue };
            match decode_json::<ConfigRecord>(&sample.payload().to_bytes(), MAX_RECORD_BYTES) {
                Ok(record) => match self.registry.apply(record).await {
                    Ok(true) => applied += 1,
                    Ok(false) => {}
                    Err(error) => tracing::warn!(%error, "a record from another server could not be applied"),
                },
                Err(error) => tracing::warn!(%error, "an undecodable record from another server"),
            }
        }
        applied
    }

    /// The sessions.
    pub fn registry(&self) -> &Arc<Registry> {
        &self.registry
    }

    /// A fresh HLC timestamp for a write.
    fn stamp(&self) -> Timestamp {
        match &self.mesh {
            Some(mesh) => mesh.zenoh.new_timestamp(),
            None => {
                let now = std::time::SystemTime::now()
                    .duration_since(std::time::UNIX_EPOCH)
                    .unwrap_or_default();
                Timestamp::new(now.into(), self.local_id)
            }
        }
    }

    /// Creates or replaces session `id`, on every live server; returns the
    /// SessionInfo and whether the session was created.
    pub async fn configure(&self, id: &str, payload: &[u8]) -> Result<(SessionInfo, bool), ServiceError> {
        let (info, created, record) = self.registry.configure(id, payload, self.stamp()).await?;
        self.registry.await_served().await;
        self.replicate(&record).await?;
        Ok((info, created))
    }

    /// Retunes session `id`, on every live server.
    pub async fn tune(&self, id: &str, payload: &[u8]) -> Result<SessionInfo, ServiceError> {
        let (info, record) = self.registry.tune(id, payload, self.stamp()).await?;
        self.replicate(&record).await?;
        Ok(info)
    }

    /// Deletes session `id`, on every live server.
    pub async fn delete(&self, id: &str) -> Result<(), ServiceError> {
        let record = self.registry.delete(id, self.stamp()).await?;
        self.registry.await_served().await;
        self.replicate(&record).await
    }

    /// This server and the live servers with the sessions each owns.
    pub fn view(&self) -> ClusterView {
        ClusterView {
            self_id: self.registry.membership().self_id().to_string(),
            servers: self.registry.owners(),
        }
    }

    /// Sends `record` to every other server and waits until each server of the live set
    /// has confirmed it or left the set.
    async fn replicate(&self, record: &ConfigRecord) -> Result<(), ServiceError> {
        let Some(mesh) = &self.mesh else { return Ok(()) };
        let membership = self.registry.membership();
        let mut changes = membership.watch();
        let replies = mesh
            .zenoh
            .get(mesh.keys.replication(&record.id))
            .payload(encode_json(record))
            .target(QueryTarget::All)
            .consolidation(ConsolidationMode::None)
            .allowed_destination(Locality::Remote)
            .timeout(REPLICATION_TIMEOUT)
            .await
            .map_err(zenoh_error)?;
        let deadline = tokio::time::Instant::now() + REPLICATION_TIMEOUT;
        let mut confirmed = BTreeSet::new();
        let mut replies_open = true;
        loop {
            let missing: Vec<String> = membership
                .live()
                .iter()
                .filter(|server| server.as_str() != membership.self_id() && !confirmed.contains(*server))
                .cloned()
                .collect();
            if missing.is_empty() {
                return Ok(());
            }
            tokio::select! {
                reply = replies.recv_async(), if replies_open => match reply {
                    Ok(reply) => match reply.result() {
                        Ok(sample) => match decode_json::<ConfigAck>(&sample.payload().to_bytes(), 1024) {
                            Ok(ack) => { confirmed.insert(ack.server); }
                            Err(error) => tracing::warn!(%error, "an undecodable replication ack"),
                        },
                        Err(error) => tracing::warn!(
                            session = %record.id,
                            error = %String::from_utf8_lossy(&error.payload().to_bytes()),
                            "a server refused a replicated write"
                        ),
                    },
                    // Every reachable server has answered: wait for the live set to drop
                    // the others, or for the deadline.
                    Err(_) => replies_open = false,
                },
                // The membership outlives every write, so its sender never closes; were
                // it closed, only the deadline would be left to wait for.
                changed = changes.changed() => if changed.is_err() { tokio::time::sleep_until(deadline).await; },
                () = tokio::time::sleep_until(deadline) => {
                    tracing::warn!(session = %record.id, missing = ?missing, "a write was not confirmed by every live server");
                    return Err(ServiceError::ReplicationIncomplete {
                        acknowledged: confirmed.len(),
                        missing: missing.join(", "),
                        timeout_ms: REPLICATION_TIMEOUT.as_millis(),
                    });
                }
            }
        }
    }

    /// Undeclares the cluster's queryables and subscriber and waits (bounded) for the
    /// replies in flight.
    pub async fn leave(self) {
        let Some(mesh) = self.mesh else { return };
        mesh.stop.cancel();
        for result in [mesh.replication.undeclare().await, mesh.records.undeclare().await] {
            if let Err(error) = result {
                tracing::warn!(%error, "undeclaring a cluster queryable failed");
            }
        }
        if let Err(error) = mesh.servers.undeclare().await {
            tracing::warn!(%error, "undeclaring the liveliness subscriber failed");
        }
        mesh.tasks.close();
        if tokio::time::timeout(Duration::from_secs(5), mesh.tasks.wait())
            .await
            .is_err()
        {
            tracing::warn!("cluster replies did not finish within 5 s");
        }
    }
}

/// Logs a change of the live set and marks the sessions this server gained.
fn membership_changed(registry: &Registry, previous: &[String]) {
    let gained = registry.take_over_from(previous);
    tracing::info!(
        servers = ?registry.membership().live(),
        sessions_taken_over = gained,
        "cluster membership changed"
    );
}

/// Sets the live set to the servers a liveliness query finds; returns how many others
/// there are.
async fn reconcile(zenoh: &Session, keys: &KeySpace, registry: &Registry) -> usize {
    let membership = registry.membership();
    let confirming = !membership.is_confirmed();
    if confirming && zenoh.info().routers_zid().await.next().is_none() {
        // No router: the query would be answered by this session alone.
        return membership.live().len() - 1;
    }
    let replies = match zenoh
        .liveliness()
        .get(keys.all_servers())
        .timeout(RECONCILE_PERIOD)
        .await
    {
        Ok(replies) => replies,
        Err(error) => {
            tracing::warn!(%error, "cannot query the servers' liveliness");
            return membership.live().len() - 1;
        }
    };
    let mut found = Vec::new();
    while let Ok(reply) = replies.recv_async().await {
        match reply.result() {
            Ok(sample) => found.extend(server_of(keys, sample.key_expr().as_str())),
            // No complete answer: keep the set the events built.
            Err(_) => return membership.live().len() - 1,
        }
    }
    if let Some(previous) = membership.set_live(found) {
        membership_changed(registry, &previous);
    }
    if confirming && !membership.is_confirmed() {
        membership.confirm();
        tracing::info!(servers = ?membership.live(), "cluster membership confirmed through a router");
    }
    membership.live().len() - 1
}

/// Applies a replicated write and confirms it.
async fn answer_replication(registry: &Arc<Registry>, self_id: &str, query: Query) {
    let payload = query
        .payload()
        .map(|bytes| bytes.to_bytes().into_owned())
        .unwrap_or_default();
    let outcome = match decode_json::<ConfigRecord>(&payload, MAX_RECORD_BYTES) {
        Ok(record) => registry.apply(record).await,
        Err(error) => Err(ServiceError::decode("ConfigRecord", error)),
    };
    // Confirmed once this server, if it owns the session, subscribes to it.
    registry.await_served().await;
    let sent = match outcome {
        Ok(_) => {
            let ack = ConfigAck {
                server: self_id.to_string(),
            };
            query.reply(query.key_expr().clone(), encode_json(&ack)).wait()
        }
        Err(error) => {
            tracing::error!(%error, "a replicated write could not be applied");
            query.reply_err(encode_json(&error.reply(None))).wait()
        }
    };
    if let Err(error) = sent {
        tracing::debug!(%error, "could not answer a replicated write");
    }
}

/// Answers a joining server with every record, one reply each.
async fn answer_records(registry: &Arc<Registry>, query: Query) {
    let registry = Arc::clone(registry);
    let records = match tokio::task::spawn_blocking(move || registry.records()).await {
        Ok(Ok(records)) => records,
        Ok(Err(error)) => {
            tracing::error!(%error, "cannot read the records for a joining server");
            return;
        }
        Err(error) => {
            tracing::error!(%error, "the records task failed");
            return;
        }
    };
    for record in &records {
        if let Err(error) = query.reply(query.key_expr().clone(), encode_json(record)).await {
            tracing::debug!(%error, "could not send a record to a joining server");
            return;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn server_ids_come_from_their_token_keys() {
        let keys = KeySpace::new("lab/zmpc").expect("prefix");
        assert_eq!(server_of(&keys, "lab/zmpc/server/4f2a9c").as_deref(), Some("4f2a9c"));
        assert_eq!(server_of(&keys, "lab/zmpc/server/"), None);
        assert_eq!(server_of(&keys, "lab/zmpc/server/a/b"), None);
        assert_eq!(server_of(&keys, "other/server/a"), None);
    }
}
