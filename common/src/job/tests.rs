//! Tests of job specs: the documented examples, typed values, every
//! rejection naming its field, round trips, and proptests that no input
//! panics. Confinement to a data root is tested with `DataRoot` in the
//! `daemon` crate.

use std::path::{Path, PathBuf};

use expect_test::{Expect, expect};
use glam::UVec3;
use proptest::prelude::*;
use proptest::test_runner::{Config, TestRunner};

use super::*;
use crate::camera::{Axis, Projection, ViewPath};
use crate::cell::DEFAULT_CELL_SIZE;
use crate::format::test_util::{TempDir, temp_dir};
use crate::render::RenderSettings;
use crate::render::sample::Interp;
use crate::render::shading::Shading;
use crate::scene::{SceneSource, make_scene};
use crate::schedule::params::{AlgoParams, SchedulerKind};
use crate::source::CellSource;
use crate::store::{StoreSource, write_store};
use crate::tf::preset;

/// A small scene job.
const BASE: &str = r#"
[dataset]
scene = "simple"
size = 32
[path]
kind = "orbit"
axis = "y"
start_deg = 0.0
step_deg = 1.0
frames = 4
distance = 2.5
"#;

/// A small store job (the store made by [`data_root`]).
const STORE_BASE: &str = r#"
[dataset]
store = "volumes/small.pvs"
[path]
kind = "orbit"
axis = "x"
start_deg = 10.0
step_deg = 2.0
frames = 3
distance = 3.0
"#;

/// The example of the job-spec documentation, every field given.
const FULL: &str = r#"
name = "capsid rotation"            # optional, default derived from dataset
[dataset]
scene = "capsid"                    # built-in scene name
size = 256
[transfer_function]
preset = "capsid"
[image]
width = 256                         # default 256
height = 256
[camera]
projection = "orthographic"         # or "perspective"
zoom = 1.0
[path]
kind = "orbit"
axis = "y"
start_deg = 0.0
step_deg = 1.0
frames = 120
distance = 2.5
[sampling]
interp = "trilinear"                # or "nearest"
step = 1.0                          # voxels
shading = true
early_termination = 0.99
[execution]
algorithm = "auto"
tile_size = 16
cell_size = 16
cache_per_worker = "256MiB"
frames_per_phase = 10
prefetch_window = 4
transport = "grpc"
"#;

/// A keyframed store job with an inline transfer function.
const KEYED: &str = r#"
name = "fly-by"
[dataset]
store = "./volumes/small.pvs"
[transfer_function]
opacity = [[0, 0.0], [40, 0.0], [200, 0.5]]
color = [[0, 1.0, 0.5, 0.2], [255, 1.0, 1.0, 1.0]]
[image]
width = 40
height = 30
[camera]
projection = "perspective"
zoom = 1.5
[[path.keys]]
eye = [0.0, 0.0, 2.5]
frames = 3
[[path.keys]]
eye = [2.5, 0.0, 0.0]
jump = true
[[path.keys]]
eye = [0.0, 2.5, 0.5]
up = [0.0, 0.0, 1.0]
[path]
kind = "keyframes"
[sampling]
interp = "nearest"
step = 0.5
shading = false
early_termination = 1.0
[execution]
algorithm = "rayfront"
cache_per_worker = 1048576
transport = "quic"
"#;

/// A data root holding `volumes/small.pvs`: the simple scene, 24³ in 8³
/// cells.
fn data_root() -> TempDir {
    let dir = temp_dir("job");
    std::fs::create_dir_all(dir.join("volumes")).unwrap();
    let source = SceneSource::new(make_scene("simple", 24).unwrap(), 8).unwrap();
    write_store(&source, &dir.join("volumes/small.pvs"), &mut |_, _| {}).unwrap();
    dir
}

/// A test opener: `rel` under `root`, canonical, with no confinement (that
/// is `paravol_daemon::DataRoot`'s, tested there).
struct TestRoot(PathBuf);

impl DatasetOpener for TestRoot {
    fn locate(&self, field: &str, rel: &Path) -> Result<PathBuf, JobError> {
        self.0
            .join(rel)
            .canonicalize()
            .ok()
            .filter(|p| p.is_file())
            .ok_or_else(|| JobError::NotFound {
                field: field.to_string(),
                path: rel.display().to_string(),
            })
    }

    fn root(&self) -> Option<&Path> {
        Some(&self.0)
    }
}

fn at(root: &Path) -> TestRoot {
    TestRoot(root.to_path_buf())
}

/// What parsing and resolving `text` under `root` gives, with the root
/// written as `<root>`.
fn outcome(text: &str, root: &Path) -> String {
    match JobSpec::from_toml(text).and_then(|s| s.resolve(&at(root))) {
        Ok(job) => format!(
            "ok: {:?} {} frames {}x{} cell {} cache {} {:?} {}",
            job.name,
            job.frames(),
            job.width,
            job.height,
            job.cell_size,
            ByteSize(job.params.cache_bytes),
            job.params.kind,
            job.transport.name()
        ),
        Err(e) => {
            let canonical = root.canonicalize().unwrap();
            e.to_string()
                .replace(&canonical.display().to_string(), "<root>")
                .replace(&root.display().to_string(), "<root>")
        }
    }
}

fn check(text: &str, expect: Expect) {
    let root = data_root();
    expect.assert_eq(&outcome(text, &root));
}

/// `base` with the first `from` replaced by `to`.
fn edit(base: &str, from: &str, to: &str) -> String {
    assert!(base.contains(from), "{from:?} is not in the spec");
    base.replacen(from, to, 1)
}

#[test]
fn accepts_the_documented_examples() {
    check(
        FULL,
        expect![[r#"ok: "capsid rotation" 120 frames 256x256 cell 16 cache 256 MiB Auto grpc"#]],
    );
    check(
        BASE,
        expect![[r#"ok: "simple 32" 4 frames 256x256 cell 32 cache 256 MiB Auto grpc"#]],
    );
    check(
        STORE_BASE,
        expect![[r#"ok: "small" 3 frames 256x256 cell 8 cache 256 MiB Auto grpc"#]],
    );
    check(
        KEYED,
        expect![[r#"ok: "fly-by" 5 frames 40x30 cell 8 cache 1 MiB RayFront quic"#]],
    );
}

#[test]
fn resolves_typed_values() {
    let root = data_root();
    let job = JobSpec::from_toml(KEYED)
        .unwrap()
        .resolve(&at(&root))
        .unwrap();
    let store_path = root.canonicalize().unwrap().join("volumes/small.pvs");
    assert_eq!(job.dataset, DatasetRef::Store { path: store_path });
    assert_eq!(job.dims, UVec3::splat(24));
    assert_eq!(job.settings.interp, Interp::Nearest);
    assert_eq!(job.settings.step_voxels, 0.5);
    assert_eq!(job.settings.shading, None);
    assert_eq!(job.settings.early_termination, 1.0);
    assert_eq!(job.tf.opacity, vec![[0.0, 0.0], [40.0, 0.0], [200.0, 0.5]]);
    assert!(
        job.cameras
            .iter()
            .all(|c| c.projection == Projection::Perspective)
    );
    assert_eq!(job.params.kind, SchedulerKind::RayFront);
    assert_eq!(job.params.cache_bytes, 1 << 20);
    assert_eq!(job.params.seed, AlgoParams::default().seed);

    let demo = demo_spec().resolve(&ScenesOnly).unwrap();
    assert_eq!(demo.frames(), 120);
    assert_eq!(demo_spec().frames(), 120);
    assert_eq!(
        demo.dataset,
        DatasetRef::Scene {
            name: "capsid".into(),
            size: 256
        }
    );
    assert_eq!(demo.tf, make_scene("capsid", 256).unwrap().preset());
    assert_eq!(demo.settings.shading, Some(Shading::default()));
    assert_eq!(demo.params.kind, SchedulerKind::Auto);
    assert_eq!(demo.transport, Transport::Grpc);
    // The cameras are the path's, around the scene's dims and spacing.
    let expected = ViewPath::orbit(Axis::Y, 0.0, 1.0, 120).cameras(
        demo.dims,
        demo.spacing,
        Projection::Orthographic,
        1.0,
    );
    assert_eq!(demo.cameras, expected);
}

#[test]
fn default_transfer_functions() {
    let root = data_root();
    let store = StoreSource::open(&root.join("volumes/small.pvs")).unwrap();
    let job = JobSpec::from_toml(STORE_BASE)
        .unwrap()
        .resolve(&at(&root))
        .unwrap();
    assert_eq!(job.tf, preset("soft", store.value_range()).unwrap());
    let named = edit(
        STORE_BASE,
        "[path]",
        "[transfer_function]\npreset = \"bone\"\n[path]",
    );
    let job = JobSpec::from_toml(&named)
        .unwrap()
        .resolve(&at(&root))
        .unwrap();
    assert_eq!(job.tf, preset("bone", store.value_range()).unwrap());
    let job = JobSpec::from_toml(BASE)
        .unwrap()
        .resolve(&at(&root))
        .unwrap();
    assert_eq!(job.tf, make_scene("simple", 32).unwrap().preset());
}

#[test]
fn to_toml_round_trips() {
    for text in [FULL, BASE, STORE_BASE, KEYED] {
        let spec = JobSpec::from_toml(text).unwrap();
        let again = JobSpec::from_toml(&spec.to_toml()).unwrap();
        assert_eq!(again, spec, "{}", spec.to_toml());
    }
    let demo = demo_spec();
    assert_eq!(JobSpec::from_toml(&demo.to_toml()).unwrap(), demo);
    expect![[r#"
        name = "capsid rotation"

        [dataset]
        scene = "capsid"
        size = 256

        [image]
        width = 256
        height = 256

        [camera]
        projection = "orthographic"
        zoom = 1.0

        [path]
        kind = "orbit"
        axis = "y"
        start_deg = 0.0
        step_deg = 1.0
        frames = 120
        distance = 2.5
        elevation_deg = 0.0

        [sampling]
        interp = "trilinear"
        step = 1.0
        shading = true
        early_termination = 0.99

        [execution]
        algorithm = "auto"
        tile_size = 16
        tiles_per_node = 32
        cache_per_worker = "256MiB"
        frames_per_phase = 10
        prefetch_window = 4
        transport = "grpc"
    "#]]
    .assert_eq(&demo.to_toml());
}

#[test]
fn resolution_is_deterministic() {
    // Two data roots holding the same file, as on two workers.
    let (a, b) = (data_root(), data_root());
    for text in [FULL, KEYED, STORE_BASE] {
        let spec = JobSpec::from_toml(text).unwrap();
        let (ja, jb) = (
            spec.resolve(&at(&a)).unwrap(),
            spec.resolve(&at(&b)).unwrap(),
        );
        let bits = |job: &ResolvedJob| -> Vec<[u32; 11]> {
            job.cameras
                .iter()
                .map(|c| {
                    let [e0, e1, e2] = bits3(c.eye);
                    let [t0, t1, t2] = bits3(c.target);
                    let [u0, u1, u2] = bits3(c.up);
                    [
                        e0,
                        e1,
                        e2,
                        t0,
                        t1,
                        t2,
                        u0,
                        u1,
                        u2,
                        c.fov_y_deg.to_bits(),
                        c.ortho_height.to_bits(),
                    ]
                })
                .collect()
        };
        assert_eq!(bits(&ja), bits(&jb));
        assert_eq!(bits(&ja), bits(&spec.resolve(&at(&a)).unwrap()));
        // Everything but the store's own path is identical.
        let strip = |mut job: ResolvedJob| {
            job.dataset = DatasetRef::Scene {
                name: String::new(),
                size: 0,
            };
            job
        };
        assert_eq!(strip(ja), strip(jb));
    }
}

#[test]
fn open_source_opens_the_resolved_dataset() {
    let root = data_root();
    let job = JobSpec::from_toml(STORE_BASE)
        .unwrap()
        .resolve(&at(&root))
        .unwrap();
    let source = job.open_source().unwrap();
    assert_eq!(source.grid().dims(), job.dims);
    assert_eq!(source.grid().cell_size(), 8);
    assert!(
        source.describe().contains("small.pvs"),
        "{}",
        source.describe()
    );

    let scene = JobSpec::from_toml(&edit(BASE, "[path]", "[path]"))
        .unwrap()
        .resolve(&at(&root))
        .unwrap();
    let source = scene.open_source().unwrap();
    assert_eq!(source.grid().cell_size(), DEFAULT_CELL_SIZE);
    assert_eq!(source.grid().dims(), scene.dims);

    // A store replaced after resolution is refused, not silently used.
    let other = SceneSource::new(make_scene("simple", 24).unwrap(), 12).unwrap();
    let path = root.join("volumes/small.pvs");
    std::fs::remove_file(&path).unwrap();
    write_store(&other, &path, &mut |_, _| {}).unwrap();
    let err = job.open_source().unwrap_err().to_string();
    assert!(err.starts_with("dataset.store: "), "{err}");
    assert!(err.contains("changed since the job was resolved"), "{err}");
}

#[test]
fn rejects_bad_datasets() {
    check(
        &edit(BASE, "scene = \"simple\"", "scene = \"blob\""),
        expect![[r#"dataset.scene: unknown scene "blob" (known: simple, capsid, density, head)"#]],
    );
    check(
        &edit(BASE, "size = 32", "size = 0"),
        expect![[r#"dataset.size: 0 must be between 1 and 4096"#]],
    );
    check(
        &edit(BASE, "size = 32", "size = 4097"),
        expect![[r#"dataset.size: 4097 must be between 1 and 4096"#]],
    );
    check(
        &edit(BASE, "size = 32", "store = \"volumes/small.pvs\""),
        expect![[r#"dataset: give exactly one of `scene` and `store`, not both"#]],
    );
    check(
        &edit(BASE, "scene = \"simple\"\nsize = 32", ""),
        expect!["dataset: give a built-in `scene`, a `store` path or a volume `file`"],
    );
    check(
        &edit(STORE_BASE, "[path]", "[execution]\ncell_size = 16\n[path]"),
        expect![[
            r#"execution.cell_size: 16 differs from the store's cell size 8: a store keeps the cell size it was written with (leave cell_size out, or convert again with --cell 16)"#
        ]],
    );
    check(
        &edit(STORE_BASE, "[path]", "[execution]\ncell_size = 8\n[path]"),
        expect![[r#"ok: "small" 3 frames 256x256 cell 8 cache 256 MiB Auto grpc"#]],
    );
    check(
        &edit(STORE_BASE, "[dataset]", "[dataset]\nsize = 24"),
        expect![[r#"dataset.size: applies only to a scene (a store has its own dims)"#]],
    );
    check(
        &edit(
            &edit(BASE, "size = 32", "size = 4096"),
            "[path]",
            "[execution]\ncell_size = 1\n[path]",
        ),
        expect![[
            r#"execution.cell_size: 1 cuts the 4096x4096x4096 volume into 68719476736 cells; at most 16777216 are allowed (use larger cells)"#
        ]],
    );
}

#[test]
fn confines_store_paths_to_the_data_root() {
    let store = |path: &str| edit(STORE_BASE, "volumes/small.pvs", path);
    check(
        &store("/etc/passwd.pvs"),
        expect![[
            r#"dataset.store: "/etc/passwd.pvs" is outside the data root <root> (it is absolute; give a path relative to the data root)"#
        ]],
    );
    check(
        &store("../../etc/passwd.pvs"),
        expect![[
            r#"dataset.store: "../../etc/passwd.pvs" is outside the data root <root> (it has a `..` component)"#
        ]],
    );
    check(
        &store("../../etc/passwd"),
        expect![[
            r#"dataset.store: "../../etc/passwd" is outside the data root <root> (it has a `..` component)"#
        ]],
    );
    check(
        &store("volumes/../volumes/small.pvs"),
        expect![[
            r#"dataset.store: "volumes/../volumes/small.pvs" is outside the data root <root> (it has a `..` component)"#
        ]],
    );
    check(
        &store("volumes/x.pvs"),
        expect![[r#"dataset.store: volumes/x.pvs does not exist under the data root"#]],
    );
    check(
        &store("volumes/head.raw"),
        expect![[
            r#"dataset.store: "volumes/head.raw" is not a bricked store: its name must end in .pvs (convert a volume with `paravol convert`)"#
        ]],
    );
    check(
        &store(""),
        expect![[
            r#"dataset.store: "" is not a bricked store: its name must end in .pvs (convert a volume with `paravol convert`)"#
        ]],
    );
    // from_toml leaves the store path to resolve, which names the root;
    // validate checks its shape without one.
    let spec = JobSpec::from_toml(&store("../x.pvs")).unwrap();
    let err = spec.validate().unwrap_err();
    expect![[r#"dataset.store: "../x.pvs" is outside the data root (it has a `..` component)"#]]
        .assert_eq(&err.to_string());

    let root = data_root();
    std::fs::write(root.join("volumes/bad.pvs"), b"not a store at all").unwrap();
    expect![[r#"dataset.store: <root>/volumes/bad.pvs: not a paravol store (it starts with [6e, 6f, 74, 20, 61, 20, 73, 74], not the magic "PARAVOLS")"#]]
        .assert_eq(&outcome(&store("volumes/bad.pvs"), &root));
    // The scenes-only opener confines nothing, so it opens nothing.
    let err = JobSpec::from_toml(STORE_BASE)
        .unwrap()
        .resolve(&ScenesOnly)
        .unwrap_err()
        .to_string();
    assert!(err.contains("built-in scenes only"), "{err}");
}

#[test]
fn rejects_out_of_range_numbers() {
    let with = |table: &str| format!("{BASE}{table}\n");
    check(
        &with("[image]\nwidth = 0"),
        expect![[r#"image.width: 0 must be between 1 and 16384"#]],
    );
    check(
        &with("[image]\nheight = 16385"),
        expect![[r#"image.height: 16385 must be between 1 and 16384"#]],
    );
    check(
        &with("[image]\nwidth = -3"),
        expect![[r#"image.width: invalid value: integer `-3`, expected u32 (line 13, column 9)"#]],
    );
    check(
        &with("[image]\nwidth = \"wide\""),
        expect![[r#"image.width: invalid type: string "wide", expected u32 (line 13, column 9)"#]],
    );
    check(
        &with("[execution]\ntile_size = 0"),
        expect![[r#"execution.tile_size: 0 must be between 1 and 1024"#]],
    );
    check(
        &with("[execution]\ntile_size = 1025"),
        expect![[r#"execution.tile_size: 1025 must be between 1 and 1024"#]],
    );
    check(
        &with("[execution]\ncell_size = 0"),
        expect![[r#"execution.cell_size: 0 must be between 1 and 256"#]],
    );
    check(
        &with("[execution]\ncell_size = 257"),
        expect![[r#"execution.cell_size: 257 must be between 1 and 256"#]],
    );
    check(
        &with("[sampling]\nstep = 0.001"),
        expect![[r#"sampling.step: 0.001 must be a finite number between 0.01 and 64 voxels"#]],
    );
    check(
        &with("[sampling]\nstep = 65"),
        expect![[r#"sampling.step: 65 must be a finite number between 0.01 and 64 voxels"#]],
    );
    check(
        &with("[sampling]\nstep = nan"),
        expect![[r#"sampling.step: NaN must be a finite number between 0.01 and 64 voxels"#]],
    );
    check(
        &with("[sampling]\nearly_termination = 0"),
        expect![[
            r#"sampling.early_termination: 0 must be a finite number above 0 (1 or more turns it off)"#
        ]],
    );
    check(
        &with("[sampling]\nearly_termination = -0.5"),
        expect![[
            r#"sampling.early_termination: -0.5 must be a finite number above 0 (1 or more turns it off)"#
        ]],
    );
    check(
        &with("[sampling]\nearly_termination = nan"),
        expect![[
            r#"sampling.early_termination: NaN must be a finite number above 0 (1 or more turns it off)"#
        ]],
    );
    check(
        &with("[camera]\nzoom = 0"),
        expect![[r#"camera.zoom: 0 must be a finite number above 0 and below 10000"#]],
    );
    check(
        &with("[camera]\nzoom = -2"),
        expect![[r#"camera.zoom: -2 must be a finite number above 0 and below 10000"#]],
    );
    check(
        &with("[camera]\nzoom = inf"),
        expect![[r#"camera.zoom: inf must be a finite number above 0 and below 10000"#]],
    );
    check(
        &with("[camera]\nzoom = nan"),
        expect![[r#"camera.zoom: NaN must be a finite number above 0 and below 10000"#]],
    );
    check(
        &with("[execution]\nframes_per_phase = 0"),
        expect![[r#"execution.frames_per_phase: 0 must be between 1 and 1000"#]],
    );
    check(
        &with("[execution]\nframes_per_phase = 1001"),
        expect![[r#"execution.frames_per_phase: 1001 must be between 1 and 1000"#]],
    );
    check(
        &with("[execution]\ntiles_per_node = 1025"),
        expect![[r#"execution.tiles_per_node: 1025 must be between 0 and 1024"#]],
    );
    check(
        &with("[execution]\nprefetch_window = 1025"),
        expect![[r#"execution.prefetch_window: 1025 must be between 0 and 1024"#]],
    );
    check(
        &with("[execution]\nprefetch_window = 0"),
        expect![[r#"ok: "simple 32" 4 frames 256x256 cell 32 cache 256 MiB Auto grpc"#]],
    );
}

#[test]
fn rejects_bad_cache_sizes() {
    let with = |cache: &str| format!("{BASE}[execution]\ncache_per_worker = {cache}\n");
    check(
        &with("\"1KiB\""),
        expect![
            "execution.cache_per_worker: 1 KiB cannot hold one cell (one 32³ cell needs 182.5 KiB)"
        ],
    );
    check(
        &with("32255"),
        expect![
            "execution.cache_per_worker: 31.5 KiB cannot hold one cell (one 32³ cell needs 182.5 KiB)"
        ],
    );
    check(
        &with("32256"),
        expect![
            "execution.cache_per_worker: 31.5 KiB cannot hold one cell (one 32³ cell needs 182.5 KiB)"
        ],
    );
    check(
        &format!("{BASE}[execution]\ncell_size = 64\ncache_per_worker = \"1MiB\"\n"),
        expect![
            "execution.cache_per_worker: 1 MiB cannot hold one cell (one 64³ cell needs 1.2 MiB)"
        ],
    );
    check(
        &format!(
            "{BASE}[sampling]\nquality = \"preclassified\"\n[execution]\ncache_per_worker = \"1MiB\"\n"
        ),
        expect![
            "sampling.quality: preclassified cells need 1.6 MiB each (one 32³ cell); execution.cache_per_worker 1 MiB cannot hold one"
        ],
    );
    check(
        &format!(
            "{BASE}[sampling]\nquality = \"preclassified\"\n[execution]\ncache_per_worker = \"2MiB\"\n"
        ),
        expect![[r#"ok: "simple 32" 4 frames 256x256 cell 32 cache 2 MiB Auto grpc"#]],
    );
    check(
        &with("\"2TiB\""),
        expect![[r#"execution.cache_per_worker: 2 TiB is more than 1 TiB"#]],
    );
    check(
        &with("\"1 TiB\""),
        expect![[r#"ok: "simple 32" 4 frames 256x256 cell 32 cache 1 TiB Auto grpc"#]],
    );
    check(
        &with("-5"),
        expect![[r#"execution.cache_per_worker: -5 bytes is negative (line 13, column 20)"#]],
    );
    check(
        &with("\"256MB\""),
        expect![[r#"ok: "simple 32" 4 frames 256x256 cell 32 cache 256 MiB Auto grpc"#]],
    );
    check(
        &with("\"lots\""),
        expect![[
            r#"execution.cache_per_worker: "lots" is not a byte size: write a size like 4096, "64MB" or "1.5 GiB" (units B, KB/KiB, MB/MiB, GB/GiB, TB/TiB, all powers of 1024) (line 13, column 20)"#
        ]],
    );
    check(
        &with("\"99999999999999GiB\""),
        expect![[
            r#"execution.cache_per_worker: "99999999999999GiB" is too large a byte size (line 13, column 20)"#
        ]],
    );
    check(
        &with("1.5"),
        expect![[
            r#"execution.cache_per_worker: invalid type: floating point `1.5`, expected bytes as an integer or a string like "256MiB" (line 13, column 20)"#
        ]],
    );
    // A store's own cell size decides how much one cell needs.
    check(
        &format!("{STORE_BASE}[execution]\ncache_per_worker = 7000\n"),
        expect![
            "execution.cache_per_worker: 6.8 KiB cannot hold one cell (one 8³ cell needs 7 KiB)"
        ],
    );
}

#[test]
fn rejects_unknown_names() {
    let with = |table: &str| format!("{BASE}{table}\n");
    check(
        &with("[execution]\nalgorithm = \"fastest\""),
        expect![[
            r#"execution.algorithm: unknown variant `fastest`, expected one of `auto`, `cellflow`, `activeray`, `rayfront`, `scanline`, `spiral`, `hilbert` (line 13, column 13)"#
        ]],
    );
    check(
        &with("[execution]\ntransport = \"tcp\""),
        expect![[
            r#"execution.transport: unknown variant `tcp`, expected `grpc` or `quic` (line 13, column 13)"#
        ]],
    );
    check(
        &with("[sampling]\ninterp = \"cubic\""),
        expect![[
            r#"sampling.interp: unknown variant `cubic`, expected `nearest` or `trilinear` (line 13, column 10)"#
        ]],
    );
    check(
        &with("[sampling]\nquality = \"best\""),
        expect![[
            r#"sampling.quality: unknown variant `best`, expected one of `exact`, `preclassified`, `quantised` (line 13, column 11)"#
        ]],
    );
    check(
        &with("[camera]\nprojection = \"ortho\""),
        expect![[
            r#"camera.projection: unknown variant `ortho`, expected `orthographic` or `perspective` (line 13, column 14)"#
        ]],
    );
    check(
        &edit(BASE, "axis = \"y\"", "axis = \"w\""),
        expect!["path: unknown variant `w`, expected one of `x`, `y`, `z` (line 5, column 1)"],
    );
    check(
        &edit(BASE, "kind = \"orbit\"", "kind = \"spiral\""),
        expect![
            "path.kind: unknown variant `spiral`, expected `orbit` or `keyframes` (line 6, column 8)"
        ],
    );
    check(
        &with("[transfer_function]\npreset = \"rainbow\""),
        expect![[
            r#"transfer_function.preset: unknown preset "rainbow" (known: simple, capsid, density, head, bone, soft, labels)"#
        ]],
    );
}

#[test]
fn rejects_bad_transfer_functions() {
    let with = |table: &str| format!("{BASE}[transfer_function]\n{table}\n");
    check(
        &with("opacity = [[10, 0.0], [0, 0.5]]\ncolor = [[0, 1, 1, 1]]"),
        expect![[r#"transfer_function.opacity: point 1: points must be sorted by value"#]],
    );
    check(
        &with("opacity = [[0, 2.0]]\ncolor = [[0, 1, 1, 1]]"),
        expect![[r#"transfer_function.opacity: point 0: opacity must lie in [0, 1]"#]],
    );
    check(
        &with("opacity = [[0, 0.5]]\ncolor = [[0, 1, nan, 1]]"),
        expect![[r#"transfer_function.color: point 0: values must be finite"#]],
    );
    check(
        &with("opacity = []\ncolor = [[0, 1, 1, 1]]"),
        expect![[r#"transfer_function.opacity: needs at least one control point"#]],
    );
    check(
        &with("opacity = [[0, 0.5]]"),
        expect![[
            r#"transfer_function.color: missing: an inline transfer function needs both `opacity` and `color`"#
        ]],
    );
    check(
        &with("preset = \"bone\"\nopacity = [[0, 0.5]]"),
        expect![[
            r#"transfer_function: give either `preset` or inline `opacity` and `color`, not both"#
        ]],
    );
    check(
        &with(""),
        expect![[
            r#"transfer_function: give a `preset` or inline `opacity` and `color` (or leave the table out for the default)"#
        ]],
    );
    check(
        &with("opacity = [[0, 0.5], [1, 0.5, 7]]\ncolor = [[0, 1, 1, 1]]"),
        expect!["transfer_function.opacity: expected 2 numbers, found 3 (line 13, column 11)"],
    );
}

#[test]
fn rejects_bad_paths() {
    check(
        &edit(BASE, "frames = 4", "frames = 0"),
        expect![[r#"path.frames: 0 must be between 1 and 100000"#]],
    );
    check(
        &edit(BASE, "frames = 4", "frames = 100001"),
        expect![[r#"path.frames: 100001 must be between 1 and 100000"#]],
    );
    check(
        &edit(BASE, "distance = 2.5", "distance = -1"),
        expect![[r#"path: orbit distance -1: must be positive"#]],
    );
    check(
        &edit(BASE, "step_deg = 1.0", "step_deg = inf"),
        expect![[r#"path: orbit angles must be finite"#]],
    );
    check(
        &edit(BASE, "step_deg = 1.0", "step_deg = 3e38"),
        expect![[r#"path: frame 2: eye and target must be finite and distinct"#]],
    );
    check(
        &edit(BASE, "step_deg = 1.0\n", ""),
        expect!["path: missing field `step_deg` (line 5, column 1)"],
    );
    let keyed = |keys: &str| {
        format!("[dataset]\nscene = \"simple\"\nsize = 16\n[path]\nkind = \"keyframes\"\n{keys}")
    };
    check(
        &keyed("keys = []"),
        expect![[r#"path.keys: a keyframe path needs at least one key"#]],
    );
    check(
        &keyed("[[path.keys]]\neye = [1, 0]"),
        expect!["path: expected 3 numbers, found 2 (line 4, column 1)"],
    );
    check(
        &keyed("[[path.keys]]\neye = [1, 0, 0]\ntarget = [1, 0, 0]"),
        expect![[r#"path: keyframe 0: eye equals target"#]],
    );
    check(
        &keyed("[[path.keys]]\neye = [1, 0, 0]\nframes = 100001\n[[path.keys]]\neye = [0, 1, 0]"),
        expect![[r#"path.keys[0].frames: 100001 must be between 0 and 100000"#]],
    );
    check(
        &keyed(&"[[path.keys]]\neye = [1, 0, 0]\nframes = 60000\n".repeat(3)),
        expect![[r#"path.keys: the keyframes make 120001 frames; at most 100000 are allowed"#]],
    );
    check(
        &keyed(
            "[[path.keys]]\neye = [1, 0, 0]\nframes = 4000000000\n[[path.keys]]\neye = [0, 1, 0]",
        ),
        expect![[r#"path.keys[0].frames: 4000000000 must be between 0 and 100000"#]],
    );
}

#[test]
fn rejects_unknown_fields_naming_the_key() {
    check(
        &format!("nmae = \"x\"\n{BASE}"),
        expect![[
            r#"nmae: unknown field `nmae`, expected one of `name`, `dataset`, `transfer_function`, `image`, `camera`, `path`, `sampling`, `execution` (line 1, column 1)"#
        ]],
    );
    check(
        &edit(BASE, "size = 32", "sise = 32"),
        expect![
            "dataset.sise: unknown field `sise`, expected one of `scene`, `size`, `store`, `file` (line 4, column 1)"
        ],
    );
    check(
        &format!("{BASE}[image]\nwidht = 3\n"),
        expect![[
            r#"image.widht: unknown field `widht`, expected `width` or `height` (line 13, column 1)"#
        ]],
    );
    check(
        &format!("{BASE}[execution]\ncellsize = 3\n"),
        expect![
            "execution.cellsize: unknown field `cellsize`, expected one of `algorithm`, `tile_size`, `tiles_per_node`, `cell_size`, `cache_per_worker`, `frames_per_phase`, `prefetch_window`, `transport`, `out_of_core` (line 13, column 1)"
        ],
    );
    check(
        &format!("{BASE}[sampling]\nshade = true\n"),
        expect![[
            r#"sampling.shade: unknown field `shade`, expected one of `interp`, `step`, `shading`, `early_termination`, `quality` (line 13, column 1)"#
        ]],
    );
    check(
        &format!("{BASE}[camera]\nfov = 30\n"),
        expect![
            "camera.fov: unknown field `fov`, expected one of `projection`, `zoom`, `framing` (line 13, column 1)"
        ],
    );
    check(
        &format!("{BASE}[transfer_function]\npresets = \"bone\"\n"),
        expect![[
            r#"transfer_function.presets: unknown field `presets`, expected one of `preset`, `opacity`, `color` (line 13, column 1)"#
        ]],
    );
    check(
        &edit(BASE, "distance = 2.5", "distance = 2.5\nelevaton_deg = 5"),
        expect![
            "path: unknown field `elevaton_deg`, expected one of `axis`, `start_deg`, `step_deg`, `frames`, `distance`, `elevation_deg` (line 5, column 1)"
        ],
    );
    check(
        "[dataset]\nscene = \"simple\"\n[path]\nkind = \"keyframes\"\n[[path.keys]]\neyes = [1, 0, 0]\n",
        expect![[
            r#"path: unknown field `eyes`, expected one of `eye`, `target`, `up`, `frames`, `jump` (line 3, column 1)"#
        ]],
    );
    check(
        &edit(BASE, "[dataset]\nscene = \"simple\"\nsize = 32\n", ""),
        expect!["job spec: missing field `dataset`"],
    );
}

#[test]
fn rejects_malformed_toml_and_bad_names() {
    check(
        "[dataset\nscene = 1",
        expect![[r#"
            the job spec is not valid TOML: TOML parse error at line 1, column 9
              |
            1 | [dataset
              |         ^
            unclosed table, expected `]`"#]],
    );
    check(
        &format!("{BASE}[image]\nwidth = 3\nwidth = 4\n"),
        expect![[r#"
            the job spec is not valid TOML: TOML parse error at line 14, column 1
               |
            14 | width = 4
               | ^^^^^
            duplicate key"#]],
    );
    check(
        &format!("name = \"\"\n{BASE}"),
        expect![[r#"name: must have 1 to 200 characters, not only spaces"#]],
    );
    check(
        &format!("name = \"a\\u0007b\"\n{BASE}"),
        expect![[r#"name: must not contain control characters"#]],
    );
    let huge = format!("{BASE}# {}\n", "x".repeat(MAX_SPEC_BYTES));
    check(
        &huge,
        expect!["the job spec is 1048707 bytes long; at most 1048576 bytes are accepted"],
    );
}

#[test]
fn prepared_cell_bytes_match_the_planner() {
    assert_eq!(prepared_cell_bytes_for(16), 20 * 20 * 20 * 4 + 256);
    let source = SceneSource::new(make_scene("simple", 16).unwrap(), 8).unwrap();
    let grid = source.grid();
    let tf = make_scene("simple", 16).unwrap().preset();
    let cameras = ViewPath::orbit(Axis::Y, 0.0, 1.0, 1).cameras(
        grid.dims(),
        source.spacing(),
        Projection::Orthographic,
        1.0,
    );
    let plan = crate::schedule::plan::JobPlan::new(
        grid,
        source.spacing(),
        &|id| source.cell_range(id),
        &tf,
        &RenderSettings::default(),
        &cameras,
        8,
        8,
        4,
        &[crate::schedule::plan::NodeId(0)],
        AlgoParams::default(),
    )
    .unwrap();
    assert_eq!(plan.cell_bytes(), prepared_cell_bytes_for(8));
}

/// Texts spliced into specs by the mutation proptest.
const TOKENS: &[&str] = &[
    "0",
    "-1",
    "1e40",
    "nan",
    "inf",
    "4096",
    "100001",
    "\"",
    "'",
    "[",
    "]",
    "[[",
    "=",
    ".",
    "..",
    "/",
    "\n",
    "#",
    "{",
    "}",
    ",",
    "true",
    "\"../x.pvs\"",
    "\"/etc/x.pvs\"",
    "kind = \"keyframes\"\n",
    "[path]\n",
    "[[path.keys]]\neye = [0, 0, 0]\n",
    "x",
    "é",
    "\u{0}",
    "3e38",
    "\"1KiB\"",
    "frames = 0\n",
    "preset = \"soft\"\n",
    "\"volumes/small.pvs\"",
    "\"volumes/link.pvs\"",
    "\"dir.pvs\"",
    "scene",
    "store",
];

/// Values put in place of a line's value by the mutation proptest.
const VALUES: &[&str] = &[
    "0",
    "-1",
    "1",
    "2",
    "64",
    "257",
    "1000",
    "1024",
    "4096",
    "16385",
    "100001",
    "4294967296",
    "1e40",
    "3e38",
    "0.001",
    "nan",
    "inf",
    "-inf",
    "true",
    "\"\"",
    "\"x\"",
    "[]",
    "[0]",
    "[1, 2, 3]",
    "[[0, 0.5, 1]]",
    "[[0, 0.5]]",
    "\"../x.pvs\"",
    "\"/etc/x.pvs\"",
    "\"volumes/link.pvs\"",
    "\"dir.pvs\"",
    "\"volumes/small.pvs\"",
    "\"1KiB\"",
    "\"1TiB\"",
    "\"64MB\"",
    "\"volumes/small.raw\"",
    "\"volumes/small.nrrd\"",
    "\"soft\"",
    "\"keyframes\"",
    "\"orbit\"",
    "\"perspective\"",
    "\"nearest\"",
    "\"quic\"",
    "\"cellflow\"",
    "\"density\"",
    "\"head\"",
];

/// Applies `(op, position, token, length)` edits to `base`: splices on
/// chars, or a line's value replaced by one of [`VALUES`].
fn mutate(base: &str, edits: &[(u8, usize, usize, usize)]) -> String {
    let mut chars: Vec<char> = base.chars().collect();
    for &(op, pos, token, len) in edits {
        if op % 5 >= 3 {
            let text: String = chars.iter().collect();
            let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
            let n = lines.len().max(1);
            if let Some(line) = lines.get_mut(pos % n)
                && let Some(eq) = line.find(" = ")
            {
                line.truncate(eq + 3);
                line.push_str(VALUES[token % VALUES.len()]);
            }
            chars = lines.join("\n").chars().collect();
            continue;
        }
        let pos = pos % (chars.len() + 1);
        let token: Vec<char> = TOKENS[token % TOKENS.len()].chars().collect();
        match op % 5 {
            0 => {
                chars.splice(pos..pos, token);
            }
            1 => {
                let end = (pos + len % 12).min(chars.len());
                chars.drain(pos..end);
            }
            _ => {
                let end = (pos + 1).min(chars.len());
                chars.splice(pos..end, token);
            }
        }
    }
    chars.into_iter().collect()
}

/// Parsing, resolving and re-serialising never panic, and whatever
/// parses round-trips through `to_toml`.
fn never_panics(text: &str, root: &Path) {
    if let Ok(spec) = JobSpec::from_toml(text) {
        let again = JobSpec::from_toml(&spec.to_toml());
        assert_eq!(again.ok().as_ref(), Some(&spec), "{text}");
        let _ = spec.frames();
        if let Ok(job) = spec.resolve(&at(root)) {
            let _ = job.open_source();
        }
    }
}

/// Runs `cases` cases of `strategy` through [`never_panics`] on a fresh
/// runner (a runner counts its successes across runs).
fn run_cases<S: Strategy>(cases: u32, strategy: S, text: impl Fn(S::Value) -> String)
where
    S::Value: std::fmt::Debug,
{
    let root = data_root();
    #[cfg(unix)]
    {
        let outside = data_root();
        std::os::unix::fs::symlink(
            outside.join("volumes/small.pvs"),
            root.join("volumes/link.pvs"),
        )
        .unwrap();
    }
    std::fs::create_dir_all(root.join("dir.pvs")).unwrap();
    let mut runner = TestRunner::new(Config {
        cases,
        failure_persistence: None,
        ..Config::default()
    });
    runner
        .run(&strategy, |value| {
            never_panics(&text(value), &root);
            Ok(())
        })
        .unwrap();
}

#[test]
fn mutated_specs_never_panic() {
    let edit = (any::<u8>(), any::<usize>(), any::<usize>(), any::<usize>());
    let base = |i: usize| [FULL, BASE, STORE_BASE, KEYED][i];
    // Any edits, mostly breaking the syntax...
    run_cases(
        600,
        (0..4usize, proptest::collection::vec(edit, 1..6)),
        |(i, edits)| mutate(base(i), &edits),
    );
    // ...and values replaced, which mostly keep valid TOML and so reach
    // the checks and the resolution.
    let value_edit = (3u8..5, any::<usize>(), any::<usize>(), any::<usize>());
    run_cases(
        600,
        (0..4usize, proptest::collection::vec(value_edit, 1..3)),
        |(i, edits)| mutate(base(i), &edits),
    );
}

#[test]
fn random_bytes_never_panic() {
    run_cases(
        400,
        proptest::collection::vec(any::<u8>(), 0..400),
        |bytes| String::from_utf8_lossy(&bytes).into_owned(),
    );
    // Plain ASCII reaches the parser's deeper states more often.
    run_cases(400, "[ -~\n]{0,300}", |text: String| text);
}

/// A `dataset.file` job: the volume is read through `format`, cut into the
/// job's cells, and renders what the same volume as a store would.
#[test]
fn resolves_volume_files() {
    let root = data_root();
    let volume = crate::scene::scene_volume(make_scene("simple", 24).unwrap().as_ref());
    crate::format::write_raw(&volume, &root.join("volumes/small.raw")).unwrap();
    let file = |extra: &str| {
        edit(
            STORE_BASE,
            "store = \"volumes/small.pvs\"",
            &format!("file = \"volumes/small.raw\"{extra}"),
        )
    };
    expect![[r#"ok: "small" 3 frames 256x256 cell 32 cache 256 MiB Auto grpc"#]]
        .assert_eq(&outcome(&file(""), &root));
    let spec = JobSpec::from_toml(&edit(
        &file(""),
        "[path]",
        "[execution]\ncell_size = 8\n[path]",
    ))
    .unwrap();
    let (job, source) = spec.resolve_with_source(&at(&root)).unwrap();
    let canonical = root.canonicalize().unwrap().join("volumes/small.raw");
    assert_eq!(job.dataset, DatasetRef::File { path: canonical });
    assert_eq!((job.dims, job.cell_size), (UVec3::splat(24), 8));
    assert_eq!(source.grid().dims(), job.dims);
    assert_eq!(
        job.open_source().unwrap().grid().n_cells(),
        source.grid().n_cells()
    );
    // The same default transfer function as the store of the same volume.
    let store = JobSpec::from_toml(STORE_BASE)
        .unwrap()
        .resolve(&at(&root))
        .unwrap();
    assert_eq!(job.tf, store.tf);
    assert_eq!(job.cameras, store.cameras);

    check(
        &file("\nscene = \"simple\""),
        expect![[r#"dataset: give exactly one of `scene`, `store` and `file`, not several"#]],
    );
    check(
        &file("\nsize = 3"),
        expect![[r#"dataset.size: applies only to a scene (a volume file has its own dims)"#]],
    );
    check(
        &edit(&file(""), "volumes/small.raw", "../small.raw"),
        expect![[
            r#"dataset.file: "../small.raw" is outside the data root <root> (it has a `..` component)"#
        ]],
    );
    check(
        &edit(&file(""), "volumes/small.raw", "volumes/small.pvs"),
        expect![[
            r#"dataset.file: "volumes/small.pvs" is a bricked store: give it as `store`, not `file`"#
        ]],
    );
    check(
        &edit(&file(""), "volumes/small.raw", "volumes/small.txt"),
        expect![[
            r#"dataset.file: "volumes/small.txt": unknown volume file extension (expected .raw, .json, .nii, .nii.gz, .mrc, .map, .ccp4, .nrrd or .nhdr)"#
        ]],
    );
    check(
        &edit(&file(""), "volumes/small.raw", "volumes/gone.nrrd"),
        expect![[r#"dataset.file: volumes/gone.nrrd does not exist under the data root"#]],
    );
}

/// The out-of-core key is additive: absent, it is off and not printed.
#[test]
fn out_of_core_is_an_additive_key() {
    let spec = JobSpec::from_toml(BASE).unwrap();
    assert!(!spec.execution.out_of_core);
    assert!(!spec.to_toml().contains("out_of_core"));
    let on = JobSpec::from_toml(&format!("{BASE}[execution]\nout_of_core = true\n")).unwrap();
    assert!(on.execution.out_of_core);
    assert_eq!(JobSpec::from_toml(&on.to_toml()).unwrap(), on);
    assert!(on.resolve(&ScenesOnly).unwrap().out_of_core);
}
