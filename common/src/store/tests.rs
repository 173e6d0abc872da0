//! Tests of the bricked store: round trips, bad headers and indexes, bombs, determinism.

use std::io::Write;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::Instant;

use expect_test::{Expect, expect};
use glam::{UVec3, Vec3};
use rayon::prelude::*;

use super::layout::{ENTRY_BYTES, HEADER_BYTES, checksum, header_checksum};
use super::*;
use crate::cell::{CellData, CellGrid, cut_cell};
use crate::scene::{SceneSource, make_scene, scene_volume};
use crate::source::{CellSource, VolumeSource};
use crate::volume::{ValueRange, Volume, VoxelData, VoxelType, voxel_count};

/// A path under the temp dir, removed (with any directory) on drop.
struct TempPath(PathBuf);

impl TempPath {
    fn new(tag: &str) -> TempPath {
        static COUNTER: AtomicU32 = AtomicU32::new(0);
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        let name = format!("paravol-store-{}-{tag}-{n}.{EXTENSION}", std::process::id());
        TempPath(std::env::temp_dir().join(name))
    }
}

impl Drop for TempPath {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn splitmix(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// A volume whose voxels with `x < 16` hold one value (so cells there
/// are constant) and whose other voxels are random. The f32 constant is
/// -0.0, so a round trip must keep bits, not just values.
fn test_volume(dims: UVec3, ty: VoxelType, seed: u64) -> Volume {
    let mut state = seed;
    let n = voxel_count(dims);
    let constant = |i: usize| (i % dims.x as usize) < 16;
    let data = match ty {
        VoxelType::U8 => VoxelData::U8(
            (0..n)
                .map(|i| {
                    if constant(i) {
                        7
                    } else {
                        splitmix(&mut state) as u8
                    }
                })
                .collect(),
        ),
        VoxelType::U16 => VoxelData::U16(
            (0..n)
                .map(|i| {
                    if constant(i) {
                        300
                    } else {
                        splitmix(&mut state) as u16
                    }
                })
                .collect(),
        ),
        VoxelType::F32 => VoxelData::F32(
            (0..n)
                .map(|i| {
                    if constant(i) {
                        -0.0
                    } else {
                        (splitmix(&mut state) % 2_000_001) as f32 / 1000.0 - 1000.0
                    }
                })
                .collect(),
        ),
    };
    Volume::new(dims, Vec3::new(0.5, 1.0, 2.5), data).unwrap()
}

fn write(source: &dyn CellSource, path: &Path) -> StoreSummary {
    write_store(source, path, &mut |_, _| {}).unwrap()
}

fn is_constant(cell: &CellData) -> bool {
    let bytes = cell.voxels.to_le_bytes();
    let size = cell.voxels.voxel_type().size_bytes();
    bytes.chunks_exact(size).all(|v| v == &bytes[..size])
}

/// Writes `volume` in cells of `cell_size`, reads it back and checks
/// every cell, every range, the whole volume and the file size.
fn check_round_trip(volume: &Volume, cell_size: u32) {
    let what = format!("{:?} cell {cell_size}", volume.voxel_type());
    let grid = CellGrid::new(volume.dims(), cell_size).unwrap();
    let source = VolumeSource::new(Arc::new(volume.clone()), cell_size, "test").unwrap();
    let file = TempPath::new("round-trip");
    let mut calls = Vec::new();
    let summary = write_store(&source, &file.0, &mut |done, total| {
        calls.push((done, total))
    })
    .unwrap();
    let n = grid.n_cells();
    assert_eq!(calls.last(), Some(&(n, n)), "{what}");
    assert!(calls.windows(2).all(|w| w[0].0 < w[1].0), "{what}");

    let store = StoreSource::open(&file.0).unwrap();
    assert_eq!(store.grid(), grid, "{what}");
    assert_eq!(store.voxel_type(), volume.voxel_type(), "{what}");
    assert_eq!(store.spacing(), volume.spacing(), "{what}");
    assert_eq!(store.name(), source.describe(), "{what}");
    let mut constant = 0;
    for id in grid.ids() {
        let want = cut_cell(volume, &grid, id);
        let got = store.load_cell(id).unwrap();
        assert_eq!(
            got.voxels.to_le_bytes(),
            want.voxels.to_le_bytes(),
            "{what} {id}"
        );
        assert_eq!(
            (got.id, got.coords, got.cell_size, got.range),
            (want.id, want.coords, want.cell_size, want.range),
            "{what} {id}"
        );
        assert_eq!(store.cell_range(id), want.range, "{what} {id}");
        assert_eq!(
            store.constant_value(id).is_some(),
            is_constant(&want),
            "{what} {id}"
        );
        constant += u32::from(is_constant(&want));
    }
    let block_bytes = grid.block_voxels() as u64 * volume.voxel_type().size_bytes() as u64;
    assert_eq!(summary.cells_total, n, "{what}");
    assert_eq!(summary.cells_constant, constant, "{what}");
    assert_eq!(summary.cells_stored, n - constant, "{what}");
    assert_eq!(store.cells_stored(), n - constant, "{what}");
    assert_eq!(
        summary.raw_bytes,
        u64::from(n - constant) * block_bytes,
        "{what}"
    );
    // Constant cells take index space only: no byte of cell data.
    let file_bytes = (HEADER_BYTES + store.name().len()) as u64
        + summary.compressed_bytes
        + u64::from(n) * ENTRY_BYTES as u64;
    assert_eq!(summary.file_bytes, file_bytes, "{what}");
    assert_eq!(
        std::fs::metadata(&file.0).unwrap().len(),
        file_bytes,
        "{what}"
    );
    assert_eq!(store.file_bytes(), file_bytes, "{what}");

    let whole = read_whole_volume(&store).unwrap();
    assert_eq!(whole.dims(), volume.dims(), "{what}");
    assert_eq!(whole.spacing(), volume.spacing(), "{what}");
    assert_eq!(
        whole.data().to_le_bytes(),
        volume.data().to_le_bytes(),
        "{what}"
    );
    assert_eq!(store.value_range(), volume.value_range(), "{what}");
}

#[test]
fn round_trips_every_type_at_awkward_sizes() {
    let dims = UVec3::new(37, 20, 9);
    for (seed, ty) in [VoxelType::U8, VoxelType::U16, VoxelType::F32]
        .into_iter()
        .enumerate()
    {
        let volume = test_volume(dims, ty, seed as u64);
        for cell_size in [8, 1, 13, 64] {
            check_round_trip(&volume, cell_size);
        }
    }
}

#[test]
fn round_trips_a_scene_cell_by_cell() {
    let scene = make_scene("capsid", 48).unwrap();
    let source = SceneSource::new(scene.clone(), 8).unwrap();
    let file = TempPath::new("scene");
    let summary = write(&source, &file.0);
    let store = StoreSource::open(&file.0).unwrap();
    // Several threads read at once, as the renderer does.
    let ids: Vec<CellId> = source.grid().ids().collect();
    ids.par_iter().for_each(|&id| {
        let want = source.load_cell(id).unwrap();
        assert_eq!(store.load_cell(id).unwrap(), want, "{id}");
        assert_eq!(store.cell_range(id), want.range, "{id}");
    });
    assert!(
        summary.cells_constant > 0 && summary.cells_stored > 0,
        "{summary:?}"
    );
    assert_eq!(
        read_whole_volume(&store).unwrap(),
        scene_volume(scene.as_ref())
    );
    assert!(
        store.describe().contains("capsid 48x48x48 u8"),
        "{}",
        store.describe()
    );
}

#[test]
fn constant_cells_are_not_stored_and_need_no_io() {
    // A zero volume with one random ball: most cells are constant.
    let dims = UVec3::new(40, 40, 40);
    let mut state = 1;
    let data = (0..voxel_count(dims))
        .map(|i| {
            let (x, y, z) = (i % 40, (i / 40) % 40, i / 1600);
            let d2 = [x, y, z]
                .iter()
                .map(|&c| (c as i64 - 20).pow(2))
                .sum::<i64>();
            if d2 < 36 {
                splitmix(&mut state) as u8
            } else {
                0
            }
        })
        .collect();
    let volume = Volume::new(dims, Vec3::ONE, VoxelData::U8(data)).unwrap();
    let source = VolumeSource::new(Arc::new(volume.clone()), 8, "ball").unwrap();
    let file = TempPath::new("constant");
    let summary = write(&source, &file.0);
    assert_eq!((summary.cells_total, summary.cells_stored), (125, 27));
    assert_eq!(summary.cells_constant, 98);

    // Storing the constant cells as frames would have cost this much more.
    let grid = source.grid();
    let constant_frame = zstd::bulk::compress(&vec![0u8; grid.block_voxels()], ZSTD_LEVEL)
        .unwrap()
        .len() as u64;
    let stored = (HEADER_BYTES + source.describe().len()) as u64
        + summary.compressed_bytes
        + 98 * constant_frame
        + 125 * ENTRY_BYTES as u64;
    assert!(summary.file_bytes < stored, "{summary:?}");

    // With the data region cut away after opening, constant cells still
    // load (from the index alone) and stored cells fail, naming the cell.
    let store = StoreSource::open(&file.0).unwrap();
    let keep = HEADER_BYTES as u64 + store.name().len() as u64;
    std::fs::OpenOptions::new()
        .write(true)
        .open(&file.0)
        .unwrap()
        .set_len(keep)
        .unwrap();
    for id in grid.ids() {
        match store.load_cell(id) {
            Ok(cell) => {
                assert_eq!(store.constant_value(id), Some(0.0), "{id}");
                assert_eq!(cell, cut_cell(&volume, &grid, id), "{id}");
            }
            Err(e) => {
                assert_eq!(store.constant_value(id), None, "{id}");
                let text = e.to_string();
                assert!(
                    text.contains(&format!("truncated: the data of {id} needs")),
                    "{text}"
                );
                assert!(text.starts_with(&file.0.display().to_string()), "{text}");
            }
        }
    }
}

#[test]
fn writing_is_deterministic_whatever_the_thread_count() {
    let scene = make_scene("capsid", 40).unwrap();
    let source = SceneSource::new(scene, 8).unwrap();
    let (a, b) = (TempPath::new("det-a"), TempPath::new("det-b"));
    write(&source, &a.0);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    pool.install(|| write(&source, &b.0));
    assert_eq!(std::fs::read(&a.0).unwrap(), std::fs::read(&b.0).unwrap());
}

/// A scene source that fails on one cell.
#[derive(Debug)]
struct FailingSource(SceneSource, CellId);

impl CellSource for FailingSource {
    fn grid(&self) -> CellGrid {
        self.0.grid()
    }
    fn voxel_type(&self) -> VoxelType {
        self.0.voxel_type()
    }
    fn spacing(&self) -> Vec3 {
        self.0.spacing()
    }
    fn cell_range(&self, id: CellId) -> ValueRange {
        self.0.cell_range(id)
    }
    fn load_cell(&self, id: CellId) -> Result<CellData, SourceError> {
        if id == self.1 {
            return Err(SourceError::Store {
                path: "upstream".into(),
                message: "disk on fire".into(),
            });
        }
        self.0.load_cell(id)
    }
    fn describe(&self) -> String {
        "failing".into()
    }
}

#[test]
fn a_failed_write_leaves_no_file_behind() {
    let dir = TempPath::new("dir");
    std::fs::create_dir(&dir.0).unwrap();
    let scene = make_scene("simple", 24).unwrap();
    let source = FailingSource(SceneSource::new(scene, 4).unwrap(), CellId(100));
    let path = dir.0.join("out.pvs");
    let err = write_store(&source, &path, &mut |_, _| {}).unwrap_err();
    let text = err
        .to_string()
        .replace(&path.display().to_string(), "<store>");
    expect!["<store>: the source failed to produce cell 100: upstream: disk on fire"]
        .assert_eq(&text);
    assert_eq!(std::fs::read_dir(&dir.0).unwrap().count(), 0);

    // A good write leaves exactly the store.
    write(&source.0, &path);
    let names: Vec<_> = std::fs::read_dir(&dir.0)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names, ["out.pvs"]);
}

#[test]
fn cell_errors_become_source_errors() {
    let volume = test_volume(UVec3::new(20, 8, 8), VoxelType::U16, 9);
    let source = VolumeSource::new(Arc::new(volume), 8, "t").unwrap();
    let file = TempPath::new("source-err");
    write(&source, &file.0);
    let store = StoreSource::open(&file.0).unwrap();
    assert!(matches!(
        store.load_cell(CellId(3)),
        Err(SourceError::Cell(crate::cell::CellError::NoSuchCell { .. }))
    ));
    let mut bytes = std::fs::read(&file.0).unwrap();
    let cell = stored_cells(&bytes)[0];
    let (offset, len) = frame_of(&bytes, cell);
    bytes[offset + len / 2] ^= 0x55;
    std::fs::write(&file.0, &bytes).unwrap();
    let store = StoreSource::open(&file.0).unwrap();
    match store.load_cell(CellId(cell as u32)) {
        Err(SourceError::Store { path, message }) => {
            assert_eq!(path, file.0.display().to_string());
            assert!(message.contains(&format!("cell {cell}")), "{message}");
        }
        other => panic!("expected a store error, got {other:?}"),
    }
}

fn get_u32(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes(b[at..at + 4].try_into().unwrap())
}

fn put_u32(b: &mut [u8], at: usize, v: u32) {
    b[at..at + 4].copy_from_slice(&v.to_le_bytes());
}

fn get_u64(b: &[u8], at: usize) -> u64 {
    u64::from_le_bytes(b[at..at + 8].try_into().unwrap())
}

fn put_u64(b: &mut [u8], at: usize, v: u64) {
    b[at..at + 8].copy_from_slice(&v.to_le_bytes());
}

fn put_f32(b: &mut [u8], at: usize, v: f32) {
    b[at..at + 4].copy_from_slice(&v.to_le_bytes());
}

/// Byte position of cell `i`'s index entry.
fn entry_at(b: &[u8], i: usize) -> usize {
    get_u64(b, 56) as usize + i * ENTRY_BYTES
}

/// Indices of the stored (non-constant) cells.
fn stored_cells(b: &[u8]) -> Vec<usize> {
    (0..get_u32(b, 52) as usize)
        .filter(|&i| get_u32(b, entry_at(b, i) + 12) == 0)
        .collect()
}

/// Offset and length of a stored cell's frame.
fn frame_of(b: &[u8], i: usize) -> (usize, usize) {
    let e = entry_at(b, i);
    (get_u64(b, e) as usize, get_u32(b, e + 8) as usize)
}

/// Recomputes the index and header checksums after an edit, so the
/// edit reaches the check it aims at.
fn reseal(b: &mut [u8]) {
    let index = get_u64(b, 56) as usize;
    let end = index.saturating_add(get_u32(b, 52) as usize * ENTRY_BYTES);
    if end <= b.len() {
        let sum = checksum(&b[index..end]);
        put_u64(b, 80, sum);
    }
    let name_end = HEADER_BYTES + get_u32(b, 72) as usize;
    let sum = header_checksum(b, &b[HEADER_BYTES..name_end]);
    put_u64(b, 88, sum);
}

/// Moves the index back to make room for `frame` as cell `i`'s data.
fn replace_frame(b: &mut Vec<u8>, i: usize, frame: &[u8], block_checksum: u64) {
    let index = get_u64(b, 56) as usize;
    let mut out = b[..index].to_vec();
    out.extend_from_slice(frame);
    out.extend_from_slice(&b[index..]);
    put_u64(&mut out, 56, (index + frame.len()) as u64);
    let e = entry_at(&out, i);
    put_u64(&mut out, e, index as u64);
    put_u32(&mut out, e + 8, frame.len() as u32);
    put_u64(&mut out, e + 24, block_checksum);
    reseal(&mut out);
    *b = out;
}

/// The first error opening the store, reading each cell, or
/// reassembling it, with the path shown as `<store>`.
fn first_error(path: &Path) -> String {
    let text = match StoreSource::open(path) {
        Err(e) => e.to_string(),
        Ok(store) => match store
            .grid()
            .ids()
            .map(|id| store.read_cell(id))
            .find_map(Result::err)
        {
            Some(e) => e.to_string(),
            None => match read_whole_volume(&store) {
                Err(e) => e.to_string(),
                Ok(_) => "no error".into(),
            },
        },
    };
    text.replace(&path.display().to_string(), "<store>")
}

/// Applies `corrupt` to a copy of `base` and checks the error it causes.
fn check(base: &[u8], corrupt: impl FnOnce(&mut Vec<u8>), expect: Expect) {
    let mut bytes = base.to_vec();
    corrupt(&mut bytes);
    let file = TempPath::new("corrupt");
    std::fs::write(&file.0, &bytes).unwrap();
    expect.assert_eq(&first_error(&file.0));
}

fn base_store(ty: VoxelType) -> Vec<u8> {
    let volume = test_volume(UVec3::new(37, 20, 9), ty, 5);
    let source = VolumeSource::new(Arc::new(volume), 8, "base").unwrap();
    let file = TempPath::new("base");
    write(&source, &file.0);
    std::fs::read(&file.0).unwrap()
}

/// An edit followed by [`reseal`].
fn resealed(edit: impl FnOnce(&mut Vec<u8>)) -> impl FnOnce(&mut Vec<u8>) {
    move |b| {
        edit(b);
        reseal(b);
    }
}

/// Sets a u32 field of cell `i`'s index entry, resealed.
fn entry_u32(i: usize, field: usize, v: u32) -> impl FnOnce(&mut Vec<u8>) {
    resealed(move |b| {
        let e = entry_at(b, i);
        put_u32(b, e + field, v);
    })
}

/// Sets a u64 field of cell `i`'s index entry, resealed.
fn entry_u64(i: usize, field: usize, v: u64) -> impl FnOnce(&mut Vec<u8>) {
    resealed(move |b| {
        let e = entry_at(b, i);
        put_u64(b, e + field, v);
    })
}

#[test]
fn bad_headers_are_named() {
    let base = base_store(VoxelType::U16);
    let len = base.len();
    check(&base, |_| {}, expect!["no error"]);
    check(
        &base,
        |b| b[0] ^= 0xff,
        expect![[
            r#"<store>: not a paravol store (it starts with [af, 41, 52, 41, 56, 4f, 4c, 53], not the magic "PARAVOLS")"#
        ]],
    );
    check(
        &base,
        |b| b.truncate(5),
        expect![[
            r#"<store>: not a paravol store (it starts with [50, 41, 52, 41, 56], not the magic "PARAVOLS")"#
        ]],
    );
    check(
        &base,
        |b| put_u32(b, 8, 2),
        expect!["<store>: store format version 2 is not supported (this build reads version 1)"],
    );
    check(
        &base,
        |b| b.truncate(40),
        expect![
            "<store>: truncated: the header needs the file to reach byte 96, but it has 40 bytes"
        ],
    );
    check(
        &base,
        |b| b[30] ^= 1,
        expect![
            "<store>: checksum mismatch in the header: stored 79a7bb9bf3768ed5, computed c235da7d2053b22e"
        ],
    );
    check(
        &base,
        |b| put_u32(b, 72, 1 << 20),
        expect!["<store>: bad header: name length 1048576 is more than the limit 4096"],
    );
    check(
        &base,
        |b| put_u32(b, 12, 64),
        expect!["<store>: bad header: header size 64 is not 96"],
    );
    check(
        &base,
        resealed(|b| put_u32(b, 16, 0)),
        expect![
            "<store>: bad header: invalid dimensions 0 x 20 x 9: every axis must be at least 1"
        ],
    );
    let huge = |b: &mut Vec<u8>| (16..28).step_by(4).for_each(|at| put_u32(b, at, 65536));
    check(
        &base,
        resealed(huge),
        expect![
            "<store>: bad header: invalid dimensions 65536 x 65536 x 65536: 281474976710656 voxels is more than the limit 68719476736"
        ],
    );
    check(
        &base,
        resealed(|b| put_u32(b, 44, 9)),
        expect![
            "<store>: bad header: the header says 30 cells, but 37x20x9 voxels in cells of 9 make 15"
        ],
    );
    check(
        &base,
        resealed(|b| put_u32(b, 44, 0)),
        expect![
            "<store>: bad header: cell size 0 is invalid: it must be between 1 and 1024 voxels"
        ],
    );
    check(
        &base,
        resealed(|b| put_u32(b, 52, 31)),
        expect![
            "<store>: bad header: the header says 31 cells, but 37x20x9 voxels in cells of 8 make 30"
        ],
    );
    check(
        &base,
        resealed(|b| put_u32(b, 40, 7)),
        expect!["<store>: bad header: unknown voxel type code 7"],
    );
    check(
        &base,
        resealed(|b| put_u32(b, 48, 3)),
        expect!["<store>: bad header: apron 3 differs from the 2 this build uses"],
    );
    check(
        &base,
        resealed(|b| put_f32(b, 28, -1.0)),
        expect!["<store>: bad header: spacing [-1.0, 1.0, 2.5] is not positive and finite"],
    );
    check(
        &base,
        resealed(|b| put_f32(b, 68, f32::NAN)),
        expect![
            "<store>: bad header: whole-volume value range: [30, NaN] is not an ordered range of finite u16 values"
        ],
    );
    check(
        &base,
        resealed(|b| put_f32(b, 68, 70000.0)),
        expect![
            "<store>: bad header: whole-volume value range: [30, 70000] is not an ordered range of finite u16 values"
        ],
    );
    check(
        &base,
        resealed(|b| put_f32(b, 68, 65000.0)),
        expect![
            "<store>: bad header: whole-volume value range [30, 65000] differs from the cells' union [30, 65511]"
        ],
    );
    check(
        &base,
        resealed(|b| b[HEADER_BYTES] = 0xff),
        expect!["<store>: bad header: the name is not UTF-8"],
    );
    check(
        &base,
        |b| b.truncate(len - 7),
        expect![
            "<store>: truncated: the cell index needs the file to reach byte 23826, but it has 23819 bytes"
        ],
    );
    check(
        &base,
        |b| b.truncate(HEADER_BYTES + 20),
        expect![
            "<store>: truncated: the cell index needs the file to reach byte 23826, but it has 116 bytes"
        ],
    );
    check(
        &base,
        |b| b.extend_from_slice(&[0; 3]),
        expect![
            "<store>: bad cell index: 3 trailing bytes after the index, which should end the file"
        ],
    );
    let past_end = len as u64 + 1000;
    check(
        &base,
        resealed(|b| put_u64(b, 56, past_end)),
        expect![
            "<store>: truncated: the cell index needs the file to reach byte 26026, but it has 23826 bytes"
        ],
    );
    check(
        &base,
        resealed(|b| put_u64(b, 56, 10)),
        expect![
            "<store>: bad cell index: index offset 10 lies inside the header (which ends at 112)"
        ],
    );
    check(
        &base,
        resealed(|b| put_u64(b, 56, u64::MAX - 8)),
        expect!["<store>: bad cell index: index offset 18446744073709551607 is absurd"],
    );
}

#[test]
fn bad_index_entries_are_named() {
    let base = base_store(VoxelType::U16);
    let len = base.len() as u64;
    let stored = stored_cells(&base);
    let (s0, s1) = (stored[0], stored[1]);
    let c0 = (0..30).find(|i| !stored.contains(i)).unwrap();
    assert_eq!((s0, s1, c0), (1, 2, 0));
    let (offset0, _) = frame_of(&base, s0);
    let range_byte = entry_at(&base, s0) + 17;
    check(
        &base,
        |b| b[range_byte] ^= 1,
        expect![
            "<store>: checksum mismatch in the cell index: stored 2c372ac5befc8085, computed b99d4fd57270267f"
        ],
    );
    check(
        &base,
        entry_u64(s0, 0, len + 100),
        expect![
            "<store>: bad cell index: cell 1: data at bytes 23926..24361 lies outside the file (cell data is 112..22626, the file has 23826 bytes)"
        ],
    );
    check(
        &base,
        entry_u64(s0, 0, 10),
        expect![
            "<store>: bad cell index: cell 1: data at bytes 10..445 lies outside the cell data region (cell data is 112..22626, the file has 23826 bytes)"
        ],
    );
    check(
        &base,
        entry_u64(s0, 0, u64::MAX - 2),
        expect![
            "<store>: bad cell index: cell 1: data at bytes 18446744073709551613..18446744073709551615 lies outside the file (cell data is 112..22626, the file has 23826 bytes)"
        ],
    );
    check(
        &base,
        entry_u32(s0, 8, u32::MAX),
        expect![
            "<store>: bad cell index: cell 1: compressed length 4294967295 is absurd for a 3456-byte block (at most 3531)"
        ],
    );
    check(
        &base,
        entry_u32(s0, 8, 0),
        expect![
            "<store>: bad cell index: cell 1: compressed length 0 is absurd for a 3456-byte block (at most 3531)"
        ],
    );
    check(
        &base,
        entry_u64(s1, 0, offset0 as u64 + 1),
        expect!["<store>: bad cell index: the data of cell 1 and cell 2 overlap"],
    );
    check(
        &base,
        entry_u32(s0, 12, 7),
        expect!["<store>: bad cell index: cell 1: unknown cell kind 7"],
    );
    check(
        &base,
        entry_u32(s0, 36, 1),
        expect!["<store>: bad cell index: cell 1: reserved field is 1 instead of 0"],
    );
    check(
        &base,
        entry_u32(s0, 32, 1),
        expect!["<store>: bad cell index: cell 1: a stored cell has a constant value"],
    );
    check(
        &base,
        entry_u32(c0, 32, 0x1_0000),
        expect!["<store>: bad cell index: cell 0: constant bits 0x10000 are not a valid u16 value"],
    );
    check(
        &base,
        entry_u32(c0, 32, 301),
        expect![
            "<store>: bad cell index: cell 0: a constant cell of value 301 has range [300, 300]"
        ],
    );
    check(
        &base,
        entry_u64(c0, 24, 5),
        expect![
            "<store>: bad cell index: cell 0: a constant cell has an offset, length or checksum"
        ],
    );
    check(
        &base,
        entry_u32(s0, 16, f32::NAN.to_bits()),
        expect![
            "<store>: bad cell index: cell 1: footprint value range: [NaN, 65466] is not an ordered range of finite u16 values"
        ],
    );
    let min0 = f32::from_le_bytes(base[entry_at(&base, s0) + 16..][..4].try_into().unwrap());
    check(
        &base,
        entry_u32(s0, 16, (min0 + 1.0).to_bits()),
        expect![
            "<store>: cell 1: footprint range [300, 65466] differs from the index's [301, 65466]"
        ],
    );
}

#[test]
fn bad_cell_data_is_named() {
    let base = base_store(VoxelType::U16);
    let s0 = stored_cells(&base)[0];
    let block_bytes = 12 * 12 * 12 * 2;
    let flip = |at: fn(usize) -> usize| {
        move |b: &mut Vec<u8>| {
            let (offset, len) = frame_of(b, s0);
            b[offset + at(len)] ^= 0x55;
        }
    };
    check(
        &base,
        flip(|len| len / 2),
        expect![
            "<store>: checksum mismatch in cell 1: stored abeef2d505e3fa13, computed 8876712363964741"
        ],
    );
    check(
        &base,
        flip(|_| 0),
        expect!["<store>: cell 1: its data does not start with a zstd frame header"],
    );
    check(
        &base,
        flip(|len| len - 1),
        expect![
            "<store>: cell 1: its zstd data is corrupt or expands past the 3456-byte block (zstd: Destination buffer is too small)"
        ],
    );

    // Bombs: frames that expand far past a block, with and without a
    // declared content size.
    let zeros = vec![0u8; 16 << 20];
    let declared = zstd::bulk::compress(&zeros, 1).unwrap();
    let undeclared = zstd::stream::encode_all(&zeros[..], 1).unwrap();
    assert!(matches!(
        zstd::zstd_safe::get_frame_content_size(&undeclared),
        Ok(None)
    ));
    assert!(declared.len() < zstd::compress_bound(block_bytes));
    assert!(undeclared.len() < zstd::compress_bound(block_bytes));
    check(
        &base,
        |b| replace_frame(b, s0, &declared, 0),
        expect![
            "<store>: cell 1: its zstd frame declares 16777216 bytes but a block is 3456 bytes"
        ],
    );
    check(
        &base,
        |b| replace_frame(b, s0, &undeclared, 0),
        expect![
            "<store>: cell 1: its zstd data is corrupt or expands past the 3456-byte block (zstd: Destination buffer is too small)"
        ],
    );

    // Frames of the wrong size, and two frames back to back.
    let short = zstd::bulk::compress(&zeros[..block_bytes - 2], 1).unwrap();
    check(
        &base,
        |b| replace_frame(b, s0, &short, 0),
        expect!["<store>: cell 1: its zstd frame declares 3454 bytes but a block is 3456 bytes"],
    );
    let mut encoder = zstd::stream::Encoder::new(Vec::new(), 1).unwrap();
    encoder.include_contentsize(false).unwrap();
    encoder.write_all(&zeros[..block_bytes - 2]).unwrap();
    let short = encoder.finish().unwrap();
    assert!(matches!(
        zstd::zstd_safe::get_frame_content_size(&short),
        Ok(None)
    ));
    check(
        &base,
        |b| replace_frame(b, s0, &short, 0),
        expect!["<store>: cell 1: it decompresses to 3454 bytes but a block is 3456 bytes"],
    );
    let block = zstd::bulk::compress(&zeros[..block_bytes], 1).unwrap();
    let double = [block.clone(), block.clone()].concat();
    check(
        &base,
        |b| replace_frame(b, s0, &double, 0),
        expect![
            "<store>: cell 1: its zstd data is corrupt or expands past the 3456-byte block (zstd: Destination buffer is too small)"
        ],
    );

    // A valid frame whose data disagrees with the index's range.
    let sum = checksum(&zeros[..block_bytes]);
    check(
        &base,
        |b| replace_frame(b, s0, &block, sum),
        expect!["<store>: cell 1: footprint range [0, 0] differs from the index's [300, 65466]"],
    );
}

#[test]
fn non_finite_f32_cells_are_rejected() {
    let base = base_store(VoxelType::F32);
    let s0 = stored_cells(&base)[0];
    let file = TempPath::new("nan");
    std::fs::write(&file.0, &base).unwrap();
    let cell = StoreSource::open(&file.0)
        .unwrap()
        .read_cell(CellId(s0 as u32))
        .unwrap();
    let with = |bad: f32| {
        let mut voxels = cell.voxels.clone();
        if let VoxelData::F32(v) = &mut voxels {
            v[5] = bad;
        }
        let bytes = voxels.to_le_bytes();
        let frame = zstd::bulk::compress(&bytes, 1).unwrap();
        let sum = checksum(&bytes);
        move |b: &mut Vec<u8>| replace_frame(b, s0, &frame, sum)
    };
    check(
        &base,
        with(f32::NAN),
        expect!["<store>: cell 1: block voxel 5 is NaN: NaN and infinite voxels are rejected"],
    );
    check(
        &base,
        with(f32::INFINITY),
        expect!["<store>: cell 1: block voxel 5 is inf: NaN and infinite voxels are rejected"],
    );
    check(
        &base,
        with(f32::NEG_INFINITY),
        expect!["<store>: cell 1: block voxel 5 is -inf: NaN and infinite voxels are rejected"],
    );
}

/// Figures for capsid at 256^3 in cells of 16 (run with
/// `RUN_SLOW_TESTS=1 cargo test --release -p paravol-common capsid_256 -- --nocapture`).
#[test]
fn capsid_256_figures() {
    if std::env::var_os("RUN_SLOW_TESTS").is_none() {
        return;
    }
    let scene = make_scene("capsid", 256).unwrap();
    let source = SceneSource::new(scene, 16).unwrap();
    let ids: Vec<CellId> = source.grid().ids().collect();
    let start = Instant::now();
    ids.par_iter().for_each(|&id| {
        source.load_cell(id).unwrap();
    });
    let generate = start.elapsed();

    let file = TempPath::new("capsid256");
    let start = Instant::now();
    let summary = write(&source, &file.0);
    let write_time = start.elapsed();
    let start = Instant::now();
    let store = StoreSource::open(&file.0).unwrap();
    let open_time = start.elapsed();
    let start = Instant::now();
    ids.par_iter().for_each(|&id| {
        store.load_cell(id).unwrap();
    });
    let read_time = start.elapsed();
    for id in ids.iter().step_by(97) {
        assert_eq!(
            store.load_cell(*id).unwrap(),
            source.load_cell(*id).unwrap()
        );
    }
    eprintln!(
        "capsid 256 cell 16 on {} threads: {summary:?}\n\
         generating every cell {generate:?}, write_store {write_time:?}, \
         open {open_time:?}, load every cell {read_time:?}",
        rayon::current_num_threads()
    );
}
