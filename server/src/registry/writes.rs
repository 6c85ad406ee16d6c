//! Config writes: create, replace, tune and delete through this server, and the other
//! servers' writes applied here. Every write is persisted before it is swapped in, and
//! ordered by its HLC stamp: the last writer wins, and a delete leaves a tombstone that
//! counts as a write.

use std::sync::Arc;
use std::sync::atomic::Ordering;

use zenoh::time::{NTP64, Timestamp};
use zmpc_control::{ConfigError, ControlLaw, SessionController};
use zmpc_proto::{
    ConfigChange, ConfigRecord, SessionConfig, SessionInfo, SessionTune, decode_json, limits::MAX_PAYLOAD_BYTES,
    validate_session_id,
};

use crate::error::ServiceError;
use crate::recorder::Recorder;
use crate::store::StoredRecord;

use super::Registry;
use super::hosted::{Hosted, build, check_sample_time, footprint_of, is_heavy, new_hosted};

/// The stamp a write takes: `proposed` (a fresh HLC timestamp), or just after the
/// stored record's stamp when that is not older, so that a write this server accepts
/// always supersedes what it holds, as an HLC update would make it.
fn later_stamp(proposed: Timestamp, stored: Option<&StoredRecord>) -> Timestamp {
    match stored.and_then(|record| record.stamp.as_deref()).and_then(parse_stamp) {
        Some(stored) if stored >= proposed => Timestamp::new(NTP64(stored.get_time().0 + 1), *proposed.get_id()),
        _ => proposed,
    }
}

/// A store failure, as the internal error it is to every interface.
fn store_error(error: crate::store::StoreError) -> ServiceError {
    ServiceError::Internal(error.to_string())
}

/// Whether a tune from `a` to `b` keeps the controller's dimensions, as a tune does.
fn same_model(a: &SessionConfig, b: &SessionConfig) -> bool {
    let nonlinear_model = |config: &SessionConfig| config.nonlinear.as_ref().map(|c| (c.horizon, c.substeps));
    a.plant == b.plant && a.ts == b.ts && a.np == b.np && a.nc == b.nc && nonlinear_model(a) == nonlinear_model(b)
}

/// A stored or received stamp; an unreadable one orders as the oldest.
fn parse_stamp(text: &str) -> Option<Timestamp> {
    text.parse().ok()
}

/// The record a write leaves for the other servers.
fn record_of(id: &str, config: Option<SessionConfig>, stamp: Timestamp, tune: bool) -> ConfigRecord {
    ConfigRecord {
        id: id.to_string(),
        config,
        stamp: stamp.to_string(),
        tune,
    }
}

impl Registry {
    /// Creates or replaces session `id` from a config payload, as a write stamped
    /// `stamp`. The config is validated and checked against the quotas, then persisted,
    /// then swapped in (resetting the controller state, but not the step rate). Returns
    /// the SessionInfo, whether the session was created, and the record for the other
    /// servers.
    pub async fn configure(
        self: &Arc<Self>,
        id: &str,
        payload: &[u8],
        stamp: Timestamp,
    ) -> Result<(SessionInfo, bool, ConfigRecord), ServiceError> {
        validate_session_id(id).map_err(ServiceError::BadSessionId)?;
        let config: SessionConfig =
            decode_json(payload, MAX_PAYLOAD_BYTES).map_err(|error| ServiceError::decode("config", error))?;
        let _writing = self.config_writes.lock().await;
        self.check_session_count(id)?;
        let registry = Arc::clone(self);
        let owned_id = id.to_string();
        // Building a controller for a large horizon and persisting both take
        // milliseconds: keep them off the async workers. Writes are serialised, so at
        // most one session over the budget is ever built, and then dropped.
        let hosted = tokio::task::spawn_blocking(move || {
            let (controller, info) = build(&owned_id, &config)?;
            let hosted = registry.replacement(&owned_id, controller, info);
            registry.check_footprint(&owned_id, hosted.footprint_bytes())?;
            check_sample_time(hosted.lock()?.controller.controller())?;
            let stamp = registry.persist(&owned_id, &hosted.lock()?.info.config, stamp)?;
            Ok::<_, ServiceError>((hosted, stamp))
        })
        .await
        .map_err(|error| ServiceError::Internal(error.to_string()))??;
        let (hosted, stamp) = hosted;
        let info = hosted.lock()?.info.clone();
        let created = self.swap_in(id, hosted);
        tracing::info!(session = %id, created, "session configured");
        let record = record_of(id, Some(info.config.clone()), stamp, false);
        Ok((info, created, record))
    }

    /// The session that replaces `id` (or creates it) with `controller`, its step rate
    /// carried over from the running session so that a replace does not refill the
    /// rate's bucket. Its recording starts empty; [`Registry::swap_in`] carries the
    /// running one's over.
    fn replacement(&self, id: &str, controller: SessionController, info: SessionInfo) -> Arc<Hosted> {
        let step_rate = self.limits.step_rate(info.config.ts);
        let step_rate = match self.read().get(id) {
            Some(previous) => step_rate.carrying(&previous.step_rate),
            None => step_rate,
        };
        let recorder = Recorder::new(
            self.limits.recording_seconds,
            controller.controller(),
            ConfigChange::Configure,
        );
        new_hosted(controller, info, step_rate, recorder)
    }

    /// Writes `config` as session `id`'s with a stamp after the stored one's; returns
    /// the stamp written. Blocks.
    fn persist(&self, id: &str, config: &SessionConfig, stamp: Timestamp) -> Result<Timestamp, ServiceError> {
        let stamp = later_stamp(stamp, self.store.record(id).map_err(store_error)?.as_ref());
        self.write_config(id, config, &stamp.to_string())?;
        Ok(stamp)
    }

    /// Writes `config` as session `id`'s with `stamp`, as it stands. Blocks.
    fn write_config(&self, id: &str, config: &SessionConfig, stamp: &str) -> Result<(), ServiceError> {
        let json = String::from_utf8(zmpc_proto::encode_json(config))
            .ok()
            .filter(|json| !json.is_empty())
            .ok_or_else(|| ServiceError::Internal("the config could not be encoded".to_string()))?;
        self.store.put(id, &json, stamp).map_err(store_error)?;
        Ok(())
    }

    /// Puts `hosted` in the map as session `id`, with the replaced session's recording
    /// (taken between two of its steps); returns whether it is new.
    fn swap_in(&self, id: &str, hosted: Arc<Hosted>) -> bool {
        let mut sessions = self.write();
        let previous = sessions.insert(id.to_string(), Arc::clone(&hosted));
        if let Some(previous) = &previous
            && let (Ok(mut old), Ok(mut new)) = (previous.lock(), hosted.lock())
        {
            let new = &mut *new;
            std::mem::swap(&mut new.recorder, &mut old.recorder);
            new.recorder
                .reconfigure(new.controller.controller(), ConfigChange::Configure);
        }
        self.publish_population(&sessions);
        previous.is_none()
    }

    /// Retunes session `id` from a SessionTune payload, between two steps: the tuned
    /// config is validated, checked against the memory budget and persisted, then its
    /// controller takes over the running one's memory under the session's lock (so no
    /// step in between is lost). A tune naming `plant`, `ts`, `np` or `nc` is refused as
    /// `bad_config` naming that field; a refused tune leaves the session untouched.
    /// Returns the new SessionInfo and the record for the other servers.
    pub async fn tune(
        self: &Arc<Self>,
        id: &str,
        payload: &[u8],
        stamp: Timestamp,
    ) -> Result<(SessionInfo, ConfigRecord), ServiceError> {
        let tune: SessionTune =
            decode_json(payload, MAX_PAYLOAD_BYTES).map_err(|error| match SessionTune::fixed_field(&error) {
                Some(field) => ServiceError::BadConfig(ConfigError::field(
                    field,
                    "a tune cannot change the model's dimensions or discretisation; replace the config with PUT",
                )),
                None => ServiceError::decode("tune", error),
            })?;
        let hosted = self.hosted(id)?;
        let _writing = self.config_writes.lock().await;
        let config = hosted
            .lock()?
            .info
            .config
            .tuned(&tune)
            .map_err(|error| ServiceError::BadConfig(ConfigError::field(error.field, error.reason)))?;
        let registry = Arc::clone(self);
        let owned_id = id.to_string();
        let tuned = tokio::task::spawn_blocking(move || {
            let tuned = ControlLaw::new(&config).map_err(ServiceError::BadConfig)?;
            // A model's new parameters must make a valid estimator too, before anything
            // is persisted (the retune builds it again on the new model).
            if let Some(estimator) = &config.estimator {
                tuned.estimator(estimator).map_err(ServiceError::BadConfig)?;
            }
            let info = tuned.info(&owned_id);
            // The budget is checked with the tuned controller's arrays and recording in
            // place of the running one's, before anything is persisted.
            let retuned_footprint = {
                let state = hosted.lock()?;
                footprint_of(&state.controller, 0) - state.controller.controller().footprint_bytes()
                    + tuned.footprint_bytes()
                    + Recorder::footprint_for(registry.limits.recording_seconds, &tuned)
            };
            registry.check_footprint(&owned_id, retuned_footprint)?;
            check_sample_time(&tuned)?;
            let stamp = registry.persist(&owned_id, &info.config, stamp)?;
            Ok::<_, ServiceError>((tuned, info, stamp))
        })
        .await
        .map_err(|error| ServiceError::Internal(error.to_string()))??;
        let (tuned, info, stamp) = tuned;
        self.retune_hosted(&*self.hosted(id)?, tuned, &info)?;
        tracing::info!(session = %id, "session retuned");
        let record = record_of(id, Some(info.config.clone()), stamp, true);
        Ok((info, record))
    }

    /// Hands `hosted`'s memory to the `tuned` controller under its lock.
    fn retune_hosted(&self, hosted: &Hosted, tuned: ControlLaw, info: &SessionInfo) -> Result<(), ServiceError> {
        {
            let mut state = hosted.lock()?;
            let heavy = is_heavy(&tuned);
            state
                .controller
                .retune(tuned)
                .map_err(|error| ServiceError::Internal(error.to_string()))?;
            state.info = info.clone();
            let state = &mut *state;
            state
                .recorder
                .reconfigure(state.controller.controller(), ConfigChange::Tune);
            hosted.heavy.store(heavy, Ordering::Relaxed);
            hosted.footprint_bytes.store(
                footprint_of(&state.controller, state.recorder.footprint_bytes()),
                Ordering::Relaxed,
            );
        }
        self.publish_population(&self.read());
        Ok(())
    }

    /// Removes session `id`, from the store first, leaving a tombstone stamped
    /// `stamp`. Returns the record for the other servers.
    pub async fn delete(self: &Arc<Self>, id: &str, stamp: Timestamp) -> Result<ConfigRecord, ServiceError> {
        self.hosted(id)?;
        let _writing = self.config_writes.lock().await;
        let registry = Arc::clone(self);
        let owned_id = id.to_string();
        let stamp = tokio::task::spawn_blocking(move || registry.bury(&owned_id, stamp))
            .await
            .map_err(|error| ServiceError::Internal(error.to_string()))??;
        if self.remove(id) {
            Ok(record_of(id, None, stamp, false))
        } else {
            Err(ServiceError::UnknownSession(id.to_string()))
        }
    }

    /// Deletes `id` from the store with a tombstone after the stored stamp; returns the
    /// tombstone's stamp. Blocks.
    fn bury(&self, id: &str, stamp: Timestamp) -> Result<Timestamp, ServiceError> {
        let stamp = later_stamp(stamp, self.store.record(id).map_err(store_error)?.as_ref());
        self.store.delete(id, &stamp.to_string()).map_err(store_error)?;
        Ok(stamp)
    }

    /// Takes session `id` out of the map; returns whether it was there.
    fn remove(&self, id: &str) -> bool {
        let mut sessions = self.write();
        let removed = sessions.remove(id).is_some();
        self.publish_population(&sessions);
        removed
    }

    /// Applies another server's write if it is newer than what this server holds (the
    /// last writer wins, by HLC stamp; deletes leave tombstones): a config replaces the
    /// session (a tune hands over the controller's memory when the dimensions allow), a
    /// delete removes it. Quotas are not checked: the server that accepted the write
    /// checked its own, and refusing here would lose an acknowledged config. Returns
    /// whether the record was newer.
    pub async fn apply(self: &Arc<Self>, record: ConfigRecord) -> Result<bool, ServiceError> {
        validate_session_id(&record.id).map_err(ServiceError::BadSessionId)?;
        let stamp = parse_stamp(&record.stamp).ok_or_else(|| {
            ServiceError::BadConfig(ConfigError::field("stamp", "not a zenoh timestamp <ntp64>/<id>"))
        })?;
        let _writing = self.config_writes.lock().await;
        let registry = Arc::clone(self);
        tokio::task::spawn_blocking(move || registry.apply_blocking(&record, stamp))
            .await
            .map_err(|error| ServiceError::Internal(error.to_string()))?
    }

    fn apply_blocking(&self, record: &ConfigRecord, stamp: Timestamp) -> Result<bool, ServiceError> {
        let stored = self.store.record(&record.id).map_err(store_error)?;
        if stored
            .as_ref()
            .and_then(|stored| stored.stamp.as_deref())
            .and_then(parse_stamp)
            .is_some_and(|stored| stored >= stamp)
        {
            return Ok(false);
        }
        let id = record.id.as_str();
        let Some(config) = &record.config else {
            self.store.delete(id, &record.stamp).map_err(store_error)?;
            self.remove(id);
            tracing::info!(session = %id, "session deleted by another server");
            return Ok(true);
        };
        let running = self.read().get(id).cloned();
        let retunable = match (&running, record.tune) {
            // The lock is released before the retune takes it again.
            (Some(hosted), true) => same_model(&hosted.lock()?.info.config, config),
            _ => false,
        };
        if let (true, Some(hosted)) = (retunable, &running) {
            let tuned = ControlLaw::new(config).map_err(ServiceError::BadConfig)?;
            let info = tuned.info(id);
            self.write_config(id, &info.config, &record.stamp)?;
            self.retune_hosted(hosted, tuned, &info)?;
            tracing::info!(session = %id, "session retuned by another server");
            return Ok(true);
        }
        let (controller, info) = build(id, config)?;
        self.write_config(id, &info.config, &record.stamp)?;
        self.swap_in(id, self.replacement(id, controller, info));
        tracing::info!(session = %id, "session configured by another server");
        Ok(true)
    }

    /// Every record this server holds, configs and tombstones, for a joining server.
    pub fn records(&self) -> Result<Vec<ConfigRecord>, ServiceError> {
        let records = self
            .store
            .records()
            .map_err(|error| ServiceError::Internal(error.to_string()))?;
        Ok(records
            .into_iter()
            .filter_map(|record| {
                let config = match record.config {
                    Some(json) => Some(decode_json::<SessionConfig>(json.as_bytes(), usize::MAX).ok()?),
                    None => None,
                };
                Some(ConfigRecord {
                    id: record.id,
                    config,
                    // A record from before stamps orders as the oldest.
                    stamp: record.stamp.unwrap_or_else(|| "0/1".to_string()),
                    tune: false,
                })
            })
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::limits::Limits;
    use crate::membership::Membership;
    use crate::metrics::Metrics;
    use crate::store::Store;
    use zmpc_proto::ErrorCode;

    fn registry(label: &str) -> (Arc<Registry>, std::path::PathBuf) {
        let dir = std::env::temp_dir().join(format!("zmpc-registry-{label}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let store = Arc::new(Store::open(&dir).expect("store"));
        let registry = Registry::restore(
            store,
            Arc::new(Metrics::default()),
            Limits::default(),
            Arc::new(Membership::new("7e57")),
        )
        .expect("registry");
        (Arc::new(registry), dir)
    }

    fn record(config: Option<SessionConfig>, time: u64, id: u8) -> ConfigRecord {
        let id = zenoh::time::TimestampId::try_from([id]).expect("id");
        record_of("a", config, Timestamp::new(NTP64(time), id), false)
    }

    fn with_np(np: usize) -> Option<SessionConfig> {
        Some(SessionConfig {
            np,
            ..SessionConfig::default()
        })
    }

    #[tokio::test(flavor = "multi_thread")]
    async fn a_recording_counts_in_the_memory_budget() {
        let open = |label: &str, recording_seconds: f64| {
            let dir = std::env::temp_dir().join(format!("zmpc-registry-{label}-{}", std::process::id()));
            let _ = std::fs::remove_dir_all(&dir);
            let limits = Limits {
                session_memory_bytes: 1 << 20,
                recording_seconds,
                ..Limits::default()
            };
            let store = Arc::new(Store::open(&dir).expect("store"));
            let membership = Arc::new(Membership::new("7e57"));
            let registry =
                Registry::restore(store, Arc::new(Metrics::default()), limits, membership).expect("registry");
            (Arc::new(registry), dir)
        };
        let stamp = || Timestamp::new(NTP64(1), zenoh::time::TimestampId::try_from([1]).expect("id"));
        // With 60 s recordings, one paper session (about 0.68 MB) fits in 1 MiB, a
        // second does not.
        let (recorded, dir) = open("budget-recorded", 60.0);
        recorded.configure("a", b"{}", stamp()).await.expect("the first fits");
        let refused = recorded
            .configure("b", b"{}", stamp())
            .await
            .expect_err("the second does not");
        assert_eq!(refused.code(), ErrorCode::QuotaExceeded);
        std::fs::remove_dir_all(&dir).expect("clean up");
        // Without, both fit.
        let (unrecorded, dir) = open("budget-unrecorded", 0.0);
        for id in ["a", "b"] {
            unrecorded.configure(id, b"{}", stamp()).await.expect("fits");
        }
        std::fs::remove_dir_all(&dir).expect("clean up");
    }

    #[tokio::test(flavor = "multi_thread")]
    async fn the_last_writer_wins_and_tombstones_count_as_writes() {
        let (registry, dir) = registry("lww");
        assert!(registry.apply(record(with_np(12), 50, 1)).await.expect("applies"));
        assert!(
            !registry.apply(record(with_np(13), 30, 1)).await.expect("older"),
            "an older write loses"
        );
        // Equal times order by the writer's id.
        assert!(registry.apply(record(with_np(14), 50, 2)).await.expect("tie"));
        assert!(!registry.apply(record(with_np(15), 50, 1)).await.expect("tie"));
        assert_eq!(registry.config("a").expect("kept").np, 14);
        assert!(!registry.apply(record(None, 40, 1)).await.expect("older delete"));
        assert!(registry.contains("a"));
        assert!(registry.apply(record(None, 60, 1)).await.expect("delete"));
        assert!(!registry.contains("a"));
        // The tombstone outranks a late, older put.
        assert!(!registry.apply(record(with_np(16), 55, 3)).await.expect("late put"));
        assert!(!registry.contains("a"));
        let records = registry.records().expect("records");
        assert_eq!(records.len(), 1);
        assert!(records[0].config.is_none());
        // A local write after the tombstone stamps later than it, even from a clock
        // that lags.
        let lagging = Timestamp::new(NTP64(10), zenoh::time::TimestampId::try_from([9]).expect("id"));
        let (_, created, written) = registry.configure("a", b"{}", lagging).await.expect("configure");
        assert!(created);
        let written: Timestamp = written.stamp.parse().expect("stamp");
        assert!(written.get_time().0 > 60);
        std::fs::remove_dir_all(&dir).expect("clean up");
    }
}
