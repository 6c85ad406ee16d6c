//! Which sessions this server declares keys for, and how their step queries reach it
//! (the module doc of [`super`] says why).

use std::collections::{BTreeSet, HashSet};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, PoisonError};
use std::time::Instant;

use zenoh::liveliness::LivelinessToken;
use zenoh::pubsub::Subscriber;
use zenoh::query::Queryable;
use zmpc_proto::Channel;

use super::queries::on_step_query;
use super::streams::on_measurement;
use super::{Context, contained};
use crate::claims::{Move, next_move};

/// How a claimed session's step queries reach this server.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum StepRoute {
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
pub(super) struct ClaimedSession {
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
    pub(super) fn steps_by_wildcard(&self, id: &str) -> bool {
        self.wildcard_steps
            .read()
            .unwrap_or_else(PoisonError::into_inner)
            .contains(id)
    }

    /// Gives session `id` up: its callbacks stop answering at once, then go, and its
    /// token goes last, so that whoever claims it next starts after this server stopped.
    pub(super) async fn release(&self, id: &str, session: ClaimedSession) {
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
}

/// Claims and gives up sessions as the live set, the sessions and the other servers'
/// claims change (see [`crate::claims`]), until `stop`. After each pass, config writes
/// that waited for it are answered.
pub(super) async fn serve_claims(ctx: &Arc<Context>) {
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
