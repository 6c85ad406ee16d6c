//! The measurement callbacks, the Command publishers, and the heavy sessions' stream
//! workers.

use std::collections::{HashMap, VecDeque};
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};
use std::time::Instant;

use tokio::sync::Notify;
use zenoh::Wait;
use zenoh::pubsub::Publisher;
use zenoh::sample::Sample;
use zmpc_proto::{Channel, encode_json};

use super::Context;
use super::queries::step_reply;
use crate::error::Refused;
use crate::metrics::Transport;
use crate::registry::{self, EncodedCommand, Registry};

/// Measurements a heavy session's stream worker buffers before dropping the oldest.
const STREAM_QUEUE: usize = 8;

/// What streaming needs for one session.
#[derive(Debug, Clone)]
pub(super) struct SessionStream {
    /// Publishes the session's Commands.
    publisher: Arc<Publisher<'static>>,
    /// The queue of the session's worker, for a heavy session.
    worker: Option<Arc<StreamQueue>>,
}

impl Context {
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

    /// Forgets every stream, stopping their workers.
    pub(super) fn close_streams(&self) {
        for stream in self.lock_streams().drain().map(|(_, stream)| stream) {
            if let Some(worker) = stream.worker {
                worker.close();
            }
        }
    }

    /// Forgets the stream of `id`, stopping its worker.
    pub(super) fn forget_stream(&self, id: &str) {
        if let Some(SessionStream {
            worker: Some(worker), ..
        }) = self.lock_streams().remove(id)
        {
            worker.close();
        }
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

/// A streamed measurement of a session this server claims, on zenoh's receive thread:
/// an ordinary session is stepped and its Command published at once; a heavy one's goes
/// to its worker.
pub(super) fn on_measurement(ctx: &Arc<Context>, id: &str, sample: &Sample) {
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
