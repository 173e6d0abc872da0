//! MRC-2014 and CCP4 maps (`.mrc`, `.map`, `.ccp4`), read by hand: the
//! header is 256 fixed 4-byte words, simpler to decode than to adapt a
//! crate to, and none handles the bounded-read rules here.
//!
//! Invariants:
//! - the byte order comes from the machine stamp (`0x44` little, `0x11`
//!   big) when the header makes sense in it; a missing or wrong stamp falls
//!   back to whichever order gives a sane mode and axis map;
//! - the file stores columns (fastest), rows and sections along the axes
//!   MAPC, MAPR and MAPS; the voxels are reordered so x runs fastest, then
//!   y, then z, and dims are reported in x, y, z order;
//! - modes 0 (int8) and 1 (int16) become f32, 2 (float32) stays f32, 6
//!   (uint16) stays u16; complex, float16 and packed modes are refused;
//! - the NSYMBT-byte extended header is skipped without being buffered;
//! - spacing is cell length / MX, MY, MZ on each axis; an unset cell (zero)
//!   gives spacing 1, with a warning.

use std::io::Read;

use glam::{UVec3, Vec3};

use super::FormatError;
use super::decode::{ByteOrder, Ctx, DiskType, checked_dims, data_bytes, fill, read_voxels, skip};
use crate::volume::{Volume, VoxelData, voxel_count};

/// Size of the main header.
const HEADER_BYTES: usize = 1024;

/// The format's name in errors.
const FORMAT: &str = "an MRC/CCP4 file";

/// Decodes an MRC or CCP4 map. `len` is the input's length when known.
pub fn decode_mrc(
    mut reader: impl Read,
    name: &str,
    len: Option<u64>,
) -> Result<Volume, FormatError> {
    let ctx = Ctx::plain(name);
    let mut buf = [0u8; HEADER_BYTES];
    let got = fill(&mut reader, &mut buf).map_err(|e| ctx.read_error(e))?;
    if got == 0 {
        return Err(FormatError::Empty { path: ctx.path() });
    }
    if got < HEADER_BYTES {
        return Err(ctx.not_format(
            FORMAT,
            format!("{got} bytes is shorter than the {HEADER_BYTES}-byte header"),
        ));
    }
    let header = Header::parse(&buf, &ctx)?;
    let disk = header.disk_type(&ctx)?;
    let file_dims = checked_dims(&ctx, header.file_dims())?;
    let axes = header.axes(&ctx)?;
    let nsymbt = u64::try_from(header.word(23)).map_err(|_| {
        ctx.header(format!(
            "NSYMBT is {}; it must not be negative",
            header.word(23)
        ))
    })?;

    let n = voxel_count(file_dims);
    let want_bytes = data_bytes(n, disk);
    let offset = HEADER_BYTES as u64 + nsymbt;
    if let Some(len) = len
        && len < offset + want_bytes
    {
        return Err(ctx.truncated(want_bytes, len.saturating_sub(offset)));
    }
    if skip(&mut reader, nsymbt, &ctx)? < nsymbt {
        return Err(ctx.truncated(want_bytes, 0));
    }
    let file_voxels = read_voxels(&mut reader, n, disk, header.order, len.is_some(), &ctx)?;
    let (dims, voxels) = to_xyz(file_voxels, file_dims, axes);
    let spacing = header.spacing(&ctx);
    Volume::new(dims, spacing, voxels).map_err(|e| ctx.voxels(e))
}

/// The 1024-byte header in a known byte order.
struct Header<'a> {
    buf: &'a [u8; HEADER_BYTES],
    order: ByteOrder,
}

impl<'a> Header<'a> {
    /// Picks the byte order, or decides this is no MRC file at all.
    fn parse(buf: &'a [u8; HEADER_BYTES], ctx: &Ctx<'_>) -> Result<Header<'a>, FormatError> {
        let stamp = match buf[212] {
            0x44 => Some(ByteOrder::Little),
            0x11 => Some(ByteOrder::Big),
            _ => None,
        };
        let little = Header {
            buf,
            order: ByteOrder::Little,
        };
        let big = Header {
            buf,
            order: ByteOrder::Big,
        };
        let stamped = stamp.map(|order| Header { buf, order });
        if let Some(h) = stamped.as_ref().filter(|h| h.plausible()) {
            return Ok(Header {
                buf,
                order: h.order,
            });
        }
        for h in [little, big] {
            if h.plausible() {
                tracing::warn!(file = ctx.name, order = ?h.order, "MRC machine stamp missing or wrong: using the order the header makes sense in");
                return Ok(h);
            }
        }
        // No order gives a sane header: still an MRC file if it says so, and
        // the field checks then say what is wrong.
        match stamped {
            Some(h) if &buf[208..212] == b"MAP " => Ok(h),
            _ if &buf[208..212] == b"MAP " => Ok(Header {
                buf,
                order: ByteOrder::Little,
            }),
            _ => Err(ctx.not_format(
                FORMAT,
                "no \"MAP \" tag and no byte order gives a valid mode and axis order",
            )),
        }
    }

    /// Word `i` (0-based) as a signed integer.
    fn word(&self, i: usize) -> i32 {
        let b = [
            self.buf[4 * i],
            self.buf[4 * i + 1],
            self.buf[4 * i + 2],
            self.buf[4 * i + 3],
        ];
        match self.order {
            ByteOrder::Little => i32::from_le_bytes(b),
            ByteOrder::Big => i32::from_be_bytes(b),
        }
    }

    /// Word `i` (0-based) as a float.
    fn float(&self, i: usize) -> f32 {
        f32::from_bits(self.word(i) as u32)
    }

    /// True when the mode is known and MAPC/MAPR/MAPS is a permutation: the
    /// sanity check that settles the byte order.
    fn plausible(&self) -> bool {
        matches!(self.word(3), 0..=4 | 6 | 12 | 101) && self.map().is_some()
    }

    /// MAPC, MAPR, MAPS as 0-based axes, when they are a permutation.
    fn map(&self) -> Option<[usize; 3]> {
        let m = [self.word(16), self.word(17), self.word(18)];
        let mut seen = [false; 3];
        let mut axes = [0usize; 3];
        for (axis, &v) in axes.iter_mut().zip(&m) {
            let a = usize::try_from(v).ok()?.checked_sub(1)?;
            if a > 2 || seen[a] {
                return None;
            }
            seen[a] = true;
            *axis = a;
        }
        Some(axes)
    }

    /// MAPC/MAPR/MAPS, or a header error naming them.
    fn axes(&self, ctx: &Ctx<'_>) -> Result<[usize; 3], FormatError> {
        self.map().ok_or_else(|| {
            ctx.header(format!(
                "MAPC, MAPR, MAPS are {}, {}, {}; they must be a permutation of 1, 2, 3",
                self.word(16),
                self.word(17),
                self.word(18)
            ))
        })
    }

    /// Columns, rows and sections, as the file stores them.
    fn file_dims(&self) -> [i64; 3] {
        [0, 1, 2].map(|i| i64::from(self.word(i)))
    }

    /// The element type for MODE.
    fn disk_type(&self, ctx: &Ctx<'_>) -> Result<DiskType, FormatError> {
        let mode = self.word(3);
        let unsupported = |what: &str| {
            Err(ctx.unsupported(format!(
                "MRC mode {mode} ({what}); modes 0 (int8), 1 (int16), 2 (float32) and 6 (uint16) are read"
            )))
        };
        match mode {
            0 => Ok(DiskType::I8),
            1 => Ok(DiskType::I16),
            2 => Ok(DiskType::F32),
            6 => Ok(DiskType::U16),
            3 => unsupported("complex int16"),
            4 => unsupported("complex float32"),
            12 => unsupported("float16"),
            101 => unsupported("packed 4-bit"),
            _ => unsupported("unknown"),
        }
    }

    /// Cell length / samples along X, Y and Z.
    fn spacing(&self, ctx: &Ctx<'_>) -> Vec3 {
        let mut spacing = [1.0f32; 3];
        for (axis, s) in spacing.iter_mut().enumerate() {
            let (cell, samples) = (self.float(10 + axis), self.word(7 + axis));
            let value = cell / samples as f32;
            if samples > 0 && value.is_finite() && value > 0.0 {
                *s = value;
            } else {
                tracing::warn!(
                    file = ctx.name,
                    axis,
                    cell,
                    samples,
                    "unset MRC cell: using spacing 1"
                );
            }
        }
        Vec3::from_array(spacing)
    }
}

/// Reorders voxels stored (column, row, section) along `axes` into x, y, z
/// order; returns the x, y, z dims and the voxels.
fn to_xyz(data: VoxelData, file_dims: UVec3, axes: [usize; 3]) -> (UVec3, VoxelData) {
    if axes == [0, 1, 2] {
        return (file_dims, data);
    }
    let file = file_dims.to_array();
    let mut dims = [0u32; 3];
    for (k, &axis) in axes.iter().enumerate() {
        dims[axis] = file[k];
    }
    let stride = [1, dims[0] as usize, dims[0] as usize * dims[1] as usize];
    let steps = axes.map(|axis| stride[axis]);
    let [nc, nr, ns] = file.map(|d| d as usize);
    fn permute<T: Copy + Default>(
        src: &[T],
        [nc, nr, ns]: [usize; 3],
        [sc, sr, ss]: [usize; 3],
    ) -> Vec<T> {
        let mut dst = vec![T::default(); src.len()];
        let mut i = 0;
        for s in 0..ns {
            for r in 0..nr {
                let base = s * ss + r * sr;
                for c in 0..nc {
                    dst[base + c * sc] = src[i];
                    i += 1;
                }
            }
        }
        dst
    }
    let sizes = [nc, nr, ns];
    let out = match &data {
        VoxelData::U8(v) => VoxelData::U8(permute(v, sizes, steps)),
        VoxelData::U16(v) => VoxelData::U16(permute(v, sizes, steps)),
        VoxelData::F32(v) => VoxelData::F32(permute(v, sizes, steps)),
    };
    (UVec3::from_array(dims), out)
}

#[cfg(test)]
mod tests {
    use expect_test::{Expect, expect};

    use super::super::read_volume;
    use super::super::test_util::{summary, temp_dir};
    use super::*;

    /// The fields a test header sets.
    #[derive(Clone)]
    struct Hdr {
        /// NC, NR, NS.
        n: [i32; 3],
        mode: i32,
        /// MX, MY, MZ.
        m: [i32; 3],
        cell: [f32; 3],
        map: [i32; 3],
        nsymbt: i32,
        stamp: [u8; 4],
        order: ByteOrder,
    }

    impl Hdr {
        fn new(n: [i32; 3], mode: i32) -> Hdr {
            Hdr {
                n,
                mode,
                m: n,
                cell: [n[0] as f32, n[1] as f32, n[2] as f32],
                map: [1, 2, 3],
                nsymbt: 0,
                stamp: [0x44, 0x44, 0, 0],
                order: ByteOrder::Little,
            }
        }

        /// Header, `nsymbt` bytes of extended header, then `data`.
        fn bytes(&self, data: &[u8]) -> Vec<u8> {
            let mut b = vec![0u8; HEADER_BYTES];
            let big = self.order == ByteOrder::Big;
            let mut put = |i: usize, v: [u8; 4]| {
                let v = if big { [v[3], v[2], v[1], v[0]] } else { v };
                b[4 * i..4 * i + 4].copy_from_slice(&v);
            };
            for k in 0..3 {
                put(k, self.n[k].to_le_bytes());
                put(7 + k, self.m[k].to_le_bytes());
                put(10 + k, self.cell[k].to_le_bytes());
                put(13 + k, 90.0f32.to_le_bytes());
                put(16 + k, self.map[k].to_le_bytes());
            }
            put(3, self.mode.to_le_bytes());
            put(23, self.nsymbt.to_le_bytes());
            b[208..212].copy_from_slice(b"MAP ");
            b[212..216].copy_from_slice(&self.stamp);
            b.extend(std::iter::repeat_n(0xee, self.nsymbt.max(0) as usize));
            b.extend_from_slice(data);
            b
        }
    }

    /// Decodes from memory, with or without the length, and checks both
    /// give the same summary.
    fn check(bytes: &[u8], expect: Expect) {
        let known = summary(decode_mrc(bytes, "v.mrc", Some(bytes.len() as u64)));
        let streamed = summary(decode_mrc(bytes, "v.mrc", None));
        assert_eq!(known, streamed);
        expect.assert_eq(&known);
    }

    /// An f32 map of 2 x 3 x 4 voxels whose value is 100 x + 10 y + z,
    /// stored along `map`.
    fn xyz_map(map: [i32; 3], order: ByteOrder) -> Vec<u8> {
        let dims = [2, 3, 4];
        let n = map.map(|a| dims[a as usize - 1]);
        let mut hdr = Hdr::new(n, 2);
        hdr.map = map;
        hdr.order = order;
        hdr.m = [20, 30, 40];
        hdr.cell = [10.0, 15.0, 30.0];
        hdr.nsymbt = 80;
        let mut data = Vec::new();
        for s in 0..n[2] {
            for r in 0..n[1] {
                for c in 0..n[0] {
                    let mut xyz = [0; 3];
                    xyz[map[0] as usize - 1] = c;
                    xyz[map[1] as usize - 1] = r;
                    xyz[map[2] as usize - 1] = s;
                    let v = (100 * xyz[0] + 10 * xyz[1] + xyz[2]) as f32;
                    data.extend(match order {
                        ByteOrder::Little => v.to_le_bytes(),
                        ByteOrder::Big => v.to_be_bytes(),
                    });
                }
            }
        }
        hdr.bytes(&data)
    }

    #[test]
    fn reorders_every_axis_order_to_xyz() {
        let perms = [
            [1, 2, 3],
            [2, 1, 3],
            [3, 1, 2],
            [1, 3, 2],
            [2, 3, 1],
            [3, 2, 1],
        ];
        for map in perms {
            for order in [ByteOrder::Little, ByteOrder::Big] {
                let bytes = xyz_map(map, order);
                let vol = decode_mrc(&bytes[..], "v.mrc", None).unwrap();
                assert_eq!(vol.dims(), UVec3::new(2, 3, 4), "{map:?}");
                assert_eq!(vol.spacing(), Vec3::new(0.5, 0.5, 0.75));
                for z in 0..4 {
                    for y in 0..3 {
                        for x in 0..2 {
                            let v = vol.data().get_f32(vol.index(x, y, z));
                            assert_eq!(v, (100 * x + 10 * y + z) as f32, "{map:?} {order:?}");
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn round_trips_kept_types_through_a_file() {
        let dir = temp_dir("mrc");
        let u16s: Vec<u8> = [0u16, 1, 65535, 300]
            .iter()
            .flat_map(|x| x.to_le_bytes())
            .collect();
        let f32s: Vec<u8> = [0.5f32, -1.0, 3.25, 1e-7]
            .iter()
            .flat_map(|x| x.to_le_bytes())
            .collect();
        for (mode, data, ext) in [(6, u16s, "map"), (2, f32s, "ccp4")] {
            let bytes = Hdr::new([2, 2, 1], mode).bytes(&data);
            let path = dir.join(format!("v.{ext}"));
            std::fs::write(&path, &bytes).unwrap();
            let vol = read_volume(&path).unwrap();
            assert_eq!(vol.data().to_le_bytes(), data);
            assert_eq!(vol.dims(), UVec3::new(2, 2, 1));
        }
    }

    #[test]
    fn converts_signed_modes_and_keeps_u16() {
        check(
            &Hdr::new([2, 1, 1], 0).bytes(&[0xfe, 0x7f]),
            expect![[r#"2 x 1 x 1 f32 spacing 1 1 1 voxels [-2, 127]"#]],
        );
        check(
            &Hdr::new([1, 2, 1], 1).bytes(&[0x00, 0x80, 0x05, 0x00]),
            expect![[r#"1 x 2 x 1 f32 spacing 1 1 1 voxels [-32768, 5]"#]],
        );
        check(
            &Hdr::new([1, 1, 2], 6).bytes(&[0xff, 0xff, 0x05, 0x00]),
            expect![[r#"1 x 1 x 2 u16 spacing 1 1 1 voxels [65535, 5]"#]],
        );
    }

    #[test]
    fn a_missing_or_wrong_machine_stamp_falls_back_to_the_sane_order() {
        let mut hdr = Hdr::new([2, 1, 1], 6);
        hdr.order = ByteOrder::Big;
        hdr.stamp = [0, 0, 0, 0];
        check(
            &hdr.bytes(&[0, 1, 0, 2]),
            expect![[r#"2 x 1 x 1 u16 spacing 1 1 1 voxels [1, 2]"#]],
        );
        hdr.stamp = [0x44, 0x44, 0, 0];
        check(
            &hdr.bytes(&[0, 1, 0, 2]),
            expect![[r#"2 x 1 x 1 u16 spacing 1 1 1 voxels [1, 2]"#]],
        );
        // An unset cell gives unit spacing.
        let mut hdr = Hdr::new([2, 1, 1], 6);
        hdr.cell = [0.0; 3];
        check(
            &hdr.bytes(&[0, 1, 0, 2]),
            expect![[r#"2 x 1 x 1 u16 spacing 1 1 1 voxels [256, 512]"#]],
        );
    }

    #[test]
    fn malformed_maps_give_clear_errors() {
        check(&[], expect![[r#"error: v.mrc: the file is empty"#]]);
        check(
            b"# just a text file\n",
            expect![[
                r#"error: v.mrc: not an MRC/CCP4 file: 19 bytes is shorter than the 1024-byte header"#
            ]],
        );
        check(
            &[0x5a; 2048],
            expect![[
                r#"error: v.mrc: not an MRC/CCP4 file: no "MAP " tag and no byte order gives a valid mode and axis order"#
            ]],
        );
        check(
            &Hdr::new([2, 2, 2], 4).bytes(&[0; 64]),
            expect![[
                r#"error: v.mrc: unsupported MRC mode 4 (complex float32); modes 0 (int8), 1 (int16), 2 (float32) and 6 (uint16) are read"#
            ]],
        );
        check(
            &Hdr::new([2, 2, 2], 12).bytes(&[0; 16]),
            expect![[
                r#"error: v.mrc: unsupported MRC mode 12 (float16); modes 0 (int8), 1 (int16), 2 (float32) and 6 (uint16) are read"#
            ]],
        );
        check(
            &Hdr::new([2, 2, 2], 77).bytes(&[0; 16]),
            expect![[
                r#"error: v.mrc: unsupported MRC mode 77 (unknown); modes 0 (int8), 1 (int16), 2 (float32) and 6 (uint16) are read"#
            ]],
        );
        let mut hdr = Hdr::new([2, 2, 2], 2);
        hdr.map = [1, 1, 3];
        check(
            &hdr.bytes(&[0; 32]),
            expect![[
                r#"error: v.mrc: bad header: MAPC, MAPR, MAPS are 1, 1, 3; they must be a permutation of 1, 2, 3"#
            ]],
        );
        let mut hdr = Hdr::new([2, 2, 2], 2);
        hdr.nsymbt = -5;
        check(
            &hdr.bytes(&[0; 32]),
            expect![[r#"error: v.mrc: bad header: NSYMBT is -5; it must not be negative"#]],
        );
    }

    #[test]
    fn bad_dims_fail_before_allocating() {
        check(
            &Hdr::new([1_000_000, 1_000_000, 1_000_000], 2).bytes(&[0; 32]),
            expect![[
                r#"error: v.mrc: header says 1000000 x 1000000 x 1000000 voxels: an axis is longer than 65536"#
            ]],
        );
        check(
            &Hdr::new([2, -1, 2], 2).bytes(&[0; 32]),
            expect![[
                r#"error: v.mrc: header says 2 x -1 x 2 voxels: every axis must be at least 1"#
            ]],
        );
        check(
            &Hdr::new([0, 2, 2], 2).bytes(&[0; 32]),
            expect![[
                r#"error: v.mrc: header says 0 x 2 x 2 voxels: every axis must be at least 1"#
            ]],
        );
        check(
            &Hdr::new([65536, 65536, 16], 2).bytes(&[0; 32]),
            expect![[
                r#"error: v.mrc: truncated: the header's dims need 274877906944 bytes of voxel data but only 32 are there"#
            ]],
        );
    }

    #[test]
    fn truncated_maps_are_caught() {
        check(
            &Hdr::new([2, 2, 2], 2).bytes(&[0; 31]),
            expect![[
                r#"error: v.mrc: truncated: the header's dims need 32 bytes of voxel data but only 31 are there"#
            ]],
        );
        // The extended header itself cut short.
        let mut hdr = Hdr::new([2, 2, 2], 2);
        hdr.nsymbt = 4000;
        let bytes = hdr.bytes(&[]);
        check(
            &bytes[..2000],
            expect![[
                r#"error: v.mrc: truncated: the header's dims need 32 bytes of voxel data but only 0 are there"#
            ]],
        );
    }

    #[test]
    fn non_finite_voxels_name_the_file_and_the_xyz_voxel() {
        // Stored with MAPC = 2: file voxel (c 1, r 0, s 0) is x 0, y 1.
        let mut hdr = Hdr::new([2, 1, 1], 2);
        hdr.map = [2, 1, 3];
        let data: Vec<u8> = [0.0f32, f32::NAN]
            .iter()
            .flat_map(|x| x.to_le_bytes())
            .collect();
        check(
            &hdr.bytes(&data),
            expect![[
                r#"error: v.mrc: voxel 1 (x 0, y 1, z 0) is NaN: NaN and infinite voxels are rejected"#
            ]],
        );
    }

    #[test]
    fn every_prefix_and_byte_mutation_fails_cleanly() {
        let bytes = xyz_map([3, 1, 2], ByteOrder::Little);
        for cut in 0..bytes.len() {
            let prefix = &bytes[..cut];
            assert!(
                decode_mrc(prefix, "v.mrc", Some(cut as u64)).is_err(),
                "cut {cut}"
            );
            assert!(decode_mrc(prefix, "v.mrc", None).is_err(), "cut {cut}");
        }
        for i in 0..HEADER_BYTES {
            for value in [0x00, 0x01, 0x11, 0x44, 0x7f, 0x80, 0xff] {
                let mut mutated = bytes.clone();
                mutated[i] = value;
                let _ = decode_mrc(&mutated[..], "v.mrc", Some(mutated.len() as u64));
                let _ = decode_mrc(&mutated[..], "v.mrc", None);
            }
        }
    }
}
