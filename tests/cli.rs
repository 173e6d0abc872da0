//! The `paravol` binary end to end: real processes, real files.
#![allow(clippy::print_stderr)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn paravol(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_paravol"))
        .args(args)
        .env("PARAVOL_LOG", "warn")
        .output()
        .expect("paravol runs")
}

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("paravol-cli-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("temp dir");
    dir
}

fn text(out: &Output) -> (String, String) {
    (
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn shared_data() -> Option<PathBuf> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data");
    if dir.is_dir() {
        Some(dir)
    } else {
        eprintln!("note: ../shared/data is absent; skipping the shared-data checks");
        None
    }
}

#[test]
fn render_writes_frames_gif_and_summary() {
    let dir = temp_dir("render");
    let out = paravol(&[
        "render",
        "--scene",
        "simple",
        "--size",
        "32",
        "--frames",
        "3",
        "--image",
        "40x30",
        "--out",
        dir.to_str().unwrap(),
    ]);
    let (stdout, stderr) = text(&out);
    assert!(out.status.success(), "{stderr}");
    assert!(stdout.contains("rendered 3 frames 40x30"), "{stdout}");
    assert!(stdout.contains("ms/frame median"), "{stdout}");
    for i in 0..3 {
        let png = std::fs::read(dir.join(format!("frame_{i:04}.png"))).unwrap();
        assert_eq!(&png[1..4], b"PNG");
    }
    let gif = std::fs::read(dir.join("animation.gif")).unwrap();
    assert_eq!(&gif[..6], b"GIF89a");
}

#[test]
fn a_store_renders_the_same_pixels_as_its_scene() {
    let dir = temp_dir("store");
    let store = dir.join("capsid.pvs");
    let out = paravol(&[
        "convert",
        "--scene",
        "capsid",
        "--size",
        "48",
        "--cell",
        "8",
        store.to_str().unwrap(),
        "--verify",
    ]);
    let (stdout, stderr) = text(&out);
    assert!(out.status.success(), "{stderr}");
    assert!(stdout.contains("verified"), "{stdout}");
    let a = dir.join("a");
    let b = dir.join("b");
    let common = ["--frames", "2", "--no-gif", "--projection", "perspective"];
    let run = |extra: &[&str], outdir: &Path| {
        let mut args = vec!["render"];
        args.extend_from_slice(extra);
        args.extend_from_slice(&common);
        args.extend_from_slice(&["--out", outdir.to_str().unwrap()]);
        let o = paravol(&args);
        assert!(o.status.success(), "{}", text(&o).1);
    };
    run(
        &[
            "--scene", "capsid", "--size", "48", "--cell", "13", "--tile", "5", "--tf", "capsid",
        ],
        &a,
    );
    run(&["--input", store.to_str().unwrap(), "--tf", "capsid"], &b);
    for i in 0..2 {
        let name = format!("frame_{i:04}.png");
        assert_eq!(
            std::fs::read(a.join(&name)).unwrap(),
            std::fs::read(b.join(&name)).unwrap(),
            "{name}"
        );
    }
}

#[test]
fn bad_input_gets_a_clear_error() {
    let dir = temp_dir("bad");
    let bogus = dir.join("bogus.nii");
    std::fs::write(&bogus, b"this is not a NIfTI file").unwrap();
    let out = paravol(&["info", bogus.to_str().unwrap()]);
    let (_, stderr) = text(&out);
    assert!(!out.status.success());
    assert!(stderr.contains("bogus.nii"), "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");

    let out = paravol(&["render", "--scene", "nope", "--out", dir.to_str().unwrap()]);
    let (_, stderr) = text(&out);
    assert!(!out.status.success());
    assert!(stderr.contains("unknown scene \"nope\""), "{stderr}");

    let out = paravol(&[
        "render",
        "--scene",
        "simple",
        "--size",
        "16",
        "--step",
        "0",
        "--out",
        dir.to_str().unwrap(),
    ]);
    let (_, stderr) = text(&out);
    assert!(!out.status.success());
    assert!(stderr.contains("step"), "{stderr}");

    let out = paravol(&[
        "render",
        "--input",
        dir.join("missing.raw").to_str().unwrap(),
    ]);
    let (_, stderr) = text(&out);
    assert!(!out.status.success());
    assert!(stderr.contains("missing"), "{stderr}");
}

#[test]
fn info_reproduces_the_shared_checksums() {
    let Some(data) = shared_data() else { return };
    let cases = [
        (
            "unc_mrbrain_small_128x128x84_u8.raw",
            "fc152775a71953ec853c18c76c19c5865309163f78f0930ea7f6ca671e8db207",
        ),
        (
            "colin27_t1_head.nii.gz",
            "38e1383cfd10824abc62dd61c9597f83ff899c82e2a84eb37737bdc83bfc9d7d",
        ),
        (
            "pdb1jzv_density.ccp4",
            "fbce240d2a62981cbcc3118d7dee280479dea44ff3910ca66f86433ebf7ab8e7",
        ),
    ];
    for (file, sha) in cases {
        let out = paravol(&["info", data.join(file).to_str().unwrap(), "--json"]);
        let (stdout, stderr) = text(&out);
        assert!(out.status.success(), "{file}: {stderr}");
        let v: serde_json::Value = serde_json::from_str(&stdout).unwrap();
        assert_eq!(v["sha256"], sha, "{file}");
    }
}

#[test]
fn out_of_core_render_matches_in_core() {
    let dir = temp_dir("ooc");
    let store = dir.join("density.pvs");
    let out = paravol(&[
        "convert",
        "--scene",
        "density",
        "--size",
        "64",
        "--cell",
        "8",
        store.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", text(&out).1);
    let a = dir.join("in");
    let b = dir.join("ooc");
    let common = [
        "--input",
        store.to_str().unwrap(),
        "--frames",
        "4",
        "--orbit-step",
        "30",
        "--no-gif",
        "--image",
        "48x40",
    ];
    let mut args = vec!["render"];
    args.extend_from_slice(&common);
    args.extend_from_slice(&["--out", a.to_str().unwrap()]);
    let o = paravol(&args);
    assert!(o.status.success(), "{}", text(&o).1);
    let mut args = vec![
        "render",
        "--out-of-core",
        "--memory",
        "200KiB",
        "--frames-per-phase",
        "2",
    ];
    args.extend_from_slice(&common);
    args.extend_from_slice(&["--out", b.to_str().unwrap()]);
    let o = paravol(&args);
    let (stdout, stderr) = text(&o);
    assert!(o.status.success(), "{stderr}");
    assert!(stdout.contains("out of core"), "{stdout}");
    for i in 0..4 {
        let name = format!("frame_{i:04}.png");
        assert_eq!(
            std::fs::read(a.join(&name)).unwrap(),
            std::fs::read(b.join(&name)).unwrap(),
            "{name}"
        );
    }
    // A budget below one cell is refused with a clear message, naming the
    // job key the flag sets.
    let mut args = vec!["render", "--out-of-core", "--memory", "100"];
    args.extend_from_slice(&common);
    args.extend_from_slice(&["--out", b.to_str().unwrap()]);
    let o = paravol(&args);
    assert!(!o.status.success());
    assert!(
        text(&o)
            .1
            .contains("execution.cache_per_worker: 100 B cannot hold one cell"),
        "{}",
        text(&o).1
    );
}

/// The job example in README.md is a valid job.
#[test]
fn the_readme_job_example_is_a_valid_job() {
    let readme = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("README.md"))
        .expect("README.md");
    let start = readme.find("A job (").expect("the job example section");
    let block = &readme[start..];
    let open = block.find("```toml\n").expect("a toml block") + "```toml\n".len();
    let close = block[open..].find("```").expect("the block's end") + open;
    let spec = paravol_common::job::JobSpec::from_toml(&block[open..close])
        .unwrap_or_else(|e| panic!("the README's job example: {e}"));
    let resolved = spec
        .resolve(&paravol_common::job::ScenesOnly)
        .unwrap_or_else(|e| panic!("the README's job example: {e}"));
    assert_eq!(resolved.cameras.len(), 120);
}

/// `paravol check` validates a job without a coordinator: a good job prints
/// the resolved job (text or JSON), a bad one names the file and the field
/// and exits non-zero.
#[test]
fn check_validates_job_files() {
    let dir = temp_dir("check");
    let good = dir.join("good.toml");
    std::fs::write(
        &good,
        "[dataset]\nscene = \"simple\"\nsize = 32\n[image]\nwidth = 48\nheight = 40\n[path]\nkind = \"orbit\"\naxis = \"y\"\nstep_deg = 1.0\nframes = 3\n[execution]\ncell_size = 8\ncache_per_worker = \"64MB\"\n",
    )
    .unwrap();
    let out = paravol(&["check", good.to_str().unwrap()]);
    let (stdout, stderr) = text(&out);
    assert!(out.status.success(), "{stderr}");
    for want in [
        "name: simple 32",
        "dataset: scene simple 32",
        "dims: 32x32x32",
        "frames: 3",
        "image: 48x40",
        "cells: 64 of 8³ voxels",
        "algorithm: Auto",
        "cache per worker: 64 MiB",
    ] {
        assert!(stdout.contains(want), "{want} in {stdout}");
    }
    let out = paravol(&["check", good.to_str().unwrap(), "--json"]);
    assert!(out.status.success(), "{}", text(&out).1);
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(json["frames"], 3);
    assert_eq!(json["cells"], 64);
    assert_eq!(json["cache_bytes"], 64 << 20);

    // A store under --data-root resolves; outside it, or missing, it does not.
    let store = dir.join("vols/small.pvs");
    std::fs::create_dir_all(dir.join("vols")).unwrap();
    let o = paravol(&[
        "convert",
        "--scene",
        "simple",
        "--size",
        "16",
        "--cell",
        "8",
        store.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o).1);
    let stored = dir.join("stored.toml");
    std::fs::write(
        &stored,
        "[dataset]\nstore = \"vols/small.pvs\"\n[path]\nkind = \"orbit\"\naxis = \"x\"\nstep_deg = 2.0\nframes = 2\n",
    )
    .unwrap();
    let o = paravol(&[
        "check",
        stored.to_str().unwrap(),
        "--data-root",
        dir.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o).1);
    assert!(
        text(&o).0.contains("cells: 8 of 8³ voxels"),
        "{}",
        text(&o).0
    );
    let o = paravol(&[
        "check",
        stored.to_str().unwrap(),
        "--data-root",
        dir.join("vols").to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(
        text(&o)
            .1
            .contains("dataset.store: vols/small.pvs does not exist under the data root"),
        "{}",
        text(&o).1
    );

    for (body, field) in [
        (
            "[dataset]\nscene = \"simple\"\n[path]\nkind = \"orbit\"\naxis = \"y\"\nstep_deg = 1.0\nframes = 0\n",
            "path.frames: 0 must be between",
        ),
        (
            "[dataset]\nscene = \"blob\"\n[path]\nkind = \"orbit\"\naxis = \"y\"\nstep_deg = 1.0\nframes = 2\n",
            "dataset.scene: unknown scene",
        ),
        (
            "[dataset]\nstore = \"../x.pvs\"\n[path]\nkind = \"orbit\"\naxis = \"y\"\nstep_deg = 1.0\nframes = 2\n",
            "dataset.store: \"../x.pvs\" is outside the data root",
        ),
        (
            "[dataset]\nscene = \"simple\"\n[image]\nwidht = 3\n[path]\nkind = \"orbit\"\naxis = \"y\"\nstep_deg = 1.0\nframes = 2\n",
            "image.widht: unknown field",
        ),
    ] {
        let bad = dir.join("bad.toml");
        std::fs::write(&bad, body).unwrap();
        let o = paravol(&["check", bad.to_str().unwrap()]);
        let (_, stderr) = text(&o);
        assert!(!o.status.success(), "{body}");
        assert!(
            stderr.contains("bad.toml") && stderr.contains(field),
            "{field}: {stderr}"
        );
        assert!(!stderr.contains("panicked"), "{stderr}");
    }
    let o = paravol(&["check", dir.join("absent.toml").to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(text(&o).1.contains("absent.toml"), "{}", text(&o).1);
}

/// `render --print-job` names an absolute --input file relative to its own
/// directory, says which root, and the job resolves there.
#[test]
fn print_job_names_input_files_relative_to_a_data_root() {
    let dir = temp_dir("print-job");
    let store = dir.join("small.pvs");
    let o = paravol(&[
        "convert",
        "--scene",
        "simple",
        "--size",
        "16",
        "--cell",
        "8",
        store.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o).1);
    let o = paravol(&[
        "render",
        "--input",
        store.to_str().unwrap(),
        "--frames",
        "2",
        "--print-job",
    ]);
    let (stdout, stderr) = text(&o);
    assert!(o.status.success(), "{stderr}");
    assert!(stdout.contains("store = \"small.pvs\""), "{stdout}");
    assert!(stdout.starts_with("# data root: "), "{stdout}");
    let job = dir.join("job.toml");
    std::fs::write(&job, &stdout).unwrap();
    let o = paravol(&[
        "check",
        job.to_str().unwrap(),
        "--data-root",
        dir.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o).1);
    assert!(text(&o).0.contains("frames: 2"), "{}", text(&o).0);
}

/// Negative orbit angles are numbers, not flags: `--orbit-start -17
/// --orbit-step -2.5` reach the job (clap took `-17` for an unknown flag).
#[test]
fn negative_orbit_angles_are_accepted() {
    let o = paravol(&[
        "render",
        "--scene",
        "simple",
        "--size",
        "16",
        "--orbit-start",
        "-17",
        "--orbit-step",
        "-2.5",
        "--elevation",
        "-90",
        "--print-job",
    ]);
    let (stdout, stderr) = text(&o);
    assert!(o.status.success(), "{stderr}");
    for key in [
        "start_deg = -17.0",
        "step_deg = -2.5",
        "elevation_deg = -90.0",
    ] {
        assert!(stdout.contains(key), "{key} not in {stdout}");
    }
}

/// Existing job files keep loading: every `.toml` under deploy/ and docs/
/// that is a job (has a `[dataset]` table) passes `paravol check`.
#[test]
fn the_shipped_job_files_still_check() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut jobs = Vec::new();
    let mut dirs = vec![root.join("deploy"), root.join("docs")];
    while let Some(dir) = dirs.pop() {
        for entry in std::fs::read_dir(&dir).expect("a directory") {
            let path = entry.expect("an entry").path();
            if path.is_dir() {
                dirs.push(path);
            } else if path.extension().is_some_and(|e| e == "toml")
                && std::fs::read_to_string(&path).is_ok_and(|t| t.contains("[dataset]"))
            {
                jobs.push(path);
            }
        }
    }
    assert!(
        jobs.iter()
            .any(|p| p.ends_with("deploy/docker/smoke-job.toml")),
        "{jobs:?}"
    );
    for job in &jobs {
        let out = paravol(&["check", job.to_str().expect("a UTF-8 path")]);
        assert!(out.status.success(), "{}: {}", job.display(), text(&out).1);
    }
}

#[test]
fn a_closed_stdout_ends_quietly_and_completions_and_man_print() {
    // The reader is gone before paravol writes: EPIPE must end it quietly.
    let mut child = Command::new(env!("CARGO_BIN_EXE_paravol"))
        .args(["man"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("paravol runs");
    drop(child.stdout.take());
    let out = child.wait_with_output().expect("paravol ends");
    let (_, stderr) = text(&out);
    assert!(out.status.success(), "{:?} {stderr}", out.status);
    assert!(!stderr.contains("panicked"), "{stderr}");
    let out = paravol(&["completions", "bash"]);
    let (stdout, stderr) = text(&out);
    assert!(out.status.success(), "{stderr}");
    assert!(
        stdout.contains("submit") && stdout.contains("--coordinator"),
        "{stdout}"
    );
    let out = paravol(&["man"]);
    let (stdout, _) = text(&out);
    assert!(stdout.contains(".TH paravol 1"), "{stdout}");
}
