//! Plant adapters of the edge agent: the simulated cart of `zmpc-control`, a real
//! cart behind a bridge process speaking the JSON line protocol of
//! [`zmpc_proto::bridge`], or a ROS 2 robot ([`crate::ros2`]).

use std::process::Stdio;
use std::time::Duration;

use tokio::io::{AsyncBufReadExt, AsyncWriteExt, BufReader, Lines};
use tokio::process::{Child, ChildStdin, ChildStdout};
use zmpc_control::SimulatedPlant;
use zmpc_proto::bridge::{ForceLine, StateLine};
use zmpc_proto::{decode_json, encode_json, limits::MAX_PAYLOAD_BYTES};

use crate::ros2::Ros2Cart;

/// How long a bridge may take to report a state.
const BRIDGE_TIMEOUT: Duration = Duration::from_secs(5);

/// Why the plant failed.
#[derive(Debug, thiserror::Error)]
pub enum PlantError {
    /// The bridge process could not be started.
    #[error("cannot start the bridge {command:?}: {source}")]
    Spawn {
        /// The command.
        command: String,
        /// The IO error.
        source: std::io::Error,
    },
    /// Reading or writing the bridge failed, or it exited.
    #[error("bridge: {0}")]
    Io(String),
    /// The ROS 2 node could not be declared, or a force not published.
    #[error("ros2: {0}")]
    Ros2(String),
    /// The bridge sent a line that is not a valid state.
    #[error("bridge sent {line:?}: {reason}")]
    BadLine {
        /// The line (truncated).
        line: String,
        /// What is wrong with it.
        reason: String,
    },
}

/// A cart to control.
#[derive(Debug)]
pub enum Plant {
    /// Simulated: the nonlinear model integrated by RK4.
    Simulated {
        /// The model.
        plant: SimulatedPlant,
        /// Its current state.
        state: Vec<f64>,
        /// RK4 steps per sample.
        substeps: usize,
    },
    /// A real cart behind a bridge process.
    Exec(ExecBridge),
    /// A ROS 2 robot, through rmw_zenoh topics.
    Ros2(Box<Ros2Cart>),
}

impl Plant {
    /// The state now; `None` when this sample has no reading (a ROS 2 robot's joint
    /// states are missing or stale).
    pub async fn measure(&mut self) -> Result<Option<Vec<f64>>, PlantError> {
        match self {
            Plant::Simulated { state, .. } => Ok(Some(state.clone())),
            Plant::Exec(bridge) => bridge.read_state().await.map(Some),
            Plant::Ros2(cart) => Ok(cart.measure()),
        }
    }

    /// Whether the plant reads itself (a bridge, a robot) rather than being simulated
    /// here: its reading is what it reports, and the scenario's sensor and disturbance
    /// do not apply.
    pub fn is_external(&self) -> bool {
        !matches!(self, Plant::Simulated { .. })
    }

    /// Applies `u` for one period of `ts` seconds (the simulator advances by it; a bridge
    /// is told the force and holds it).
    pub async fn apply(&mut self, u: &[f64], ts: f64) -> Result<(), PlantError> {
        match self {
            Plant::Simulated { plant, state, substeps } => {
                plant.advance(state, u, ts, *substeps);
                Ok(())
            }
            Plant::Exec(bridge) => bridge.write_force(u).await,
            Plant::Ros2(cart) => cart.apply(u).await,
        }
    }

    /// Whether the force can change within a period (a continuous simulator), or only
    /// once per period (a bridge: one force line per state line; a discrete plant,
    /// which advances by whole samples).
    pub fn holds_partial_periods(&self) -> bool {
        matches!(self, Plant::Simulated { plant, .. } if !plant.is_discrete())
    }

    /// Whether each force is applied as soon as it is decided (a robot on the wall
    /// clock), rather than once per period at its end.
    pub fn actuates_at_once(&self) -> bool {
        matches!(self, Plant::Ros2(_))
    }

    /// Advances a simulator by `dt` seconds (at most one period) under `u`, keeping its
    /// RK4 step length; a bridge ignores it and is told its force by [`Plant::apply`].
    pub fn hold(&mut self, u: &[f64], dt: f64, ts: f64) {
        if let Plant::Simulated { plant, state, substeps } = self
            && dt > 0.0
        {
            let steps = ((dt / ts) * *substeps as f64).ceil().max(1.0) as usize;
            plant.advance(state, u, dt, steps);
        }
    }

    /// Ends the run: a bridge's stdin is closed and the process is waited for.
    pub async fn close(self) {
        if let Plant::Exec(bridge) = self {
            bridge.close().await;
        }
    }
}

/// A bridge process: `sh -c CMD` with JSON lines on stdin and stdout.
#[derive(Debug)]
pub struct ExecBridge {
    /// The process.
    child: Child,
    /// Its stdin, for force lines.
    stdin: Option<ChildStdin>,
    /// Its stdout, for state lines.
    lines: Lines<BufReader<ChildStdout>>,
    /// The expected state dimension.
    n_states: usize,
}

impl ExecBridge {
    /// Starts `command` through the shell.
    pub fn spawn(command: &str, n_states: usize) -> Result<Self, PlantError> {
        let mut child = tokio::process::Command::new("sh")
            .arg("-c")
            .arg(command)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .kill_on_drop(true)
            .spawn()
            .map_err(|source| PlantError::Spawn {
                command: command.to_string(),
                source,
            })?;
        let stdin = child.stdin.take();
        let stdout = child
            .stdout
            .take()
            .ok_or_else(|| PlantError::Io("no stdout".to_string()))?;
        Ok(Self {
            child,
            stdin,
            lines: BufReader::new(stdout).lines(),
            n_states,
        })
    }

    async fn read_state(&mut self) -> Result<Vec<f64>, PlantError> {
        let line = tokio::time::timeout(BRIDGE_TIMEOUT, self.lines.next_line())
            .await
            .map_err(|_| PlantError::Io(format!("no state line within {BRIDGE_TIMEOUT:?}")))?
            .map_err(|error| PlantError::Io(error.to_string()))?
            .ok_or_else(|| PlantError::Io("the bridge closed its stdout".to_string()))?;
        let shown = || line.chars().take(200).collect::<String>();
        let parsed: StateLine =
            decode_json(line.as_bytes(), MAX_PAYLOAD_BYTES).map_err(|error| PlantError::BadLine {
                line: shown(),
                reason: error.to_string(),
            })?;
        if parsed.state.len() != self.n_states || parsed.state.iter().any(|value| !value.is_finite()) {
            return Err(PlantError::BadLine {
                line: shown(),
                reason: format!("state must hold {} finite numbers", self.n_states),
            });
        }
        Ok(parsed.state)
    }

    async fn write_force(&mut self, u: &[f64]) -> Result<(), PlantError> {
        let stdin = self
            .stdin
            .as_mut()
            .ok_or_else(|| PlantError::Io("stdin closed".to_string()))?;
        let mut line = encode_json(&ForceLine { u: u.to_vec() });
        line.push(b'\n');
        stdin
            .write_all(&line)
            .await
            .map_err(|error| PlantError::Io(error.to_string()))?;
        stdin.flush().await.map_err(|error| PlantError::Io(error.to_string()))
    }

    async fn close(mut self) {
        drop(self.stdin.take());
        if tokio::time::timeout(BRIDGE_TIMEOUT, self.child.wait()).await.is_err() {
            tracing::warn!("the bridge did not exit after its stdin closed; killing it");
            let _ = self.child.kill().await;
        }
    }
}
