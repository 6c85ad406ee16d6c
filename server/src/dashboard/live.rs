//! The live view of a session: Server-Sent Events, ten a second, each with the samples
//! answered since the last one, as the plots take them; the first one with the whole
//! recording.
//!
//! The view costs the control path one lock of the session per event, held to copy the
//! wire bytes of at most [`MAX_LIVE_POINTS`] samples of its recording
//! ([`MAX_LIVE_HISTORY_POINTS`] for the first event); they are decoded and the points
//! built after it is released, with the outputs y = C·x from the recording's own
//! [`OutputMap`]. At most [`MAX_LIVE_VIEWS`] views are open at once on a server.

use std::convert::Infallible;
use std::sync::Arc;
use std::time::Duration;

use axum::extract::{Path, State};
use axum::response::sse::{Event, KeepAlive, Sse};
use futures_util::Stream;
use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use tokio_util::sync::CancellationToken;
use zmpc_proto::limits::{MAX_LIVE_HISTORY_POINTS, MAX_LIVE_POINTS};
use zmpc_proto::{LivePoint, LiveUpdate};
use zmpc_recording::OutputMap;

use crate::error::{Refused, ServiceError};
use crate::recorder::unix_ns;
use crate::registry::LiveSamples;

use super::DashboardState;

/// The most live views open at once on one server.
pub const MAX_LIVE_VIEWS: usize = 32;

/// How often a live view sends an event.
const LIVE_PERIOD: Duration = Duration::from_millis(100);

/// The open live views and the server's stop, which ends them.
#[derive(Debug, Clone)]
pub struct LiveViews {
    slots: Arc<Semaphore>,
    stop: CancellationToken,
}

impl LiveViews {
    /// Views that end when `stop` is cancelled.
    pub fn new(stop: CancellationToken) -> Self {
        Self {
            slots: Arc::new(Semaphore::new(MAX_LIVE_VIEWS)),
            stop,
        }
    }
}

/// `GET /api/v1/sessions/{id}/live`: an `update` event every 100 ms with the samples
/// answered since the last one; an `end` event when the session is gone.
pub(super) async fn live(
    State(state): State<DashboardState>,
    Path(id): Path<String>,
) -> Result<Sse<impl Stream<Item = Result<Event, Infallible>>>, Refused> {
    let registry = Arc::clone(&state.registry);
    registry.hosted(&id)?;
    let permit = Arc::clone(&state.live_views.slots).try_acquire_owned().map_err(|_| {
        ServiceError::QuotaExceeded(format!(
            "{MAX_LIVE_VIEWS} live views are open on this server, its limit; close one"
        ))
    })?;
    let stop = state.live_views.stop.clone();
    let mut ticks = tokio::time::interval(LIVE_PERIOD);
    ticks.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let view = LiveView {
        from: 0,
        ended: false,
        _permit: permit,
    };
    let stream = futures_util::stream::unfold((view, ticks), move |(mut view, mut ticks)| {
        let registry = Arc::clone(&registry);
        let id = id.clone();
        let stop = stop.clone();
        async move {
            if view.ended {
                return None;
            }
            tokio::select! {
                () = stop.cancelled() => return None,
                _ = ticks.tick() => {}
            }
            let most = if view.from == 0 {
                MAX_LIVE_HISTORY_POINTS
            } else {
                MAX_LIVE_POINTS
            };
            let event = match registry.live_samples(&id, view.from, most) {
                Ok(samples) => {
                    view.from = samples.next;
                    update_event(&live_update(samples))
                }
                Err(error) => {
                    view.ended = true;
                    Event::default().event("end").data(error.to_string())
                }
            };
            Some((Ok(event), (view, ticks)))
        }
    });
    Ok(Sse::new(stream).keep_alive(KeepAlive::default()))
}

/// Where a live view is, and its slot.
struct LiveView {
    from: u64,
    ended: bool,
    _permit: OwnedSemaphorePermit,
}

fn update_event(update: &LiveUpdate) -> Event {
    match String::from_utf8(zmpc_proto::encode_json(update)) {
        Ok(json) if !json.is_empty() => Event::default().event("update").data(json),
        _ => Event::default().event("end").data("the update could not be encoded"),
    }
}

/// The live update of `samples`: a point for each answered sample, with y = C·x of the
/// state the controller used (its estimate, or the measured state).
fn live_update(samples: LiveSamples) -> LiveUpdate {
    // A plant the session was built from always has its outputs; none otherwise.
    let outputs = OutputMap::new(&samples.plant).ok();
    let p = outputs.as_ref().map_or(0, OutputMap::n_outputs);
    let points = samples
        .samples
        .steps()
        .iter()
        .filter_map(|step| {
            let (command, measurement) = (step.command.as_ref()?, &step.measurement);
            let x = command
                .state_estimate
                .clone()
                .unwrap_or_else(|| measurement.state.clone());
            Some(LivePoint {
                seq: measurement.seq,
                at_ms: step.received_ns as f64 * 1e-6,
                y: outputs.as_ref().map_or_else(Vec::new, |outputs| outputs.of(&x)),
                r: measurement.reference.leading(p).to_vec(),
                x,
                measured: measurement.measured.clone(),
                u: command.u.clone(),
                du: command.du.clone(),
                solve_us: command.solve_ns as f64 * 1e-3,
                status: command.status,
            })
        })
        .collect();
    LiveUpdate {
        steps: samples.steps,
        errors: samples.errors,
        now_ms: unix_ns() as f64 * 1e-6,
        points,
    }
}
