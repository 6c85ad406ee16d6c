//! The step's hot path: a Measurement's payload, checked against the session's step
//! rate, through the seq rules and the controller, to the Command's bytes, recorded as
//! they are sent. Nothing here allocates but the decoded Measurement and the encoded
//! Command.

use std::sync::Arc;

use zmpc_control::Refusal;
use zmpc_proto::{Command, Measurement, SolveStatus, decode_json, encode_json, limits::MAX_PAYLOAD_BYTES};

use crate::error::{Refused, ServiceError};
use crate::metrics::Transport;
use crate::recorder::unix_ns;

use super::Registry;
use super::hosted::Hosted;

/// A step's reply: its Command, encoded once as the wire carries it, and recorded as
/// such.
#[derive(Debug, Clone)]
pub struct EncodedCommand(pub(super) Vec<u8>);

impl EncodedCommand {
    /// The JSON bytes.
    pub fn into_bytes(self) -> Vec<u8> {
        self.0
    }
}

impl Registry {
    /// Counts a refusal in the metrics and pairs it with the seq, for the error reply.
    fn refused(&self, seq: Option<u64>, error: ServiceError) -> Refused {
        self.metrics.record_error(error.code());
        Refused { seq, error }
    }

    /// Decodes a Measurement payload and steps the session a lookup found, here on the
    /// calling thread, or refuses the lookup's error. For ordinary sessions; see
    /// [`Registry::step_on_pool`].
    pub fn step_found(
        &self,
        found: Result<Arc<Hosted>, ServiceError>,
        payload: &[u8],
        transport: Transport,
    ) -> Result<EncodedCommand, Refused> {
        let hosted = found.map_err(|error| self.refused(None, error))?;
        self.step_payload(&hosted, payload, transport)
    }

    /// The preparation phase of `hosted`'s next step, once its Command has left: the
    /// nonlinear law's linearisation and condensing (nothing for other sessions).
    pub fn prepare(&self, hosted: &Hosted) {
        if hosted.prepares()
            && let Ok(mut state) = hosted.lock()
        {
            hosted.counting_cpu(|| state.controller.prepare());
        }
    }

    /// [`Registry::prepare`] on the blocking pool, for a heavy session.
    pub async fn prepare_on_pool(registry: &Arc<Registry>, hosted: Arc<Hosted>) {
        if hosted.prepares() {
            let registry = Arc::clone(registry);
            // A failed task has nothing to report: the next step prepares itself.
            let _ = tokio::task::spawn_blocking(move || registry.prepare(&hosted)).await;
        }
    }

    /// Decodes a Measurement payload and steps `hosted`.
    fn step_payload(&self, hosted: &Hosted, payload: &[u8], transport: Transport) -> Result<EncodedCommand, Refused> {
        let received_ns = unix_ns();
        let measurement: Measurement = match decode_json(payload, MAX_PAYLOAD_BYTES) {
            Ok(measurement) => measurement,
            Err(error) => {
                let error = ServiceError::decode("Measurement", error);
                if let Ok(mut state) = hosted.lock() {
                    state.count_error(error.code());
                }
                return Err(self.refused(None, error));
            }
        };
        let seq = measurement.seq;
        self.step_hosted(hosted, &measurement, payload, received_ns, transport)
            .map_err(|error| self.refused(Some(seq), error))
    }

    /// Decodes a Measurement payload and steps session `id`, on the right pool: inline
    /// for ordinary sessions, on the blocking pool for sessions whose worst-case step is
    /// heavy (large QPs), so that no async worker stalls.
    pub async fn step_on_pool(
        registry: &Arc<Registry>,
        id: &str,
        payload: Vec<u8>,
        transport: Transport,
    ) -> Result<EncodedCommand, Refused> {
        let hosted = match registry.hosted(id) {
            Ok(hosted) if hosted.is_heavy() => hosted,
            found => return registry.step_found(found, &payload, transport),
        };
        let registry = Arc::clone(registry);
        tokio::task::spawn_blocking(move || registry.step_payload(&hosted, &payload, transport))
            .await
            .unwrap_or_else(|error| {
                Err(Refused {
                    seq: None,
                    error: ServiceError::Internal(error.to_string()),
                })
            })
    }

    /// Steps `hosted` with a Measurement received at `received_ns` (decoded from
    /// `payload`), applying the seq rules: a repeat of the last seq gets the same
    /// Command, an older seq is stale, and after a gap in seq the step takes Δx = 0. A
    /// refused Measurement leaves the controller untouched. An answered one goes into
    /// the session's recording as its payload, with the Command as it is sent.
    fn step_hosted(
        &self,
        hosted: &Hosted,
        measurement: &Measurement,
        payload: &[u8],
        received_ns: u64,
        transport: Transport,
    ) -> Result<EncodedCommand, ServiceError> {
        if let Err(over) = hosted.step_rate.admit(self.clock.now_ns()) {
            let error = ServiceError::RateLimited {
                per_second: hosted.step_rate.per_second().unwrap_or(f64::INFINITY),
                burst: self.limits.step_burst,
                retry_after: over.retry_after,
            };
            hosted.lock()?.count_error(error.code());
            return Err(error);
        }
        let mut state = hosted.lock()?;
        let command = match hosted.counting_cpu(|| state.controller.answer(measurement)) {
            // A repeated seq: the same Command again, nothing solved, nothing counted.
            Ok(answer) if answer.replayed => return Ok(EncodedCommand(encode_json(&self.signed(answer.command)))),
            Ok(answer) => self.signed(answer.command),
            Err(refusal) => {
                let error = match refusal {
                    Refusal::Stale { seq, last } => ServiceError::StaleMeasurement { seq, last },
                    Refusal::Step(error) => ServiceError::BadMeasurement(error),
                };
                state.count_error(error.code());
                return Err(error);
            }
        };
        let solve_ns = command.solve_ns;
        state.steps += 1;
        state.record_solve(solve_ns);
        if let Some(slot) = SolveStatus::ALL.iter().position(|status| *status == command.status) {
            state.statuses[slot] += 1;
        }
        let encoded = encode_json(&command);
        let sent_ns = unix_ns();
        state.last_step_ns = Some(sent_ns);
        state.recorder.push(payload, received_ns, &encoded, sent_ns);
        drop(state);
        self.metrics.record_step(transport, solve_ns);
        Ok(EncodedCommand(encoded))
    }

    /// `command` with this server's zenoh id as its `server`.
    pub(super) fn signed(&self, mut command: Command) -> Command {
        command.server = Some(self.membership.self_id().to_string());
        command
    }
}
