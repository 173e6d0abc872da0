//! `capsid`: 252 spheres on an icosahedral (dodecahedral-looking) shell,
//! nearly touching (seed Table 3.1, Capsid256), u8.
//!
//! The centres are the 252 vertices of a frequency-5 geodesic icosahedron
//! (10·5² + 2 = 252: 12 five-fold pentamers and 240 hexamers, like an
//! adenovirus capsid), pushed onto a sphere. Each voxel looks only at the
//! spheres binned near it, so a cell costs its own voxels, not 252 per voxel.

use std::collections::BTreeSet;

use glam::{IVec3, UVec3, Vec3};

use super::Scene;
use super::shapes::{Bounds, EDGE_WIDTH, edge};
use crate::tf::{TransferFunction, preset};
use crate::volume::{ValueRange, VoxelType};

/// Number of spheres.
pub const N_SPHERES: usize = 252;

/// The capsid scene.
#[derive(Debug, Clone)]
pub struct Capsid {
    n: u32,
    centres: Vec<Vec3>,
    levels: Vec<f32>,
    radius: f32,
    bin_size: f32,
    bins_per_axis: i32,
    bins: Vec<Vec<u16>>,
}

/// Unit-sphere centres of the geodesic icosahedron, pentamers first.
fn geodesic_points(freq: u32) -> Vec<Vec3> {
    let phi = (1.0 + 5.0f64.sqrt()) / 2.0;
    let v: Vec<[f64; 3]> = vec![
        [-1.0, phi, 0.0],
        [1.0, phi, 0.0],
        [-1.0, -phi, 0.0],
        [1.0, -phi, 0.0],
        [0.0, -1.0, phi],
        [0.0, 1.0, phi],
        [0.0, -1.0, -phi],
        [0.0, 1.0, -phi],
        [phi, 0.0, -1.0],
        [phi, 0.0, 1.0],
        [-phi, 0.0, -1.0],
        [-phi, 0.0, 1.0],
    ];
    let faces: [[usize; 3]; 20] = [
        [0, 11, 5],
        [0, 5, 1],
        [0, 1, 7],
        [0, 7, 10],
        [0, 10, 11],
        [1, 5, 9],
        [5, 11, 4],
        [11, 10, 2],
        [10, 7, 6],
        [7, 1, 8],
        [3, 9, 4],
        [3, 4, 2],
        [3, 2, 6],
        [3, 6, 8],
        [3, 8, 9],
        [4, 9, 5],
        [2, 4, 11],
        [6, 2, 10],
        [8, 6, 7],
        [9, 8, 1],
    ];
    let norm = |p: [f64; 3]| {
        let l = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
        [p[0] / l, p[1] / l, p[2] / l]
    };
    let mut out: Vec<[f64; 3]> = v.iter().map(|p| norm(*p)).collect();
    // Quantised keys deduplicate points shared by neighbouring faces.
    let key = |p: [f64; 3]| -> [i64; 3] { p.map(|c| (c * 1e6).round() as i64) };
    let mut seen: BTreeSet<[i64; 3]> = out.iter().map(|p| key(*p)).collect();
    let f = f64::from(freq);
    for face in faces {
        let (a, b, c) = (v[face[0]], v[face[1]], v[face[2]]);
        for i in 0..=freq {
            for j in 0..=(freq - i) {
                let k = freq - i - j;
                let (wi, wj, wk) = (f64::from(i) / f, f64::from(j) / f, f64::from(k) / f);
                let p = norm(std::array::from_fn(|d| a[d] * wi + b[d] * wj + c[d] * wk));
                if seen.insert(key(p)) {
                    out.push(p);
                }
            }
        }
    }
    out.into_iter()
        .map(|p| Vec3::new(p[0] as f32, p[1] as f32, p[2] as f32))
        .collect()
}

impl Capsid {
    /// The scene at `n^3` voxels.
    pub fn new(n: u32) -> Capsid {
        let unit = geodesic_points(5);
        debug_assert_eq!(unit.len(), N_SPHERES);
        let s = n as f32;
        let shell = 0.39 * s;
        let centre = Vec3::splat(0.5 * s);
        let centres: Vec<Vec3> = unit.iter().map(|u| centre + *u * shell).collect();
        let mut min_gap = f32::INFINITY;
        for (i, a) in centres.iter().enumerate() {
            for b in &centres[i + 1..] {
                min_gap = min_gap.min(a.distance(*b));
            }
        }
        // Nearly touching: a little under half the closest spacing.
        let radius = 0.47 * min_gap;
        let levels = (0..centres.len())
            .map(|i| if i < 12 { 255.0 } else { 200.0 })
            .collect();
        // Bins at least one influence diameter wide: a voxel's spheres are in
        // its own bin's list.
        let reach = radius + EDGE_WIDTH;
        let bin_size = (2.0 * reach).max(4.0);
        let bins_per_axis = (s / bin_size).ceil().max(1.0) as i32;
        let mut bins = vec![Vec::new(); (bins_per_axis as usize).pow(3)];
        for (i, c) in centres.iter().enumerate() {
            let lo = ((*c - reach) / bin_size)
                .floor()
                .as_ivec3()
                .max(IVec3::ZERO);
            let hi = ((*c + reach) / bin_size)
                .floor()
                .as_ivec3()
                .min(IVec3::splat(bins_per_axis - 1));
            for z in lo.z..=hi.z {
                for y in lo.y..=hi.y {
                    for x in lo.x..=hi.x {
                        let b = ((z * bins_per_axis + y) * bins_per_axis + x) as usize;
                        bins[b].push(i as u16);
                    }
                }
            }
        }
        Capsid {
            n,
            centres,
            levels,
            radius,
            bin_size,
            bins_per_axis,
            bins,
        }
    }

    /// Sphere radius in voxels.
    pub fn sphere_radius(&self) -> f32 {
        self.radius
    }

    /// Sphere centres in voxel space.
    pub fn centres(&self) -> &[Vec3] {
        &self.centres
    }
}

impl Scene for Capsid {
    fn name(&self) -> &'static str {
        "capsid"
    }

    fn dims(&self) -> UVec3 {
        UVec3::splat(self.n)
    }

    fn voxel_type(&self) -> VoxelType {
        VoxelType::U8
    }

    fn value(&self, x: u32, y: u32, z: u32) -> f32 {
        let p = UVec3::new(x, y, z).as_vec3() + 0.5;
        let b = (p / self.bin_size)
            .floor()
            .as_ivec3()
            .clamp(IVec3::ZERO, IVec3::splat(self.bins_per_axis - 1));
        let bin =
            &self.bins[((b.z * self.bins_per_axis + b.y) * self.bins_per_axis + b.x) as usize];
        let mut v = 0.0f32;
        for &i in bin {
            let i = usize::from(i);
            let d = p.distance(self.centres[i]) - self.radius;
            v = v.max(self.levels[i] * edge(d));
        }
        v.round()
    }

    fn range_in_box(&self, lo: UVec3, hi: UVec3) -> ValueRange {
        let b = Bounds::of_voxels(lo, hi);
        let mut out = ValueRange::new(0.0, 0.0);
        let reach = self.radius + EDGE_WIDTH;
        for (c, level) in self.centres.iter().zip(&self.levels) {
            let (near, far) = b.point_distances(*c);
            if near > reach + 0.1 {
                continue;
            }
            out.min = out
                .min
                .max((level * edge(far - self.radius + 0.05)).round());
            out.max = out
                .max
                .max((level * edge(near - self.radius - 0.05)).round());
        }
        out
    }

    fn preset(&self) -> TransferFunction {
        preset("capsid", ValueRange::new(0.0, 255.0)).expect("invariant: built-in preset")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn has_252_nearly_touching_spheres_inside_the_volume() {
        let c = Capsid::new(256);
        assert_eq!(c.centres().len(), N_SPHERES);
        let r = c.sphere_radius();
        assert!(r > 6.0, "{r}");
        for a in c.centres() {
            assert!(a.min_element() - r > 2.0 && a.max_element() + r < 254.0);
        }
    }

    #[test]
    fn binned_value_equals_brute_force() {
        let c = Capsid::new(64);
        for (x, y, z) in [
            (32, 32, 7),
            (10, 20, 30),
            (32, 57, 32),
            (0, 0, 0),
            (40, 9, 33),
        ] {
            let p = UVec3::new(x, y, z).as_vec3() + 0.5;
            let brute = c
                .centres()
                .iter()
                .zip(&c.levels)
                .map(|(q, l)| l * edge(p.distance(*q) - c.radius))
                .fold(0.0f32, f32::max)
                .round();
            assert_eq!(c.value(x, y, z), brute);
        }
    }
}
