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
//! its wildcard step queryable answers the sessions it claims ([`StepRoute`]), since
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

use std::collections::{BTreeSet, HashMap, HashSet, VecDeque};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, PoisonError, RwLock};
use std::time::{Duration, Instant};

use tokio::sync::Notify;
use tokio_util::sync::CancellationToken;
use tokio_util::task::TaskTracker;
use zenoh::handlers::FifoChannelHandler;
use zenoh::liveliness::LivelinessToken;
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::query::{Query, Queryable};
use zenoh::sample::Sample;
use zenoh::{Session, Wait};
use zmpc_proto::{Channel, KeySpace, encode_json};

use crate::claims::{Claims, Move, next_move};
use crate::cluster::Cluster;
use crate::error::Refused;
use crate::metrics::Transport;
use crate::registry::{self, EncodedCommand, Registry};

/// Measurements a heavy session's stream worker buffers before dropping the oldest.
const STREAM_QUEUE: usize = 8;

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
    /// ([`StepRoute::Wildcard`]).
    wildcard_steps: RwLock<HashSet<String>>,
}

/// How a claimed session's step queries reach this server.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum StepRoute {
    /// Through the wildcard step queryable: the server is alone.
    Wildcard,
    /// Through the session's own complete queryable: other servers are live, and zenoh
    /// must route the session's queries to this one alone.
    Own,
}

impl StepRoute {
    /// The route for a server whose live set has `servers` members.
    fn for_live_set(servers: usize) -> Self {
        if servers <= 1 { Self::Wildcard } else { Self::Own }
    }
}

/// What a server declares for a session it answers, in the order of declaration.
#[derive(Debug)]
struct ClaimedSession {
    /// Whether its callbacks answer: cleared first when the session is given up.
    answering: Arc<AtomicBool>,
    /// `P/owner/{id}/{zid}`, held while the others are declared.
    token: LivelinessToken,
    /// The complete step queryable, with [`StepRoute::Own`].
    steps: Option<Queryable<()>>,
    /// Whether the complete step queryable answers: cleared before it goes.
    own_steps: Arc<AtomicBool>,
    /// The measurement subscriber.
    measurements: Subscriber<()>,
}

/// What streaming needs for one session.
#[derive(Debug, Clone)]
struct SessionStream {
    /// Publishes the session's Commands.
    publisher: Arc<Publisher<'static>>,
    /// The queue of the session's worker, for a heavy session.
    worker: Option<Arc<StreamQueue>>,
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
        for stream in ctx.lock_streams().drain().map(|(_, stream)| stream) {
            if let Some(worker) = stream.worker {
                worker.close();
            }
        }
        ctx.tasks.close();
        if tokio::time::timeout(DRAIN_TIMEOUT, ctx.tasks.wait()).await.is_err() {
            tracing::warn!("in-flight zenoh replies did not finish within {DRAIN_TIMEOUT:?}");
        }
        drop(self.token);
    }
}

impl Context {
    /// Claims session `id`: its token, then its measurement subscriber, and its step
    /// queries by `route`. A declaration that fails drops the ones before it.
    async fn claim(self: &Arc<Self>, id: &str, route: StepRoute) -> zenoh::Result<ClaimedSession> {
        let me = self.registry.membership().self_id();
        let token = self
            .zenoh
            .liveliness()
            .declare_token(self.keys.owner_token(id, me))
            .await?;
        let answering = Arc::new(AtomicBool::new(true));
        let (ctx, flag, session) = (Arc::clone(self), Arc::clone(&answering), id.to_string());
        let measurements = self
            .zenoh
            .declare_subscriber(self.keys.session(id, Channel::Measurement))
            .callback(move |sample| {
                if flag.load(Ordering::Acquire) {
                    contained("measurement", || on_measurement(&ctx, &session, &sample));
                }
            })
            .await?;
        let mut session = ClaimedSession {
            answering,
            token,
            steps: None,
            own_steps: Arc::new(AtomicBool::new(false)),
            measurements,
        };
        self.route_steps(id, &mut session, route).await?;
        Ok(session)
    }

    /// Moves session `id`'s step queries to `route`. The new way answers before the old
    /// one stops, so that no query is lost; a query that arrives in between may be
    /// answered twice, which the seq rules make harmless (a repeat gets the same Command).
    async fn route_steps(
        self: &Arc<Self>,
        id: &str,
        session: &mut ClaimedSession,
        route: StepRoute,
    ) -> zenoh::Result<()> {
        match (route, session.steps.take()) {
            (StepRoute::Own, None) => {
                let (ctx, flag, name) = (Arc::clone(self), Arc::clone(&session.own_steps), id.to_string());
                let steps = self
                    .zenoh
                    .declare_queryable(self.keys.session(id, Channel::Step))
                    .complete(true)
                    .callback(move |query| {
                        if flag.load(Ordering::Acquire) {
                            contained("step query", || on_step_query(&ctx, &name, query));
                        }
                    })
                    .await?;
                session.own_steps.store(true, Ordering::Release);
                session.steps = Some(steps);
                self.write_wildcard_steps().remove(id);
            }
            (StepRoute::Wildcard, Some(steps)) => {
                self.write_wildcard_steps().insert(id.to_string());
                session.own_steps.store(false, Ordering::Release);
                if let Err(error) = steps.undeclare().await {
                    tracing::warn!(%error, session = %id, "undeclaring a session's step queryable failed");
                }
            }
            (StepRoute::Wildcard, None) => {
                self.write_wildcard_steps().insert(id.to_string());
            }
            (StepRoute::Own, steps @ Some(_)) => session.steps = steps,
        }
        Ok(())
    }

    fn write_wildcard_steps(&self) -> std::sync::RwLockWriteGuard<'_, HashSet<String>> {
        self.wildcard_steps.write().unwrap_or_else(PoisonError::into_inner)
    }

    /// Whether the wildcard step queryable answers claimed session `id`.
    fn steps_by_wildcard(&self, id: &str) -> bool {
        self.wildcard_steps
            .read()
            .unwrap_or_else(PoisonError::into_inner)
            .contains(id)
    }

    /// Gives session `id` up: its callbacks stop answering at once, then go, and its
    /// token goes last, so that whoever claims it next starts after this server stopped.
    async fn release(&self, id: &str, session: ClaimedSession) {
        session.answering.store(false, Ordering::Release);
        session.own_steps.store(false, Ordering::Release);
        self.write_wildcard_steps().remove(id);
        let steps = match session.steps {
            Some(steps) => steps.undeclare().await,
            None => Ok(()),
        };
        let undeclared = [
            session.measurements.undeclare().await,
            steps,
            session.token.undeclare().await,
        ];
        for error in undeclared.into_iter().filter_map(Result::err) {
            tracing::warn!(%error, session = %id, "undeclaring a session's keys failed");
        }
        self.forget_stream(id);
    }

    fn lock_streams(&self) -> MutexGuard<'_, HashMap<String, SessionStream>> {
        self.streams.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// The stream of session `id`, declaring its publisher the first time, and with a
    /// worker if and only if the session is heavy (a reconfiguration may change that).
    fn stream_of(self: &Arc<Self>, id: &str, hosted: &registry::Hosted) -> zenoh::Result<SessionStream> {
        let mut streams = self.lock_streams();
        if let Some(stream) = streams.get(id)
            && stream.worker.is_some() == hosted.is_heavy()
        {
            return Ok(stream.clone());
        }
        let publisher = match streams.remove(id) {
            Some(stream) => {
                if let Some(worker) = stream.worker {
                    worker.close();
                }
                stream.publisher
            }
            // Not `express`: zenoh batches only under back-pressure, so a lone Command
            // still leaves at once, while many carts cost half the CPU (docs/benchmarks-analysis.md).
            None => Arc::new(
                self.zenoh
                    .declare_publisher(self.keys.session(id, Channel::Command))
                    .wait()?,
            ),
        };
        let stream = SessionStream {
            publisher,
            worker: hosted.is_heavy().then(|| Arc::new(StreamQueue::new())),
        };
        if let Some(queue) = &stream.worker {
            let (ctx, queue, publisher, id) = (
                Arc::clone(self),
                Arc::clone(queue),
                Arc::clone(&stream.publisher),
                id.to_string(),
            );
            self.tasks.spawn_on(
                async move { stream_worker(&ctx, &id, &queue, &publisher).await },
                &self.runtime,
            );
        }
        streams.insert(id.to_string(), stream.clone());
        // Streams of deleted sessions are dropped when a measurement next names them;
        // bound the map in case it never does.
        if streams.len() > 2 * self.registry.len() + 16 {
            streams.retain(|id, stream| {
                let keep = self.registry.contains(id);
                if let (false, Some(worker)) = (keep, &stream.worker) {
                    worker.close();
                }
                keep
            });
        }
        Ok(stream)
    }

    /// Forgets the stream of `id`, stopping its worker.
    fn forget_stream(&self, id: &str) {
        if let Some(SessionStream {
            worker: Some(worker), ..
        }) = self.lock_streams().remove(id)
        {
            worker.close();
        }
    }
}

/// The session id a query's key names on `channel` (empty if none: the registry refuses
/// it with a coded error), and the query's payload.
fn session_and_payload(ctx: &Context, query: &Query, channel: Channel) -> (String, Vec<u8>) {
    let id = ctx
        .keys
        .session_id_of(query.key_expr().as_str(), channel)
        .unwrap_or("")
        .to_string();
    (id, payload_of(query))
}

/// A query's payload, empty if it has none.
fn payload_of(query: &Query) -> Vec<u8> {
    query
        .payload()
        .map(|bytes| bytes.to_bytes().into_owned())
        .unwrap_or_default()
}

/// Answers a query on `config` (get with no payload, set with one) or `tune`.
async fn handle_config(ctx: &Context, query: Query) {
    let tuning = ctx
        .keys
        .session_id_of(query.key_expr().as_str(), Channel::Tune)
        .is_some();
    let channel = if tuning { Channel::Tune } else { Channel::Config };
    let (id, payload) = session_and_payload(ctx, &query, channel);
    let id = id.as_str();
    if !ctx.registry.membership().owns(id) {
        return;
    }
    let result = if tuning {
        ctx.cluster.tune(id, &payload).await.map(|info| encode_json(&info))
    } else if payload.is_empty() {
        ctx.registry.config(id).map(|config| encode_json(&config))
    } else {
        ctx.cluster
            .configure(id, &payload)
            .await
            .map(|(info, _)| encode_json(&info))
    };
    let reply = match result {
        Ok(bytes) => query.reply(query.key_expr().clone(), bytes).await,
        Err(error) => {
            ctx.registry.metrics().record_error(error.code());
            let refused = Refused::from(error);
            refused.log(if tuning { "zenoh tune" } else { "zenoh config" }, id);
            query.reply_err(encode_json(&refused.reply())).await
        }
    };
    if let Err(error) = reply {
        tracing::debug!(%error, session = %id, "could not send a config reply");
    }
}

/// The bytes a step outcome is answered with: the Command, or the coded error (logged
/// here, where it is answered).
fn step_reply(interface: &'static str, id: &str, outcome: Result<EncodedCommand, Refused>) -> Result<Vec<u8>, Vec<u8>> {
    match outcome {
        Ok(encoded) => Ok(encoded.into_bytes()),
        Err(refused) => {
            refused.log(interface, id);
            Err(encode_json(&refused.reply()))
        }
    }
}

// In zenoh 1.10 awaiting a reply or a put is `ready(builder.wait())`: it does the same
// synchronous work as `.wait()`. So one synchronous sender each serves the callbacks
// and the heavy sessions' tasks.

/// Answers a step query with `outcome` and records how long the server held it.
fn answer_step_query(
    registry: &Registry,
    query: &Query,
    id: &str,
    outcome: Result<EncodedCommand, Refused>,
    arrived: Instant,
) {
    let reply = step_reply("zenoh step", id, outcome);
    let sending = Instant::now();
    let reply = match reply {
        Ok(bytes) => query.reply(query.key_expr().clone(), bytes).wait(),
        Err(bytes) => query.reply_err(bytes).wait(),
    };
    registry.metrics().record_handling(arrived.elapsed(), sending.elapsed());
    if let Err(error) = reply {
        tracing::debug!(%error, session = %id, "could not send a step reply");
    }
}

/// Publishes a streamed step's `outcome` and records how long the server held it.
fn publish_command(
    registry: &Registry,
    publisher: &Publisher<'static>,
    id: &str,
    outcome: Result<EncodedCommand, Refused>,
    arrived: Instant,
) {
    let bytes = step_reply("zenoh stream", id, outcome).unwrap_or_else(|error_bytes| error_bytes);
    let sending = Instant::now();
    let sent = publisher.put(bytes).wait();
    registry.metrics().record_handling(arrived.elapsed(), sending.elapsed());
    if let Err(error) = sent {
        tracing::debug!(%error, session = %id, "could not publish a command");
    }
}

/// Claims and gives up sessions as the live set, the sessions and the other servers'
/// claims change (see [`crate::claims`]), until `stop`. After each pass, config writes
/// that waited for it are answered.
async fn serve_claims(ctx: &Arc<Context>) {
    let mut membership = ctx.registry.membership().watch();
    let mut population = ctx.registry.watch_population();
    let mut claims = ctx.claims.watch();
    let me = ctx.registry.membership().self_id().to_string();
    loop {
        // Marked seen before the state is read, so that no change goes unhandled.
        let generation = *population.borrow_and_update();
        membership.borrow_and_update();
        claims.borrow_and_update();
        let owned: BTreeSet<String> = ctx.registry.owned_ids().into_iter().collect();
        let route = StepRoute::for_live_set(ctx.registry.membership().live().len());
        let mut claimed = ctx.claimed.lock().await;
        let candidates: BTreeSet<String> = claimed.keys().chain(&owned).cloned().collect();
        let mut waiting = 0_usize;
        let (pass, mut claims_made) = (Instant::now(), 0_usize);
        for id in candidates {
            let holds = claimed.contains_key(&id);
            match next_move(&me, owned.contains(&id), holds, &ctx.claims.others(&id)) {
                Move::Claim => match ctx.claim(&id, route).await {
                    Ok(session) => {
                        claimed.insert(id, session);
                        claims_made += 1;
                    }
                    Err(error) => tracing::error!(%error, session = %id, "cannot declare a session's keys"),
                },
                Move::Release => {
                    if let Some(session) = claimed.remove(&id) {
                        ctx.release(&id, session).await;
                    }
                }
                Move::Wait => waiting += 1,
                Move::Stay => {
                    if let Some(session) = claimed.get_mut(&id)
                        && let Err(error) = ctx.route_steps(&id, session, route).await
                    {
                        tracing::error!(%error, session = %id, "cannot declare a session's step queryable");
                    }
                }
            }
        }
        let answering = claimed.len();
        drop(claimed);
        ctx.registry.metrics().set_claimed(answering);
        if claims_made > 0 {
            tracing::debug!(
                sessions = claims_made,
                micros = pass.elapsed().as_micros() as u64,
                "claimed sessions"
            );
        }
        if waiting > 0 {
            tracing::info!(
                sessions = waiting,
                "waiting for other servers to give up sessions this one owns"
            );
        }
        ctx.registry.mark_served(Some(generation));
        tokio::select! {
            () = ctx.stop.cancelled() => break,
            changed = membership.changed() => if changed.is_err() { break },
            changed = population.changed() => if changed.is_err() { break },
            changed = claims.changed() => if changed.is_err() { break },
        }
    }
}

/// A step query on the wildcard queryable, on zenoh's receive thread. It answers the
/// sessions this server claims with [`StepRoute::Wildcard`]. Zenoh hands a query that
/// reaches this server to every local queryable that matches it, so the other sessions
/// this server hosts are left to their own queryable (of whichever server claims
/// them); an unknown session or a malformed id is refused here, by the server the live
/// set names for it.
fn on_wildcard_step_query(ctx: &Arc<Context>, query: Query) {
    if ctx.stop.is_cancelled() {
        return;
    }
    let arrived = Instant::now();
    // The key's own copy (a reference count), so that the query can move on.
    let key = query.key_expr().clone();
    let Some(id) = ctx.keys.session_id_of(key.as_str(), Channel::Step) else {
        return refuse_unclaimed_step(ctx, &query, "", arrived);
    };
    if ctx.steps_by_wildcard(id) {
        return on_step_query(ctx, id, query);
    }
    refuse_unclaimed_step(ctx, &query, id, arrived);
}

/// Refuses a step query of session `id` that this server does not host, if the live
/// set names this server for it.
fn refuse_unclaimed_step(ctx: &Arc<Context>, query: &Query, id: &str, arrived: Instant) {
    let Err(error) = ctx.registry.hosted(id) else {
        return;
    };
    if !ctx.registry.membership().owns(id) {
        return;
    }
    let outcome = ctx.registry.step_found(Err(error), &[], Transport::Query);
    answer_step_query(&ctx.registry, query, id, outcome, arrived);
}

/// A step query of a session this server claims, on zenoh's receive thread: answered
/// at once, unless the session is heavy, whose step runs in a task on the blocking
/// pool.
fn on_step_query(ctx: &Arc<Context>, id: &str, query: Query) {
    if ctx.stop.is_cancelled() || !ctx.registry.membership().owns(id) {
        return;
    }
    let arrived = Instant::now();
    ctx.registry.metrics().record_received(Transport::Query);
    let payload = payload_of(&query);
    match ctx.registry.hosted(id) {
        Ok(hosted) if hosted.is_heavy() => {
            let (registry, id) = (Arc::clone(&ctx.registry), id.to_string());
            let task = async move {
                let outcome = Registry::step_on_pool(&registry, &id, payload, Transport::Query).await;
                answer_step_query(&registry, &query, &id, outcome, arrived);
                Registry::prepare_on_pool(&registry, hosted).await;
            };
            ctx.tasks.spawn_on(task, &ctx.runtime);
        }
        found => {
            let prepares = found.as_ref().ok().filter(|hosted| hosted.prepares()).cloned();
            let outcome = ctx.registry.step_found(found, &payload, Transport::Query);
            answer_step_query(&ctx.registry, &query, id, outcome, arrived);
            if let Some(hosted) = prepares {
                ctx.registry.prepare(&hosted);
            }
        }
    }
}

/// A streamed measurement of a session this server claims, on zenoh's receive thread:
/// an ordinary session is stepped and its Command published at once; a heavy one's goes
/// to its worker.
fn on_measurement(ctx: &Arc<Context>, id: &str, sample: &Sample) {
    if ctx.stop.is_cancelled() || !ctx.registry.membership().owns(id) {
        return;
    }
    let arrived = Instant::now();
    ctx.registry.metrics().record_received(Transport::Stream);
    let hosted = match ctx.registry.hosted(id) {
        Ok(hosted) => hosted,
        Err(error) => {
            // Deleted a moment ago: answer at once and forget the stream left over.
            ctx.forget_stream(id);
            ctx.registry.metrics().record_error(error.code());
            let key = ctx.keys.session(id, Channel::Command);
            if let Err(error) = ctx.zenoh.put(key, encode_json(&error.reply(None))).wait() {
                tracing::debug!(%error, session = %id, "could not publish");
            }
            return;
        }
    };
    let stream = match ctx.stream_of(id, &hosted) {
        Ok(stream) => stream,
        Err(error) => {
            tracing::error!(%error, session = %id, "cannot declare the command publisher");
            return;
        }
    };
    let payload = sample.payload().to_bytes();
    if let Some(worker) = &stream.worker {
        if worker.push((arrived, payload.into_owned())).is_err() {
            // Its worker stopped; the next measurement starts a new one.
            ctx.forget_stream(id);
        }
        return;
    }
    let prepares = hosted.prepares().then(|| Arc::clone(&hosted));
    let outcome = ctx.registry.step_found(Ok(hosted), &payload, Transport::Stream);
    publish_command(&ctx.registry, &stream.publisher, id, outcome, arrived);
    if let Some(hosted) = prepares {
        ctx.registry.prepare(&hosted);
    }
}

/// A heavy session's stream worker: steps its queue in order on the blocking pool.
async fn stream_worker(ctx: &Context, id: &str, queue: &StreamQueue, publisher: &Publisher<'static>) {
    loop {
        let (arrived, payload) = tokio::select! {
            _ = ctx.stop.cancelled() => break,
            item = queue.pop() => match item { Some(item) => item, None => break },
        };
        let outcome = Registry::step_on_pool(&ctx.registry, id, payload, Transport::Stream).await;
        publish_command(&ctx.registry, publisher, id, outcome, arrived);
        if let Ok(hosted) = ctx.registry.hosted(id) {
            Registry::prepare_on_pool(&ctx.registry, hosted).await;
        }
    }
}

/// A streamed measurement's arrival time and payload.
type Arrival = (Instant, Vec<u8>);

/// A per-session queue of streamed measurements that drops the oldest when full.
#[derive(Debug, Default)]
struct StreamQueue {
    /// Measurements waiting, with their arrival, oldest first; `None` once closed.
    items: Mutex<Option<VecDeque<Arrival>>>,
    /// Wakes the worker.
    ready: Notify,
}

impl StreamQueue {
    fn new() -> Self {
        Self {
            items: Mutex::new(Some(VecDeque::with_capacity(STREAM_QUEUE))),
            ready: Notify::new(),
        }
    }

    /// Queues a measurement; gives it back if the queue is closed.
    fn push(&self, payload: Arrival) -> Result<(), Arrival> {
        let mut guard = self.items.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        let Some(items) = guard.as_mut() else {
            return Err(payload);
        };
        if items.len() == STREAM_QUEUE {
            items.pop_front();
            tracing::warn!("stream worker behind: oldest measurement dropped");
        }
        items.push_back(payload);
        drop(guard);
        self.ready.notify_one();
        Ok(())
    }

    /// The oldest measurement, waiting for one; `None` once closed.
    async fn pop(&self) -> Option<Arrival> {
        loop {
            {
                let mut guard = self.items.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
                match guard.as_mut() {
                    None => return None,
                    Some(items) => {
                        if let Some(payload) = items.pop_front() {
                            return Some(payload);
                        }
                    }
                }
            }
            self.ready.notified().await;
        }
    }

    fn close(&self) {
        *self.items.lock().unwrap_or_else(std::sync::PoisonError::into_inner) = None;
        self.ready.notify_one();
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
