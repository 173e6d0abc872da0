//! The cluster commands: the two daemons (`worker`, `coordinator`) and the
//! client commands (`submit`, `watch`, `jobs`, `cancel`, `workers`).

use std::collections::HashMap;
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use paravol_proto::pb;

pub use super::access::{Access, Client, ClientArgs, connect};

use paravol_daemon::signal::terminated;

use super::exit::{Code, Exit};
use crate::output;

/// Arguments of `paravol worker`.
#[derive(Debug, Args)]
pub struct WorkerArgs {
    /// TOML configuration file (then PARAVOL_* variables override it).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// The coordinator's address (overrides the file and PARAVOL_COORDINATOR).
    #[arg(long)]
    pub coordinator: Option<String>,
    /// gRPC cell service address.
    #[arg(long)]
    pub listen_grpc: Option<String>,
    /// QUIC cell service address.
    #[arg(long)]
    pub listen_quic: Option<String>,
    /// Directory of bricked stores.
    #[arg(long)]
    pub data_root: Option<PathBuf>,
    /// Display name.
    #[arg(long)]
    pub name: Option<String>,
    /// Rendering threads (0: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Serve this worker's /metrics and /healthz here (HOST:PORT).
    #[arg(long)]
    pub listen_http: Option<String>,
    #[command(flatten)]
    pub tls: DaemonTlsArgs,
    /// A file holding the join token: joins the cluster when there is no certificate yet.
    #[arg(long)]
    pub join_token_file: Option<PathBuf>,
    /// The cluster CA's hash (sha256:…, from `paravol cert init`): without
    /// --ca-file, trust the coordinator's CA only if its key hashes to this.
    #[arg(long)]
    pub ca_cert_hash: Option<String>,
    /// Where a joined worker keeps its certificate and key.
    #[arg(long)]
    pub state_dir: Option<PathBuf>,
}

/// The TLS flags of both daemons.
#[derive(Debug, Args)]
pub struct DaemonTlsArgs {
    /// Plain text and no certificates: loopback experiments only.
    #[arg(long)]
    pub insecure: bool,
    /// The cluster CA certificate (PEM).
    #[arg(long)]
    pub ca_file: Option<PathBuf>,
    /// This node's certificate (PEM).
    #[arg(long)]
    pub cert_file: Option<PathBuf>,
    /// This node's key (PEM).
    #[arg(long)]
    pub key_file: Option<PathBuf>,
}

impl DaemonTlsArgs {
    fn set(self, env: &mut HashMap<String, String>) {
        let path = |p: Option<PathBuf>| p.map(|p| p.to_string_lossy().into_owned());
        for (k, v) in [
            ("CA_FILE", path(self.ca_file)),
            ("CERT_FILE", path(self.cert_file)),
            ("KEY_FILE", path(self.key_file)),
            ("INSECURE", self.insecure.then(|| "true".to_string())),
        ] {
            if let Some(v) = v {
                env.insert(format!("PARAVOL_{k}"), v);
            }
        }
    }
}

/// Arguments of `paravol coordinator`.
#[derive(Debug, Args)]
pub struct CoordinatorArgs {
    /// TOML configuration file (then PARAVOL_* variables override it).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Address of the gRPC API.
    #[arg(long)]
    pub listen: Option<String>,
    /// Directory for the job database and frames.
    #[arg(long)]
    pub state_dir: Option<PathBuf>,
    /// Directory of bricked stores.
    #[arg(long)]
    pub data_root: Option<PathBuf>,
    /// Lease length in ms.
    #[arg(long)]
    pub lease_ms: Option<u64>,
    /// Serve the web dashboard and `/metrics` here (e.g. 127.0.0.1:8080).
    #[arg(long)]
    pub listen_http: Option<String>,
    /// Print `listening on ADDR` on stdout once bound (for scripts), and
    /// `dashboard on http://ADDR/` after it with `--listen-http`.
    #[arg(long)]
    pub print_addr: bool,
    #[command(flatten)]
    pub tls: DaemonTlsArgs,
    /// The CA key: lets workers join with the join token (signs their certificates).
    #[arg(long)]
    pub ca_key_file: Option<PathBuf>,
    /// A file holding the join token.
    #[arg(long)]
    pub join_token_file: Option<PathBuf>,
    /// A file holding the submission token.
    #[arg(long)]
    pub token_file: Option<PathBuf>,
    /// A file holding the read token.
    #[arg(long)]
    pub read_token_file: Option<PathBuf>,
    /// Reads (jobs, watch, fetch, workers, the dashboard) need no token.
    #[arg(long)]
    pub open_reads: bool,
}

/// Arguments of `paravol submit`.
#[derive(Debug, Args)]
pub struct SubmitArgs {
    /// The job spec (TOML); checked here as `paravol check` does before
    /// anything is sent.
    pub job: PathBuf,
    #[command(flatten)]
    pub client: ClientArgs,
    /// Where to download the frames and the animation [default:
    /// out/job-<id>].
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Return once submitted, without following the job.
    #[arg(long)]
    pub detach: bool,
    /// Also resolve the job's dataset against this local directory (a copy
    /// or mount of the coordinator's data root) before submitting.
    #[arg(long)]
    pub data_root: Option<PathBuf>,
    /// Print one JSON object (the job's outcome, or with --detach its id)
    /// on stdout instead of text.
    #[arg(long)]
    pub json: bool,
}

/// Arguments of `paravol watch`.
#[derive(Debug, Args)]
pub struct WatchArgs {
    /// Job id.
    pub job: u64,
    #[command(flatten)]
    pub client: ClientArgs,
    /// Download frames and the animation here.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Print one JSON object with the job's outcome on stdout.
    #[arg(long)]
    pub json: bool,
}

/// Arguments of `paravol cancel`.
#[derive(Debug, Args)]
pub struct CancelArgs {
    /// Job id.
    pub job: u64,
    #[command(flatten)]
    pub client: ClientArgs,
}

/// Arguments of `paravol jobs` and `paravol workers`.
#[derive(Debug, Args)]
pub struct ListArgs {
    #[command(flatten)]
    pub client: ClientArgs,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

/// The process environment as a map (configuration reads only this).
fn environment() -> HashMap<String, String> {
    std::env::vars().collect()
}

fn runtime() -> Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")
}

/// Runs `paravol worker`.
pub fn worker(args: WorkerArgs) -> Result<()> {
    let mut env = environment();
    let mut set = |k: &str, v: Option<String>| {
        if let Some(v) = v {
            env.insert(format!("PARAVOL_{k}"), v);
        }
    };
    set("COORDINATOR", args.coordinator);
    set("LISTEN_GRPC", args.listen_grpc);
    set("LISTEN_QUIC", args.listen_quic);
    set(
        "DATA_ROOT",
        args.data_root.map(|p| p.to_string_lossy().into_owned()),
    );
    set("NAME", args.name);
    set("THREADS", args.threads.map(|t| t.to_string()));
    set("LISTEN_HTTP", args.listen_http);
    let path = |p: Option<PathBuf>| p.map(|p| p.to_string_lossy().into_owned());
    set("JOIN_TOKEN_FILE", path(args.join_token_file));
    set("CA_CERT_HASH", args.ca_cert_hash);
    set("STATE_DIR", path(args.state_dir));
    let insecure = args.tls.insecure;
    args.tls.set(&mut env);
    // `host:port` means https://host:port (http:// with --insecure), as
    // for the client commands.
    let tls = !insecure && env.get("PARAVOL_INSECURE").is_none_or(|v| v != "true");
    if let Some(c) = env.get_mut("PARAVOL_COORDINATOR") {
        *c = endpoint_url(c, tls);
    }
    let settings = paravol_worker::config::WorkerConfig::load(args.config.as_deref(), &env)?;
    runtime()?.block_on(paravol_worker::run(settings, terminated(), None))
}

/// Runs `paravol coordinator`.
pub fn coordinator(args: CoordinatorArgs) -> Result<()> {
    let mut env = environment();
    let mut set = |k: &str, v: Option<String>| {
        if let Some(v) = v {
            env.insert(format!("PARAVOL_{k}"), v);
        }
    };
    set("LISTEN", args.listen);
    set(
        "STATE_DIR",
        args.state_dir.map(|p| p.to_string_lossy().into_owned()),
    );
    set(
        "DATA_ROOT",
        args.data_root.map(|p| p.to_string_lossy().into_owned()),
    );
    set("LEASE_MS", args.lease_ms.map(|t| t.to_string()));
    set("LISTEN_HTTP", args.listen_http);
    let path = |p: Option<PathBuf>| p.map(|p| p.to_string_lossy().into_owned());
    set("CA_KEY_FILE", path(args.ca_key_file));
    set("JOIN_TOKEN_FILE", path(args.join_token_file));
    set("TOKEN_FILE", path(args.token_file));
    set("READ_TOKEN_FILE", path(args.read_token_file));
    set("OPEN_READS", args.open_reads.then(|| "true".to_string()));
    args.tls.set(&mut env);
    let settings =
        paravol_coordinator::config::CoordinatorConfig::load(args.config.as_deref(), &env)?;
    let print = args.print_addr;
    runtime()?.block_on(async move {
        let (tx, rx) = tokio::sync::oneshot::channel::<paravol_coordinator::Bound>();
        tokio::spawn(async move {
            if let Ok(bound) = rx.await
                && print
            {
                output::line(&format!("listening on {}", bound.grpc));
                if let Some(http) = bound.http {
                    output::line(&format!("dashboard on http://{http}/"));
                }
            }
        });
        paravol_coordinator::serve(settings, terminated(), Some(tx)).await
    })
}

/// A coordinator address as a URL: `host:port` gets `https://` in front
/// (`http://` when `tls` is false, i.e. `--insecure`); an address with a
/// scheme is taken as it is.
pub fn endpoint_url(addr: &str, tls: bool) -> String {
    let addr = addr.trim();
    if addr.contains("://") {
        addr.to_string()
    } else {
        let scheme = if tls { "https" } else { "http" };
        format!("{scheme}://{addr}")
    }
}

/// The hint printed with an unreachable coordinator.
pub(crate) const UNREACHABLE_HINT: &str =
    "is it running? Pass --coordinator HOST:PORT or set PARAVOL_COORDINATOR";

/// Turns an RPC status into an error that reads well, with the exit
/// status it means.
pub fn rpc_error(s: tonic::Status) -> anyhow::Error {
    match s.code() {
        tonic::Code::InvalidArgument => Exit::new(
            Code::Refused,
            format!("the coordinator refused the job: {}", s.message()),
        )
        .into(),
        tonic::Code::Unauthenticated | tonic::Code::PermissionDenied => {
            Exit::new(Code::Refused, s.message())
                .hint("pass --token-file (or --token), or a user certificate with --cert and --key")
                .into()
        }
        tonic::Code::NotFound => anyhow::anyhow!("{}", s.message()),
        tonic::Code::Unavailable => Exit::new(
            Code::Unreachable,
            format!("the coordinator is unreachable: {}", s.message()),
        )
        .hint(UNREACHABLE_HINT)
        .into(),
        _ => anyhow::anyhow!("{}: {}", s.code(), s.message()),
    }
}

/// A job state's display name.
pub fn state_name(state: pb::JobState) -> &'static str {
    match state {
        pb::JobState::Unspecified => "unknown",
        pb::JobState::Queued => "queued",
        pb::JobState::Running => "running",
        pb::JobState::Finished => "finished",
        pb::JobState::Failed => "failed",
        pb::JobState::Cancelled => "cancelled",
    }
}

/// Whether a job in `state` will change no more.
pub fn is_terminal(state: pb::JobState) -> bool {
    matches!(
        state,
        pb::JobState::Finished | pb::JobState::Failed | pb::JobState::Cancelled
    )
}

/// What following a job found.
#[derive(Debug, Default, Clone)]
pub struct JobOutcome {
    /// Final state.
    pub job_state: pb::JobState,
    /// Its display name (for callers that print it).
    pub state: String,
    /// Frames written.
    pub frames: u32,
    /// Frames of the job.
    pub frames_total: u32,
    /// Wall time from submission to the last event.
    pub seconds: f64,
    /// Last statistics reported.
    pub stats: Option<pb::JobStats>,
    /// Error message, if it failed.
    pub message: String,
}

/// How [`follow`] shows progress.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Progress {
    /// Nothing (the caller prints its own summary).
    Quiet,
    /// A bar on a terminal, else a line on stderr per state change and at
    /// most one a second while frames arrive.
    Shown,
}

/// Progress lines for a stderr that is not a terminal (a log, a pipe, CI).
#[derive(Debug)]
struct Lines {
    job: u64,
    last_state: Option<pb::JobState>,
    last_frames: u32,
    last_at: Option<Instant>,
    /// Frames already done at the first event (a resumed job).
    first: Option<u32>,
}

impl Lines {
    fn event(&mut self, e: &pb::JobEvent, started: Instant) {
        let state = e.job_state();
        if self.first.is_none() && state == pb::JobState::Running {
            self.first = Some(e.frames_done);
        }
        let changed = self.last_state != Some(state);
        let due = self
            .last_at
            .is_none_or(|t| t.elapsed() >= Duration::from_secs(1));
        let advanced = due && e.frames_done != self.last_frames;
        if !(changed || advanced) {
            return;
        }
        let mut text = format!(
            "job {}: {}, {}/{} frames",
            self.job,
            state_name(state),
            e.frames_done,
            e.frames_total
        );
        if let Some(s) = &e.stats
            && state == pb::JobState::Running
        {
            text.push_str(&format!(", {} workers, epoch {}", s.workers, s.epoch));
            let secs = started.elapsed().as_secs_f64();
            let fresh = e.frames_done.saturating_sub(self.first.unwrap_or(0));
            if fresh > 0 && e.frames_total > e.frames_done {
                let eta = secs / f64::from(fresh) * f64::from(e.frames_total - e.frames_done);
                text.push_str(&format!(", ETA {eta:.0} s"));
            }
        }
        if state == pb::JobState::Queued {
            text.push_str(" (waiting for the job before it or for a worker)");
        }
        if !e.message.is_empty() {
            text.push_str(&format!(": {}", e.message));
        }
        output::note(&text);
        self.last_state = Some(state);
        self.last_frames = e.frames_done;
        self.last_at = Some(Instant::now());
    }
}

/// Fetches one of a job's files into `dir`.
async fn fetch_into(client: &mut Client, job: u64, name: &str, dir: &Path) -> Result<()> {
    fetch(client, job, name, &dir.join(name)).await
}

/// Follows a job, downloading frames to `out`; progress on stderr as
/// `progress` says.
pub async fn follow(
    client: &mut Client,
    job: u64,
    out: Option<&Path>,
    progress: Progress,
) -> Result<JobOutcome> {
    if let Some(dir) = out {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let started = Instant::now();
    let mut stream = client
        .watch_job(pb::WatchJobRequest { job_id: job })
        .await
        .map_err(rpc_error)?
        .into_inner();
    let terminal = std::io::stderr().is_terminal();
    let bar = if progress == Progress::Shown && terminal {
        ProgressBar::new(0)
    } else {
        ProgressBar::hidden()
    };
    let mut lines = (progress == Progress::Shown && !terminal).then_some(Lines {
        job,
        last_state: None,
        last_frames: 0,
        last_at: None,
        first: None,
    });
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} frames  {msg}  ETA {eta}")
            .expect("invariant: a valid progress template"),
    );
    let mut outcome = JobOutcome::default();
    while let Some(event) = stream.message().await.map_err(rpc_error)? {
        bar.set_length(u64::from(event.frames_total));
        bar.set_position(u64::from(event.frames_done));
        if event.job_state() == pb::JobState::Queued {
            bar.set_message("queued");
        } else if let Some(s) = &event.stats {
            let secs = started.elapsed().as_secs_f64().max(1e-3);
            bar.set_message(format!(
                "{} workers, {:.0} cells/s, epoch {}",
                s.workers,
                s.cells_fetched as f64 / secs,
                s.epoch
            ));
        }
        if let Some(l) = lines.as_mut() {
            l.event(&event, started);
        }
        if event.frame >= 0
            && let Some(dir) = out
        {
            fetch_into(client, job, &format!("frame_{:04}.png", event.frame), dir).await?;
        }
        outcome.job_state = event.job_state();
        outcome.state = state_name(outcome.job_state).into();
        outcome.frames = event.frames_done;
        outcome.frames_total = event.frames_total;
        outcome.message = event.message.clone();
        if event.stats.is_some() {
            outcome.stats = event.stats.clone();
        }
        if is_terminal(outcome.job_state) {
            break;
        }
    }
    bar.finish_and_clear();
    outcome.seconds = started.elapsed().as_secs_f64();
    if outcome.job_state == pb::JobState::Finished
        && let Some(dir) = out
    {
        // Frames written before we started watching (a resumed job).
        for f in 0..outcome.frames_total {
            let name = format!("frame_{f:04}.png");
            if !dir.join(&name).exists() {
                fetch_into(client, job, &name, dir).await?;
            }
        }
        fetch_into(client, job, "animation.gif", dir).await?;
    }
    Ok(outcome)
}

/// The default download directory of job `id`.
pub fn default_out(id: u64) -> PathBuf {
    PathBuf::from(format!("out/job-{id}"))
}

/// Downloads file `name` of `job` to `dest`, streamed in chunks (any
/// size), through a temporary file renamed into place.
async fn fetch(client: &mut Client, job: u64, name: &str, dest: &Path) -> Result<()> {
    use std::io::Write;
    let mut stream = client
        .fetch_file_chunks(pb::FetchFileRequest {
            job_id: job,
            name: name.into(),
        })
        .await
        .map_err(rpc_error)?
        .into_inner();
    let tmp = dest.with_extension("part");
    let mut file = std::io::BufWriter::new(
        std::fs::File::create(&tmp).with_context(|| format!("writing {}", tmp.display()))?,
    );
    while let Some(chunk) = stream.message().await.map_err(rpc_error)? {
        file.write_all(&chunk.data)
            .with_context(|| format!("writing {}", tmp.display()))?;
    }
    file.flush()
        .with_context(|| format!("writing {}", tmp.display()))?;
    drop(file);
    std::fs::rename(&tmp, dest).with_context(|| format!("writing {}", dest.display()))?;
    Ok(())
}

/// Runs `paravol submit`.
pub fn submit(args: SubmitArgs) -> Result<()> {
    let spec = std::fs::read_to_string(&args.job)
        .with_context(|| format!("reading {}", args.job.display()))?;
    // The `check` verb's path: a job refused here never reaches the network.
    super::check::validate_for_submit(&args.job, &spec, args.data_root.as_deref())
        .map_err(|e| Exit::new(Code::Refused, format!("{e:#}")))?;
    runtime()?.block_on(async move {
        let mut client = connect(&args.client.access()?).await?;
        let reply = client
            .submit_job(pb::SubmitJobRequest {
                spec_toml: spec,
                token: args.client.access()?.token(),
            })
            .await
            .map_err(rpc_error)?
            .into_inner();
        let id = reply.job_id;
        let out = args.out.clone().unwrap_or_else(|| default_out(id));
        if args.json {
            if args.detach {
                output::line(&serde_json::to_string(&serde_json::json!({
                    "id": id, "state": "submitted", "frames_total": reply.frames,
                    "summary": reply.summary,
                }))?);
            }
        } else {
            output::line(&format!("submitted job {id}: {}", reply.summary));
        }
        if args.detach {
            return Ok(());
        }
        let progress = Progress::Shown;
        let outcome = tokio::select! {
            r = follow(&mut client, id, Some(&out), progress) => r?,
            _ = tokio::signal::ctrl_c() => {
                let url = endpoint_url(&args.client.coordinator, args.client.ca.is_some());
                return Err(Exit::new(
                    Code::Interrupted,
                    format!("interrupted: job {id} goes on on the coordinator"),
                )
                .hint(format!(
                    "follow it with `paravol watch {id} --coordinator {url} --out {}`, or stop it with `paravol cancel {id}`",
                    out.display()
                ))
                .into());
            }
        };
        report(id, &outcome, Some(&out), args.json)
    })
}

/// Prints how a job ended; a job that did not finish is an [`Exit`] with
/// its status.
fn report(job: u64, o: &JobOutcome, out: Option<&Path>, json: bool) -> Result<()> {
    let s = o.stats.clone().unwrap_or_default();
    if json {
        output::line(&serde_json::to_string(&serde_json::json!({
            "id": job, "state": o.state, "frames_done": o.frames, "frames_total": o.frames_total,
            "seconds": o.seconds, "error": o.message, "out_dir": out.map(|d| d.display().to_string()),
            "cells_fetched": s.cells_fetched, "bytes_on_wire": s.bytes_on_wire,
            "cache_hits": s.cache_hits, "cache_misses": s.cache_misses, "blocked_ms": s.blocked_ms,
            "busy_ms": s.busy_ms, "workers": s.workers, "worker_losses": s.worker_losses,
            "epoch": s.epoch, "phases": s.phases,
        }))?);
    }
    match o.job_state {
        pb::JobState::Finished => {
            if !json {
                output::line(&format!(
                    "job {job} finished: {} frames in {:.1} s ({:.1} ms/frame); {} cells fetched, {:.1} MiB on the wire, {} workers, {} lost",
                    o.frames,
                    o.seconds,
                    o.seconds * 1e3 / f64::from(o.frames.max(1)),
                    s.cells_fetched,
                    s.bytes_on_wire as f64 / 1048576.0,
                    s.workers,
                    s.worker_losses
                ));
                if let Some(dir) = out {
                    output::line(&format!("frames and animation.gif in {}", dir.display()));
                }
            }
            Ok(())
        }
        pb::JobState::Cancelled => Err(Exit::new(
            Code::Cancelled,
            format!("job {job} was cancelled after {} frames", o.frames),
        )
        .into()),
        pb::JobState::Failed => {
            Err(Exit::new(Code::JobFailed, format!("job {job} failed: {}", o.message)).into())
        }
        other => bail!(
            "the watch of job {job} ended while it was {}",
            state_name(other)
        ),
    }
}

/// Runs `paravol watch`.
pub fn watch(args: WatchArgs) -> Result<()> {
    runtime()?.block_on(async move {
        let mut client = connect(&args.client.access()?).await?;
        let outcome = follow(&mut client, args.job, args.out.as_deref(), Progress::Shown).await?;
        report(args.job, &outcome, args.out.as_deref(), args.json)
    })
}

/// Runs `paravol jobs`.
pub fn jobs(args: ListArgs) -> Result<()> {
    runtime()?.block_on(async move {
        let mut client = connect(&args.client.access()?).await?;
        let reply = client.list_jobs(pb::ListJobsRequest {}).await.map_err(rpc_error)?.into_inner();
        if args.json {
            let rows: Vec<serde_json::Value> = reply
                .jobs
                .iter()
                .map(|j| {
                    serde_json::json!({"id": j.job_id, "name": j.name, "state": state_name(j.state()),
                        "frames_done": j.frames_done, "frames_total": j.frames_total, "out_dir": j.out_dir, "error": j.error})
                })
                .collect();
            output::line(&serde_json::to_string_pretty(&rows)?);
            return Ok(());
        }
        output::line(&format!("{:>5}  {:<10} {:>9}  {}", "id", "state", "frames", "name"));
        for j in reply.jobs {
            output::line(&format!(
                "{:>5}  {:<10} {:>4}/{:<4}  {}{}",
                j.job_id,
                state_name(j.state()),
                j.frames_done,
                j.frames_total,
                j.name,
                if j.error.is_empty() { String::new() } else { format!("  ({})", j.error) }
            ));
        }
        Ok(())
    })
}

/// Runs `paravol cancel`.
pub fn cancel(args: CancelArgs) -> Result<()> {
    runtime()?.block_on(async move {
        let mut client = connect(&args.client.access()?).await?;
        let reply = client
            .cancel_job(pb::CancelJobRequest {
                job_id: args.job,
                token: args.client.access()?.token(),
            })
            .await
            .map_err(rpc_error)?
            .into_inner();
        if reply.cancelled {
            output::line(&format!("job {} cancelled", args.job));
        } else {
            output::line(&format!(
                "job {} was already {}",
                args.job,
                state_name(reply.state())
            ));
        }
        Ok(())
    })
}

/// Waits until `n` workers are ready (assignment streams open).
pub async fn wait_for_workers(client: &mut Client, n: usize, timeout: Duration) -> Result<()> {
    let started = Instant::now();
    loop {
        let ready = client
            .list_workers(pb::ListWorkersRequest {})
            .await
            .map(|r| r.into_inner().workers.iter().filter(|w| w.ready).count())
            .unwrap_or(0);
        if ready >= n {
            return Ok(());
        }
        if started.elapsed() > timeout {
            bail!(
                "only {ready} of {n} workers registered within {} s",
                timeout.as_secs()
            );
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}
