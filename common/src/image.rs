//! Frames as f32 RGBA, error metrics between frames, and PNG/GIF encoding to
//! bytes (writing files is the binaries' job).
//!
//! Invariants:
//! - a frame is `[r, g, b, a]` per pixel, row-major, with colour already
//!   composited over the background and `a` the ray's opacity;
//! - metrics compare displayed colour clamped to `[0, 1]`; PSNR uses peak 1.

use std::io::{Cursor, Write};

use serde::{Deserialize, Serialize};

use crate::tile::TileRect;

/// An image of f32 RGBA pixels.
#[derive(Clone, Debug, PartialEq)]
pub struct Image {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Row-major pixels.
    pub pixels: Vec<[f32; 4]>,
}

/// Errors encoding images.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ImageError {
    /// PNG encoding failed.
    #[error("PNG encoding failed: {0}")]
    Png(String),
    /// GIF encoding failed.
    #[error("GIF encoding failed: {0}")]
    Gif(String),
    /// Images of different sizes were compared or combined.
    #[error("image sizes differ: {0}x{1} vs {2}x{3}")]
    SizeMismatch(u32, u32, u32, u32),
}

impl Image {
    /// A `width x height` image filled with `fill`.
    pub fn new(width: u32, height: u32, fill: [f32; 4]) -> Image {
        Image {
            width,
            height,
            pixels: vec![fill; width as usize * height as usize],
        }
    }

    /// Copies a tile's pixels (row-major within the tile) into place.
    pub fn put_tile(&mut self, rect: &TileRect, pixels: &[[f32; 4]]) {
        for row in 0..rect.h {
            let src = (row * rect.w) as usize;
            let dst = ((rect.y + row) * self.width + rect.x) as usize;
            self.pixels[dst..dst + rect.w as usize]
                .copy_from_slice(&pixels[src..src + rect.w as usize]);
        }
    }

    /// The pixels of a tile, row-major.
    pub fn tile(&self, rect: &TileRect) -> Vec<[f32; 4]> {
        let mut out = Vec::with_capacity(rect.n_pixels());
        for row in 0..rect.h {
            let start = ((rect.y + row) * self.width + rect.x) as usize;
            out.extend_from_slice(&self.pixels[start..start + rect.w as usize]);
        }
        out
    }

    /// Displayed 8-bit RGBA (alpha 255: the background is opaque).
    pub fn to_rgba8(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(self.pixels.len() * 4);
        for p in &self.pixels {
            for c in &p[..3] {
                out.push(to_u8(*c));
            }
            out.push(255);
        }
        out
    }

    /// Bit patterns of every channel, for exact comparison in tests.
    pub fn bits(&self) -> Vec<[u32; 4]> {
        self.pixels.iter().map(|p| p.map(f32::to_bits)).collect()
    }

    /// Encodes as an 8-bit RGB PNG.
    pub fn to_png(&self) -> Result<Vec<u8>, ImageError> {
        let rgba = self.to_rgba8();
        let rgb: Vec<u8> = rgba
            .chunks_exact(4)
            .flat_map(|p| [p[0], p[1], p[2]])
            .collect();
        let mut out = Vec::new();
        {
            let mut enc = png::Encoder::new(Cursor::new(&mut out), self.width, self.height);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            let mut writer = enc
                .write_header()
                .map_err(|e| ImageError::Png(e.to_string()))?;
            writer
                .write_image_data(&rgb)
                .map_err(|e| ImageError::Png(e.to_string()))?;
        }
        Ok(out)
    }
}

/// Rounds a displayed channel to 8 bits.
#[inline]
pub fn to_u8(c: f32) -> u8 {
    (c.clamp(0.0, 1.0) * 255.0).round() as u8
}

/// Error of one image against a reference.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ImageDiff {
    /// Peak signal-to-noise ratio in dB (infinite when identical).
    pub psnr_db: f64,
    /// Largest absolute channel difference, in `[0, 1]`.
    pub max_abs: f64,
    /// Root mean square channel difference.
    pub rmse: f64,
}

/// PSNR, max abs and RMS error of `image` against `reference`, over
/// displayed RGB clamped to `[0, 1]`.
pub fn compare(image: &Image, reference: &Image) -> Result<ImageDiff, ImageError> {
    if image.width != reference.width || image.height != reference.height {
        return Err(ImageError::SizeMismatch(
            image.width,
            image.height,
            reference.width,
            reference.height,
        ));
    }
    let mut sum = 0.0f64;
    let mut max_abs = 0.0f64;
    for (a, b) in image.pixels.iter().zip(&reference.pixels) {
        for c in 0..3 {
            let d = f64::from(a[c].clamp(0.0, 1.0)) - f64::from(b[c].clamp(0.0, 1.0));
            sum += d * d;
            max_abs = max_abs.max(d.abs());
        }
    }
    let n = (image.pixels.len() * 3).max(1) as f64;
    let mse = sum / n;
    Ok(ImageDiff {
        psnr_db: if mse == 0.0 {
            f64::INFINITY
        } else {
            10.0 * (1.0 / mse).log10()
        },
        max_abs,
        rmse: mse.sqrt(),
    })
}

/// Writes an endlessly looping animated GIF frame by frame, so a long
/// animation never sits in memory whole.
pub struct GifWriter<W: Write> {
    encoder: gif::Encoder<W>,
    width: u32,
    height: u32,
    delay_cs: u16,
}

impl<W: Write> std::fmt::Debug for GifWriter<W> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "GifWriter({}x{})", self.width, self.height)
    }
}

impl<W: Write> GifWriter<W> {
    /// Starts a GIF of `width x height` frames shown `delay_cs` hundredths
    /// of a second each.
    pub fn new(out: W, width: u32, height: u32, delay_cs: u16) -> Result<GifWriter<W>, ImageError> {
        let too_big = || ImageError::Gif(format!("{width}x{height} is larger than a GIF allows"));
        let gw = u16::try_from(width).map_err(|_| too_big())?;
        let gh = u16::try_from(height).map_err(|_| too_big())?;
        let mut encoder =
            gif::Encoder::new(out, gw, gh, &[]).map_err(|e| ImageError::Gif(e.to_string()))?;
        encoder
            .set_repeat(gif::Repeat::Infinite)
            .map_err(|e| ImageError::Gif(e.to_string()))?;
        Ok(GifWriter {
            encoder,
            width,
            height,
            delay_cs,
        })
    }

    /// Appends a frame (quantised to 256 colours).
    pub fn add(&mut self, img: &Image) -> Result<(), ImageError> {
        if img.width != self.width || img.height != self.height {
            return Err(ImageError::SizeMismatch(
                img.width,
                img.height,
                self.width,
                self.height,
            ));
        }
        let mut rgba = img.to_rgba8();
        let mut frame =
            gif::Frame::from_rgba_speed(self.width as u16, self.height as u16, &mut rgba, 20);
        frame.delay = self.delay_cs;
        self.encoder
            .write_frame(&frame)
            .map_err(|e| ImageError::Gif(e.to_string()))
    }
}

/// Encodes frames as an animated GIF in memory.
pub fn encode_gif(frames: &[Image], delay_cs: u16) -> Result<Vec<u8>, ImageError> {
    let Some(first) = frames.first() else {
        return Err(ImageError::Gif("no frames".into()));
    };
    let mut out = Vec::new();
    {
        let mut writer = GifWriter::new(&mut out, first.width, first.height, delay_cs)?;
        for img in frames {
            writer.add(img)?;
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tile::TileGrid;

    #[test]
    fn psnr_of_known_error() {
        let a = Image::new(4, 4, [0.5, 0.5, 0.5, 1.0]);
        let mut b = a.clone();
        assert!(compare(&a, &b).unwrap().psnr_db.is_infinite());
        for p in &mut b.pixels {
            p[0] += 0.1;
            p[1] += 0.1;
            p[2] += 0.1;
        }
        let e = compare(&a, &b).unwrap();
        assert!((e.psnr_db - 20.0).abs() < 1e-4, "{e:?}");
        assert!((e.max_abs - 0.1).abs() < 1e-6);
        assert!(compare(&a, &Image::new(3, 4, [0.0; 4])).is_err());
    }

    #[test]
    fn tiles_round_trip_and_encoders_run() {
        let mut img = Image::new(9, 5, [0.0; 4]);
        let grid = TileGrid::new(9, 5, 4);
        for (i, t) in grid.tiles().iter().enumerate() {
            img.put_tile(t, &vec![[i as f32 / 10.0, 0.0, 0.0, 1.0]; t.n_pixels()]);
        }
        for (i, t) in grid.tiles().iter().enumerate() {
            assert!(img.tile(t).iter().all(|p| p[0] == i as f32 / 10.0));
        }
        let png = img.to_png().unwrap();
        assert_eq!(&png[1..4], b"PNG");
        let gif = encode_gif(&[img.clone(), img], 4).unwrap();
        assert_eq!(&gif[..3], b"GIF");
    }
}
