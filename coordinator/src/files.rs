//! The coordinator's file outputs and downloads: a completed frame's PNG
//! (written to a temporary name, fsynced, renamed into place, and its
//! directory fsynced), the job's animation, and files streamed to clients
//! in chunks.
//!
//! Invariants:
//! - a frame is recorded in the job store only after its PNG and the
//!   directory entry that names it are on disk (fsync of the file, then of
//!   the directory), so a crash never leaves a recorded frame without its
//!   file;
//! - file writes and reads never run on the runtime's threads;
//! - the animation is built from the 8-bit PNGs in windows of frames
//!   encoded in parallel (4 bytes a pixel for each frame of a window),
//!   byte for byte what `GifWriter` writes one frame at a time;
//! - a download is streamed in chunks of [`CHUNK_BYTES`], so a file of any
//!   size travels within the message cap.

use std::io::Write;
use std::path::{Path, PathBuf};

use paravol_proto::pb;
use sha2::{Digest, Sha256};
use tokio_stream::Stream;

use crate::service::{FrameTask, GifTask, Shared};

/// Bytes per download chunk.
pub const CHUNK_BYTES: usize = 1 << 20;

/// Writes `data` to `path` durably: a temporary file, fsynced, renamed
/// into place, then the directory fsynced.
pub fn write_durably(path: &Path, data: &[u8]) -> Result<(), String> {
    let tmp = path.with_extension(format!(
        "{}.tmp",
        path.extension().and_then(|e| e.to_str()).unwrap_or("out")
    ));
    let mut f = std::fs::File::create(&tmp).map_err(|e| format!("{}: {e}", tmp.display()))?;
    f.write_all(data)
        .and_then(|()| f.sync_all())
        .map_err(|e| format!("{}: {e}", tmp.display()))?;
    drop(f);
    std::fs::rename(&tmp, path).map_err(|e| format!("{}: {e}", path.display()))?;
    sync_dir(path)
}

/// Fsyncs the directory holding `path`, so its entry survives a crash.
fn sync_dir(path: &Path) -> Result<(), String> {
    let dir = path.parent().unwrap_or(Path::new("."));
    std::fs::File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(|e| format!("syncing the directory {}: {e}", dir.display()))
}

/// Writes a frame's PNG durably, then records it.
pub fn write_frame(shared: Shared, task: FrameTask) {
    tokio::task::spawn_blocking(move || {
        let result = (|| -> Result<String, String> {
            let png = task.image.to_png()?;
            write_durably(&task.path, &png)?;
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
pub fn write_gif(shared: Shared, task: GifTask) {
    tokio::task::spawn_blocking(move || {
        let started = std::time::Instant::now();
        let result = gif_from_frames(&task.frames, &task.path);
        tracing::info!(
            job = task.job,
            frames = task.frames.len(),
            ms = started.elapsed().as_secs_f64() * 1e3,
            ok = result.is_ok(),
            "animation written"
        );
        let now = shared.now_ms();
        shared.lock().job_finished(task.job, result, now);
    });
}

/// The animation of `frames` (PNG files) at `path`, durably.
///
/// It is written when a job's last frame is, so the job waits for it: the
/// frames are read, quantised and compressed on every core, a window of
/// [`gif_window`] frames at a time, and written in order. The bytes are
/// those of a one-frame-at-a-time encoder (`GifWriter`): each frame's
/// palette and LZW stream depend on that frame alone.
pub fn gif_from_frames(frames: &[PathBuf], path: &Path) -> Result<(), String> {
    gif_from_frames_in_windows(frames, path, gif_window())
}

/// Frames in memory at once while the animation is built: two per core,
/// so every core has work while the previous window is written.
fn gif_window() -> usize {
    2 * rayon::current_num_threads().max(1)
}

/// [`gif_from_frames`] with `window` frames (at least 1) encoded at once.
fn gif_from_frames_in_windows(
    frames: &[PathBuf],
    path: &Path,
    window: usize,
) -> Result<(), String> {
    let tmp = path.with_extension("gif.tmp");
    let result = write_animation(frames, &tmp, window);
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result?;
    std::fs::rename(&tmp, path).map_err(|e| format!("{}: {e}", path.display()))?;
    sync_dir(path)
}

/// Writes the animation of `frames` to `tmp` and fsyncs it.
fn write_animation(frames: &[PathBuf], tmp: &Path, window: usize) -> Result<(), String> {
    use rayon::prelude::*;
    let file = std::fs::File::create(tmp).map_err(|e| format!("{}: {e}", tmp.display()))?;
    let mut out = Some(std::io::BufWriter::new(file));
    let mut encoder: Option<gif::Encoder<std::io::BufWriter<std::fs::File>>> = None;
    let mut size = None;
    for chunk in frames.chunks(window.max(1)) {
        let encoded: Vec<Result<(u16, u16, gif::Frame<'static>), String>> =
            chunk.par_iter().map(|frame| encoded_frame(frame)).collect();
        for (frame, result) in chunk.iter().zip(encoded) {
            let (gw, gh, f) = result?;
            match size {
                None => size = Some((gw, gh)),
                Some(s) if s != (gw, gh) => {
                    return Err(format!(
                        "{} is {gw}x{gh}, the animation's first frame {}x{}",
                        frame.display(),
                        s.0,
                        s.1
                    ));
                }
                Some(_) => {}
            }
            if let Some(w) = out.take() {
                let mut e = gif::Encoder::new(w, gw, gh, &[]).map_err(|e| e.to_string())?;
                e.set_repeat(gif::Repeat::Infinite)
                    .map_err(|e| e.to_string())?;
                encoder = Some(e);
            }
            if let Some(e) = encoder.as_mut() {
                e.write_lzw_pre_encoded_frame(&f)
                    .map_err(|e| e.to_string())?;
            }
        }
    }
    let writer = match encoder {
        Some(e) => e.into_inner().map_err(|e| e.to_string())?,
        None => return Err("an animation needs at least one frame".into()),
    };
    let file = writer
        .into_inner()
        .map_err(|e| format!("{}: {e}", tmp.display()))?;
    file.sync_all()
        .map_err(|e| format!("{}: {e}", tmp.display()))
}

/// One frame of the animation from its PNG: quantised to 256 colours and
/// LZW-compressed, with its size.
fn encoded_frame(frame: &Path) -> Result<(u16, u16, gif::Frame<'static>), String> {
    let (width, height, mut rgba) = read_png_rgba(frame)?;
    let too_big = || format!("{width}x{height} is larger than a GIF allows");
    let (gw, gh) = (
        u16::try_from(width).map_err(|_| too_big())?,
        u16::try_from(height).map_err(|_| too_big())?,
    );
    let mut f = gif::Frame::from_rgba_speed(gw, gh, &mut rgba, 20);
    f.delay = 4;
    f.make_lzw_pre_encoded();
    Ok((gw, gh, f))
}

/// Reads an 8-bit RGB or RGBA PNG as opaque 8-bit RGBA.
fn read_png_rgba(path: &Path) -> Result<(u32, u32, Vec<u8>), String> {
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
    let rgba = buf[..info.buffer_size()]
        .chunks_exact(channels)
        .flat_map(|p| [p[0], p[1], p[2], 255])
        .collect();
    Ok((info.width, info.height, rgba))
}

/// Streams the file at `path` in chunks of [`CHUNK_BYTES`] (read on a
/// blocking thread); the first chunk carries the file's size.
pub fn chunks(path: PathBuf) -> impl Stream<Item = Result<pb::FileChunk, tonic::Status>> + Send {
    let (tx, rx) = tokio::sync::mpsc::channel::<Result<pb::FileChunk, tonic::Status>>(4);
    tokio::task::spawn_blocking(move || {
        use std::io::Read;
        let fail = |e: std::io::Error| tonic::Status::internal(format!("{}: {e}", path.display()));
        let mut file = match std::fs::File::open(&path) {
            Ok(f) => f,
            Err(e) => {
                let _ = tx.blocking_send(Err(fail(e)));
                return;
            }
        };
        let mut total = file.metadata().map(|m| m.len()).unwrap_or(0);
        loop {
            let mut buf = vec![0u8; CHUNK_BYTES];
            let mut n = 0;
            while n < buf.len() {
                match file.read(&mut buf[n..]) {
                    Ok(0) => break,
                    Ok(k) => n += k,
                    Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                    Err(e) => {
                        let _ = tx.blocking_send(Err(fail(e)));
                        return;
                    }
                }
            }
            buf.truncate(n);
            let last = n < CHUNK_BYTES;
            let chunk = pb::FileChunk {
                data: buf,
                total_bytes: std::mem::take(&mut total),
            };
            if tx.blocking_send(Ok(chunk)).is_err() || last {
                return;
            }
        }
    });
    tokio_stream::wrappers::ReceiverStream::new(rx)
}

#[cfg(test)]
mod tests {
    use super::*;
    use paravol_common::image::{GifWriter, Image};

    #[test]
    fn the_animation_is_byte_identical_to_gif_writer_and_writes_are_durable() {
        let dir = std::env::temp_dir().join(format!("paravol-files-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let images: Vec<Image> = (0..7)
            .map(|k| {
                let mut img = Image::new(5, 4, [0.0; 4]);
                for (i, p) in img.pixels.iter_mut().enumerate() {
                    *p = [(i as f32) / 20.0, k as f32 / 7.0, 0.5, 1.0];
                }
                img
            })
            .collect();
        let mut paths = Vec::new();
        for (k, img) in images.iter().enumerate() {
            let p = dir.join(format!("frame_{k:04}.png"));
            write_durably(&p, &img.to_png().unwrap()).unwrap();
            paths.push(p);
        }
        let gif = dir.join("animation.gif");
        gif_from_frames(&paths, &gif).unwrap();
        // Windows of one, two (the last one short) and all frames.
        for window in [1, 2, 7] {
            let other = dir.join(format!("window_{window}.gif"));
            gif_from_frames_in_windows(&paths, &other, window).unwrap();
            assert_eq!(std::fs::read(&other).unwrap(), std::fs::read(&gif).unwrap());
        }
        let mut want = Vec::new();
        {
            let mut w = GifWriter::new(&mut want, 5, 4, 4).unwrap();
            for img in &images {
                // What the PNG holds: the 8-bit values.
                let back = Image {
                    width: 5,
                    height: 4,
                    pixels: img
                        .to_rgba8()
                        .chunks_exact(4)
                        .map(|p| {
                            [
                                f32::from(p[0]) / 255.0,
                                f32::from(p[1]) / 255.0,
                                f32::from(p[2]) / 255.0,
                                1.0,
                            ]
                        })
                        .collect(),
                };
                w.add(&back).unwrap();
            }
        }
        assert_eq!(std::fs::read(&gif).unwrap(), want);
        assert!(!dir.join("animation.gif.tmp").exists());
        assert!(!dir.join("frame_0000.png.tmp").exists());
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn frames_of_two_sizes_are_refused_and_leave_no_animation() {
        let dir = std::env::temp_dir().join(format!("paravol-files-size-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let paths: Vec<PathBuf> = [(5, 4), (5, 4), (4, 5)]
            .iter()
            .enumerate()
            .map(|(k, &(w, h))| {
                let p = dir.join(format!("frame_{k:04}.png"));
                write_durably(
                    &p,
                    &Image::new(w, h, [0.2, 0.4, 0.6, 1.0]).to_png().unwrap(),
                )
                .unwrap();
                p
            })
            .collect();
        let gif = dir.join("animation.gif");
        let err = gif_from_frames_in_windows(&paths, &gif, 2).unwrap_err();
        assert!(
            err.contains("frame_0002.png is 4x5") && err.contains("5x4"),
            "{err}"
        );
        assert!(!gif.exists() && !dir.join("animation.gif.tmp").exists());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
