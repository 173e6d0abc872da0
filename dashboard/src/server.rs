//! The axum router: the page, its JSON and event stream, frames, actions,
//! `/metrics` and `/healthz`.
//!
//! Who may call what: `/healthz`, `/login` and the static assets are open;
//! every other GET needs a token the backend's `authorize_read` accepts
//! (bearer header or login cookie); the two POST actions pass the request's
//! token to the backend, which checks it exactly as the gRPC `submit` and
//! `cancel` do, and refuse a browser request from another origin. Invariants: the backend is only called on blocking threads;
//! no response contains a token; request bodies are capped at
//! [`MAX_BODY_BYTES`]; the event stream polls the backend only while a client
//! is connected.

use std::convert::Infallible;
use std::sync::Arc;
use std::time::Duration;

use axum::Router;
use axum::extract::{DefaultBodyLimit, Path, State};
use axum::http::header::{CACHE_CONTROL, CONTENT_SECURITY_POLICY, CONTENT_TYPE, SET_COOKIE};
use axum::http::{HeaderMap, HeaderValue, StatusCode};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Redirect, Response};
use axum::routing::{get, post};
use futures::Stream;
use serde::Deserialize;
use tokio::sync::watch;
use tokio::time::Instant;

use crate::auth::{request_token, same_origin, set_cookie};
use crate::metrics::{self, Metrics};
use crate::model::{ActionError, Backend, JobId};
use crate::view::{FrameStrip, PageView, RateTracker, STRIP_FRAMES, focus_job, page_view};

/// The largest request body accepted (a job's TOML is a few kB).
pub const MAX_BODY_BYTES: usize = 1 << 20;

/// How often the event stream pushes a snapshot without a change signal.
pub const EVENT_INTERVAL: Duration = Duration::from_millis(500);

/// The shortest gap between two events, so a burst of changes (one per
/// tile) does not flood the page.
pub const MIN_EVENT_GAP: Duration = Duration::from_millis(100);

const INDEX_HTML: &str = include_str!("../assets/index.html");
const LOGIN_HTML: &str = include_str!("../assets/login.html");
const APP_JS: &str = include_str!("../assets/app.js");
const STYLE_CSS: &str = include_str!("../assets/style.css");
const SNAPSHOT_PLACEHOLDER: &str = "{\"initial\":null}";
const LOGIN_MESSAGE_PLACEHOLDER: &str = "<!--MESSAGE-->";
const CSP: &str = "default-src 'self'; img-src 'self' data:; style-src 'self'; \
                   script-src 'self'; connect-src 'self'; frame-ancestors 'none'";

/// How long [`serve`] lets requests finish after its shutdown signal.
pub const SHUTDOWN_GRACE: Duration = Duration::from_secs(5);

#[derive(Clone)]
struct AppState {
    backend: Arc<dyn Backend>,
    metrics: Arc<Metrics>,
    rates: Arc<RateTracker>,
    /// Ends the event streams when the server shuts down (None: never).
    closing: Option<watch::Receiver<bool>>,
}

/// The dashboard's routes, for a caller that runs its own `axum::serve`
/// (its event streams never end on their own: prefer [`serve`]).
pub fn router(backend: Arc<dyn Backend>, metrics: Arc<Metrics>) -> Router {
    build(backend, metrics, None)
}

/// Serves the dashboard on `listener` until `shutdown` resolves; then the
/// event streams end, other requests get [`SHUTDOWN_GRACE`] to finish, and
/// the rest are dropped.
pub async fn serve(
    listener: tokio::net::TcpListener,
    backend: Arc<dyn Backend>,
    metrics: Arc<Metrics>,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let (closing_tx, closing_rx) = watch::channel(false);
    let (fired_tx, fired_rx) = tokio::sync::oneshot::channel::<()>();
    let app = build(backend, metrics, Some(closing_rx));
    let signal = async move {
        shutdown.await;
        closing_tx.send_replace(true);
        let _ = fired_tx.send(());
    };
    let server = axum::serve(listener, app).with_graceful_shutdown(signal);
    let grace = async move {
        if fired_rx.await.is_err() {
            std::future::pending::<()>().await;
        }
        tokio::time::sleep(SHUTDOWN_GRACE).await;
    };
    tokio::select! {
        result = server => result,
        () = grace => {
            tracing::warn!("dashboard requests still open after the grace period; dropping them");
            Ok(())
        }
    }
}

fn build(
    backend: Arc<dyn Backend>,
    metrics: Arc<Metrics>,
    closing: Option<watch::Receiver<bool>>,
) -> Router {
    let state = AppState {
        backend,
        metrics,
        rates: Arc::new(RateTracker::default()),
        closing,
    };
    Router::new()
        .route("/", get(index))
        .route("/app.js", get(app_js))
        .route("/style.css", get(style_css))
        .route("/login", post(login))
        .route("/api/snapshot", get(snapshot))
        .route("/api/events", get(events))
        .route("/api/jobs", post(submit))
        .route("/api/jobs/{id}/cancel", post(cancel))
        .route("/api/jobs/{id}/frames/{file}", get(frame))
        .route("/metrics", get(metrics_text))
        .route("/healthz", get(healthz))
        .layer(DefaultBodyLimit::max(MAX_BODY_BYTES))
        .with_state(state)
}

/// Runs `f` on a blocking thread; a panic in the backend becomes a 500.
async fn blocking<T: Send + 'static>(
    f: impl FnOnce() -> T + Send + 'static,
) -> Result<T, Response> {
    tokio::task::spawn_blocking(f).await.map_err(|e| {
        tracing::error!(error = %e, "dashboard backend call failed");
        (StatusCode::INTERNAL_SERVER_ERROR, "internal error").into_response()
    })
}

/// Checks the request's read token; Err is the response to send instead.
async fn check_read(state: &AppState, headers: &HeaderMap) -> Result<(), Response> {
    let token = request_token(headers);
    let backend = state.backend.clone();
    if blocking(move || backend.authorize_read(token.as_deref())).await? {
        Ok(())
    } else {
        Err(json_error(
            StatusCode::UNAUTHORIZED,
            "the read token is missing or wrong",
            None,
        ))
    }
}

async fn build_view(state: &AppState) -> Result<PageView, Response> {
    let backend = state.backend.clone();
    let rates = state.rates.clone();
    blocking(move || {
        let snapshot = backend.snapshot();
        let frames = focus_job(&snapshot.jobs).map(|job| FrameStrip {
            job,
            frames: backend.latest_frames(job, STRIP_FRAMES),
        });
        page_view(snapshot, &rates, frames)
    })
    .await
}

async fn index(State(state): State<AppState>, headers: HeaderMap) -> Response {
    if check_read(&state, &headers).await.is_err() {
        return login_page(StatusCode::UNAUTHORIZED, "");
    }
    let view = match build_view(&state).await {
        Ok(v) => v,
        Err(r) => return r,
    };
    // The first snapshot is inlined so the page renders before any request
    // of its own; `<` is escaped so no string can close the script element.
    let json = serde_json::to_string(&view)
        .unwrap_or_else(|_| "null".into())
        .replace('<', "\\u003c");
    let html = INDEX_HTML.replace(SNAPSHOT_PLACEHOLDER, &json);
    html_response(StatusCode::OK, html)
}

fn login_page(status: StatusCode, message: &str) -> Response {
    html_response(
        status,
        LOGIN_HTML.replace(LOGIN_MESSAGE_PLACEHOLDER, message),
    )
}

fn html_response(status: StatusCode, html: String) -> Response {
    (
        status,
        [
            (CONTENT_TYPE, "text/html; charset=utf-8"),
            (CONTENT_SECURITY_POLICY, CSP),
            (CACHE_CONTROL, "no-store"),
        ],
        html,
    )
        .into_response()
}

async fn app_js() -> Response {
    ([(CONTENT_TYPE, "text/javascript; charset=utf-8")], APP_JS).into_response()
}

async fn style_css() -> Response {
    ([(CONTENT_TYPE, "text/css; charset=utf-8")], STYLE_CSS).into_response()
}

#[derive(Deserialize)]
struct LoginForm {
    token: String,
}

async fn login(
    State(state): State<AppState>,
    headers: HeaderMap,
    axum::Form(form): axum::Form<LoginForm>,
) -> Response {
    if !same_origin(&headers) {
        return cross_origin();
    }
    let backend = state.backend.clone();
    let token = form.token.clone();
    let ok = match blocking(move || backend.authorize_read(Some(&token))).await {
        Ok(ok) => ok,
        Err(r) => return r,
    };
    if !ok {
        return login_page(StatusCode::UNAUTHORIZED, "That token is not accepted.");
    }
    let mut response = Redirect::to("/").into_response();
    match HeaderValue::from_str(&set_cookie(&form.token)) {
        Ok(cookie) => {
            response.headers_mut().insert(SET_COOKIE, cookie);
            response
        }
        Err(_) => login_page(StatusCode::BAD_REQUEST, "That token cannot be stored."),
    }
}

async fn snapshot(State(state): State<AppState>, headers: HeaderMap) -> Response {
    if let Err(r) = check_read(&state, &headers).await {
        return r;
    }
    match build_view(&state).await {
        Ok(view) => ([(CACHE_CONTROL, "no-store")], axum::Json(view)).into_response(),
        Err(r) => r,
    }
}

struct EventState {
    app: AppState,
    changes: Option<watch::Receiver<()>>,
    closing: Option<watch::Receiver<bool>>,
    last_sent: Option<Instant>,
}

async fn events(State(state): State<AppState>, headers: HeaderMap) -> Response {
    if let Err(r) = check_read(&state, &headers).await {
        return r;
    }
    let changes = state.backend.changes();
    let closing = state.closing.clone();
    let start = EventState {
        app: state,
        changes,
        closing,
        last_sent: None,
    };
    Sse::new(event_stream(start))
        .keep_alive(KeepAlive::default())
        .into_response()
}

/// One snapshot at once, then one per [`EVENT_INTERVAL`] or per change,
/// whichever comes first, never closer than [`MIN_EVENT_GAP`]; ends when the
/// server closes.
fn event_stream(start: EventState) -> impl Stream<Item = Result<Event, Infallible>> {
    futures::stream::unfold(start, |mut s| async move {
        if let Some(last) = s.last_sent {
            let wait = async {
                tokio::time::sleep_until(last + MIN_EVENT_GAP).await;
                tokio::select! {
                    () = tokio::time::sleep_until(last + EVENT_INTERVAL) => {}
                    () = next_change(&mut s.changes) => {}
                }
            };
            tokio::select! {
                () = wait => {}
                () = closed(&mut s.closing) => return None,
            }
        }
        s.last_sent = Some(Instant::now());
        let event = match build_view(&s.app).await {
            Ok(view) => Event::default()
                .event("snapshot")
                .json_data(&view)
                .unwrap_or_else(|_| Event::default().event("error").data("encoding failed")),
            Err(_) => Event::default().event("error").data("snapshot failed"),
        };
        Some((Ok(event), s))
    })
}

/// Resolves when the backend signals a change; never, if it has no signal
/// or the signal's sender is gone.
pub(crate) async fn next_change(changes: &mut Option<watch::Receiver<()>>) {
    if let Some(rx) = changes.as_mut() {
        if rx.changed().await.is_ok() {
            return;
        }
        *changes = None;
    }
    std::future::pending::<()>().await;
}

/// Resolves when the server starts closing (or its signal is gone); never
/// without a signal.
async fn closed(closing: &mut Option<watch::Receiver<bool>>) {
    match closing.as_mut() {
        Some(rx) => {
            // Err: the sender is gone, which also means the server is closing.
            let _ = rx.wait_for(|closing| *closing).await;
        }
        None => std::future::pending::<()>().await,
    }
}

async fn frame(
    State(state): State<AppState>,
    headers: HeaderMap,
    Path((id, file)): Path<(String, String)>,
) -> Response {
    if let Err(r) = check_read(&state, &headers).await {
        return r;
    }
    let parsed = id.parse::<JobId>().ok().zip(
        file.strip_suffix(".png")
            .and_then(|n| n.parse::<u32>().ok()),
    );
    let Some((job, n)) = parsed else {
        return json_error(
            StatusCode::NOT_FOUND,
            "frames are at /api/jobs/<job id>/frames/<frame number>.png",
            None,
        );
    };
    let backend = state.backend.clone();
    match blocking(move || backend.frame_png(job, n)).await {
        Ok(Some(png)) => (
            [
                (CONTENT_TYPE, "image/png"),
                // A written frame never changes: its pixels are deterministic.
                (CACHE_CONTROL, "private, max-age=3600"),
            ],
            png,
        )
            .into_response(),
        Ok(None) => json_error(
            StatusCode::NOT_FOUND,
            &format!("job {job} has no frame {n} yet"),
            None,
        ),
        Err(r) => r,
    }
}

async fn cancel(
    State(state): State<AppState>,
    headers: HeaderMap,
    Path(id): Path<String>,
) -> Response {
    if !same_origin(&headers) {
        return cross_origin();
    }
    let Ok(job) = id.parse::<JobId>() else {
        return json_error(StatusCode::NOT_FOUND, "a job id is a number", Some("id"));
    };
    let token = request_token(&headers).unwrap_or_default();
    let backend = state.backend.clone();
    match blocking(move || backend.cancel(job, &token)).await {
        Ok(Ok(job_state)) => {
            axum::Json(serde_json::json!({ "job_id": job, "state": job_state })).into_response()
        }
        Ok(Err(e)) => action_error(&e),
        Err(r) => r,
    }
}

async fn submit(State(state): State<AppState>, headers: HeaderMap, body: String) -> Response {
    if !same_origin(&headers) {
        return cross_origin();
    }
    let token = request_token(&headers).unwrap_or_default();
    let backend = state.backend.clone();
    match blocking(move || backend.submit(&body, &token)).await {
        Ok(Ok(job)) => (
            StatusCode::CREATED,
            axum::Json(serde_json::json!({ "job_id": job })),
        )
            .into_response(),
        Ok(Err(e)) => action_error(&e),
        Err(r) => r,
    }
}

async fn metrics_text(State(state): State<AppState>, headers: HeaderMap) -> Response {
    if let Err(r) = check_read(&state, &headers).await {
        return r;
    }
    let m = state.metrics.clone();
    match blocking(move || m.encode()).await {
        Ok(text) => ([(CONTENT_TYPE, metrics::CONTENT_TYPE)], text).into_response(),
        Err(r) => r,
    }
}

async fn healthz() -> Response {
    ([(CONTENT_TYPE, "text/plain; charset=utf-8")], "ok\n").into_response()
}

fn cross_origin() -> Response {
    json_error(
        StatusCode::FORBIDDEN,
        "actions must come from the dashboard's own page",
        None,
    )
}

/// The one mapping from [`ActionError`] to an HTTP status.
fn action_error(e: &ActionError) -> Response {
    let (status, field) = match e {
        ActionError::Unauthorized => (StatusCode::UNAUTHORIZED, None),
        ActionError::NoSuchJob(_) => (StatusCode::NOT_FOUND, None),
        ActionError::Invalid { field, .. } => {
            (StatusCode::UNPROCESSABLE_ENTITY, Some(field.as_str()))
        }
        ActionError::Internal(_) => (StatusCode::INTERNAL_SERVER_ERROR, None),
    };
    json_error(status, &e.to_string(), field)
}

fn json_error(status: StatusCode, message: &str, field: Option<&str>) -> Response {
    (
        status,
        axum::Json(serde_json::json!({ "error": message, "field": field })),
    )
        .into_response()
}
