//! Shared decoding machinery for every reader: on-disk element types, byte
//! order, header dims checks and bounded reads.
//!
//! Invariants:
//! - nothing here allocates for voxels before [`checked_dims`] has passed and
//!   the caller has fixed how many voxels to read; buffers then grow only as
//!   bytes actually arrive (unless the caller has proved the input holds them
//!   all), so a header that lies about its dims costs at most the bytes the
//!   input really holds;
//! - every read goes through [`Read::take`] or a fixed-size buffer: no reader
//!   ever asks a stream (above all a decompressor) for more than the header
//!   says it needs;
//! - u8, u16 and f32 elements keep their type; every other element type is
//!   widened or narrowed to f32 (see [`DiskType::voxel_type`]).

use std::io::{self, BufRead, Read};

use glam::UVec3;

use super::FormatError;
use crate::volume::{VolumeError, VoxelData, VoxelType, check_dims};

/// Byte order of multi-byte elements.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum ByteOrder {
    /// Least significant byte first.
    Little,
    /// Most significant byte first.
    Big,
}

/// An element type as stored in a file.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum DiskType {
    U8,
    I8,
    U16,
    I16,
    U32,
    I32,
    U64,
    I64,
    F32,
    F64,
}

impl DiskType {
    /// Bytes per element.
    pub(crate) fn size_bytes(self) -> usize {
        match self {
            DiskType::U8 | DiskType::I8 => 1,
            DiskType::U16 | DiskType::I16 => 2,
            DiskType::U32 | DiskType::I32 | DiskType::F32 => 4,
            DiskType::U64 | DiskType::I64 | DiskType::F64 => 8,
        }
    }

    /// The in-memory voxel type: u8, u16 and f32 are kept; every other
    /// element type becomes f32 (exact for i8 and i16; i32, u32, i64 and u64
    /// beyond 2^24 and f64 lose precision, and f64 values beyond the f32
    /// range become infinite and are then rejected like any non-finite
    /// voxel).
    pub(crate) fn voxel_type(self) -> VoxelType {
        match self {
            DiskType::U8 => VoxelType::U8,
            DiskType::U16 => VoxelType::U16,
            _ => VoxelType::F32,
        }
    }

    /// Parses the element names sidecars use (`u8`, `int16`, `float64`, ...).
    pub(crate) fn parse(name: &str) -> Option<DiskType> {
        Some(match name.trim().to_ascii_lowercase().as_str() {
            "u8" | "uint8" | "uchar" => DiskType::U8,
            "i8" | "int8" => DiskType::I8,
            "u16" | "uint16" | "ushort" => DiskType::U16,
            "i16" | "int16" | "short" => DiskType::I16,
            "u32" | "uint32" | "uint" => DiskType::U32,
            "i32" | "int32" | "int" => DiskType::I32,
            "u64" | "uint64" => DiskType::U64,
            "i64" | "int64" => DiskType::I64,
            "f32" | "float32" | "float" => DiskType::F32,
            "f64" | "float64" | "double" => DiskType::F64,
            _ => return None,
        })
    }
}

/// Where the bytes come from, for error messages.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Ctx<'a> {
    /// The file's name as the user gave it.
    pub(crate) name: &'a str,
    /// True when the bytes come out of a gzip decompressor, so a read error
    /// means a corrupt stream rather than a failing disk.
    pub(crate) gzip: bool,
}

impl<'a> Ctx<'a> {
    /// A plain (uncompressed) input.
    pub(crate) fn plain(name: &'a str) -> Ctx<'a> {
        Ctx { name, gzip: false }
    }

    /// The same file, read through a gzip decompressor.
    pub(crate) fn gzipped(self) -> Ctx<'a> {
        Ctx { gzip: true, ..self }
    }

    /// The path as an owned string for an error.
    pub(crate) fn path(&self) -> String {
        self.name.to_string()
    }

    /// Maps a read error: inside a gzip stream, an error the operating
    /// system did not raise comes from the decompressor and means a corrupt
    /// stream (bad header, bad deflate data, bad checksum, cut short);
    /// anything else is an I/O failure.
    pub(crate) fn read_error(&self, source: io::Error) -> FormatError {
        if self.gzip && source.raw_os_error().is_none() {
            FormatError::Corrupt {
                path: self.path(),
                source,
            }
        } else {
            FormatError::Io {
                path: self.path(),
                source,
            }
        }
    }

    /// A malformed header field.
    pub(crate) fn header(&self, message: impl Into<String>) -> FormatError {
        FormatError::Header {
            path: self.path(),
            message: message.into(),
        }
    }

    /// Not this format at all.
    pub(crate) fn not_format(
        &self,
        format: &'static str,
        reason: impl Into<String>,
    ) -> FormatError {
        FormatError::NotFormat {
            path: self.path(),
            format,
            reason: reason.into(),
        }
    }

    /// A feature of the format this reader does not handle.
    pub(crate) fn unsupported(&self, what: impl Into<String>) -> FormatError {
        FormatError::Unsupported {
            path: self.path(),
            what: what.into(),
        }
    }

    /// The voxel data is shorter than the header's dims need.
    pub(crate) fn truncated(&self, want_bytes: u64, got_bytes: u64) -> FormatError {
        FormatError::Truncated {
            path: self.path(),
            want_bytes,
            got_bytes,
        }
    }

    /// The decoded voxels do not make a valid volume.
    pub(crate) fn voxels(&self, source: VolumeError) -> FormatError {
        FormatError::Voxels {
            path: self.path(),
            source,
        }
    }
}

/// Checks header dims (which may be zero, negative or absurd) before
/// anything is allocated for them.
pub(crate) fn checked_dims(ctx: &Ctx<'_>, dims: [i64; 3]) -> Result<UVec3, FormatError> {
    let [x, y, z] = dims;
    let bad = |reason: String| FormatError::Dims {
        path: ctx.path(),
        x,
        y,
        z,
        reason,
    };
    if dims.iter().any(|&d| d < 1) {
        return Err(bad("every axis must be at least 1".into()));
    }
    // All three are positive here, so the casts are exact.
    check_dims(x as u64, y as u64, z as u64).map_err(|err| match err {
        VolumeError::BadDims { reason, .. } => bad(reason),
        other => bad(other.to_string()),
    })
}

/// Bytes that `n_voxels` elements of `disk` occupy (exact: dims passed
/// [`checked_dims`], so this is at most 2^36 * 8).
pub(crate) fn data_bytes(n_voxels: usize, disk: DiskType) -> u64 {
    n_voxels as u64 * disk.size_bytes() as u64
}

/// Fills `buf` as far as the reader allows; returns how many bytes were
/// read (less than `buf.len()` only at end of input).
pub(crate) fn fill(reader: &mut impl Read, buf: &mut [u8]) -> io::Result<usize> {
    let mut filled = 0;
    while filled < buf.len() {
        match reader.read(&mut buf[filled..]) {
            Ok(0) => break,
            Ok(n) => filled += n,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(filled)
}

/// Reads and discards `n` bytes without allocating for them; returns how
/// many were there.
pub(crate) fn skip(reader: &mut impl Read, n: u64, ctx: &Ctx<'_>) -> Result<u64, FormatError> {
    io::copy(&mut reader.take(n), &mut io::sink()).map_err(|e| ctx.read_error(e))
}

/// Skips through the end of the next line (a `\n`) without buffering it;
/// returns the bytes skipped, or `None` at end of input before a newline.
pub(crate) fn skip_line(
    reader: &mut impl BufRead,
    ctx: &Ctx<'_>,
) -> Result<Option<u64>, FormatError> {
    let mut skipped = 0u64;
    loop {
        let buf = match reader.fill_buf() {
            Ok(buf) => buf,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
            Err(e) => return Err(ctx.read_error(e)),
        };
        if buf.is_empty() {
            return Ok(None);
        }
        match buf.iter().position(|&b| b == b'\n') {
            Some(pos) => {
                reader.consume(pos + 1);
                return Ok(Some(skipped + pos as u64 + 1));
            }
            None => {
                let n = buf.len();
                reader.consume(n);
                skipped += n as u64;
            }
        }
    }
}

/// How far past the voxels a gzip stream is read, so that a stream which
/// ends soon after them (every well-formed file) is read to its end and its
/// CRC and length are checked; a stream with more than this left (a bomb, or
/// trailing data) is left unread.
const GZIP_TAIL_BYTES: u64 = 64 << 10;

/// Reads a little past the voxels of a gzip stream to reach its end, so that
/// a cut or corrupt end is reported instead of silently accepted.
pub(crate) fn check_gzip_tail(reader: &mut impl Read, ctx: &Ctx<'_>) -> Result<(), FormatError> {
    skip(reader, GZIP_TAIL_BYTES, ctx).map(|_| ())
}

/// Elements decoded per chunk when converting (1 MiB of 8-byte elements).
const CHUNK_ELEMENTS: usize = 1 << 17;

/// Reads exactly `n_voxels` elements of `disk` in `order` and converts them
/// to the in-memory type.
///
/// `proven_available` says the caller has checked that the input holds all
/// the bytes (a plain file of known length), so the output is allocated once
/// up front; otherwise it grows with the bytes that actually arrive, and a
/// short input ends in [`FormatError::Truncated`] having cost only what it
/// held.
pub(crate) fn read_voxels(
    reader: &mut impl Read,
    n_voxels: usize,
    disk: DiskType,
    order: ByteOrder,
    proven_available: bool,
    ctx: &Ctx<'_>,
) -> Result<VoxelData, FormatError> {
    let want_bytes = data_bytes(n_voxels, disk);
    let mut limited = reader.take(want_bytes);
    if disk == DiskType::U8 {
        let out = read_u8(&mut limited, n_voxels, proven_available, ctx)?;
        return Ok(VoxelData::U8(out));
    }
    let mut out = if disk.voxel_type() == VoxelType::U16 {
        VoxelData::U16(Vec::new())
    } else {
        VoxelData::F32(Vec::new())
    };
    if proven_available {
        reserve(&mut out, n_voxels, ctx)?;
    }
    let size = disk.size_bytes();
    let mut chunk = vec![0u8; CHUNK_ELEMENTS.min(n_voxels) * size];
    let mut got_bytes: u64 = 0;
    while got_bytes < want_bytes {
        let n = fill(&mut limited, &mut chunk).map_err(|e| ctx.read_error(e))?;
        got_bytes += n as u64;
        let whole = n / size * size;
        if !proven_available {
            grow(&mut out, n_voxels, whole / size, ctx)?;
        }
        decode_into(&mut out, &chunk[..whole], disk, order);
        if n < chunk.len() {
            break;
        }
    }
    if got_bytes < want_bytes {
        return Err(ctx.truncated(want_bytes, got_bytes));
    }
    Ok(out)
}

/// Reads `n` bytes straight into the output buffer.
fn read_u8(
    reader: &mut impl Read,
    n: usize,
    proven_available: bool,
    ctx: &Ctx<'_>,
) -> Result<Vec<u8>, FormatError> {
    let mut out: Vec<u8> = Vec::new();
    let mut filled = 0usize;
    while filled < n {
        if filled == out.len() {
            let step = if proven_available {
                n - filled
            } else {
                (n - filled).min(filled.max(1 << 20))
            };
            out.try_reserve_exact(step)
                .map_err(|_| FormatError::Alloc {
                    path: ctx.path(),
                    bytes: n as u64,
                })?;
            out.resize(filled + step, 0);
        }
        let got = fill(reader, &mut out[filled..]).map_err(|e| ctx.read_error(e))?;
        if got == 0 {
            break;
        }
        filled += got;
    }
    if filled < n {
        return Err(ctx.truncated(n as u64, filled as u64));
    }
    Ok(out)
}

/// Reserves room for all `n` voxels at once.
fn reserve(out: &mut VoxelData, n: usize, ctx: &Ctx<'_>) -> Result<(), FormatError> {
    let bytes = (n * out_size(out)) as u64;
    let alloc = |_| FormatError::Alloc {
        path: ctx.path(),
        bytes,
    };
    match out {
        VoxelData::U8(v) => v.try_reserve_exact(n).map_err(alloc),
        VoxelData::U16(v) => v.try_reserve_exact(n).map_err(alloc),
        VoxelData::F32(v) => v.try_reserve_exact(n).map_err(alloc),
    }
}

/// Bytes per voxel of a buffer.
fn out_size(out: &VoxelData) -> usize {
    out.voxel_type().size_bytes()
}

/// Makes room for `more` voxels, doubling the capacity (capped at the total
/// `n`) so growth is amortised but never overshoots what the dims need.
fn grow(out: &mut VoxelData, n: usize, more: usize, ctx: &Ctx<'_>) -> Result<(), FormatError> {
    fn grow_vec<T>(v: &mut Vec<T>, n: usize, more: usize) -> Result<(), ()> {
        let need = v.len() + more;
        if need <= v.capacity() {
            return Ok(());
        }
        let target = need.max(v.capacity() * 2).min(n.max(need));
        v.try_reserve_exact(target - v.len()).map_err(|_| ())
    }
    let bytes = (n * out_size(out)) as u64;
    let result = match out {
        VoxelData::U8(v) => grow_vec(v, n, more),
        VoxelData::U16(v) => grow_vec(v, n, more),
        VoxelData::F32(v) => grow_vec(v, n, more),
    };
    result.map_err(|()| FormatError::Alloc {
        path: ctx.path(),
        bytes,
    })
}

/// Decodes whole elements of `bytes` and appends them to `out`.
fn decode_into(out: &mut VoxelData, bytes: &[u8], disk: DiskType, order: ByteOrder) {
    /// One element as a little-endian array.
    fn le<const N: usize>(c: &[u8], order: ByteOrder) -> [u8; N] {
        let mut a: [u8; N] = c
            .try_into()
            .expect("invariant: chunks_exact yields N-byte chunks");
        if order == ByteOrder::Big {
            a.reverse();
        }
        a
    }
    match (out, disk) {
        (VoxelData::U8(v), DiskType::U8) => v.extend_from_slice(bytes),
        (VoxelData::U16(v), DiskType::U16) => v.extend(
            bytes
                .chunks_exact(2)
                .map(|c| u16::from_le_bytes(le(c, order))),
        ),
        (VoxelData::F32(v), disk) => {
            let it = bytes.chunks_exact(disk.size_bytes());
            match disk {
                DiskType::F32 => v.extend(it.map(|c| f32::from_le_bytes(le(c, order)))),
                DiskType::I8 => v.extend(it.map(|c| f32::from(c[0] as i8))),
                DiskType::U8 => v.extend(it.map(|c| f32::from(c[0]))),
                DiskType::I16 => v.extend(it.map(|c| f32::from(i16::from_le_bytes(le(c, order))))),
                DiskType::U16 => v.extend(it.map(|c| f32::from(u16::from_le_bytes(le(c, order))))),
                DiskType::I32 => v.extend(it.map(|c| i32::from_le_bytes(le(c, order)) as f32)),
                DiskType::U32 => v.extend(it.map(|c| u32::from_le_bytes(le(c, order)) as f32)),
                DiskType::I64 => v.extend(it.map(|c| i64::from_le_bytes(le(c, order)) as f32)),
                DiskType::U64 => v.extend(it.map(|c| u64::from_le_bytes(le(c, order)) as f32)),
                DiskType::F64 => v.extend(it.map(|c| f64::from_le_bytes(le(c, order)) as f32)),
            }
        }
        _ => panic!("invariant: the output buffer has disk.voxel_type()"),
    }
}

/// Writes voxels as little-endian bytes in chunks (no whole-volume copy).
pub(crate) fn write_le(data: &VoxelData, out: &mut impl io::Write) -> io::Result<()> {
    match data {
        VoxelData::U8(v) => out.write_all(v),
        VoxelData::U16(v) => {
            for chunk in v.chunks(CHUNK_ELEMENTS) {
                let bytes: Vec<u8> = chunk.iter().flat_map(|x| x.to_le_bytes()).collect();
                out.write_all(&bytes)?;
            }
            Ok(())
        }
        VoxelData::F32(v) => {
            for chunk in v.chunks(CHUNK_ELEMENTS) {
                let bytes: Vec<u8> = chunk.iter().flat_map(|x| x.to_le_bytes()).collect();
                out.write_all(&bytes)?;
            }
            Ok(())
        }
    }
}

/// Applies `value * slope + inter` to every voxel, giving f32 voxels.
pub(crate) fn scale(data: VoxelData, slope: f64, inter: f64) -> VoxelData {
    let n = data.len();
    VoxelData::F32(
        (0..n)
            .map(|i| (f64::from(data.get_f32(i)) * slope + inter) as f32)
            .collect(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A reader that hands out at most 3 bytes per call, like a slow pipe.
    struct Trickle<'a>(&'a [u8]);

    impl Read for Trickle<'_> {
        fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
            let n = buf.len().min(3).min(self.0.len());
            buf[..n].copy_from_slice(&self.0[..n]);
            self.0 = &self.0[n..];
            Ok(n)
        }
    }

    #[test]
    fn decodes_every_element_type_in_both_orders() {
        let ctx = Ctx::plain("mem");
        let le: Vec<u8> = [1i16, -2, 300]
            .iter()
            .flat_map(|x| x.to_le_bytes())
            .collect();
        let be: Vec<u8> = [1i16, -2, 300]
            .iter()
            .flat_map(|x| x.to_be_bytes())
            .collect();
        for (bytes, order) in [(le, ByteOrder::Little), (be, ByteOrder::Big)] {
            let data =
                read_voxels(&mut Trickle(&bytes), 3, DiskType::I16, order, false, &ctx).unwrap();
            assert_eq!(data, VoxelData::F32(vec![1.0, -2.0, 300.0]));
        }
        let bytes: Vec<u8> = [7u16, 65535].iter().flat_map(|x| x.to_be_bytes()).collect();
        let data = read_voxels(
            &mut &bytes[..],
            2,
            DiskType::U16,
            ByteOrder::Big,
            true,
            &ctx,
        )
        .unwrap();
        assert_eq!(data, VoxelData::U16(vec![7, 65535]));
        let bytes: Vec<u8> = [0.5f64, -4.0]
            .iter()
            .flat_map(|x| x.to_le_bytes())
            .collect();
        let data = read_voxels(
            &mut &bytes[..],
            2,
            DiskType::F64,
            ByteOrder::Little,
            false,
            &ctx,
        )
        .unwrap();
        assert_eq!(data, VoxelData::F32(vec![0.5, -4.0]));
        let data = read_voxels(
            &mut &[255u8, 1][..],
            2,
            DiskType::I8,
            ByteOrder::Big,
            false,
            &ctx,
        )
        .unwrap();
        assert_eq!(data, VoxelData::F32(vec![-1.0, 1.0]));
    }

    #[test]
    fn short_input_is_truncated_and_reads_no_further() {
        let ctx = Ctx::plain("mem.bin");
        let bytes = [0u8; 10];
        let err = read_voxels(
            &mut &bytes[..],
            6,
            DiskType::U16,
            ByteOrder::Little,
            false,
            &ctx,
        )
        .unwrap_err();
        assert_eq!(
            err.to_string(),
            "mem.bin: truncated: the header's dims need 12 bytes of voxel data but only 10 are there"
        );
        let err = read_voxels(
            &mut Trickle(&bytes),
            11,
            DiskType::U8,
            ByteOrder::Little,
            false,
            &ctx,
        )
        .unwrap_err();
        assert!(matches!(
            err,
            FormatError::Truncated {
                want_bytes: 11,
                got_bytes: 10,
                ..
            }
        ));
        // Asking for 4 bytes of a longer stream leaves the rest unread.
        let mut rest = &[1u8, 2, 3, 4, 5, 6][..];
        let data = read_voxels(&mut rest, 4, DiskType::U8, ByteOrder::Little, false, &ctx).unwrap();
        assert_eq!(data, VoxelData::U8(vec![1, 2, 3, 4]));
        assert_eq!(rest, &[5, 6]);
    }

    #[test]
    fn header_dims_are_checked_with_the_file_named() {
        let ctx = Ctx::plain("data/x.nii.gz");
        let err = checked_dims(&ctx, [1_000_000, 1_000_000, 1_000_000]).unwrap_err();
        assert_eq!(
            err.to_string(),
            "data/x.nii.gz: header says 1000000 x 1000000 x 1000000 voxels: an axis is longer than 65536"
        );
        let err = checked_dims(&ctx, [4, -3, 2]).unwrap_err();
        assert_eq!(
            err.to_string(),
            "data/x.nii.gz: header says 4 x -3 x 2 voxels: every axis must be at least 1"
        );
        assert_eq!(checked_dims(&ctx, [4, 3, 2]).unwrap(), UVec3::new(4, 3, 2));
    }
}
