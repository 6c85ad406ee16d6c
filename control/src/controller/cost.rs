//! The cost J of eq. (16) as each step meets it: the QP's linear term
//! g = −2ΦᵀQ̄(Rs − F·x_aug) ([`linear_term`]), and J at the solver's ΔU, directly for a
//! previewed reference and for a set point from terms precomputed once
//! ([`SetPointTerms`]), which need no product with F or Φ per step.
#![allow(non_snake_case)]

use nalgebra::DMatrix;

use super::Reference;
use crate::dual::multiply;

/// The set-point path, precomputed. For a reference held over the horizon,
/// Rs = 1_np ⊗ r, the QP's linear term and the cost need no product with F or Φ:
/// g = −2ΦᵀQ̄(Rs − F·x_aug) = Σ_j r_j·g_r,j + G_x·x_aug, and
/// ‖Rs − F·x_aug‖²_Q̄ = Σ_j (np·q_j·r_j² − 2r_j·(1_jᵀQ̄F)·x_aug) + x_augᵀ(FᵀQ̄F)x_aug,
/// which costs O(nc·m·(n+p) + (n+p)²) per step instead of O(np·p·(n + p + nc·m)).
#[derive(Debug, Clone)]
#[allow(non_snake_case)]
pub(super) struct SetPointTerms {
    /// g_r,j = −2·Σ_i (Q̄Φ)ᵀ[:, i·p + j] (nc·m), one column per output j.
    pub(super) g_r: DMatrix<f64>,
    /// G_x = 2ΦᵀQ̄F (nc·m × (n+p)).
    pub(super) G_x: DMatrix<f64>,
    /// Column j: (1_jᵀQ̄F)ᵀ = q_j·Σ_i F[i·p + j, :]ᵀ ((n+p) × p).
    pub(super) ones_QF: DMatrix<f64>,
    /// np·q_j (p).
    pub(super) np_q: Vec<f64>,
    /// FᵀQ̄F ((n+p) × (n+p)).
    pub(super) FtQF: DMatrix<f64>,
    /// ΦᵀQ̄Φ + R̄ (nc·m × nc·m), so that J = ‖e‖²_Q̄ + gᵀΔU + ΔUᵀ(ΦᵀQ̄Φ + R̄)ΔU.
    pub(super) hessian: DMatrix<f64>,
}

impl SetPointTerms {
    #[allow(non_snake_case)]
    pub(super) fn new(F: &DMatrix<f64>, qphi_t: &DMatrix<f64>, hessian: &DMatrix<f64>, output_weights: &[f64]) -> Self {
        let p = output_weights.len();
        let np = F.nrows() / p;
        let moves = qphi_t.nrows();
        let mut g_r = DMatrix::<f64>::zeros(moves, p);
        let mut ones_QF = DMatrix::zeros(F.ncols(), p);
        let mut QF = F.clone();
        for i in 0..np {
            for (j, q) in output_weights.iter().enumerate() {
                let row = i * p + j;
                for move_ in 0..moves {
                    g_r[(move_, j)] += qphi_t[(move_, row)];
                }
                for column in 0..F.ncols() {
                    QF[(row, column)] *= q;
                    ones_QF[(column, j)] += QF[(row, column)];
                }
            }
        }
        Self {
            g_r: g_r.map(|sum| -2.0 * sum),
            G_x: qphi_t * F * 2.0,
            ones_QF,
            np_q: output_weights.iter().map(|q| np as f64 * q).collect(),
            FtQF: F.transpose() * QF,
            hessian: hessian.clone(),
        }
    }
}

/// vᵀ·w.
pub(super) fn dot(v: &[f64], w: &[f64]) -> f64 {
    v.iter().zip(w).map(|(a, b)| a * b).sum()
}

/// vᵀ·M·v for a column-major M, without allocating.
fn quadratic_form(m: &DMatrix<f64>, v: &[f64]) -> f64 {
    m.column_iter()
        .zip(v)
        .map(|(column, &v_j)| v_j * dot(column.as_slice(), v))
        .sum()
}

impl SetPointTerms {
    /// J at the moves `moves_solved` for the set-points r (`set_points`, p), with
    /// x_aug(k) and the QP's linear term g of the moves (`g_moves`), expanded:
    /// ‖e‖²_Q̄ + gᵀΔU + ΔUᵀ(ΦᵀQ̄Φ + R̄)ΔU with e = Rs − F·x_aug. J is a sum of squares;
    /// the clamp only removes rounding below zero, and keeps a NaN (from terms that
    /// overflowed) for the caller's check, where `max` would drop it.
    #[inline]
    pub(super) fn cost(&self, set_points: &[f64], x_aug: &[f64], g_moves: &[f64], moves_solved: &[f64]) -> f64 {
        let p = set_points.len();
        let set_point_terms = (1..p).fold(set_point_error(self, set_points, x_aug, 0), |sum, output| {
            sum + set_point_error(self, set_points, x_aug, output)
        });
        let error_squared = set_point_terms + quadratic_form(&self.FtQF, x_aug);
        let expanded = error_squared + dot(g_moves, moves_solved) + quadratic_form(&self.hessian, moves_solved);
        if expanded < 0.0 { 0.0 } else { expanded }
    }
}

/// Writes the moves' part of g = −2ΦᵀQ̄(Rs − F·x_aug) (`g`, nc·m) for `reference` at
/// x_aug(k), and returns the set-points r(k), held over the horizon; for a preview it
/// returns none and leaves Rs − F·x_aug in `tracking_error` (np·p), with F·x_aug in
/// `free_response` (np·p).
#[allow(clippy::too_many_arguments)]
#[inline]
pub(super) fn linear_term<'r>(
    reference: &'r Reference<'_>,
    F: &DMatrix<f64>,
    minus_two_qphi_t: &DMatrix<f64>,
    set_point: &SetPointTerms,
    x_aug: &[f64],
    tracking_error: &mut [f64],
    free_response: &mut [f64],
    g: &mut [f64],
) -> &'r [f64] {
    let p = set_point.np_q.len();
    let set_points: &[f64] = match reference {
        Reference::SetPoint(r) => std::slice::from_ref(r),
        Reference::SetPoints(values) => values,
        Reference::Preview(values) => {
            tracking_error.copy_from_slice(values);
            &[]
        }
        Reference::PreviewRows(rows) => {
            for (sample, row) in tracking_error.chunks_exact_mut(p).zip(rows.iter()) {
                sample.copy_from_slice(row);
            }
            &[]
        }
    };
    if set_points.is_empty() {
        multiply(F, x_aug, free_response);
        for (error, free) in tracking_error.iter_mut().zip(free_response.iter()) {
            *error -= free;
        }
        multiply(minus_two_qphi_t, tracking_error, g);
    } else {
        multiply(&set_point.G_x, x_aug, g);
        for (output, r) in set_points.iter().enumerate() {
            for (g, g_r) in g.iter_mut().zip(set_point.g_r.column(output).as_slice()) {
                *g += r * g_r;
            }
        }
    }
    set_points
}

/// J at the moves `moves_solved` for a previewed reference:
/// ‖Rs − F·x_aug − Φ·ΔU‖²_Q̄ + ‖ΔU‖²_R̄, with `tracking_error` = Rs − F·x_aug (np·p),
/// q (`output_weights`) and r (`move_weights`); `forced_response` (np·p) is scratch.
#[inline]
pub(super) fn preview_cost(
    phi: &DMatrix<f64>,
    tracking_error: &[f64],
    forced_response: &mut [f64],
    moves_solved: &[f64],
    output_weights: &[f64],
    move_weights: &[f64],
) -> f64 {
    let (m, p) = (move_weights.len(), output_weights.len());
    multiply(phi, moves_solved, forced_response);
    let tracking: f64 = tracking_error
        .chunks_exact(p)
        .zip(forced_response.chunks_exact(p))
        .flat_map(|(errors, forced)| errors.iter().zip(forced).zip(output_weights))
        .map(|((error, forced), q)| q * (error - forced) * (error - forced))
        .sum();
    let effort: f64 = (0..m)
        .map(|input| {
            let moves_squared: f64 = moves_solved[input..].iter().step_by(m).map(|move_| move_ * move_).sum();
            move_weights[input] * moves_squared
        })
        .sum();
    tracking + effort
}

/// Output j's share of ‖Rs − F·x_aug‖²_Q̄ for a set point, without the quadratic term
/// in x_aug: np·q_j·r_j² − 2r_j·(1_jᵀQ̄F)·x_aug.
#[inline(always)]
fn set_point_error(terms: &SetPointTerms, set_points: &[f64], x_aug: &[f64], output: usize) -> f64 {
    let r = set_points[output];
    terms.np_q[output] * r * r - 2.0 * r * dot(terms.ones_QF.column(output).as_slice(), x_aug)
}
