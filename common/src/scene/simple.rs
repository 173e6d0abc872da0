//! `simple`: two spheres and a cube (seed Table 3.1, Simple128), u8.
//!
//! Shapes have a linear edge ramp two voxels wide, so the volume is
//! band-limited enough for trilinear sampling to converge.

use glam::{UVec3, Vec3};

use super::Scene;
use super::shapes::{Bounds, Shape, edge};
use crate::tf::{TransferFunction, preset};
use crate::volume::{ValueRange, VoxelType};

/// Two spheres and a cube.
#[derive(Debug, Clone)]
pub struct Simple {
    n: u32,
    shapes: Vec<(Shape, f32)>,
}

impl Simple {
    /// The scene at `n^3` voxels.
    pub fn new(n: u32) -> Simple {
        let s = n as f32;
        let shapes = vec![
            (
                Shape::Sphere {
                    centre: Vec3::new(0.30, 0.36, 0.50) * s,
                    radius: 0.19 * s,
                },
                255.0,
            ),
            (
                Shape::Sphere {
                    centre: Vec3::new(0.70, 0.64, 0.42) * s,
                    radius: 0.14 * s,
                },
                220.0,
            ),
            (
                Shape::Cube {
                    centre: Vec3::new(0.62, 0.28, 0.62) * s,
                    half: 0.12 * s,
                },
                170.0,
            ),
        ];
        Simple { n, shapes }
    }
}

impl Scene for Simple {
    fn name(&self) -> &'static str {
        "simple"
    }

    fn dims(&self) -> UVec3 {
        UVec3::splat(self.n)
    }

    fn voxel_type(&self) -> VoxelType {
        VoxelType::U8
    }

    fn value(&self, x: u32, y: u32, z: u32) -> f32 {
        let p = UVec3::new(x, y, z).as_vec3() + 0.5;
        let v = self
            .shapes
            .iter()
            .map(|(shape, level)| level * edge(shape.signed_distance(p)))
            .fold(0.0f32, f32::max);
        v.round()
    }

    fn range_in_box(&self, lo: UVec3, hi: UVec3) -> ValueRange {
        let b = Bounds::of_voxels(lo, hi);
        let mut out = ValueRange::new(0.0, 0.0);
        for (shape, level) in &self.shapes {
            let (near, far) = shape.distance_bounds(&b);
            // The value falls with distance: near bounds the top.
            out.min = out.min.max((level * edge(far)).round());
            out.max = out.max.max((level * edge(near)).round());
        }
        out
    }

    fn preset(&self) -> TransferFunction {
        preset("simple", ValueRange::new(0.0, 255.0)).expect("invariant: built-in preset")
    }
}
