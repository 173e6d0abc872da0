//! Transfer functions: piecewise-linear opacity and colour over voxel values.
//!
//! Opacity control points give opacity *per voxel of path length*; renderers
//! correct it for their step with `1 - (1 - a)^(dt)` (opacity correction).
//!
//! Invariants:
//! - control points are finite, sorted by value (equal values make a step:
//!   a zero-width ramp), opacities and colours lie in `[0, 1]`; checked by
//!   [`TransferFunction::validate`] before any renderer sees the function;
//! - a value maps to opacity exactly 0 through the lookup table only if the
//!   table entries around it are all 0, so [`Lut::is_transparent`] proves that
//!   every sample in a value range contributes nothing, and skipping such a
//!   cell changes no bit of any pixel.

use glam::Vec4;
use serde::{Deserialize, Serialize};
use wide::f32x4;

use crate::volume::ValueRange;

/// Entries of a lookup table.
pub const LUT_SIZE: usize = 4096;

/// Errors in a transfer function.
#[derive(Debug, thiserror::Error, PartialEq)]
#[non_exhaustive]
pub enum TfError {
    /// The TOML text could not be parsed.
    #[error("transfer function is not valid TOML: {0}")]
    Toml(String),
    /// A list of control points is empty.
    #[error("transfer function field `{0}` needs at least one control point")]
    Empty(&'static str),
    /// Control points are out of order or out of range.
    #[error("transfer function field `{field}`, point {index}: {reason}")]
    BadPoint {
        /// `opacity` or `color`.
        field: &'static str,
        /// Index of the point.
        index: usize,
        /// What is wrong.
        reason: String,
    },
    /// No preset has this name.
    #[error("unknown transfer-function preset `{0}` (known: {1})")]
    UnknownPreset(String, String),
}

/// A piecewise-linear transfer function.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TransferFunction {
    /// `[value, opacity]` control points, opacity per voxel length.
    pub opacity: Vec<[f32; 2]>,
    /// `[value, r, g, b]` control points.
    pub color: Vec<[f32; 4]>,
}

impl TransferFunction {
    /// Parses the TOML form:
    /// ```toml
    /// opacity = [[0, 0.0], [60, 0.0], [120, 0.05]]
    /// color = [[0, 1.0, 0.8, 0.6], [255, 1.0, 1.0, 1.0]]
    /// ```
    pub fn from_toml(text: &str) -> Result<TransferFunction, TfError> {
        let tf: TransferFunction =
            toml::from_str(text).map_err(|e| TfError::Toml(e.to_string()))?;
        tf.validate()?;
        Ok(tf)
    }

    /// The TOML form.
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("invariant: a transfer function serialises")
    }

    /// A ramp of constant colour: transparent below `lo`, rising linearly to
    /// `alpha` at `hi` and staying there.
    pub fn ramp(lo: f32, hi: f32, alpha: f32, rgb: [f32; 3]) -> TransferFunction {
        TransferFunction {
            opacity: vec![[lo, 0.0], [hi, alpha]],
            color: vec![[lo, rgb[0], rgb[1], rgb[2]]],
        }
    }

    /// Checks every control point.
    pub fn validate(&self) -> Result<(), TfError> {
        if self.opacity.is_empty() {
            return Err(TfError::Empty("opacity"));
        }
        if self.color.is_empty() {
            return Err(TfError::Empty("color"));
        }
        let bad = |field, index, reason: &str| TfError::BadPoint {
            field,
            index,
            reason: reason.to_string(),
        };
        for (i, p) in self.opacity.iter().enumerate() {
            if !p.iter().all(|x| x.is_finite()) {
                return Err(bad("opacity", i, "values must be finite"));
            }
            if !(0.0..=1.0).contains(&p[1]) {
                return Err(bad("opacity", i, "opacity must lie in [0, 1]"));
            }
            if i > 0 && p[0] < self.opacity[i - 1][0] {
                return Err(bad("opacity", i, "points must be sorted by value"));
            }
        }
        for (i, p) in self.color.iter().enumerate() {
            if !p.iter().all(|x| x.is_finite()) {
                return Err(bad("color", i, "values must be finite"));
            }
            if !p[1..].iter().all(|c| (0.0..=1.0).contains(c)) {
                return Err(bad("color", i, "colour components must lie in [0, 1]"));
            }
            if i > 0 && p[0] < self.color[i - 1][0] {
                return Err(bad("color", i, "points must be sorted by value"));
            }
        }
        Ok(())
    }

    /// Exact opacity at `v` (per voxel length), in f64, for the reference.
    pub fn opacity_at(&self, v: f64) -> f64 {
        pwl(&self.opacity, v, |p| [f64::from(p[1])])[0]
    }

    /// Exact colour at `v`, in f64, for the reference.
    pub fn color_at(&self, v: f64) -> [f64; 3] {
        pwl(&self.color, v, |p| {
            [f64::from(p[1]), f64::from(p[2]), f64::from(p[3])]
        })
    }

    /// Smallest and largest control-point value.
    pub fn domain(&self) -> (f32, f32) {
        let xs = self
            .opacity
            .iter()
            .map(|p| p[0])
            .chain(self.color.iter().map(|p| p[0]));
        let (mut lo, mut hi) = (f32::INFINITY, f32::NEG_INFINITY);
        for x in xs {
            lo = lo.min(x);
            hi = hi.max(x);
        }
        (lo, hi)
    }

    /// True when no value at all gets opacity.
    pub fn is_all_transparent(&self) -> bool {
        self.opacity.iter().all(|p| p[1] == 0.0)
    }
}

/// Evaluates a piecewise-linear function through sorted points, holding the
/// end values outside; at a step (two points at one value) the upper side
/// wins.
fn pwl<P, const N: usize>(points: &[P], v: f64, value: impl Fn(&P) -> [f64; N]) -> [f64; N]
where
    P: AsRef<[f32]>,
{
    let x = |p: &P| f64::from(p.as_ref()[0]);
    let first = &points[0];
    if v < x(first) {
        return value(first);
    }
    // The last point at or below v.
    let idx = points.partition_point(|p| x(p) <= v);
    let lower = &points[idx - 1];
    match points.get(idx) {
        None => value(lower),
        Some(upper) => {
            let (x0, x1) = (x(lower), x(upper));
            let t = (v - x0) / (x1 - x0);
            let (a, b) = (value(lower), value(upper));
            std::array::from_fn(|i| a[i] + (b[i] - a[i]) * t)
        }
    }
}

/// A transfer function sampled for one step length: colour and corrected
/// opacity at [`LUT_SIZE`] evenly spaced values, linearly interpolated.
#[derive(Clone, Debug)]
pub struct Lut {
    lo: f32,
    inv_step: f32,
    /// `[r, g, b, alpha]` per entry; alpha corrected for the step. A fixed
    /// size, so clamped indices need no bounds checks.
    entries: Box<[Vec4; LUT_SIZE]>,
    /// Smallest index at or after `i` with non-zero opacity (or LUT_SIZE).
    next_opaque: Vec<u32>,
}

impl Lut {
    /// Samples `tf` for a step of `step_voxels` voxel lengths.
    pub fn new(tf: &TransferFunction, step_voxels: f32) -> Lut {
        let (lo, hi) = tf.domain();
        // The span in f64: control points near ±f32::MAX must not overflow.
        let (lo, hi) = (f64::from(lo), f64::from(hi));
        let span = if hi > lo { hi - lo } else { 1.0 };
        // A step at the lowest control value (two points there) must not
        // leak to the values below it, which the table clamps to entry 0:
        // then the table starts one entry lower, where the held value is.
        let below = lo - span;
        let step_at_lo =
            tf.opacity_at(below) != tf.opacity_at(lo) || tf.color_at(below) != tf.color_at(lo);
        let (start, step, inv_step) = if step_at_lo {
            let d = span / (LUT_SIZE - 2) as f64;
            (lo - d, d, 1.0 / d)
        } else {
            let n = (LUT_SIZE - 1) as f64;
            (lo, span / n, n / span)
        };
        let exponent = f64::from(step_voxels);
        let entries: Vec<Vec4> = (0..LUT_SIZE)
            .map(|i| {
                let v = start + step * i as f64;
                let a = tf.opacity_at(v).clamp(0.0, 1.0);
                let corrected = if a == 0.0 {
                    0.0
                } else {
                    1.0 - (1.0 - a).powf(exponent)
                };
                let c = tf.color_at(v);
                Vec4::new(c[0] as f32, c[1] as f32, c[2] as f32, corrected as f32)
            })
            .collect();
        let entries: Box<[Vec4; LUT_SIZE]> = entries
            .into_boxed_slice()
            .try_into()
            .expect("invariant: the table has LUT_SIZE entries");
        let mut next_opaque = vec![LUT_SIZE as u32; LUT_SIZE + 1];
        for i in (0..LUT_SIZE).rev() {
            next_opaque[i] = if entries[i].w > 0.0 {
                i as u32
            } else {
                next_opaque[i + 1]
            };
        }
        Lut {
            lo: start as f32,
            inv_step: inv_step as f32,
            entries,
            next_opaque,
        }
    }

    /// Position of `v` in entry units, clamped into the table.
    #[inline]
    fn position(&self, v: f32) -> f32 {
        ((v - self.lo) * self.inv_step).clamp(0.0, (LUT_SIZE - 1) as f32)
    }

    /// Colour and corrected opacity at `v`.
    #[inline]
    pub fn lookup(&self, v: f32) -> [f32; 4] {
        self.lookup_vec4(v).to_array()
    }

    /// [`Lut::lookup`] as a vector: `a + (b - a) * f` per channel between
    /// the two entries around `v` (the same arithmetic lane by lane).
    #[inline(always)]
    pub(crate) fn lookup_vec4(&self, v: f32) -> Vec4 {
        let u = self.position(v);
        // `u` lies in [0, LUT_SIZE - 1], where truncation is the floor and
        // the vector conversion needs no saturation fix-ups.
        let i = (f32x4::splat(u).fast_trunc_int().to_array()[0] as usize).min(LUT_SIZE - 2);
        let f = u - i as f32;
        let a = self.entries[i];
        let b = self.entries[i + 1];
        a + (b - a) * f
    }

    /// Corrected opacity only at `v` (same arithmetic as [`Lut::lookup`]).
    #[inline]
    pub fn alpha(&self, v: f32) -> f32 {
        self.lookup_vec4(v).w
    }

    /// True when every value in `range` (widened by one entry each side for
    /// rounding) maps to opacity exactly 0.
    pub fn is_transparent(&self, range: ValueRange) -> bool {
        self.entries_transparent(self.entry(range.min), self.entry(range.max))
    }

    /// The table entry at or below `v` (`0..LUT_SIZE`); monotone in `v`, so
    /// the entry of a range's minimum (maximum) is the minimum (maximum) of
    /// its values' entries.
    #[inline]
    pub(crate) fn entry(&self, v: f32) -> u16 {
        self.position(v) as u16
    }

    /// [`Lut::is_transparent`] for values whose entries lie in `lo..=hi`.
    #[inline]
    pub(crate) fn entries_transparent(&self, lo: u16, hi: u16) -> bool {
        let lo = usize::from(lo).saturating_sub(1);
        let hi = (usize::from(hi) + 2).min(LUT_SIZE - 1);
        self.next_opaque[lo] as usize > hi
    }
}

/// Names of the built-in presets.
pub const PRESETS: &[&str] = &["simple", "capsid", "density", "head", "bone", "soft"];

/// A preset by name. `range` is the data's value range, used by the
/// presets that scale to the data (`bone`, `soft`, and as fall-back).
pub fn preset(name: &str, range: ValueRange) -> Result<TransferFunction, TfError> {
    let (lo, hi) = (range.min, range.max.max(range.min + 1e-6));
    let at = |frac: f32| lo + (hi - lo) * frac;
    let tf = match name {
        // Table 3.1: simple128 and capsid256 use opacity 0.01 per occupied voxel.
        "simple" => TransferFunction {
            opacity: vec![[0.0, 0.0], [40.0, 0.0], [128.0, 0.01], [255.0, 0.01]],
            color: vec![
                [0.0, 0.9, 0.6, 0.3],
                [128.0, 1.0, 0.85, 0.5],
                [255.0, 1.0, 1.0, 0.9],
            ],
        },
        // The seed renders capsid256 at 0.01 per voxel (`paravol bench` does
        // too); the preset is a little denser so a single frame reads well.
        "capsid" => TransferFunction {
            opacity: vec![[0.0, 0.0], [40.0, 0.0], [128.0, 0.03], [255.0, 0.03]],
            color: vec![
                [0.0, 0.3, 0.5, 1.0],
                [128.0, 0.6, 0.8, 1.0],
                [255.0, 1.0, 1.0, 1.0],
            ],
        },
        "density" => TransferFunction {
            opacity: vec![
                [at(0.0), 0.0],
                [at(0.35), 0.0],
                [at(0.6), 0.08],
                [at(1.0), 0.4],
            ],
            color: vec![
                [at(0.0), 0.2, 0.3, 0.9],
                [at(0.5), 0.3, 0.9, 0.5],
                [at(1.0), 1.0, 0.9, 0.3],
            ],
        },
        // The head phantom (scene `head`, CT-like units 0..3000): faint brain,
        // brighter lesions, a translucent skull.
        "head" => TransferFunction {
            opacity: vec![
                [0.0, 0.0],
                [350.0, 0.0],
                [600.0, 0.002],
                [760.0, 0.002],
                [900.0, 0.02],
                [1100.0, 0.02],
                [1500.0, 0.0],
                [2200.0, 0.02],
                [3000.0, 0.06],
            ],
            color: vec![
                [0.0, 0.8, 0.4, 0.3],
                [600.0, 0.95, 0.55, 0.5],
                [900.0, 1.0, 0.85, 0.3],
                [1500.0, 0.9, 0.8, 0.7],
                [3000.0, 1.0, 1.0, 0.97],
            ],
        },
        "bone" => TransferFunction {
            opacity: vec![
                [at(0.0), 0.0],
                [at(0.12), 0.0],
                [at(0.2), 0.03],
                [at(0.55), 0.06],
                [at(0.7), 0.9],
                [at(1.0), 1.0],
            ],
            color: vec![
                [at(0.0), 0.6, 0.3, 0.2],
                [at(0.25), 0.9, 0.6, 0.45],
                [at(0.7), 1.0, 0.97, 0.9],
                [at(1.0), 1.0, 1.0, 1.0],
            ],
        },
        "soft" => TransferFunction {
            opacity: vec![
                [at(0.0), 0.0],
                [at(0.15), 0.0],
                [at(0.4), 0.04],
                [at(1.0), 0.2],
            ],
            color: vec![[at(0.0), 0.8, 0.5, 0.4], [at(1.0), 1.0, 0.95, 0.85]],
        },
        _ => return Err(TfError::UnknownPreset(name.to_string(), PRESETS.join(", "))),
    };
    tf.validate()?;
    Ok(tf)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_step_at_the_lowest_value_does_not_leak_below_it() {
        let tf = TransferFunction {
            opacity: vec![[100.0, 0.0], [100.0, 0.5]],
            color: vec![[100.0, 1.0, 1.0, 1.0]],
        };
        let lut = Lut::new(&tf, 1.0);
        assert_eq!(lut.alpha(99.0), 0.0);
        assert_eq!(lut.alpha(0.0), 0.0);
        // The table is linear between entries: at the step itself it is
        // within one part in a thousand of the upper side.
        assert!(
            (lut.alpha(100.0) - 0.5).abs() < 1e-3,
            "{}",
            lut.alpha(100.0)
        );
        assert_eq!(lut.alpha(200.0), 0.5);
        assert!(!lut.is_transparent(ValueRange {
            min: 100.0,
            max: 100.0
        }));
    }

    #[test]
    fn a_domain_wider_than_f32_can_span_builds_a_table() {
        let tf = TransferFunction {
            opacity: vec![[-2e38, 0.0], [2e38, 1.0]],
            color: vec![[-2e38, 0.0, 0.0, 0.0], [2e38, 1.0, 1.0, 1.0]],
        };
        let lut = Lut::new(&tf, 1.0);
        let mid = lut.alpha(0.0);
        assert!((0.45..=0.55).contains(&mid), "{mid}");
        assert_eq!(lut.alpha(-3e38), 0.0);
        assert_eq!(lut.alpha(3e38), 1.0);
    }

    #[test]
    fn parses_and_rejects_toml() {
        let tf =
            TransferFunction::from_toml("opacity = [[0, 0.0], [10, 0.5]]\ncolor = [[0, 1, 1, 1]]")
                .unwrap();
        assert_eq!(tf.opacity_at(5.0), 0.25);
        assert_eq!(TransferFunction::from_toml(&tf.to_toml()).unwrap(), tf);
        let err =
            TransferFunction::from_toml("opacity = [[10, 0.0], [0, 0.5]]\ncolor = [[0,1,1,1]]")
                .unwrap_err();
        assert!(
            err.to_string().contains("point 1: points must be sorted"),
            "{err}"
        );
        let err =
            TransferFunction::from_toml("opacity = [[0, 2.0]]\ncolor = [[0,1,1,1]]").unwrap_err();
        assert!(err.to_string().contains("[0, 1]"), "{err}");
        assert!(matches!(
            TransferFunction::from_toml("opacity = ["),
            Err(TfError::Toml(_))
        ));
        assert!(matches!(
            TransferFunction::from_toml("opacity = []\ncolor = [[0,1,1,1]]"),
            Err(TfError::Empty("opacity"))
        ));
    }

    #[test]
    fn zero_width_ramp_is_a_step() {
        let tf = TransferFunction {
            opacity: vec![[0.0, 0.0], [50.0, 0.0], [50.0, 1.0], [100.0, 1.0]],
            color: vec![[0.0, 1.0, 1.0, 1.0]],
        };
        tf.validate().unwrap();
        assert_eq!(tf.opacity_at(49.999), 0.0);
        assert_eq!(tf.opacity_at(50.0), 1.0);
        assert_eq!(tf.opacity_at(75.0), 1.0);
        let lut = Lut::new(&tf, 1.0);
        assert!(lut.is_transparent(ValueRange::new(0.0, 49.0)));
        assert!(!lut.is_transparent(ValueRange::new(0.0, 50.0)));
    }

    #[test]
    fn lut_transparency_is_conservative() {
        let tf = preset("capsid", ValueRange::new(0.0, 255.0)).unwrap();
        let lut = Lut::new(&tf, 1.0);
        assert!(lut.is_transparent(ValueRange::new(0.0, 39.0)));
        assert!(!lut.is_transparent(ValueRange::new(0.0, 41.0)));
        // Every value the table calls transparent really has alpha 0.
        for i in 0..=400 {
            let v = i as f32 * 0.1;
            if lut.is_transparent(ValueRange::new(v, v)) {
                assert_eq!(lut.alpha(v), 0.0, "value {v}");
            }
        }
    }

    #[test]
    fn opacity_correction_matches_step() {
        let tf = TransferFunction::ramp(0.0, 1.0, 0.5, [1.0, 1.0, 1.0]);
        let half = Lut::new(&tf, 0.5).alpha(1.0);
        let one = Lut::new(&tf, 1.0).alpha(1.0);
        // Two half steps compose to one full step.
        let two_halves = 1.0 - (1.0 - half) * (1.0 - half);
        assert!((two_halves - one).abs() < 1e-6, "{two_halves} vs {one}");
    }

    #[test]
    fn presets_are_valid() {
        for name in PRESETS {
            preset(name, ValueRange::new(0.0, 4095.0)).unwrap();
        }
        assert!(preset("nope", ValueRange::new(0.0, 1.0)).is_err());
    }
}
