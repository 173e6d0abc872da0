//! Phong shading: the job's [`Shading`] (coefficients and camera-space
//! lights) and [`FrameShading`], the same resolved for one frame, which
//! both the kernel's per-sample shading and the quantised normals' table
//! (`render::normals`) evaluate.
//!
//! Invariants:
//! - a leaf of `render`: it imports only `camera` and glam, so the kernel
//!   and the normals' table can both use it without importing each other;
//! - [`powi`] and the lights' sums use the same operations on every
//!   machine (no library `powf`, no fused multiply-add).

use glam::{Vec3, Vec4};
use serde::{Deserialize, Serialize};

use crate::camera::FrameGeometry;

/// Phong shading with up to three directional lights.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Shading {
    /// Ambient coefficient.
    pub ambient: f32,
    /// Diffuse coefficient.
    pub diffuse: f32,
    /// Specular coefficient.
    pub specular: f32,
    /// Specular exponent.
    pub shininess: i32,
    /// Light directions in camera space (x right, y up, z towards the
    /// viewer), pointing towards the lights; at most three.
    pub lights: Vec<[f32; 3]>,
}

impl Default for Shading {
    fn default() -> Shading {
        Shading {
            ambient: 0.25,
            diffuse: 0.6,
            specular: 0.3,
            shininess: 16,
            lights: vec![[0.0, 0.0, 1.0], [-0.6, 0.6, 0.5], [0.7, 0.2, 0.4]],
        }
    }
}

impl Shading {
    /// Checks the coefficients and lights.
    pub fn validate(&self) -> Result<(), String> {
        if self.lights.is_empty() || self.lights.len() > 3 {
            return Err(format!(
                "shading needs 1 to 3 lights, got {}",
                self.lights.len()
            ));
        }
        let coeffs = [self.ambient, self.diffuse, self.specular];
        if !coeffs
            .iter()
            .all(|c| c.is_finite() && (0.0..=4.0).contains(c))
        {
            return Err("shading coefficients must lie in [0, 4]".into());
        }
        if !(1..=256).contains(&self.shininess) {
            return Err("shininess must be between 1 and 256".into());
        }
        for (i, l) in self.lights.iter().enumerate() {
            let v = Vec3::from(*l);
            if !v.is_finite() || v.length() < 1e-6 {
                return Err(format!("light {i} must be a non-zero finite direction"));
            }
        }
        Ok(())
    }
}

/// Shading resolved for one frame: world light and halfway vectors, stored
/// by component (lane `i` is light `i`; unused lanes hold zero vectors,
/// which add exactly zero to both sums).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FrameShading {
    ambient: f32,
    diffuse: f32,
    specular: f32,
    shininess: i32,
    /// x, y and z components of the lights.
    lights: [Vec4; 3],
    /// x, y and z components of the halfway vectors.
    halfway: [Vec4; 3],
    inv_spacing: Vec3,
}

impl FrameShading {
    /// Resolves camera-space lights for a frame.
    pub fn new(shading: &Shading, geometry: &FrameGeometry, spacing: Vec3) -> FrameShading {
        let mut lights = [[0.0f32; 4]; 3];
        let mut halfway = [[0.0f32; 4]; 3];
        let to_viewer = -geometry.view_dir;
        for (i, l) in shading.lights.iter().take(3).enumerate() {
            let w =
                (geometry.right * l[0] + geometry.up * l[1] + to_viewer * l[2]).normalize_or_zero();
            let h = (w + to_viewer).normalize_or_zero();
            for a in 0..3 {
                lights[a][i] = w[a];
                halfway[a][i] = h[a];
            }
        }
        FrameShading {
            ambient: shading.ambient,
            diffuse: shading.diffuse,
            specular: shading.specular,
            shininess: shading.shininess,
            lights: lights.map(Vec4::from_array),
            halfway: halfway.map(Vec4::from_array),
            inv_spacing: spacing.recip(),
        }
    }

    /// Shaded colour of a sample with base colour `rgb` and voxel-space
    /// gradient `g` (two-sided lighting).
    ///
    /// The lights are evaluated side by side with the operations of a
    /// light-by-light loop: `n.dot(l) = (nx lx + ny ly) + nz lz`, `|.|`,
    /// [`powi`], and sums `((0 + d0) + d1) + d2` (adding 0 to a non-negative
    /// value is exact, so the leading zero and the unused lanes drop out).
    #[inline(always)]
    pub fn shade(&self, rgb: Vec3, g: Vec3) -> Vec3 {
        let g = g * self.inv_spacing;
        let len2 = g.length_squared();
        if len2 < 1e-12 {
            return rgb * self.ambient;
        }
        let (diff, spec) = self.light_sums(g * len2.sqrt().recip());
        rgb * (self.ambient + self.diffuse * diff) + Vec3::splat(self.specular * spec)
    }

    /// The diffuse and specular sums `Σ|n·l|` and `Σ|n·h|^shininess` over
    /// the lights for unit world normal `n` (see [`FrameShading::shade`]).
    #[inline(always)]
    pub fn light_sums(&self, n: Vec3) -> (f32, f32) {
        let (nx, ny, nz) = (Vec4::splat(n.x), Vec4::splat(n.y), Vec4::splat(n.z));
        let [lx, ly, lz] = self.lights;
        let [hx, hy, hz] = self.halfway;
        let diff = (nx * lx + ny * ly + nz * lz).abs();
        let spec = powi(
            (nx * hx + ny * hy + nz * hz).abs(),
            Vec4::ONE,
            self.shininess,
        );
        (diff.x + diff.y + diff.z, spec.x + spec.y + spec.z)
    }

    /// The ambient, diffuse and specular coefficients.
    pub fn coefficients(&self) -> (f32, f32, f32) {
        (self.ambient, self.diffuse, self.specular)
    }

    /// The reciprocal voxel spacing that turns voxel-space gradients into
    /// world-space ones.
    pub fn inv_spacing(&self) -> Vec3 {
        self.inv_spacing
    }
}

/// `x^n` by repeated squaring, for a scalar or on each lane of a vector
/// (`one` is its 1): no library call, the same operations on every
/// machine.
#[inline(always)]
pub fn powi<T: Copy + std::ops::MulAssign>(mut x: T, one: T, mut n: i32) -> T {
    let mut acc = one;
    while n > 0 {
        if n & 1 == 1 {
            acc *= x;
        }
        x *= x;
        n >>= 1;
    }
    acc
}
