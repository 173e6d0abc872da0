//! The gRPC adapter: decodes requests, calls the service, encodes replies
//! (through [`convert`]), and hands the service's file tasks to
//! [`crate::files`].
//!
//! Invariants:
//! - domain errors map to `tonic::Code` in exactly one function, [`status`];
//! - no domain logic here: every handler is check the caller (`auth`),
//!   decode, call, encode.

pub mod convert;

use std::pin::Pin;

use paravol_proto::pb;
use paravol_proto::pb::coordinator_server::Coordinator;
use tokio::sync::mpsc;
use tokio_stream::wrappers::UnboundedReceiverStream;
use tokio_stream::{Stream, StreamExt};
use tonic::{Request, Response, Status};

use crate::auth;
use crate::files::write_frame;
use crate::service::{ServiceError, Shared};

/// Maps a domain error to a gRPC status (the one place that does).
pub fn status(e: ServiceError) -> Status {
    match e {
        ServiceError::BadSpec(m) => Status::invalid_argument(m),
        ServiceError::Unauthorized => Status::unauthenticated(e.to_string()),
        ServiceError::NoSuchJob(_) | ServiceError::NoSuchFile { .. } => {
            Status::not_found(e.to_string())
        }
        ServiceError::NotRegistered(_) => Status::failed_precondition(e.to_string()),
        ServiceError::Ending(_) => Status::unavailable(e.to_string()),
        ServiceError::Store(_) | ServiceError::OutDir { .. } | ServiceError::Random(_) => {
            Status::internal(e.to_string())
        }
    }
}

/// Checks a read RPC's caller (see [`auth::Auth::read`]).
fn read<T>(request: &Request<T>, what: &str) -> Result<(), Status> {
    auth::of(request)?.read(
        auth::caller(request).as_ref(),
        auth::bearer(request).as_deref(),
        what,
    )
}

type Boxed<T> = Pin<Box<dyn Stream<Item = Result<T, Status>> + Send>>;

#[tonic::async_trait]
impl Coordinator for Shared {
    async fn register(
        &self,
        request: Request<pb::RegisterRequest>,
    ) -> Result<Response<pb::RegisterReply>, Status> {
        let auth = auth::of(&request)?;
        let now = self.now_ms();
        let (hello, who) =
            auth.register(auth::caller(&request), convert::hello(request.get_ref()))?;
        if let Err(why) = crate::registry::check_version(&hello.version, env!("CARGO_PKG_VERSION"))
        {
            tracing::warn!(name = %hello.name, grpc = %hello.grpc_addr, "refused a worker: {why}");
            return Err(Status::failed_precondition(why));
        }
        let reply = self.lock().register(&hello, now).map_err(status)?;
        auth.bind(reply.worker, who.as_ref());
        Ok(Response::new(convert::registered(reply)))
    }

    async fn heartbeat(
        &self,
        request: Request<pb::HeartbeatRequest>,
    ) -> Result<Response<pb::HeartbeatReply>, Status> {
        let auth = auth::of(&request)?;
        auth.worker(
            auth::caller(&request),
            request.get_ref().worker_id,
            "Heartbeat",
        )?;
        let now = self.now_ms();
        let r = request.into_inner();
        let counters = r.counters.map(paravol_proto::counters_from_wire);
        let incarnation = paravol_proto::incarnation_from_wire(r.incarnation, r.incarnation_hi);
        let ok = self
            .lock()
            .heartbeat(r.worker_id, incarnation, counters, now);
        Ok(Response::new(pb::HeartbeatReply {
            ok,
            reason: if ok {
                String::new()
            } else {
                "unknown or stale registration".into()
            },
        }))
    }

    async fn leave(
        &self,
        request: Request<pb::LeaveRequest>,
    ) -> Result<Response<pb::LeaveReply>, Status> {
        let auth = auth::of(&request)?;
        auth.worker(auth::caller(&request), request.get_ref().worker_id, "Leave")?;
        let now = self.now_ms();
        let r = request.into_inner();
        let incarnation = paravol_proto::incarnation_from_wire(r.incarnation, r.incarnation_hi);
        if r.drain {
            let reply = self.lock().drain(r.worker_id, incarnation, now);
            return Ok(Response::new(pb::LeaveReply {
                ok: reply.is_some(),
                released: reply.is_some_and(|d| d.released),
            }));
        }
        let ok = self.lock().leave(r.worker_id, incarnation, now);
        if ok {
            auth.unbind(r.worker_id);
        }
        Ok(Response::new(pb::LeaveReply { ok, released: ok }))
    }

    type AssignmentsStream = Boxed<pb::Assignment>;

    async fn assignments(
        &self,
        request: Request<pb::AssignmentsRequest>,
    ) -> Result<Response<Self::AssignmentsStream>, Status> {
        let auth = auth::of(&request)?;
        auth.worker(
            auth::caller(&request),
            request.get_ref().worker_id,
            "Assignments",
        )?;
        let r = request.into_inner();
        let (tx, rx) = mpsc::unbounded_channel();
        let now = self.now_ms();
        let incarnation = paravol_proto::incarnation_from_wire(r.incarnation, r.incarnation_hi);
        self.lock()
            .open_assignments(r.worker_id, incarnation, tx, now)
            .map_err(status)?;
        let stream = UnboundedReceiverStream::new(rx)
            .map(|item| item.map(convert::assignment).map_err(|e| status(e.into())));
        Ok(Response::new(Box::pin(stream)))
    }

    async fn submit_tiles(
        &self,
        request: Request<tonic::Streaming<pb::TileResult>>,
    ) -> Result<Response<pb::SubmitTilesReply>, Status> {
        let auth = auth::of(&request)?;
        let who = auth::caller(&request);
        if auth.tls() {
            auth.worker_role(who.as_ref(), "SubmitTiles")?;
        }
        let mut stream = request.into_inner();
        let (mut accepted, mut refused) = (0u64, 0u64);
        while let Some(tile) = stream.message().await? {
            let (job, frame) = (tile.job_id, tile.frame);
            if auth.tls()
                && !who
                    .as_ref()
                    .is_some_and(|c| auth.speaks_for(c, tile.worker_id))
            {
                auth.refuse_tile(who.as_ref(), tile.worker_id);
                refused += 1;
                continue;
            }
            let now = self.now_ms();
            let result = self.lock().tile(convert::tile(tile), now);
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
        let auth = auth::of(&request)?;
        let token = auth.user(
            auth::caller(&request).as_ref(),
            &request.get_ref().token,
            auth::bearer(&request).as_deref(),
            "SubmitJob",
        )?;
        let r = request.into_inner();
        let now = self.now_ms();
        let shared = self.clone();
        // Resolving opens the dataset: keep it off the runtime threads and
        // off the service's lock.
        let reply = tokio::task::spawn_blocking(move || {
            let (root, policy) = {
                let s = shared.lock();
                s.authorize(&token)?;
                (s.data_root().to_path_buf(), s.policy())
            };
            let checked = crate::service::check_submission(&r.spec_toml, &root, policy)?;
            shared.lock().enqueue(checked, now)
        })
        .await
        .map_err(|e| Status::internal(e.to_string()))?;
        reply
            .map(|s| Response::new(convert::submitted(s)))
            .map_err(status)
    }

    type WatchJobStream = Boxed<pb::JobEvent>;

    async fn watch_job(
        &self,
        request: Request<pb::WatchJobRequest>,
    ) -> Result<Response<Self::WatchJobStream>, Status> {
        read(&request, "WatchJob")?;
        let (tx, rx) = mpsc::unbounded_channel();
        self.lock()
            .watch(request.get_ref().job_id, tx)
            .map_err(status)?;
        let stream = UnboundedReceiverStream::new(rx)
            .map(|item| item.map(convert::event).map_err(|e| status(e.into())));
        Ok(Response::new(Box::pin(stream)))
    }

    async fn list_jobs(
        &self,
        request: Request<pb::ListJobsRequest>,
    ) -> Result<Response<pb::ListJobsReply>, Status> {
        read(&request, "ListJobs")?;
        let list = self.lock().list().map_err(status)?;
        Ok(Response::new(convert::jobs(list)))
    }

    async fn cancel_job(
        &self,
        request: Request<pb::CancelJobRequest>,
    ) -> Result<Response<pb::CancelJobReply>, Status> {
        let auth = auth::of(&request)?;
        let token = auth.user(
            auth::caller(&request).as_ref(),
            &request.get_ref().token,
            auth::bearer(&request).as_deref(),
            "CancelJob",
        )?;
        let r = request.into_inner();
        let now = self.now_ms();
        self.lock()
            .cancel(r.job_id, &token, now)
            .map(|c| Response::new(convert::cancelled(c)))
            .map_err(status)
    }

    async fn list_workers(
        &self,
        request: Request<pb::ListWorkersRequest>,
    ) -> Result<Response<pb::ListWorkersReply>, Status> {
        read(&request, "ListWorkers")?;
        let now = self.now_ms();
        let list = self.lock().list_workers(now);
        Ok(Response::new(convert::workers(list)))
    }

    async fn fetch_file(
        &self,
        request: Request<pb::FetchFileRequest>,
    ) -> Result<Response<pb::FetchFileReply>, Status> {
        read(&request, "FetchFile")?;
        let r = request.into_inner();
        let path = self.lock().file_path(r.job_id, &r.name).map_err(status)?;
        let data = tokio::fs::read(&path)
            .await
            .map_err(|e| Status::internal(format!("{}: {e}", path.display())))?;
        Ok(Response::new(pb::FetchFileReply { data }))
    }

    async fn report_epoch_failure(
        &self,
        request: Request<pb::EpochFailureReport>,
    ) -> Result<Response<pb::EpochFailureReply>, Status> {
        let auth = auth::of(&request)?;
        auth.worker(
            auth::caller(&request),
            request.get_ref().worker_id,
            "ReportEpochFailure",
        )?;
        let now = self.now_ms();
        let r = request.into_inner();
        let unreachable = r.unreachable_peers.clone();
        let report = convert::epoch_failure(r);
        let accepted = if unreachable.is_empty() {
            self.lock().report_failure(report, now)
        } else {
            self.lock().report_unreachable(report, &unreachable, now)
        };
        Ok(Response::new(pb::EpochFailureReply { accepted }))
    }

    type FetchFileChunksStream = Boxed<pb::FileChunk>;

    async fn fetch_file_chunks(
        &self,
        request: Request<pb::FetchFileRequest>,
    ) -> Result<Response<Self::FetchFileChunksStream>, Status> {
        read(&request, "FetchFileChunks")?;
        let r = request.into_inner();
        let path = self.lock().file_path(r.job_id, &r.name).map_err(status)?;
        Ok(Response::new(Box::pin(crate::files::chunks(path))))
    }

    async fn join_cluster(
        &self,
        request: Request<pb::JoinClusterRequest>,
    ) -> Result<Response<pb::JoinClusterReply>, Status> {
        let auth = auth::of(&request)?;
        let source = request.remote_addr().map(|a| a.ip());
        auth.join(request.get_ref(), source, std::time::Instant::now())
            .map(Response::new)
    }
}
