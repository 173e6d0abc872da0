//! One input model (issue 9): `paravol render FLAGS` and the job TOML that
//! `paravol render FLAGS --print-job` prints give byte-identical frames —
//! rendered in one process by `render`, and on a loopback cluster (a
//! coordinator and two workers, real processes) from the printed TOML. A
//! minimal job file and the bare flags it mirrors give identical frames too.
#![allow(clippy::unwrap_used, clippy::print_stderr)]

mod support;

use std::path::Path;

use paravol_common::job::JobSpec;
use support::{Cluster, frames_of, paravol, pngs_in, run_job, temp_dir};

/// A transfer-function file (`--tf FILE`), inline in the printed job.
const TF_FILE: &str = "opacity = [[0, 0.0], [40, 0.0], [200, 0.6]]\ncolor = [[0, 1.0, 0.5, 0.2], [255, 1.0, 1.0, 1.0]]\n";

/// A keyframe path file (`--path FILE`), inline in the printed job.
const PATH_FILE: &str = "kind = \"keyframes\"\n[[keys]]\neye = [0.0, 0.5, 2.5]\nframes = 2\n[[keys]]\neye = [2.5, 0.0, 0.5]\n";

/// The flag sets: each a case name and its flags (`{dir}` is the case's
/// file directory). Small scenes, 2–3 frames of at most 64² pixels.
fn cases() -> Vec<(&'static str, Vec<&'static str>)> {
    vec![
        (
            "scene-image-orbit",
            vec![
                "--scene",
                "capsid",
                "--size",
                "32",
                "--image",
                "48x40",
                "--frames",
                "3",
                "--orbit-start",
                "15",
                "--orbit-step",
                "20",
                "--elevation",
                "25",
            ],
        ),
        (
            "axis-x-perspective-nearest",
            vec![
                "--scene",
                "simple",
                "--size",
                "32",
                "--image",
                "40x40",
                "--frames",
                "2",
                "--axis",
                "x",
                "--projection",
                "perspective",
                "--interp",
                "nearest",
                "--zoom",
                "1.5",
            ],
        ),
        (
            "axis-z-shading-off-step",
            vec![
                "--scene",
                "density",
                "--size",
                "32",
                "--image",
                "32x48",
                "--frames",
                "2",
                "--axis",
                "z",
                "--orbit-step",
                "45",
                "--shading",
                "off",
                "--step",
                "0.5",
            ],
        ),
        (
            "early-termination-preset",
            vec![
                "--scene",
                "head",
                "--size",
                "40",
                "--image",
                "48x48",
                "--frames",
                "2",
                "--orbit-step",
                "30",
                "--early-termination",
                "1.0",
                "--tf",
                "bone",
                "--elevation",
                "-10",
            ],
        ),
        (
            "tf-file",
            vec![
                "--scene",
                "capsid",
                "--size",
                "32",
                "--image",
                "40x32",
                "--frames",
                "2",
                "--orbit-step",
                "60",
                "--tf",
                "{dir}/tf.toml",
            ],
        ),
        (
            "keyframe-path",
            vec![
                "--scene",
                "simple",
                "--size",
                "32",
                "--image",
                "40x40",
                "--path",
                "{dir}/path.toml",
                "--projection",
                "perspective",
            ],
        ),
        (
            "tile-and-cell-sizes",
            vec![
                "--scene",
                "capsid",
                "--size",
                "48",
                "--image",
                "64x64",
                "--frames",
                "2",
                "--orbit-step",
                "35",
                "--tile",
                "8",
                "--cell",
                "8",
                "--memory",
                "8MB",
            ],
        ),
    ]
}

/// `render FLAGS` into `out` (no GIF); panics with stderr on failure.
fn render(flags: &[String], out: &Path) {
    let mut args: Vec<&str> = vec!["render"];
    args.extend(flags.iter().map(String::as_str));
    args.extend(["--no-gif", "--out", out.to_str().unwrap()]);
    let o = paravol(&args);
    assert!(
        o.status.success(),
        "render {flags:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
}

/// The TOML `render FLAGS --print-job` prints.
fn print_job(flags: &[String]) -> String {
    let mut args: Vec<&str> = vec!["render"];
    args.extend(flags.iter().map(String::as_str));
    args.push("--print-job");
    let o = paravol(&args);
    assert!(
        o.status.success(),
        "--print-job {flags:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8(o.stdout).unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn flags_and_their_printed_job_render_identical_frames_here_and_on_a_cluster() {
    let dir = temp_dir("equivalence");
    std::fs::write(dir.join("tf.toml"), TF_FILE).unwrap();
    std::fs::write(dir.join("path.toml"), PATH_FILE).unwrap();
    let cluster = Cluster::start("equivalence", 2);
    let mut client = cluster.client().await;
    cluster.wait_workers(&mut client, 2).await;
    for (name, flags) in cases() {
        let flags: Vec<String> = flags
            .iter()
            .map(|f| f.replace("{dir}", dir.to_str().unwrap()))
            .collect();
        let out = dir.join(name);
        render(&flags, &out);
        let want = pngs_in(&out);
        assert!(want.len() >= 2, "{name}: {} frames", want.len());

        // The printed job parses and prints back the same (a round trip).
        let text = print_job(&flags);
        let spec = JobSpec::from_toml(&text).unwrap_or_else(|e| panic!("{name}: {e}\n{text}"));
        assert_eq!(spec.to_toml(), text.trim_end().to_string() + "\n", "{name}");
        assert!(
            !text.contains(dir.to_str().unwrap()),
            "{name}: a file path leaked:\n{text}"
        );

        // The same job in one process, from the file...
        let job_file = dir.join(format!("{name}.toml"));
        std::fs::write(&job_file, &text).unwrap();
        let from_job = dir.join(format!("{name}-job"));
        render(
            &["--job".to_string(), job_file.to_str().unwrap().to_string()],
            &from_job,
        );
        assert!(pngs_in(&from_job) == want, "{name}: render --job differs");

        // ...and on the cluster.
        let (job, end) = run_job(&mut client, &text).await;
        assert_eq!(end.state, "finished", "{name}: {}", end.message);
        let got = frames_of(&mut client, job, want.len()).await;
        for (f, (a, b)) in got.iter().zip(&want).enumerate() {
            assert!(a == b, "{name}: frame {f} from the cluster differs");
        }
    }
}

/// A minimal job file and the bare flags it mirrors: the defaults (orbit
/// axis, start, step, elevation, sampling, camera) are the same.
#[test]
fn a_minimal_job_and_its_bare_flags_give_identical_frames() {
    let dir = temp_dir("minimal");
    let job = dir.join("minimal.toml");
    std::fs::write(
        &job,
        "[dataset]\nscene = \"capsid\"\nsize = 32\n[image]\nwidth = 40\nheight = 40\n[path]\nkind = \"orbit\"\naxis = \"y\"\nstep_deg = 1.0\nframes = 2\n",
    )
    .unwrap();
    let flags = |v: &[&str]| v.iter().map(|s| s.to_string()).collect::<Vec<_>>();
    render(&flags(&["--job", job.to_str().unwrap()]), &dir.join("job"));
    render(
        &flags(&[
            "--scene", "capsid", "--size", "32", "--image", "40x40", "--frames", "2",
        ]),
        &dir.join("flags"),
    );
    let (a, b) = (pngs_in(&dir.join("job")), pngs_in(&dir.join("flags")));
    assert_eq!(a.len(), 2);
    assert!(a == b, "the minimal job and its bare flags differ");
    // An elevation other than the default changes the frames, so the check
    // above can fail.
    render(
        &flags(&[
            "--scene",
            "capsid",
            "--size",
            "32",
            "--image",
            "40x40",
            "--frames",
            "2",
            "--elevation",
            "20",
        ]),
        &dir.join("raised"),
    );
    assert!(pngs_in(&dir.join("raised")) != a);
}

/// Flags that would change the job conflict with `--job`.
#[test]
fn job_flags_conflict_with_a_job_file() {
    let o = paravol(&["render", "--job", "x.toml", "--frames", "3"]);
    assert!(!o.status.success());
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(stderr.contains("cannot be used with"), "{stderr}");
}
