//! NIfTI-1 single-file volumes (`.nii`, and `.nii.gz` detected by the gzip
//! magic whatever the name).
//!
//! The `nifti` crate parses the 348-byte header fields; this module reads the
//! header bytes itself (bounded), picks the byte order from `sizeof_hdr`,
//! validates every field it relies on, and reads the voxels itself through a
//! bounded reader (the crate's own volume loading reads whole streams and
//! allocates from the header).
//!
//! Invariants:
//! - the byte order is the one in which `sizeof_hdr` reads 348;
//! - only 3-D scalar volumes load: `dim[4..=dim[0]]` must all be 1, and
//!   negative, zero or absurd dims fail before any allocation;
//! - voxels start at `vox_offset` (at least 348, at most 64 MiB), and exactly
//!   `dims * bytes per voxel` are read after it: a gzip stream is never
//!   decompressed further;
//! - uint8, uint16 and float32 keep their type; int8, int16, int32, uint32,
//!   int64, uint64 and float64 become f32; a finite, non-zero `scl_slope`
//!   other than the identity (1, 0) turns any type into f32 with
//!   `value * scl_slope + scl_inter` applied;
//! - spacing is `|pixdim[1..=3]|`; a zero or non-finite pixdim (an unset
//!   header) gives spacing 1 on that axis, with a warning.

use std::io::{BufRead, Read};

use ::nifti::{NiftiHeader, NiftiType};
use glam::Vec3;

use super::FormatError;
use super::decode::{
    ByteOrder, Ctx, DiskType, check_gzip_tail, checked_dims, data_bytes, fill, read_voxels, scale,
    skip,
};
use crate::volume::{Volume, voxel_count};

/// Size of a NIfTI-1 header.
const HEADER_BYTES: usize = 348;

/// The largest `vox_offset` accepted: room for header extensions, bounded so
/// that a hostile offset cannot make a gzip stream decompress for long.
const MAX_VOX_OFFSET: f32 = (64 << 20) as f32;

/// What the readers say about supported datatypes.
const SUPPORTED: &str = "uint8, uint16, float32 (kept); int8, int16, int32, uint32, int64, uint64, float64 (read as f32)";

/// Decodes a NIfTI-1 volume. `len` is the input's length when known (a
/// plain file); a gzip stream, detected by its magic bytes, is decompressed
/// only as far as the header's dims need.
pub fn decode_nifti(
    mut reader: impl BufRead,
    name: &str,
    len: Option<u64>,
) -> Result<Volume, FormatError> {
    let ctx = Ctx::plain(name);
    let head = reader.fill_buf().map_err(|e| ctx.read_error(e))?;
    if head.is_empty() {
        return Err(FormatError::Empty { path: ctx.path() });
    }
    if head.starts_with(&[0x1f, 0x8b]) {
        let mut gz = flate2::bufread::MultiGzDecoder::new(reader);
        let ctx = ctx.gzipped();
        let volume = decode_stream(&mut gz, ctx, None)?;
        check_gzip_tail(&mut gz, &ctx)?;
        Ok(volume)
    } else {
        decode_stream(&mut reader, ctx, len)
    }
}

/// Decodes the (decompressed) NIfTI-1 bytes.
fn decode_stream(
    reader: &mut impl Read,
    ctx: Ctx<'_>,
    len: Option<u64>,
) -> Result<Volume, FormatError> {
    let mut buf = [0u8; HEADER_BYTES];
    let got = fill(reader, &mut buf).map_err(|e| ctx.read_error(e))?;
    if got == 0 {
        return Err(FormatError::Empty { path: ctx.path() });
    }
    if got < HEADER_BYTES {
        return Err(ctx.not_format(
            "a NIfTI-1 file",
            format!("{got} bytes is shorter than the {HEADER_BYTES}-byte header"),
        ));
    }
    let (header, order) = parse_header(&buf, &ctx)?;
    let Layout {
        dims,
        disk,
        order,
        offset,
        spacing,
        scaling,
    } = layout(&header, order, &ctx)?;

    let n = voxel_count(dims);
    let want_bytes = data_bytes(n, disk);
    if let Some(len) = len
        && len < offset.saturating_add(want_bytes)
    {
        return Err(ctx.truncated(want_bytes, len.saturating_sub(offset)));
    }
    let gap = offset - HEADER_BYTES as u64;
    if skip(reader, gap, &ctx)? < gap {
        return Err(ctx.truncated(want_bytes, 0));
    }
    let mut voxels = read_voxels(reader, n, disk, order, len.is_some(), &ctx)?;
    if let Some((slope, inter)) = scaling {
        voxels = scale(voxels, slope, inter);
    }
    Volume::new(dims, spacing, voxels).map_err(|e| ctx.voxels(e))
}

/// Checks `sizeof_hdr` and the magic, then hands the bytes to the `nifti`
/// crate's header parser.
fn parse_header(
    buf: &[u8; HEADER_BYTES],
    ctx: &Ctx<'_>,
) -> Result<(NiftiHeader, ByteOrder), FormatError> {
    let first = [buf[0], buf[1], buf[2], buf[3]];
    let (le, be) = (i32::from_le_bytes(first), i32::from_be_bytes(first));
    let order = match (le, be) {
        (348, _) => ByteOrder::Little,
        (_, 348) => ByteOrder::Big,
        (540, _) | (_, 540) => {
            return Err(ctx.unsupported("NIfTI-2 header (sizeof_hdr 540); only NIfTI-1 is read"));
        }
        _ => {
            return Err(ctx.not_format(
                "a NIfTI-1 file",
                format!("sizeof_hdr is {le} (little-endian) or {be} (big-endian), not 348"),
            ));
        }
    };
    match &buf[344..348] {
        b"n+1\0" => {}
        b"ni1\0" => {
            return Err(ctx.unsupported(
                "NIfTI-1 header for a separate .img file (magic \"ni1\"); only single-file .nii is read",
            ));
        }
        magic => {
            return Err(ctx.not_format(
                "a NIfTI-1 file",
                format!("magic is {:?}, not \"n+1\"", String::from_utf8_lossy(magic)),
            ));
        }
    }
    let header = NiftiHeader::from_reader(&buf[..]).map_err(|e| ctx.header(e.to_string()))?;
    // The crate picks the byte order from dim[0]; a dim[0] outside 1..=7 in
    // the order sizeof_hdr gives makes it choose the other.
    let dim0 = match order {
        ByteOrder::Little => i16::from_le_bytes([buf[40], buf[41]]),
        ByteOrder::Big => i16::from_be_bytes([buf[40], buf[41]]),
    };
    let crate_order = if header.endianness == ::nifti::Endianness::Little {
        ByteOrder::Little
    } else {
        ByteOrder::Big
    };
    if !(1..=7).contains(&dim0) || crate_order != order {
        return Err(ctx.header(format!("dim[0] is {dim0}; it must be 1 to 7")));
    }
    Ok((header, order))
}

/// Everything the voxel read needs, taken from a validated header.
struct Layout {
    dims: glam::UVec3,
    disk: DiskType,
    order: ByteOrder,
    /// Byte offset of the first voxel.
    offset: u64,
    spacing: Vec3,
    /// `(slope, inter)` when the data must be rescaled.
    scaling: Option<(f64, f64)>,
}

/// Validates the header fields the reader relies on.
fn layout(header: &NiftiHeader, order: ByteOrder, ctx: &Ctx<'_>) -> Result<Layout, FormatError> {
    // The crate stores dims as u16; NIfTI-1 declares them signed.
    let dim = header.dim.map(|d| i64::from(d as i16));
    let n_dims = dim[0] as usize;
    let axis = |i: usize| if i <= n_dims { dim[i] } else { 1 };
    if let Some(i) = (4..=n_dims).find(|&i| dim[i] != 1) {
        return Err(ctx.unsupported(format!(
            "{n_dims}-D NIfTI volume (dim[{i}] = {}); only 3-D scalar volumes are read",
            dim[i]
        )));
    }
    let dims = checked_dims(ctx, [axis(1), axis(2), axis(3)])?;

    let disk = match header.data_type() {
        Ok(NiftiType::Uint8) => DiskType::U8,
        Ok(NiftiType::Int8) => DiskType::I8,
        Ok(NiftiType::Uint16) => DiskType::U16,
        Ok(NiftiType::Int16) => DiskType::I16,
        Ok(NiftiType::Uint32) => DiskType::U32,
        Ok(NiftiType::Int32) => DiskType::I32,
        Ok(NiftiType::Uint64) => DiskType::U64,
        Ok(NiftiType::Int64) => DiskType::I64,
        Ok(NiftiType::Float32) => DiskType::F32,
        Ok(NiftiType::Float64) => DiskType::F64,
        Ok(other) => {
            return Err(FormatError::UnsupportedType {
                path: ctx.path(),
                name: format!("{other:?} (datatype {})", header.datatype),
                supported: SUPPORTED,
            });
        }
        Err(_) => {
            return Err(FormatError::UnsupportedType {
                path: ctx.path(),
                name: format!("datatype code {}", header.datatype),
                supported: SUPPORTED,
            });
        }
    };

    let vox_offset = header.vox_offset;
    if !(vox_offset.is_finite() && (HEADER_BYTES as f32..=MAX_VOX_OFFSET).contains(&vox_offset)) {
        return Err(ctx.header(format!(
            "vox_offset is {vox_offset}; it must be {HEADER_BYTES} to {MAX_VOX_OFFSET}"
        )));
    }
    // In range and finite, so the cast is exact for the integer part.
    let offset = vox_offset as u64;

    let mut spacing = [1.0f32; 3];
    for (i, s) in spacing.iter_mut().enumerate() {
        let p = header.pixdim[i + 1].abs();
        if i < n_dims && p.is_finite() && p > 0.0 {
            *s = p;
        } else if i < n_dims {
            tracing::warn!(
                file = ctx.name,
                axis = i,
                pixdim = p,
                "unset pixdim: using spacing 1"
            );
        }
    }

    let (slope, inter) = (header.scl_slope, header.scl_inter);
    let scaling = if slope == 0.0 || !slope.is_finite() || (slope == 1.0 && inter == 0.0) {
        None
    } else if !inter.is_finite() {
        return Err(ctx.header(format!("scl_slope is {slope} but scl_inter is {inter}")));
    } else {
        Some((f64::from(slope), f64::from(inter)))
    };

    Ok(Layout {
        dims,
        disk,
        order,
        offset,
        spacing: Vec3::from_array(spacing),
        scaling,
    })
}

#[cfg(test)]
mod tests {
    use std::io::BufReader;

    use expect_test::{Expect, expect};
    use glam::UVec3;

    use super::super::test_util::{gzip, summary, temp_dir};
    use super::super::{read_volume, write_raw};
    use super::*;
    use crate::volume::VoxelData;

    /// The fields a test header sets; everything else is zero.
    #[derive(Clone)]
    struct Hdr {
        dim: [i16; 8],
        datatype: i16,
        pixdim: [f32; 4],
        vox_offset: f32,
        slope: f32,
        inter: f32,
        order: ByteOrder,
        magic: [u8; 4],
    }

    impl Hdr {
        fn new(dims: [i16; 3], datatype: i16) -> Hdr {
            Hdr {
                dim: [3, dims[0], dims[1], dims[2], 1, 1, 1, 1],
                datatype,
                pixdim: [1.0, 1.0, 1.0, 1.0],
                vox_offset: 352.0,
                slope: 0.0,
                inter: 0.0,
                order: ByteOrder::Little,
                magic: *b"n+1\0",
            }
        }

        /// The header, the 4 extension bytes, then `data`.
        fn bytes(&self, data: &[u8]) -> Vec<u8> {
            let mut b = vec![0u8; 352];
            let big = self.order == ByteOrder::Big;
            let put = |b: &mut Vec<u8>, at: usize, v: &[u8]| b[at..at + v.len()].copy_from_slice(v);
            let i32b = |v: i32| {
                if big {
                    v.to_be_bytes()
                } else {
                    v.to_le_bytes()
                }
            };
            let i16b = |v: i16| {
                if big {
                    v.to_be_bytes()
                } else {
                    v.to_le_bytes()
                }
            };
            let f32b = |v: f32| {
                if big {
                    v.to_be_bytes()
                } else {
                    v.to_le_bytes()
                }
            };
            put(&mut b, 0, &i32b(348));
            for (i, d) in self.dim.iter().enumerate() {
                put(&mut b, 40 + 2 * i, &i16b(*d));
            }
            put(&mut b, 70, &i16b(self.datatype));
            for (i, p) in self.pixdim.iter().enumerate() {
                put(&mut b, 76 + 4 * i, &f32b(*p));
            }
            put(&mut b, 108, &f32b(self.vox_offset));
            put(&mut b, 112, &f32b(self.slope));
            put(&mut b, 116, &f32b(self.inter));
            put(&mut b, 344, &self.magic);
            b.extend_from_slice(data);
            b
        }
    }

    /// A NIfTI-1 file holding a volume, in its own type, little-endian.
    fn encode(vol: &Volume, order: ByteOrder) -> Vec<u8> {
        let d = vol.dims();
        let datatype = match vol.voxel_type() {
            crate::volume::VoxelType::U8 => 2,
            crate::volume::VoxelType::U16 => 512,
            crate::volume::VoxelType::F32 => 16,
        };
        let mut hdr = Hdr::new([d.x as i16, d.y as i16, d.z as i16], datatype);
        let s = vol.spacing();
        hdr.pixdim = [1.0, s.x, s.y, s.z];
        hdr.order = order;
        let data = match (vol.data(), order) {
            (VoxelData::U16(v), ByteOrder::Big) => v.iter().flat_map(|x| x.to_be_bytes()).collect(),
            (VoxelData::F32(v), ByteOrder::Big) => v.iter().flat_map(|x| x.to_be_bytes()).collect(),
            (data, _) => data.to_le_bytes(),
        };
        hdr.bytes(&data)
    }

    /// Decodes from memory with the length known, and checks the summary.
    fn check(bytes: &[u8], expect: Expect) {
        let len = bytes.len() as u64;
        expect.assert_eq(&summary(decode_nifti(bytes, "v.nii", Some(len))));
    }

    /// Decodes a gzip stream from memory, and checks the summary.
    fn check_gz(bytes: &[u8], expect: Expect) {
        expect.assert_eq(&summary(decode_nifti(bytes, "v.nii.gz", None)));
    }

    fn sample_volumes() -> Vec<Volume> {
        let dims = UVec3::new(3, 2, 2);
        let spacing = Vec3::new(0.5, 1.0, 2.5);
        [
            VoxelData::U8((0..12).collect()),
            VoxelData::U16((0..12).map(|i| 65535 - i * 1000).collect()),
            VoxelData::F32((0..12).map(|i| i as f32 * 0.1 - 0.5).collect()),
        ]
        .into_iter()
        .map(|data| Volume::new(dims, spacing, data).unwrap())
        .collect()
    }

    #[test]
    fn round_trips_kept_types_in_both_orders_plain_and_gzip() {
        for vol in sample_volumes() {
            for order in [ByteOrder::Little, ByteOrder::Big] {
                let bytes = encode(&vol, order);
                let back = decode_nifti(&bytes[..], "v.nii", Some(bytes.len() as u64)).unwrap();
                assert_eq!(back, vol, "{order:?}");
                let gz = gzip(&bytes);
                assert_eq!(decode_nifti(&gz[..], "v.nii.gz", None).unwrap(), vol);
            }
        }
    }

    #[test]
    fn reads_from_files_plain_and_gzip() {
        let dir = temp_dir("nifti");
        let vol = &sample_volumes()[1];
        let bytes = encode(vol, ByteOrder::Big);
        std::fs::write(dir.join("v.nii"), &bytes).unwrap();
        std::fs::write(dir.join("v.nii.gz"), gzip(&bytes)).unwrap();
        assert_eq!(&read_volume(&dir.join("v.nii")).unwrap(), vol);
        assert_eq!(&read_volume(&dir.join("v.nii.gz")).unwrap(), vol);
        // Converting to raw keeps every bit.
        write_raw(vol, &dir.join("v.raw")).unwrap();
        assert_eq!(&read_volume(&dir.join("v.raw")).unwrap(), vol);
        // A truncated plain file is caught from its length, before reading.
        std::fs::write(dir.join("t.nii"), &bytes[..bytes.len() - 3]).unwrap();
        let err = read_volume(&dir.join("t.nii")).unwrap_err();
        assert!(
            matches!(
                err,
                FormatError::Truncated {
                    want_bytes: 24,
                    got_bytes: 21,
                    ..
                }
            ),
            "{err}"
        );
    }

    #[test]
    fn converts_other_types_and_applies_scaling() {
        let i16s: Vec<u8> = [-3i16, 0, 7, 300]
            .iter()
            .flat_map(|x| x.to_le_bytes())
            .collect();
        check(
            &Hdr::new([2, 2, 1], 4).bytes(&i16s),
            expect![[r#"2 x 2 x 1 f32 spacing 1 1 1 voxels [-3, 0, 7, 300]"#]],
        );
        check(
            &Hdr::new([2, 1, 1], 256).bytes(&[0xff, 5]),
            expect![[r#"2 x 1 x 1 f32 spacing 1 1 1 voxels [-1, 5]"#]],
        );
        let f64s: Vec<u8> = [0.25f64, -1e3]
            .iter()
            .flat_map(|x| x.to_le_bytes())
            .collect();
        check(
            &Hdr::new([1, 1, 2], 64).bytes(&f64s),
            expect![[r#"1 x 1 x 2 f32 spacing 1 1 1 voxels [0.25, -1000]"#]],
        );
        let mut hdr = Hdr::new([2, 1, 1], 2);
        hdr.slope = 0.5;
        hdr.inter = -1.0;
        check(
            &hdr.bytes(&[4, 10]),
            expect![[r#"2 x 1 x 1 f32 spacing 1 1 1 voxels [1, 4]"#]],
        );
        // The identity (1, 0) and slope 0 mean "no scaling": u8 stays u8.
        hdr.slope = 1.0;
        hdr.inter = 0.0;
        check(
            &hdr.bytes(&[4, 10]),
            expect![[r#"2 x 1 x 1 u8 spacing 1 1 1 voxels [4, 10]"#]],
        );
        hdr.slope = 0.0;
        hdr.inter = 9.0;
        check(
            &hdr.bytes(&[4, 10]),
            expect![[r#"2 x 1 x 1 u8 spacing 1 1 1 voxels [4, 10]"#]],
        );
        hdr.slope = 2.0;
        hdr.inter = f32::NAN;
        check(
            &hdr.bytes(&[4, 10]),
            expect![[r#"error: v.nii: bad header: scl_slope is 2 but scl_inter is NaN"#]],
        );
    }

    #[test]
    fn honours_vox_offset_dim0_and_pixdim() {
        let mut hdr = Hdr::new([2, 1, 1], 2);
        hdr.vox_offset = 360.0;
        check(
            &hdr.bytes(&[0, 0, 0, 0, 0, 0, 0, 0, 8, 9]),
            expect![[r#"2 x 1 x 1 u8 spacing 1 1 1 voxels [8, 9]"#]],
        );
        // A 2-D image is a volume one slice deep; pixdim 0 means unset.
        let mut hdr = Hdr::new([2, 2, 7], 2);
        hdr.dim[0] = 2;
        hdr.pixdim = [1.0, 0.0, -3.0, 5.0];
        check(
            &hdr.bytes(&[1, 2, 3, 4]),
            expect![[r#"2 x 2 x 1 u8 spacing 1 3 1 voxels [1, 2, 3, 4]"#]],
        );
    }

    #[test]
    fn malformed_headers_give_clear_errors() {
        check(&[], expect![[r#"error: v.nii: the file is empty"#]]);
        check(
            b"P5\n2 2\n255\n\x00\x01\x02\x03",
            expect![[
                r#"error: v.nii: not a NIfTI-1 file: 15 bytes is shorter than the 348-byte header"#
            ]],
        );
        check(
            &[b'x'; 400],
            expect![[
                r#"error: v.nii: not a NIfTI-1 file: sizeof_hdr is 2021161080 (little-endian) or 2021161080 (big-endian), not 348"#
            ]],
        );
        let mut hdr = Hdr::new([2, 1, 1], 2);
        hdr.magic = *b"abc\0";
        check(
            &hdr.bytes(&[0, 0]),
            expect![[r#"error: v.nii: not a NIfTI-1 file: magic is "abc\0", not "n+1""#]],
        );
        hdr.magic = *b"ni1\0";
        check(
            &hdr.bytes(&[0, 0]),
            expect![[
                r#"error: v.nii: unsupported NIfTI-1 header for a separate .img file (magic "ni1"); only single-file .nii is read"#
            ]],
        );
        let mut nifti2 = Hdr::new([2, 1, 1], 2).bytes(&[0, 0]);
        nifti2[..4].copy_from_slice(&540i32.to_le_bytes());
        check(
            &nifti2,
            expect![[
                r#"error: v.nii: unsupported NIfTI-2 header (sizeof_hdr 540); only NIfTI-1 is read"#
            ]],
        );
        let mut hdr = Hdr::new([2, 1, 1], 2);
        hdr.dim[0] = 9;
        check(
            &hdr.bytes(&[0, 0]),
            expect![[r#"error: v.nii: bad header: dim[0] is 9; it must be 1 to 7"#]],
        );
        let mut hdr = Hdr::new([2, 1, 1], 2);
        hdr.dim[0] = 4;
        hdr.dim[4] = 10;
        check(
            &hdr.bytes(&[0, 0]),
            expect![[
                r#"error: v.nii: unsupported 4-D NIfTI volume (dim[4] = 10); only 3-D scalar volumes are read"#
            ]],
        );
        let mut hdr = Hdr::new([2, 1, 1], 2);
        hdr.vox_offset = 100.0;
        check(
            &hdr.bytes(&[0, 0]),
            expect![[r#"error: v.nii: bad header: vox_offset is 100; it must be 348 to 67108864"#]],
        );
        hdr.vox_offset = f32::NAN;
        check(
            &hdr.bytes(&[0, 0]),
            expect![[r#"error: v.nii: bad header: vox_offset is NaN; it must be 348 to 67108864"#]],
        );
    }

    #[test]
    fn bad_dims_fail_before_allocating() {
        // 10^6 does not fit NIfTI-1's i16 dims; the largest positive value
        // in every axis is the absurd case it can express.
        check(
            &Hdr::new([32767, 32767, 32767], 2).bytes(&[0; 8]),
            expect![[
                r#"error: v.nii: header says 32767 x 32767 x 32767 voxels: 35181150961663 voxels is more than the limit 68719476736"#
            ]],
        );
        check(
            &Hdr::new([4, -4, 4], 2).bytes(&[0; 8]),
            expect![[
                r#"error: v.nii: header says 4 x -4 x 4 voxels: every axis must be at least 1"#
            ]],
        );
        check(
            &Hdr::new([4, 4, 0], 2).bytes(&[0; 8]),
            expect![[
                r#"error: v.nii: header says 4 x 4 x 0 voxels: every axis must be at least 1"#
            ]],
        );
        // Plausible dims that the file cannot hold fail on its length...
        check(
            &Hdr::new([4096, 4096, 4096], 16).bytes(&[0; 8]),
            expect![[
                r#"error: v.nii: truncated: the header's dims need 274877906944 bytes of voxel data but only 8 are there"#
            ]],
        );
        // ...and from a stream of unknown length, after reading what is there.
        let bytes = Hdr::new([4096, 4096, 4096], 16).bytes(&[0; 8]);
        check_gz(
            &gzip(&bytes),
            expect![[
                r#"error: v.nii.gz: truncated: the header's dims need 274877906944 bytes of voxel data but only 8 are there"#
            ]],
        );
    }

    #[test]
    fn unknown_datatypes_are_rejected() {
        check(
            &Hdr::new([1, 1, 1], 128).bytes(&[0; 3]),
            expect![[
                r#"error: v.nii: unsupported voxel type Rgb24 (datatype 128) (supported: uint8, uint16, float32 (kept); int8, int16, int32, uint32, int64, uint64, float64 (read as f32))"#
            ]],
        );
        check(
            &Hdr::new([1, 1, 1], 9999).bytes(&[0; 3]),
            expect![[
                r#"error: v.nii: unsupported voxel type datatype code 9999 (supported: uint8, uint16, float32 (kept); int8, int16, int32, uint32, int64, uint64, float64 (read as f32))"#
            ]],
        );
    }

    #[test]
    fn truncated_data_is_caught() {
        let bytes = Hdr::new([2, 2, 2], 512).bytes(&[0; 15]);
        check(
            &bytes,
            expect![[
                r#"error: v.nii: truncated: the header's dims need 16 bytes of voxel data but only 15 are there"#
            ]],
        );
        check_gz(
            &gzip(&bytes),
            expect![[
                r#"error: v.nii.gz: truncated: the header's dims need 16 bytes of voxel data but only 15 are there"#
            ]],
        );
        // vox_offset past the end of the data.
        let mut hdr = Hdr::new([1, 1, 1], 2);
        hdr.vox_offset = 4096.0;
        check_gz(
            &gzip(&hdr.bytes(&[1])),
            expect![[
                r#"error: v.nii.gz: truncated: the header's dims need 1 bytes of voxel data but only 0 are there"#
            ]],
        );
    }

    #[test]
    fn non_finite_voxels_name_the_file_and_the_voxel() {
        let data: Vec<u8> = [1.0f32, f32::NEG_INFINITY]
            .iter()
            .flat_map(|x| x.to_le_bytes())
            .collect();
        check_gz(
            &gzip(&Hdr::new([1, 2, 1], 16).bytes(&data)),
            expect![[
                r#"error: v.nii.gz: voxel 1 (x 0, y 1, z 0) is -inf: NaN and infinite voxels are rejected"#
            ]],
        );
        // A float64 beyond the f32 range becomes infinite, and is rejected.
        let data: Vec<u8> = [1e300f64].iter().flat_map(|x| x.to_le_bytes()).collect();
        check(
            &Hdr::new([1, 1, 1], 64).bytes(&data),
            expect![[
                r#"error: v.nii: voxel 0 (x 0, y 0, z 0) is inf: NaN and infinite voxels are rejected"#
            ]],
        );
    }

    /// Counts the compressed bytes a decoder pulls.
    struct Counting<'a> {
        inner: &'a [u8],
        taken: usize,
    }

    impl Read for Counting<'_> {
        fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
            let n = self.inner.read(buf)?;
            self.taken += n;
            Ok(n)
        }
    }

    #[test]
    fn a_gzip_bomb_is_decompressed_only_as_far_as_the_dims_need() {
        // 2 x 2 x 2 voxels followed by 64 MiB of zeros: ~64 KiB compressed.
        let mut bytes = Hdr::new([2, 2, 2], 2).bytes(&[1, 2, 3, 4, 5, 6, 7, 8]);
        bytes.resize(bytes.len() + (64 << 20), 0);
        let bomb = gzip(&bytes);
        assert!(bomb.len() > 32 << 10, "{}", bomb.len());
        let mut counting = Counting {
            inner: &bomb,
            taken: 0,
        };
        let vol = decode_nifti(
            BufReader::with_capacity(4096, &mut counting),
            "bomb.nii.gz",
            None,
        )
        .unwrap();
        assert_eq!(vol.data(), &VoxelData::U8(vec![1, 2, 3, 4, 5, 6, 7, 8]));
        assert!(
            counting.taken <= 8192,
            "pulled {} compressed bytes",
            counting.taken
        );
    }

    #[test]
    fn a_corrupt_gzip_stream_is_rejected() {
        // Plausible dims, then the deflate data is garbage.
        let bytes = Hdr::new([64, 64, 64], 2).bytes(&vec![7u8; 64 * 64 * 64]);
        let mut gz = gzip(&bytes);
        let mid = gz.len() / 2;
        for b in &mut gz[mid..] {
            *b = b.wrapping_mul(31).wrapping_add(17);
        }
        let err = decode_nifti(&gz[..], "g.nii.gz", None).unwrap_err();
        assert!(
            matches!(
                err,
                FormatError::Corrupt { .. } | FormatError::Truncated { .. }
            ),
            "{err}"
        );
        assert!(err.to_string().starts_with("g.nii.gz: "), "{err}");
        // A gzip magic followed by garbage.
        let mut garbage = vec![0x1f, 0x8b];
        garbage.extend((0..500u32).map(|i| (i * 7919 % 251) as u8));
        check_gz(
            &garbage,
            expect![[r#"error: v.nii.gz: corrupt gzip stream: invalid gzip header"#]],
        );
        // A valid gzip of something that is not NIfTI.
        check_gz(
            &gzip(b"hello, world"),
            expect![[
                r#"error: v.nii.gz: not a NIfTI-1 file: 12 bytes is shorter than the 348-byte header"#
            ]],
        );
        // A valid gzip of nothing.
        check_gz(
            &gzip(b""),
            expect![[r#"error: v.nii.gz: the file is empty"#]],
        );
    }

    #[test]
    fn every_prefix_and_byte_mutation_fails_cleanly() {
        let vol = &sample_volumes()[1];
        let bytes = encode(vol, ByteOrder::Little);
        let gz = gzip(&bytes);
        for input in [&bytes, &gz] {
            for cut in 0..input.len() {
                let prefix = &input[..cut];
                assert!(
                    decode_nifti(prefix, "v.nii", Some(cut as u64)).is_err(),
                    "cut {cut}"
                );
                assert!(decode_nifti(prefix, "v.nii", None).is_err(), "cut {cut}");
            }
            for i in 0..input.len() {
                for value in [0x00, 0x01, 0x7f, 0x80, 0xff] {
                    let mut mutated = input.clone();
                    mutated[i] = value;
                    let _ = decode_nifti(&mutated[..], "v.nii", Some(mutated.len() as u64));
                    let _ = decode_nifti(&mutated[..], "v.nii", None);
                }
            }
        }
    }
}
