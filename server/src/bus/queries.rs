//! The config, tune and step queries, and their replies.

use std::sync::Arc;
use std::time::Instant;

use zenoh::Wait;
use zenoh::query::Query;
use zmpc_proto::{Channel, encode_json};

use super::Context;
use crate::error::Refused;
use crate::metrics::Transport;
use crate::registry::{EncodedCommand, Registry};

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
pub(super) async fn handle_config(ctx: &Context, query: Query) {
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
pub(super) fn step_reply(
    interface: &'static str,
    id: &str,
    outcome: Result<EncodedCommand, Refused>,
) -> Result<Vec<u8>, Vec<u8>> {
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

/// A step query on the wildcard queryable, on zenoh's receive thread. It answers the
/// sessions this server claims with [`StepRoute::Wildcard`](super::claiming::StepRoute::Wildcard). Zenoh hands a query that
/// reaches this server to every local queryable that matches it, so the other sessions
/// this server hosts are left to their own queryable (of whichever server claims
/// them); an unknown session or a malformed id is refused here, by the server the live
/// set names for it.
pub(super) fn on_wildcard_step_query(ctx: &Arc<Context>, query: Query) {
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
pub(super) fn on_step_query(ctx: &Arc<Context>, id: &str, query: Query) {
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
