//! The Zenoh side of the service: queryables for config and step, the measurement
//! subscriber with its per-session workers, and the server's liveliness token.
//!
//! Every query is handled in its own task, so a slow session never delays another. A
//! step whose worst case is heavy (large QPs) runs on the blocking pool. Streamed
//! measurements go to one worker per session, which keeps their order; its queue holds
//! the newest few and drops the oldest, since a late measurement is worth nothing to a
//! cart that has already fallen back.

use std::collections::{HashMap, VecDeque};
use std::future::Future;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use tokio::sync::Notify;
use tokio_util::sync::CancellationToken;
use tokio_util::task::TaskTracker;
use zenoh::Session;
use zenoh::handlers::FifoChannelHandler;
use zenoh::query::{Query, Queryable};
use zenoh::sample::Sample;
use zmpc_proto::{Channel, ErrorReply, KeySpace};

use crate::metrics::Transport;
use crate::registry::Registry;

/// Measurements a session's stream worker buffers before dropping the oldest.
const STREAM_QUEUE: usize = 8;

/// How long `stop` waits for in-flight replies.
const DRAIN_TIMEOUT: Duration = Duration::from_secs(5);

/// The running Zenoh interface. Dropping it without `stop` leaves tasks running.
#[derive(Debug)]
pub struct Bus {
    /// Tells every loop to stop taking work.
    cancel: CancellationToken,
    /// Every task started by the bus, to wait for at shutdown.
    tasks: TaskTracker,
}

/// What the loops share.
#[derive(Debug)]
struct Context {
    /// The zenoh session, for publishing.
    session: Session,
    /// Key expressions under the prefix.
    keys: KeySpace,
    /// The sessions.
    registry: Arc<Registry>,
    /// Tasks, so that `stop` waits for in-flight replies.
    tasks: TaskTracker,
}

/// Declares the queryables, the subscriber and the liveliness token, and starts
/// serving them.
pub async fn start(session: Session, keys: KeySpace, registry: Arc<Registry>) -> zenoh::Result<Bus> {
    let cancel = CancellationToken::new();
    let tasks = TaskTracker::new();
    let config_queryable = session.declare_queryable(keys.all_sessions(Channel::Config)).await?;
    let step_queryable = session.declare_queryable(keys.all_sessions(Channel::Step)).await?;
    let measurements = session
        .declare_subscriber(keys.all_sessions(Channel::Measurement))
        .await?;
    let token = session
        .liveliness()
        .declare_token(keys.server_token(&session.zid().to_string()))
        .await?;
    let context = Arc::new(Context {
        session,
        keys,
        registry,
        tasks: tasks.clone(),
    });

    serve_queries(&context, &cancel, config_queryable, |ctx, query| async move {
        handle_config(&ctx, query).await
    });
    serve_queries(&context, &cancel, step_queryable, |ctx, query| async move {
        handle_step(&ctx, query).await
    });

    let (ctx, stop) = (Arc::clone(&context), cancel.clone());
    tasks.spawn(async move {
        let mut workers: HashMap<String, Arc<StreamQueue>> = HashMap::new();
        loop {
            let sample = tokio::select! {
                _ = stop.cancelled() => break,
                sample = measurements.recv_async() => match sample { Ok(sample) => sample, Err(_) => break },
            };
            dispatch_measurement(&ctx, &mut workers, &stop, sample).await;
        }
        for queue in workers.values() {
            queue.close();
        }
        // Held until the loops end, so that the token disappears when the server stops serving.
        drop(token);
    });
    tasks.close();
    Ok(Bus { cancel, tasks })
}

/// Receives the queries of `queryable` until `stop`, each handled in its own task.
fn serve_queries<Handle, Handling>(
    context: &Arc<Context>,
    stop: &CancellationToken,
    queryable: Queryable<FifoChannelHandler<Query>>,
    handle: Handle,
) where
    Handle: Fn(Arc<Context>, Query) -> Handling + Send + 'static,
    Handling: Future<Output = ()> + Send + 'static,
{
    let (ctx, stop) = (Arc::clone(context), stop.clone());
    context.tasks.spawn(async move {
        loop {
            let query = tokio::select! {
                _ = stop.cancelled() => break,
                query = queryable.recv_async() => match query { Ok(query) => query, Err(_) => break },
            };
            ctx.tasks.spawn(handle(Arc::clone(&ctx), query));
        }
    });
}

impl Bus {
    /// Stops taking work, then waits (bounded) for in-flight replies. The queryables and
    /// the subscriber are undeclared as their loops end.
    pub async fn stop(self) {
        self.cancel.cancel();
        if tokio::time::timeout(DRAIN_TIMEOUT, self.tasks.wait()).await.is_err() {
            tracing::warn!("in-flight zenoh replies did not finish within {DRAIN_TIMEOUT:?}");
        }
    }
}

fn encode<T: serde::Serialize>(value: &T) -> Vec<u8> {
    // Serialising these plain structs cannot fail; an empty payload would be refused by
    // every client as undecodable rather than misread.
    serde_json::to_vec(value).unwrap_or_default()
}

async fn reply_error(query: &Query, reply: &ErrorReply) {
    if let Err(error) = query.reply_err(encode(reply)).await {
        tracing::debug!(%error, "could not send an error reply");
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
    let payload = query
        .payload()
        .map(|bytes| bytes.to_bytes().into_owned())
        .unwrap_or_default();
    (id, payload)
}

async fn handle_config(ctx: &Context, query: Query) {
    let (id, payload) = session_and_payload(ctx, &query, Channel::Config);
    let id = id.as_str();
    let result = if payload.is_empty() {
        ctx.registry.config(id).map(|config| encode(&config))
    } else {
        ctx.registry
            .configure(id, &payload)
            .await
            .map(|(info, _)| encode(&info))
    };
    match result {
        Ok(bytes) => {
            if let Err(error) = query.reply(query.key_expr().clone(), bytes).await {
                tracing::debug!(%error, session = %id, "could not send a config reply");
            }
        }
        Err(error) => {
            ctx.registry.metrics().record_error(error.code());
            tracing::info!(session = %id, code = %error.code(), %error, "config refused");
            reply_error(&query, &error.reply(None)).await;
        }
    }
}

async fn handle_step(ctx: &Context, query: Query) {
    let (id, payload) = session_and_payload(ctx, &query, Channel::Step);
    let id = id.as_str();
    match Registry::step_on_pool(&ctx.registry, id, payload, Transport::Query).await {
        Ok(command) => {
            if let Err(error) = query.reply(query.key_expr().clone(), encode(&command)).await {
                tracing::debug!(%error, session = %id, "could not send a step reply");
            }
        }
        Err((seq, error)) => {
            tracing::debug!(session = %id, ?seq, code = %error.code(), %error, "step refused");
            reply_error(&query, &error.reply(seq)).await;
        }
    }
}

/// A per-session queue of streamed measurements that drops the oldest when full.
#[derive(Debug, Default)]
struct StreamQueue {
    /// Payloads waiting, oldest first; `None` once closed.
    items: Mutex<Option<VecDeque<Vec<u8>>>>,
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

    /// Queues a payload; gives it back if the queue is closed.
    fn push(&self, payload: Vec<u8>) -> Result<(), Vec<u8>> {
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

    /// The oldest payload, waiting for one; `None` once closed.
    async fn pop(&self) -> Option<Vec<u8>> {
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

async fn publish(ctx: &Context, id: &str, bytes: Vec<u8>) {
    let key = ctx.keys.session(id, Channel::Command);
    if let Err(error) = ctx.session.put(key, bytes).await {
        tracing::debug!(%error, session = %id, "could not publish");
    }
}

async fn dispatch_measurement(
    ctx: &Arc<Context>,
    workers: &mut HashMap<String, Arc<StreamQueue>>,
    stop: &CancellationToken,
    sample: Sample,
) {
    let key = sample.key_expr().as_str();
    let Some(id) = ctx.keys.session_id_of(key, Channel::Measurement).map(str::to_string) else {
        return;
    };
    if let Err(error) = ctx.registry.session(&id) {
        // Unknown or malformed id: answer at once and forget any worker left over.
        if let Some(queue) = workers.remove(&id) {
            queue.close();
        }
        ctx.registry.metrics().record_error(error.code());
        publish(ctx, &id, encode(&error.reply(None))).await;
        return;
    }
    let mut payload = sample.payload().to_bytes().into_owned();
    if let Some(queue) = workers.get(&id) {
        match queue.push(payload) {
            Ok(()) => return,
            Err(returned) => payload = returned,
        }
    }
    let queue = Arc::new(StreamQueue::new());
    let _ = queue.push(payload);
    workers.insert(id.clone(), Arc::clone(&queue));
    // Workers of deleted sessions are closed when a measurement next names them; bound
    // the map in case it never does.
    if workers.len() > 2 * ctx.registry.len() + 16 {
        workers.retain(|id, queue| {
            let keep = ctx.registry.contains(id);
            if !keep {
                queue.close();
            }
            keep
        });
    }
    let (worker_ctx, stop) = (Arc::clone(ctx), stop.clone());
    ctx.tasks.spawn(async move {
        let command_key = worker_ctx.keys.session(&id, Channel::Command);
        let publisher = match worker_ctx.session.declare_publisher(command_key).express(true).await {
            Ok(publisher) => publisher,
            Err(error) => {
                tracing::error!(%error, session = %id, "cannot declare the command publisher");
                queue.close();
                return;
            }
        };
        loop {
            let payload = tokio::select! {
                _ = stop.cancelled() => break,
                payload = queue.pop() => match payload { Some(payload) => payload, None => break },
            };
            let bytes = match Registry::step_on_pool(&worker_ctx.registry, &id, payload, Transport::Stream).await {
                Ok(command) => encode(&command),
                Err((seq, error)) => encode(&error.reply(seq)),
            };
            if let Err(error) = publisher.put(bytes).await {
                tracing::debug!(%error, session = %id, "could not publish a command");
            }
        }
    });
}
