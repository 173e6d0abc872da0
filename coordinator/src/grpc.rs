//! The gRPC adapter: decodes requests, calls the manager, encodes replies,
//! and runs the manager's file tasks off the runtime threads.
//!
//! Invariant: domain errors map to `tonic::Code` in exactly one function,
//! [`status`].

use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use paravol_proto::pb;
use paravol_proto::pb::coordinator_server::Coordinator;
use sha2::{Digest, Sha256};
use tokio::sync::mpsc;
use tokio_stream::Stream;
use tokio_stream::wrappers::UnboundedReceiverStream;
use tonic::{Request, Response, Status};

use crate::manager::{FrameTask, GifTask, Manager, ManagerError};

/// Maps a domain error to a gRPC status (the one place that does).
pub fn status(e: ManagerError) -> Status {
    match e {
        ManagerError::BadSpec(m) => Status::invalid_argument(m),
        ManagerError::Unauthorized => {
            Status::unauthenticated("the submission token is missing or wrong")
        }
        ManagerError::NoSuchJob(_) | ManagerError::NoSuchFile { .. } => {
            Status::not_found(e.to_string())
        }
        ManagerError::NotRegistered(_) => Status::failed_precondition(e.to_string()),
        ManagerError::Store(_) => Status::internal(e.to_string()),
    }
}

/// Shared state of the service.
#[derive(Debug, Clone)]
pub struct Shared {
    /// The manager.
    pub manager: Arc<Mutex<Manager>>,
    /// Time origin.
    pub epoch: Instant,
}

impl Shared {
    /// Milliseconds since start.
    pub fn now_ms(&self) -> u64 {
        self.epoch.elapsed().as_millis() as u64
    }

    /// Locks the manager.
    pub fn lock(&self) -> std::sync::MutexGuard<'_, Manager> {
        self.manager.lock().unwrap_or_else(|e| e.into_inner())
    }
}

/// Writes a frame's PNG atomically, then records it.
pub fn write_frame(shared: Shared, task: FrameTask) {
    tokio::task::spawn_blocking(move || {
        let result = (|| -> Result<String, String> {
            let png = task.image.to_png().map_err(|e| e.to_string())?;
            let tmp = task.path.with_extension("png.tmp");
            std::fs::write(&tmp, &png).map_err(|e| format!("{}: {e}", tmp.display()))?;
            std::fs::rename(&tmp, &task.path)
                .map_err(|e| format!("{}: {e}", task.path.display()))?;
            Ok(paravol_common::volume::hex(&Sha256::digest(&png)))
        })();
        let now = shared.now_ms();
        match result {
            Ok(sha) => {
                let gif = shared.lock().frame_written(task.job, task.frame, &sha, now);
                if let Some(g) = gif {
                    write_gif(shared.clone(), g);
                }
            }
            Err(e) => shared.lock().frame_failed(task.job, task.frame, &e, now),
        }
    });
}

/// Writes the animation from the frame files, then finishes the job.
fn write_gif(shared: Shared, task: GifTask) {
    tokio::task::spawn_blocking(move || {
        let result = (|| -> Result<(), String> {
            let tmp = task.path.with_extension("gif.tmp");
            let file =
                std::fs::File::create(&tmp).map_err(|e| format!("{}: {e}", tmp.display()))?;
            let mut writer: Option<
                paravol_common::image::GifWriter<std::io::BufWriter<std::fs::File>>,
            > = None;
            let mut out = Some(std::io::BufWriter::new(file));
            for path in &task.frames {
                let image = read_png(path)?;
                if writer.is_none() {
                    let w = paravol_common::image::GifWriter::new(
                        out.take().ok_or("the animation writer was lost")?,
                        image.width,
                        image.height,
                        4,
                    )
                    .map_err(|e| e.to_string())?;
                    writer = Some(w);
                }
                if let Some(w) = writer.as_mut() {
                    w.add(&image).map_err(|e| e.to_string())?;
                }
            }
            drop(writer);
            std::fs::rename(&tmp, &task.path)
                .map_err(|e| format!("{}: {e}", task.path.display()))?;
            Ok(())
        })();
        let now = shared.now_ms();
        shared.lock().job_finished(task.job, result, now);
    });
}

/// Reads an 8-bit RGB or RGBA PNG back into an image.
fn read_png(path: &std::path::Path) -> Result<paravol_common::image::Image, String> {
    let file = std::fs::File::open(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let mut decoder = png::Decoder::new(std::io::BufReader::new(file));
    decoder.set_transformations(png::Transformations::EXPAND);
    let mut reader = decoder
        .read_info()
        .map_err(|e| format!("{}: {e}", path.display()))?;
    let mut buf = vec![0u8; reader.output_buffer_size().ok_or("PNG too large")?];
    let info = reader
        .next_frame(&mut buf)
        .map_err(|e| format!("{}: {e}", path.display()))?;
    let channels = info.color_type.samples();
    let pixels = buf[..info.buffer_size()]
        .chunks_exact(channels)
        .map(|p| {
            [
                f32::from(p[0]) / 255.0,
                f32::from(p[1]) / 255.0,
                f32::from(p[2]) / 255.0,
                1.0,
            ]
        })
        .collect();
    Ok(paravol_common::image::Image {
        width: info.width,
        height: info.height,
        pixels,
    })
}

type Boxed<T> = Pin<Box<dyn Stream<Item = Result<T, Status>> + Send>>;

#[tonic::async_trait]
impl Coordinator for Shared {
    async fn register(
        &self,
        request: Request<pb::RegisterRequest>,
    ) -> Result<Response<pb::RegisterReply>, Status> {
        let now = self.now_ms();
        Ok(Response::new(self.lock().register(request.get_ref(), now)))
    }

    async fn heartbeat(
        &self,
        request: Request<pb::HeartbeatRequest>,
    ) -> Result<Response<pb::HeartbeatReply>, Status> {
        let now = self.now_ms();
        Ok(Response::new(
            self.lock().heartbeat(request.into_inner(), now),
        ))
    }

    async fn leave(
        &self,
        request: Request<pb::LeaveRequest>,
    ) -> Result<Response<pb::LeaveReply>, Status> {
        let now = self.now_ms();
        let r = request.into_inner();
        let ok = self.lock().leave(r.worker_id, r.incarnation, now);
        Ok(Response::new(pb::LeaveReply { ok }))
    }

    type AssignmentsStream = Boxed<pb::Assignment>;

    async fn assignments(
        &self,
        request: Request<pb::AssignmentsRequest>,
    ) -> Result<Response<Self::AssignmentsStream>, Status> {
        let r = request.into_inner();
        let (tx, rx) = mpsc::unbounded_channel();
        let now = self.now_ms();
        self.lock()
            .open_assignments(r.worker_id, r.incarnation, tx, now)
            .map_err(status)?;
        Ok(Response::new(Box::pin(UnboundedReceiverStream::new(rx))))
    }

    async fn submit_tiles(
        &self,
        request: Request<tonic::Streaming<pb::TileResult>>,
    ) -> Result<Response<pb::SubmitTilesReply>, Status> {
        let mut stream = request.into_inner();
        let (mut accepted, mut refused) = (0u64, 0u64);
        while let Some(tile) = stream.message().await? {
            let (job, frame) = (tile.job_id, tile.frame);
            let result = self.lock().tile(tile);
            match result {
                Ok(Some(task)) => {
                    accepted += 1;
                    write_frame(self.clone(), task);
                }
                Ok(None) => accepted += 1,
                Err(why) => {
                    refused += 1;
                    tracing::debug!(job, frame, %why, "tile refused");
                }
            }
        }
        Ok(Response::new(pb::SubmitTilesReply { accepted, refused }))
    }

    async fn submit_job(
        &self,
        request: Request<pb::SubmitJobRequest>,
    ) -> Result<Response<pb::SubmitJobReply>, Status> {
        let r = request.into_inner();
        let now = self.now_ms();
        let shared = self.clone();
        // Resolving opens the dataset: keep it off the runtime threads.
        let reply =
            tokio::task::spawn_blocking(move || shared.lock().submit(&r.spec_toml, &r.token, now))
                .await
                .map_err(|e| Status::internal(e.to_string()))?;
        reply.map(Response::new).map_err(status)
    }

    type WatchJobStream = Boxed<pb::JobEvent>;

    async fn watch_job(
        &self,
        request: Request<pb::WatchJobRequest>,
    ) -> Result<Response<Self::WatchJobStream>, Status> {
        let (tx, rx) = mpsc::unbounded_channel();
        self.lock()
            .watch(request.get_ref().job_id, tx)
            .map_err(status)?;
        Ok(Response::new(Box::pin(UnboundedReceiverStream::new(rx))))
    }

    async fn list_jobs(
        &self,
        _request: Request<pb::ListJobsRequest>,
    ) -> Result<Response<pb::ListJobsReply>, Status> {
        self.lock().list().map(Response::new).map_err(status)
    }

    async fn cancel_job(
        &self,
        request: Request<pb::CancelJobRequest>,
    ) -> Result<Response<pb::CancelJobReply>, Status> {
        let r = request.into_inner();
        let now = self.now_ms();
        self.lock()
            .cancel(r.job_id, &r.token, now)
            .map(Response::new)
            .map_err(status)
    }

    async fn list_workers(
        &self,
        _request: Request<pb::ListWorkersRequest>,
    ) -> Result<Response<pb::ListWorkersReply>, Status> {
        let now = self.now_ms();
        Ok(Response::new(self.lock().list_workers(now)))
    }

    async fn fetch_file(
        &self,
        request: Request<pb::FetchFileRequest>,
    ) -> Result<Response<pb::FetchFileReply>, Status> {
        let r = request.into_inner();
        let path = self.lock().file_path(r.job_id, &r.name).map_err(status)?;
        let data = tokio::fs::read(&path)
            .await
            .map_err(|e| Status::internal(format!("{}: {e}", path.display())))?;
        Ok(Response::new(pb::FetchFileReply { data }))
    }
}
