//! Levenberg–Marquardt for small nonlinear least-squares problems on a manifold (rotations,
//! curves of parameters): the problem says how a point moves by a step in its tangent space and
//! what its residuals are; the Jacobian defaults to central differences.
//!
//! Own code rather than a crate: the problems here are small (5 to 30 parameters), need a
//! manifold update (rotations composed, not added) and a residual-specific Jacobian (angles
//! wrapped), and the spatial calibration's figures were measured with this exact schedule.

use nalgebra::{DMatrix, DVector};

/// A least-squares problem: minimise Σ rᵢ(x)².
pub trait LeastSquares {
    type Point: Clone;

    /// Parameters of a step.
    fn dimension(&self) -> usize;

    fn residuals(&self, x: &Self::Point) -> DVector<f64>;

    /// `x` moved by `step` (length [`LeastSquares::dimension`]).
    fn moved(&self, x: &Self::Point, step: &[f64]) -> Self::Point;

    /// ∂r/∂step at `x`; central differences unless the problem knows better.
    fn jacobian(&self, x: &Self::Point) -> DMatrix<f64> {
        const H: f64 = 1e-6;
        let n = self.dimension();
        let mut columns = Vec::with_capacity(n);
        let mut step = vec![0.0; n];
        for k in 0..n {
            step[k] = H;
            let plus = self.residuals(&self.moved(x, &step));
            step[k] = -H;
            let minus = self.residuals(&self.moved(x, &step));
            step[k] = 0.0;
            columns.push((plus - minus) / (2.0 * H));
        }
        DMatrix::from_columns(&columns)
    }
}

/// Levenberg–Marquardt from `start`, at most `iterations` accepted steps; returns the point and
/// its sum of squares. Stops when a step improves the cost by less than 1e-14 of it.
pub fn levenberg_marquardt<P: LeastSquares>(
    problem: &P,
    start: P::Point,
    iterations: usize,
) -> (P::Point, f64) {
    let n = problem.dimension();
    let mut x = start;
    let mut r = problem.residuals(&x);
    let mut cost = r.norm_squared();
    let mut lambda = 1e-3;
    for _ in 0..iterations {
        let j = problem.jacobian(&x);
        let jtj = j.transpose() * &j;
        let g = j.transpose() * &r;
        let mut improved = false;
        for _ in 0..10 {
            let mut a = jtj.clone();
            for k in 0..n {
                a[(k, k)] += lambda * (jtj[(k, k)] + 1e-12);
            }
            let Some(step) = a.lu().solve(&(-&g)) else {
                lambda *= 10.0;
                continue;
            };
            let candidate = problem.moved(&x, step.as_slice());
            let rc = problem.residuals(&candidate);
            let c = rc.norm_squared();
            if c < cost {
                let converged = cost - c < 1e-14 * (1.0 + cost);
                x = candidate;
                r = rc;
                cost = c;
                lambda = (lambda * 0.3).max(1e-9);
                improved = !converged;
                break;
            }
            lambda *= 10.0;
        }
        if !improved {
            break;
        }
    }
    (x, cost)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Fitting y = a·exp(b·t) to exact data.
    struct Exponential(Vec<(f64, f64)>);

    impl LeastSquares for Exponential {
        type Point = [f64; 2];
        fn dimension(&self) -> usize {
            2
        }
        fn residuals(&self, p: &[f64; 2]) -> DVector<f64> {
            DVector::from_iterator(
                self.0.len(),
                self.0.iter().map(|&(t, y)| p[0] * (p[1] * t).exp() - y),
            )
        }
        fn moved(&self, p: &[f64; 2], step: &[f64]) -> [f64; 2] {
            [p[0] + step[0], p[1] + step[1]]
        }
    }

    #[test]
    fn finds_the_minimum_of_a_nonlinear_fit() {
        let data = (0..20)
            .map(|i| {
                let t = i as f64 * 0.1;
                (t, 2.5 * (-1.3 * t).exp())
            })
            .collect();
        let (p, cost) = levenberg_marquardt(&Exponential(data), [1.0, 0.0], 100);
        assert!(
            (p[0] - 2.5).abs() < 1e-6 && (p[1] + 1.3).abs() < 1e-6,
            "{p:?}"
        );
        assert!(cost < 1e-12);
    }
}
