//! Volume file readers: raw + JSON sidecar, NIfTI-1 (`.nii`, `.nii.gz`),
//! MRC/CCP4 (`.mrc`, `.map`, `.ccp4`) and NRRD (`.nrrd`, `.nhdr`), plus the
//! raw + JSON writer and the summary `paravol info` prints.
//!
//! Invariants:
//! - every reader decodes from `impl Read`/`BufRead`; only [`read_volume`]
//!   and [`write_raw`] touch the file system, so every reader is tested from
//!   memory;
//! - no input can panic a reader or make it allocate from an unchecked
//!   header: dims pass `volume::check_dims` first, a file of known length
//!   must hold the voxel bytes before they are allocated, and a stream (a
//!   gzip member above all) is read through `Read::take` for exactly the
//!   bytes the dims need, so a gzip bomb is never decompressed beyond them;
//! - a volume keeps the file's voxel type when it is u8, u16 or f32; every
//!   other element type (i8, i16, i32, u32, i64, u64, f64) becomes f32, and
//!   so does any NIfTI volume with a non-identity `scl_slope`/`scl_inter`;
//! - voxels come out x fastest, then y, then z, whatever the file's axis
//!   order (MRC's MAPC/MAPR/MAPS are undone here);
//! - every [`FormatError`] message starts with the file's name and says what
//!   is wrong with it.

mod decode;
mod mrc;
mod nifti;
mod nrrd;
mod raw;

use std::fs::File;
use std::io::BufReader;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::volume::{ValueRange, Volume, VolumeError, VoxelType};

pub use self::nifti::decode_nifti;
pub use mrc::decode_mrc;
pub use nrrd::decode_nrrd;
pub use raw::{decode_raw, encode_sidecar, sidecar_path_pair, write_raw};

/// Errors reading or writing a volume file. Every message names the file.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum FormatError {
    /// The file could not be opened, read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The operating system's error.
        #[source]
        source: std::io::Error,
    },
    /// The file has no bytes at all.
    #[error("{path}: the file is empty")]
    Empty {
        /// The file.
        path: String,
    },
    /// The extension names no format this module reads.
    #[error(
        "{path}: unknown volume file extension (expected .raw, .json, .nii, .nii.gz, .mrc, .map, .ccp4, .nrrd or .nhdr)"
    )]
    UnknownExtension {
        /// The file.
        path: String,
    },
    /// The bytes are not this format at all (wrong magic, implausible
    /// header).
    #[error("{path}: not {format}: {reason}")]
    NotFormat {
        /// The file.
        path: String,
        /// What was expected, with its article ("a NIfTI-1 file").
        format: &'static str,
        /// What gave it away.
        reason: String,
    },
    /// A header field is malformed or inconsistent.
    #[error("{path}: bad header: {message}")]
    Header {
        /// The file.
        path: String,
        /// Which field and why.
        message: String,
    },
    /// The header's dims are zero, negative or beyond the limits.
    #[error("{path}: header says {x} x {y} x {z} voxels: {reason}")]
    Dims {
        /// The file.
        path: String,
        /// x extent as written.
        x: i64,
        /// y extent as written.
        y: i64,
        /// z extent as written.
        z: i64,
        /// What is wrong.
        reason: String,
    },
    /// The element type is unknown or has no scalar meaning.
    #[error("{path}: unsupported voxel type {name} (supported: {supported})")]
    UnsupportedType {
        /// The file.
        path: String,
        /// The type as the file names it.
        name: String,
        /// The types this format's reader accepts.
        supported: &'static str,
    },
    /// A valid feature of the format that this reader does not handle.
    #[error("{path}: unsupported {what}")]
    Unsupported {
        /// The file.
        path: String,
        /// The feature.
        what: String,
    },
    /// The voxel data ends before the header's dims are filled.
    #[error(
        "{path}: truncated: the header's dims need {want_bytes} bytes of voxel data but only {got_bytes} are there"
    )]
    Truncated {
        /// The file.
        path: String,
        /// Bytes the dims need.
        want_bytes: u64,
        /// Bytes present.
        got_bytes: u64,
    },
    /// A raw file's size does not match its sidecar's dims.
    #[error(
        "{path}: the file holds {got_bytes} bytes but {sidecar} says {x} x {y} x {z} {dtype} voxels, which need {want_bytes}"
    )]
    SizeMismatch {
        /// The raw file.
        path: String,
        /// The sidecar.
        sidecar: String,
        /// x extent.
        x: u32,
        /// y extent.
        y: u32,
        /// z extent.
        z: u32,
        /// The element type as the sidecar names it.
        dtype: String,
        /// Bytes the dims need.
        want_bytes: u64,
        /// Bytes the file holds.
        got_bytes: u64,
    },
    /// A gzip stream is damaged (bad header, bad deflate data or checksum).
    #[error("{path}: corrupt gzip stream: {source}")]
    Corrupt {
        /// The file.
        path: String,
        /// The decompressor's error.
        #[source]
        source: std::io::Error,
    },
    /// The voxels do not make a valid volume (a NaN or infinite voxel, a bad
    /// spacing).
    #[error("{path}: {source}")]
    Voxels {
        /// The file.
        path: String,
        /// What `Volume::new` rejected.
        #[source]
        source: VolumeError,
    },
    /// The voxels do not hash to the sidecar's `sha256`.
    #[error("{path}: the voxels hash to sha256 {got} but {sidecar} says {want}")]
    Checksum {
        /// The raw file.
        path: String,
        /// The sidecar.
        sidecar: String,
        /// The sidecar's hash.
        want: String,
        /// The voxels' hash.
        got: String,
    },
    /// Memory for the voxels could not be had.
    #[error("{path}: cannot allocate {bytes} bytes for the voxels")]
    Alloc {
        /// The file.
        path: String,
        /// Bytes asked for.
        bytes: u64,
    },
}

/// The file formats [`read_volume`] knows, named by extension.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FileFormat {
    /// Headerless little-endian voxels (`.raw`) with a JSON sidecar
    /// (`.json`).
    Raw,
    /// NIfTI-1 single file, plain or gzip (`.nii`, `.nii.gz`).
    Nifti,
    /// MRC-2014 / CCP4 map (`.mrc`, `.map`, `.ccp4`).
    Mrc,
    /// NRRD with attached or detached data (`.nrrd`, `.nhdr`).
    Nrrd,
}

impl FileFormat {
    /// The format a path's extension names (case-insensitive), if any.
    pub fn from_path(path: &Path) -> Option<FileFormat> {
        let name = path.file_name()?.to_string_lossy().to_ascii_lowercase();
        let ext = |e: &str| name.ends_with(e);
        if ext(".nii") || ext(".nii.gz") {
            Some(FileFormat::Nifti)
        } else if ext(".raw") || ext(".json") {
            Some(FileFormat::Raw)
        } else if ext(".mrc") || ext(".map") || ext(".ccp4") {
            Some(FileFormat::Mrc)
        } else if ext(".nrrd") || ext(".nhdr") {
            Some(FileFormat::Nrrd)
        } else {
            None
        }
    }
}

/// Reads a volume file, picking the reader by extension (see
/// [`FileFormat::from_path`]). For raw volumes either the `.raw` or the
/// `.json` sidecar may be named; the other is found beside it.
pub fn read_volume(path: &Path) -> Result<Volume, FormatError> {
    let name = path.display().to_string();
    match FileFormat::from_path(path) {
        Some(FileFormat::Raw) => raw::read_raw(path),
        Some(FileFormat::Nifti) => {
            let (file, len) = open(path)?;
            decode_nifti(BufReader::new(file), &name, Some(len))
        }
        Some(FileFormat::Mrc) => {
            let (file, len) = open(path)?;
            decode_mrc(BufReader::new(file), &name, Some(len))
        }
        Some(FileFormat::Nrrd) => nrrd::read_nrrd(path),
        None => Err(FormatError::UnknownExtension { path: name }),
    }
}

/// What `paravol info` reports about a volume.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct VolumeInfo {
    /// Grid dimensions (x, y, z).
    pub dims: [u32; 3],
    /// Voxel storage type.
    pub voxel_type: VoxelType,
    /// Voxel spacing in world units (x, y, z).
    pub spacing: [f32; 3],
    /// Smallest and largest voxel value.
    pub value_range: ValueRange,
    /// SHA-256 of the voxels as little-endian bytes, x fastest, in hex (the
    /// checksum the sample data's README lists).
    pub sha256: String,
}

impl std::fmt::Display for VolumeInfo {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let [x, y, z] = self.dims;
        let [sx, sy, sz] = self.spacing;
        writeln!(f, "dims:        {x} x {y} x {z}")?;
        writeln!(f, "voxel type:  {}", self.voxel_type.name())?;
        writeln!(f, "spacing:     {sx} x {sy} x {sz}")?;
        writeln!(
            f,
            "value range: {} .. {}",
            self.value_range.min, self.value_range.max
        )?;
        write!(f, "sha256:      {}", self.sha256)
    }
}

/// Summarises a volume (one pass for the range, one for the hash).
pub fn info(volume: &Volume) -> VolumeInfo {
    VolumeInfo {
        dims: volume.dims().to_array(),
        voxel_type: volume.voxel_type(),
        spacing: volume.spacing().to_array(),
        value_range: volume.value_range(),
        sha256: volume.sha256_hex(),
    }
}

/// Opens a file for reading and returns it with its length.
pub(crate) fn open(path: &Path) -> Result<(File, u64), FormatError> {
    let io = |source| FormatError::Io {
        path: path.display().to_string(),
        source,
    };
    let file = File::open(path).map_err(io)?;
    let len = file.metadata().map_err(io)?.len();
    Ok((file, len))
}

/// Helpers shared by the readers' tests.
#[cfg(test)]
pub(crate) mod test_util {
    use std::path::PathBuf;
    use std::sync::atomic::{AtomicU32, Ordering};

    use super::FormatError;
    use crate::volume::Volume;

    /// A one-line summary of a decode result, for `expect!` checks: the
    /// volume's dims, type, spacing and first voxels, or the error message.
    pub(crate) fn summary(result: Result<Volume, FormatError>) -> String {
        match result {
            Err(err) => format!("error: {err}"),
            Ok(vol) => {
                let d = vol.dims();
                let s = vol.spacing();
                let n = vol.data().len().min(6);
                let first: Vec<String> =
                    (0..n).map(|i| vol.data().get_f32(i).to_string()).collect();
                format!(
                    "{} x {} x {} {} spacing {} {} {} voxels [{}{}]",
                    d.x,
                    d.y,
                    d.z,
                    vol.voxel_type().name(),
                    s.x,
                    s.y,
                    s.z,
                    first.join(", "),
                    if vol.data().len() > n { ", .." } else { "" }
                )
            }
        }
    }

    /// A fresh, empty directory under the system temp dir, removed with
    /// everything in it when dropped.
    pub(crate) struct TempDir(PathBuf);

    impl std::ops::Deref for TempDir {
        type Target = std::path::Path;

        fn deref(&self) -> &std::path::Path {
            &self.0
        }
    }

    impl Drop for TempDir {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }

    /// Makes a [`TempDir`] named after the test.
    pub(crate) fn temp_dir(tag: &str) -> TempDir {
        static NEXT: AtomicU32 = AtomicU32::new(0);
        let n = NEXT.fetch_add(1, Ordering::Relaxed);
        let dir =
            std::env::temp_dir().join(format!("paravol-format-{}-{tag}-{n}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        TempDir(dir)
    }

    /// Gzip-compresses bytes.
    pub(crate) fn gzip(bytes: &[u8]) -> Vec<u8> {
        use std::io::Write;
        let mut enc = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
        enc.write_all(bytes).unwrap();
        enc.finish().unwrap()
    }
}

#[cfg(test)]
mod tests {
    use std::path::PathBuf;

    use expect_test::expect;
    use glam::{UVec3, Vec3};

    use super::test_util::temp_dir;
    use super::*;
    use crate::volume::VoxelData;

    /// The shared sample data, or `None` (with a note) when it is absent.
    fn shared(file: &str) -> Option<PathBuf> {
        let dir = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../shared/data"));
        let path = dir.join(file);
        if path.exists() {
            Some(path)
        } else {
            eprintln!("note: {} is absent; skipping this check", path.display());
            None
        }
    }

    /// Reads a shared sample and checks its dims, type and checksum.
    fn check_shared(file: &str, dims: [u32; 3], ty: VoxelType, sha256: &str) -> Option<Volume> {
        let path = shared(file)?;
        let vol = read_volume(&path).unwrap();
        assert_eq!(vol.dims().to_array(), dims, "{file}");
        assert_eq!(vol.voxel_type(), ty, "{file}");
        assert_eq!(vol.sha256_hex(), sha256, "{file}");
        Some(vol)
    }

    #[test]
    fn shared_raw_mrbrain_matches_readme_checksum() {
        let Some(vol) = check_shared(
            "unc_mrbrain_small_128x128x84_u8.raw",
            [128, 128, 84],
            VoxelType::U8,
            "fc152775a71953ec853c18c76c19c5865309163f78f0930ea7f6ca671e8db207",
        ) else {
            return;
        };
        assert_eq!(vol.value_range(), ValueRange::new(0.0, 202.0));
        // Naming the sidecar reads the same volume.
        let json = shared("unc_mrbrain_small_128x128x84_u8.json").unwrap();
        assert_eq!(read_volume(&json).unwrap(), vol);
    }

    #[test]
    fn shared_nifti_colin27_matches_readme_checksum() {
        let Some(vol) = check_shared(
            "colin27_t1_head.nii.gz",
            [181, 217, 181],
            VoxelType::U8,
            "38e1383cfd10824abc62dd61c9597f83ff899c82e2a84eb37737bdc83bfc9d7d",
        ) else {
            return;
        };
        assert_eq!(vol.spacing(), Vec3::ONE);
    }

    #[test]
    fn shared_ccp4_pdb1jzv_matches_readme_checksum() {
        let Some(vol) = check_shared(
            "pdb1jzv_density.ccp4",
            [76, 96, 70],
            VoxelType::F32,
            "fbce240d2a62981cbcc3118d7dee280479dea44ff3910ca66f86433ebf7ab8e7",
        ) else {
            return;
        };
        let s = vol.spacing();
        assert!(
            (s.x - 0.545).abs() < 1e-3 && (s.y - 0.545).abs() < 1e-3,
            "{s}"
        );
        assert!((s.z - 0.560).abs() < 1e-3, "{s}");
    }

    #[test]
    fn picks_the_reader_by_extension() {
        let formats: Vec<String> = [
            "a.raw", "a.JSON", "a.nii", "a.nii.gz", "a.mrc", "a.map", "a.ccp4", "a.nrrd", "a.nhdr",
            "a.png", "a.gz", "nii",
        ]
        .iter()
        .map(|p| format!("{p}={:?}", FileFormat::from_path(Path::new(p))))
        .collect();
        expect![[r#"a.raw=Some(Raw) a.JSON=Some(Raw) a.nii=Some(Nifti) a.nii.gz=Some(Nifti) a.mrc=Some(Mrc) a.map=Some(Mrc) a.ccp4=Some(Mrc) a.nrrd=Some(Nrrd) a.nhdr=Some(Nrrd) a.png=None a.gz=None nii=None"#]]
        .assert_eq(&formats.join(" "));
    }

    #[test]
    fn unknown_extension_and_missing_file_name_the_file() {
        let err = read_volume(Path::new("data/head.png")).unwrap_err();
        expect![[r#"data/head.png: unknown volume file extension (expected .raw, .json, .nii, .nii.gz, .mrc, .map, .ccp4, .nrrd or .nhdr)"#]]
        .assert_eq(&err.to_string());
        let dir = temp_dir("missing");
        let path = dir.join("absent.nii");
        let err = read_volume(&path).unwrap_err();
        assert!(matches!(err, FormatError::Io { .. }), "{err}");
        assert!(
            err.to_string().starts_with(&path.display().to_string()),
            "{err}"
        );
    }

    #[test]
    fn empty_files_are_rejected_in_every_format() {
        let dir = temp_dir("empty");
        for file in ["e.nii", "e.nii.gz", "e.mrc", "e.nrrd", "e.raw"] {
            let path = dir.join(file);
            std::fs::write(&path, b"").unwrap();
            if file == "e.raw" {
                std::fs::write(dir.join("e.json"), br#"{"dims":[1,1,1],"dtype":"u8"}"#).unwrap();
            }
            let err = read_volume(&path).unwrap_err();
            assert_eq!(
                err.to_string(),
                format!("{}: the file is empty", path.display())
            );
        }
    }

    #[test]
    fn info_serialises_to_json() {
        let data = VoxelData::U16(vec![3, 9, 4, 1]);
        let vol = Volume::new(UVec3::new(2, 2, 1), Vec3::new(1.0, 0.5, 2.0), data).unwrap();
        let info = info(&vol);
        expect![[r#"{"dims":[2,2,1],"voxel_type":"u16","spacing":[1.0,0.5,2.0],"value_range":{"min":1.0,"max":9.0},"sha256":"c91bded0f521c69d37739f660a96dc7f394a8400c2db35c02165c636b939b789"}"#]]
        .assert_eq(&serde_json::to_string(&info).unwrap());
        let back: VolumeInfo =
            serde_json::from_str(&serde_json::to_string(&info).unwrap()).unwrap();
        assert_eq!(back, info);
        expect![[r#"
            dims:        2 x 2 x 1
            voxel type:  u16
            spacing:     1 x 0.5 x 2
            value range: 1 .. 9
            sha256:      c91bded0f521c69d37739f660a96dc7f394a8400c2db35c02165c636b939b789"#]]
        .assert_eq(&info.to_string());
    }
}
