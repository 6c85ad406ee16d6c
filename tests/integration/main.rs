//! zmpc integration tests: a real server with real zenoh on loopback, real HTTP and a
//! real database file. One module per area; every await has a timeout.

mod acl;
mod adversarial;
mod auth;
mod bad_input;
mod bridge;
mod closed_loop;
mod cluster;
mod config_round_trip;
mod crash_restart;
mod estimation;
mod fallback;
mod grafana;
mod identify;
mod innovation;
mod limits;
mod load;
mod model_vs_proxy;
mod persistence;
mod recording;
mod session_handle;
mod step_paths;
mod swing_up;
mod tls;
mod tune;
