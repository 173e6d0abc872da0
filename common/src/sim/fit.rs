//! The calibration's fit: non-negative least squares of measured frame
//! times on the kernel's counters, and how well a fit explains its data.
//!
//! Invariants:
//! - [`nnls`] returns one non-negative coefficient per feature column (zeros
//!   when no subset of columns has a non-negative solution);
//! - the search is exhaustive over column subsets (2^k solves), so it is
//!   exact, deterministic, and meant for the handful of cost terms only.

/// Least squares with non-negative coefficients: the best fit over every
/// subset of features whose solution is non-negative.
pub fn nnls(rows: &[Vec<f64>], y: &[f64]) -> Vec<f64> {
    let k = rows.first().map_or(0, Vec::len);
    let mut best = (f64::INFINITY, vec![0.0; k]);
    for mask in 1u32..(1 << k) {
        let cols: Vec<usize> = (0..k).filter(|i| mask >> i & 1 == 1).collect();
        let m = cols.len();
        // Normal equations A^T A x = A^T y.
        let mut a = vec![vec![0.0; m + 1]; m];
        for (r, row) in rows.iter().enumerate() {
            for i in 0..m {
                for j in 0..m {
                    a[i][j] += row[cols[i]] * row[cols[j]];
                }
                a[i][m] += row[cols[i]] * y[r];
            }
        }
        // Gaussian elimination with partial pivoting.
        let mut ok = true;
        for c in 0..m {
            let p = (c..m)
                .max_by(|&i, &j| a[i][c].abs().total_cmp(&a[j][c].abs()))
                .unwrap_or(c);
            a.swap(c, p);
            if a[c][c].abs() < 1e-12 {
                ok = false;
                break;
            }
            let pivot = a[c].clone();
            for (r, row) in a.iter_mut().enumerate() {
                if r != c {
                    let f = row[c] / pivot[c];
                    for (x, p) in row.iter_mut().zip(&pivot).skip(c) {
                        *x -= f * p;
                    }
                }
            }
        }
        if !ok {
            continue;
        }
        let x: Vec<f64> = (0..m).map(|i| a[i][m] / a[i][i]).collect();
        if x.iter().any(|v| *v < 0.0) {
            continue;
        }
        let mut coef = vec![0.0; k];
        for (i, c) in cols.iter().enumerate() {
            coef[*c] = x[i];
        }
        let err: f64 = rows
            .iter()
            .zip(y)
            .map(|(row, yv)| {
                let p: f64 = row.iter().zip(&coef).map(|(a, b)| a * b).sum();
                (p - yv).powi(2)
            })
            .sum();
        if err < best.0 {
            best = (err, coef);
        }
    }
    best.1
}

/// Relative errors of a fit: median and worst of `|predicted - y| / y`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FitError {
    /// Median relative error.
    pub median: f64,
    /// Largest relative error.
    pub worst: f64,
}

/// How well `coef` explains `y` from `rows` (both as given to [`nnls`]).
pub fn fit_error(rows: &[Vec<f64>], y: &[f64], coef: &[f64]) -> FitError {
    let mut errors: Vec<f64> = rows
        .iter()
        .zip(y)
        .map(|(row, total)| {
            let p: f64 = row.iter().zip(coef).map(|(a, b)| a * b).sum::<f64>();
            ((p - total) / total).abs()
        })
        .collect();
    errors.sort_by(f64::total_cmp);
    FitError {
        worst: errors.last().copied().unwrap_or(0.0),
        median: errors.get(errors.len() / 2).copied().unwrap_or(0.0),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nnls_recovers_non_negative_coefficients() {
        let rows: Vec<Vec<f64>> = (0..20)
            .map(|i| vec![f64::from(i), f64::from(i * i % 7), 1.0])
            .collect();
        let y: Vec<f64> = rows.iter().map(|r| 3.0 * r[0] + 0.5 * r[1] + 2.0).collect();
        let c = nnls(&rows, &y);
        assert!(
            (c[0] - 3.0).abs() < 1e-6 && (c[1] - 0.5).abs() < 1e-6 && (c[2] - 2.0).abs() < 1e-6,
            "{c:?}"
        );
        let e = fit_error(&rows[1..], &y[1..], &c);
        assert!(e.worst < 1e-9 && e.median <= e.worst, "{e:?}");
    }

    #[test]
    fn nnls_clamps_a_negative_term_to_zero() {
        // y = 2a - b: the unconstrained fit wants a negative b; the best
        // non-negative fit drops b.
        let rows: Vec<Vec<f64>> = (1..10)
            .map(|i| vec![f64::from(i), f64::from(i % 3)])
            .collect();
        let y: Vec<f64> = rows.iter().map(|r| 2.0 * r[0] - r[1]).collect();
        let c = nnls(&rows, &y);
        assert_eq!(c[1], 0.0, "{c:?}");
        assert!(c[0] > 0.0 && c.iter().all(|v| *v >= 0.0), "{c:?}");
        let e = fit_error(&rows, &y, &c);
        assert!(e.worst > 0.0, "a clamped fit is not exact: {e:?}");
    }

    #[test]
    fn nnls_without_features_is_empty() {
        assert!(nnls(&[], &[]).is_empty());
        assert_eq!(nnls(&[vec![0.0]], &[1.0]), vec![0.0]);
    }
}
