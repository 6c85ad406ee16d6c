//! The registry's views of the cluster: which sessions this server owns, which it
//! takes over when the live set changes, and how many each live server owns.

use std::sync::Arc;

use zmpc_proto::{ClusterServer, ConfigChange};

use crate::membership::owner_among;

use super::Registry;
use super::hosted::Hosted;

impl Registry {
    /// The ids of the sessions this server owns, ordered; none while the live set
    /// awaits confirmation.
    pub fn owned_ids(&self) -> Vec<String> {
        if !self.membership.is_confirmed() {
            return Vec::new();
        }
        let live = self.membership.live();
        let me = self.membership.self_id();
        self.read()
            .keys()
            .filter(|id| owner_among(&live, id) == Some(me))
            .cloned()
            .collect()
    }

    /// After the live set changed from `previous`: marks the sessions this server now
    /// owns and did not as taken over, so that each resumes from its edge's next
    /// Measurement as after a gap. Returns how many.
    pub fn take_over_from(&self, previous: &[String]) -> usize {
        let live = self.membership.live();
        let me = self.membership.self_id();
        let gained: Vec<Arc<Hosted>> = self
            .read()
            .iter()
            .filter(|(id, _)| owner_among(&live, id) == Some(me) && owner_among(previous, id) != Some(me))
            .map(|(_, hosted)| Arc::clone(hosted))
            .collect();
        for hosted in &gained {
            if let Ok(mut state) = hosted.lock() {
                state.controller.take_over();
                let config = state.info.config.clone();
                state.recorder.log_change(ConfigChange::TakeOver, config);
            }
        }
        gained.len()
    }

    /// Every live server with how many of this server's sessions it owns.
    pub fn owners(&self) -> Vec<ClusterServer> {
        let live = self.membership.live();
        let mut counts = vec![0; live.len()];
        for id in self.read().keys() {
            if let Some(slot) = owner_among(&live, id).and_then(|owner| live.iter().position(|s| s == owner)) {
                counts[slot] += 1;
            }
        }
        live.iter()
            .zip(counts)
            .map(|(id, sessions)| ClusterServer {
                id: id.clone(),
                sessions,
            })
            .collect()
    }
}
