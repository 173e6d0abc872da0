//! The coordinator's file outputs: a completed frame's PNG (written to a
//! temporary name, then renamed into place) and the job's animation,
//! written on blocking threads and reported back to the service.
//!
//! Invariant: a frame is recorded in the job store only after its PNG is
//! in place; file writes never run on the runtime's threads.

use sha2::{Digest, Sha256};

use crate::service::{FrameTask, GifTask, Shared};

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
