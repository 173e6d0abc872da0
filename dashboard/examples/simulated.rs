//! Serves the dashboard over a simulated cluster (three workers, one job of
//! 40 frames at two frames a second, traffic that grows with time), so the
//! page and `tests/browser/dashboard.sh` can be tried without a coordinator.
//!
//! `cargo run -p paravol-dashboard --example simulated -- [--listen ADDR] [--token T]`
//! prints `dashboard on http://ADDR/` and serves until Ctrl-C. With a token,
//! reads and actions need it. Invariant: every figure is a pure function of
//! the time since start (and of the cancellations), so two loads agree.

use std::io::Write;
use std::sync::{Arc, Mutex};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use paravol_dashboard::{
    ActionError, Backend, JobId, JobState, JobView, Metrics, PhaseView, Snapshot, TrafficMatrix,
    WorkerState, WorkerView, tokens_match,
};

const FRAMES: u32 = 40;
const FRAME_MS: u64 = 500;
const SIDE: u32 = 96;

struct Job {
    id: JobId,
    name: String,
    created_ms: u64,
    frames: u32,
    cancelled_ms: Option<u64>,
}

struct Simulated {
    start_ms: u64,
    token: Option<String>,
    jobs: Mutex<Vec<Job>>,
    metrics: Arc<Metrics>,
    changes: tokio::sync::watch::Sender<()>,
}

fn now_ms() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64)
}

impl Simulated {
    /// Frames `job` has done at `now`: one per FRAME_MS until it ends.
    fn done(job: &Job, now: u64) -> u32 {
        let until = job.cancelled_ms.unwrap_or(now).min(now);
        let elapsed = until.saturating_sub(job.created_ms);
        ((elapsed / FRAME_MS) as u32).min(job.frames)
    }

    fn view(job: &Job, now: u64) -> JobView {
        let done = Simulated::done(job, now);
        let state = if job.cancelled_ms.is_some() {
            JobState::Cancelled
        } else if done >= job.frames {
            JobState::Finished
        } else {
            JobState::Running
        };
        let finished = match state {
            JobState::Finished => Some(job.created_ms + u64::from(job.frames) * FRAME_MS),
            JobState::Cancelled => job.cancelled_ms,
            _ => None,
        };
        JobView {
            id: job.id,
            name: job.name.clone(),
            state,
            frames_done: done,
            frames_total: job.frames,
            started_unix_ms: Some(job.created_ms),
            finished_unix_ms: finished,
            failure: None,
        }
    }

    fn check(&self, token: &str) -> Result<(), ActionError> {
        match &self.token {
            Some(t) if !tokens_match(t, token) => Err(ActionError::Unauthorized),
            _ => Ok(()),
        }
    }

    fn running(&self, now: u64) -> bool {
        let jobs = self.jobs.lock().unwrap_or_else(|e| e.into_inner());
        jobs.iter()
            .any(|j| Simulated::view(j, now).state == JobState::Running)
    }
}

impl Backend for Simulated {
    fn snapshot(&self) -> Snapshot {
        let now = now_ms();
        let jobs = self.jobs.lock().unwrap_or_else(|e| e.into_inner());
        let views: Vec<JobView> = jobs.iter().rev().map(|j| Simulated::view(j, now)).collect();
        drop(jobs);
        let busy = views.iter().any(|j| j.state == JobState::Running);
        let frames_done: u64 = views.iter().map(|j| u64::from(j.frames_done)).sum();
        let t = now.saturating_sub(self.start_ms) as f64 / 1000.0;
        let workers = (1..=3u32)
            .map(|id| WorkerView {
                id,
                name: format!("node-{id}"),
                state: if busy {
                    WorkerState::Busy
                } else {
                    WorkerState::Idle
                },
                threads: 2,
                cache_hits: (t * 900.0 * f64::from(id)) as u64,
                cache_misses: (t * 100.0) as u64,
                cache_evictions: (t * 20.0) as u64,
                blocked_share: 0.1 * f64::from(id),
                cells_done: frames_done * 200 * u64::from(id),
                version: env!("CARGO_PKG_VERSION").into(),
                refused: 0,
            })
            .collect();
        // Worker i sends to worker j at (i + 2j) kB/s; nobody sends to itself.
        let bytes = (1..=3u64)
            .map(|i| {
                (1..=3u64)
                    .map(|j| {
                        if i == j {
                            0
                        } else {
                            (t * 1000.0) as u64 * (i + 2 * j)
                        }
                    })
                    .collect()
            })
            .collect();
        Snapshot {
            at_unix_ms: now,
            phases: views
                .iter()
                .flat_map(|j| {
                    [
                        PhaseView {
                            job: j.id,
                            first_phase: 0,
                            last_phase: 2,
                            frames: FRAMES * 3 / 5,
                            algorithm: "rayfront".into(),
                            reason: "the volume is 3x the cache: cells travel to the rays".into(),
                        },
                        PhaseView {
                            job: j.id,
                            first_phase: 3,
                            last_phase: 4,
                            frames: FRAMES * 2 / 5,
                            algorithm: "cellflow".into(),
                            reason: "the remaining stripes fit each node's cache".into(),
                        },
                    ]
                })
                .collect(),
            jobs: views,
            workers,
            traffic: TrafficMatrix {
                since_unix_ms: self.start_ms,
                at_unix_ms: now,
                workers: vec![1, 2, 3],
                bytes,
            },
        }
    }

    fn frame_png(&self, job: JobId, frame: u32) -> Option<Vec<u8>> {
        let now = now_ms();
        let jobs = self.jobs.lock().unwrap_or_else(|e| e.into_inner());
        let j = jobs.iter().find(|j| j.id == job)?;
        if frame >= Simulated::done(j, now) {
            return None;
        }
        drop(jobs);
        let mut pixels = Vec::with_capacity((SIDE * SIDE * 3) as usize);
        let angle = f64::from(frame) / f64::from(FRAMES) * std::f64::consts::TAU;
        for y in 0..SIDE {
            for x in 0..SIDE {
                let (dx, dy) = (f64::from(x) - 48.0, f64::from(y) - 48.0);
                let lit = ((dx * angle.cos() + dy * angle.sin()) / 48.0).clamp(-1.0, 1.0);
                let inside = dx * dx + dy * dy < 40.0 * 40.0;
                let v = if inside {
                    (127.0 + 127.0 * lit) as u8
                } else {
                    16
                };
                pixels.extend_from_slice(&[v, v / 2, 255 - v]);
            }
        }
        let mut out = Vec::new();
        let mut encoder = png::Encoder::new(&mut out, SIDE, SIDE);
        encoder.set_color(png::ColorType::Rgb);
        encoder.set_depth(png::BitDepth::Eight);
        let mut writer = encoder.write_header().ok()?;
        writer.write_image_data(&pixels).ok()?;
        writer.finish().ok()?;
        Some(out)
    }

    fn latest_frames(&self, job: JobId, n: usize) -> Vec<u32> {
        let now = now_ms();
        let jobs = self.jobs.lock().unwrap_or_else(|e| e.into_inner());
        jobs.iter()
            .find(|j| j.id == job)
            .map(|j| (0..Simulated::done(j, now)).rev().take(n).collect())
            .unwrap_or_default()
    }

    fn cancel(&self, job: JobId, token: &str) -> Result<JobState, ActionError> {
        self.check(token)?;
        let now = now_ms();
        let mut jobs = self.jobs.lock().unwrap_or_else(|e| e.into_inner());
        let j = jobs
            .iter_mut()
            .find(|j| j.id == job)
            .ok_or(ActionError::NoSuchJob(job))?;
        if Simulated::view(j, now).state == JobState::Running {
            j.cancelled_ms = Some(now);
        }
        let state = Simulated::view(j, now).state;
        drop(jobs);
        self.changes.send_replace(());
        Ok(state)
    }

    fn submit(&self, toml: &str, token: &str) -> Result<JobId, ActionError> {
        self.check(token)?;
        let name = toml
            .lines()
            .find_map(|l| l.trim().strip_prefix("name"))
            .and_then(|rest| rest.trim().strip_prefix('='))
            .map(|v| v.trim().trim_matches('"').to_string())
            .filter(|v| !v.is_empty())
            .ok_or_else(|| ActionError::Invalid {
                field: "name".into(),
                reason: "a job needs a name (this simulation reads only that)".into(),
            })?;
        let mut jobs = self.jobs.lock().unwrap_or_else(|e| e.into_inner());
        let id = jobs.len() as JobId + 1;
        jobs.push(Job {
            id,
            name,
            created_ms: now_ms(),
            frames: FRAMES,
            cancelled_ms: None,
        });
        Ok(id)
    }

    fn authorize_read(&self, token: Option<&str>) -> bool {
        match (&self.token, token) {
            (None, _) => true,
            (Some(want), Some(got)) => tokens_match(want, got),
            (Some(_), None) => false,
        }
    }

    fn changes(&self) -> Option<tokio::sync::watch::Receiver<()>> {
        Some(self.changes.subscribe())
    }
}

#[tokio::main]
async fn main() -> std::io::Result<()> {
    let mut args = std::env::args().skip(1);
    let mut listen = "127.0.0.1:0".to_string();
    let mut token = None;
    while let Some(arg) = args.next() {
        match arg.as_str() {
            "--listen" => listen = args.next().unwrap_or(listen),
            "--token" => token = args.next(),
            other => {
                return Err(std::io::Error::other(format!(
                    "unknown argument {other:?}; use --listen ADDR and --token T"
                )));
            }
        }
    }
    let start = now_ms();
    let metrics = Arc::new(Metrics::new());
    let backend = Arc::new(Simulated {
        start_ms: start,
        token,
        jobs: Mutex::new(vec![Job {
            id: 1,
            name: "orbit-head".into(),
            created_ms: start,
            frames: FRAMES,
            cancelled_ms: None,
        }]),
        metrics: metrics.clone(),
        changes: tokio::sync::watch::channel(()).0,
    });
    // A frame a tick, with its metrics, while a job runs.
    let ticker = backend.clone();
    tokio::spawn(async move {
        let mut tick = tokio::time::interval(Duration::from_millis(FRAME_MS));
        loop {
            tick.tick().await;
            if ticker.running(now_ms()) {
                ticker.metrics.frame_done(Duration::from_millis(FRAME_MS));
                ticker.metrics.peer_bytes_sent("node-1", "node-2", 5000);
                ticker.changes.send_replace(());
            }
        }
    });
    let listener = tokio::net::TcpListener::bind(&listen).await?;
    writeln!(
        std::io::stdout(),
        "dashboard on http://{}/",
        listener.local_addr()?
    )?;
    paravol_dashboard::serve(listener, backend, metrics, async {
        let _ = tokio::signal::ctrl_c().await;
    })
    .await
}
