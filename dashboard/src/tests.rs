//! Router tests against an in-memory [`Backend`] (a test double of the
//! coordinator), driven with `tower::ServiceExt::oneshot`: auth, the page,
//! the snapshot's shape, the event stream, `/metrics`, and the actions'
//! errors.

use std::sync::{Arc, Mutex};
use std::time::Duration;

use axum::body::Body;
use axum::http::{Request, StatusCode, header};
use expect_test::expect;
use http_body_util::BodyExt;
use tower::ServiceExt;

use crate::model::{
    ActionError, Backend, JobId, JobState, JobView, PhaseView, Snapshot, TrafficMatrix,
    WorkerState, WorkerView,
};
use crate::{Metrics, Refusal, WorkerTotals, router, tokens_match};

const READ_TOKEN: &str = "read-token-123";
const ACTION_TOKEN: &str = "action-token-456";
const PNG: &[u8] = b"\x89PNG\r\n\x1a\nfake";

struct FakeBackend {
    read_token: Option<String>,
    jobs: Mutex<Vec<JobView>>,
    changes: tokio::sync::watch::Sender<()>,
}

impl FakeBackend {
    fn new(read_token: Option<&str>) -> FakeBackend {
        FakeBackend {
            read_token: read_token.map(String::from),
            jobs: Mutex::new(vec![JobView {
                id: 7,
                name: "orbit <b>".into(),
                state: JobState::Running,
                frames_done: 4,
                frames_total: 8,
                started_unix_ms: Some(1_000_000),
                finished_unix_ms: None,
                failure: None,
            }]),
            changes: tokio::sync::watch::channel(()).0,
        }
    }
}

impl Backend for FakeBackend {
    fn snapshot(&self) -> Snapshot {
        let jobs = self.jobs.lock().expect("lock").clone();
        Snapshot {
            at_unix_ms: 1_002_000,
            jobs,
            workers: vec![WorkerView {
                id: 1,
                name: "w1".into(),
                state: WorkerState::Busy,
                threads: 2,
                cache_hits: 3,
                cache_misses: 1,
                cache_evictions: 0,
                blocked_share: 0.25,
                cells_done: 500,
                version: "9.9.9-w1".into(),
                refused: 7,
            }],
            traffic: TrafficMatrix {
                since_unix_ms: 1_000_000,
                at_unix_ms: 1_002_000,
                workers: vec![1, 2],
                bytes: vec![vec![0, 4000], vec![2000, 0]],
            },
            phases: vec![PhaseView {
                job: 7,
                first_phase: 0,
                last_phase: 1,
                frames: 8,
                algorithm: "rayfront".into(),
                reason: "the volume does not fit one cache".into(),
            }],
        }
    }

    fn frame_png(&self, job: JobId, frame: u32) -> Option<Vec<u8>> {
        (job == 7 && frame < 4).then(|| PNG.to_vec())
    }

    fn latest_frames(&self, job: JobId, n: usize) -> Vec<u32> {
        if job == 7 {
            (0..4).rev().take(n).collect()
        } else {
            Vec::new()
        }
    }

    fn cancel(&self, job: JobId, token: &str) -> Result<JobState, ActionError> {
        if !tokens_match(ACTION_TOKEN, token) {
            return Err(ActionError::Unauthorized);
        }
        let mut jobs = self.jobs.lock().expect("lock");
        let j = jobs
            .iter_mut()
            .find(|j| j.id == job)
            .ok_or(ActionError::NoSuchJob(job))?;
        if j.state.is_active() {
            j.state = JobState::Cancelled;
        }
        Ok(j.state)
    }

    fn submit(&self, toml: &str, token: &str) -> Result<JobId, ActionError> {
        if !tokens_match(ACTION_TOKEN, token) {
            return Err(ActionError::Unauthorized);
        }
        if !toml.contains("frames") {
            return Err(ActionError::Invalid {
                field: "camera.frames".into(),
                reason: "missing".into(),
            });
        }
        Ok(8)
    }

    fn authorize_read(&self, token: Option<&str>) -> bool {
        match (&self.read_token, token) {
            (None, _) => true,
            (Some(want), Some(got)) => tokens_match(want, got),
            (Some(_), None) => false,
        }
    }

    fn changes(&self) -> Option<tokio::sync::watch::Receiver<()>> {
        Some(self.changes.subscribe())
    }
}

struct Harness {
    backend: Arc<FakeBackend>,
    metrics: Arc<Metrics>,
    app: axum::Router,
}

fn harness(read_token: Option<&str>) -> Harness {
    let backend = Arc::new(FakeBackend::new(read_token));
    let metrics = Arc::new(Metrics::new());
    let app = router(backend.clone(), metrics.clone());
    Harness {
        backend,
        metrics,
        app,
    }
}

fn get(uri: &str, token: Option<&str>) -> Request<Body> {
    let mut r = Request::get(uri);
    if let Some(t) = token {
        r = r.header(header::AUTHORIZATION, format!("Bearer {t}"));
    }
    r.body(Body::empty()).expect("request")
}

fn post(uri: &str, token: Option<&str>, body: &str) -> Request<Body> {
    let mut r = Request::post(uri);
    if let Some(t) = token {
        r = r.header(header::AUTHORIZATION, format!("Bearer {t}"));
    }
    r.body(Body::from(body.to_string())).expect("request")
}

async fn send(
    app: &axum::Router,
    req: Request<Body>,
) -> (StatusCode, axum::http::HeaderMap, String) {
    let response = app.clone().oneshot(req).await.expect("infallible");
    let status = response.status();
    let headers = response.headers().clone();
    let bytes = response
        .into_body()
        .collect()
        .await
        .expect("body")
        .to_bytes();
    (
        status,
        headers,
        String::from_utf8_lossy(&bytes).into_owned(),
    )
}

fn json(text: &str) -> serde_json::Value {
    serde_json::from_str(text).expect("JSON body")
}

#[tokio::test]
async fn reads_need_the_read_token() {
    let h = harness(Some(READ_TOKEN));
    for uri in [
        "/api/snapshot",
        "/api/events",
        "/metrics",
        "/api/jobs/7/frames/0.png",
    ] {
        let (status, _, body) = send(&h.app, get(uri, None)).await;
        assert_eq!(status, StatusCode::UNAUTHORIZED, "{uri}");
        let (status, _, body2) = send(&h.app, get(uri, Some("wrong-token-99"))).await;
        assert_eq!(status, StatusCode::UNAUTHORIZED, "{uri}");
        assert!(!body2.contains("wrong-token-99"), "{uri} echoes the token");
        assert!(body.contains("read token"), "{uri}: {body}");
    }
    let (status, _, _) = send(&h.app, get("/api/snapshot", Some(READ_TOKEN))).await;
    assert_eq!(status, StatusCode::OK);
    // Health and the static assets stay open; the assets load nothing from
    // elsewhere (the machines have no internet).
    for uri in ["/healthz", "/app.js", "/style.css"] {
        let (status, _, body) = send(&h.app, get(uri, None)).await;
        assert_eq!(status, StatusCode::OK, "{uri}");
        assert!(
            !body.contains("http://") && !body.contains("https://") && !body.contains("@import"),
            "{uri}"
        );
    }
}

#[tokio::test]
async fn open_reads_need_no_token() {
    let h = harness(None);
    let (status, _, _) = send(&h.app, get("/api/snapshot", None)).await;
    assert_eq!(status, StatusCode::OK);
}

#[tokio::test]
async fn page_is_served_with_its_first_snapshot_or_a_login_form() {
    let h = harness(Some(READ_TOKEN));
    let (status, headers, body) = send(&h.app, get("/", None)).await;
    assert_eq!(status, StatusCode::UNAUTHORIZED);
    assert!(body.contains("id=\"login-form\""), "{body}");
    assert!(!body.contains("orbit"), "the login page leaks the state");

    let (status, headers_ok, body) = send(&h.app, get("/", Some(READ_TOKEN))).await;
    assert_eq!(status, StatusCode::OK);
    assert!(
        headers_ok[header::CONTENT_TYPE]
            .to_str()
            .expect("ascii")
            .starts_with("text/html")
    );
    assert!(
        headers[header::CONTENT_SECURITY_POLICY]
            .to_str()
            .expect("ascii")
            .contains("default-src 'self'")
    );
    for id in [
        "id=\"jobs\"",
        "id=\"workers\"",
        "id=\"traffic\"",
        "id=\"submit-form\"",
    ] {
        assert!(body.contains(id), "page lacks {id}");
    }
    // The inlined snapshot cannot close its script element.
    assert!(
        body.contains("orbit \\u003cb>"),
        "initial snapshot not inlined"
    );
    assert!(!body.contains("orbit <b>"));
    assert!(
        !body.contains("http://") && !body.contains("https://"),
        "page loads external resources"
    );
}

#[tokio::test]
async fn login_sets_a_cookie_that_authorizes_reads() {
    let h = harness(Some(READ_TOKEN));
    let form = |token: &str| {
        Request::post("/login")
            .header(header::CONTENT_TYPE, "application/x-www-form-urlencoded")
            .body(Body::from(format!("token={token}")))
            .expect("request")
    };
    let (status, headers, _) = send(&h.app, form("nope-nope-nope")).await;
    assert_eq!(status, StatusCode::UNAUTHORIZED);
    assert!(headers.get(header::SET_COOKIE).is_none());

    let (status, headers, _) = send(&h.app, form(READ_TOKEN)).await;
    assert_eq!(status, StatusCode::SEE_OTHER);
    let cookie = headers[header::SET_COOKIE]
        .to_str()
        .expect("ascii")
        .to_string();
    assert!(cookie.contains("HttpOnly") && cookie.contains("SameSite=Strict"));
    assert!(
        !cookie.contains(READ_TOKEN),
        "the cookie holds the token in clear"
    );
    let pair = cookie.split(';').next().expect("name=value");
    let req = Request::get("/api/snapshot")
        .header(header::COOKIE, pair)
        .body(Body::empty())
        .expect("request");
    let (status, _, _) = send(&h.app, req).await;
    assert_eq!(status, StatusCode::OK);
}

#[tokio::test]
async fn snapshot_json_has_the_shape_the_page_reads() {
    let h = harness(None);
    let (status, _, body) = send(&h.app, get("/api/snapshot", None)).await;
    assert_eq!(status, StatusCode::OK);
    let v = json(&body);
    let pretty = serde_json::to_string_pretty(&v).expect("JSON");
    expect![[r#"
        {
          "at_unix_ms": 1002000,
          "frames": {
            "frames": [
              3,
              2,
              1,
              0
            ],
            "job": 7
          },
          "jobs": [
            {
              "cancellable": true,
              "eta_s": 2.0,
              "failure": null,
              "finished_unix_ms": null,
              "frames_done": 4,
              "frames_per_s": 2.0,
              "frames_total": 8,
              "id": 7,
              "name": "orbit <b>",
              "progress": 0.5,
              "started_unix_ms": 1000000,
              "state": "running"
            }
          ],
          "phases": [
            {
              "algorithm": "rayfront",
              "first_phase": 0,
              "frames": 8,
              "job": 7,
              "last_phase": 1,
              "reason": "the volume does not fit one cache"
            }
          ],
          "traffic": {
            "at_unix_ms": 1002000,
            "cells": [
              {
                "bytes": 0,
                "bytes_per_s": 0.0,
                "from": 1,
                "to": 1
              },
              {
                "bytes": 4000,
                "bytes_per_s": 2000.0,
                "from": 1,
                "to": 2
              },
              {
                "bytes": 2000,
                "bytes_per_s": 1000.0,
                "from": 2,
                "to": 1
              },
              {
                "bytes": 0,
                "bytes_per_s": 0.0,
                "from": 2,
                "to": 2
              }
            ],
            "max_bytes_per_s": 2000.0,
            "workers": [
              1,
              2
            ]
          },
          "workers": [
            {
              "blocked_share": 0.25,
              "cache_evictions": 0,
              "cache_hit_rate": 0.75,
              "cache_hits": 3,
              "cache_misses": 1,
              "cells_done": 500,
              "cells_per_s": 0.0,
              "id": 1,
              "name": "w1",
              "refused": 7,
              "state": "busy",
              "threads": 2,
              "version": "9.9.9-w1"
            }
          ]
        }"#]]
    .assert_eq(&pretty);
}

/// Reads the next complete SSE event (up to a blank line) from `body`.
async fn next_event(body: &mut Body, pending: &mut String) -> String {
    loop {
        if let Some(end) = pending.find("\n\n") {
            let event = pending[..end].to_string();
            pending.drain(..end + 2);
            if !event.starts_with(':') {
                return event;
            }
            continue;
        }
        let frame = tokio::time::timeout(Duration::from_secs(10), body.frame())
            .await
            .expect("an event within 10 s")
            .expect("stream open")
            .expect("frame");
        if let Ok(data) = frame.into_data() {
            pending.push_str(&String::from_utf8_lossy(&data));
        }
    }
}

#[tokio::test]
async fn event_stream_pushes_snapshots_and_changes() {
    let h = harness(Some(READ_TOKEN));
    let response = h
        .app
        .clone()
        .oneshot(get("/api/events", Some(READ_TOKEN)))
        .await
        .expect("infallible");
    assert_eq!(response.status(), StatusCode::OK);
    assert_eq!(
        response.headers()[header::CONTENT_TYPE],
        "text/event-stream"
    );
    let mut body = response.into_body();
    let mut pending = String::new();
    let first = next_event(&mut body, &mut pending).await;
    assert!(first.starts_with("event: snapshot\ndata: {"), "{first}");
    let data = first.split_once("data: ").expect("data line").1;
    assert_eq!(json(data)["jobs"][0]["state"], "running");

    // A change made through the backend shows up in a later event.
    h.backend.jobs.lock().expect("lock")[0].state = JobState::Failed;
    h.backend.changes.send_replace(());
    let second = next_event(&mut body, &mut pending).await;
    let data = second.split_once("data: ").expect("data line").1;
    assert_eq!(json(data)["jobs"][0]["state"], "failed");
}

#[tokio::test]
async fn change_signal_wakes_and_a_dropped_sender_goes_quiet() {
    let (tx, rx) = tokio::sync::watch::channel(());
    let mut changes = Some(rx);
    tx.send_replace(());
    tokio::time::timeout(
        Duration::from_secs(1),
        super::server::next_change(&mut changes),
    )
    .await
    .expect("a sent change wakes the stream");
    drop(tx);
    let quiet = tokio::time::timeout(
        Duration::from_secs(1),
        super::server::next_change(&mut changes),
    )
    .await;
    assert!(quiet.is_err(), "a dropped sender must not spin the stream");
    assert!(changes.is_none());
}

/// `name{labels}` → value for every sample line; checks the exposition's
/// syntax on the way.
fn parse_exposition(text: &str) -> Vec<(String, f64)> {
    assert!(text.ends_with("# EOF\n"), "no EOF marker");
    let mut samples = Vec::new();
    let mut counters = Vec::new();
    for line in text.lines() {
        if let Some(rest) = line.strip_prefix("# TYPE ") {
            let (name, kind) = rest.split_once(' ').expect("# TYPE name kind");
            assert!(name.starts_with("paravol_"), "{name} lacks the prefix");
            if kind == "counter" {
                counters.push(name.to_string());
            }
            continue;
        }
        if line.starts_with('#') {
            continue;
        }
        let (series, value) = line.rsplit_once(' ').expect("series value");
        let value: f64 = value.parse().expect("a numeric value");
        samples.push((series.to_string(), value));
    }
    for c in counters {
        assert!(
            samples
                .iter()
                .all(|(s, _)| !s.starts_with(&format!("{c}{{")) && s != &c),
            "counter {c} has a sample without _total"
        );
    }
    samples
}

fn sample(samples: &[(String, f64)], series: &str) -> f64 {
    samples
        .iter()
        .find(|(s, _)| s == series)
        .map(|(_, v)| *v)
        .unwrap_or_else(|| panic!("no sample {series} in {samples:?}"))
}

#[tokio::test]
async fn metrics_parse_and_counters_rise() {
    let h = harness(Some(READ_TOKEN));
    let scrape = || async {
        let (status, headers, body) = send(&h.app, get("/metrics", Some(READ_TOKEN))).await;
        assert_eq!(status, StatusCode::OK);
        assert!(
            headers[header::CONTENT_TYPE]
                .to_str()
                .expect("ascii")
                .starts_with("application/openmetrics-text")
        );
        parse_exposition(&body)
    };
    let before = scrape().await;
    assert_eq!(sample(&before, "paravol_frames_done_total"), 0.0);
    // Every failure kind is a series from the first scrape.
    for kind in ["job", "frame", "worker_lost", "epoch"] {
        let series = format!("paravol_failures_total{{kind=\"{kind}\"}}");
        assert_eq!(sample(&before, &series), 0.0, "{series}");
    }

    h.metrics.frame_done(Duration::from_millis(300));
    h.metrics.frame_done(Duration::from_millis(30));
    h.metrics.tile_done();
    h.metrics.peer_bytes_sent("w1", "w2", 4096);
    h.metrics.peer_cells_received("w1", "w2", 3);
    h.metrics.message_refused(Refusal::Stale);
    h.metrics.lease_renewal();
    h.metrics.epoch_started();
    h.metrics.failure(crate::Failure::WorkerLost);
    let report = |epoch, hits, blocked_ms, bytes| WorkerTotals {
        job: 7,
        epoch,
        cache_hits: hits,
        cache_misses: 1,
        cache_evictions: 0,
        blocked_ms,
        bytes_to: vec![("w2".into(), bytes)],
        cells_to: vec![("w2".into(), bytes / 100)],
        bytes_from: vec![("w3".into(), bytes / 2)],
        cells_from: vec![("w3".into(), bytes / 200)],
    };
    h.metrics.worker_report("w1", &report(1, 10, 500, 1000));
    h.metrics.worker_report("w1", &report(1, 25, 1500, 3000));
    // A new epoch restarts the worker's figures: they count anew.
    h.metrics.worker_report("w1", &report(2, 5, 250, 100));

    let after = scrape().await;
    for (series, want) in [
        ("paravol_frames_done_total", 2.0),
        ("paravol_tiles_done_total", 1.0),
        ("paravol_frame_latency_seconds_count", 2.0),
        (
            "paravol_peer_sent_bytes_total{from=\"w1\",to=\"w2\"}",
            4096.0 + 3000.0 + 100.0,
        ),
        (
            "paravol_peer_cells_received_total{from=\"w1\",to=\"w2\"}",
            3.0,
        ),
        // Reports: 10 + (30 - 10) in epoch 1, then 1 anew in epoch 2.
        ("paravol_peer_cells_sent_total{from=\"w1\",to=\"w2\"}", 31.0),
        (
            "paravol_peer_received_bytes_total{from=\"w3\",to=\"w1\"}",
            1500.0 + 50.0,
        ),
        (
            "paravol_peer_cells_received_total{from=\"w3\",to=\"w1\"}",
            15.0,
        ),
        ("paravol_messages_refused_total{reason=\"stale\"}", 1.0),
        ("paravol_lease_renewals_total", 1.0),
        ("paravol_epochs_total", 1.0),
        ("paravol_failures_total{kind=\"worker_lost\"}", 1.0),
        ("paravol_cache_hits_total{worker=\"w1\"}", 30.0),
        ("paravol_cache_misses_total{worker=\"w1\"}", 2.0),
        ("paravol_blocked_seconds_total{worker=\"w1\"}", 1.75),
    ] {
        assert!(
            (sample(&after, series) - want).abs() < 1e-9,
            "{series}: want {want}"
        );
    }
    let latency_sum = sample(&after, "paravol_frame_latency_seconds_sum");
    assert!((latency_sum - 0.33).abs() < 1e-9, "{latency_sum}");
}

#[tokio::test]
async fn actions_check_the_token_and_name_the_field() {
    let h = harness(None);
    let (status, _, body) = send(&h.app, post("/api/jobs", None, "frames = 3")).await;
    assert_eq!(status, StatusCode::UNAUTHORIZED, "{body}");

    let (status, _, body) = send(&h.app, post("/api/jobs", Some(ACTION_TOKEN), "name = 'x'")).await;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY);
    let v = json(&body);
    assert_eq!(v["field"], "camera.frames");
    assert_eq!(v["error"], "camera.frames: missing");

    let (status, _, body) = send(&h.app, post("/api/jobs", Some(ACTION_TOKEN), "frames = 3")).await;
    assert_eq!(status, StatusCode::CREATED);
    assert_eq!(json(&body)["job_id"], 8);

    let (status, _, _) = send(
        &h.app,
        post("/api/jobs/7/cancel", Some("wrong-token-99"), ""),
    )
    .await;
    assert_eq!(status, StatusCode::UNAUTHORIZED);
    let (status, _, body) = send(&h.app, post("/api/jobs/99/cancel", Some(ACTION_TOKEN), "")).await;
    assert_eq!(status, StatusCode::NOT_FOUND);
    assert_eq!(json(&body)["error"], "no job 99");
    let (status, _, body) = send(
        &h.app,
        post("/api/jobs/seven/cancel", Some(ACTION_TOKEN), ""),
    )
    .await;
    assert_eq!(status, StatusCode::NOT_FOUND);
    assert_eq!(json(&body)["field"], "id");
    let (status, _, body) = send(&h.app, post("/api/jobs/7/cancel", Some(ACTION_TOKEN), "")).await;
    assert_eq!(status, StatusCode::OK);
    assert_eq!(json(&body)["state"], "cancelled");
    assert_eq!(
        h.backend.jobs.lock().expect("lock")[0].state,
        JobState::Cancelled
    );

    // Another site's page cannot post, even with the right token.
    let mut cross = post("/api/jobs/7/cancel", Some(ACTION_TOKEN), "");
    cross
        .headers_mut()
        .insert(header::HOST, "127.0.0.1:8080".parse().expect("header"));
    cross.headers_mut().insert(
        header::ORIGIN,
        "http://evil.example".parse().expect("header"),
    );
    let (status, _, _) = send(&h.app, cross).await;
    assert_eq!(status, StatusCode::FORBIDDEN);

    let huge = "x".repeat(crate::MAX_BODY_BYTES + 1);
    let (status, _, _) = send(&h.app, post("/api/jobs", Some(ACTION_TOKEN), &huge)).await;
    assert_eq!(status, StatusCode::PAYLOAD_TOO_LARGE);
}

#[tokio::test]
async fn frames_are_served_as_png_and_others_are_not_found() {
    let h = harness(None);
    let (status, headers, _) = send(&h.app, get("/api/jobs/7/frames/3.png", None)).await;
    assert_eq!(status, StatusCode::OK);
    assert_eq!(headers[header::CONTENT_TYPE], "image/png");
    for uri in [
        "/api/jobs/7/frames/4.png",
        "/api/jobs/7/frames/3.gif",
        "/api/jobs/x/frames/3.png",
        "/api/jobs/7/frames/..%2Fsecret.png",
    ] {
        let (status, _, _) = send(&h.app, get(uri, None)).await;
        assert_eq!(status, StatusCode::NOT_FOUND, "{uri}");
    }
}

#[tokio::test]
async fn serve_ends_open_event_streams_on_shutdown() {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
        .await
        .expect("bind");
    let addr = listener.local_addr().expect("addr");
    let backend = Arc::new(FakeBackend::new(None));
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(crate::serve(
        listener,
        backend,
        Arc::new(Metrics::new()),
        async move {
            let _ = stop_rx.await;
        },
    ));
    let mut client = tokio::net::TcpStream::connect(addr).await.expect("connect");
    client
        .write_all(b"GET /api/events HTTP/1.1\r\nHost: test\r\n\r\n")
        .await
        .expect("write");
    let mut seen = Vec::new();
    let mut buf = [0u8; 4096];
    while !String::from_utf8_lossy(&seen).contains("event: snapshot") {
        let n = tokio::time::timeout(Duration::from_secs(10), client.read(&mut buf))
            .await
            .expect("an event within 10 s")
            .expect("read");
        assert!(n > 0, "closed before the first event");
        seen.extend_from_slice(&buf[..n]);
    }
    let _ = stop_tx.send(());
    // Well inside the grace period: the stream ends, so the server does.
    let result = tokio::time::timeout(crate::SHUTDOWN_GRACE / 2, server)
        .await
        .expect("serve returns once its streams end")
        .expect("no panic");
    assert!(result.is_ok(), "{result:?}");
}

#[tokio::test]
async fn metrics_router_serves_metrics_behind_its_token() {
    let metrics = Arc::new(Metrics::new());
    let app = crate::metrics_router(metrics.clone(), Some(READ_TOKEN.into()));
    let (status, _, _) = send(&app, get("/metrics", None)).await;
    assert_eq!(status, StatusCode::UNAUTHORIZED);
    let (status, _, _) = send(&app, get("/healthz", None)).await;
    assert_eq!(status, StatusCode::OK);
    metrics.tile_done();
    let (status, _, body) = send(&app, get("/metrics", Some(READ_TOKEN))).await;
    assert_eq!(status, StatusCode::OK);
    assert_eq!(
        sample(&parse_exposition(&body), "paravol_tiles_done_total"),
        1.0
    );
    let open = crate::metrics_router(metrics, None);
    let (status, _, _) = send(&open, get("/metrics", None)).await;
    assert_eq!(status, StatusCode::OK);
}
