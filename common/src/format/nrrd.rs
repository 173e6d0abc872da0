//! NRRD volumes (`.nrrd` with attached data, `.nhdr` with a detached data
//! file named relative to the header), read by hand: the header is a few
//! text lines, and no crate on crates.io reads NRRD with bounded reads.
//!
//! Invariants:
//! - the header is read line by line with each line bounded (64 KiB) and the
//!   whole header bounded (1 MiB), so a file without newlines costs nothing;
//! - only 3-D scalar volumes load (`dimension: 3`); encodings `raw` and
//!   `gzip` (alias `gz`) are read, others are refused by name;
//! - `uchar`/`uint8`, `ushort`/`uint16` and `float` keep their type; every
//!   other scalar type becomes f32;
//! - `line skip` applies to the data file before decompression and `byte
//!   skip` after it (`-1`, "data at the end", only for raw data of known
//!   length); a gzip stream is decompressed only as far as the dims (plus a
//!   byte skip of at most 64 MiB) need;
//! - spacing is the norm of each `space directions` vector, else the
//!   absolute `spacings` value, else 1; a zero or NaN value gives 1 with a
//!   warning.

use std::io::{BufRead, BufReader, Read};
use std::path::Path;

use glam::Vec3;

use super::FormatError;
use super::decode::{
    ByteOrder, Ctx, DiskType, check_gzip_tail, checked_dims, data_bytes, read_voxels, skip,
    skip_line,
};
use crate::volume::{Volume, voxel_count};

/// Longest header line accepted.
const MAX_LINE_BYTES: u64 = 64 << 10;

/// Longest header accepted.
const MAX_HEADER_BYTES: u64 = 1 << 20;

/// Largest `byte skip` inside a gzip stream (each skipped byte must be
/// decompressed).
const MAX_GZIP_BYTE_SKIP: i64 = 64 << 20;

/// The format's name in errors.
const FORMAT: &str = "a NRRD file";

/// The types the reader accepts, for errors.
const SUPPORTED: &str = "uchar, ushort, float (kept); signed char, short, int, uint, longlong, ulonglong, double (read as f32)";

/// Decodes a NRRD file with attached data. `len` is the input's length when
/// known. A header naming a detached `data file` is refused here: read it by
/// path through [`super::read_volume`], which opens the data file.
pub fn decode_nrrd(
    mut reader: impl BufRead,
    name: &str,
    len: Option<u64>,
) -> Result<Volume, FormatError> {
    let ctx = Ctx::plain(name);
    let (header, header_bytes) = parse_header(&mut reader, &ctx)?;
    if let Some(file) = &header.data_file {
        return Err(ctx.unsupported(format!(
            "detached data file {file:?} when decoding from memory; read the header by path"
        )));
    }
    read_data(
        &header,
        &mut reader,
        &ctx,
        len.map(|l| l.saturating_sub(header_bytes)),
    )
}

/// Reads a `.nrrd` or `.nhdr` file and, when it names one, its data file.
pub(crate) fn read_nrrd(path: &Path) -> Result<Volume, FormatError> {
    let name = path.display().to_string();
    let ctx = Ctx::plain(&name);
    let (file, len) = super::open(path)?;
    let mut reader = BufReader::new(file);
    let (header, header_bytes) = parse_header(&mut reader, &ctx)?;
    match &header.data_file {
        None => read_data(
            &header,
            &mut reader,
            &ctx,
            Some(len.saturating_sub(header_bytes)),
        ),
        Some(data_file) => {
            let data_path = path.parent().unwrap_or(Path::new("")).join(data_file);
            let data_name = data_path.display().to_string();
            let (data, data_len) = super::open(&data_path)?;
            if data_len == 0 {
                return Err(FormatError::Empty { path: data_name });
            }
            read_data(
                &header,
                &mut BufReader::new(data),
                &Ctx::plain(&data_name),
                Some(data_len),
            )
        }
    }
}

/// The header fields the reader uses.
#[derive(Debug)]
struct Header {
    disk: DiskType,
    sizes: [i64; 3],
    gzip: bool,
    order: Option<ByteOrder>,
    spacing: Vec3,
    data_file: Option<String>,
    line_skip: u64,
    byte_skip: i64,
}

/// Parses the header through its closing blank line (or the end of a
/// detached header); returns it with the bytes it took.
fn parse_header(reader: &mut impl BufRead, ctx: &Ctx<'_>) -> Result<(Header, u64), FormatError> {
    let mut consumed = 0u64;
    let Some(magic) = read_line(reader, ctx, &mut consumed, 1)? else {
        return Err(FormatError::Empty { path: ctx.path() });
    };
    let version = magic
        .strip_prefix("NRRD000")
        .and_then(|v| v.parse::<u8>().ok());
    if version.is_none() {
        let shown: String = magic.chars().take(16).collect();
        return Err(ctx.not_format(
            FORMAT,
            format!("the first line is {shown:?}, not the NRRD000N magic"),
        ));
    }

    let mut fields = Fields::default();
    let mut line_no = 1;
    loop {
        line_no += 1;
        let Some(line) = read_line(reader, ctx, &mut consumed, line_no)? else {
            break;
        };
        if line.is_empty() {
            break;
        }
        if line.starts_with('#') {
            continue;
        }
        let kv = line.find(":=");
        let field = line.find(": ");
        match (kv, field) {
            (Some(k), f) if f.is_none_or(|f| k < f) => continue,
            (_, Some(f)) => {
                let key = line[..f].trim().to_ascii_lowercase();
                fields.set(&key, line[f + 2..].trim(), ctx)?;
            }
            _ => {
                return Err(ctx.header(format!(
                    "line {line_no} {line:?} is neither \"field: value\" nor \"key:=value\""
                )));
            }
        }
    }
    Ok((fields.finish(ctx)?, consumed))
}

/// Reads one header line without its line ending; `None` at end of input.
fn read_line(
    reader: &mut impl BufRead,
    ctx: &Ctx<'_>,
    consumed: &mut u64,
    line_no: usize,
) -> Result<Option<String>, FormatError> {
    let mut buf = Vec::new();
    let n = reader
        .take(MAX_LINE_BYTES + 1)
        .read_until(b'\n', &mut buf)
        .map_err(|e| ctx.read_error(e))?;
    if n == 0 {
        return Ok(None);
    }
    *consumed += n as u64;
    if buf.last() != Some(&b'\n') && n as u64 > MAX_LINE_BYTES {
        return Err(if line_no == 1 {
            ctx.not_format(FORMAT, "the first line is not the NRRD000N magic")
        } else {
            ctx.header(format!(
                "line {line_no} is longer than {MAX_LINE_BYTES} bytes"
            ))
        });
    }
    if *consumed > MAX_HEADER_BYTES {
        return Err(ctx.header(format!(
            "the header is longer than {MAX_HEADER_BYTES} bytes"
        )));
    }
    while matches!(buf.last(), Some(b'\n' | b'\r')) {
        buf.pop();
    }
    match String::from_utf8(buf) {
        Ok(line) => Ok(Some(line)),
        Err(_) if line_no == 1 => Err(ctx.not_format(FORMAT, "the first line is not text")),
        Err(_) => Err(ctx.header(format!("line {line_no} is not text"))),
    }
}

/// Header fields as they are seen, before validation.
#[derive(Default)]
struct Fields {
    type_name: Option<String>,
    dimension: Option<String>,
    sizes: Option<String>,
    encoding: Option<String>,
    endian: Option<String>,
    spacings: Option<String>,
    directions: Option<String>,
    data_file: Option<String>,
    line_skip: Option<String>,
    byte_skip: Option<String>,
}

impl Fields {
    /// Records one field; unknown fields are ignored.
    fn set(&mut self, key: &str, value: &str, ctx: &Ctx<'_>) -> Result<(), FormatError> {
        let slot = match key {
            "type" => &mut self.type_name,
            "dimension" => &mut self.dimension,
            "sizes" => &mut self.sizes,
            "encoding" => &mut self.encoding,
            "endian" => &mut self.endian,
            "spacings" => &mut self.spacings,
            "space directions" => &mut self.directions,
            "data file" | "datafile" => &mut self.data_file,
            "line skip" | "lineskip" => &mut self.line_skip,
            "byte skip" | "byteskip" => &mut self.byte_skip,
            _ => return Ok(()),
        };
        if slot.is_some() {
            return Err(ctx.header(format!("the field {key:?} appears twice")));
        }
        *slot = Some(value.to_string());
        Ok(())
    }

    /// Validates the fields into a [`Header`].
    fn finish(self, ctx: &Ctx<'_>) -> Result<Header, FormatError> {
        let required =
            |v: Option<String>, key: &str| v.ok_or_else(|| ctx.header(format!("no {key:?} field")));
        let type_name = required(self.type_name, "type")?;
        let disk = parse_type(&type_name).ok_or_else(|| FormatError::UnsupportedType {
            path: ctx.path(),
            name: format!("{type_name:?}"),
            supported: SUPPORTED,
        })?;
        let dimension = required(self.dimension, "dimension")?;
        match dimension.parse::<i64>() {
            Ok(3) => {}
            Ok(d) => {
                return Err(
                    ctx.unsupported(format!("dimension {d}; only 3-D scalar volumes are read"))
                );
            }
            Err(_) => return Err(ctx.header(format!("dimension {dimension:?} is not a number"))),
        }
        let sizes_text = required(self.sizes, "sizes")?;
        let sizes: Vec<i64> = sizes_text
            .split_whitespace()
            .map(|s| s.parse::<i64>())
            .collect::<Result<_, _>>()
            .map_err(|_| ctx.header(format!("sizes {sizes_text:?} are not integers")))?;
        let sizes: [i64; 3] = sizes
            .try_into()
            .map_err(|_| ctx.header(format!("sizes {sizes_text:?} are not 3 numbers")))?;

        let encoding = required(self.encoding, "encoding")?;
        let gzip = match encoding.to_ascii_lowercase().as_str() {
            "raw" => false,
            "gzip" | "gz" => true,
            other => {
                return Err(ctx.unsupported(format!(
                    "encoding {other:?}; the encodings raw and gzip are read"
                )));
            }
        };
        let order = match self
            .endian
            .as_deref()
            .map(str::to_ascii_lowercase)
            .as_deref()
        {
            None => None,
            Some("little") => Some(ByteOrder::Little),
            Some("big") => Some(ByteOrder::Big),
            Some(other) => {
                return Err(ctx.header(format!("endian {other:?} is neither little nor big")));
            }
        };
        if order.is_none() && disk.size_bytes() > 1 {
            return Err(ctx.header(format!(
                "no \"endian\" field, which type {type_name:?} needs"
            )));
        }

        let spacing = match (&self.directions, &self.spacings) {
            (Some(dirs), _) => parse_directions(dirs, ctx)?,
            (None, Some(sp)) => parse_spacings(sp, ctx)?,
            (None, None) => [1.0; 3],
        };
        let spacing = spacing.map(|s| {
            if s.is_finite() && s > 0.0 {
                s
            } else {
                tracing::warn!(file = ctx.name, spacing = s, "unset NRRD spacing: using 1");
                1.0
            }
        });

        let data_file = match self.data_file {
            Some(f)
                if f.starts_with("LIST") || f.contains('%') || f.split_whitespace().count() > 1 =>
            {
                return Err(
                    ctx.unsupported(format!("data file {f:?}: only a single data file is read"))
                );
            }
            other => other,
        };
        let line_skip = match self.line_skip {
            None => 0,
            Some(v) => v
                .parse::<u64>()
                .map_err(|_| ctx.header(format!("line skip {v:?} is not a count")))?,
        };
        let byte_skip = match self.byte_skip {
            None => 0,
            Some(v) => match v.parse::<i64>() {
                Ok(b) if b >= -1 => b,
                _ => return Err(ctx.header(format!("byte skip {v:?} is not -1 or a count"))),
            },
        };
        if gzip && byte_skip > MAX_GZIP_BYTE_SKIP {
            return Err(ctx.header(format!(
                "byte skip {byte_skip} inside a gzip stream is more than {MAX_GZIP_BYTE_SKIP}"
            )));
        }
        if gzip && byte_skip == -1 {
            return Err(ctx.unsupported("byte skip -1 with gzip encoding"));
        }
        Ok(Header {
            disk,
            sizes,
            gzip,
            order,
            spacing: Vec3::from_array(spacing),
            data_file,
            line_skip,
            byte_skip,
        })
    }
}

/// The element type for a NRRD type name (every spelling the spec lists).
fn parse_type(name: &str) -> Option<DiskType> {
    let words: Vec<&str> = name.split_whitespace().collect();
    Some(match words.join(" ").as_str() {
        "uchar" | "unsigned char" | "uint8" | "uint8_t" => DiskType::U8,
        "signed char" | "int8" | "int8_t" => DiskType::I8,
        "ushort" | "unsigned short" | "unsigned short int" | "uint16" | "uint16_t" => DiskType::U16,
        "short" | "short int" | "signed short" | "signed short int" | "int16" | "int16_t" => {
            DiskType::I16
        }
        "uint" | "unsigned int" | "uint32" | "uint32_t" => DiskType::U32,
        "int" | "signed int" | "int32" | "int32_t" => DiskType::I32,
        "ulonglong" | "unsigned long long" | "unsigned long long int" | "uint64" | "uint64_t" => {
            DiskType::U64
        }
        "longlong"
        | "long long"
        | "long long int"
        | "signed long long"
        | "signed long long int"
        | "int64"
        | "int64_t" => DiskType::I64,
        "float" => DiskType::F32,
        "double" => DiskType::F64,
        _ => return None,
    })
}

/// `spacings: 1 1 2.5` (absolute values; `nan` stays NaN and becomes 1).
fn parse_spacings(text: &str, ctx: &Ctx<'_>) -> Result<[f32; 3], FormatError> {
    let bad = || ctx.header(format!("spacings {text:?} are not 3 numbers"));
    let values: Vec<f32> = text
        .split_whitespace()
        .map(|s| s.parse::<f32>().map(f32::abs))
        .collect::<Result<_, _>>()
        .map_err(|_| bad())?;
    values.try_into().map_err(|_| bad())
}

/// `space directions: (1,0,0) (0,1,0) (0,0,2.5)`: the vector norms.
fn parse_directions(text: &str, ctx: &Ctx<'_>) -> Result<[f32; 3], FormatError> {
    let bad = |why: &str| ctx.header(format!("space directions {text:?}: {why}"));
    let mut norms = Vec::new();
    let mut rest = text.trim();
    while !rest.is_empty() {
        if rest.starts_with("none") {
            return Err(bad("every axis of a 3-D scalar volume must be spatial"));
        }
        let Some(body) = rest.strip_prefix('(') else {
            return Err(bad("expected a vector like (1,0,0)"));
        };
        let Some(end) = body.find(')') else {
            return Err(bad("a vector has no closing parenthesis"));
        };
        let parts: Vec<f64> = body[..end]
            .split(',')
            .map(|c| c.trim().parse::<f64>())
            .collect::<Result<_, _>>()
            .map_err(|_| bad("a vector component is not a number"))?;
        norms.push(parts.iter().map(|c| c * c).sum::<f64>().sqrt() as f32);
        rest = body[end + 1..].trim_start();
    }
    norms.try_into().map_err(|_| bad("there must be 3 vectors"))
}

/// Reads the voxels that follow the header (or fill the data file). `len`
/// is the bytes left in the input when known.
fn read_data(
    header: &Header,
    reader: &mut impl BufRead,
    ctx: &Ctx<'_>,
    len: Option<u64>,
) -> Result<Volume, FormatError> {
    let dims = checked_dims(ctx, header.sizes)?;
    let n = voxel_count(dims);
    let disk = header.disk;
    let want_bytes = data_bytes(n, disk);
    let order = header.order.unwrap_or(ByteOrder::Little);

    let mut left = len;
    for _ in 0..header.line_skip {
        match skip_line(reader, ctx)? {
            Some(n) => left = left.map(|l| l.saturating_sub(n)),
            None => return Err(ctx.truncated(want_bytes, 0)),
        }
    }
    let voxels = if header.gzip {
        // One gzip member: whatever follows it in the file is not data.
        let mut gz = flate2::bufread::GzDecoder::new(reader);
        let ctx = ctx.gzipped();
        // byte_skip is 0..=MAX_GZIP_BYTE_SKIP here (checked in `finish`).
        let byte_skip = header.byte_skip.max(0) as u64;
        if skip(&mut gz, byte_skip, &ctx)? < byte_skip {
            return Err(ctx.truncated(want_bytes, 0));
        }
        let voxels = read_voxels(&mut gz, n, disk, order, false, &ctx)?;
        check_gzip_tail(&mut gz, &ctx)?;
        voxels
    } else {
        let byte_skip = match (header.byte_skip, left) {
            (-1, Some(l)) if l >= want_bytes => l - want_bytes,
            (-1, Some(l)) => return Err(ctx.truncated(want_bytes, l)),
            (-1, None) => {
                return Err(ctx.unsupported("byte skip -1 on a stream of unknown length"));
            }
            (b, _) => b as u64,
        };
        if let Some(l) = left
            && l < byte_skip.saturating_add(want_bytes)
        {
            return Err(ctx.truncated(want_bytes, l.saturating_sub(byte_skip)));
        }
        if skip(reader, byte_skip, ctx)? < byte_skip {
            return Err(ctx.truncated(want_bytes, 0));
        }
        read_voxels(reader, n, disk, order, left.is_some(), ctx)?
    };
    Volume::new(dims, header.spacing, voxels).map_err(|e| ctx.voxels(e))
}

#[cfg(test)]
mod tests {
    use expect_test::{Expect, expect};
    use glam::UVec3;

    use super::super::read_volume;
    use super::super::test_util::{gzip, summary, temp_dir};
    use super::*;
    use crate::volume::{VoxelData, VoxelType};

    /// A NRRD header for `vol` (no closing blank line).
    fn header_for(vol: &Volume, encoding: &str, order: ByteOrder) -> String {
        let d = vol.dims();
        let s = vol.spacing();
        let ty = match vol.voxel_type() {
            VoxelType::U8 => "uchar",
            VoxelType::U16 => "ushort",
            VoxelType::F32 => "float",
        };
        let endian = if order == ByteOrder::Big {
            "big"
        } else {
            "little"
        };
        format!(
            "NRRD0004\n# written by a test\ntype: {ty}\ndimension: 3\nsizes: {} {} {}\n\
             space: right-anterior-superior\nspace directions: ({},0,0) (0,{},0) (0,0,{})\n\
             endian: {endian}\nencoding: {encoding}\nsoftware:=paravol test: yes\n",
            d.x, d.y, d.z, s.x, s.y, s.z
        )
    }

    /// The voxels of `vol` in `order`.
    fn voxel_bytes(vol: &Volume, order: ByteOrder) -> Vec<u8> {
        match (vol.data(), order) {
            (VoxelData::U16(v), ByteOrder::Big) => v.iter().flat_map(|x| x.to_be_bytes()).collect(),
            (VoxelData::F32(v), ByteOrder::Big) => v.iter().flat_map(|x| x.to_be_bytes()).collect(),
            (data, _) => data.to_le_bytes(),
        }
    }

    /// An attached NRRD file for `vol`.
    fn encode(vol: &Volume, gzipped: bool, order: ByteOrder) -> Vec<u8> {
        let mut bytes = header_for(vol, if gzipped { "gzip" } else { "raw" }, order).into_bytes();
        bytes.push(b'\n');
        let data = voxel_bytes(vol, order);
        bytes.extend(if gzipped { gzip(&data) } else { data });
        bytes
    }

    /// Decodes from memory, with or without the length (the same outcome
    /// is required), and checks the summary.
    fn check(bytes: &[u8], expect: Expect) {
        let known = summary(decode_nrrd(bytes, "v.nrrd", Some(bytes.len() as u64)));
        let streamed = summary(decode_nrrd(bytes, "v.nrrd", None));
        assert_eq!(known, streamed);
        expect.assert_eq(&known);
    }

    /// A minimal attached file: `fields` after the magic, then the data.
    fn file(fields: &str, data: &[u8]) -> Vec<u8> {
        let mut bytes = format!("NRRD0005\n{fields}\n\n").into_bytes();
        bytes.extend_from_slice(data);
        bytes
    }

    fn sample_volumes() -> Vec<Volume> {
        let dims = UVec3::new(3, 2, 2);
        let spacing = Vec3::new(0.25, 1.0, 3.0);
        [
            VoxelData::U8((0..12).map(|i| 255 - i).collect()),
            VoxelData::U16((0..12).map(|i| i * 4097).collect()),
            VoxelData::F32((0..12).map(|i| (i as f32).sqrt() - 1.0).collect()),
        ]
        .into_iter()
        .map(|data| Volume::new(dims, spacing, data).unwrap())
        .collect()
    }

    #[test]
    fn round_trips_kept_types_raw_and_gzip_in_both_orders() {
        for vol in sample_volumes() {
            for gzipped in [false, true] {
                for order in [ByteOrder::Little, ByteOrder::Big] {
                    let bytes = encode(&vol, gzipped, order);
                    let back = decode_nrrd(&bytes[..], "v.nrrd", None).unwrap();
                    assert_eq!(back, vol, "gzip {gzipped} {order:?}");
                }
            }
        }
    }

    #[test]
    fn reads_attached_and_detached_files() {
        let dir = temp_dir("nrrd");
        let vol = &sample_volumes()[2];
        std::fs::write(dir.join("a.nrrd"), encode(vol, true, ByteOrder::Big)).unwrap();
        assert_eq!(&read_volume(&dir.join("a.nrrd")).unwrap(), vol);

        std::fs::create_dir_all(dir.join("data")).unwrap();
        let data = voxel_bytes(vol, ByteOrder::Little);
        std::fs::write(dir.join("data/d.raw"), &data).unwrap();
        let header = header_for(vol, "raw", ByteOrder::Little) + "data file: data/d.raw\n";
        std::fs::write(dir.join("d.nhdr"), &header).unwrap();
        assert_eq!(&read_volume(&dir.join("d.nhdr")).unwrap(), vol);

        std::fs::write(dir.join("data/g.raw.gz"), gzip(&data)).unwrap();
        let header = header_for(vol, "gz", ByteOrder::Little) + "datafile: ./data/g.raw.gz\n";
        std::fs::write(dir.join("g.nhdr"), &header).unwrap();
        assert_eq!(&read_volume(&dir.join("g.nhdr")).unwrap(), vol);

        // A truncated detached data file is named in the error.
        std::fs::write(dir.join("data/d.raw"), &data[..data.len() - 2]).unwrap();
        let err = read_volume(&dir.join("d.nhdr")).unwrap_err();
        let data_path = dir.join("data").join("d.raw");
        assert_eq!(
            err.to_string(),
            format!(
                "{}: truncated: the header's dims need 48 bytes of voxel data but only 46 are there",
                dir.join("data/d.raw").display()
            ),
            "{}",
            data_path.display()
        );
        // So is a missing one; decoding a detached header from memory is refused.
        std::fs::remove_file(dir.join("data/d.raw")).unwrap();
        let err = read_volume(&dir.join("d.nhdr")).unwrap_err();
        assert!(err.to_string().contains("d.raw"), "{err}");
        let err = decode_nrrd(header.as_bytes(), "g.nhdr", None).unwrap_err();
        expect![[r#"g.nhdr: unsupported detached data file "./data/g.raw.gz" when decoding from memory; read the header by path"#]]
        .assert_eq(&err.to_string());
    }

    #[test]
    fn converts_other_types_and_honours_skips_and_spacings() {
        check(
            &file(
                "type: short\ndimension: 3\nsizes: 2 1 1\nendian: big\nencoding: raw\nspacings: -2 nan 0.5",
                &[0xff, 0xfe, 0x00, 0x09],
            ),
            expect!["2 x 1 x 1 f32 spacing 2 1 0.5 voxels [-2, 9]"],
        );
        check(
            &file(
                "type: signed char\ndimension: 3\nsizes: 1 1 2\nencoding: raw\nbyte skip: 3",
                &[9, 9, 9, 0x80, 0x7f],
            ),
            expect!["1 x 1 x 2 f32 spacing 1 1 1 voxels [-128, 127]"],
        );
        check(
            &file(
                "type: double\ndimension: 3\nsizes: 1 1 1\nendian: little\nencoding: raw\nline skip: 2",
                &[b"skip me\nand me\n".as_slice(), &2.5f64.to_le_bytes()].concat(),
            ),
            expect!["1 x 1 x 1 f32 spacing 1 1 1 voxels [2.5]"],
        );
        check(
            &file(
                "type: uint8\ndimension: 3\nsizes: 2 1 1\nencoding: gzip\nbyte skip: 2\n\
                 space directions: (0, 3, 4) (1,0,0) (0,0,0.5)",
                &gzip(&[1, 1, 7, 8]),
            ),
            expect!["2 x 1 x 1 u8 spacing 5 1 0.5 voxels [7, 8]"],
        );
        // byte skip -1: the data is the last bytes of the file.
        let bytes = file(
            "type: uchar\ndimension: 3\nsizes: 2 1 1\nencoding: raw\nbyte skip: -1",
            &[5, 5, 5, 1, 2],
        );
        let vol = decode_nrrd(&bytes[..], "v.nrrd", Some(bytes.len() as u64)).unwrap();
        assert_eq!(vol.data(), &VoxelData::U8(vec![1, 2]));
        let err = decode_nrrd(&bytes[..], "v.nrrd", None).unwrap_err();
        expect![[r#"v.nrrd: unsupported byte skip -1 on a stream of unknown length"#]]
            .assert_eq(&err.to_string());
    }

    #[test]
    fn malformed_headers_give_clear_errors() {
        check(&[], expect![[r#"error: v.nrrd: the file is empty"#]]);
        check(
            b"\x89PNG\r\n\x1a\n....",
            expect![[r#"error: v.nrrd: not a NRRD file: the first line is not text"#]],
        );
        check(
            b"P5 2 2 255\n",
            expect![[
                r#"error: v.nrrd: not a NRRD file: the first line is "P5 2 2 255", not the NRRD000N magic"#
            ]],
        );
        check(
            &vec![b'N'; 200_000],
            expect![[
                r#"error: v.nrrd: not a NRRD file: the first line is not the NRRD000N magic"#
            ]],
        );
        let base = "dimension: 3\nsizes: 2 2 2\nencoding: raw";
        check(
            &file(&format!("type: block\n{base}"), &[0; 8]),
            expect![[
                r#"error: v.nrrd: unsupported voxel type "block" (supported: uchar, ushort, float (kept); signed char, short, int, uint, longlong, ulonglong, double (read as f32))"#
            ]],
        );
        check(
            &file(&format!("type: complex\n{base}"), &[0; 8]),
            expect![[
                r#"error: v.nrrd: unsupported voxel type "complex" (supported: uchar, ushort, float (kept); signed char, short, int, uint, longlong, ulonglong, double (read as f32))"#
            ]],
        );
        check(
            &file(base, &[0; 8]),
            expect![[r#"error: v.nrrd: bad header: no "type" field"#]],
        );
        check(
            &file(
                "type: uchar\ndimension: 4\nsizes: 2 2 2 2\nencoding: raw",
                &[0; 16],
            ),
            expect!["error: v.nrrd: unsupported dimension 4; only 3-D scalar volumes are read"],
        );
        check(
            &file(
                "type: uchar\ndimension: 3\nsizes: 2 2\nencoding: raw",
                &[0; 16],
            ),
            expect![[r#"error: v.nrrd: bad header: sizes "2 2" are not 3 numbers"#]],
        );
        check(
            &file(
                "type: uchar\ndimension: 3\nsizes: 2 2 2\nencoding: bzip2",
                &[0; 8],
            ),
            expect![[
                r#"error: v.nrrd: unsupported encoding "bzip2"; the encodings raw and gzip are read"#
            ]],
        );
        check(
            &file(
                "type: float\ndimension: 3\nsizes: 2 2 2\nencoding: raw",
                &[0; 32],
            ),
            expect![[r#"error: v.nrrd: bad header: no "endian" field, which type "float" needs"#]],
        );
        check(
            &file(&format!("type: uchar\n{base}\ntype: uchar"), &[0; 8]),
            expect![[r#"error: v.nrrd: bad header: the field "type" appears twice"#]],
        );
        check(
            &file(
                &format!("type: uchar\n{base}\nthis line has no separator"),
                &[0; 8],
            ),
            expect![[
                r#"error: v.nrrd: bad header: line 6 "this line has no separator" is neither "field: value" nor "key:=value""#
            ]],
        );
        check(
            &file(
                &format!("type: uchar\n{base}\nspace directions: (1,0,0) none (0,0,1)"),
                &[0; 8],
            ),
            expect![[
                r#"error: v.nrrd: bad header: space directions "(1,0,0) none (0,0,1)": every axis of a 3-D scalar volume must be spatial"#
            ]],
        );
        check(
            &file(&format!("type: uchar\n{base}\nbyte skip: -7"), &[0; 8]),
            expect![[r#"error: v.nrrd: bad header: byte skip "-7" is not -1 or a count"#]],
        );
        check(
            &file(&format!("type: uchar\n{base}\ndata file: LIST"), &[0; 8]),
            expect![[
                r#"error: v.nrrd: unsupported data file "LIST": only a single data file is read"#
            ]],
        );
    }

    #[test]
    fn bad_dims_fail_before_allocating() {
        let fields =
            |sizes: &str| format!("type: uchar\ndimension: 3\nsizes: {sizes}\nencoding: raw");
        check(
            &file(&fields("1000000 1000000 1000000"), &[0; 8]),
            expect![
                "error: v.nrrd: header says 1000000 x 1000000 x 1000000 voxels: an axis is longer than 65536"
            ],
        );
        check(
            &file(&fields("2 -2 2"), &[0; 8]),
            expect!["error: v.nrrd: header says 2 x -2 x 2 voxels: every axis must be at least 1"],
        );
        check(
            &file(&fields("2 0 2"), &[0; 8]),
            expect!["error: v.nrrd: header says 2 x 0 x 2 voxels: every axis must be at least 1"],
        );
        check(
            &file(&fields("65536 65536 16"), &[0; 8]),
            expect![
                "error: v.nrrd: truncated: the header's dims need 68719476736 bytes of voxel data but only 8 are there"
            ],
        );
    }

    #[test]
    fn truncated_data_is_caught_raw_and_gzip() {
        let fields = "type: ushort\ndimension: 3\nsizes: 2 2 2\nendian: little\nencoding";
        check(
            &file(&format!("{fields}: raw"), &[0; 15]),
            expect![
                "error: v.nrrd: truncated: the header's dims need 16 bytes of voxel data but only 15 are there"
            ],
        );
        check(
            &file(&format!("{fields}: gzip"), &gzip(&[0; 15])),
            expect![
                "error: v.nrrd: truncated: the header's dims need 16 bytes of voxel data but only 15 are there"
            ],
        );
        // A header that ends before its blank line has no data at all.
        check(
            format!("NRRD0004\n{fields}: raw\n").as_bytes(),
            expect![[
                r#"error: v.nrrd: truncated: the header's dims need 16 bytes of voxel data but only 0 are there"#
            ]],
        );
    }

    #[test]
    fn non_finite_voxels_name_the_file_and_the_voxel() {
        let data: Vec<u8> = [1.0f32, 2.0, 3.0, f32::INFINITY]
            .iter()
            .flat_map(|x| x.to_be_bytes())
            .collect();
        check(
            &file(
                "type: float\ndimension: 3\nsizes: 1 2 2\nendian: big\nencoding: gzip",
                &gzip(&data),
            ),
            expect![
                "error: v.nrrd: voxel 3 (x 0, y 1, z 1) is inf: NaN and infinite voxels are rejected"
            ],
        );
    }

    #[test]
    fn a_gzip_bomb_is_decompressed_only_as_far_as_the_dims_need() {
        let mut data = vec![4u8, 3, 2, 1];
        data.resize(64 << 20, 0);
        let bomb = gzip(&data);
        let bytes = file(
            "type: uchar\ndimension: 3\nsizes: 2 2 1\nencoding: gzip",
            &bomb,
        );
        let mut reader = BufReader::with_capacity(4096, &bytes[..]);
        let vol = decode_nrrd(&mut reader, "bomb.nrrd", None).unwrap();
        assert_eq!(vol.data(), &VoxelData::U8(vec![4, 3, 2, 1]));
        let left = reader.fill_buf().unwrap().len() + reader.get_ref().len();
        assert!(
            bytes.len() - left <= 8192,
            "pulled {} bytes",
            bytes.len() - left
        );
    }

    #[test]
    fn a_corrupt_gzip_stream_is_rejected() {
        let fields = "type: uchar\ndimension: 3\nsizes: 64 64 64\nencoding: gzip";
        let mut gz = gzip(&vec![9u8; 64 * 64 * 64]);
        let mid = gz.len() / 2;
        for b in &mut gz[mid..] {
            *b = b.wrapping_mul(31).wrapping_add(17);
        }
        let err = decode_nrrd(&file(fields, &gz)[..], "g.nrrd", None).unwrap_err();
        assert!(
            matches!(
                err,
                FormatError::Corrupt { .. } | FormatError::Truncated { .. }
            ),
            "{err}"
        );
        assert!(err.to_string().starts_with("g.nrrd: "), "{err}");
        check(
            &file(
                "type: uchar\ndimension: 3\nsizes: 2 2 2\nencoding: gzip",
                b"\x1f\x8bnot deflate at all",
            ),
            expect![[r#"error: v.nrrd: corrupt gzip stream: invalid gzip header"#]],
        );
    }

    #[test]
    fn every_prefix_and_byte_mutation_fails_cleanly() {
        let vol = &sample_volumes()[1];
        for gzipped in [false, true] {
            let bytes = encode(vol, gzipped, ByteOrder::Big);
            for cut in 0..bytes.len() {
                let prefix = &bytes[..cut];
                assert!(
                    decode_nrrd(prefix, "v.nrrd", Some(cut as u64)).is_err(),
                    "cut {cut}"
                );
                assert!(decode_nrrd(prefix, "v.nrrd", None).is_err(), "cut {cut}");
            }
            for i in 0..bytes.len() {
                for value in [b'0', b'9', b'-', b'\n', b' ', 0xff] {
                    let mut mutated = bytes.clone();
                    mutated[i] = value;
                    let _ = decode_nrrd(&mutated[..], "v.nrrd", Some(mutated.len() as u64));
                    let _ = decode_nrrd(&mutated[..], "v.nrrd", None);
                }
            }
        }
    }
}
