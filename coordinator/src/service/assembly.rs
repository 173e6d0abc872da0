//! Frame assembly: the tiles (or CellFlow stripes) of one epoch's layout
//! put together into frames.
//!
//! Invariants:
//! - the layout (tile and stripe rectangles) is the one the epoch's plan
//!   holds, set once per epoch; the coordinator never recomputes it;
//! - a tile's pixels are decoded only to exactly its rectangle's size, so a
//!   hostile or buggy worker cannot make the coordinator allocate more;
//! - a duplicate tile is ignored (the first copy counts; every copy of a
//!   tile is bit-identical by determinism), and a frame mixing tiles and
//!   stripes is refused;
//! - a frame is handed out exactly once, when its last region arrives;
//! - memory is bounded: a frame is kept as the 8-bit RGB the PNG holds (3
//!   bytes a pixel, quantised exactly as `Image::to_png` does, so the PNG
//!   is byte-identical), and at most `max_frames` frames are open at once;
//!   a job whose frames in flight would not fit the budget is refused at
//!   submission ([`check_budget`]).

use std::collections::{HashMap, HashSet};

use paravol_common::image::to_u8;
use paravol_common::tile::TileRect;

/// A frame as 8-bit RGB, row-major (what its PNG holds).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Rgb8Frame {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// `width × height × 3` bytes.
    pub rgb: Vec<u8>,
}

impl Rgb8Frame {
    fn new(width: u32, height: u32, background: [f32; 3]) -> Rgb8Frame {
        let px = background.map(to_u8);
        let n = width as usize * height as usize;
        let mut rgb = Vec::with_capacity(n * 3);
        for _ in 0..n {
            rgb.extend_from_slice(&px);
        }
        Rgb8Frame { width, height, rgb }
    }

    /// Writes a region's pixels (as `Image::put_tile` would, then the
    /// displayed 8-bit value of each channel).
    fn put(&mut self, rect: &TileRect, pixels: &[[f32; 4]]) {
        for row in 0..rect.h {
            let src = &pixels[(row * rect.w) as usize..((row + 1) * rect.w) as usize];
            let start = (((rect.y + row) * self.width + rect.x) * 3) as usize;
            let dst = &mut self.rgb[start..start + rect.w as usize * 3];
            for (d, p) in dst.chunks_exact_mut(3).zip(src) {
                d[0] = to_u8(p[0]);
                d[1] = to_u8(p[1]);
                d[2] = to_u8(p[2]);
            }
        }
    }

    /// Encodes as an 8-bit RGB PNG, byte for byte as `Image::to_png`.
    pub fn to_png(&self) -> Result<Vec<u8>, String> {
        let mut out = Vec::new();
        {
            let mut enc =
                png::Encoder::new(std::io::Cursor::new(&mut out), self.width, self.height);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            let mut writer = enc.write_header().map_err(|e| e.to_string())?;
            writer
                .write_image_data(&self.rgb)
                .map_err(|e| e.to_string())?;
        }
        Ok(out)
    }
}

/// Bytes one frame takes while it is assembled.
pub fn frame_bytes(width: u32, height: u32) -> u64 {
    u64::from(width) * u64::from(height) * 3
}

/// How many frames of `width × height` may be open at once within
/// `budget` bytes, given that `in_flight` must be (the frames of a phase
/// plus one being written); an error names the fields and the budget.
pub fn check_budget(width: u32, height: u32, in_flight: u32, budget: u64) -> Result<usize, String> {
    let one = frame_bytes(width, height);
    let need = one * u64::from(in_flight.max(1));
    if need > budget {
        return Err(format!(
            "image.width × image.height: {width}×{height} frames take {} MiB each to assemble, and {} of them in flight (execution.frames_per_phase + 1) take {} MiB, over the coordinator's assembly budget of {} MiB (assembly_memory)",
            one.div_ceil(1 << 20),
            in_flight.max(1),
            need.div_ceil(1 << 20),
            budget >> 20
        ));
    }
    Ok((budget / one.max(1)).max(1) as usize)
}

/// The screen regions of an epoch.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Layout {
    /// Square tiles (ActiveRay, RayFront, baselines).
    pub tiles: Vec<TileRect>,
    /// CellFlow's stripes: rows or columns, or pieces of them (bands).
    pub stripes: Vec<TileRect>,
}

/// Why a tile was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum AssemblyError {
    /// The tile number is outside the layout.
    #[error("tile {tile} out of range ({count} {kind})")]
    NoSuchTile {
        /// The tile number.
        tile: u32,
        /// Regions of that kind.
        count: usize,
        /// "tiles" or "stripes".
        kind: &'static str,
    },
    /// The pixels are corrupt or the wrong size.
    #[error("tile {tile} of frame {frame}: {reason}")]
    BadPixels {
        /// The frame.
        frame: u32,
        /// The tile.
        tile: u32,
        /// Why.
        reason: String,
    },
    /// Tiles and stripes for one frame.
    #[error("frame {frame} mixes tiles and stripes")]
    Mixed {
        /// The frame.
        frame: u32,
    },
    /// Starting another frame would exceed the memory budget.
    #[error("frame {frame}: {open} frames are already being assembled, the budget's limit")]
    OverBudget {
        /// The frame.
        frame: u32,
        /// Frames open.
        open: usize,
    },
}

/// What adding a tile did.
#[derive(Debug)]
pub enum Added {
    /// The frame still lacks regions.
    Partial,
    /// The region was already in (ignored).
    Duplicate,
    /// The frame is complete.
    Complete(Rgb8Frame),
}

#[derive(Debug)]
struct FrameBuf {
    image: Rgb8Frame,
    seen: HashSet<u32>,
    stripes: bool,
}

/// The frames being assembled in one epoch.
#[derive(Debug)]
pub struct Assembly {
    width: u32,
    height: u32,
    background: [f32; 3],
    layout: Layout,
    frames: HashMap<u32, FrameBuf>,
    max_frames: usize,
}

impl Assembly {
    /// Frames of `width × height`, starting from `background`, at most
    /// `max_frames` open at once.
    pub fn new(width: u32, height: u32, background: [f32; 3], max_frames: usize) -> Assembly {
        Assembly {
            width,
            height,
            background,
            layout: Layout::default(),
            frames: HashMap::new(),
            max_frames: max_frames.max(1),
        }
    }

    /// A new epoch: its layout; partial frames of the old one are dropped
    /// (they are rendered again, bit-identical).
    pub fn start_epoch(&mut self, layout: Layout) {
        self.layout = layout;
        self.frames.clear();
    }

    /// Drops every partial frame.
    pub fn clear(&mut self) {
        self.frames.clear();
    }

    /// Frames with some but not all regions.
    pub fn partial_frames(&self) -> usize {
        self.frames.len()
    }

    /// Adds region `tile` (of the stripes or the tiles) of `frame`, its
    /// pixels still compressed as they came off the wire.
    pub fn add(
        &mut self,
        frame: u32,
        tile: u32,
        stripes: bool,
        pixels_zstd: &[u8],
    ) -> Result<Added, AssemblyError> {
        let (rects, kind) = if stripes {
            (&self.layout.stripes, "stripes")
        } else {
            (&self.layout.tiles, "tiles")
        };
        let rect = *rects.get(tile as usize).ok_or(AssemblyError::NoSuchTile {
            tile,
            count: rects.len(),
            kind,
        })?;
        let n_regions = rects.len();
        match self.frames.get(&frame) {
            Some(buf) => {
                if buf.stripes != stripes {
                    return Err(AssemblyError::Mixed { frame });
                }
                if buf.seen.contains(&tile) {
                    return Ok(Added::Duplicate);
                }
            }
            None if self.frames.len() >= self.max_frames => {
                return Err(AssemblyError::OverBudget {
                    frame,
                    open: self.frames.len(),
                });
            }
            None => {}
        }
        let pixels = paravol_proto::decode_pixels(pixels_zstd, rect.n_pixels()).map_err(|e| {
            AssemblyError::BadPixels {
                frame,
                tile,
                reason: e.to_string(),
            }
        })?;
        let (w, h, bg) = (self.width, self.height, self.background);
        let buf = self.frames.entry(frame).or_insert_with(|| FrameBuf {
            image: Rgb8Frame::new(w, h, bg),
            seen: HashSet::new(),
            stripes,
        });
        buf.seen.insert(tile);
        buf.image.put(&rect, &pixels);
        if buf.seen.len() < n_regions {
            return Ok(Added::Partial);
        }
        let buf = self
            .frames
            .remove(&frame)
            .expect("invariant: the frame was just completed");
        Ok(Added::Complete(buf.image))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use paravol_common::image::Image;
    use paravol_common::tile::{TileGrid, TileId};
    use paravol_proto::encode_pixels;

    /// A pixel value that names its position, so misplaced tiles show.
    fn pixel(x: u32, y: u32) -> [f32; 4] {
        [x as f32 / 16.0, y as f32 / 16.0, 0.5, 1.0]
    }

    fn rect(id: u32, x: u32, y: u32, w: u32, h: u32) -> TileRect {
        TileRect {
            id: TileId(id),
            x,
            y,
            w,
            h,
        }
    }

    fn tile_pixels(r: &TileRect) -> Vec<u8> {
        let px: Vec<[f32; 4]> = r.pixels().map(|(x, y)| pixel(x, y)).collect();
        encode_pixels(&px)
    }

    fn layout(w: u32, h: u32) -> Layout {
        Layout {
            tiles: TileGrid::new(w, h, 4).tiles(),
            stripes: vec![rect(0, 0, 0, w, h / 2), rect(1, 0, h / 2, w, h - h / 2)],
        }
    }

    fn whole_image(w: u32, h: u32) -> Image {
        let mut want = Image::new(w, h, [0.0; 4]);
        let all = rect(0, 0, 0, w, h);
        let px: Vec<[f32; 4]> = all.pixels().map(|(x, y)| pixel(x, y)).collect();
        want.put_tile(&all, &px);
        want
    }

    /// The 8-bit RGB of an image, as its PNG holds it.
    fn bits(i: &Image) -> Vec<u8> {
        i.to_rgba8()
            .chunks_exact(4)
            .flat_map(|p| [p[0], p[1], p[2]])
            .collect()
    }

    #[test]
    fn tiles_in_any_order_make_the_frame_once_and_duplicates_are_ignored() {
        let (w, h) = (10, 7);
        let mut a = Assembly::new(w, h, [0.0; 3], 8);
        a.start_epoch(layout(w, h));
        let tiles = layout(w, h).tiles;
        let n = tiles.len();
        let mut order: Vec<usize> = (0..n).rev().collect();
        order.swap(0, n / 2);
        let mut complete = None;
        for (k, &t) in order.iter().enumerate() {
            let got = a.add(3, t as u32, false, &tile_pixels(&tiles[t])).unwrap();
            if k + 1 < n {
                assert!(matches!(got, Added::Partial), "tile {t}: {got:?}");
                // The same tile again changes nothing.
                let again = a.add(3, t as u32, false, &tile_pixels(&tiles[t])).unwrap();
                assert!(matches!(again, Added::Duplicate));
            } else if let Added::Complete(img) = got {
                complete = Some(img);
            }
        }
        let img = complete.expect("the last tile completes the frame");
        assert_eq!(img.rgb, bits(&whole_image(w, h)));
        assert_eq!(img.to_png().unwrap(), whole_image(w, h).to_png().unwrap());
        assert_eq!(a.partial_frames(), 0);
        // A late copy of a tile of the finished frame starts a fresh buffer
        // (the epoch refuses it before it gets here) rather than a second
        // frame.
        assert!(matches!(
            a.add(3, 0, false, &tile_pixels(&tiles[0])).unwrap(),
            Added::Partial
        ));
    }

    #[test]
    fn stripes_make_a_frame_too() {
        let (w, h) = (6, 5);
        let mut a = Assembly::new(w, h, [0.0; 3], 8);
        a.start_epoch(layout(w, h));
        let s = layout(w, h).stripes;
        assert!(matches!(
            a.add(0, 1, true, &tile_pixels(&s[1])).unwrap(),
            Added::Partial
        ));
        let Added::Complete(img) = a.add(0, 0, true, &tile_pixels(&s[0])).unwrap() else {
            panic!("two stripes make the frame")
        };
        assert_eq!(img.rgb, bits(&whole_image(w, h)));
        assert_eq!(img.to_png().unwrap(), whole_image(w, h).to_png().unwrap());
    }

    #[test]
    fn wrong_sizes_bad_numbers_and_mixtures_are_refused() {
        let (w, h) = (8, 8);
        let mut a = Assembly::new(w, h, [0.2, 0.3, 0.4], 8);
        a.start_epoch(layout(w, h));
        let tiles = layout(w, h).tiles;
        // One pixel short, garbage, an out-of-range tile.
        let short = encode_pixels(&vec![[0.0; 4]; tiles[0].n_pixels() - 1]);
        assert!(matches!(
            a.add(0, 0, false, &short),
            Err(AssemblyError::BadPixels { .. })
        ));
        assert!(matches!(
            a.add(0, 0, false, b"not zstd"),
            Err(AssemblyError::BadPixels { .. })
        ));
        let err = a.add(0, 99, false, &tile_pixels(&tiles[0])).unwrap_err();
        assert_eq!(err.to_string(), "tile 99 out of range (4 tiles)");
        // Nothing above started a frame.
        assert_eq!(a.partial_frames(), 0);
        a.add(0, 0, false, &tile_pixels(&tiles[0])).unwrap();
        let stripe = layout(w, h).stripes[0];
        assert_eq!(
            a.add(0, 0, true, &tile_pixels(&stripe)).unwrap_err(),
            AssemblyError::Mixed { frame: 0 }
        );
        // A new epoch drops the partial frame.
        a.start_epoch(layout(w, h));
        assert_eq!(a.partial_frames(), 0);
    }

    #[test]
    fn open_frames_are_bounded_and_the_budget_names_the_fields() {
        let (w, h) = (8, 8);
        let mut a = Assembly::new(w, h, [0.0; 3], 2);
        a.start_epoch(layout(w, h));
        let tiles = layout(w, h).tiles;
        a.add(0, 0, false, &tile_pixels(&tiles[0])).unwrap();
        a.add(1, 0, false, &tile_pixels(&tiles[0])).unwrap();
        assert_eq!(
            a.add(2, 0, false, &tile_pixels(&tiles[0])).unwrap_err(),
            AssemblyError::OverBudget { frame: 2, open: 2 }
        );
        // An open frame still takes its regions.
        assert!(matches!(
            a.add(1, 1, false, &tile_pixels(&tiles[1])).unwrap(),
            Added::Partial
        ));
        // 16384² frames are 768 MiB each: four in flight exceed 1 GiB.
        let err = check_budget(16384, 16384, 4, 1 << 30).unwrap_err();
        assert!(
            err.contains("image.width") && err.contains("assembly_memory"),
            "{err}"
        );
        assert!(err.contains("1024 MiB"), "{err}");
        assert_eq!(
            check_budget(64, 64, 4, 1 << 20).unwrap(),
            (1 << 20) / (64 * 64 * 3)
        );
    }
}
