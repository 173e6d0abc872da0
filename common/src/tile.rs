//! Screen tiles and the orders in which they are visited.
//!
//! Invariants:
//! - the tiles of an image cover every pixel exactly once (tested for every
//!   order), whatever the tile size, including sizes that do not divide the
//!   image;
//! - tile ids are row-major indices, independent of the visiting order.

use serde::{Deserialize, Serialize};

/// Default tile edge in pixels.
pub const DEFAULT_TILE_SIZE: u32 = 16;

/// Identifies a tile by its row-major index.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct TileId(pub u32);

/// A rectangle of pixels.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct TileRect {
    /// Which tile.
    pub id: TileId,
    /// First column.
    pub x: u32,
    /// First row.
    pub y: u32,
    /// Width in pixels.
    pub w: u32,
    /// Height in pixels.
    pub h: u32,
}

impl TileRect {
    /// Number of pixels.
    pub fn n_pixels(&self) -> usize {
        self.w as usize * self.h as usize
    }

    /// Pixels in row-major order.
    pub fn pixels(&self) -> impl Iterator<Item = (u32, u32)> + use<> {
        let (x0, y0, w, h) = (self.x, self.y, self.w, self.h);
        (y0..y0 + h).flat_map(move |y| (x0..x0 + w).map(move |x| (x, y)))
    }
}

/// The tiling of one image.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct TileGrid {
    /// Image width.
    pub width: u32,
    /// Image height.
    pub height: u32,
    /// Tile edge.
    pub tile_size: u32,
    /// Tiles per row.
    pub cols: u32,
    /// Tile rows.
    pub rows: u32,
}

/// Order of visiting tiles (seed Fig. 5.8).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum TileOrder {
    /// Row by row.
    Scanline,
    /// From the centre outwards.
    Spiral,
    /// Along a Hilbert curve.
    #[default]
    Hilbert,
}

impl TileGrid {
    /// Tiles `width x height` with square tiles of `tile_size` (>= 1).
    pub fn new(width: u32, height: u32, tile_size: u32) -> TileGrid {
        let t = tile_size.max(1);
        TileGrid {
            width,
            height,
            tile_size: t,
            cols: width.div_ceil(t),
            rows: height.div_ceil(t),
        }
    }

    /// Number of tiles.
    pub fn n_tiles(&self) -> u32 {
        self.cols * self.rows
    }

    /// The rectangle of a tile.
    pub fn rect(&self, id: TileId) -> TileRect {
        let (c, r) = (id.0 % self.cols, id.0 / self.cols);
        let x = c * self.tile_size;
        let y = r * self.tile_size;
        TileRect {
            id,
            x,
            y,
            w: self.tile_size.min(self.width - x),
            h: self.tile_size.min(self.height - y),
        }
    }

    /// Every tile in row-major order.
    pub fn tiles(&self) -> Vec<TileRect> {
        (0..self.n_tiles()).map(|i| self.rect(TileId(i))).collect()
    }

    /// Every tile id in the given visiting order.
    pub fn order(&self, order: TileOrder) -> Vec<TileId> {
        match order {
            TileOrder::Scanline => (0..self.n_tiles()).map(TileId).collect(),
            TileOrder::Spiral => self.spiral(),
            TileOrder::Hilbert => self.hilbert(),
        }
    }

    fn id_at(&self, c: u32, r: u32) -> TileId {
        TileId(r * self.cols + c)
    }

    fn hilbert(&self) -> Vec<TileId> {
        let side = self.cols.max(self.rows).next_power_of_two();
        let mut out = Vec::with_capacity(self.n_tiles() as usize);
        for d in 0..u64::from(side) * u64::from(side) {
            let (c, r) = hilbert_d2xy(side, d);
            if c < self.cols && r < self.rows {
                out.push(self.id_at(c, r));
            }
        }
        out
    }

    fn spiral(&self) -> Vec<TileId> {
        // Visit tiles by square rings around the centre, each ring clockwise.
        let (cx, cy) = (
            (self.cols as f32 - 1.0) * 0.5,
            (self.rows as f32 - 1.0) * 0.5,
        );
        let mut ids: Vec<(u32, f32, TileId)> = (0..self.rows)
            .flat_map(|r| (0..self.cols).map(move |c| (c, r)))
            .map(|(c, r)| {
                let (dx, dy) = (c as f32 - cx, r as f32 - cy);
                let ring = dx.abs().max(dy.abs()).round() as u32;
                let angle = dy.atan2(dx);
                (ring, angle, self.id_at(c, r))
            })
            .collect();
        ids.sort_by(|a, b| a.0.cmp(&b.0).then(a.1.total_cmp(&b.1)).then(a.2.cmp(&b.2)));
        ids.into_iter().map(|x| x.2).collect()
    }
}

/// Coordinates of distance `d` along a Hilbert curve filling `n x n`
/// (n a power of two).
pub fn hilbert_d2xy(n: u32, d: u64) -> (u32, u32) {
    let (mut x, mut y) = (0u64, 0u64);
    let mut t = d;
    let mut s = 1u64;
    while s < u64::from(n) {
        let rx = 1 & (t / 2);
        let ry = 1 & (t ^ rx);
        if ry == 0 {
            if rx == 1 {
                x = s - 1 - x;
                y = s - 1 - y;
            }
            std::mem::swap(&mut x, &mut y);
        }
        x += s * rx;
        y += s * ry;
        t /= 4;
        s *= 2;
    }
    (x as u32, y as u32)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_order_covers_every_pixel_once() {
        for (w, h, t) in [
            (37, 21, 7),
            (16, 16, 16),
            (5, 40, 64),
            (1, 1, 1),
            (100, 3, 16),
        ] {
            let grid = TileGrid::new(w, h, t);
            for order in [TileOrder::Scanline, TileOrder::Spiral, TileOrder::Hilbert] {
                let mut seen = vec![0u8; (w * h) as usize];
                let ids = grid.order(order);
                assert_eq!(ids.len() as u32, grid.n_tiles());
                for id in ids {
                    for (x, y) in grid.rect(id).pixels() {
                        seen[(y * w + x) as usize] += 1;
                    }
                }
                assert!(seen.iter().all(|&n| n == 1), "{w}x{h}/{t} {order:?}");
            }
        }
    }

    #[test]
    fn hilbert_steps_are_adjacent() {
        let mut prev = hilbert_d2xy(8, 0);
        for d in 1..64 {
            let p = hilbert_d2xy(8, d);
            let dist = prev.0.abs_diff(p.0) + prev.1.abs_diff(p.1);
            assert_eq!(dist, 1);
            prev = p;
        }
    }
}
