//! The constraint rows of every step's QP, M·ΔU ≤ b (eq. 18–25), in the order of the
//! controller's module docs: the input amplitude, the input rate, one row ε ≥ 0 per
//! soft bound, then each state or output bound over the prediction horizon. M is built
//! once; b is filled at every step without allocating. Whatever the solver returns,
//! the plan leaves projected onto the hard input bounds ([`project_plan`]).
#![allow(non_snake_case)]

use nalgebra::{DMatrix, RowDVector};
use zmpc_proto::{
    BoundTarget, Bounds, SessionConfig, SoftPenalty,
    limits::{MAX_CONSTRAINT_ROWS, MAX_MOVES},
};

use super::validate::{input_bounds, validate_bounds, validate_penalty};
use crate::dual::multiply;
use crate::error::ConfigError;
use crate::prediction::{augment, prediction_matrices};

/// Prediction of one bounded state or output over the horizon.
#[derive(Debug, Clone)]
struct BoundPrediction {
    /// What is bounded: a state index, or an output's row of C.
    target: BoundTarget,
    /// F_s (np × (n+1)), acting on [Δx(k); v_s(k)].
    F: DMatrix<f64>,
    /// The bounds on v_s.
    bounds: Bounds,
    /// For a soft bound: its penalty (its slack is the next unknown after the earlier
    /// soft bounds' slacks).
    soft: Option<SoftPenalty>,
}

/// A session's constraints: the input bounds, and the predictions of its bounded
/// states and outputs.
#[derive(Debug, Clone)]
pub(super) struct Constraints {
    /// The input bounds per input, if any: amplitude and rate.
    pub(super) u_bounds: Option<Vec<Bounds>>,
    pub(super) du_bounds: Option<Vec<Bounds>>,
    /// The number of soft bounds (slack unknowns after ΔU).
    pub(super) n_soft: usize,
    /// Predictions of the bounded states and outputs, in configuration order.
    bound_predictions: Vec<BoundPrediction>,
}

/// The shape of the QP the constraints make.
#[derive(Debug)]
pub(super) struct ConstraintRows {
    /// M (rows × unknowns).
    pub(super) M: DMatrix<f64>,
    /// ΔU's nc·m moves, then one slack per soft bound.
    pub(super) unknowns: usize,
    /// The rows of M and b.
    pub(super) rows: usize,
}

impl Constraints {
    /// Validates `config`'s constraints for the discrete plant (am, bm) with outputs
    /// `c`, and builds them with M.
    pub(super) fn new(
        config: &SessionConfig,
        am: &DMatrix<f64>,
        bm: &DMatrix<f64>,
        c: &DMatrix<f64>,
    ) -> Result<(Self, ConstraintRows), ConfigError> {
        let (n, m, p) = (am.nrows(), bm.ncols(), c.nrows());
        let (np, nc) = (config.np, config.nc);
        let constraints = &config.constraints;
        if !constraints.path.is_empty() {
            return Err(ConfigError::field(
                "constraints.path",
                "applies to a nonlinear session on a model (give `nonlinear`); a linear session bounds states and outputs with constraints.states",
            ));
        }
        let u_bounds = input_bounds("constraints.u", constraints.u.as_ref(), m)?;
        let du_bounds = input_bounds("constraints.du", constraints.du.as_ref(), m)?;
        let mut bound_predictions = Vec::with_capacity(constraints.states.len());
        let mut bound_blocks = Vec::with_capacity(constraints.states.len());
        for (bound_idx, bound) in constraints.states.iter().enumerate() {
            let row = match bound.target {
                BoundTarget::State(index) if index < n => {
                    RowDVector::from_fn(n, |_, j| if j == index { 1.0 } else { 0.0 })
                }
                BoundTarget::State(index) => {
                    return Err(ConfigError::field(
                        format!("constraints.states[{bound_idx}].index"),
                        format!("must be below the number of plant states {n}, got {index}"),
                    ));
                }
                BoundTarget::Output(output) if output < p => c.row(output).into_owned(),
                BoundTarget::Output(output) => {
                    return Err(ConfigError::field(
                        format!("constraints.states[{bound_idx}].output"),
                        format!("must be below the number of outputs {p}, got {output}"),
                    ));
                }
            };
            let bounds = Bounds {
                min: bound.min,
                max: bound.max,
            };
            validate_bounds(&format!("constraints.states[{bound_idx}]"), bounds)?;
            if let Some(penalty) = bound.soft {
                validate_penalty(&format!("constraints.states[{bound_idx}].soft"), penalty)?;
            }
            let (F_s, phi_s) =
                prediction_matrices(&augment(am, bm, &DMatrix::from_row_slice(1, n, row.as_slice())), np, nc);
            bound_predictions.push(BoundPrediction {
                target: bound.target,
                F: F_s,
                bounds,
                soft: bound.soft,
            });
            bound_blocks.push(phi_s);
        }
        let moves = nc * m;
        let soft: Vec<Option<SoftPenalty>> = bound_predictions.iter().map(|prediction| prediction.soft).collect();
        let n_soft = soft.iter().flatten().count();
        let unknowns = moves + n_soft;
        if unknowns > MAX_MOVES {
            return Err(ConfigError::field(
                "constraints",
                format!(
                    "nc·m moves and one slack per soft bound make {unknowns} QP unknowns, above the limit of {MAX_MOVES}"
                ),
            ));
        }
        let rows = 2 * moves * (usize::from(u_bounds.is_some()) + usize::from(du_bounds.is_some()))
            + 2 * np * constraints.states.len()
            + n_soft;
        if rows > MAX_CONSTRAINT_ROWS {
            return Err(ConfigError::field(
                "constraints",
                format!(
                    "make {rows} QP rows (2·nc·m per input bound, 2·np per state or output bound, 1 per soft bound), above the limit of {MAX_CONSTRAINT_ROWS}"
                ),
            ));
        }
        let M = constraint_matrix(
            nc,
            m,
            u_bounds.is_some(),
            du_bounds.is_some(),
            &bound_blocks,
            &soft,
            rows,
        );
        let constraints = Self {
            u_bounds,
            du_bounds,
            n_soft,
            bound_predictions,
        };
        Ok((constraints, ConstraintRows { M, unknowns, rows }))
    }

    /// The number of state and output bounds.
    pub(super) fn n_bounds(&self) -> usize {
        self.bound_predictions.len()
    }

    /// The soft bounds' penalties, in the order of their slacks.
    pub(super) fn soft_penalties(&self) -> impl Iterator<Item = SoftPenalty> + '_ {
        self.bound_predictions.iter().filter_map(|prediction| prediction.soft)
    }

    /// g's initial value: 0 for the moves (written every step), then ρ₁ of each soft
    /// bound.
    pub(super) fn initial_g(&self, moves: usize) -> Vec<f64> {
        let mut g = vec![0.0; moves];
        g.extend(self.soft_penalties().map(|penalty| penalty.linear));
        g
    }

    /// Writes the right-hand side b in the row order of M (the slacks' rows, 0, are
    /// constant) for x_aug(k) = [Δx(k); y(k)] (`x_aug`, n + p), the measured `state` and
    /// u(k−1) (`previous_u`); `x_aug_bound` (n + 1) and `free` (np) are scratch.
    #[allow(clippy::too_many_arguments)]
    #[inline]
    pub(super) fn fill_rhs(
        &self,
        b: &mut [f64],
        x_aug_bound: &mut [f64],
        free: &mut [f64],
        x_aug: &[f64],
        state: &[f64],
        previous_u: &[f64],
        nc: usize,
    ) {
        let m = previous_u.len();
        let n = state.len();
        let np = free.len();
        let moves = nc * m;
        let mut row = 0;
        if let Some(bounds) = &self.u_bounds {
            for sample in 0..nc {
                for (input, (bound, previous)) in bounds.iter().zip(previous_u).enumerate() {
                    let i = row + sample * m + input;
                    b[i] = -bound.min + previous;
                    b[i + moves] = bound.max - previous;
                }
            }
            row += 2 * moves;
        }
        if let Some(bounds) = &self.du_bounds {
            for sample in 0..nc {
                for (input, bound) in bounds.iter().enumerate() {
                    let i = row + sample * m + input;
                    b[i] = -bound.min;
                    b[i + moves] = bound.max;
                }
            }
            row += 2 * moves;
        }
        row += self.n_soft;
        for prediction in &self.bound_predictions {
            x_aug_bound[..n].copy_from_slice(&x_aug[..n]);
            x_aug_bound[n] = match prediction.target {
                BoundTarget::State(index) => state[index],
                BoundTarget::Output(output) => x_aug[n + output],
            };
            multiply(&prediction.F, x_aug_bound, free);
            for (i, free) in free.iter().enumerate() {
                b[row + i] = -prediction.bounds.min + free;
                b[row + np + i] = prediction.bounds.max - free;
            }
            row += 2 * np;
        }
    }

    /// The soft bounds' price Σ ρ₁·ε + ρ₂·ε² at `slacks`, and the largest slack; `None`
    /// without soft bounds.
    #[inline]
    pub(super) fn soft_price(&self, slacks: &[f64]) -> Option<(f64, f64)> {
        if self.n_soft == 0 {
            return None;
        }
        let price: f64 = self
            .soft_penalties()
            .zip(slacks)
            .map(|(penalty, &slack)| penalty.linear * slack + penalty.quadratic * slack * slack)
            .sum();
        Some((
            price,
            slacks.iter().fold(0.0, |largest: f64, &slack| largest.max(slack)),
        ))
    }
}

/// Projects a plan onto the hard input bounds, in plan order: for i = 0 … nc−1 and each
/// input, Δu_i ← clamp(Δu_i, Δu bounds), then u_i ← clamp(u_{i−1} + Δu_i, u bounds),
/// with u_{−1} = u(k−1); the moves become u_i − u_{i−1}. A feasible plan is unchanged,
/// bit for bit; an `infeasible` or truncated solve never reaches a cart outside its
/// bounds.
#[inline]
pub(crate) fn project_plan(
    moves: &mut [f64],
    u_plan: &mut [f64],
    previous_u: &[f64],
    u_bounds: Option<&[Bounds]>,
    du_bounds: Option<&[Bounds]>,
) {
    let m = previous_u.len();
    for i in 0..moves.len() {
        let input = i % m;
        let before = if i < m { previous_u[i] } else { u_plan[i - m] };
        let mut move_ = moves[i];
        if let Some(bounds) = du_bounds {
            move_ = move_.clamp(bounds[input].min, bounds[input].max);
        }
        let mut u = before + move_;
        if let Some(bounds) = u_bounds {
            u = u.clamp(bounds[input].min, bounds[input].max);
        }
        if u != before + moves[i] {
            moves[i] = u - before;
        }
        u_plan[i] = u;
    }
}

/// M of eq. (25): [−C2; C2] for u (C2 = L ⊗ I_m), [−I; I] for Δu, −1 in each slack's
/// column for ε ≥ 0, then [−Φ_s; Φ_s] for each state or output bound (with −1 in its
/// slack's column when it is soft).
fn constraint_matrix(
    nc: usize,
    m: usize,
    has_u: bool,
    has_du: bool,
    bound_blocks: &[DMatrix<f64>],
    soft: &[Option<SoftPenalty>],
    rows: usize,
) -> DMatrix<f64> {
    let moves = nc * m;
    let unknowns = moves + soft.iter().flatten().count();
    let mut M = DMatrix::zeros(rows, unknowns);
    let mut row = 0;
    let push_pair = |M: &mut DMatrix<f64>, row: &mut usize, block: &DMatrix<f64>, slack: Option<usize>| {
        let height = block.nrows();
        M.view_mut((*row, 0), (height, moves)).copy_from(&(-block));
        M.view_mut((*row + height, 0), (height, moves)).copy_from(block);
        if let Some(column) = slack {
            M.view_mut((*row, column), (2 * height, 1)).fill(-1.0);
        }
        *row += 2 * height;
    };
    if has_u {
        let C2 = DMatrix::from_fn(
            moves,
            moves,
            |i, j| {
                if i / m >= j / m && i % m == j % m { 1.0 } else { 0.0 }
            },
        );
        push_pair(&mut M, &mut row, &C2, None);
    }
    if has_du {
        push_pair(&mut M, &mut row, &DMatrix::identity(moves, moves), None);
    }
    for column in moves..unknowns {
        M[(row, column)] = -1.0;
        row += 1;
    }
    let mut slack_column = moves;
    for (block, penalty) in bound_blocks.iter().zip(soft) {
        let slack = penalty.map(|_| {
            slack_column += 1;
            slack_column - 1
        });
        push_pair(&mut M, &mut row, block, slack);
    }
    M
}
