//! Zero-order-hold discretisation.
//!
//! With the input held constant over each period `ts`,
//! x(k+1) = Am·x(k) + Bm·u(k) with Am = e^{A·ts} and Bm = ∫₀^ts e^{A·τ} dτ · B.
//! Both come from one matrix exponential of the block matrix [[A, B], [0, 0]]·ts,
//! whose top row of blocks is [Am, Bm] (Van Loan).

use nalgebra::DMatrix;

/// The largest 1-norm of [[A, B], [0, 0]]·ts that is discretised. A sampled plant is
/// far below it (the paper's cart: of order 1 at ts = 0.1 s); above it e^{A·ts} describes no
/// sampled plant, and nalgebra's exponential never returns once the 8th power of the
/// matrix overflows (its scaling count becomes u64::MAX), from about 1e30.
pub const MAX_EXPONENT_NORM: f64 = 1e6;

/// Discretises (A, B) (B n × m) by zero-order hold with period `ts` (s). Returns
/// (Am, Bm), or `None` when ‖[A B]·ts‖₁ is not finite or exceeds [`MAX_EXPONENT_NORM`].
pub fn zero_order_hold(a: &DMatrix<f64>, b: &DMatrix<f64>, ts: f64) -> Option<(DMatrix<f64>, DMatrix<f64>)> {
    let (n, m) = (a.nrows(), b.ncols());
    let mut block = DMatrix::zeros(n + m, n + m);
    block.view_mut((0, 0), (n, n)).copy_from(&(a * ts));
    block.view_mut((0, n), (n, m)).copy_from(&(b * ts));
    let norm = block
        .column_iter()
        .map(|column| column.iter().map(|value| value.abs()).sum::<f64>())
        .fold(0.0, f64::max);
    // A NaN norm is refused too.
    if norm.is_nan() || norm > MAX_EXPONENT_NORM {
        return None;
    }
    let exponential = block.exp();
    let am = exponential.view((0, 0), (n, n)).into_owned();
    let bm = exponential.view((0, n), (n, m)).into_owned();
    Some((am, bm))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_norm_beyond_the_bound_is_refused_at_once() {
        // ts = 1e40 on the cart's scale: nalgebra's exponential would never return.
        let a = DMatrix::from_row_slice(2, 2, &[0.0, 1.0, -3.0, -0.5]);
        let b = DMatrix::from_column_slice(2, 1, &[0.0, 1.0]);
        for ts in [1e40, 1e300, 1e6] {
            assert!(zero_order_hold(&a, &b, ts).is_none(), "ts = {ts}");
        }
        let huge = DMatrix::from_row_slice(1, 1, &[f64::MAX]);
        assert!(zero_order_hold(&huge, &DMatrix::from_element(1, 1, 1.0), 10.0).is_none());
        assert!(zero_order_hold(&a, &b, 1e5).is_some());
    }

    #[test]
    fn double_integrator_has_the_closed_form() {
        // x'' = u: Am = [[1, ts], [0, 1]], Bm = [ts²/2, ts].
        let a = DMatrix::from_row_slice(2, 2, &[0.0, 1.0, 0.0, 0.0]);
        let b = DMatrix::from_column_slice(2, 1, &[0.0, 1.0]);
        let ts = 0.1;
        let (am, bm) = zero_order_hold(&a, &b, ts).expect("small norm");
        let expected_a = DMatrix::from_row_slice(2, 2, &[1.0, ts, 0.0, 1.0]);
        assert!((am - expected_a).abs().max() < 1e-15);
        assert!((bm[0] - ts * ts / 2.0).abs() < 1e-15);
        assert!((bm[1] - ts).abs() < 1e-15);
    }

    #[test]
    fn two_inputs_discretise_column_by_column() {
        // Each column of Bm is the zero-order hold of its own input.
        let a = DMatrix::from_row_slice(2, 2, &[0.0, 1.0, -3.0, -0.5]);
        let b = DMatrix::from_row_slice(2, 2, &[0.0, 1.0, 1.0, 0.2]);
        let (am, bm) = zero_order_hold(&a, &b, 0.1).expect("small norm");
        for input in 0..2 {
            let (am_alone, bm_alone) = zero_order_hold(&a, &b.columns(input, 1).into_owned(), 0.1).expect("small norm");
            assert!((&am - am_alone).abs().max() < 1e-15);
            assert!((bm.column(input) - bm_alone.column(0)).abs().max() < 1e-15);
        }
    }

    #[test]
    fn first_order_lag_has_the_closed_form() {
        // x' = −2x + 3u: Am = e^{−2ts}, Bm = 3(1 − e^{−2ts})/2.
        let a = DMatrix::from_element(1, 1, -2.0);
        let b = DMatrix::from_element(1, 1, 3.0);
        let ts = 0.25;
        let (am, bm) = zero_order_hold(&a, &b, ts).expect("small norm");
        let decay = (-2.0f64 * ts).exp();
        assert!((am[(0, 0)] - decay).abs() < 1e-14);
        assert!((bm[0] - 1.5 * (1.0 - decay)).abs() < 1e-14);
    }
}
