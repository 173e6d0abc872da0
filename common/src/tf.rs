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

/// As [`pwl`], but the limit from below: at a step the lower side wins.
fn pwl_below<P, const N: usize>(points: &[P], v: f64, value: impl Fn(&P) -> [f64; N]) -> [f64; N]
where
    P: AsRef<[f32]>,
{
    let x = |p: &P| f64::from(p.as_ref()[0]);
    // The first point at or above v.
    let idx = points.partition_point(|p| x(p) < v);
    if idx == 0 {
        return value(&points[0]);
    }
    let lower = &points[idx - 1];
    match points.get(idx) {
        None => value(lower),
        // On a point exactly, as `pwl` is off steps (no rounding of `t`).
        Some(upper) if x(upper) == v => value(upper),
        Some(upper) => {
            let (x0, x1) = (x(lower), x(upper));
            let t = (v - x0) / (x1 - x0);
            let (a, b) = (value(lower), value(upper));
            std::array::from_fn(|i| a[i] + (b[i] - a[i]) * t)
        }
    }
}

/// True when two consecutive control points share a value but not an output.
fn has_step<const M: usize>(points: &[[f32; M]]) -> bool {
    points
        .windows(2)
        .any(|w| w[0][0] == w[1][0] && w[0][1..] != w[1][1..])
}

/// A transfer function sampled for one step length: colour and corrected
/// opacity on [`LUT_SIZE`] evenly spaced knots, linearly interpolated
/// between them.
///
/// Each of the `LUT_SIZE - 1` intervals stores its own two ends: the value
/// at its lower knot from above and at its upper knot from below. Where the
/// function is continuous the two agree with the neighbours'; where a step
/// of the transfer function sits on a knot, the interval below it ends on
/// the lower side and the interval from it starts on the upper side, so a
/// value at the step gets exactly the upper side and a value just below it
/// gets no part of it. A function with a step is sampled on a grid whose
/// spacing is a power of two and whose knots are multiples of it, so every
/// step at a multiple of the spacing (every integer while the domain spans
/// at most about 4,090) falls on a knot and the f32 position arithmetic is
/// exact there (docs/conventions.md).
#[derive(Clone, Debug)]
pub struct Lut {
    lo: f32,
    inv_step: f32,
    /// `[lower end, upper end]` of each interval as `[r, g, b, alpha]`;
    /// alpha corrected for the step. A fixed size, so clamped indices need
    /// no bounds checks.
    segments: Box<[[Vec4; 2]; LUT_SIZE - 1]>,
    /// Smallest interval at or after `i` with non-zero opacity at either
    /// end (or `LUT_SIZE`).
    next_opaque: Vec<u32>,
    /// The quality setting the table was built for: it decides what a
    /// prepared cell stores and how the kernel classifies, so every node
    /// of a job, preparing cells with the job's table, does the same.
    quality: Quality,
}

/// The knot grid of a table: first knot, spacing and its reciprocal, in f64.
fn grid(tf: &TransferFunction) -> (f64, f64, f64) {
    let (lo, hi) = tf.domain();
    // The span in f64: control points near ±f32::MAX must not overflow.
    let (lo, hi) = (f64::from(lo), f64::from(hi));
    let span = if hi > lo { hi - lo } else { 1.0 };
    // A step at the lowest control value (two points there) must not
    // leak to the values below it, which the table clamps to its first
    // knot: then the table starts a knot lower, where the held value is.
    let below = lo - span;
    let step_at_lo =
        tf.opacity_at(below) != tf.opacity_at(lo) || tf.color_at(below) != tf.color_at(lo);
    if has_step(&tf.opacity) || has_step(&tf.color) {
        // Likewise at the top, where values clamp to the last knot.
        let opacity_below = pwl_below(&tf.opacity, hi, |p| [f64::from(p[1])])[0];
        let color_below = pwl_below(&tf.color, hi, |p| {
            [f64::from(p[1]), f64::from(p[2]), f64::from(p[3])]
        });
        let step_at_hi = opacity_below != tf.opacity_at(hi) || color_below != tf.color_at(hi);
        if let Some((start, d)) = step_grid(lo, hi, step_at_lo, step_at_hi) {
            return (start, d, 1.0 / d);
        }
    }
    if step_at_lo {
        let d = span / (LUT_SIZE - 2) as f64;
        (lo - d, d, 1.0 / d)
    } else {
        let n = (LUT_SIZE - 1) as f64;
        (lo, span / n, n / span)
    }
}

/// The grid for a function with steps: a power-of-two spacing `d` no finer
/// than the f32 ulp of the domain's magnitude, knots at multiples of `d`
/// from `floor(lo / d) * d` (a knot lower with a step at `lo`) to
/// `ceil(hi / d) * d` (a knot higher with a step at `hi`). Then for a first
/// knot `s0 >= 0` and any f32 `v >= s0`, `(v - s0) / d` is exact in f32,
/// so a step on a knot is exact from both sides. `None` when the knots
/// would leave the f32 range.
fn step_grid(lo: f64, hi: f64, step_at_lo: bool, step_at_hi: bool) -> Option<(f64, f64)> {
    let magnitude = lo.abs().max(hi.abs());
    let ulp = if magnitude > 0.0 {
        2f64.powi(magnitude.log2().floor() as i32 - 23)
    } else {
        f64::from(f32::MIN_POSITIVE)
    };
    let mut d = 2f64.powi(((hi - lo) / (LUT_SIZE - 4) as f64).log2().ceil() as i32);
    if !(d.is_finite() && d > 0.0) || d < ulp {
        d = ulp;
    }
    loop {
        let start = (lo / d).floor() * d - if step_at_lo { d } else { 0.0 };
        let end = (hi / d).ceil() * d + if step_at_hi { d } else { 0.0 };
        if (end - start) / d <= (LUT_SIZE - 1) as f64 {
            let fits = |x: f64| x.abs() <= f64::from(f32::MAX);
            return (fits(start) && fits(end) && fits(1.0 / d)).then_some((start, d));
        }
        d *= 2.0;
    }
}

/// How samples are classified: the quality setting (job key
/// `[sampling] quality`, flag `--quality`; docs/conventions.md). A setting
/// changes pixels, so it is part of what determines a frame; for a given
/// setting frames stay bit-identical across tiles, cells, cache, threads
/// and workers.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Quality {
    /// Interpolate the voxel values, then classify the sample (the lookup
    /// table) and shade it with its interpolated gradient.
    #[default]
    Exact,
    /// Classify each voxel once per job (the table at the voxel's value:
    /// colour and corrected opacity, stored in the prepared cell beside the
    /// voxel's gradient), then interpolate the classified colour and
    /// opacity trilinearly: one interpolation of stored records per sample
    /// instead of value, table and gradient. Differs from `exact` only
    /// where the transfer function is not linear between a sample's
    /// voxels. Nearest sampling classifies one voxel either way, so there
    /// it renders exactly as `exact`.
    Preclassified,
    /// `preclassified`, and shaded through quantised normals, as VolPack
    /// shades: each voxel's gradient is reduced once per cell to one of 64²
    /// directions (hemi-octahedral, two-sided), and a sample takes its
    /// nearest voxel's direction, whose Phong factors come from a table
    /// built once per frame (`render::normals`), instead of interpolating
    /// a gradient and evaluating the lights per sample.
    Quantised,
}

impl Quality {
    /// Every setting, default first.
    pub const ALL: [Quality; 3] = [Quality::Exact, Quality::Preclassified, Quality::Quantised];

    /// The lowercase name (the job key's value).
    pub fn name(self) -> &'static str {
        match self {
            Quality::Exact => "exact",
            Quality::Preclassified => "preclassified",
            Quality::Quantised => "quantised",
        }
    }

    /// The setting named `name`.
    pub fn from_name(name: &str) -> Option<Quality> {
        Quality::ALL.into_iter().find(|q| q.name() == name)
    }
}

impl Lut {
    /// This table, serving `quality` (see `render::Lut::for_settings`,
    /// which builds the table of a render's settings).
    pub fn with_quality(self, quality: Quality) -> Lut {
        Lut { quality, ..self }
    }

    /// The quality setting the table serves ([`Quality::Exact`] unless
    /// given by [`Lut::with_quality`]).
    pub fn quality(&self) -> Quality {
        self.quality
    }

    /// Samples `tf` for a step of `step_voxels` voxel lengths, for the
    /// exact quality setting.
    pub fn new(tf: &TransferFunction, step_voxels: f32) -> Lut {
        let (start, step, inv_step) = grid(tf);
        let exponent = f64::from(step_voxels);
        let entry = |c: [f64; 3], a: f64| {
            let a = a.clamp(0.0, 1.0);
            let corrected = if a == 0.0 {
                0.0
            } else {
                1.0 - (1.0 - a).powf(exponent)
            };
            Vec4::new(c[0] as f32, c[1] as f32, c[2] as f32, corrected as f32)
        };
        let above = |v: f64| entry(tf.color_at(v), tf.opacity_at(v));
        let below = |v: f64| {
            let a = pwl_below(&tf.opacity, v, |p| [f64::from(p[1])])[0];
            let c = pwl_below(&tf.color, v, |p| {
                [f64::from(p[1]), f64::from(p[2]), f64::from(p[3])]
            });
            entry(c, a)
        };
        let segments: Vec<[Vec4; 2]> = (0..LUT_SIZE - 1)
            .map(|i| {
                let v0 = start + step * i as f64;
                let v1 = start + step * (i + 1) as f64;
                [above(v0), below(v1)]
            })
            .collect();
        let segments: Box<[[Vec4; 2]; LUT_SIZE - 1]> = segments
            .into_boxed_slice()
            .try_into()
            .expect("invariant: the table has LUT_SIZE - 1 intervals");
        let mut next_opaque = vec![LUT_SIZE as u32; LUT_SIZE];
        for i in (0..LUT_SIZE - 1).rev() {
            let [a, b] = segments[i];
            next_opaque[i] = if a.w > 0.0 || b.w > 0.0 {
                i as u32
            } else {
                next_opaque[i + 1]
            };
        }
        Lut {
            lo: start as f32,
            inv_step: inv_step as f32,
            segments,
            next_opaque,
            quality: Quality::Exact,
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
    /// the two ends of the interval holding `v` (the same arithmetic lane by
    /// lane).
    #[inline(always)]
    pub(crate) fn lookup_vec4(&self, v: f32) -> Vec4 {
        let u = self.position(v);
        // `u` lies in [0, LUT_SIZE - 1], where truncation is the floor and
        // the vector conversion needs no saturation fix-ups.
        let i = (f32x4::splat(u).fast_trunc_int().to_array()[0] as usize).min(LUT_SIZE - 2);
        let f = u - i as f32;
        let [a, b] = self.segments[i];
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

    /// [`Lut::is_transparent`] for values whose entries lie in `lo..=hi`:
    /// the intervals from `lo - 1` to `hi + 1` are transparent at both ends.
    #[inline]
    pub(crate) fn entries_transparent(&self, lo: u16, hi: u16) -> bool {
        let lo = usize::from(lo).saturating_sub(1);
        let hi = (usize::from(hi) + 1).min(LUT_SIZE - 2);
        self.next_opaque[lo] as usize > hi
    }
}

/// Names of the built-in presets.
pub const PRESETS: &[&str] = &[
    "simple", "capsid", "density", "head", "bone", "soft", "labels",
];

/// The narrowest range a scaled preset spreads over, relative to the
/// magnitude of its values: 2^-10 (about 8,000 f32 ulps), so its control
/// points stay distinct and ordered in f32.
pub const PRESET_MIN_RELATIVE_WIDTH: f64 = 1.0 / 1024.0;
/// The narrowest range a scaled preset spreads over near zero: 2^-100.
pub const PRESET_MIN_WIDTH: f64 = 7.888_609_052_210_118e-31;
/// Most labels the `labels` preset colours one by one; higher labels take
/// the last one's colour.
pub const MAX_LABELS: u32 = 256;
/// Opacity per voxel length of every label but 0 in the `labels` preset.
pub const LABEL_OPACITY: f32 = 0.2;

/// Tableau's ten categorical colours, for the `labels` preset.
const LABEL_COLORS: [[f32; 3]; 10] = [
    [0.122, 0.467, 0.706],
    [1.000, 0.498, 0.055],
    [0.173, 0.627, 0.173],
    [0.839, 0.153, 0.157],
    [0.580, 0.404, 0.741],
    [0.549, 0.337, 0.294],
    [0.890, 0.467, 0.761],
    [0.498, 0.498, 0.498],
    [0.737, 0.741, 0.133],
    [0.090, 0.745, 0.812],
];

/// The range a scaled preset (`density`, `bone`, `soft`) spreads over: the
/// data's `[min, max]`, widened *downwards* to at least
/// `max(PRESET_MIN_RELATIVE_WIDTH * max(|min|, |max|), PRESET_MIN_WIDTH)`.
/// So a constant volume (or one of a tiny range) shows as the preset's top,
/// whatever its value, instead of collapsing every control point onto one
/// f32 value.
pub fn preset_range(range: ValueRange) -> (f32, f32) {
    let hi = range.max.max(range.min);
    let (lo64, hi64) = (f64::from(range.min), f64::from(hi));
    let min_width = (PRESET_MIN_RELATIVE_WIDTH * lo64.abs().max(hi64.abs())).max(PRESET_MIN_WIDTH);
    if hi64 - lo64 >= min_width {
        (range.min, hi)
    } else {
        ((hi64 - min_width) as f32, hi)
    }
}

/// The `labels` preset for integer labels in `range`: value `v` belongs to
/// label `round(v)` (steps half-way between labels); label 0 is transparent,
/// every other label has opacity [`LABEL_OPACITY`] and colour
/// `LABEL_COLORS[label % 10]` (Tableau 10). Labels from `floor(min)` up to
/// [`MAX_LABELS`] of them are coloured; values beyond hold the last colour.
fn labels(range: ValueRange) -> TransferFunction {
    let first = f64::from(range.min).floor();
    let last = f64::from(range.max.max(range.min))
        .ceil()
        .min(first + f64::from(MAX_LABELS - 1));
    let alpha = |k: f64| if k == 0.0 { 0.0 } else { LABEL_OPACITY };
    let rgb = |k: f64| LABEL_COLORS[(k.abs() as usize) % LABEL_COLORS.len()];
    let colour = |x: f64, k: f64| {
        let c = rgb(k);
        [x as f32, c[0], c[1], c[2]]
    };
    let mut opacity = vec![[first as f32, alpha(first)]];
    let mut color = vec![colour(first, first)];
    // A count, not `k += 1`: at magnitudes beyond 2^53 adding 1 is a no-op.
    let n = (last - first).clamp(0.0, f64::from(MAX_LABELS - 1)) as u32;
    for j in 1..=n {
        let k = first + f64::from(j);
        let edge = k - 0.5;
        opacity.push([edge as f32, alpha(k - 1.0)]);
        opacity.push([edge as f32, alpha(k)]);
        color.push(colour(edge, k - 1.0));
        color.push(colour(edge, k));
    }
    TransferFunction { opacity, color }
}

/// A preset by name. `range` is the data's value range, used by the
/// presets that scale to the data (`density`, `bone`, `soft`, through
/// [`preset_range`]) and by `labels`.
pub fn preset(name: &str, range: ValueRange) -> Result<TransferFunction, TfError> {
    let (lo, hi) = preset_range(range);
    let at = |frac: f32| {
        let width = hi - lo;
        if width.is_finite() {
            lo + width * frac
        } else {
            // A range wider than f32 can span: in f64, then back.
            (f64::from(lo) + (f64::from(hi) - f64::from(lo)) * f64::from(frac)) as f32
        }
    };
    let tf = match name {
        "labels" => labels(range),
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
        // The step sits on a knot: the upper side exactly.
        assert_eq!(lut.alpha(100.0), 0.5);
        assert_eq!(lut.alpha(100.0f32.next_down()), 0.0);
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

    /// The issue's label map: labels 0, 1, 2 with steps at 1 and 2.
    fn label_steps() -> TransferFunction {
        TransferFunction {
            opacity: vec![[0.0, 0.0], [1.0, 0.0], [1.0, 0.3], [2.0, 0.3], [2.0, 0.8]],
            color: vec![
                [0.0, 0.0, 0.0, 0.0],
                [1.0, 0.0, 0.0, 0.0],
                [1.0, 1.0, 0.0, 0.0],
                [2.0, 1.0, 0.0, 0.0],
                [2.0, 0.0, 0.0, 1.0],
            ],
        }
    }

    /// What the table must give at `v`: the exact function, corrected.
    fn exact(tf: &TransferFunction, v: f64, step: f64) -> [f32; 4] {
        let a = tf.opacity_at(v);
        let a = if a == 0.0 {
            0.0
        } else {
            1.0 - (1.0 - a).powf(step)
        };
        let c = tf.color_at(v);
        [c[0] as f32, c[1] as f32, c[2] as f32, a as f32]
    }

    #[test]
    fn i12_lut_is_exact_at_steps() {
        let tf = label_steps();
        for step in [1.0f32, 0.5, 0.125] {
            let lut = Lut::new(&tf, step);
            for v in [0.0f32, 1.0, 2.0, 3.0, 255.0, -1.0] {
                assert_eq!(
                    lut.lookup(v),
                    exact(&tf, f64::from(v), f64::from(step)),
                    "{v}"
                );
            }
            // Just below a step: the lower side only, no part of the upper.
            assert_eq!(lut.lookup(1.0f32.next_down()), [0.0; 4]);
            assert_eq!(lut.lookup(0.999), [0.0; 4]);
            let below_2 = exact(&tf, 1.5, f64::from(step));
            assert_eq!(lut.lookup(2.0f32.next_down()), below_2);
            assert_eq!(lut.lookup(1.9), below_2);
            assert!(lut.is_transparent(ValueRange::new(0.0, 0.9)));
            assert!(!lut.is_transparent(ValueRange::new(1.0, 1.0)));
        }
    }

    #[test]
    fn i12_steps_on_integers_are_exact_for_u8_and_u16_like_domains() {
        // A step at every integer a u8 label can take, and a wide CT-like
        // domain with a step at 1000.
        for (hi, at) in [(255.0f32, 200.0f32), (4000.0, 1000.0), (3.0, 3.0)] {
            let tf = TransferFunction {
                opacity: vec![[0.0, 0.0], [at, 0.0], [at, 0.5], [hi, 0.5]],
                color: vec![[0.0, 1.0, 1.0, 1.0]],
            };
            let lut = Lut::new(&tf, 1.0);
            assert_eq!(lut.alpha(at), 0.5, "step at {at} of [0, {hi}]");
            assert_eq!(lut.alpha(at.next_down()), 0.0, "below {at} of [0, {hi}]");
            assert_eq!(lut.alpha(at - 0.5), 0.0);
        }
    }

    #[test]
    fn i12_a_function_without_steps_keeps_its_table() {
        // Off steps the two ends of neighbouring intervals are one value,
        // so the interpolation is the one of a plain knot table.
        let tf = preset("capsid", ValueRange::new(0.0, 255.0)).unwrap();
        let lut = Lut::new(&tf, 1.0);
        for w in lut.segments.windows(2) {
            assert_eq!(w[0][1], w[1][0]);
        }
        assert_eq!(lut.lo, 0.0);
        assert_eq!(lut.inv_step, (4095.0f64 / 255.0) as f32);
    }

    #[test]
    fn i12_labels_preset_is_categorical() {
        let tf = preset("labels", ValueRange::new(0.0, 5.0)).unwrap();
        let lut = Lut::new(&tf, 1.0);
        assert_eq!(lut.alpha(0.0), 0.0);
        assert_eq!(lut.alpha(0.49), 0.0);
        for k in 1..=5u8 {
            let c = LABEL_COLORS[usize::from(k)];
            let want = [c[0], c[1], c[2], LABEL_OPACITY];
            for v in [f32::from(k) - 0.5, f32::from(k), f32::from(k) + 0.49] {
                assert_eq!(lut.lookup(v), want, "label {k} at {v}");
            }
        }
        // More labels than colours cycle; absurd ranges stay bounded.
        let many = preset("labels", ValueRange::new(0.0, 1e9)).unwrap();
        assert_eq!(many.opacity.len(), 2 * MAX_LABELS as usize - 1);
        preset("labels", ValueRange::new(-3e38, 3e38)).unwrap();
        preset("labels", ValueRange::new(7.0, 7.0)).unwrap();
    }

    #[test]
    fn i12_presets_survive_degenerate_ranges() {
        let ranges = [
            (180.0f32, 180.0f32),
            (77.0, 77.0),
            (0.0, 0.0),
            (-5.0, -5.0),
            (1.0, 1.0 + 1e-6),
            (0.0, 1e-6),
            (1e-30, 1e-30),
            (3e38, 3e38),
            (-3e38, 3e38),
            (f32::MAX, f32::MAX),
        ];
        for name in ["density", "bone", "soft"] {
            let top = preset(name, ValueRange::new(0.0, 1.0))
                .unwrap()
                .opacity_at(1.0);
            for (lo, hi) in ranges {
                let tf = preset(name, ValueRange::new(lo, hi))
                    .unwrap_or_else(|e| panic!("{name} on [{lo}, {hi}]: {e}"));
                // Distinct control points, so the ramp keeps its shape.
                let xs: Vec<f32> = tf.opacity.iter().map(|p| p[0]).collect();
                assert!(
                    xs.windows(2).all(|w| w[0] < w[1]),
                    "{name} on [{lo}, {hi}]: {xs:?}"
                );
                // The top of the data shows as the top of the preset.
                let a = tf.opacity_at(f64::from(hi));
                assert_eq!(a, top, "{name} on [{lo}, {hi}]");
                let lut = Lut::new(&tf, 1.0);
                assert!(lut.alpha(hi) > 0.0, "{name} on [{lo}, {hi}]");
            }
        }
        // A range wide enough keeps its own ends.
        assert_eq!(preset_range(ValueRange::new(0.0, 255.0)), (0.0, 255.0));
        assert_eq!(preset_range(ValueRange::new(180.0, 180.0)).1, 180.0);
    }
}
