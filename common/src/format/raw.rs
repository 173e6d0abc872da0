//! Headerless raw voxels with a JSON sidecar, the form the shared sample data
//! uses: `NAME.raw` holds the voxels (little-endian unless the sidecar says
//! `"endian": "big"`, x fastest, no header) and `NAME.json` holds
//! `{"dims": [x, y, z], "dtype": "u8", "spacing": [sx, sy, sz]}` plus any
//! other fields, which are ignored.
//!
//! Invariants:
//! - the raw file's size must equal exactly what the sidecar's dims and
//!   dtype need; it is checked before anything is allocated;
//! - a `sha256` field in the sidecar, when present, must match the decoded
//!   voxels (the hash [`Volume::sha256_hex`] computes), so a swapped or
//!   damaged raw file is caught;
//! - [`write_raw`] writes a sidecar that this reader reads back to the same
//!   volume, bit for bit.

use std::fs::File;
use std::io::{BufReader, BufWriter, Read, Write};
use std::path::{Path, PathBuf};

use glam::Vec3;
use serde::Deserialize;

use super::FormatError;
use super::decode::{ByteOrder, Ctx, DiskType, checked_dims, data_bytes, read_voxels, write_le};
use crate::volume::{Volume, VolumeError, voxel_count};

/// The (raw, sidecar) pair for a path naming either one: the other has the
/// same stem with the extension `.json` or `.raw`.
pub fn sidecar_path_pair(path: &Path) -> (PathBuf, PathBuf) {
    let is_json = path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("json"));
    if is_json {
        (path.with_extension("raw"), path.to_path_buf())
    } else {
        (path.to_path_buf(), path.with_extension("json"))
    }
}

/// Decodes a raw volume from its sidecar's bytes and a reader over the raw
/// voxels. `data_len` is the raw file's length when known; without it the
/// reader is read to its end to check that it holds no more than the dims
/// need (raw data is never compressed, so this costs no memory).
pub fn decode_raw(
    sidecar_json: &[u8],
    sidecar_name: &str,
    mut data: impl Read,
    data_name: &str,
    data_len: Option<u64>,
) -> Result<Volume, FormatError> {
    let side = Ctx::plain(sidecar_name);
    let ctx = Ctx::plain(data_name);
    if sidecar_json.iter().all(u8::is_ascii_whitespace) {
        return Err(FormatError::Empty { path: side.path() });
    }
    let sidecar: Sidecar = serde_json::from_slice(sidecar_json)
        .map_err(|e| side.not_format("a raw-volume JSON sidecar", e.to_string()))?;
    let disk = DiskType::parse(&sidecar.dtype).ok_or_else(|| FormatError::UnsupportedType {
        path: side.path(),
        name: format!("{:?}", sidecar.dtype),
        supported: SUPPORTED,
    })?;
    let order = match sidecar.endian.as_deref().map(str::to_ascii_lowercase) {
        None => ByteOrder::Little,
        Some(e) if e == "little" => ByteOrder::Little,
        Some(e) if e == "big" => ByteOrder::Big,
        Some(e) => {
            return Err(side.header(format!("endian {e:?} is neither \"little\" nor \"big\"")));
        }
    };
    let dims = checked_dims(&side, sidecar.dims)?;
    let spacing = Vec3::from_array(sidecar.spacing.unwrap_or([1.0; 3]));
    if !(spacing.is_finite() && spacing.min_element() > 0.0) {
        return Err(side.voxels(VolumeError::BadSpacing(spacing.to_array())));
    }
    let n = voxel_count(dims);
    let want_bytes = data_bytes(n, disk);
    let mismatch = |got_bytes| FormatError::SizeMismatch {
        path: ctx.path(),
        sidecar: side.path(),
        x: dims.x,
        y: dims.y,
        z: dims.z,
        dtype: sidecar.dtype.clone(),
        want_bytes,
        got_bytes,
    };
    if data_len == Some(0) {
        return Err(FormatError::Empty { path: ctx.path() });
    }
    if let Some(len) = data_len
        && len != want_bytes
    {
        return Err(mismatch(len));
    }
    let voxels =
        read_voxels(&mut data, n, disk, order, data_len.is_some(), &ctx).map_err(|e| match e {
            FormatError::Truncated { got_bytes: 0, .. } => FormatError::Empty { path: ctx.path() },
            FormatError::Truncated { got_bytes, .. } => mismatch(got_bytes),
            other => other,
        })?;
    if data_len.is_none() {
        let extra = super::decode::skip(&mut data, u64::MAX, &ctx)?;
        if extra > 0 {
            return Err(mismatch(want_bytes + extra));
        }
    }
    let volume = Volume::new(dims, spacing, voxels).map_err(|e| ctx.voxels(e))?;
    if let Some(want) = sidecar.sha256 {
        let got = volume.sha256_hex();
        if !got.eq_ignore_ascii_case(want.trim()) {
            return Err(FormatError::Checksum {
                path: ctx.path(),
                sidecar: side.path(),
                want,
                got,
            });
        }
    }
    Ok(volume)
}

/// The sidecar JSON for a volume: dims, dtype, spacing, value range and
/// sha256 (pretty-printed, like the shared samples').
pub fn encode_sidecar(volume: &Volume) -> String {
    let range = volume.value_range();
    let json = serde_json::json!({
        "dims": volume.dims().to_array(),
        "dtype": volume.voxel_type().name(),
        "spacing": volume.spacing().to_array(),
        "endian": "little",
        "value_range": [range.min, range.max],
        "sha256": volume.sha256_hex(),
    });
    serde_json::to_string_pretty(&json).expect("invariant: a JSON value always serialises")
}

/// Writes a volume as `NAME.raw` plus `NAME.json`; `path` may name either.
pub fn write_raw(volume: &Volume, path: &Path) -> Result<(), FormatError> {
    let (raw_path, json_path) = sidecar_path_pair(path);
    let io = |p: &Path| {
        let path = p.display().to_string();
        move |source| FormatError::Io { path, source }
    };
    let file = File::create(&raw_path).map_err(io(&raw_path))?;
    let mut out = BufWriter::new(file);
    write_le(volume.data(), &mut out)
        .and_then(|()| out.flush())
        .map_err(io(&raw_path))?;
    std::fs::write(&json_path, encode_sidecar(volume) + "\n").map_err(io(&json_path))?;
    Ok(())
}

/// The sidecar fields this reader uses.
#[derive(Debug, Deserialize)]
struct Sidecar {
    /// Signed, so a negative extent is reported as bad dims rather than as
    /// a JSON type error.
    dims: [i64; 3],
    dtype: String,
    #[serde(default)]
    spacing: Option<[f32; 3]>,
    #[serde(default)]
    endian: Option<String>,
    #[serde(default)]
    sha256: Option<String>,
}

/// The element types a sidecar's `dtype` may name.
const SUPPORTED: &str = "u8, u16, f32 (kept); i8, i16, u32, i32, u64, i64, f64 (read as f32)";

/// Reads a raw volume from disk; `path` may name the `.raw` or the `.json`.
pub(crate) fn read_raw(path: &Path) -> Result<Volume, FormatError> {
    let (raw_path, json_path) = sidecar_path_pair(path);
    let json_name = json_path.display().to_string();
    let mut json = Vec::new();
    // A sidecar is a few hundred bytes; 1 MiB is far beyond any real one.
    let (sidecar, _) = super::open(&json_path)?;
    sidecar
        .take(1 << 20)
        .read_to_end(&mut json)
        .map_err(|source| FormatError::Io {
            path: json_name.clone(),
            source,
        })?;
    let (file, len) = super::open(&raw_path)?;
    decode_raw(
        &json,
        &json_name,
        BufReader::new(file),
        &raw_path.display().to_string(),
        Some(len),
    )
}

#[cfg(test)]
mod tests {
    use expect_test::{Expect, expect};
    use glam::UVec3;

    use super::super::read_volume;
    use super::super::test_util::{summary, temp_dir};
    use super::*;
    use crate::volume::VoxelData;

    /// Decodes `raw` under `sidecar` from memory, length unknown, and checks
    /// the summary.
    fn check(sidecar: &str, raw: &[u8], expect: Expect) {
        let result = decode_raw(sidecar.as_bytes(), "v.json", raw, "v.raw", None);
        expect.assert_eq(&summary(result));
    }

    /// The same with the raw file's length known.
    fn check_len(sidecar: &str, raw: &[u8], expect: Expect) {
        let len = raw.len() as u64;
        let result = decode_raw(sidecar.as_bytes(), "v.json", raw, "v.raw", Some(len));
        expect.assert_eq(&summary(result));
    }

    #[test]
    fn decodes_each_kept_type() {
        check(
            r#"{"dims": [2, 2, 1], "dtype": "u8", "spacing": [1, 2, 3]}"#,
            &[1, 2, 3, 4],
            expect![[r#"2 x 2 x 1 u8 spacing 1 2 3 voxels [1, 2, 3, 4]"#]],
        );
        check(
            r#"{"dims": [2, 1, 1], "dtype": "uint16"}"#,
            &[1, 0, 0, 1],
            expect![[r#"2 x 1 x 1 u16 spacing 1 1 1 voxels [1, 256]"#]],
        );
        check(
            r#"{"dims": [1, 1, 2], "dtype": "u16", "endian": "big"}"#,
            &[1, 0, 0, 1],
            expect![[r#"1 x 1 x 2 u16 spacing 1 1 1 voxels [256, 1]"#]],
        );
        check_len(
            r#"{"dims": [1, 1, 1], "dtype": "f32"}"#,
            &1.5f32.to_le_bytes(),
            expect![[r#"1 x 1 x 1 f32 spacing 1 1 1 voxels [1.5]"#]],
        );
        check(
            r#"{"dims": [2, 1, 1], "dtype": "i16"}"#,
            &[0xff, 0xff, 7, 0],
            expect![[r#"2 x 1 x 1 f32 spacing 1 1 1 voxels [-1, 7]"#]],
        );
    }

    #[test]
    fn wrong_sidecar_dims_are_a_size_mismatch() {
        let sidecar = r#"{"dims": [2, 2, 2], "dtype": "u8"}"#;
        check_len(
            sidecar,
            &[0; 7],
            expect![[
                r#"error: v.raw: the file holds 7 bytes but v.json says 2 x 2 x 2 u8 voxels, which need 8"#
            ]],
        );
        check_len(
            sidecar,
            &[0; 9],
            expect![[
                r#"error: v.raw: the file holds 9 bytes but v.json says 2 x 2 x 2 u8 voxels, which need 8"#
            ]],
        );
        // From a stream of unknown length, too short and too long alike.
        check(
            sidecar,
            &[0; 5],
            expect![[
                r#"error: v.raw: the file holds 5 bytes but v.json says 2 x 2 x 2 u8 voxels, which need 8"#
            ]],
        );
        check(
            r#"{"dims": [2, 2, 2], "dtype": "f32"}"#,
            &[0; 40],
            expect![[
                r#"error: v.raw: the file holds 40 bytes but v.json says 2 x 2 x 2 f32 voxels, which need 32"#
            ]],
        );
    }

    #[test]
    fn bad_sidecars_are_rejected() {
        check(
            r#"{"dims": [2, 2, 2], "dtype": "complex64"}"#,
            &[0; 8],
            expect![[
                r#"error: v.json: unsupported voxel type "complex64" (supported: u8, u16, f32 (kept); i8, i16, u32, i32, u64, i64, f64 (read as f32))"#
            ]],
        );
        check(
            r#"{"dims": [1000000, 1000000, 1000000], "dtype": "u8"}"#,
            &[0; 8],
            expect![[
                r#"error: v.json: header says 1000000 x 1000000 x 1000000 voxels: an axis is longer than 65536"#
            ]],
        );
        check(
            r#"{"dims": [2, -2, 2], "dtype": "u8"}"#,
            &[0; 8],
            expect![[
                r#"error: v.json: header says 2 x -2 x 2 voxels: every axis must be at least 1"#
            ]],
        );
        check(
            r#"{"dims": [2, 0, 2], "dtype": "u8"}"#,
            &[0; 8],
            expect![[
                r#"error: v.json: header says 2 x 0 x 2 voxels: every axis must be at least 1"#
            ]],
        );
        check(
            r#"{"dims": [2, 2], "dtype": "u8"}"#,
            &[0; 8],
            expect![
                "error: v.json: not a raw-volume JSON sidecar: invalid length 2, expected an array of length 3 at line 1 column 15"
            ],
        );
        check(
            "P5 2 2 255",
            &[0; 8],
            expect![[
                r#"error: v.json: not a raw-volume JSON sidecar: expected value at line 1 column 1"#
            ]],
        );
        check(
            "",
            &[0; 8],
            expect![[r#"error: v.json: the file is empty"#]],
        );
        check(
            r#"{"dims": [1, 1, 1], "dtype": "u8"}"#,
            &[],
            expect![[r#"error: v.raw: the file is empty"#]],
        );
        check(
            r#"{"dims": [1, 1, 1], "dtype": "u8", "endian": "middle"}"#,
            &[0],
            expect![[
                r#"error: v.json: bad header: endian "middle" is neither "little" nor "big""#
            ]],
        );
        check(
            r#"{"dims": [1, 1, 1], "dtype": "u8", "spacing": [1, 0, 1]}"#,
            &[0],
            expect![[
                r#"error: v.json: invalid spacing [1.0, 0.0, 1.0]: every component must be positive and finite"#
            ]],
        );
    }

    #[test]
    fn non_finite_voxels_name_the_file_and_the_voxel() {
        let bytes: Vec<u8> = [0.0f32, 1.0, f32::NAN, 2.0]
            .iter()
            .flat_map(|x| x.to_le_bytes())
            .collect();
        check(
            r#"{"dims": [2, 2, 1], "dtype": "f32"}"#,
            &bytes,
            expect![[
                r#"error: v.raw: voxel 2 (x 0, y 1, z 0) is NaN: NaN and infinite voxels are rejected"#
            ]],
        );
        let bytes: Vec<u8> = [f64::INFINITY]
            .iter()
            .flat_map(|x| x.to_le_bytes())
            .collect();
        check(
            r#"{"dims": [1, 1, 1], "dtype": "f64"}"#,
            &bytes,
            expect![[
                r#"error: v.raw: voxel 0 (x 0, y 0, z 0) is inf: NaN and infinite voxels are rejected"#
            ]],
        );
    }

    #[test]
    fn a_wrong_checksum_is_caught() {
        check(
            r#"{"dims": [1, 1, 1], "dtype": "u8", "sha256": "00"}"#,
            &[0],
            expect![[
                r#"error: v.raw: the voxels hash to sha256 6e340b9cffb37a989ca544e6bb780a2c78901d3fb33738768511a30617afa01d but v.json says 00"#
            ]],
        );
    }

    #[test]
    fn round_trips_every_type_through_files() {
        let dir = temp_dir("raw");
        let dims = UVec3::new(3, 2, 2);
        let spacing = Vec3::new(0.5, 1.0, 2.25);
        let volumes = [
            VoxelData::U8((0..12).collect()),
            VoxelData::U16((0..12).map(|i| i * 5000).collect()),
            VoxelData::F32((0..12).map(|i| i as f32 * -0.3).collect()),
        ];
        for (i, data) in volumes.into_iter().enumerate() {
            let vol = Volume::new(dims, spacing, data).unwrap();
            let path = dir.join(format!("v{i}.raw"));
            write_raw(&vol, &path).unwrap();
            let back = read_volume(&path).unwrap();
            assert_eq!(back, vol);
            assert_eq!(back.sha256_hex(), vol.sha256_hex());
            assert_eq!(read_volume(&path.with_extension("json")).unwrap(), vol);
        }
        // Truncating the raw file on disk is caught by its length.
        let path = dir.join("v2.raw");
        let bytes = std::fs::read(&path).unwrap();
        std::fs::write(&path, &bytes[..bytes.len() - 1]).unwrap();
        let err = read_volume(&path).unwrap_err();
        assert!(matches!(
            err,
            FormatError::SizeMismatch {
                want_bytes: 48,
                got_bytes: 47,
                ..
            }
        ));
        assert!(
            err.to_string().starts_with(&path.display().to_string()),
            "{err}"
        );
        // A missing sidecar names the sidecar.
        std::fs::remove_file(dir.join("v1.json")).unwrap();
        let err = read_volume(&dir.join("v1.raw")).unwrap_err();
        assert!(err.to_string().contains("v1.json"), "{err}");
    }
}
