//! Round trips of the resolved job through its wire form, and the refusals
//! of values a job file could not hold.

use super::*;
use paravol_common::job::JobSpec;
use paravol_common::scene::{SceneSource, make_scene};
use paravol_common::store::write_store;
use paravol_daemon::DataRoot;

fn scene_job() -> ResolvedJob {
    let text = r#"
name = "wire"
[dataset]
scene = "capsid"
size = 48
[image]
width = 40
height = 30
[camera]
projection = "perspective"
[path]
kind = "orbit"
axis = "y"
start_deg = 3.3
frames = 7
step_deg = 13.7
distance = 2.4
elevation_deg = 21.3
[sampling]
shading = true
step = 0.37
"#;
    JobSpec::from_toml(text)
        .unwrap()
        .resolve(&paravol_common::job::ScenesOnly)
        .unwrap()
}

fn camera_bits(c: &Camera) -> Vec<u32> {
    [c.eye, c.target, c.up]
        .iter()
        .flat_map(|v| v.to_array())
        .chain([c.fov_y_deg, c.ortho_height])
        .map(f32::to_bits)
        .collect()
}

#[test]
fn a_scene_job_round_trips_bit_for_bit() {
    let job = scene_job();
    assert!(job.settings.shading.is_some());
    let wire = job_to_wire(&job).unwrap();
    let back = job_from_wire(wire, &paravol_common::job::ScenesOnly).unwrap();
    assert_eq!(back, job);
    assert_eq!(back.cameras.len(), 7);
    for (a, b) in back.cameras.iter().zip(&job.cameras) {
        assert_eq!(camera_bits(a), camera_bits(b));
    }
    assert_eq!(
        back.spacing.to_array().map(f32::to_bits),
        job.spacing.to_array().map(f32::to_bits)
    );
}

/// A fresh data root, removed on drop.
struct Root(PathBuf);

impl Drop for Root {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

#[test]
fn a_store_travels_relative_and_is_confined_to_the_receivers_root() {
    let dir = std::env::temp_dir().join(format!("paravol-proto-job-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.join("v")).unwrap();
    let root = Root(dir);
    let source = SceneSource::new(make_scene("simple", 24).unwrap(), 8).unwrap();
    write_store(&source, &root.0.join("v/small.pvs"), &mut |_, _| {}).unwrap();
    let data_root = DataRoot::new(&root.0);
    let job = JobSpec::from_toml(
        "[dataset]\nstore = \"v/small.pvs\"\n[path]\nkind = \"orbit\"\naxis = \"x\"\nstart_deg = 0.0\nstep_deg = 9.0\nframes = 3\ndistance = 2.5\nelevation_deg = 0.0\n",
    )
        .unwrap()
        .resolve(&data_root)
        .unwrap();
    let mut portable = job.clone();
    portable.dataset = DatasetRef::Store {
        path: "v/small.pvs".into(),
    };
    let back = job_from_wire(job_to_wire(&portable).unwrap(), &data_root).unwrap();
    assert_eq!(back, job);
    // A path that leaves the root, or names nothing, is refused.
    for rel in ["../small.pvs", "/etc/passwd", "v/missing.pvs"] {
        portable.dataset = DatasetRef::Store { path: rel.into() };
        let err = job_from_wire(job_to_wire(&portable).unwrap(), &data_root).unwrap_err();
        assert!(err.to_string().contains("dataset.store"), "{rel}: {err}");
    }
    // A receiver without a data root opens no file.
    portable.dataset = DatasetRef::File {
        path: "v/small.pvs".into(),
    };
    let err = job_from_wire(
        job_to_wire(&portable).unwrap(),
        &paravol_common::job::ScenesOnly,
    )
    .unwrap_err();
    assert!(err.to_string().contains("dataset.file"), "{err}");
}

/// The wire form of the scene job, changed by `f`, is refused naming `field`.
fn refused(field: &str, f: impl FnOnce(&mut pb::ResolvedJob)) {
    let mut wire = job_to_wire(&scene_job()).unwrap();
    f(&mut wire);
    let err = job_from_wire(wire, &paravol_common::job::ScenesOnly).unwrap_err();
    assert!(
        err.to_string().contains(field),
        "expected a refusal naming {field}, got {err}"
    );
}

fn sampling(j: &mut pb::ResolvedJob) -> &mut pb::Sampling {
    j.sampling.as_mut().unwrap()
}

fn params(j: &mut pb::ResolvedJob) -> &mut pb::AlgoParams {
    j.params.as_mut().unwrap()
}

#[test]
fn values_a_job_file_could_not_hold_are_refused_with_the_field() {
    refused("width", |j| j.width = 0);
    refused("height", |j| j.height = MAX_IMAGE_SIDE + 1);
    refused("tile_size", |j| j.tile_size = MAX_TILE_SIZE + 1);
    refused("cell_size", |j| j.cell_size = 0);
    refused("dims", |j| {
        j.dims = Some(pb::Dims {
            x: 1 << 20,
            y: 1 << 20,
            z: 1 << 20,
        })
    });
    refused("dims", |j| j.dims = None);
    refused("cameras", |j| j.cameras.clear());
    refused("cameras[2]", |j| {
        j.cameras[2].fov_y_deg = f32::NAN.to_bits()
    });
    refused("cameras[0]", |j| j.cameras[0].projection = 9);
    refused("cameras[1]", |j| j.cameras[1].eye = None);
    refused("spacing", |j| {
        j.spacing = Some(vec_to_wire(glam::Vec3::new(1.0, f32::INFINITY, 1.0)))
    });
    refused("transfer_function.opacity", |j| {
        j.tf_opacity.pop();
    });
    refused("transfer_function", |j| j.tf_opacity.clear());
    refused("sampling.interp", |j| sampling(j).interp = 0);
    refused("sampling", |j| sampling(j).step_voxels = 0f32.to_bits());
    refused("sampling.background", |j| sampling(j).background.push(0));
    refused("params.kind", |j| params(j).kind = "fastest".into());
    refused("params.cache_bytes", |j| params(j).cache_bytes = u64::MAX);
    refused("params.frames_per_phase", |j| {
        params(j).frames_per_phase = 0
    });
    refused("params.tiles_per_node", |j| {
        params(j).tiles_per_node = paravol_common::job::MAX_TILES_PER_NODE + 1
    });
    refused("dataset.size", |j| {
        j.dataset = Some(pb::resolved_job::Dataset::Scene(pb::SceneRef {
            name: "capsid".into(),
            size: MAX_SCENE_SIZE + 1,
        }))
    });
    refused("dataset", |j| j.dataset = None);
    refused("name", |j| j.name = "x".repeat(MAX_NAME_CHARS + 1));
    refused("transport", |j| j.transport = 0);
}

#[test]
fn plan_summaries_round_trip() {
    let p = PlanSummary {
        tiles: 12,
        stripes: 8,
        phases: vec!["phase 0 (7 frames): rayfront — small".into()],
    };
    assert_eq!(plan_from_wire(plan_to_wire(&p)).unwrap(), p);
}
