//! The quotas a config write is checked against before anything is persisted: the
//! number of sessions (`--max-sessions`) and the memory they hold together
//! (`--session-memory-mib`).

use crate::error::ServiceError;

use super::{Registry, mib};

impl Registry {
    /// Refuses a new session `id` when the server already hosts `--max-sessions`.
    pub(super) fn check_session_count(&self, id: &str) -> Result<(), ServiceError> {
        let sessions = self.read();
        if sessions.contains_key(id) || sessions.len() < self.limits.max_sessions {
            return Ok(());
        }
        Err(ServiceError::QuotaExceeded(format!(
            "the server hosts {} sessions, its limit (--max-sessions {}); delete one first",
            sessions.len(),
            self.limits.max_sessions
        )))
    }

    /// Refuses `footprint_bytes` as session `id`'s when the sessions would then hold
    /// more than the memory budget (a replaced or retuned session's own bytes are freed
    /// by the swap).
    pub(super) fn check_footprint(&self, id: &str, footprint_bytes: usize) -> Result<(), ServiceError> {
        let sessions = self.read();
        let others: usize = sessions
            .iter()
            .filter(|(other, _)| other.as_str() != id)
            .map(|(_, other)| other.footprint_bytes())
            .sum();
        let budget = self.limits.session_memory_bytes;
        if others.saturating_add(footprint_bytes) <= budget {
            return Ok(());
        }
        Err(ServiceError::QuotaExceeded(format!(
            "this session needs {:.2} MiB, and {:.2} MiB of the server's {:.0} MiB session memory \
             (--session-memory-mib) are left; use a shorter horizon or fewer constraints",
            mib(footprint_bytes),
            mib(budget.saturating_sub(others)),
            mib(budget)
        )))
    }
}
