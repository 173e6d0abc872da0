//! Geometry shared by the procedural scenes: signed distances, the soft
//! edge, and conservative distance bounds over a box of voxels.
//!
//! Invariant: `distance_bounds` brackets the signed distance at every voxel
//! centre in the box, with a margin for rounding, so value ranges derived
//! from it are conservative.

use glam::{Mat3, UVec3, Vec3};

/// Width of the soft edge, in voxels.
pub const EDGE_WIDTH: f32 = 2.0;

/// Safety margin on distance bounds, in voxels.
const MARGIN: f32 = 0.05;

/// Coverage of a voxel at signed distance `d` (negative inside): 1 well
/// inside, 0 well outside, linear across [`EDGE_WIDTH`].
#[inline]
pub fn edge(d: f32) -> f32 {
    (0.5 - d / EDGE_WIDTH).clamp(0.0, 1.0)
}

/// A box of voxel centres.
#[derive(Debug, Clone, Copy)]
pub struct Bounds {
    /// Lowest centre.
    pub lo: Vec3,
    /// Highest centre.
    pub hi: Vec3,
}

impl Bounds {
    /// The centres of voxels `lo..=hi`.
    pub fn of_voxels(lo: UVec3, hi: UVec3) -> Bounds {
        Bounds {
            lo: lo.as_vec3() + 0.5,
            hi: hi.as_vec3() + 0.5,
        }
    }

    /// Centre of the box.
    pub fn centre(&self) -> Vec3 {
        (self.lo + self.hi) * 0.5
    }

    /// Half-diagonal of the box.
    pub fn radius(&self) -> f32 {
        (self.hi - self.lo).length() * 0.5
    }

    /// Distance from `p` to the nearest and farthest point of the box.
    pub fn point_distances(&self, p: Vec3) -> (f32, f32) {
        let nearest = p.clamp(self.lo, self.hi);
        let far = Vec3::select(
            (p - self.lo).abs().cmpgt((p - self.hi).abs()),
            self.lo,
            self.hi,
        );
        ((p - nearest).length(), (p - far).length())
    }
}

/// A solid with a signed distance (negative inside).
#[derive(Debug, Clone, Copy)]
pub enum Shape {
    /// A ball.
    Sphere {
        /// Centre, voxel space.
        centre: Vec3,
        /// Radius, voxels.
        radius: f32,
    },
    /// An axis-aligned cube.
    Cube {
        /// Centre, voxel space.
        centre: Vec3,
        /// Half the edge, voxels.
        half: f32,
    },
    /// A rotated ellipsoid (approximate distance, 1-Lipschitz).
    Ellipsoid {
        /// Centre, voxel space.
        centre: Vec3,
        /// Semi-axes, voxels.
        axes: Vec3,
        /// World-to-local rotation.
        rotation: Mat3,
    },
}

impl Shape {
    /// Signed distance from `p` (exact for spheres and cubes; a 1-Lipschitz
    /// under-estimate scaled by the smallest semi-axis for ellipsoids).
    #[inline]
    pub fn signed_distance(&self, p: Vec3) -> f32 {
        match *self {
            Shape::Sphere { centre, radius } => (p - centre).length() - radius,
            Shape::Cube { centre, half } => {
                let q = (p - centre).abs() - Vec3::splat(half);
                q.max(Vec3::ZERO).length() + q.max_element().min(0.0)
            }
            Shape::Ellipsoid {
                centre,
                axes,
                rotation,
            } => {
                let local = rotation * (p - centre);
                ((local / axes).length() - 1.0) * axes.min_element()
            }
        }
    }

    /// Bounds on the signed distance over every voxel centre of a box.
    pub fn distance_bounds(&self, b: &Bounds) -> (f32, f32) {
        let (near, far) = match *self {
            Shape::Sphere { centre, radius } => {
                let (n, f) = b.point_distances(centre);
                (n - radius, f - radius)
            }
            // Both distances are 1-Lipschitz, so they vary by at most the
            // box's half-diagonal around its centre.
            Shape::Cube { .. } | Shape::Ellipsoid { .. } => {
                let d = self.signed_distance(b.centre());
                let r = b.radius();
                (d - r, d + r)
            }
        };
        (near - MARGIN, far + MARGIN)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bounds_bracket_every_voxel() {
        let shapes = [
            Shape::Sphere {
                centre: Vec3::new(5.0, 6.0, 7.0),
                radius: 3.0,
            },
            Shape::Cube {
                centre: Vec3::new(8.0, 4.0, 6.0),
                half: 2.5,
            },
            Shape::Ellipsoid {
                centre: Vec3::new(6.0, 6.0, 6.0),
                axes: Vec3::new(5.0, 2.0, 3.0),
                rotation: Mat3::from_rotation_z(0.7),
            },
        ];
        for shape in shapes {
            for (lo, hi) in [
                (UVec3::ZERO, UVec3::splat(3)),
                (UVec3::new(4, 5, 6), UVec3::new(9, 7, 8)),
            ] {
                let (near, far) = shape.distance_bounds(&Bounds::of_voxels(lo, hi));
                for z in lo.z..=hi.z {
                    for y in lo.y..=hi.y {
                        for x in lo.x..=hi.x {
                            let d = shape.signed_distance(UVec3::new(x, y, z).as_vec3() + 0.5);
                            assert!(
                                near <= d && d <= far,
                                "{shape:?} {d} not in [{near}, {far}]"
                            );
                        }
                    }
                }
            }
        }
    }
}
