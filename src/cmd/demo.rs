//! `paravol demo`: a coordinator and four workers on loopback, a capsid
//! rotation rendered by the cluster, and a summary; everything it starts
//! is stopped when it ends, also on Ctrl-C. `paravol bench cluster` uses
//! the same local cluster.
//!
//! The local cluster runs with mutual TLS, as a real one does: it makes a
//! cluster CA and a coordinator and a user certificate in its directory,
//! and its workers join with a join token (the bootstrap a new host uses).
//! Reads are open (`--open-reads`): the dashboard is on loopback only.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::Args;
use paravol_common::image::{Image, compare};
use paravol_common::job::JobSpec;
use paravol_common::render::FrameRenderer;
use paravol_common::render::reference::render_reference;
use paravol_proto::pb;

use super::cluster::{Access, Client, Progress, connect, follow, rpc_error, wait_for_workers};
use crate::output;

/// Arguments of `paravol demo`.
#[derive(Debug, Args)]
pub struct DemoArgs {
    /// Worker processes.
    #[arg(long, default_value_t = 4)]
    pub workers: u32,
    /// Frames of the rotation (the seed's 120 degrees in 1 degree steps).
    #[arg(long, default_value_t = 120)]
    pub frames: u32,
    /// Degrees between frames.
    #[arg(long, default_value_t = 1.0)]
    pub orbit_step: f32,
    /// Capsid size in voxels (the image is as large).
    #[arg(long, default_value_t = 256)]
    pub size: u32,
    /// Algorithm of the main job.
    #[arg(long, default_value = "auto")]
    pub algorithm: String,
    /// Transport: grpc or quic.
    #[arg(long, default_value = "grpc")]
    pub transport: String,
    /// Where the frames and the animation go.
    #[arg(long, default_value = "out/demo")]
    pub out: PathBuf,
    /// Frames of each per-algorithm comparison job (0: skip them).
    #[arg(long, default_value_t = 10)]
    pub compare_frames: u32,
    /// Keep the cluster and its dashboard serving after the jobs, until
    /// Ctrl-C.
    #[arg(long)]
    pub hold: bool,
}

/// A local cluster of processes, stopped on drop.
#[derive(Debug)]
pub struct LocalCluster {
    children: Vec<Child>,
    /// The coordinator's URL.
    pub url: String,
    /// How clients reach it (TLS with a user certificate).
    pub access: Access,
    /// The coordinator's web dashboard.
    pub dashboard: String,
    /// Logs and state.
    pub dir: PathBuf,
}

impl LocalCluster {
    /// The process ids of the coordinator (first) and the workers, in the
    /// order they were started.
    pub fn process_ids(&self) -> Vec<u32> {
        self.children.iter().map(Child::id).collect()
    }
}

impl Drop for LocalCluster {
    fn drop(&mut self) {
        for c in &mut self.children {
            let _ = c.kill();
        }
        for c in &mut self.children {
            let _ = c.wait();
        }
    }
}

impl LocalCluster {
    /// Starts a coordinator and `workers` workers on loopback, with free
    /// ports, logging into `dir`.
    pub fn start(dir: &Path, workers: u32, threads_per_worker: usize) -> Result<LocalCluster> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let exe = std::env::current_exe().context("finding the paravol executable")?;
        let log = |name: &str| -> Result<std::fs::File> {
            let p = dir.join(name);
            std::fs::File::create(&p).with_context(|| format!("creating {}", p.display()))
        };
        let mut cluster = LocalCluster {
            children: Vec::new(),
            url: String::new(),
            access: Access::default(),
            dashboard: String::new(),
            dir: dir.to_path_buf(),
        };
        // The cluster's identity: a CA, the coordinator's and a user's
        // certificates, and a join token for the workers.
        let tls = dir.join("tls");
        let ca = paravol_daemon::tls::Ca::init(&tls).context("making the demo's cluster CA")?;
        let coordinator_cert = ca
            .issue(
                "coordinator",
                paravol_daemon::tls::Role::Coordinator,
                &["127.0.0.1".into()],
            )?
            .write_to(&tls, "coordinator")?;
        let user = ca.issue("demo", paravol_daemon::tls::Role::User, &[])?;
        let join_token = tls.join("join_token");
        paravol_daemon::tls::write(&join_token, &paravol_daemon::tls::random_token()?, true)?;
        let mut coordinator = Command::new(&exe)
            .args([
                "coordinator",
                "--listen",
                "127.0.0.1:0",
                "--listen-http",
                "127.0.0.1:0",
                "--print-addr",
                "--lease-ms",
                "3000",
            ])
            .arg("--state-dir")
            .arg(dir.join("coordinator"))
            .arg("--data-root")
            .arg(dir)
            .arg("--ca-file")
            .arg(tls.join(paravol_daemon::tls::CA_CERT))
            .arg("--cert-file")
            .arg(&coordinator_cert.0)
            .arg("--key-file")
            .arg(&coordinator_cert.1)
            .arg("--ca-key-file")
            .arg(tls.join(paravol_daemon::tls::CA_KEY))
            .arg("--join-token-file")
            .arg(&join_token)
            .arg("--open-reads")
            .env("PARAVOL_LOG", "info")
            .stdout(Stdio::piped())
            .stderr(log("coordinator.log")?)
            .spawn()
            .context("starting the coordinator")?;
        let stdout = coordinator
            .stdout
            .take()
            .context("the coordinator's stdout")?;
        cluster.children.push(coordinator);
        let mut stdout = BufReader::new(stdout);
        let mut line = String::new();
        stdout
            .read_line(&mut line)
            .context("reading the coordinator's address")?;
        let addr = line
            .trim()
            .strip_prefix("listening on ")
            .with_context(|| {
                format!(
                    "the coordinator did not start (see {}): {line}",
                    dir.join("coordinator.log").display()
                )
            })?
            .to_string();
        cluster.url = format!("https://{addr}");
        cluster.access = Access {
            url: cluster.url.clone(),
            ca_pem: Some(ca.cert_pem().to_string()),
            identity: Some((user.cert_pem, user.key_pem)),
            token: None,
        };
        let mut line = String::new();
        stdout
            .read_line(&mut line)
            .context("reading the dashboard's address")?;
        cluster.dashboard = line
            .trim()
            .strip_prefix("dashboard on ")
            .with_context(|| format!("the coordinator printed no dashboard address: {line}"))?
            .to_string();
        for i in 0..workers {
            let child = Command::new(&exe)
                .args([
                    "worker",
                    "--listen-grpc",
                    "127.0.0.1:0",
                    "--listen-quic",
                    "127.0.0.1:0",
                ])
                .args([
                    "--coordinator",
                    &cluster.url,
                    "--name",
                    &format!("worker-{i}"),
                ])
                .args(["--threads", &threads_per_worker.to_string()])
                .arg("--data-root")
                .arg(dir)
                .arg("--ca-file")
                .arg(tls.join(paravol_daemon::tls::CA_CERT))
                .arg("--join-token-file")
                .arg(&join_token)
                .arg("--state-dir")
                .arg(dir.join(format!("worker-{i}")))
                .env("PARAVOL_LOG", "info")
                .stdout(Stdio::null())
                .stderr(log(&format!("worker-{i}.log"))?)
                .spawn()
                .with_context(|| format!("starting worker {i}"))?;
            cluster.children.push(child);
        }
        Ok(cluster)
    }
}

/// The demo's job spec.
fn spec(args: &DemoArgs, algorithm: &str, frames: u32) -> Result<String> {
    let mut s = JobSpec::demo_spec();
    let base = s.to_toml();
    // Adjust the demo spec through its TOML form, so the demo submits
    // exactly what a user would.
    let mut doc: toml::Table = toml::from_str(&base).context("the demo spec")?;
    let set = |doc: &mut toml::Table, table: &str, key: &str, v: toml::Value| {
        if let Some(toml::Value::Table(t)) = doc.get_mut(table) {
            t.insert(key.into(), v);
        }
    };
    set(
        &mut doc,
        "dataset",
        "size",
        toml::Value::Integer(i64::from(args.size)),
    );
    set(
        &mut doc,
        "image",
        "width",
        toml::Value::Integer(i64::from(args.size)),
    );
    set(
        &mut doc,
        "image",
        "height",
        toml::Value::Integer(i64::from(args.size)),
    );
    set(
        &mut doc,
        "path",
        "frames",
        toml::Value::Integer(i64::from(frames)),
    );
    set(
        &mut doc,
        "path",
        "step_deg",
        toml::Value::Float(f64::from(args.orbit_step)),
    );
    set(
        &mut doc,
        "execution",
        "algorithm",
        toml::Value::String(algorithm.into()),
    );
    set(
        &mut doc,
        "execution",
        "transport",
        toml::Value::String(args.transport.clone()),
    );
    let text = toml::to_string(&doc).context("the demo spec")?;
    s = JobSpec::from_toml(&text).context("the demo spec")?;
    Ok(s.to_toml())
}

fn read_png(path: &Path) -> Result<Image> {
    let file = std::fs::File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let mut decoder = png::Decoder::new(std::io::BufReader::new(file));
    decoder.set_transformations(png::Transformations::EXPAND);
    let mut reader = decoder.read_info()?;
    let mut buf = vec![0u8; reader.output_buffer_size().context("PNG size")?];
    let info = reader.next_frame(&mut buf)?;
    let ch = info.color_type.samples();
    Ok(Image {
        width: info.width,
        height: info.height,
        pixels: buf[..info.buffer_size()]
            .chunks_exact(ch)
            .map(|p| {
                [
                    f32::from(p[0]) / 255.0,
                    f32::from(p[1]) / 255.0,
                    f32::from(p[2]) / 255.0,
                    1.0,
                ]
            })
            .collect(),
    })
}

/// Runs `paravol demo`.
pub fn run(args: DemoArgs) -> Result<()> {
    if args.workers == 0 || args.workers > 64 {
        bail!("--workers {} must be between 1 and 64", args.workers);
    }
    let dir = std::env::temp_dir().join(format!("paravol-demo-{}", std::process::id()));
    let threads = (std::thread::available_parallelism().map_or(2, |n| n.get())
        / args.workers as usize)
        .max(1);
    let cluster = LocalCluster::start(&dir, args.workers, threads)?;
    output::line(&format!(
        "demo cluster: coordinator {} and {} workers on loopback (logs in {})",
        cluster.url,
        args.workers,
        dir.display()
    ));
    output::line(&format!(
        "dashboard: {} (jobs, workers and live cell traffic while the demo runs)",
        cluster.dashboard
    ));
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    let result = rt.block_on(async {
        let r = tokio::select! {
            r = demo(&args, &cluster) => r,
            _ = tokio::signal::ctrl_c() => bail!("interrupted; the demo cluster is being stopped"),
        };
        if r.is_ok() && args.hold {
            output::line(&format!(
                "holding: the dashboard {} serves until Ctrl-C",
                cluster.dashboard
            ));
            let _ = tokio::signal::ctrl_c().await;
        }
        r
    });
    drop(cluster);
    match &result {
        Ok(()) => {
            let _ = std::fs::remove_dir_all(&dir);
        }
        // The logs are what explains a failure: keep them.
        Err(_) => output::note(&format!(
            "the demo failed; the coordinator's and workers' logs are kept in {}",
            dir.display()
        )),
    }
    result
}

async fn demo(args: &DemoArgs, cluster: &LocalCluster) -> Result<()> {
    let mut client = connect_retry(&cluster.access).await?;
    wait_for_workers(&mut client, args.workers as usize, Duration::from_secs(60)).await?;
    let text = spec(args, &args.algorithm, args.frames)?;
    let reply = client
        .submit_job(pb::SubmitJobRequest {
            spec_toml: text.clone(),
            token: String::new(),
        })
        .await
        .map_err(rpc_error)?
        .into_inner();
    output::line(&format!("job {}: {}", reply.job_id, reply.summary));
    let outcome = follow(&mut client, reply.job_id, Some(&args.out), Progress::Shown).await?;
    if outcome.job_state != paravol_proto::pb::JobState::Finished {
        bail!("the demo job {}: {}", outcome.state, outcome.message);
    }
    let stats = outcome.stats.clone().unwrap_or_default();
    let frames = f64::from(outcome.frames.max(1));
    let hits = stats.cache_hits as f64;
    let misses = stats.cache_misses as f64;
    output::line(&format!(
        "rendered {} frames {}x{} of capsid {}^3 on {} workers in {:.1} s",
        outcome.frames, args.size, args.size, args.size, args.workers, outcome.seconds
    ));
    output::line(&format!(
        "  frame time          {:.1} ms/frame (wall, including start-up)",
        outcome.seconds * 1e3 / frames
    ));
    output::line(&format!(
        "  cells fetched       {:.1} per frame",
        stats.cells_fetched as f64 / frames
    ));
    output::line(&format!(
        "  cache hit rate      {:.1}% ({} hits, {} misses)",
        if hits + misses > 0.0 {
            100.0 * hits / (hits + misses)
        } else {
            100.0
        },
        stats.cache_hits,
        stats.cache_misses
    ));
    output::line(&format!(
        "  bytes on the wire   {:.2} MiB ({:.1} KiB per frame)",
        stats.bytes_on_wire as f64 / 1048576.0,
        stats.bytes_on_wire as f64 / 1024.0 / frames
    ));
    for p in &stats.phases {
        output::line(&format!("  {p}"));
    }
    // Error against the reference, and the check that the cluster's frames
    // are the single-process render's.
    let resolved =
        JobSpec::from_toml(&text)?.resolve(&paravol_daemon::DataRoot::new(&cluster.dir))?;
    let source = resolved.open_source()?;
    let cluster_frame = read_png(&args.out.join("frame_0000.png"))?;
    let renderer = FrameRenderer::new(
        Arc::clone(&source),
        &resolved.tf,
        resolved.settings.clone(),
        16,
        1 << 30,
    )?;
    let (single, _) = renderer.render(&resolved.cameras[0], resolved.width, resolved.height)?;
    let same = single.to_png()? == std::fs::read(args.out.join("frame_0000.png"))?;
    let t = Instant::now();
    let reference = render_reference(
        source.as_ref(),
        &resolved.tf,
        &resolved.settings,
        &resolved.cameras[0],
        resolved.width,
        resolved.height,
        0.125,
    )?;
    let err = compare(&cluster_frame, &reference)?;
    output::line(&format!(
        "  error vs reference  PSNR {:.1} dB, max abs {:.4} (frame 0; f64 reference at 1/8-voxel steps, {:.1} s)",
        err.psnr_db,
        err.max_abs,
        t.elapsed().as_secs_f64()
    ));
    output::line(&format!(
        "  determinism         frame 0 {} the single-process render",
        if same {
            "is byte-identical to"
        } else {
            "DIFFERS from"
        }
    ));
    if !same {
        bail!("the cluster's frame 0 differs from the single-process render");
    }
    if args.compare_frames > 0 {
        output::line(&format!(
            "per algorithm ({} frames each, {} workers, {}):",
            args.compare_frames, args.workers, args.transport
        ));
        for algorithm in ["cellflow", "activeray", "rayfront"] {
            let text = spec(args, algorithm, args.compare_frames)?;
            let reply = client
                .submit_job(pb::SubmitJobRequest {
                    spec_toml: text,
                    token: String::new(),
                })
                .await
                .map_err(rpc_error)?
                .into_inner();
            let o = follow(&mut client, reply.job_id, None, Progress::Quiet).await?;
            let s = o.stats.unwrap_or_default();
            let f = f64::from(o.frames.max(1));
            output::line(&format!(
                "  {algorithm:<10} {:>7.1} ms/frame  {:>7.1} cells/frame  {:>8.1} KiB/frame on the wire  {:>5.1}% of worker time blocked",
                o.seconds * 1e3 / f,
                s.cells_fetched as f64 / f,
                s.bytes_on_wire as f64 / 1024.0 / f,
                if s.busy_ms + s.blocked_ms > 0 {
                    100.0 * s.blocked_ms as f64 / (s.busy_ms + s.blocked_ms) as f64
                } else {
                    0.0
                }
            ));
        }
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        if (args.workers as usize) > cores {
            output::line(&format!(
                "  ({} workers share {cores} cores here, so a worker spends much of its time waiting for \
                 peers that wait for a core: blocked time measures that, not the network; see docs/figures.md)",
                args.workers
            ));
        }
    }
    output::line(&format!(
        "frames and animation.gif in {}",
        args.out.display()
    ));
    Ok(())
}

/// Connects to a coordinator that may still be starting (up to 20 s).
pub async fn connect_retry(access: &Access) -> Result<Client> {
    use paravol_daemon::backoff::{Backoff, connect_with_backoff};
    let policy = Backoff::new(Duration::from_millis(100), Duration::from_millis(100))
        .give_up_after(Duration::from_secs(20));
    connect_with_backoff("the coordinator", policy, || connect(access)).await
}
