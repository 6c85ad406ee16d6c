//! The Zenoh side of the service: queryables for config and step, the measurement
//! subscriber, and the server's liveliness token.
//!
//! Steps are answered where they arrive. The step queryable and the measurement
//! subscriber are zenoh callbacks: an ordinary session's step (about a microsecond) is
//! decoded, solved, encoded and sent on zenoh's receive thread, with no hop through
//! tokio, since every thread wake-up costs more than the solve (docs/benchmarks-analysis.md). A
//! session whose worst-case step is heavy (large QPs) never runs there: its queries are
//! handled in tasks on the blocking pool, and its streamed measurements go to one worker
//! per session, which keeps their order and whose queue holds the newest few, dropping
//! the oldest, since a late measurement is worth nothing to a cart that has already
//! fallen back. Configuration queries, which write the store, are handled in tasks.
//!
//! A session is answered by the one server that claims it ([`crate::claims`]): its
//! owner by the live set ([`crate::membership`]), once no other server holds it. For
//! each session it claims, a server declares the session's liveliness token, then a
//! subscriber on its `measurement` key and, in a cluster, a *complete* queryable on its
//! `step` key; it undeclares them, token last, when it gives the session up. Zenoh
//! routes a Measurement to the subscribers that match its key alone, and a step query
//! (with the default `BestMatching` target) to a complete queryable alone, so each
//! server receives only the traffic of the sessions it answers, whatever the size of
//! the fleet. A server alone in the live set declares no per-session step queryable:
//! its wildcard step queryable answers the sessions it claims ([`claiming::StepRoute`]), since
//! zenoh's session matches every query against each queryable it declared, one by one
//! (`Session::handle_query`), which at 1000 sessions cost 60 µs a query and saturated
//! the server at 10 000 queries a second. When a second server joins, the per-session
//! queryables are declared, and when it goes they are undeclared again. The wildcard
//! step queryable of every server also answers the rest: an unknown session or a
//! malformed id gets its coded error from the server the live set names for it. A
//! Measurement to an unknown session reaches no server (no subscriber matches it, so
//! the sender's zenoh does not even send it). A config write is answered only
//! once the owner's declarations for it exist ([`Registry::await_served`]), so that a
//! cart streaming right after it loses nothing.
//!
//! # Layout
//! - this module: [`Bus`], what its callbacks share, and its start and stop;
//! - `claiming`: which sessions this server declares keys for, and how their step
//!   queries reach it;
//! - `queries`: the config, tune and step queries and their replies;
//! - `streams`: the measurement callbacks, the Command publishers and the heavy
//!   sessions' stream workers.

mod claiming;
mod queries;
mod streams;

use std::collections::{HashMap, HashSet};
use std::sync::{Arc, Mutex, RwLock};
use std::time::Duration;

use tokio_util::sync::CancellationToken;
use tokio_util::task::TaskTracker;
use zenoh::Session;
use zenoh::handlers::FifoChannelHandler;
use zenoh::liveliness::LivelinessToken;
use zenoh::pubsub::Subscriber;
use zenoh::query::{Query, Queryable};
use zmpc_proto::{Channel, KeySpace};

use crate::claims::Claims;
use crate::cluster::Cluster;
use crate::registry::Registry;
use claiming::{ClaimedSession, serve_claims};
use queries::{handle_config, on_wildcard_step_query};
use streams::SessionStream;

/// How long `stop` waits for in-flight replies.
const DRAIN_TIMEOUT: Duration = Duration::from_secs(5);

/// The running Zenoh interface. Dropping it without `stop` leaves tasks running.
#[derive(Debug)]
pub struct Bus {
    /// What the callbacks and tasks share.
    context: Arc<Context>,
    /// The wildcard step queryable (a callback), for unknown sessions.
    steps: Queryable<()>,
    /// Follows every server's claims.
    claims_follower: Subscriber<()>,
    /// The server's liveliness token, held until the server stops serving.
    token: LivelinessToken,
}

/// What the callbacks and loops share.
#[derive(Debug)]
struct Context {
    /// The zenoh session, for publishing.
    zenoh: Session,
    /// Key expressions under the prefix.
    keys: KeySpace,
    /// The sessions.
    registry: Arc<Registry>,
    /// Config writes go through the cluster, which replicates them.
    cluster: Arc<Cluster>,
    /// Tasks, so that `stop` waits for in-flight replies.
    tasks: TaskTracker,
    /// The tokio runtime, for the tasks that callbacks start.
    runtime: tokio::runtime::Handle,
    /// Tells every callback and loop to stop taking work.
    stop: CancellationToken,
    /// The command publisher of each streaming session, and the worker of a heavy one.
    streams: Mutex<HashMap<String, SessionStream>>,
    /// Every server's claims.
    claims: Arc<Claims>,
    /// What this server declares for each session it claims.
    claimed: tokio::sync::Mutex<HashMap<String, ClaimedSession>>,
    /// The claimed sessions whose step queries the wildcard queryable answers
    /// ([`StepRoute::Wildcard`](claiming::StepRoute::Wildcard)).
    wildcard_steps: RwLock<HashSet<String>>,
}

/// Declares the liveliness token, then the queryables and the subscriber, and starts
/// serving them.
pub async fn start(zenoh: Session, keys: KeySpace, cluster: Arc<Cluster>) -> zenoh::Result<Bus> {
    let token = zenoh
        .liveliness()
        .declare_token(keys.server_token(&zenoh.zid().to_string()))
        .await?;
    let claims = Arc::new(Claims::new(cluster.registry().membership().self_id()));
    let claims_follower = claims.follow(&zenoh, &keys).await?;
    let context = Arc::new(Context {
        zenoh: zenoh.clone(),
        keys: keys.clone(),
        registry: Arc::clone(cluster.registry()),
        cluster,
        tasks: TaskTracker::new(),
        runtime: tokio::runtime::Handle::current(),
        stop: CancellationToken::new(),
        streams: Mutex::new(HashMap::new()),
        claims,
        claimed: tokio::sync::Mutex::new(HashMap::new()),
        wildcard_steps: RwLock::new(HashSet::new()),
    });
    // Config writes from now on wait for the declarations they need.
    context.registry.mark_served(Some(0));
    let config_queryable = zenoh.declare_queryable(keys.all_sessions(Channel::Config)).await?;
    serve_config(&context, config_queryable);
    let tune_queryable = zenoh.declare_queryable(keys.all_sessions(Channel::Tune)).await?;
    serve_config(&context, tune_queryable);
    let ctx = Arc::clone(&context);
    let steps = zenoh
        .declare_queryable(keys.all_sessions(Channel::Step))
        .callback(move |query| contained("step query", || on_wildcard_step_query(&ctx, query)))
        .await?;
    let ctx = Arc::clone(&context);
    context.tasks.spawn(async move { serve_claims(&ctx).await });
    Ok(Bus {
        context,
        steps,
        claims_follower,
        token,
    })
}

/// Runs a callback's work so that a panic in it, which no input should cause, is logged
/// and stays there, as it would in a task, instead of unwinding into zenoh's receive
/// loop and taking the link down with it. (A session whose lock it poisoned then
/// answers `internal`.)
fn contained(what: &str, work: impl FnOnce()) {
    if std::panic::catch_unwind(std::panic::AssertUnwindSafe(work)).is_err() {
        tracing::error!("a {what} callback panicked; the message is dropped");
    }
}

/// Receives the config (or tune) queries until `stop`, each handled in its own task.
fn serve_config(context: &Arc<Context>, queryable: Queryable<FifoChannelHandler<Query>>) {
    let ctx = Arc::clone(context);
    context.tasks.spawn(async move {
        loop {
            let query = tokio::select! {
                _ = ctx.stop.cancelled() => break,
                query = queryable.recv_async() => match query { Ok(query) => query, Err(_) => break },
            };
            let ctx = Arc::clone(&ctx);
            ctx.tasks.clone().spawn(async move { handle_config(&ctx, query).await });
        }
    });
}

impl Bus {
    /// Stops taking work, gives up every session and undeclares the callbacks, then
    /// waits (bounded) for in-flight replies; the liveliness token goes last.
    pub async fn stop(self) {
        let ctx = self.context;
        ctx.stop.cancel();
        ctx.registry.mark_served(None);
        if let Err(error) = self.steps.undeclare().await {
            tracing::warn!(%error, "undeclaring the step queryable failed");
        }
        let claimed: Vec<(String, ClaimedSession)> = ctx.claimed.lock().await.drain().collect();
        for (id, session) in claimed {
            ctx.release(&id, session).await;
        }
        if let Err(error) = self.claims_follower.undeclare().await {
            tracing::warn!(%error, "undeclaring the claims' subscriber failed");
        }
        ctx.close_streams();
        ctx.tasks.close();
        if tokio::time::timeout(DRAIN_TIMEOUT, ctx.tasks.wait()).await.is_err() {
            tracing::warn!("in-flight zenoh replies did not finish within {DRAIN_TIMEOUT:?}");
        }
        drop(self.token);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_panic_in_callback_work_stays_there() {
        let mut ran_after = false;
        contained("test", || panic!("no input should cause this"));
        contained("test", || ran_after = true);
        assert!(ran_after);
    }
}
