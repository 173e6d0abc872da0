//! Seeded fuzzing of what comes from files: job specs (TOML text -> check
//! -> resolve) and every volume reader (raw + JSON, NIfTI-1 plain and gzip,
//! MRC, NRRD raw and gzip, the .pvs store). Inputs are arbitrary bytes and
//! mutations of valid files. Each must give a value or a clear error,
//! never a panic; each runs in a child whose address space is capped
//! (`ulimit -v`), so an allocation beyond the readers' bounds aborts it.
//!
//! `PARAVOL_FUZZ_ITERS` sets the iterations per test, `PARAVOL_FUZZ_SEED`
//! shifts the seeds; `fuzz/run.sh` runs them long in release.

// Helpers of tests: a failed unwrap is a failed test.
#![allow(clippy::unwrap_used)]

mod fuzz_support;

use std::io::Write;
use std::path::PathBuf;
use std::sync::Arc;

use fuzz_support::{Rng, iterations, mutate, run_capped, run_capped_status, seed};
use glam::{UVec3, Vec3};
use paravol_common::format::{decode_mrc, decode_nifti, decode_nrrd, decode_raw, encode_sidecar};
use paravol_common::job::{JobSpec, ScenesOnly};
use paravol_common::source::{CellSource, VolumeSource};
use paravol_common::store::{StoreSource, write_store};
use paravol_common::volume::{Volume, VoxelData};

/// A small volume of `kind` (0 u8, 1 u16, 2 f32) with varied values.
fn volume(rng: &mut Rng, kind: u64) -> Volume {
    let dims = UVec3::new(
        1 + rng.below(6) as u32,
        1 + rng.below(6) as u32,
        1 + rng.below(6) as u32,
    );
    let n = (dims.x * dims.y * dims.z) as usize;
    let data = match kind {
        0 => VoxelData::U8(rng.bytes(n)),
        1 => VoxelData::U16((0..n).map(|_| rng.next() as u16).collect()),
        _ => VoxelData::F32((0..n).map(|_| (rng.below(1000) as f32) / 7.0).collect()),
    };
    Volume::new(dims, Vec3::new(1.0, 0.5, 2.0), data).unwrap()
}

fn le_bytes(v: &Volume) -> Vec<u8> {
    match v.data() {
        VoxelData::U8(d) => d.clone(),
        VoxelData::U16(d) => d.iter().flat_map(|x| x.to_le_bytes()).collect(),
        VoxelData::F32(d) => d.iter().flat_map(|x| x.to_le_bytes()).collect(),
    }
}

fn gzip(bytes: &[u8]) -> Vec<u8> {
    let mut e = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
    e.write_all(bytes).unwrap();
    e.finish().unwrap()
}

/// A NIfTI-1 single file (`n+1`), little-endian.
fn nifti(v: &Volume) -> Vec<u8> {
    let mut h = vec![0u8; 352];
    let put_i16 =
        |h: &mut Vec<u8>, at: usize, x: i16| h[at..at + 2].copy_from_slice(&x.to_le_bytes());
    let put_f32 =
        |h: &mut Vec<u8>, at: usize, x: f32| h[at..at + 4].copy_from_slice(&x.to_le_bytes());
    h[0..4].copy_from_slice(&348i32.to_le_bytes());
    let d = v.dims();
    for (i, x) in [3, d.x, d.y, d.z, 1, 1, 1, 1].iter().enumerate() {
        put_i16(&mut h, 40 + 2 * i, *x as i16);
    }
    let (code, bits) = match v.data() {
        VoxelData::U8(_) => (2, 8),
        VoxelData::U16(_) => (512, 16),
        VoxelData::F32(_) => (16, 32),
    };
    put_i16(&mut h, 70, code);
    put_i16(&mut h, 72, bits);
    for i in 0..8 {
        put_f32(&mut h, 76 + 4 * i, 1.0);
    }
    put_f32(&mut h, 108, 352.0);
    put_f32(&mut h, 112, 1.0);
    h[344..348].copy_from_slice(b"n+1\0");
    h.extend(le_bytes(v));
    h
}

/// An MRC-2014 file, little-endian.
fn mrc(v: &Volume) -> Vec<u8> {
    let mut h = vec![0u8; 1024];
    let put =
        |h: &mut Vec<u8>, word: usize, x: [u8; 4]| h[4 * word..4 * word + 4].copy_from_slice(&x);
    let d = v.dims();
    let mode = match v.data() {
        VoxelData::U8(_) => 0,
        VoxelData::U16(_) => 6,
        VoxelData::F32(_) => 2,
    };
    for (w, x) in [d.x, d.y, d.z, mode, 0, 0, 0, d.x, d.y, d.z]
        .iter()
        .enumerate()
    {
        put(&mut h, w, (*x as i32).to_le_bytes());
    }
    for w in 10..13 {
        let m = [d.x, d.y, d.z][w - 10] as f32;
        put(&mut h, w, m.to_le_bytes());
    }
    for w in 13..16 {
        put(&mut h, w, 90f32.to_le_bytes());
    }
    for (w, x) in [1i32, 2, 3].iter().enumerate() {
        put(&mut h, 16 + w, x.to_le_bytes());
    }
    put(&mut h, 52, *b"MAP ");
    put(&mut h, 53, [0x44, 0x44, 0, 0]);
    h.extend(le_bytes(v));
    h
}

/// An attached NRRD, raw or gzip.
fn nrrd(v: &Volume, gz: bool) -> Vec<u8> {
    let d = v.dims();
    let ty = match v.data() {
        VoxelData::U8(_) => "uint8",
        VoxelData::U16(_) => "uint16",
        VoxelData::F32(_) => "float",
    };
    let enc = if gz { "gzip" } else { "raw" };
    let mut out = format!(
        "NRRD0004\ntype: {ty}\ndimension: 3\nsizes: {} {} {}\nspacings: 1 0.5 2\nendian: little\nencoding: {enc}\n\n",
        d.x, d.y, d.z
    )
    .into_bytes();
    let data = le_bytes(v);
    out.extend(if gz { gzip(&data) } else { data });
    out
}

/// Decodes `bytes` as format `f`; a value must be a consistent volume, no
/// larger than the file when its length is known. True when it decoded.
fn decode(f: u64, bytes: &[u8], sidecar: &[u8]) -> bool {
    let len = Some(bytes.len() as u64);
    let got = match f {
        0 => decode_nifti(bytes, "f.nii", len),
        1 => decode_nifti(bytes, "f.nii.gz", None),
        2 => decode_mrc(bytes, "f.mrc", len),
        3 => decode_nrrd(bytes, "f.nrrd", len),
        4 => decode_nrrd(bytes, "f.nrrd", None),
        _ => decode_raw(sidecar, "f.json", bytes, "f.raw", len),
    };
    match got {
        Ok(v) => {
            let d = v.dims();
            let n = v.data().len();
            assert_eq!(n as u64, u64::from(d.x) * u64::from(d.y) * u64::from(d.z));
            if matches!(f, 0 | 2 | 3 | 5) {
                assert!(n <= bytes.len(), "{n} voxels from {} bytes", bytes.len());
            }
            true
        }
        Err(e) => {
            let m = e.to_string();
            assert!(m.starts_with("f."), "the error names no file: {m}");
            false
        }
    }
}

/// Headers that claim the largest volume allowed (4096³ voxels, 64 GiB of
/// u8) over a few bytes of data, read as streams of unknown length: each
/// must fail without allocating the volume (the child is capped at 3 GiB).
fn bombs() {
    let tiny = Volume::new(UVec3::splat(2), Vec3::ONE, VoxelData::U8(vec![1; 8])).unwrap();
    let mut nii = nifti(&tiny);
    for (i, x) in [4096i16, 4096, 4096].iter().enumerate() {
        nii[42 + 2 * i..44 + 2 * i].copy_from_slice(&x.to_le_bytes());
    }
    assert!(!decode(1, &gzip(&nii), b""));
    let mut m = mrc(&tiny);
    for w in 0..3 {
        m[4 * w..4 * w + 4].copy_from_slice(&4096i32.to_le_bytes());
    }
    assert!(decode_mrc(&m[..], "f.mrc", None).is_err());
    for gz in [false, true] {
        let text = String::from_utf8_lossy(&nrrd(&tiny, gz)).into_owned();
        let bomb = text.replacen("sizes: 2 2 2", "sizes: 4096 4096 4096", 1);
        assert!(!decode(4, bomb.as_bytes(), b""));
    }
    let mut side: serde_json::Value = serde_json::from_str(&encode_sidecar(&tiny)).unwrap();
    side["dims"] = serde_json::json!([4096, 4096, 4096]);
    let side = side.to_string();
    assert!(decode_raw(side.as_bytes(), "f.json", &[1u8; 8][..], "f.raw", None).is_err());
}

#[test]
#[ignore = "run by fuzz_volume_readers in a memory-capped child"]
fn fuzz_volume_readers_inner() {
    bombs();
    let (mut decoded, mut refused) = (0, 0);
    for i in 0..iterations(5000) {
        let mut rng = Rng::new(seed(0x70_1e, i));
        let f = rng.below(6);
        let kind = rng.below(3);
        let v = volume(&mut rng, kind);
        let sidecar = encode_sidecar(&v).into_bytes();
        let valid = match f {
            0 => nifti(&v),
            1 => gzip(&nifti(&v)),
            2 => mrc(&v),
            3 => nrrd(&v, false),
            4 => nrrd(&v, rng.below(2) == 0),
            _ => le_bytes(&v),
        };
        let ok = match rng.below(8) {
            // Arbitrary bytes.
            0 => {
                let n = rng.below(2048) as usize;
                decode(f, &rng.bytes(n), &rng.bytes(64))
            }
            // A mutated sidecar of valid raw data.
            1 if f == 5 => decode(f, &valid, &mutate(&mut rng, &sidecar)),
            // A mutated gzip member's content, recompressed.
            2 if f == 1 => decode(f, &gzip(&mutate(&mut rng, &nifti(&v))), &sidecar),
            // The valid file itself, now and then.
            3 if i % 8 == 0 => {
                assert!(
                    decode(f, &valid, &sidecar),
                    "a valid file of format {f} failed"
                );
                true
            }
            _ => decode(f, &mutate(&mut rng, &valid), &sidecar),
        };
        if ok {
            decoded += 1;
        } else {
            refused += 1;
        }
    }
    // The mutations reach both sides of every check.
    assert!(
        decoded > 0 && refused > 0,
        "{decoded} decoded, {refused} refused"
    );
}

#[test]
#[ignore = "run by the_memory_cap_catches_a_huge_allocation"]
fn allocate_beyond_the_cap_inner() {
    let v = std::hint::black_box(vec![1u8; (MEMORY_CAP_PROBE_GIB as usize) << 30]);
    assert_eq!(std::hint::black_box(v[v.len() - 1]), 1);
}

/// Beyond the child's cap of 3 GiB.
const MEMORY_CAP_PROBE_GIB: u64 = 4;

#[test]
fn the_memory_cap_catches_a_huge_allocation() {
    let (ok, text) = run_capped_status("allocate_beyond_the_cap_inner");
    assert!(!ok, "a 4 GiB allocation passed under the cap:\n{text}");
    assert!(text.contains("memory allocation"), "{text}");
}

#[test]
fn fuzz_volume_readers() {
    run_capped("fuzz_volume_readers_inner");
}

/// A scratch directory of this process.
fn scratch() -> PathBuf {
    let dir = std::env::temp_dir().join(format!("paravol-fuzz-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

#[test]
#[ignore = "run by fuzz_store_reader in a memory-capped child"]
fn fuzz_store_reader_inner() {
    let dir = scratch();
    let mut valid = Vec::new();
    for k in 0..3 {
        let mut rng = Rng::new(seed(0x5707e, k));
        let v = Arc::new(volume(&mut rng, k as u64));
        let src = VolumeSource::new(v, 2 + k as u32, "v").unwrap();
        let path = dir.join(format!("valid{k}.pvs"));
        let _ = std::fs::remove_file(&path);
        write_store(&src, &path, &mut |_, _| {}).unwrap();
        valid.push(std::fs::read(&path).unwrap());
    }
    let path = dir.join("mutated.pvs");
    for i in 0..iterations(1500) {
        let mut rng = Rng::new(seed(0x5707e ^ 0xff, i));
        let base = rng.pick(&valid).clone();
        let bytes = if rng.below(10) == 0 {
            let n = rng.below(4096) as usize;
            rng.bytes(n)
        } else {
            mutate(&mut rng, &base)
        };
        std::fs::write(&path, &bytes).unwrap();
        let Ok(store) = StoreSource::open(&path) else {
            continue;
        };
        let grid = store.grid();
        for id in grid.ids().take(64) {
            if let Ok(cell) = store.read_cell(id) {
                assert_eq!(cell.voxels.len(), grid.block_voxels());
            }
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn fuzz_store_reader() {
    run_capped("fuzz_store_reader_inner");
}

/// Valid job texts to mutate: the demo, and one with every table.
fn job_texts() -> Vec<String> {
    let full = r#"
name = "fuzz"

[dataset]
scene = "capsid"
size = 32

[transfer_function]
preset = "bone"

[image]
width = 48
height = 32

[camera]
projection = "perspective"
zoom = 1.5

[path]
kind = "orbit"
axis = "x"
start_deg = 10.0
step_deg = 3.0
frames = 4
distance = 2.5
elevation_deg = 20.0

[sampling]
interp = "nearest"
step = 0.5
shading = false
early_termination = 0.95

[execution]
algorithm = "activeray"
tile_size = 8
cell_size = 8
cache_per_worker = "16MiB"
frames_per_phase = 2
prefetch_window = 4
transport = "quic"
"#;
    vec![JobSpec::demo_spec().to_toml(), full.to_string()]
}

#[test]
#[ignore = "run by fuzz_job_specs in a memory-capped child"]
fn fuzz_job_specs_inner() {
    let texts = job_texts();
    for t in &texts {
        JobSpec::from_toml(t).unwrap().resolve(&ScenesOnly).unwrap();
    }
    let (mut resolved, mut refused) = (0, 0);
    for i in 0..iterations(1500) {
        let mut rng = Rng::new(seed(0x10b, i));
        let base = rng.pick(&texts).as_bytes().to_vec();
        let bytes = match rng.below(10) {
            0 => {
                let n = rng.below(512) as usize;
                rng.bytes(n)
            }
            _ => mutate(&mut rng, &base),
        };
        let Ok(text) = String::from_utf8(bytes) else {
            continue;
        };
        let Ok(spec) = JobSpec::from_toml(&text) else {
            refused += 1;
            continue;
        };
        if spec.validate().is_err() {
            refused += 1;
            continue;
        }
        // Resolving opens scenes only (no files) and plans nothing.
        if let Ok(job) = spec.resolve(&ScenesOnly) {
            resolved += 1;
            assert!(job.frames() >= 1);
            let back = JobSpec::from_toml(&spec.to_toml());
            assert!(
                back.is_ok(),
                "a resolvable spec does not print back: {text}"
            );
        } else {
            refused += 1;
        }
    }
    assert!(
        resolved > 0 && refused > 0,
        "{resolved} resolved, {refused} refused"
    );
}

#[test]
fn fuzz_job_specs() {
    run_capped("fuzz_job_specs_inner");
}
