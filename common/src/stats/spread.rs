//! The median and spread of a set of measurements (timings in the benches).
//!
//! Invariant: the quantiles are taken by nearest rank on the sorted values,
//! so each reported figure is one of the measurements.

use serde::Serialize;

/// Median and spread of a set of timings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Spread {
    /// Median.
    pub median: f64,
    /// 10th percentile.
    pub p10: f64,
    /// 90th percentile.
    pub p90: f64,
    /// Smallest.
    pub min: f64,
    /// Largest.
    pub max: f64,
    /// Samples.
    pub n: usize,
}

impl Spread {
    /// Summarises `values`; `None` when there are none.
    pub fn try_of(values: &[f64]) -> Option<Spread> {
        let mut v = values.to_vec();
        v.sort_by(f64::total_cmp);
        let (&min, &max) = (v.first()?, v.last()?);
        let at = |q: f64| v[((v.len() - 1) as f64 * q).round() as usize];
        Some(Spread {
            median: at(0.5),
            p10: at(0.1),
            p90: at(0.9),
            min,
            max,
            n: v.len(),
        })
    }

    /// Summarises `values`; an empty set gives NaN figures and `n == 0`.
    pub fn of(values: &[f64]) -> Spread {
        Spread::try_of(values).unwrap_or(Spread {
            median: f64::NAN,
            p10: f64::NAN,
            p90: f64::NAN,
            min: f64::NAN,
            max: f64::NAN,
            n: 0,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check(values: &[f64], expect: expect_test::Expect) {
        let s = Spread::of(values);
        expect.assert_eq(&format!(
            "median {} p10 {} p90 {} min {} max {} n {}",
            s.median, s.p10, s.p90, s.min, s.max, s.n
        ));
    }

    #[test]
    fn spread_by_nearest_rank() {
        check(
            &[],
            expect_test::expect!["median NaN p10 NaN p90 NaN min NaN max NaN n 0"],
        );
        check(
            &[3.0],
            expect_test::expect!["median 3 p10 3 p90 3 min 3 max 3 n 1"],
        );
        // Unsorted input; 11 values put p10 and p90 on the 2nd and 10th.
        let values: Vec<f64> = (0..11).rev().map(f64::from).collect();
        check(
            &values,
            expect_test::expect!["median 5 p10 1 p90 9 min 0 max 10 n 11"],
        );
        // Even count: the median is the upper middle (rank 0.5 * 3 rounds to 2).
        check(
            &[4.0, 1.0, 3.0, 2.0],
            expect_test::expect!["median 3 p10 1 p90 4 min 1 max 4 n 4"],
        );
    }
}
