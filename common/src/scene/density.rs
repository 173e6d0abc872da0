//! `density`: a smooth electron-density-like field, f32.
//!
//! A chain of "atoms" from a seeded random walk (like a protein backbone with
//! side chains), each a smooth compactly supported bump `w (1 - (d/R)^2)^3`,
//! so the field is exactly zero away from the molecule and cells there are
//! empty. Summation runs in atom-index order over the atoms binned near a
//! voxel; atoms out of reach add exactly zero, so every cell agrees.

use glam::{IVec3, UVec3, Vec3};

use super::Scene;
use super::shapes::Bounds;
use crate::tf::{TransferFunction, preset};
use crate::volume::{ValueRange, VoxelType};

/// Number of atoms.
pub const N_ATOMS: usize = 900;

/// The density scene.
#[derive(Debug, Clone)]
pub struct Density {
    n: u32,
    atoms: Vec<(Vec3, f32)>,
    reach: f32,
    bin_size: f32,
    bins_per_axis: i32,
    bins: Vec<Vec<u16>>,
}

/// A small deterministic generator (xorshift64*).
struct Rng(u64);

impl Rng {
    fn next_f32(&mut self) -> f32 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        let x = self.0.wrapping_mul(0x2545_F491_4F6C_DD1D);
        (x >> 40) as f32 / (1u64 << 24) as f32
    }

    fn unit(&mut self) -> Vec3 {
        loop {
            let v = Vec3::new(self.next_f32(), self.next_f32(), self.next_f32()) * 2.0 - 1.0;
            let l = v.length();
            if l > 0.1 && l <= 1.0 {
                return v / l;
            }
        }
    }
}

impl Density {
    /// The scene at `n^3` voxels.
    pub fn new(n: u32) -> Density {
        let s = n as f32;
        let mut rng = Rng(0x9E37_79B9_7F4A_7C15);
        let step = 0.022;
        let limit = 0.36;
        let mut pos = Vec3::ZERO;
        let mut dir = Vec3::X;
        let mut atoms = Vec::with_capacity(N_ATOMS);
        while atoms.len() < N_ATOMS {
            // A persistent walk that turns back when it nears the boundary.
            dir = (dir * 0.8 + rng.unit() * 0.6).normalize();
            if (pos + dir * step).length() > limit {
                dir = (-pos.normalize() + rng.unit() * 0.3).normalize();
            }
            pos += dir * step;
            let heavy = atoms.len() % 7 == 0;
            atoms.push((pos, if heavy { 1.6 } else { 1.0 }));
            if atoms.len() % 3 == 0 && atoms.len() < N_ATOMS {
                // A side chain atom off the backbone.
                let side = pos + rng.unit() * step * 0.9;
                atoms.push((side, 0.7));
            }
        }
        let centre = Vec3::splat(0.5 * s);
        let atoms: Vec<(Vec3, f32)> = atoms
            .into_iter()
            .map(|(p, w)| (centre + p * s, w))
            .collect();
        let reach = (0.03 * s).max(1.5);
        let bin_size = (2.0 * reach).max(4.0);
        let bins_per_axis = (s / bin_size).ceil().max(1.0) as i32;
        let mut bins = vec![Vec::new(); (bins_per_axis as usize).pow(3)];
        for (i, (c, _)) in atoms.iter().enumerate() {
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
                        bins[((z * bins_per_axis + y) * bins_per_axis + x) as usize].push(i as u16);
                    }
                }
            }
        }
        Density {
            n,
            atoms,
            reach,
            bin_size,
            bins_per_axis,
            bins,
        }
    }

    #[inline]
    fn bump(&self, d2: f32) -> f32 {
        let r2 = self.reach * self.reach;
        if d2 >= r2 {
            0.0
        } else {
            let u = 1.0 - d2 / r2;
            u * u * u
        }
    }
}

impl Scene for Density {
    fn name(&self) -> &'static str {
        "density"
    }

    fn dims(&self) -> UVec3 {
        UVec3::splat(self.n)
    }

    fn voxel_type(&self) -> VoxelType {
        VoxelType::F32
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
            let (c, w) = self.atoms[usize::from(i)];
            let b = self.bump(p.distance_squared(c));
            if b > 0.0 {
                v += w * b;
            }
        }
        v
    }

    fn range_in_box(&self, lo: UVec3, hi: UVec3) -> ValueRange {
        let b = Bounds::of_voxels(lo, hi);
        let mut top = 0.0f32;
        for (c, w) in &self.atoms {
            let (near, _) = b.point_distances(*c);
            if near < self.reach + 0.05 {
                top += w;
            }
        }
        // Rounding in the sum is far below this margin.
        ValueRange::new(0.0, if top > 0.0 { top * 1.0001 + 1e-6 } else { 0.0 })
    }

    fn preset(&self) -> TransferFunction {
        preset("density", ValueRange::new(0.0, 2.0)).expect("invariant: built-in preset")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn field_is_zero_far_away_and_positive_on_atoms() {
        let d = Density::new(64);
        assert_eq!(d.value(0, 0, 0), 0.0);
        let (c, _) = d.atoms[10];
        let v = c.floor().as_uvec3();
        assert!(d.value(v.x, v.y, v.z) > 0.3);
        let r = d.range_in_box(UVec3::ZERO, UVec3::splat(3));
        assert_eq!(r.max, 0.0);
    }
}
