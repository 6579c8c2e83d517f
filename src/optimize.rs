//! Levenberg–Marquardt for small nonlinear least-squares problems on a manifold (rotations,
//! curves of parameters): the problem says how a point moves by a step in its tangent space and
//! what its residuals are; the Jacobian defaults to central differences.
//!
//! Own code rather than a crate: the problems here are small (5 to 30 parameters), need a
//! manifold update (rotations composed, not added) and a residual-specific Jacobian (angles
//! wrapped), and the spatial calibration's figures were measured with this exact schedule.

//!
//! [`levenberg_marquardt_in`] runs in a [`Workspace`] the caller keeps: once its buffers have
//! grown to the problem's size, a fit allocates nothing (for a problem whose point is a plain
//! array and that writes its residuals in place: the daemon's incremental drift correction).

use nalgebra::{DMatrix, DVector};

/// A least-squares problem: minimise Σ rᵢ(x)².
pub trait LeastSquares {
    type Point: Clone;

    /// Parameters of a step.
    fn dimension(&self) -> usize;

    fn residuals(&self, x: &Self::Point) -> DVector<f64>;

    /// The residuals into `out` (its old contents replaced). Problems on the real-time path
    /// write them in place; the default goes through [`LeastSquares::residuals`].
    fn residuals_into(&self, x: &Self::Point, out: &mut Vec<f64>) {
        out.clear();
        out.extend(self.residuals(x).iter());
    }

    /// `x` moved by `step` (length [`LeastSquares::dimension`]).
    fn moved(&self, x: &Self::Point, step: &[f64]) -> Self::Point;

    /// ∂r/∂step at `x` into `j`, column-major (residuals × dimension); central differences
    /// unless the problem knows better.
    fn jacobian_into(&self, x: &Self::Point, scratch: &mut Scratch, j: &mut Vec<f64>) {
        central_differences(self, x, scratch, j);
    }
}

/// Buffers for a Jacobian by differences.
#[derive(Default)]
pub struct Scratch {
    step: Vec<f64>,
    plus: Vec<f64>,
    minus: Vec<f64>,
}

/// ∂r/∂step at `x` by central differences, into `j` (column-major).
pub fn central_differences<P: LeastSquares + ?Sized>(
    problem: &P,
    x: &P::Point,
    scratch: &mut Scratch,
    j: &mut Vec<f64>,
) {
    let h = 1e-6;
    let n = problem.dimension();
    scratch.step.clear();
    scratch.step.resize(n, 0.0);
    j.clear();
    for k in 0..n {
        scratch.step[k] = h;
        problem.residuals_into(&problem.moved(x, &scratch.step), &mut scratch.plus);
        scratch.step[k] = -h;
        problem.residuals_into(&problem.moved(x, &scratch.step), &mut scratch.minus);
        scratch.step[k] = 0.0;
        j.extend(
            scratch
                .plus
                .iter()
                .zip(&scratch.minus)
                .map(|(p, m)| (p - m) / (2.0 * h)),
        );
    }
}

/// The buffers of a fit, kept between fits so that a warm one allocates nothing.
#[derive(Default)]
pub struct Workspace {
    r: Vec<f64>,
    candidate_r: Vec<f64>,
    j: Vec<f64>,
    jtj: Vec<f64>,
    a: Vec<f64>,
    g: Vec<f64>,
    step: Vec<f64>,
    scratch: Scratch,
}

impl Workspace {
    /// A workspace already grown for `residuals` residuals of `dimension` parameters.
    /// Its buffers are resident from the start ([`crate::memory::prefault`]).
    pub fn with_capacity(residuals: usize, dimension: usize) -> Workspace {
        let v = |n: usize| {
            let mut v = Vec::with_capacity(n);
            crate::memory::prefault(&mut v, 0.0);
            v
        };
        Workspace {
            r: v(residuals),
            candidate_r: v(residuals),
            j: v(residuals * dimension),
            jtj: v(dimension * dimension),
            a: v(dimension * dimension),
            g: v(dimension),
            step: v(dimension),
            scratch: Scratch {
                step: v(dimension),
                plus: v(residuals),
                minus: v(residuals),
            },
        }
    }
}

/// Levenberg–Marquardt from `start`, at most `iterations` accepted steps; returns the point and
/// its sum of squares. Stops when a step improves the cost by less than 1e-14 of it.
pub fn levenberg_marquardt<P: LeastSquares>(
    problem: &P,
    start: P::Point,
    iterations: usize,
) -> (P::Point, f64) {
    levenberg_marquardt_in(problem, start, iterations, &mut Workspace::default())
}

/// [`levenberg_marquardt`] in the caller's workspace.
pub fn levenberg_marquardt_in<P: LeastSquares>(
    problem: &P,
    start: P::Point,
    iterations: usize,
    ws: &mut Workspace,
) -> (P::Point, f64) {
    let n = problem.dimension();
    let mut x = start;
    problem.residuals_into(&x, &mut ws.r);
    let mut cost = norm_squared(&ws.r);
    let mut lambda = 1e-3;
    for _ in 0..iterations {
        problem.jacobian_into(&x, &mut ws.scratch, &mut ws.j);
        let m = ws.r.len();
        // JᵀJ and g = Jᵀr, from the columns of J.
        ws.jtj.clear();
        ws.jtj.resize(n * n, 0.0);
        ws.g.clear();
        for a in 0..n {
            let ca = &ws.j[a * m..(a + 1) * m];
            ws.g.push(dot(ca, &ws.r));
            for b in 0..=a {
                let v = dot(ca, &ws.j[b * m..(b + 1) * m]);
                ws.jtj[a * n + b] = v;
                ws.jtj[b * n + a] = v;
            }
        }
        let mut improved = false;
        for _ in 0..10 {
            ws.a.clear();
            ws.a.extend_from_slice(&ws.jtj);
            for k in 0..n {
                ws.a[k * n + k] += lambda * (ws.jtj[k * n + k] + 1e-12);
            }
            ws.step.clear();
            ws.step.extend(ws.g.iter().map(|g| -g));
            if !solve_positive_definite(&mut ws.a, n, &mut ws.step) {
                lambda *= 10.0;
                continue;
            }
            let candidate = problem.moved(&x, &ws.step);
            problem.residuals_into(&candidate, &mut ws.candidate_r);
            let c = norm_squared(&ws.candidate_r);
            if c < cost {
                let converged = cost - c < 1e-14 * (1.0 + cost);
                x = candidate;
                std::mem::swap(&mut ws.r, &mut ws.candidate_r);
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

/// In four running sums: the compiler keeps them in vector lanes (one sum in order would be a
/// chain of dependent adds), and JᵀJ's dot products are most of a fit's time.
fn dot(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut sums = [0.0; 4];
    let (ca, cb) = (a.chunks_exact(4), b.chunks_exact(4));
    let tail: f64 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for ((s, x), y) in sums.iter_mut().zip(x).zip(y) {
            *s += x * y;
        }
    }
    (sums[0] + sums[1]) + (sums[2] + sums[3]) + tail
}

fn norm_squared(r: &[f64]) -> f64 {
    dot(r, r)
}

/// Solves A x = b in place (b becomes x) by Cholesky, A (n × n, row-major) symmetric positive
/// definite; false when it is not (a pivot not positive). In place: no allocation.
fn solve_positive_definite(a: &mut [f64], n: usize, b: &mut [f64]) -> bool {
    // A = L Lᵀ, L in the lower triangle of `a`.
    for j in 0..n {
        let mut d = a[j * n + j];
        for k in 0..j {
            d -= a[j * n + k] * a[j * n + k];
        }
        if !(d > 0.0 && d.is_finite()) {
            return false;
        }
        let d = d.sqrt();
        a[j * n + j] = d;
        for i in j + 1..n {
            let mut v = a[i * n + j];
            for k in 0..j {
                v -= a[i * n + k] * a[j * n + k];
            }
            a[i * n + j] = v / d;
        }
    }
    // L y = b, then Lᵀ x = y.
    for i in 0..n {
        let mut v = b[i];
        for k in 0..i {
            v -= a[i * n + k] * b[k];
        }
        b[i] = v / a[i * n + i];
    }
    for i in (0..n).rev() {
        let mut v = b[i];
        for k in i + 1..n {
            v -= a[k * n + i] * b[k];
        }
        b[i] = v / a[i * n + i];
    }
    true
}

/// A matrix as [`LeastSquares::jacobian_into`] writes it (column-major).
pub fn write_matrix(m: &DMatrix<f64>, j: &mut Vec<f64>) {
    j.clear();
    j.extend(m.iter());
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
