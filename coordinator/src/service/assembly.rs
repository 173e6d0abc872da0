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
//! - a frame is handed out exactly once, when its last region arrives.

use std::collections::{HashMap, HashSet};

use paravol_common::image::Image;
use paravol_common::tile::TileRect;

/// The screen regions of an epoch.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Layout {
    /// Square tiles (ActiveRay, RayFront, baselines).
    pub tiles: Vec<TileRect>,
    /// Full-width stripes (CellFlow).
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
}

/// What adding a tile did.
#[derive(Debug)]
pub enum Added {
    /// The frame still lacks regions.
    Partial,
    /// The region was already in (ignored).
    Duplicate,
    /// The frame is complete.
    Complete(Image),
}

#[derive(Debug)]
struct FrameBuf {
    image: Image,
    seen: HashSet<u32>,
    stripes: bool,
}

/// The frames being assembled in one epoch.
#[derive(Debug)]
pub struct Assembly {
    width: u32,
    height: u32,
    background: [f32; 4],
    layout: Layout,
    frames: HashMap<u32, FrameBuf>,
}

impl Assembly {
    /// Frames of `width × height`, starting from `background` (alpha 0).
    pub fn new(width: u32, height: u32, background: [f32; 3]) -> Assembly {
        Assembly {
            width,
            height,
            background: [background[0], background[1], background[2], 0.0],
            layout: Layout::default(),
            frames: HashMap::new(),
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
        if let Some(buf) = self.frames.get(&frame) {
            if buf.stripes != stripes {
                return Err(AssemblyError::Mixed { frame });
            }
            if buf.seen.contains(&tile) {
                return Ok(Added::Duplicate);
            }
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
            image: Image::new(w, h, bg),
            seen: HashSet::new(),
            stripes,
        });
        buf.seen.insert(tile);
        buf.image.put_tile(&rect, &pixels);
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

    fn bits(i: &Image) -> Vec<[u32; 4]> {
        i.pixels.iter().map(|p| p.map(f32::to_bits)).collect()
    }

    #[test]
    fn tiles_in_any_order_make_the_frame_once_and_duplicates_are_ignored() {
        let (w, h) = (10, 7);
        let mut a = Assembly::new(w, h, [0.0; 3]);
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
        assert_eq!(bits(&img), bits(&whole_image(w, h)));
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
        let mut a = Assembly::new(w, h, [0.0; 3]);
        a.start_epoch(layout(w, h));
        let s = layout(w, h).stripes;
        assert!(matches!(
            a.add(0, 1, true, &tile_pixels(&s[1])).unwrap(),
            Added::Partial
        ));
        let Added::Complete(img) = a.add(0, 0, true, &tile_pixels(&s[0])).unwrap() else {
            panic!("two stripes make the frame")
        };
        assert_eq!(bits(&img), bits(&whole_image(w, h)));
    }

    #[test]
    fn wrong_sizes_bad_numbers_and_mixtures_are_refused() {
        let (w, h) = (8, 8);
        let mut a = Assembly::new(w, h, [0.2, 0.3, 0.4]);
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
}
