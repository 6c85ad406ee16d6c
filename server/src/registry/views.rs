//! What the admin interfaces read of the sessions: a config, a status with live
//! statistics, the list, a recording, and the samples of the dashboard's live view.

use std::sync::Arc;

use zmpc_proto::{ConfigChange, Plant, SessionConfig, SessionList, SessionListEntry, SessionStatus};
use zmpc_recording::Recording;

use crate::error::ServiceError;
use crate::metrics::{SessionInnovation, SessionMetrics};
use crate::recorder::{Snapshot, unix_ns};

use super::Registry;
use super::hosted::Hosted;

/// A session's samples for the live view, and what goes with them.
#[derive(Debug)]
pub struct LiveSamples {
    /// Steps answered so far.
    pub steps: u64,
    /// Measurements refused so far.
    pub errors: u64,
    /// The samples asked for, oldest first, as their bytes ([`Snapshot::steps`]
    /// decodes them).
    pub samples: Snapshot,
    /// The index to ask from next.
    pub next: u64,
    /// The plant the session answers for, whose outputs the view plots.
    pub plant: Plant,
}

impl Registry {
    /// The current config of session `id`, with all defaults filled in.
    pub fn config(&self, id: &str) -> Result<SessionConfig, ServiceError> {
        Ok(self.hosted(id)?.lock()?.info.config.clone())
    }

    /// The SessionInfo of `id` with live statistics.
    pub fn status(&self, id: &str) -> Result<SessionStatus, ServiceError> {
        let hosted = self.hosted(id)?;
        let state = hosted.lock()?;
        let mut stats = state.stats();
        stats.last_command = stats.last_command.map(|command| self.signed(command));
        let mut info = state.info.clone();
        info.warnings = state.warnings();
        Ok(SessionStatus {
            info,
            stats,
            owner: self.membership.owner_of(id),
        })
    }

    /// Every session with its counters, ordered by id.
    pub fn list(&self) -> SessionList {
        let now_ns = unix_ns();
        let sessions = self
            .sessions()
            .into_iter()
            .filter_map(|(id, hosted)| {
                let state = hosted.lock().ok()?;
                Some(SessionListEntry {
                    steps: state.steps,
                    errors: state.errors,
                    activity: state.activity(now_ns),
                    spectral_radius: state.info.spectral_radius,
                    warnings: state.warnings(),
                    owner: self.membership.owner_of(&id),
                    id,
                })
            })
            .collect();
        SessionList { sessions }
    }

    /// Each session's CPU seconds, and each measured state's mean NIS in the
    /// estimating sessions, by session id.
    pub fn session_metrics(&self) -> SessionMetrics {
        let mut metrics = SessionMetrics::default();
        for (session, hosted) in self.sessions() {
            metrics.cpu_seconds.push((session.clone(), hosted.cpu_seconds()));
            let Ok(state) = hosted.lock() else { continue };
            let Some((states, samples)) = state.innovation_by_state() else {
                continue;
            };
            if samples > 0 {
                metrics
                    .innovations
                    .extend(states.into_iter().map(|state| SessionInnovation {
                        session: session.clone(),
                        state: state.name,
                        nis: state.nis,
                    }));
            }
        }
        metrics
    }

    /// The sessions, ordered by id, each to be locked on its own.
    fn sessions(&self) -> Vec<(String, Arc<Hosted>)> {
        self.read()
            .iter()
            .map(|(id, hosted)| (id.clone(), Arc::clone(hosted)))
            .collect()
    }

    /// Forgets the controller state of `id`: the next step takes Δx = 0, u(k−1) = 0, and
    /// any seq is accepted.
    pub fn reset(&self, id: &str) -> Result<(), ServiceError> {
        let hosted = self.hosted(id)?;
        let mut state = hosted.lock()?;
        state.controller.reset();
        let config = state.info.config.clone();
        state.recorder.log_change(ConfigChange::Reset, config);
        Ok(())
    }

    /// The recording of session `id`: its last samples and the configuration changes
    /// among them. The samples are shared under the session's lock and copied after.
    pub fn recording(&self, id: &str) -> Result<Recording, ServiceError> {
        let snapshot = self.hosted(id)?.lock()?.recorder.snapshot();
        Ok(snapshot.recording())
    }

    /// What the live view of session `id` reads from sample index `from` on (0 at
    /// first), taken under the session's lock: the bytes of the samples since,
    /// decimated to `most`, the counters and the plant they were answered for.
    pub fn live_samples(&self, id: &str, from: u64, most: usize) -> Result<LiveSamples, ServiceError> {
        let hosted = self.hosted(id)?;
        let state = hosted.lock()?;
        let (samples, next) = state.recorder.since(from, most);
        Ok(LiveSamples {
            steps: state.steps,
            errors: state.errors,
            samples,
            next,
            plant: state.info.config.plant.clone(),
        })
    }
}
