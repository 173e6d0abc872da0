//! The Pareto front of (time, accuracy) points, where lower time and higher
//! PSNR are better, with tolerances that make near-equal figures ties.
//!
//! Invariants:
//! - [`pareto_front`] is a pure function of the points and the ties;
//! - a point with an invalid time (not finite, negative) or a NaN PSNR is
//!   never on the front and dominates nothing, so the front is never empty
//!   when one point is valid.

use serde::Serialize;

/// How close two figures must be to count as a tie when deciding dominance.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Ties {
    /// Relative: `q` is clearly faster than `p` when
    /// `q_ms < p_ms * (1 - time_rel)`.
    pub time_rel: f64,
    /// Absolute: `q` is clearly more accurate when
    /// `q_psnr > p_psnr + psnr_db`.
    pub psnr_db: f64,
}

/// Whether each point `(ms, psnr_db)` lies on the Pareto front, where lower
/// time and higher PSNR are better.
///
/// `q` dominates `p` when it is no slower and no less accurate, and clearly
/// better in one of the two (by more than `ties`); with zero ties this is
/// plain Pareto dominance. A point with a time that is not a finite
/// non-negative number, or a NaN PSNR, is never on the front and dominates
/// nothing; an infinite PSNR (identical to the reference) beats every
/// finite one. Because a dominating point is also dominating without ties,
/// the front is never empty when one point is valid.
pub fn pareto_front(points: &[(f64, f64)], ties: Ties) -> Vec<bool> {
    points
        .iter()
        .map(|&p| valid(p) && !points.iter().any(|&q| dominates(q, p, ties)))
        .collect()
}

/// The front's points ordered by time, for drawing it as a line.
pub fn front_line(points: &[(f64, f64)], on_front: &[bool]) -> Vec<(f64, f64)> {
    let mut line: Vec<(f64, f64)> = points
        .iter()
        .zip(on_front)
        .filter(|(_, on)| **on)
        .map(|(p, _)| *p)
        .collect();
    line.sort_by(|a, b| a.0.total_cmp(&b.0).then(b.1.total_cmp(&a.1)));
    line
}

/// Whether `q` dominates `p` (see [`pareto_front`]): no slower, no less
/// accurate, and clearly better in one of the two; never when either point
/// is invalid.
pub fn dominates(q: (f64, f64), p: (f64, f64), ties: Ties) -> bool {
    valid(q)
        && valid(p)
        && q.0 <= p.0
        && q.1 >= p.1
        && (q.0 < p.0 * (1.0 - ties.time_rel) || q.1 > p.1 + ties.psnr_db)
}

fn valid((ms, psnr): (f64, f64)) -> bool {
    ms.is_finite() && ms >= 0.0 && !psnr.is_nan()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Renders the front as one character per point: `*` on, `.` off.
    fn check(points: &[(f64, f64)], ties: (f64, f64), expect: &str) {
        let ties = Ties {
            time_rel: ties.0,
            psnr_db: ties.1,
        };
        let got: String = pareto_front(points, ties)
            .iter()
            .map(|&on| if on { '*' } else { '.' })
            .collect();
        assert_eq!(got, expect, "points {points:?}, ties {ties:?}");
    }

    #[test]
    fn pareto_front_without_ties() {
        check(&[], (0.0, 0.0), "");
        check(&[(10.0, 40.0)], (0.0, 0.0), "*");
        // Faster-and-worse and slower-and-better both stay; the one that is
        // slower and worse than another goes.
        check(
            &[(10.0, 40.0), (5.0, 30.0), (20.0, 50.0), (12.0, 35.0)],
            (0.0, 0.0),
            "***.",
        );
        // Equal time: the more accurate wins. Equal PSNR: the faster wins.
        check(&[(10.0, 40.0), (10.0, 41.0)], (0.0, 0.0), ".*");
        check(&[(10.0, 40.0), (9.0, 40.0)], (0.0, 0.0), ".*");
        // Identical points do not dominate each other.
        check(&[(10.0, 40.0), (10.0, 40.0)], (0.0, 0.0), "**");
        // Dominance is by the best, not the neighbour in time order.
        check(
            &[(30.0, 45.0), (10.0, 50.0), (20.0, 48.0)],
            (0.0, 0.0),
            ".*.",
        );
    }

    #[test]
    fn pareto_front_with_ties() {
        // 1% faster with the same pixels is a tie at 2%, a win at 0%.
        check(&[(10.0, 40.0), (9.9, 40.0)], (0.02, 0.0), "**");
        check(&[(10.0, 40.0), (9.9, 40.0)], (0.0, 0.0), ".*");
        // 10% faster wins whatever the tie.
        check(&[(10.0, 40.0), (9.0, 40.0)], (0.02, 0.0), ".*");
        // A hair more accurate and a hair faster: still a tie.
        check(&[(10.0, 40.0), (9.95, 40.005)], (0.02, 0.01), "**");
        // Clearly more accurate and no slower: a win.
        check(&[(10.0, 40.0), (9.95, 40.5)], (0.02, 0.01), ".*");
        // A tie never lets a slower point dominate.
        check(&[(10.0, 40.0), (10.1, 45.0)], (0.02, 0.01), "**");
    }

    #[test]
    fn pareto_front_odd_values() {
        // Infinite PSNR beats finite; two exact renders tie on PSNR.
        check(
            &[(10.0, f64::INFINITY), (5.0, 30.0), (12.0, f64::INFINITY)],
            (0.0, 0.0),
            "**.",
        );
        // NaN figures are off the front and dominate nothing.
        check(
            &[
                (f64::NAN, 50.0),
                (10.0, 40.0),
                (11.0, f64::NAN),
                (-1.0, 60.0),
            ],
            (0.0, 0.0),
            ".*..",
        );
    }

    #[test]
    fn front_line_is_ordered_by_time() {
        let points = [(20.0, 50.0), (5.0, 30.0), (12.0, 35.0), (10.0, 40.0)];
        let on = pareto_front(
            &points,
            Ties {
                time_rel: 0.0,
                psnr_db: 0.0,
            },
        );
        assert_eq!(
            front_line(&points, &on),
            vec![(5.0, 30.0), (10.0, 40.0), (20.0, 50.0)]
        );
    }
}
