//! `head`: a 3-D head phantom after Shepp and Logan (modified, as in Toft's
//! 3-D version), u16 in CT-like units 0..3000.
//!
//! Ten ellipsoids add their densities: skull, brain, ventricles and small
//! tumours. Edges are soft over two voxels so trilinear sampling converges.

use glam::{Mat3, UVec3, Vec3};

use super::Scene;
use super::shapes::{Bounds, Shape, edge};
use crate::tf::{TransferFunction, preset};
use crate::volume::{ValueRange, VoxelType};

/// CT-like units per unit of phantom density.
const SCALE: f32 = 3000.0;

/// The head phantom.
#[derive(Debug, Clone)]
pub struct Head {
    n: u32,
    parts: Vec<(Shape, f32)>,
}

impl Head {
    /// The phantom at `n^3` voxels.
    pub fn new(n: u32) -> Head {
        let s = n as f32;
        let half = 0.5 * s;
        // (centre, semi-axes, rotation about z in degrees, density), in the
        // phantom's [-1, 1] frame; z is the head's long axis mapped to y.
        let table: [([f32; 3], [f32; 3], f32, f32); 10] = [
            ([0.0, 0.0, 0.0], [0.69, 0.92, 0.81], 0.0, 1.0),
            ([0.0, -0.0184, 0.0], [0.6624, 0.874, 0.78], 0.0, -0.8),
            ([0.22, 0.0, 0.0], [0.11, 0.31, 0.22], -18.0, -0.2),
            ([-0.22, 0.0, 0.0], [0.16, 0.41, 0.28], 18.0, -0.2),
            ([0.0, 0.35, -0.15], [0.21, 0.25, 0.41], 0.0, 0.1),
            ([0.0, 0.1, 0.25], [0.046, 0.046, 0.05], 0.0, 0.1),
            ([0.0, -0.1, 0.25], [0.046, 0.046, 0.05], 0.0, 0.1),
            ([-0.08, -0.605, 0.0], [0.046, 0.023, 0.05], 0.0, 0.1),
            ([0.0, -0.606, 0.0], [0.023, 0.023, 0.02], 0.0, 0.1),
            ([0.06, -0.605, 0.0], [0.023, 0.046, 0.02], 0.0, 0.1),
        ];
        let parts = table
            .iter()
            .map(|(c, a, rot, rho)| {
                // Phantom (x, y, z) -> volume (x, z, y): the head stands along y.
                let centre = Vec3::new(c[0], c[2], c[1]) * 0.95 * half + Vec3::splat(half);
                let axes = (Vec3::new(a[0], a[2], a[1]) * 0.95 * half).max(Vec3::splat(0.5));
                let rotation = Mat3::from_rotation_y(rot.to_radians());
                (
                    Shape::Ellipsoid {
                        centre,
                        axes,
                        rotation,
                    },
                    *rho,
                )
            })
            .collect();
        Head { n, parts }
    }
}

impl Scene for Head {
    fn name(&self) -> &'static str {
        "head"
    }

    fn dims(&self) -> UVec3 {
        UVec3::splat(self.n)
    }

    fn voxel_type(&self) -> VoxelType {
        VoxelType::U16
    }

    fn value(&self, x: u32, y: u32, z: u32) -> f32 {
        let p = UVec3::new(x, y, z).as_vec3() + 0.5;
        let mut v = 0.0f32;
        for (shape, rho) in &self.parts {
            v += rho * edge(shape.signed_distance(p));
        }
        (v.max(0.0) * SCALE).round()
    }

    fn range_in_box(&self, lo: UVec3, hi: UVec3) -> ValueRange {
        let b = Bounds::of_voxels(lo, hi);
        let (mut low, mut high) = (0.0f32, 0.0f32);
        for (shape, rho) in &self.parts {
            let (near, far) = shape.distance_bounds(&b);
            let (a, c) = (rho * edge(far), rho * edge(near));
            low += a.min(c);
            high += a.max(c);
        }
        // A small margin covers rounding in the f32 sums.
        let lo_v = ((low - 1e-4).max(0.0) * SCALE).floor().max(0.0);
        let hi_v = ((high + 1e-4).max(0.0) * SCALE).ceil();
        ValueRange::new(lo_v, hi_v)
    }

    fn preset(&self) -> TransferFunction {
        preset("head", ValueRange::new(0.0, SCALE)).expect("invariant: built-in preset")
    }
}
