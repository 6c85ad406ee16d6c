//! Scenarios: the built-in paper experiments and scenario files.

use std::path::Path;

use zmpc_control::{ConfigError, Sensor};
use zmpc_proto::{
    Constraints, EstimatorConfig, EstimatorKind, MeasurementModel, NonlinearConfig, Plant, Scenario, SessionConfig,
    SetPointChange, SolverSettings, decode_json,
    limits::{MAX_SCENARIO_STEPS, MAX_SUBSTEPS},
};

/// Names of the built-in scenarios, for `--scenario NAME`.
pub const BUILTIN_NAMES: [&str; 4] = ["paper-unconstrained", "paper-constrained", "paper-bounded", "swing-up"];

/// Why a scenario could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    /// The file could not be read.
    #[error("cannot read scenario {path}: {source}")]
    Read {
        /// The path given.
        path: String,
        /// The IO error.
        source: std::io::Error,
    },
    /// The file is not a valid scenario.
    #[error("scenario {path}: {source}")]
    Decode {
        /// The path given.
        path: String,
        /// What was wrong, naming the field.
        source: zmpc_proto::DecodeError,
    },
    /// A field has a value the simulation cannot use.
    #[error("scenario field {field}: {reason}")]
    Field {
        /// The dotted name of the field.
        field: String,
        /// What is wrong with it.
        reason: String,
    },
}

/// A built-in scenario by name:
/// - `paper-unconstrained`: Figs. 4–5, a 1 m step of the cart at t = 1 s, Np=20, Nc=3,
///   Ts=0.1 s, no constraints;
/// - `paper-constrained`: Figs. 6–7, the same with −10 ≤ Δu ≤ 10;
/// - `paper-bounded`: the same with the paper's two modes of operation made explicit:
///   track limits −0.3 ≤ x ≤ 1.2 m, angle limits |θ| ≤ 0.1 rad, and |u| ≤ 40 N;
/// - `swing-up`: nonlinear MPC swings the pendulum up from hanging down, x0 = [0, 0, π, 0],
///   and holds it at x = 0: a nonlinear session on its defaults (Ts = 0.05 s, N = 60,
///   |F| ≤ 40 N, soft |x| ≤ 0.8 m), 8 s.
pub fn builtin(name: &str) -> Option<Scenario> {
    if name == "swing-up" {
        return Some(swing_up());
    }
    let constraints = match name {
        "paper-unconstrained" => Constraints::default(),
        "paper-constrained" => Constraints::paper(),
        "paper-bounded" => Constraints::paper_bounded(),
        _ => return None,
    };
    Some(Scenario {
        session: SessionConfig {
            constraints,
            ..SessionConfig::default()
        },
        ..Scenario::default()
    })
}

/// The `swing-up` scenario.
fn swing_up() -> Scenario {
    Scenario {
        session: SessionConfig {
            ts: NonlinearConfig::DEFAULT_TS,
            constraints: Constraints::swing_up(),
            solver: SolverSettings::nonlinear(),
            nonlinear: Some(NonlinearConfig::default()),
            ..SessionConfig::default()
        },
        x0: Some(vec![0.0, 0.0, std::f64::consts::PI, 0.0]),
        steps: 160,
        reference: vec![SetPointChange::scalar(0.0, 0.0)],
        ..Scenario::default()
    }
}

/// Loads `--scenario NAME|FILE`: a built-in name, or the path of a JSON scenario file.
pub fn load(name_or_path: &str) -> Result<Scenario, ScenarioError> {
    if let Some(scenario) = builtin(name_or_path) {
        return Ok(scenario);
    }
    let path = Path::new(name_or_path);
    let bytes = std::fs::read(path).map_err(|source| ScenarioError::Read {
        path: name_or_path.to_string(),
        source,
    })?;
    decode_json(&bytes, usize::MAX).map_err(|source| ScenarioError::Decode {
        path: name_or_path.to_string(),
        source,
    })
}

/// The scenario with an estimator on its session when its `measurement` reads only some
/// states and the session has none: a Kalman filter on those states, each measured
/// value's variance q²/12 + σ² from the sensor's quantisation step q and noise σ (the
/// estimator's defaults where both are 0), the other noises at their defaults.
pub fn with_estimator(mut scenario: Scenario) -> Scenario {
    if let (Some(model), None) = (&scenario.measurement, &scenario.session.estimator) {
        let variance = |values: &Option<Vec<f64>>, slot: usize| values.as_ref().and_then(|v| v.get(slot)).copied();
        let noises: Option<Vec<f64>> = (0..model.measured.len())
            .map(|slot| {
                let q = variance(&model.quantise, slot).unwrap_or(0.0);
                let sigma = variance(&model.noise, slot).unwrap_or(0.0);
                let total = q * q / 12.0 + sigma * sigma;
                (total > 0.0).then_some(total)
            })
            .collect();
        scenario.session.estimator = Some(EstimatorConfig {
            kind: EstimatorKind::Kalman,
            measured: model.measured.clone(),
            process_noise: None,
            measurement_noise: noises,
            disturbance_noise: None,
        });
    }
    scenario
}

/// What the edge reads of a simulated plant with `n_states` states: the scenario's
/// `measurement`, or the exact measured states of the session's estimator, or (`None`)
/// the full state.
pub fn sensor(scenario: &Scenario, n_states: usize) -> Result<Option<Sensor>, ConfigError> {
    let model = match (&scenario.measurement, &scenario.session.estimator) {
        (Some(model), _) => model.clone(),
        (None, Some(estimator)) => MeasurementModel {
            measured: estimator.measured.clone(),
            quantise: None,
            noise: None,
            seed: 0,
        },
        (None, None) => return Ok(None),
    };
    Sensor::new(&model, n_states).map(Some)
}

/// The inputs `u` with the scenario's disturbance added when it acts at time `t`.
pub fn disturbed(scenario: &Scenario, u: &[f64], t: f64) -> Vec<f64> {
    match scenario
        .disturbance
        .as_ref()
        .filter(|disturbance| t >= disturbance.from)
    {
        Some(disturbance) => u
            .iter()
            .zip(disturbance.force.iter().cycle())
            .map(|(u, d)| u + d)
            .collect(),
        None => u.to_vec(),
    }
}

/// The plant `scenario` simulates: its `plant`, else `session_plant`, with its
/// `plant_parameters` given.
pub fn simulated_plant(scenario: &Scenario, session_plant: &Plant) -> Result<Plant, ScenarioError> {
    let mut plant = scenario.plant.clone().unwrap_or_else(|| session_plant.clone());
    if let Some(parameters) = &scenario.plant_parameters {
        let Plant::Model(model) = &mut plant else {
            return Err(ScenarioError::Field {
                field: "plant_parameters".to_string(),
                reason: "needs a model plant (the scenario's plant, or the session's)".to_string(),
            });
        };
        model
            .model
            .set_parameters(parameters)
            .map_err(|error| ScenarioError::Field {
                field: format!("plant_parameters.{}", error.name),
                reason: error.reason,
            })?;
    }
    Ok(plant)
}

/// Checks the fields of a scenario that the controller does not check itself.
pub fn validate(scenario: &Scenario) -> Result<(), ScenarioError> {
    let field = |field: &str, reason: String| {
        Err(ScenarioError::Field {
            field: field.to_string(),
            reason,
        })
    };
    if scenario.steps == 0 || scenario.steps > MAX_SCENARIO_STEPS {
        return field(
            "steps",
            format!("must be between 1 and {MAX_SCENARIO_STEPS}, got {}", scenario.steps),
        );
    }
    if scenario.substeps == 0 || scenario.substeps > MAX_SUBSTEPS {
        return field(
            "substeps",
            format!("must be between 1 and {MAX_SUBSTEPS}, got {}", scenario.substeps),
        );
    }
    simulated_plant(scenario, &scenario.session.plant)?;
    let n_states = scenario.session.plant.n_states();
    if let Some(plant) = &scenario.plant
        && (plant.n_states(), plant.n_inputs()) != (n_states, scenario.session.plant.n_inputs())
    {
        return field(
            "plant",
            format!(
                "must have the session plant's {n_states} states and {} inputs",
                scenario.session.plant.n_inputs()
            ),
        );
    }
    match (&scenario.measurement, &scenario.session.estimator) {
        (Some(model), Some(estimator)) if model.measured != estimator.measured => {
            return field(
                "measurement.measured",
                format!(
                    "must be the session's estimator.measured {:?}, got {:?}",
                    estimator.measured, model.measured
                ),
            );
        }
        (Some(_), None) => {
            return field(
                "measurement",
                "needs a session with an estimator (run it through with_estimator)".to_string(),
            );
        }
        _ => {}
    }
    if let Some(disturbance) = &scenario.disturbance {
        let inputs = scenario.session.plant.n_inputs();
        if !(disturbance.force.len() == 1 || disturbance.force.len() == inputs)
            || !disturbance.force.iter().all(|force| force.is_finite())
            || !disturbance.from.is_finite()
        {
            return field(
                "disturbance",
                format!("force must be one finite number, or {inputs} (one per input), and from a finite time"),
            );
        }
    }
    if let Some(x0) = &scenario.x0
        && (x0.len() != n_states || x0.iter().any(|value| !value.is_finite()))
    {
        return field("x0", format!("must hold {n_states} finite numbers, got {x0:?}"));
    }
    let mut last_t = f64::NEG_INFINITY;
    let outputs = scenario.session.reference_width();
    for (i, change) in scenario.reference.iter().enumerate() {
        let shape_fits = change.value.len() == outputs;
        if !(shape_fits && change.t_from.is_finite() && change.value.iter().all(|value| value.is_finite())) {
            let shape = if outputs == 1 {
                "two finite numbers [t, r]".to_string()
            } else {
                format!(
                    "[t, r] with r a list of {outputs} finite numbers (one per output, or per state of a nonlinear model session)"
                )
            };
            return field(&format!("reference[{i}]"), format!("must be {shape}"));
        }
        if change.t_from < last_t {
            return field(&format!("reference[{i}]"), "t_from must not decrease".to_string());
        }
        last_t = change.t_from;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use zmpc_proto::SetPointChange;

    #[test]
    fn builtins_load_by_name_and_validate() {
        for name in BUILTIN_NAMES {
            let scenario = load(name).expect("built-in");
            validate(&scenario).expect("valid");
            assert_eq!(scenario.session.np, 20);
        }
        assert_eq!(
            builtin("paper-constrained").expect("exists").session.constraints,
            Constraints::paper()
        );
    }

    #[test]
    fn bad_scenarios_name_the_field() {
        let bad = [
            (
                Scenario {
                    steps: 0,
                    ..Scenario::default()
                },
                "steps",
            ),
            (
                Scenario {
                    substeps: 0,
                    ..Scenario::default()
                },
                "substeps",
            ),
            (
                Scenario {
                    x0: Some(vec![0.0; 3]),
                    ..Scenario::default()
                },
                "x0",
            ),
            (
                Scenario {
                    reference: vec![SetPointChange::scalar(2.0, 1.0), SetPointChange::scalar(1.0, 0.0)],
                    ..Scenario::default()
                },
                "reference[1]",
            ),
        ];
        for (scenario, expected) in bad {
            match validate(&scenario) {
                Err(ScenarioError::Field { field, .. }) => assert_eq!(field, expected),
                other => panic!("{expected}: {other:?}"),
            }
        }
    }
}
