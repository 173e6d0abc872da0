//! `paravol workers`: the live workers and their counters, once, as JSON,
//! or (`--watch`) as a table that refreshes until Ctrl-C, with the
//! worker × worker byte matrix of the cell traffic.
//!
//! Invariants:
//! - every figure shown is a counter a worker's heartbeat carried (no
//!   estimate): rates are differences of two listings over the time
//!   between them;
//! - `--json` prints every counter the heartbeats carry.

use std::collections::{BTreeMap, BTreeSet};
use std::io::IsTerminal;
use std::time::{Duration, Instant};

use anyhow::Result;
use clap::Args;
use paravol_proto::pb;

use super::cluster::{ClientArgs, connect, rpc_error};
use crate::output;

/// Arguments of `paravol workers`.
#[derive(Debug, Args)]
pub struct WorkersArgs {
    #[command(flatten)]
    pub client: ClientArgs,
    /// Print JSON.
    #[arg(long, conflicts_with = "watch")]
    pub json: bool,
    /// Refresh a table of counters and the byte matrix until Ctrl-C.
    #[arg(long)]
    pub watch: bool,
    /// Seconds between refreshes with --watch.
    #[arg(long, default_value_t = 1.0)]
    pub interval: f64,
}

/// One worker's counters as JSON.
fn json_row(w: &pb::WorkerInfo) -> serde_json::Value {
    let c = w.counters.clone().unwrap_or_default();
    serde_json::json!({"id": w.worker_id, "name": w.name, "version": w.version, "ready": w.ready,
        "grpc": w.grpc_addr, "quic": w.quic_addr, "threads": w.threads,
        "last_seen_ms_ago": w.last_seen_ms_ago, "job": c.job_id, "epoch": c.epoch,
        "cells_requested": c.cells_requested, "cells_received": c.cells_received,
        "cells_sent": c.cells_sent, "cells_evicted": c.cells_evicted,
        "cells_loaded": c.cells_loaded, "cache_hits": c.cache_hits,
        "cache_misses": c.cache_misses, "postponed_rays": c.postponed_rays,
        "samples": c.samples, "bytes_sent": c.bytes_sent,
        "bytes_received": c.bytes_received, "blocked_ms": c.blocked_ms,
        "busy_ms": c.busy_ms, "bytes_to": c.bytes_to, "cells_to": c.cells_to,
        "bytes_from": c.bytes_from, "cells_from": c.cells_from,
        "cells_refused": c.cells_refused, "gate_refused": c.gate_refused_lifetime,
        "router_refused": c.router_refused_lifetime,
        "refused": c.cells_refused.saturating_add(c.gate_refused_lifetime)
            .saturating_add(c.router_refused_lifetime)})
}

fn mib(bytes: f64) -> String {
    format!("{:.1}", bytes / 1048576.0)
}

fn percent(part: u64, whole: u64) -> String {
    if whole == 0 {
        "-".into()
    } else {
        format!("{:.1}%", 100.0 * part as f64 / whole as f64)
    }
}

/// The table of one listing; `before` (an earlier listing and its age)
/// turns totals into rates.
fn table(workers: &[pb::WorkerInfo], before: Option<(&[pb::WorkerInfo], f64)>) -> String {
    let mut out = String::new();
    let prev = |id: u32| {
        before.and_then(|(ws, secs)| {
            ws.iter()
                .find(|w| w.worker_id == id)
                .map(|w| (w.counters.clone().unwrap_or_default(), secs))
        })
    };
    out.push_str(&format!(
        "{:>3} {:<14} {:<7} {:<8} {:>3} {:>9} {:>9} {:>9} {:>9} {:>9} {:>8} {:>9} {:>7}\n",
        "id",
        "name",
        "state",
        "version",
        "thr",
        "hits",
        "misses",
        "evicted",
        "postponed",
        "hit rate",
        "blocked",
        "cells/s",
        "refused"
    ));
    for w in workers {
        let c = w.counters.clone().unwrap_or_default();
        let rate = match prev(w.worker_id) {
            // Cells worked on per second (cache lookups: hits + misses),
            // the same figure as the dashboard's Cells/s.
            Some((p, secs)) if secs > 0.0 => format!(
                "{:.0}",
                c.cache_hits
                    .saturating_add(c.cache_misses)
                    .saturating_sub(p.cache_hits.saturating_add(p.cache_misses))
                    as f64
                    / secs
            ),
            _ => "-".into(),
        };
        out.push_str(&format!(
            "{:>3} {:<14} {:<7} {:<8} {:>3} {:>9} {:>9} {:>9} {:>9} {:>9} {:>8} {:>9} {:>7}\n",
            w.worker_id,
            w.name,
            if w.ready { "ready" } else { "joining" },
            if w.version.is_empty() {
                "?"
            } else {
                &w.version
            },
            w.threads,
            c.cache_hits,
            c.cache_misses,
            c.cells_evicted,
            c.postponed_rays,
            percent(c.cache_hits, c.cache_hits + c.cache_misses),
            percent(c.blocked_ms, c.blocked_ms + c.busy_ms),
            rate,
            c.cells_refused
                .saturating_add(c.gate_refused_lifetime)
                .saturating_add(c.router_refused_lifetime)
        ));
    }
    // The byte matrix: row = sender, column = receiver, MiB sent this
    // epoch (and MiB/s since the last refresh with --watch).
    let ids: BTreeSet<u32> = workers
        .iter()
        .map(|w| w.worker_id)
        .chain(
            workers
                .iter()
                .flat_map(|w| w.counters.iter().flat_map(|c| c.bytes_to.keys().copied())),
        )
        .collect();
    if ids.is_empty() {
        return out;
    }
    let unit = if before.is_some() { "MiB/s" } else { "MiB" };
    out.push_str(&format!("\nbytes sent ({unit}), row -> column\n"));
    out.push_str(&format!("{:>8}", "from\\to"));
    for id in &ids {
        out.push_str(&format!("{id:>9}"));
    }
    out.push('\n');
    for w in workers {
        let row: BTreeMap<u32, u64> = w
            .counters
            .as_ref()
            .map(|c| c.bytes_to.clone().into_iter().collect())
            .unwrap_or_default();
        let old: BTreeMap<u32, u64> = prev(w.worker_id)
            .map(|(c, _)| c.bytes_to.into_iter().collect())
            .unwrap_or_default();
        out.push_str(&format!("{:>8}", w.worker_id));
        for id in &ids {
            let now = row.get(id).copied().unwrap_or(0);
            let cell = match before {
                Some((_, secs)) if secs > 0.0 => {
                    let was = old.get(id).copied().unwrap_or(0);
                    mib(now.saturating_sub(was) as f64 / secs)
                }
                _ => mib(now as f64),
            };
            out.push_str(&format!("{cell:>9}"));
        }
        out.push('\n');
    }
    out
}

/// Runs `paravol workers`.
pub fn run(args: WorkersArgs) -> Result<()> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    rt.block_on(async move {
        let mut client = connect(&args.client.access()?).await?;
        let list = |mut c: pb::coordinator_client::CoordinatorClient<_>| async move {
            let r = c
                .list_workers(pb::ListWorkersRequest {})
                .await
                .map_err(rpc_error)?
                .into_inner()
                .workers;
            anyhow::Ok((c, r))
        };
        if args.json {
            let (_, workers) = list(client).await?;
            let rows: Vec<serde_json::Value> = workers.iter().map(json_row).collect();
            output::line(&serde_json::to_string_pretty(&rows)?);
            return Ok(());
        }
        if !args.watch {
            let (_, workers) = list(client).await?;
            if workers.is_empty() {
                output::line("no live workers");
                return Ok(());
            }
            output::raw(&table(&workers, None));
            return Ok(());
        }
        let every = Duration::from_secs_f64(args.interval.clamp(0.1, 3600.0));
        let clear = std::io::stdout().is_terminal();
        let mut before: Option<(Vec<pb::WorkerInfo>, Instant)> = None;
        loop {
            let (c, workers) = list(client).await?;
            client = c;
            let prev = before
                .as_ref()
                .map(|(w, at)| (w.as_slice(), at.elapsed().as_secs_f64()));
            let mut frame = String::new();
            if clear {
                // Home and clear: the table redraws in place.
                frame.push_str("\x1b[H\x1b[2J");
            }
            frame.push_str(&format!(
                "{} live workers at {} (every {:.1} s; Ctrl-C ends)\n",
                workers.len(),
                args.client.coordinator,
                every.as_secs_f64()
            ));
            frame.push_str(&table(&workers, prev));
            if !clear {
                frame.push('\n');
            }
            output::raw(&frame);
            before = Some((workers, Instant::now()));
            tokio::select! {
                () = tokio::time::sleep(every) => {}
                _ = tokio::signal::ctrl_c() => return Ok(()),
            }
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn worker(id: u32, version: &str, refused: u64) -> pb::WorkerInfo {
        pb::WorkerInfo {
            worker_id: id,
            name: format!("w{id}"),
            version: version.into(),
            ready: true,
            counters: Some(pb::WorkerCounters {
                cells_refused: refused,
                gate_refused_lifetime: 1,
                ..Default::default()
            }),
            ..Default::default()
        }
    }

    #[test]
    fn each_row_shows_the_workers_own_version_and_its_refusals() {
        let ws = [worker(1, "0.1.0", 2), worker(2, "9.9.9", 0)];
        let text = table(&ws, None);
        let rows: Vec<&str> = text.lines().skip(1).take(2).collect();
        assert!(
            rows[0].contains(" 0.1.0 ") && rows[0].ends_with(" 3"),
            "{text}"
        );
        assert!(
            rows[1].contains(" 9.9.9 ") && rows[1].ends_with(" 1"),
            "{text}"
        );
        let j = json_row(&ws[1]);
        assert_eq!(j["version"], "9.9.9");
        assert_eq!(
            (j["refused"].as_u64(), j["gate_refused"].as_u64()),
            (Some(1), Some(1))
        );
    }
}
