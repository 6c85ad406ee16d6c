//! The validation of a `SessionConfig` as a controller takes it (the scalars, the
//! dimensions against the limits, the weights and the bounds), and of each step's
//! inputs. Every refusal names the field, as `constraints.states[1].soft.quadratic`.

use zmpc_proto::{
    Bounds, InputBounds, SessionConfig, SoftPenalty,
    limits::{MAX_ITERATIONS, MAX_MOVES, MAX_NC, MAX_NP, MAX_PREDICTIONS},
};

use super::{Controller, Reference};
use crate::error::{ConfigError, StepError};

/// Checks ts, np, nc, rw and the solver's settings.
pub(super) fn validate_scalars(config: &SessionConfig) -> Result<(), ConfigError> {
    if !(config.ts.is_finite() && config.ts > 0.0) {
        return Err(ConfigError::field(
            "ts",
            format!("must be a positive finite number of seconds, got {}", config.ts),
        ));
    }
    if config.np == 0 || config.np > MAX_NP {
        return Err(ConfigError::field(
            "np",
            format!("must be between 1 and {MAX_NP}, got {}", config.np),
        ));
    }
    if config.nc == 0 || config.nc > config.np || config.nc > MAX_NC {
        return Err(ConfigError::field(
            "nc",
            format!(
                "must be between 1 and min(np, {MAX_NC}) = {}, got {}",
                config.np.min(MAX_NC),
                config.nc
            ),
        ));
    }
    if let Some(rw) = config.rw
        && !(rw.is_finite() && rw >= 0.0)
    {
        return Err(ConfigError::field(
            "rw",
            format!("must be a finite number ≥ 0, got {rw}"),
        ));
    }
    let solver = config.solver;
    if solver.max_iterations == 0 || solver.max_iterations > MAX_ITERATIONS {
        return Err(ConfigError::field(
            "solver.max_iterations",
            format!("must be between 1 and {MAX_ITERATIONS}, got {}", solver.max_iterations),
        ));
    }
    if !(solver.tolerance.is_finite() && solver.tolerance > 0.0) {
        return Err(ConfigError::field(
            "solver.tolerance",
            format!("must be a positive finite number, got {}", solver.tolerance),
        ));
    }
    Ok(())
}

/// Checks that nc·m unknowns and np·p predictions are within the limits.
pub(super) fn validate_dimensions(np: usize, nc: usize, m: usize, p: usize) -> Result<(), ConfigError> {
    if nc * m > MAX_MOVES {
        return Err(ConfigError::field(
            "nc",
            format!("nc·m = {nc}·{m} QP unknowns is above the limit of {MAX_MOVES}"),
        ));
    }
    if np * p > MAX_PREDICTIONS {
        return Err(ConfigError::field(
            "np",
            format!("np·p = {np}·{p} predicted outputs is above the limit of {MAX_PREDICTIONS}"),
        ));
    }
    Ok(())
}

/// q (p) and r (m) of Q̄ = I_np ⊗ diag(q) and R̄ = I_nc ⊗ diag(r).
pub(super) fn weights(config: &SessionConfig, m: usize, p: usize) -> Result<(Vec<f64>, Vec<f64>), ConfigError> {
    let given = config.weights.clone().unwrap_or_default();
    if given.du.is_some() && config.rw.is_some() {
        return Err(ConfigError::field(
            "rw",
            "give either rw (the same weight on every move) or weights.du (one per input), not both",
        ));
    }
    let check = |field: &str, values: &[f64], expected: usize, what: &str| {
        if values.len() != expected {
            return Err(ConfigError::field(
                field,
                format!("must have {expected} entries (one per {what}), got {}", values.len()),
            ));
        }
        match values.iter().position(|value| !(value.is_finite() && *value >= 0.0)) {
            Some(index) => Err(ConfigError::field(
                format!("{field}[{index}]"),
                format!("must be a finite number ≥ 0, got {}", values[index]),
            )),
            None => Ok(values.to_vec()),
        }
    };
    let outputs = match &given.outputs {
        Some(values) => check("weights.outputs", values, p, "output")?,
        None => vec![1.0; p],
    };
    let moves = match &given.du {
        Some(values) => check("weights.du", values, m, "input")?,
        None => vec![config.rw_or_default(); m],
    };
    Ok((outputs, moves))
}

/// The bounds of every input, from one pair or one pair per input.
pub(crate) fn input_bounds(
    field: &str,
    bounds: Option<&InputBounds>,
    m: usize,
) -> Result<Option<Vec<Bounds>>, ConfigError> {
    let Some(bounds) = bounds else { return Ok(None) };
    let per_input: Vec<Bounds> = match bounds {
        InputBounds::All(pair) => vec![*pair; m],
        InputBounds::PerInput(pairs) if pairs.len() == m => pairs.clone(),
        InputBounds::PerInput(pairs) => {
            return Err(ConfigError::field(
                field,
                format!(
                    "must be one [min, max] pair for every input or {m} pairs (one per input), got {} pairs",
                    pairs.len()
                ),
            ));
        }
    };
    for (input, pair) in per_input.iter().enumerate() {
        let name = match bounds {
            InputBounds::All(_) => field.to_string(),
            InputBounds::PerInput(_) => format!("{field}[{input}]"),
        };
        validate_bounds(&name, *pair)?;
    }
    Ok(Some(per_input))
}

/// Checks a soft bound's penalty: ρ₁ ≥ 0 and ρ₂ > 0, both finite.
pub(crate) fn validate_penalty(field: &str, penalty: SoftPenalty) -> Result<(), ConfigError> {
    if !(penalty.linear.is_finite() && penalty.linear >= 0.0) {
        return Err(ConfigError::field(
            format!("{field}.linear"),
            format!("must be a finite number ≥ 0, got {}", penalty.linear),
        ));
    }
    if !(penalty.quadratic.is_finite() && penalty.quadratic > 0.0) {
        return Err(ConfigError::field(
            format!("{field}.quadratic"),
            format!(
                "must be a finite number > 0 (the dual solvers need a strictly convex QP), got {}",
                penalty.quadratic
            ),
        ));
    }
    Ok(())
}

/// Checks one [min, max] pair: finite, min ≤ max.
/// Checks that `indices`, the `field`'s list of state indices, are distinct and below
/// the `n` states.
pub(crate) fn validate_state_indices(field: &str, indices: &[usize], n: usize) -> Result<(), ConfigError> {
    for (slot, &index) in indices.iter().enumerate() {
        if index >= n {
            return Err(ConfigError::field(
                format!("{field}[{slot}]"),
                format!("must be below the number of plant states {n}, got {index}"),
            ));
        }
        if indices[..slot].contains(&index) {
            return Err(ConfigError::field(
                format!("{field}[{slot}]"),
                format!("state {index} is listed twice"),
            ));
        }
    }
    Ok(())
}

pub(crate) fn validate_bounds(field: &str, bounds: Bounds) -> Result<(), ConfigError> {
    if !(bounds.min.is_finite() && bounds.max.is_finite()) {
        return Err(ConfigError::field(field, "bounds must be finite"));
    }
    if bounds.min > bounds.max {
        return Err(ConfigError::field(
            field,
            format!("min {} is greater than max {}", bounds.min, bounds.max),
        ));
    }
    Ok(())
}

impl Controller {
    /// Checks one step's inputs against the session: the state (n finite values), the
    /// reference in one of its forms, and `u_applied` (m finite values).
    #[inline]
    pub(super) fn check_inputs(
        &self,
        state: &[f64],
        reference: Reference<'_>,
        u_applied: Option<&[f64]>,
    ) -> Result<(), StepError> {
        let n = self.n_states;
        if state.len() != n {
            return Err(StepError::BadState {
                expected: n,
                got: state.len().to_string(),
            });
        }
        if let Some(index) = state.iter().position(|value| !value.is_finite()) {
            return Err(StepError::BadState {
                expected: n,
                got: format!("a non-finite value at index {index}"),
            });
        }
        let (np, p) = (self.config.np, self.n_outputs);
        let bad_reference = |got: String| {
            let expected = if p == 1 {
                format!("one finite number or {np} finite numbers (r(k+1..k+np))")
            } else {
                format!("{p} finite numbers (one per output) or {np} lists of {p} (r(k+1..k+np))")
            };
            Err(StepError::BadReference { expected, got })
        };
        let non_finite = |values: &[f64]| values.iter().any(|value| !value.is_finite());
        match reference {
            Reference::SetPoint(_) if p != 1 => return bad_reference("one number".to_string()),
            Reference::SetPoint(value) if !value.is_finite() => return bad_reference("a non-finite value".to_string()),
            Reference::SetPoints(values) if values.len() != p => {
                return bad_reference(format!("{} values", values.len()));
            }
            Reference::Preview(values) if values.len() != np * p => {
                return bad_reference(format!("{} values", values.len()));
            }
            Reference::SetPoints(values) | Reference::Preview(values) if non_finite(values) => {
                return bad_reference("a non-finite value".to_string());
            }
            Reference::PreviewRows(rows) if rows.len() != np || rows.iter().any(|row| row.len() != p) => {
                let lengths = rows.iter().map(Vec::len).max().unwrap_or(0);
                return bad_reference(format!("{} lists of up to {lengths}", rows.len()));
            }
            Reference::PreviewRows(rows) if rows.iter().any(|row| non_finite(row)) => {
                return bad_reference("a non-finite value".to_string());
            }
            _ => {}
        }
        match u_applied {
            Some(values) => check_applied_input(values, self.n_inputs),
            None => Ok(()),
        }
    }
}

/// Checks `u_applied` against the session's `inputs`.
pub(crate) fn check_applied_input(values: &[f64], inputs: usize) -> Result<(), StepError> {
    if values.len() != inputs {
        return Err(StepError::bad_applied_input(inputs, format!("{} values", values.len())));
    }
    match values.iter().find(|value| !value.is_finite()) {
        Some(value) => Err(StepError::bad_applied_input(inputs, value.to_string())),
        None => Ok(()),
    }
}
